"""The kinematic skeleton of a serial chain: the numbers every model structure is built from.

A chain from a base frame to a tool frame is written in one normal form,

    T_base_tool(q) = C_0 M_1(q_1) C_1 M_2(q_2) ... M_n(q_n) C_n,

with constant transforms C_i (4x4, metres) and joint motions M_i: a rotation by q_i [rad] about, or a
translation by q_i [m] along, the unit axis a_i of the joint frame. Joints traversed against their URDF
direction (the path goes up the tree, e.g. base frame on the head, tool frame on the hand) have their axis
negated, since inv(O M(q)) = M(-q) O^-1. The skeleton is what pinocchio's model or a DH table says;
parameterisations (models.structures) turn it into named parameters.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import transforms as tf


class ChainError(ValueError):
    """A robot description, frame or joint that does not make a serial chain."""


@dataclass(frozen=True)
class JointSpec:
    name: str
    kind: str  # "R" revolute or "P" prismatic
    axis: tuple  # unit axis in the joint frame, sign included for reversed joints
    lower: float
    upper: float
    reversed: bool = False
    pin_index: int = -1  # pinocchio joint id (-1 when not from pinocchio)
    limited: bool = True  # False: lower/upper are defaults (a continuous joint, a DH table without limits)

    def motion(self, q):
        a = self.axis
        if self.kind == "R":
            if a == (0.0, 0.0, 1.0):
                return tf.rz(q)
            if a == (1.0, 0.0, 0.0):
                return tf.rx(q)
            if a == (0.0, 1.0, 0.0):
                return tf.ry(q)
            return tf.axis_angle(a, q)
        return tf.trans(a[0] * q, a[1] * q, a[2] * q)


@dataclass(frozen=True)
class Skeleton:
    base_frame: str
    tool_frame: str
    joints: tuple  # n JointSpec
    constants: tuple = field(repr=False)  # n + 1 numpy 4x4
    source: str = ""
    notes: tuple = field(default=(), repr=False, compare=False)  # one-line notes of the loading (frame choices)

    @property
    def n(self) -> int:
        return len(self.joints)

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    def fk(self, q):
        """T_base_tool(q) (numeric or symbolic)."""
        T = self.constants[0]
        for i, j in enumerate(self.joints):
            T = tf.mul(T, j.motion(q[i]), self.constants[i + 1])
        return T

    def axes_at_zero(self):
        """Joint axes at q = 0 in the base frame: list of (point [m], unit direction)."""
        out = []
        F = np.asarray(self.constants[0], float)
        for i, j in enumerate(self.joints):
            out.append((F[:3, 3].copy(), F[:3, :3] @ np.asarray(j.axis)))
            F = F @ np.asarray(self.constants[i + 1])
        return out

    @property
    def limits(self):
        return np.array([[j.lower for j in self.joints], [j.upper for j in self.joints]])

    @property
    def n_revolute(self) -> int:
        return sum(j.kind == "R" for j in self.joints)

    @property
    def n_prismatic(self) -> int:
        return sum(j.kind == "P" for j in self.joints)


def _clean_axis(v):
    v = np.asarray(v, float)
    v = v / np.linalg.norm(v)
    v = np.where(np.abs(v) < 1e-14, 0.0, v)
    for k in range(3):  # exact unit axes keep the symbolic expressions small
        if abs(abs(v[k]) - 1) < 1e-14:
            e = np.zeros(3)
            e[k] = np.sign(v[k])
            return tuple(float(x) for x in e)
    return tuple(float(x) for x in v)


def _se3(M) -> np.ndarray:
    return np.asarray(M.homogeneous, dtype=float)


def frames_of(model) -> list[str]:
    return [f.name for f in model.frames]


# which of several frames of one name at one placement is taken: the link's (BODY) first, as the URDF exporter does
FRAME_PREFERENCE = ("BODY", "FIXED_JOINT", "JOINT", "OP_FRAME", "SENSOR")


def _frame_type(fr) -> str:
    t = fr.type
    return getattr(t, "name", str(t)).split(".")[-1]


def _fmt_placement(T) -> str:
    xyz = np.round(np.asarray(T[:3, 3], float), 6) + 0.0
    rpy = np.round(np.degrees(tf.rpy_from_matrix(T[:3, :3])), 3) + 0.0
    return f"xyz ({', '.join(f'{v:.6g}' for v in xyz)}) m rpy ({', '.join(f'{v:.6g}' for v in rpy)}) deg"


def find_frame(model, name: str, role: str = "") -> tuple[int, str | None]:
    """The id of the pinocchio frame called `name` and a one-line note (None when one frame has that name).

    Every frame lookup by name goes through here. Several frames of one name (a fixed joint and its child link named
    alike, common in vendor URDFs) that sit at one placement in every configuration are one frame to a user: the
    BODY frame (the link) is taken, else the first of FRAME_PREFERENCE, and the note says which. Frames of one name
    at different placements are a ChainError that lists them (type, parent joint, placement at q = 0)."""
    import pinocchio as pin

    what = f"{role} frame" if role else "frame"
    ids = [i for i, fr in enumerate(model.frames) if fr.name == name]
    if not ids:
        import difflib

        names = frames_of(model)
        near = difflib.get_close_matches(name, list(dict.fromkeys(names)), n=5, cutoff=0.4)
        raise ChainError(f"unknown {what} '{name}'" + (f"; did you mean: {', '.join(near)}" if near else "")
                         + f" ({len(names)} frames in the model)")
    if len(ids) == 1:
        return ids[0], None

    def parent(fr):
        return fr.parentJoint if hasattr(fr, "parentJoint") else fr.parent

    # world placements at q = 0 and at two seeded random configurations: equal in all = the same frame
    data = model.createData()
    rng = np.random.default_rng(0)
    q0 = pin.neutral(model)
    configs = [q0] + [pin.integrate(model, q0, rng.uniform(-1.0, 1.0, model.nv)) for _ in range(2)]
    world = []
    for q in configs:
        pin.framesForwardKinematics(model, data, q)
        world.append([np.asarray(data.oMf[i].homogeneous, float).copy() for i in ids])
    same = all(np.abs(W[k] - W[0]).max() < 1e-9 for W in world for k in range(len(ids)))
    types = [_frame_type(model.frames[i]) for i in ids]
    if not same:
        listed = "; ".join(f"{t} on joint '{model.names[parent(model.frames[i])]}' at {_fmt_placement(world[0][k])}"
                           for k, (i, t) in enumerate(zip(ids, types)))
        raise ChainError(f"{what} '{name}': {len(ids)} frames of the URDF have this name at different placements "
                         f"(at q = 0: {listed}); rename one of them in the URDF or choose another frame")
    rank = {t: r for r, t in enumerate(FRAME_PREFERENCE)}
    k = min(range(len(ids)), key=lambda k: (rank.get(types[k], len(rank)), k))
    return ids[k], (f"{what} '{name}': {len(ids)} frames have this name ({', '.join(types)}) at one placement; "
                    f"using the {types[k]} frame")


def skeleton_from_pinocchio(model, base_frame: str, tool_frame: str, source: str = "", warn=None) -> Skeleton:
    """Reduce a pinocchio Model (any tree) to the serial chain from `base_frame` to `tool_frame`.

    The path may go up the tree and down again; joints off the path are ignored. Frames are found by find_frame;
    its notes (which of several frames of one name was taken) go to `warn` (if given) and Skeleton.notes."""
    import pinocchio as pin

    notes = []
    ids = {}
    for role, f in (("base", base_frame), ("tool", tool_frame)):
        ids[role], note = find_frame(model, f, role)
        if note:
            notes.append(note)
            if warn is not None:
                warn(note)
    fb = model.frames[ids["base"]]
    ft = model.frames[ids["tool"]]
    jb = fb.parentJoint if hasattr(fb, "parentJoint") else fb.parent
    jt = ft.parentJoint if hasattr(ft, "parentJoint") else ft.parent

    def ancestors(j):
        out = []
        while j != 0:
            out.append(j)
            j = model.parents[j]
        return out  # from j up to (excluding) the universe

    up_b, up_t = ancestors(jb), ancestors(jt)
    common = [j for j in up_b if j in set(up_t)]
    c = common[0] if common else 0
    up = up_b[: up_b.index(c)] if c in up_b else up_b
    down = list(reversed(up_t[: up_t.index(c)] if c in up_t else up_t))

    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))

    def joint_spec(j, reversed_):
        jm = model.joints[j]
        if jm.nv != 1:
            raise ChainError(f"joint '{model.names[j]}' has {jm.nv} degrees of freedom; kinecal chains take "
                             "one-dof revolute or prismatic joints")
        S = np.asarray(data.joints[j].S).reshape(6, -1)[:, 0]
        lin, ang = S[:3], S[3:]
        if np.linalg.norm(ang) > 1e-9:
            kind, axis = "R", ang
        else:
            kind, axis = "P", lin
        if reversed_:
            axis = -axis
        iq = jm.idx_q
        limited = True
        if jm.nq == 2:  # unbounded revolute (cos, sin)
            lo, hi = -np.pi, np.pi
            limited = False
        else:
            lo, hi = float(model.lowerPositionLimit[iq]), float(model.upperPositionLimit[iq])
            if not np.isfinite(lo) or not np.isfinite(hi) or lo >= hi or abs(lo) > 1e10:
                lo, hi = (-np.pi, np.pi) if kind == "R" else (-1.0, 1.0)
                limited = False
        return JointSpec(model.names[j], kind, _clean_axis(axis), lo, hi, reversed_, j, limited)

    factors = [("C", tf.inv(_se3(fb.placement)))]
    joints = []
    for j in up:
        joints.append(joint_spec(j, True))
        factors += [("M", None), ("C", tf.inv(_se3(model.jointPlacements[j])))]
    for j in down:
        joints.append(joint_spec(j, False))
        factors += [("C", _se3(model.jointPlacements[j])), ("M", None)]
    factors.append(("C", _se3(ft.placement)))
    consts, acc = [], np.eye(4)
    for kind, T in factors:
        if kind == "C":
            acc = acc @ T
        else:
            consts.append(acc)
            acc = np.eye(4)
    consts.append(acc)
    if not joints:
        raise ChainError(f"no joint between frames '{base_frame}' and '{tool_frame}'")
    return Skeleton(base_frame, tool_frame, tuple(joints), tuple(consts), source, tuple(notes))


def dh_matrix(theta, d, a, alpha):
    """Paul's DH link transform A = Rz(theta) Tz(d) Tx(a) Rx(alpha) (000 eq 2.1)."""
    return tf.mul(tf.rz(theta), tf.tz(d), tf.tx(a), tf.rx(alpha))


def skeleton_from_dh(rows, names=None, kinds=None, limits=None, source="DH table", limited=None) -> Skeleton:
    """Skeleton of a DH chain: rows of (theta, d, a, alpha) [rad, m, m, rad]; joint i adds q_i to theta_i
    (revolute) or d_i (prismatic): A_i = Rz(theta_i + q) Tz(d_i) Tx(a_i) Rx(alpha_i) = M_i(q) A_i(0).
    `limited`: whether the limits are the robot's (default: when `limits` is given)."""
    rows = np.asarray(rows, float)
    n = len(rows)
    names = names or [f"joint{i + 1}" for i in range(n)]
    kinds = kinds or ["R"] * n
    joints, consts = [], [np.eye(4)]
    for i in range(n):
        lo, hi = (limits[i] if limits is not None else ((-np.pi, np.pi) if kinds[i] == "R" else (-1.0, 1.0)))
        joints.append(JointSpec(names[i], kinds[i], (0.0, 0.0, 1.0), float(lo), float(hi),
                                limited=(limits is not None) if limited is None else bool(limited)))
        consts.append(dh_matrix(*rows[i]))
    return Skeleton("base", names[-1], tuple(joints), tuple(consts), source)
