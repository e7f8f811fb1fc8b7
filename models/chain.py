"""Chain: a skeleton, a model structure and the base and tool frame blocks, with a named parameter vector.

    T_world_marker(q, p) = Base(base.*) * F(q, structure params) * Tool(tool.*)

where Base and Tool are placement transforms Trans(x, y, z) RPY(rx, ry, rz) (unknown world-to-base and
flange-to-measured-frame transforms, estimated with the kinematics) and F is the structure's forward kinematics
from the chain's base frame to its tool (flange) frame. Further measured points of the same rigid body (markers
2, 3, ...) have blocks ``tool2.*``, ``tool3.*``. The symbolic forward kinematics is a CasADi Function built once.

Joint compliance under gravity (optional, chains from pinocchio models with inertias): for each compliant joint
i, the joint actually sits at q_i + k_i tau_i(q), where tau_i is the gravity torque [N m] (force [N] for a
prismatic joint) of the nominal model at the commanded q (pinocchio's generalized gravity) and k_i the compliance
``<joint>.k`` [rad/(N m) or m/N]. tau is a per-row input computed once from the data, so the NLP stays a least
squares in the parameters.

Joint-level models (optional, 003 eq 1-2, models.joint_models): for each modelled joint the controller's value q_i
becomes theta_i = scale_i q_i + offset_i [+ ecc_sin_i sin(f_i q_i) + ecc_cos_i cos(f_i q_i)] before the joint
moves (and before the compliance term k_i tau_i is added). Parameters ``<joint>.scale``, ``<joint>.offset``,
``<joint>.ecc_sin``, ``<joint>.ecc_cos``, ``<joint>.ecc_freq``; at their nominal values theta_i = q_i.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from . import transforms as tf
from .joint_models import parse_joint_models
from .params import Param, ParamVector
from .skeleton import ChainError, Skeleton
from .structures import get_model, placement_params, placement_transform


def marker_block(m: int) -> str:
    return "tool" if m == 1 else f"tool{m}"


class Chain:
    """A serial chain ready to calibrate. ``params`` is the full named vector; ``fk(q, p)`` evaluates it."""

    def __init__(self, skeleton: Skeleton, model: str = "placement", markers=(1,), base_nominal=None,
                 tool_nominal=None, name: str = "", pin_model=None, compliance=(), joint_models=()):
        self.skeleton = skeleton
        self.model = model
        self.name = name or skeleton.source
        self.markers = tuple(int(m) for m in markers)
        if not self.markers or len(set(self.markers)) != len(self.markers) or min(self.markers) < 1:
            raise ChainError(f"markers must be distinct positive integers, got {markers}")
        self.structure = get_model(model)(skeleton)
        params = placement_params("base", base_nominal if base_nominal is not None else np.zeros(6))
        params += list(self.structure.params)
        self.pin_model = pin_model
        names = skeleton.joint_names
        for j in compliance:
            if j not in names:
                raise ChainError(f"compliance: '{j}' is not a joint of the chain ({', '.join(names)})")
        if compliance and pin_model is None:
            raise ChainError("joint compliance needs a chain built from a pinocchio model (URDF or robot name)")
        self.compliant = tuple(names.index(j) for j in names if j in compliance)
        for i in self.compliant:
            jt = skeleton.joints[i]
            params.append(Param(f"{jt.name}.k", 0.0, "rad/(N m)" if jt.kind == "R" else "m/N"))
        self.joint_models = parse_joint_models(joint_models, names)
        for jm in self.joint_models:
            params += jm.params(skeleton.joints[names.index(jm.joint)].kind)
        for k, m in enumerate(self.markers):
            nom = tool_nominal if (k == 0 and tool_nominal is not None) else np.zeros(6)
            params += placement_params(marker_block(m), nom)
        self.params = ParamVector(params)
        self._build()

    # -- symbolic ----------------------------------------------------------------------------------
    @property
    def n_inputs(self) -> int:
        """Per-row inputs of the symbolic kinematics: the joints, then one gravity torque per compliant joint."""
        return self.n_joints + len(self.compliant)

    def symbolic_fk(self, q, p, marker: int | None = None):
        """T_world_marker as an expression of the symbols (or values) q (n_inputs: joints, then gravity torques
        of the compliant joints) and p (len(params))."""
        idx = {n: i for i, n in enumerate(self.params.names)}

        def P(name):
            return p[idx[name]]

        if self.compliant or self.joint_models:
            qe = [q[i] for i in range(self.n_joints)]
            names = self.joint_names
            for jm in self.joint_models:
                i = names.index(jm.joint)
                qe[i] = jm.apply(qe[i], P)
            for c, i in enumerate(self.compliant):
                qe[i] = qe[i] + P(self.skeleton.joints[i].name + ".k") * q[self.n_joints + c]
            q = qe

        m = self.markers[0] if marker is None else marker
        T = tf.mul(placement_transform(P, "base"), self.structure.fk(q, P), placement_transform(P, marker_block(m)))
        return T

    def _build(self):
        q = ca.SX.sym("q", self.n_inputs)
        p = ca.SX.sym("p", len(self.params))
        self._fk = ca.Function("fk", [q, p], [self.symbolic_fk(q, p)], ["q", "p"], ["T"])
        pts = [self.symbolic_fk(q, p, m)[:3, 3] for m in self.markers]
        self._points = ca.Function("points", [q, p], [ca.horzcat(*pts)], ["q", "p"], ["P"])

    @property
    def fingerprint(self) -> str:
        """A hash of the chain's symbolic kinematics and parameter names: equal for chains of equal structure
        (caches of functions built from a chain are keyed by it, never by id())."""
        fp = getattr(self, "_fingerprint", None)
        if fp is None:
            from .common import fingerprint

            fp = self._fingerprint = fingerprint(self._fk, self._points, tuple(self.params.names), self.markers,
                                                 self.n_inputs)
        return fp

    # -- numeric -----------------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return self.skeleton.n

    @property
    def joint_names(self) -> list[str]:
        return self.skeleton.joint_names

    def _p(self, p):
        if p is None:
            return self.params.nominal
        if isinstance(p, dict):
            return self.params.vector(p)
        return p

    def gravity_torques(self, Q) -> np.ndarray:
        """Gravity torques [N m] (forces [N]) of the compliant joints at each row of Q (N x n), nominal model."""
        Q = np.atleast_2d(np.asarray(Q, float))
        if not self.compliant:
            return np.zeros((len(Q), 0))
        import pinocchio as pin

        from .robots import pinocchio_configuration

        pm = self.pin_model
        d = pm.createData()
        out = np.zeros((len(Q), len(self.compliant)))
        for r, q in enumerate(Q):
            g = pin.computeGeneralizedGravity(pm, d, pinocchio_configuration(pm, self, q))
            for c, i in enumerate(self.compliant):
                out[r, c] = g[pm.joints[self.skeleton.joints[i].pin_index].idx_v]
        return out

    def inputs(self, Q) -> np.ndarray:
        """Per-row inputs of the symbolic kinematics: Q with the gravity torques appended (N x n_inputs)."""
        Q = np.atleast_2d(np.asarray(Q, float))
        return np.hstack([Q, self.gravity_torques(Q)]) if self.compliant else Q

    def fk(self, q, p=None):
        """T_world_marker1 (4x4 numpy array for numeric input, CasADi expression for symbolic)."""
        p = self._p(p)
        if tf.is_symbolic(q, p):
            return self._fk(q, p)
        return np.asarray(self._fk(self.inputs(q)[0], np.asarray(p, float)))

    def fk_many(self, Q, p=None) -> np.ndarray:
        """Poses for each row of Q (N x n): array N x 4 x 4."""
        Q = self.inputs(Q)
        p = np.asarray(self._p(p), float)
        out = self._rows_eval("fk", Q, p, 4)
        return out.reshape(4, len(Q), 4).transpose(1, 0, 2)

    def __getstate__(self):
        # the mapped (possibly compiled, process-local) kinematics are a cache: a copy in another process rebuilds it
        state = self.__dict__.copy()
        state.pop("_maps", None)
        return state

    COMPILE_ROWS = 2000  # from this many rows the kinematics are evaluated by compiled code (models.codegen)

    MAP_ROWS = 1024  # more rows than this are evaluated in blocks of this many (_rows_eval)

    def _mapped(self, which, n, compile=None):
        """self._fk or self._points mapped over n rows, built once per n (cross-validation asks for the same few
        fold sizes hundreds of times). Compiled when `compile` (default: from COMPILE_ROWS rows on; cached on disk
        by its structure; CasADi's virtual machine costs ~20 us a row, 0.4 s per call at 20000 rows)."""
        from .common import BoundedCache

        cache = self.__dict__.setdefault("_maps", BoundedCache(16))
        compile = n >= self.COMPILE_ROWS if compile is None else bool(compile)

        def build():
            f = self._fk if which == "fk" else self._points
            if compile:
                from .codegen import compiled

                f = cache.get_or_build((which, "compiled"), lambda: compiled(f)[0])
            return f.map(f"{which}_{n}", "serial", n, [1], [])  # p shared by the rows, not repeated

        return cache.get_or_build((which, n, compile), build)

    def _rows_eval(self, which, Q, p, rows):
        """The mapped kinematics over the rows of Q as one (rows x cols) array: up to MAP_ROWS rows in one call,
        more in blocks of MAP_ROWS and a last block of the rest (building a map costs time in proportion to its
        rows, ~0.1-0.25 s at 20000; each row's numbers do not depend on the block it is evaluated in)."""
        N = len(Q)
        compile = N >= self.COMPILE_ROWS
        if N <= self.MAP_ROWS:
            return _call_dense(self._mapped(which, N, compile), Q, p, rows)
        C = self.MAP_ROWS
        parts = [_call_dense(self._mapped(which, min(C, N - lo), compile), Q[lo:lo + C], p, rows)
                 for lo in range(0, N, C)]
        return np.hstack(parts)  # C-ordered, as one call's result

    def points_many(self, Q, p=None) -> np.ndarray:
        """Marker positions for each row of Q: array N x K x 3 (K markers)."""
        Q = self.inputs(Q)
        p = np.asarray(self._p(p), float)
        K = len(self.markers)
        out = self._rows_eval("points", Q, p, 3)
        return out.reshape(3, len(Q), K).transpose(1, 2, 0)

    def with_structure(self, model: str) -> "Chain":
        """The same robot with another model structure (frames and markers kept)."""
        b = [self.params[f"base.{c}"].nominal for c in ("x", "y", "z", "rx", "ry", "rz")]
        t = [self.params[f"{marker_block(self.markers[0])}.{c}"].nominal for c in ("x", "y", "z", "rx", "ry", "rz")]
        return Chain(self.skeleton, model, self.markers, b, t, self.name, self.pin_model,
                     [self.skeleton.joints[i].name for i in self.compliant], self.joint_models)

    def with_joint_models(self, joint_models) -> "Chain":
        """The same robot and structure with joint-level models (see models.joint_models) on the given joints."""
        b = [self.params[f"base.{c}"].nominal for c in ("x", "y", "z", "rx", "ry", "rz")]
        t = [self.params[f"{marker_block(self.markers[0])}.{c}"].nominal for c in ("x", "y", "z", "rx", "ry", "rz")]
        return Chain(self.skeleton, self.model, self.markers, b, t, self.name, self.pin_model,
                     [self.skeleton.joints[i].name for i in self.compliant], joint_models)

    def __repr__(self):
        return (f"Chain({self.name!r}, {self.skeleton.base_frame} -> {self.skeleton.tool_frame}, "
                f"{self.n_joints} joints, model={self.model}, {len(self.params)} parameters)")


def _call_dense(F, Q, p, rows):
    """F(Q', p) as a (rows x cols) numpy array, F a mapped kinematics Function (inputs: the joints' matrix, the
    parameter vector). Dense inputs and output: evaluated into a numpy buffer (no DM in between: the DM result and
    its conversion cost ~5x the evaluation at 20000 rows); otherwise the plain call. The same numbers either way.
    Q must be (F's rows x F's inputs per row) and p hold F's parameter count: the buffer would read past a short one
    and misread a wide or long one (wrong poses, no error), so the sizes are checked first (ChainError)."""
    Q = np.asarray(Q)
    n_in, n_rows, n_p = F.size1_in(0), F.size2_in(0), F.nnz_in(1)
    if Q.ndim != 2 or Q.shape != (n_rows, n_in):
        raise ChainError(f"joint rows: expected {n_rows} x {n_in} (rows x inputs per row), got "
                         f"{' x '.join(map(str, Q.shape))}")
    if np.size(p) != n_p:
        raise ChainError(f"parameter vector: expected {n_p} values, got {np.size(p)}")
    if not (len(Q) and F.size1_out(0) == rows and F.sparsity_out(0).is_dense() and F.sparsity_in(0).is_dense()
            and F.sparsity_in(1).is_dense()):
        return np.asarray(F(Q.T, p))
    # a C-ordered (N x n) array is the column-major (n x N) matrix F reads; its (rows x cols) column-major output
    # is the C-ordered (cols x rows) array `out`
    Qc = np.ascontiguousarray(Q, dtype=float)
    pc = np.ascontiguousarray(p, dtype=float).ravel()
    out = np.empty((F.size2_out(0), rows))
    buf, ev = F.buffer()
    buf.set_arg(0, memoryview(Qc))
    buf.set_arg(1, memoryview(pc))
    buf.set_res(0, memoryview(out))
    ev()
    # C-ordered like the DM's numpy conversion: the callers' reductions (numpy's pairwise sums follow the memory
    # layout) then give the same bits
    return np.ascontiguousarray(out.T)


# -- the whole tree at the nominal geometry (collision geometry hangs on every link, not only the chain's) -------
def tree_placements(chain, q) -> list:
    """oMi of every joint of the chain's pinocchio model at the NOMINAL geometry (4 x 4 CasADi expressions of the
    chain's joint values q; what collision geometry hangs on, branches off the chain included),
    joint 0 the world: the joint placements times exp(S q_j) for the chain's joints (1-dof revolute or prismatic,
    S their motion subspace), the neutral configuration's relative placement for the others."""
    import pinocchio as pin

    pm = chain.pin_model
    data = pm.createData()
    pin.forwardKinematics(pm, data, pin.neutral(pm))
    ours = {j.pin_index: k for k, j in enumerate(chain.skeleton.joints)}
    out = [ca.DM(np.eye(4))]
    for i in range(1, pm.njoints):
        parent = out[pm.parents[i]]
        if i not in ours:
            rel = data.oMi[pm.parents[i]].inverse() * data.oMi[i]  # neutral: the motion there is fixed
            out.append(parent @ ca.DM(rel.homogeneous))
            continue
        jm = pm.joints[i]
        jd = jm.createData()
        jm.calc(jd, pin.neutral(pm)[jm.idx_q:jm.idx_q + jm.nq])
        S = np.asarray(jd.S, float).reshape(6, -1)
        if jm.nv != 1 or S.shape != (6, 1):
            raise ChainError(f"joint '{pm.names[i]}': {jm.shortname()} is not a 1-dof joint")
        lin, ang = S[:3, 0], S[3:, 0]
        qj = q[ours[i]]
        if np.linalg.norm(lin) < 1e-12 and abs(np.linalg.norm(ang) - 1) < 1e-12:
            motion = tf.axis_angle(tuple(ang), qj)
        elif np.linalg.norm(ang) < 1e-12 and abs(np.linalg.norm(lin) - 1) < 1e-12:
            motion = tf.trans(*(float(v) * qj for v in lin))
        else:
            raise ChainError(f"joint '{pm.names[i]}': {jm.shortname()} is neither a revolute nor a prismatic joint "
                             f"(motion subspace {S.ravel().tolist()})")
        out.append(parent @ ca.DM(pm.jointPlacements[i].homogeneous) @ motion)
    return out
