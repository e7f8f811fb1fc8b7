"""Closed-chain mechanisms: a tree of bodies and joints, measured and passive joints, and loop closures.

A mechanism is a spanning tree of rigid bodies rooted at one body (the world). Every joint connects a parent body
to a child body:

    T_world_child = T_world_parent  O_1 O_2 ... O_k  M(q)

where O_i are constant elementary transforms (``tx ty tz`` [m], ``rx ry rz`` [rad]) whose values are numbers or
names of calibration parameters, and M(q) is the joint motion (``revolute``: rotation by q about the joint's local
axis; ``prismatic``: translation by q along it; ``fixed``: identity, no variable). A joint is *measured* (its
value is in the data) or *passive* (unknown per measurement, determined by the loops). Frames are attached to
bodies by a list of constant transforms the same way; measurements read frames (the position [m] or the pose).

A loop closure cuts a kinematic loop of the mechanism: two frames, on the two sides of the cut, must coincide.
With T_ab = T_world_a^-1 T_world_b its residual is

    spatial (6): (p_ab, log R_ab)                       p in m, rotation vector in rad
    planar  (3): (p_ab[u], p_ab[v], angle of R_ab about w)  for plane 'xy' (u, v, w) = (x, y, z); 'yz'; 'zx'

A planar loop written as spatial has 3 redundant equations; the closed_loop problem detects and drops them.

Build from Python (``Mechanism(params, bodies, joints, frames, loops, measurements)``) or from TOML
(``Mechanism.from_toml(path)`` / ``from_dict``; ``to_toml`` writes the same schema back). TOML schema:

    name = "five_bar"                 # optional
    root = "ground"                   # the world body
    bodies = ["ground", "link1", ...] # every body, root included

    [[param]]                         # calibration constants
    name = "link1.length"             # unique
    value = 4.0
    unit = "m"                        # "m" or "rad"
    free = true                       # optional, default true

    [[joint]]
    name = "q1"                       # unique; measured joints are the data columns of that name
    type = "revolute"                 # revolute | prismatic | fixed
    parent = "base"
    child = "link1"
    axis = "z"                        # x | y | z (local axis of the joint frame), default z
    measured = true                   # default false (passive)
    origin = [["tx", "link0.length"], ["rz", 3.141592653589793]]   # [op, number or param name], optional

    [[frame]]
    name = "tip"
    body = "link2"
    origin = [["tx", "tip.offset"]]

    [[loop]]
    name = "five_bar"
    a = "j1"                          # frame on one side of the cut
    b = "j1_closure"                  # frame on the other side
    type = "planar"                   # planar | spatial
    plane = "xy"                      # planar only: the plane of the loop in frame a (xy | yz | zx)

    [[measurement]]
    name = "P"
    frame = "tip"
    kind = "position"                 # position (3: P.x P.y P.z) | pose (6: + rotation vector P.rx P.ry P.rz)

Errors (``MechanismError``, a ValueError) name the culprit: an unknown body, joint, frame or parameter, a body with
two parents, a cycle in the tree, a passive joint that no loop constrains. ``LoopClosureError`` (a MechanismError)
names the loop that cannot close for a measurement.
"""
from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import transforms as tf
from .params import Param, ParamVector

OPS = {"tx": tf.tx, "ty": tf.ty, "tz": tf.tz, "rx": tf.rx, "ry": tf.ry, "rz": tf.rz}
JOINT_TYPES = ("revolute", "prismatic", "fixed")
AXES = {"x": 0, "y": 1, "z": 2}
PLANES = {"xy": (0, 1, 2), "yz": (1, 2, 0), "zx": (2, 0, 1)}
SPATIAL_COMPONENTS = ("x", "y", "z", "rx", "ry", "rz")


class MechanismError(ValueError):
    """A mechanism description that does not make a tree with closable loops; the message names the culprit."""


class LoopClosureError(MechanismError):
    """A loop that cannot be closed by its passive joints for some measurement."""


@dataclass(frozen=True)
class JointDef:
    name: str
    type: str
    parent: str
    child: str
    axis: str = "z"
    measured: bool = False
    origin: tuple = ()  # ((op, number | param name), ...)


@dataclass(frozen=True)
class FrameDef:
    name: str
    body: str
    origin: tuple = ()


@dataclass(frozen=True)
class LoopDef:
    name: str
    a: str
    b: str
    type: str = "spatial"
    plane: str = "xy"

    @property
    def components(self) -> tuple:
        if self.type == "spatial":
            return SPATIAL_COMPONENTS
        u, v, w = PLANES[self.plane]
        return ("xyz"[u], "xyz"[v], "r" + "xyz"[w])


@dataclass(frozen=True)
class MeasurementDef:
    name: str
    frame: str
    kind: str = "position"

    @property
    def components(self) -> tuple:
        c = ("x", "y", "z") if self.kind == "position" else SPATIAL_COMPONENTS
        return tuple(f"{self.name}.{k}" for k in c)


def _ops(origin, where):
    out = []
    for item in origin or ():
        if len(item) != 2 or item[0] not in OPS:
            raise MechanismError(f"{where}: origin entry {item!r} is not [op, value] with op one of {sorted(OPS)}")
        v = item[1]
        out.append((str(item[0]), v if isinstance(v, str) else float(v)))
    return tuple(out)


class Mechanism:
    """A closed-chain mechanism (see the module docstring for the model and the TOML schema)."""

    def __init__(self, params, bodies, joints, frames, loops, measurements, root=None, name="mechanism"):
        self.name = name
        self.params = params if isinstance(params, ParamVector) else ParamVector(params)
        self.bodies = tuple(bodies)
        self.root = root or self.bodies[0]
        self.joints = tuple(joints)
        self.frames = {f.name: f for f in frames}
        self.loops = tuple(loops)
        self.measurements = tuple(measurements)
        self._validate()

    # -- validation -------------------------------------------------------------------------------
    def _check_ops(self, origin, where):
        for op, v in origin:
            if op not in OPS:
                raise MechanismError(f"{where}: unknown origin op '{op}' (ops: {', '.join(sorted(OPS))})")
            if isinstance(v, str) and v not in self.params:
                raise MechanismError(f"{where}: unknown parameter '{v}' in origin ({op})")

    def _validate(self):
        if len(set(self.bodies)) != len(self.bodies):
            raise MechanismError(f"mechanism '{self.name}': a body is listed twice in {self.bodies}")
        if self.root not in self.bodies:
            raise MechanismError(f"mechanism '{self.name}': root body '{self.root}' is not in bodies")
        names = [j.name for j in self.joints]
        for n in set(names):
            if names.count(n) > 1:
                raise MechanismError(f"duplicate joint name '{n}'")
        self.parent_joint = {}
        for j in self.joints:
            if j.type not in JOINT_TYPES:
                raise MechanismError(f"joint '{j.name}': type '{j.type}' is not one of {JOINT_TYPES}")
            if j.axis not in AXES:
                raise MechanismError(f"joint '{j.name}': axis '{j.axis}' is not x, y or z")
            for role, b in (("parent", j.parent), ("child", j.child)):
                if b not in self.bodies:
                    raise MechanismError(f"joint '{j.name}': unknown {role} body '{b}'")
            if j.child == self.root:
                raise MechanismError(f"joint '{j.name}': the root body '{self.root}' cannot be a child")
            if j.child in self.parent_joint:
                raise MechanismError(f"body '{j.child}' has two parent joints ('{self.parent_joint[j.child].name}' "
                                     f"and '{j.name}'): close the loop with a [[loop]] instead")
            if j.type == "fixed" and j.measured:
                raise MechanismError(f"joint '{j.name}' is fixed and cannot be measured")
            self._check_ops(j.origin, f"joint '{j.name}'")
            self.parent_joint[j.child] = j
        for b in self.bodies:  # every body reaches the root without a cycle
            seen, cur = set(), b
            while cur != self.root:
                if cur in seen:
                    raise MechanismError(f"the joints form a cycle through body '{cur}': use a [[loop]] for a loop")
                seen.add(cur)
                if cur not in self.parent_joint:
                    raise MechanismError(f"body '{cur}' is not connected to the root '{self.root}'")
                cur = self.parent_joint[cur].parent
        for f in self.frames.values():
            if f.body not in self.bodies:
                raise MechanismError(f"frame '{f.name}': unknown body '{f.body}'")
            self._check_ops(f.origin, f"frame '{f.name}'")
        for L in self.loops:
            for side in (L.a, L.b):
                if side not in self.frames:
                    raise MechanismError(f"loop '{L.name}': unknown frame '{side}' (frames: {sorted(self.frames)})")
            if L.type not in ("spatial", "planar"):
                raise MechanismError(f"loop '{L.name}': type '{L.type}' is not spatial or planar")
            if L.type == "planar" and L.plane not in PLANES:
                raise MechanismError(f"loop '{L.name}': plane '{L.plane}' is not one of {sorted(PLANES)}")
            if not any(not j.measured and j.type != "fixed" for j in self.loop_joints(L)):
                raise MechanismError(f"loop '{L.name}' has no passive joint: it cannot close for varying data")
        for m in self.measurements:
            if m.frame not in self.frames:
                raise MechanismError(f"measurement '{m.name}': unknown frame '{m.frame}'")
            if m.kind not in ("position", "pose"):
                raise MechanismError(f"measurement '{m.name}': kind '{m.kind}' is not position or pose")
        in_loops = {j.name for L in self.loops for j in self.loop_joints(L)}
        for j in self.passive:
            if j.name not in in_loops:
                raise MechanismError(f"passive joint '{j.name}' is in no loop: nothing determines its value")

    # -- structure --------------------------------------------------------------------------------
    @property
    def measured(self) -> list:
        return [j for j in self.joints if j.measured]

    @property
    def passive(self) -> list:
        return [j for j in self.joints if not j.measured and j.type != "fixed"]

    @property
    def measured_names(self) -> list[str]:
        return [j.name for j in self.measured]

    @property
    def passive_names(self) -> list[str]:
        return [j.name for j in self.passive]

    @property
    def measurement_names(self) -> list[str]:
        return [c for m in self.measurements for c in m.components]

    def joint(self, name) -> JointDef:
        for j in self.joints:
            if j.name == name:
                return j
        raise MechanismError(f"unknown joint '{name}' (joints: {', '.join(j.name for j in self.joints)})")

    def path_to_root(self, body) -> list:
        out, cur = [], body
        while cur != self.root:
            j = self.parent_joint[cur]
            out.append(j)
            cur = j.parent
        return out

    def loop_joints(self, loop: LoopDef) -> list:
        """Joints on the loop: the tree paths from both frames' bodies up to their common ancestor."""
        pa = self.path_to_root(self.frames[loop.a].body)
        pb = self.path_to_root(self.frames[loop.b].body)
        common = {j.name for j in pa} & {j.name for j in pb}
        return [j for j in pa + pb if j.name not in common]

    # -- kinematics (numeric or CasADi) -------------------------------------------------------------
    def _value(self, v, P):
        return P[self.params.index(v)] if isinstance(v, str) else v

    def _const(self, origin, P, like):
        T = tf.eye4(*like)
        for op, v in origin:
            T = tf.mul(T, OPS[op](self._value(v, P)))
        return T

    def body_transforms(self, qm, qa, P) -> dict:
        """World transform of every body for measured joint values qm, passive values qa (in the order of
        ``measured_names``/``passive_names``) and the parameter vector P. Numeric or CasADi."""
        like = [x for x in (qm, qa, P) if tf.is_symbolic(x)]
        val = {j.name: qm[i] for i, j in enumerate(self.measured)}
        val.update({j.name: qa[i] for i, j in enumerate(self.passive)})
        T = {self.root: tf.eye4(*like)}

        def world(body):
            if body not in T:
                j = self.parent_joint[body]
                M = tf.mul(world(j.parent), self._const(j.origin, P, like))
                if j.type == "revolute":
                    M = tf.mul(M, OPS["r" + j.axis](val[j.name]))
                elif j.type == "prismatic":
                    M = tf.mul(M, OPS["t" + j.axis](val[j.name]))
                T[body] = M
            return T[body]

        for b in self.bodies:
            world(b)
        return T

    def frame_transform(self, name, qm, qa, P, bodies=None):
        f = self.frames[name]
        bodies = bodies or self.body_transforms(qm, qa, P)
        like = [x for x in (qm, qa, P) if tf.is_symbolic(x)]
        return tf.mul(bodies[f.body], self._const(f.origin, P, like))

    def closure(self, qm, qa, P, bodies=None):
        """All loops' closure residuals stacked (spatial: 6, planar: 3 each), zero when every loop is closed."""
        bodies = bodies or self.body_transforms(qm, qa, P)
        parts = []
        for L in self.loops:
            Tab = tf.mul(tf.inv(self.frame_transform(L.a, qm, qa, P, bodies)),
                         self.frame_transform(L.b, qm, qa, P, bodies))
            sym = tf.is_symbolic(Tab)
            if L.type == "spatial":
                rv = tf.rotation_log(Tab[:3, :3])
                parts += [Tab[0, 3], Tab[1, 3], Tab[2, 3], rv[0], rv[1], rv[2]]
            else:
                u, v, w = PLANES[L.plane]
                ang = (ca.atan2 if sym else np.arctan2)(Tab[v, u], Tab[u, u])
                parts += [Tab[u, 3], Tab[v, 3], ang]
        if any(tf.is_symbolic(p) for p in parts):
            return ca.vertcat(*parts)
        return np.array(parts, float)

    @property
    def closure_names(self) -> list[tuple[str, str]]:
        return [(L.name, c) for L in self.loops for c in L.components]

    def measure(self, qm, qa, P, bodies=None):
        """Predicted measurements stacked (``measurement_names``): frame positions [m] (+ rotation vectors)."""
        bodies = bodies or self.body_transforms(qm, qa, P)
        parts = []
        for m in self.measurements:
            T = self.frame_transform(m.frame, qm, qa, P, bodies)
            parts += [T[0, 3], T[1, 3], T[2, 3]]
            if m.kind == "pose":
                rv = tf.rotation_log(T[:3, :3])
                parts += [rv[0], rv[1], rv[2]]
        if any(tf.is_symbolic(p) for p in parts):
            return ca.vertcat(*parts)
        return np.array(parts, float)

    def functions(self):
        """CasADi SX Functions of one measurement: closure(qa, qm, P) -> c, measure(qa, qm, P) -> y."""
        if not hasattr(self, "_functions"):
            qa = ca.SX.sym("qa", len(self.passive))
            qm = ca.SX.sym("qm", len(self.measured))
            P = ca.SX.sym("P", len(self.params))
            B = self.body_transforms(qm, qa, P)
            c = self.closure(qm, qa, P, B)
            y = self.measure(qm, qa, P, B)
            self._functions = (ca.Function("closure", [qa, qm, P], [c], ["qa", "qm", "P"], ["c"]),
                               ca.Function("measure", [qa, qm, P], [y], ["qa", "qm", "P"], ["y"]),
                               ca.Function("closure_jac", [qa, qm, P], [c, ca.jacobian(c, qa)]))
        return self._functions

    # -- numeric loop closing -----------------------------------------------------------------------
    def close(self, Qm, P, A0, rows=None, max_iter=60, tol=1e-12):
        """Solve every loop for the passive joints, all measurements at once (damped Gauss-Newton from A0).

        Qm: (N, n_measured), A0: (N, n_passive) starts, P: parameter vector. Returns (A, closure residual norm per
        row). ``rows`` restricts the closure to a subset of the stacked components (a reduced, square system)."""
        _, _, cj = self.functions()
        Qm, A = np.atleast_2d(np.asarray(Qm, float)), np.atleast_2d(np.array(A0, float))
        N = len(Qm)
        F = cj.map(N)
        sel = slice(None) if rows is None else list(rows)
        mu = 1e-9
        for _ in range(max_iter):
            c, J = F(A.T, Qm.T, np.asarray(P, float))
            c = np.asarray(c).T.reshape(N, -1)[:, sel]
            # the mapped Jacobian is (n_closure, N * n_passive): N blocks of columns, one per row
            J = np.asarray(J).reshape(-1, N, len(self.passive)).transpose(1, 0, 2)[:, sel, :]
            if np.max(np.abs(c)) < tol:
                break
            JT = np.transpose(J, (0, 2, 1))
            H = JT @ J + mu * np.eye(J.shape[2])
            step = np.linalg.solve(H, -(JT @ c[..., None]))[..., 0]
            step = np.clip(step, -0.5, 0.5)  # a trust region of half a radian keeps rows on their branch
            A = A + step
        c = np.asarray(F(A.T, Qm.T, np.asarray(P, float))[0]).T.reshape(N, -1)[:, sel]
        return A, np.linalg.norm(c, axis=1)

    def check_closable(self, Qm, P, A0_list, tol=1e-8):
        """Close every row from the given starts; raise LoopClosureError naming the loop and the row when no start
        closes it. Returns the closures found: list over starts of (A, residual norms)."""
        sols = [self.close(Qm, P, A0) for A0 in A0_list]
        best = np.min(np.stack([r for _, r in sols]), axis=0)
        bad = np.flatnonzero(best > tol)
        if bad.size:
            k = int(bad[np.argmax(best[bad])])
            i = int(np.argmin([r[k] for _, r in sols]))
            c = self.closure(np.atleast_2d(Qm)[k], sols[i][0][k], np.asarray(P, float))
            names = self.closure_names
            worst = int(np.argmax(np.abs(c)))
            lname = names[worst][0]
            raise LoopClosureError(
                f"loop '{lname}' cannot close for measurement row {k} (0-based; {len(bad)} rows fail): the passive joints "
                f"{', '.join(j.name for j in self.loop_joints(self._loop(lname)) if not j.measured)} leave a closure "
                f"residual of {best[k]:.3g} (largest: component {names[worst][1]} = {c[worst]:.3g}) from "
                f"{len(A0_list)} starts; check the loop's lengths and the measured joint values")
        return sols

    def _loop(self, name):
        return next(L for L in self.loops if L.name == name)

    # -- text form ------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d):
        try:
            params = [Param(p["name"], float(p["value"]), p.get("unit", "m"), bool(p.get("free", True)))
                      for p in d.get("param", [])]
            joints = [JointDef(j["name"], j.get("type", "revolute"), j["parent"], j["child"], j.get("axis", "z"),
                               bool(j.get("measured", False)), _ops(j.get("origin"), f"joint '{j['name']}'"))
                      for j in d.get("joint", [])]
            frames = [FrameDef(f["name"], f["body"], _ops(f.get("origin"), f"frame '{f['name']}'"))
                      for f in d.get("frame", [])]
            loops = [LoopDef(L["name"], L["a"], L["b"], L.get("type", "spatial"), L.get("plane", "xy"))
                     for L in d.get("loop", [])]
            meas = [MeasurementDef(m["name"], m["frame"], m.get("kind", "position")) for m in d.get("measurement", [])]
            bodies = d["bodies"]
        except KeyError as e:
            raise MechanismError(f"mechanism description: missing key {e}") from None
        return cls(params, bodies, joints, frames, loops, meas, root=d.get("root"), name=d.get("name", "mechanism"))

    @classmethod
    def from_toml(cls, path):
        if not os.path.isfile(path):
            raise MechanismError(f"mechanism file not found: {path}")
        with open(path, "rb") as fh:
            try:
                d = tomllib.load(fh)
            except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
                raise MechanismError(f"{path}: not valid TOML ({e})") from None
        return cls.from_dict(d)

    def to_dict(self) -> dict:
        return {"name": self.name, "root": self.root, "bodies": list(self.bodies),
                "param": [{"name": p.name, "value": p.nominal, "unit": p.unit, "free": p.free} for p in self.params],
                "joint": [{"name": j.name, "type": j.type, "parent": j.parent, "child": j.child, "axis": j.axis,
                           "measured": j.measured, "origin": [list(o) for o in j.origin]} for j in self.joints],
                "frame": [{"name": f.name, "body": f.body, "origin": [list(o) for o in f.origin]}
                          for f in self.frames.values()],
                "loop": [{"name": L.name, "a": L.a, "b": L.b, "type": L.type, "plane": L.plane} for L in self.loops],
                "measurement": [{"name": m.name, "frame": m.frame, "kind": m.kind} for m in self.measurements]}

    def to_toml(self, path=None) -> str:
        def val(v):
            if isinstance(v, bool):
                return "true" if v else "false"
            if isinstance(v, str):
                return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
            if isinstance(v, (list, tuple)):
                return "[" + ", ".join(val(x) for x in v) + "]"
            return repr(float(v))

        d = self.to_dict()
        lines = [f"name = {val(d['name'])}", f"root = {val(d['root'])}", f"bodies = {val(d['bodies'])}", ""]
        for key in ("param", "joint", "frame", "loop", "measurement"):
            for item in d[key]:
                lines.append(f"[[{key}]]")
                lines += [f"{k} = {val(v)}" for k, v in item.items()]
                lines.append("")
        text = "\n".join(lines)
        if path:
            with open(path, "w") as fh:
                fh.write(text)
        return text

    def with_nominal(self, values: dict) -> "Mechanism":
        """Same mechanism, other nominal parameter values ({name: value})."""
        params = [Param(p.name, float(values.get(p.name, p.nominal)), p.unit, p.free) for p in self.params]
        for n in values:
            self.params.index(n)
        return Mechanism(params, self.bodies, self.joints, self.frames.values(), self.loops, self.measurements,
                         self.root, self.name)
