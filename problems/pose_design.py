"""pose_design: choose the N joint configurations to measure so that the calibration is as accurate as possible.

For position measurements of the chain's markers at configurations q_1..q_N, the identification Jacobian of pose i
is J_i(q_i) = d p(q_i, x) / d x_id at the nominal parameters (3K x m, metres per parameter unit, over the m
identifiable parameters x_id), scaled by fixed column scales c (the RMS of each column per row over a reference set
of random poses, so criteria of different designs compare). The information matrix is

    M(Q) = sum_i  diag(1/c) J_i(q_i)' J_i(q_i) diag(1/c)

For pose (6D) measurements of the tool frame (``measure="pose"``), J_i is 6 x m: the position rows as above and the
rotation rows d log(R_i(x_nominal)' R_i(x)) / d x [rad per parameter unit, the residual of problems/open_chain_ls.py at
zero error] multiplied by w = sigma_pos / sigma_rot [m/rad], so that every row of J_i has the noise sd sigma_pos
and M(Q) is sigma_pos^2 times the Fisher information sum_i J_i' W J_i with W = diag(1/sigma_pos^2 (x3),
1/sigma_rot^2 (x3)). Only the ratio of the two sds shapes a pose design.

and the NLP over the N x n joint values is

    min_Q  -log det M(Q)   (criterion 'D')   or   trace M(Q)^-1   (criterion 'A')
    s.t.   lower_j <= q_ij <= upper_j                     (joint limits, shrunk by `margin` of the range)
           box_lo <= p(q_i, x_nominal) <= box_hi          (optional workspace box of the first marker, metres)
           q_i allowed by the cell                         (optional ``constraints``: collision-free, visible;
                                                            problems/pose_constraints.py)
           g_cell(q_i) >= 0                                (with constraints and ``nlp_constraints``: their smooth
                                                            approximation, problems/cell_nlp.py)

The per-pose term is one CasADi Function mapped over the N poses, so the graph does not grow with N. This module
states the problem: the design context ``PoseDesign`` (identifiable set and column scales of a reference set,
Jacobians, limits, box, random designs, the rank check) and the NLP ``pose_design(chain, Q0, options)``, a
``PoseDesignProblem`` whose ``answer(solution)`` is the designed N x n poses. How it is solved lives in
kinecal.solvers: Ipopt (limited-memory Hessian, the problem's hint) from one start, ``MultiStart`` from several, or
the discrete searches over a candidate set ``GreedySelection`` and ``ExchangeSelection`` (DETMAX), all in
solvers/pose_search.py. A rank-deficient start raises RankDeficientDesignError naming the parameters it cannot
identify, before any optimisation.

The cell's constraints are, first, a filter (coal's distances are neither CasADi expressions nor smooth):
``feasible(Q)`` says which configurations are allowed, random designs (and so the reference set, the starts and the
candidate sets) are rejection-sampled under it, the selectors only choose allowed candidates, and MultiStart repairs
the poses of the NLP's answer that the exact check refuses (solvers/pose_search.repair). Inside the NLP they enter
as smooth inequalities (problems/cell_nlp.py: spheres covering the links, loosened where they forbid allowed reference
poses; the sensor's cone and window), so the NLP's answer seldom needs a repair; the exact check stays the final
word. Without constraints nothing changes.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from kinecal.models.common import BoundedCache, fingerprint, frozen_array
from .identifiability import frozen_joints, identifiability
from .open_chain_ls import prediction_function, residual_function, structurally_absent
from .problem import NlpProblem
from .registry import register, register_example


class PoseDesignError(ValueError):
    """A pose-design input is invalid (unknown criterion or method, bad shape, bound outside the limits)."""


class RankDeficientDesignError(PoseDesignError):
    """The pose set cannot identify the parameters asked for; `unidentifiable` names them."""

    def __init__(self, message, unidentifiable=()):
        super().__init__(message)
        self.unidentifiable = tuple(unidentifiable)


CRITERIA = ("D", "A")
MEASURES = ("position", "pose")


@dataclass(frozen=True)
class PoseDesignOptions:
    criterion: str = "D"  # 'D' (max log det M) or 'A' (min trace M^-1) for the NLP; selectors use D
    free: tuple | str | None = None  # parameters to identify (names/globs); default: the identifiable base set
    fix: tuple | str | None = None
    margin: float = 0.05  # joint limits shrunk by this fraction of the range at each end
    workspace_lo_m: tuple | None = None  # optional box for the first marker's position (x, y, z) [m]
    workspace_hi_m: tuple | None = None
    n_reference: int = 300  # random poses of the reference set (identifiable set and column scales)
    seed: int = 0  # of the reference set
    tol: float = 1e-8  # rank tolerance (relative, column-scaled)
    # a filter on configurations (problems/pose_constraints.PoseConstraints: collision-free, visible), or None;
    # random designs, the reference set and candidates obey it, and the NLP's infeasible poses are repaired
    constraints: object = None
    # what is measured: 'position' (the markers, 3 K rows per pose) or 'pose' (the tool frame, 6 rows per pose);
    # for 'pose' the rotation rows are weighted by sigma_pos_m / sigma_rot_rad (position designs ignore both)
    measure: str = "position"
    sigma_pos_m: float = 2e-5  # measurement sd of a position component [m]
    sigma_rot_rad: float = float(np.deg2rad(1e-3))  # ... of a rotation component [rad] (0.001 deg)
    # with constraints: their smooth approximation (problems/cell_nlp.py) as inequalities of the NLP
    # (False: the NLP does not see them, every refused pose is repaired afterwards)
    nlp_constraints: bool = True


class PoseDesign:
    """The design context of one chain: identifiable parameters, column scales and Jacobian functions.

    ``jacobians(Q)`` -> N x 3K x m (N x 6 x m for pose data; unscaled, metres per parameter unit), ``scaled(Q)``
    (divided by the column scales), ``information(Q)`` -> m x m (scaled), ``log_det(Q)``, ``criterion_value(Q)``,
    ``check(Q)``, ``random(N, rng)``, ``positions(Q, x)``, ``feasible(Q)`` (box and constraints); ``problem(Q0)``
    is the design NLP from the start Q0."""

    def __init__(self, chain, options: PoseDesignOptions | None = None):
        self.chain, self.options = chain, options or PoseDesignOptions()
        if self.options.criterion not in CRITERIA:
            raise PoseDesignError(f"unknown criterion '{self.options.criterion}'; use one of {', '.join(CRITERIA)}")
        if self.options.measure not in MEASURES:
            raise PoseDesignError(f"unknown measure '{self.options.measure}'; use one of {', '.join(MEASURES)}")
        self.measure = self.options.measure
        if self.measure == "pose":
            for what, v in (("sigma_pos_m", self.options.sigma_pos_m), ("sigma_rot_rad", self.options.sigma_rot_rad)):
                if not (np.isfinite(v) and v > 0):
                    raise PoseDesignError(f"{what} {v}: the measurement noise sd must be positive and finite")
        # metres per radian of the rotation rows (1: no rotation rows for position data)
        self.rotation_weight = (float(self.options.sigma_pos_m / self.options.sigma_rot_rad)
                                if self.measure == "pose" else 1.0)
        if chain.n_inputs != chain.n_joints:
            raise PoseDesignError(f"{chain.name}: pose design needs a chain whose inputs are its joints only "
                                  f"({chain.n_inputs} inputs for {chain.n_joints} joints: joint compliance?)")
        lo, hi = chain.skeleton.limits
        span = hi - lo
        self.lower = frozen_array(lo + self.options.margin * span)
        self.upper = frozen_array(hi - self.options.margin * span)
        self.x_nominal = frozen_array(chain.params.nominal)
        self._maps = BoundedCache(16)  # the per-pose Functions mapped over N poses, by N
        self._build_functions()
        self.box = self._workspace_box()  # (lo, hi) of the first marker [m], or None
        # reference set: which parameters the measurements can identify, and the fixed column scales
        pv = chain.params.with_free(self.options.free, self.options.fix)
        absent = set(structurally_absent(chain, self.measure))
        asked = [p.name for p in pv if p.free and p.name not in absent]
        if not asked:
            raise PoseDesignError(f"{chain.name}: no free parameter is seen by {self.measure} measurements")
        Qref = self.random(self.options.n_reference, np.random.default_rng(self.options.seed),
                           purpose="the reference set (identifiable parameters, column scales)")
        self._Qref = Qref  # allowed by the constraints: they loosen the cell's NLP rows (cell_constraints)
        idx = [chain.params.index(nm) for nm in asked]
        Jref = self._jac_all(Qref)[:, :, idx].reshape(-1, len(idx))
        ident = identifiability(Jref, asked, tol=self.options.tol)
        if self.options.free is not None and ident.unidentifiable:
            raise RankDeficientDesignError(
                f"{chain.name}: {len(ident.unidentifiable)} of the parameters asked for cannot be identified from "
                f"{self.measure} measurements at any of {len(Qref)} random poses: {', '.join(ident.unidentifiable)}",
                ident.unidentifiable)
        self.names = tuple(n for n in asked if n in set(ident.identifiable))  # in chain order
        self.index = frozen_array([chain.params.index(n) for n in self.names], int)
        self.m = len(self.names)
        self.rows_per_pose = 6 if self.measure == "pose" else 3 * len(chain.markers)
        self.min_poses = int(np.ceil(self.m / self.rows_per_pose))
        Jid = self._jac_all(Qref)[:, :, self.index]
        self.scale = frozen_array(np.sqrt(np.mean(Jid.reshape(-1, self.m) ** 2, axis=0)))
        # what the NLP's Functions are built from (the nominal parameters and the limits are data, not structure)
        extra = (("pose", self.rotation_weight),) if self.measure == "pose" else ()  # position: as before
        self.cell = None  # the cell's constraints in the NLP (built on first use): problems/cell_nlp.py
        if self.options.constraints is not None and self.options.nlp_constraints:
            extra += (("cell", self.options.constraints.key),)
        self.fingerprint = fingerprint("pose_design", chain.fingerprint, self.names, self.scale, self.box is not None,
                                       *extra)

    # -- functions ----------------------------------------------------------------------------------------
    def _build_functions(self):
        ch = self.chain
        f = residual_function(ch, self.measure)
        x = ca.SX.sym("x", len(ch.params))
        q = ca.SX.sym("q", ch.n_joints)
        ny = f.size1_in(2)
        if self.measure == "pose":
            # the residual's Jacobian at zero error: measured = the model's pose at xm, then xm = x (the rotation
            # rows are d log(R(xm)' R(x)) / dx at xm = x, weighted by sigma_pos / sigma_rot)
            xm = ca.SX.sym("xm", len(ch.params))
            w = ca.DM([1.0, 1.0, 1.0] + [self.rotation_weight] * 3)
            J = ca.substitute(ca.jacobian(f(x, q, prediction_function(ch)(xm, q), w), x), xm, x)
        else:
            # the measured value only offsets a position residual; unit weights: J in metres per parameter unit
            J = ca.jacobian(f(x, q, ca.DM.zeros(ny), ca.DM.ones(ny)), x)
        self._J_full = ca.Function("kc_design_J", [q, x], [ca.densify(J)], ["q", "x"], ["J"])
        self._pos = ca.Function("kc_design_p", [q, x], [ch.symbolic_fk(q, x)[:3, 3]], ["q", "x"], ["p"])

    def _jac_all(self, Q) -> np.ndarray:
        """N x 3K x n_params Jacobians at the nominal parameters."""
        Q = self.as_configurations(Q)
        N = len(Q)
        J = self._maps.get_or_build(("J", N), lambda: self._J_full.map(N, "serial"))
        out = np.asarray(J(Q.T, self.x_nominal))
        nr, npar = self._J_full.size1_out(0), len(self.x_nominal)
        return out.reshape(nr, N, npar).transpose(1, 0, 2)

    def positions(self, Q, x=None) -> np.ndarray:
        """N x 3 position of the first marker [m] at Q (nominal parameters unless x)."""
        Q = self.as_configurations(Q)
        pos = self._maps.get_or_build(("p", len(Q)), lambda: self._pos.map(len(Q), "serial"))
        return np.asarray(pos(Q.T, self.x_nominal if x is None else x)).T

    def as_configurations(self, Q) -> np.ndarray:
        """Q as an N x n float array of joint values, or PoseDesignError naming what is wrong."""
        try:
            Q = np.atleast_2d(np.asarray(Q, float))
        except (TypeError, ValueError) as e:
            raise PoseDesignError(f"{self.chain.name}: configurations must be numbers ({e})") from None
        if Q.ndim != 2 or Q.shape[1] != self.chain.n_joints:
            raise PoseDesignError(f"{self.chain.name}: configurations must be N x {self.chain.n_joints} "
                                  f"({', '.join(self.chain.joint_names)}), got shape {np.shape(Q)}")
        if not np.all(np.isfinite(Q)):
            raise PoseDesignError(f"configuration {int(np.argwhere(~np.isfinite(Q))[0, 0])} is not finite")
        return Q

    def _workspace_box(self):
        o = self.options
        if o.workspace_lo_m is None and o.workspace_hi_m is None:
            return None
        lo = np.broadcast_to(np.asarray(o.workspace_lo_m if o.workspace_lo_m is not None else -np.inf, float), 3)
        hi = np.broadcast_to(np.asarray(o.workspace_hi_m if o.workspace_hi_m is not None else np.inf, float), 3)
        if np.any(lo >= hi):
            axis = "xyz"[int(np.flatnonzero(lo >= hi)[0])]
            raise PoseDesignError(f"workspace box: lower bound >= upper bound on {axis}")
        return frozen_array(lo), frozen_array(hi)

    def feasible(self, Q) -> np.ndarray:
        """Per configuration: inside the workspace box and allowed by the options' constraints (collision-free,
        visible)."""
        ok = self.inside_box(Q)
        if self.options.constraints is not None:
            idx = np.flatnonzero(ok)
            ok[idx] = self.options.constraints.feasible(self.as_configurations(Q)[idx])
        return ok

    def inside_box(self, Q) -> np.ndarray:
        """Per configuration: is the first marker inside the workspace box (all True without a box)."""
        Q = self.as_configurations(Q)
        if self.box is None:
            return np.ones(len(Q), bool)
        P = self.positions(Q)
        return np.all((P >= self.box[0]) & (P <= self.box[1]), axis=1)

    def allowed_means(self) -> str:
        """What an allowed configuration is, for messages: 'inside the workspace box and collision-free and ...'."""
        c = self.options.constraints
        asked = (["inside the workspace box"] if self.box is not None else []) + ([] if c is None else [
            w for w, part in (("collision-free", c.collision), ("visible to the sensor", c.visibility)) if part])
        return " and ".join(asked)

    def cell_constraints(self):
        """The CellConstraints (problems/cell_nlp.py) of the options' constraints, or None (no constraints, or
        ``nlp_constraints`` off), its rows loosened where the reference set's allowed poses violate them."""
        if self.cell is None and self.options.constraints is not None and self.options.nlp_constraints:
            from .cell_nlp import CellConstraints

            self.cell = CellConstraints(self.chain, self.options.constraints).loosen(self._Qref, self.x_nominal)
        return self.cell

    def nlp_functions(self, N: int, criterion: str):
        """f(x, p) and g(x, p) (None without a box or cell constraints) of the design NLP: x = the N x n joint
        values row by row, p = the nominal parameters; g = the box rows (3 per pose) then the cell's rows
        (``cell_constraints().n`` per pose, pose by pose)."""
        return self._maps.get_or_build(("nlp", N, criterion), lambda: self._nlp_functions(N, criterion))

    def _nlp_functions(self, N, criterion):
        n = self.chain.n_joints
        q = ca.SX.sym("q", n)
        x = ca.SX.sym("x", len(self.x_nominal))
        Js = self._J_full(q, x)[:, self.index.tolist()] @ ca.diag(1.0 / self.scale)
        info = ca.Function("kc_design_info", [q, x], [Js.T @ Js])
        total = info.map("kc_design_M", "serial", N, [1], [0])  # x is shared, the N per-pose terms are summed
        X = ca.MX.sym("x", N * n)
        P = ca.MX.sym("p", len(self.x_nominal))
        M = total(ca.reshape(X, n, N), P)
        f = -ca.log(ca.det(M)) if criterion == "D" else ca.trace(ca.inv(M))
        F = ca.Function("kc_design_f", [X, P], [f])
        G, parts = None, []
        if self.box is not None:
            pos = self._pos.map("kc_design_pos", "serial", N, [1], [])
            parts.append(ca.vec(pos(ca.reshape(X, n, N), P)))
        cell = self.cell_constraints()
        if cell is not None and cell.n:
            gc = cell.function.map("kc_design_cell", "serial", N, [1], [])
            parts.append(ca.vec(gc(ca.reshape(X, n, N), P)))
        if parts:
            G = ca.Function("kc_design_g", [X, P], [ca.vertcat(*parts)])
        return F, G

    # -- criteria -------------------------------------------------------------------------------------------
    def jacobians(self, Q) -> np.ndarray:
        """N x 3K x m (position data) or N x 6 x m (pose data: rotation rows times rotation_weight) identification
        Jacobians of the identifiable parameters (unscaled)."""
        return self._jac_all(Q)[:, :, self.index]

    def scaled(self, Q) -> np.ndarray:
        return self.jacobians(Q) / self.scale

    def information(self, Q) -> np.ndarray:
        Js = self.scaled(Q).reshape(-1, self.m)
        return Js.T @ Js

    def log_det(self, Q) -> float:
        sign, ld = np.linalg.slogdet(self.information(Q))
        return float(ld) if sign > 0 else -np.inf

    def criterion_value(self, Q, criterion: str | None = None) -> float:
        """The NLP's objective at Q: -log det M ('D') or trace M^-1 ('A'); default: the options' criterion."""
        if (criterion or self.options.criterion) == "D":
            return -self.log_det(Q)
        return float(np.trace(np.linalg.inv(self.information(Q))))

    def check(self, Q, what: str = "design"):
        """Raise RankDeficientDesignError (naming the parameters) unless Q identifies all m parameters."""
        Q = self.as_configurations(Q)
        if len(Q) * self.rows_per_pose < self.m:
            ident = identifiability(self.jacobians(Q).reshape(-1, self.m), self.names, tol=self.options.tol)
            raise RankDeficientDesignError(
                f"{what}: {len(Q)} poses give {len(Q) * self.rows_per_pose} measured components for {self.m} "
                f"identifiable parameters (at least {self.min_poses} poses); unidentifiable: "
                f"{', '.join(ident.unidentifiable)}", ident.unidentifiable)
        ident = identifiability(self.jacobians(Q).reshape(-1, self.m), self.names, tol=self.options.tol)
        if ident.unidentifiable:
            frozen = frozen_joints(Q, self.chain.joint_names)
            hint = f" (joints never moved: {', '.join(n for n, _ in frozen)})" if frozen else ""
            raise RankDeficientDesignError(
                f"{what}: rank {ident.rank} of {self.m}; unidentifiable: {', '.join(ident.unidentifiable)}{hint}",
                ident.unidentifiable)
        return ident

    # -- designs ------------------------------------------------------------------------------------------------
    def random(self, N: int, rng, max_tries: int = 200, purpose: str = "this design") -> np.ndarray:
        """N configurations uniform within the (shrunk) limits, inside the workspace box and allowed by the
        constraints (rejection sampling: uniform over the feasible set); `purpose` names what needs them in the
        error when too few are allowed."""
        n = self.chain.n_joints
        if self.box is None and self.options.constraints is None:
            return self.lower + rng.random((N, n)) * (self.upper - self.lower)
        out, drawn = np.zeros((0, n)), 0
        for _ in range(max_tries):
            Q = self.lower + rng.random((max(4 * N, 64), n)) * (self.upper - self.lower)
            drawn += len(Q)
            out = np.vstack([out, Q[self.feasible(Q)]])
            if len(out) >= N:
                return out[:N]
            if self.options.constraints is not None and drawn >= 2000 and not len(out):
                break  # nothing allowed in 2000 draws: say why now rather than after 200 batches
        if self.options.constraints is None:
            raise PoseDesignError(f"only {len(out)} of {N} random configurations fall inside the workspace box")
        why = self.options.constraints.reasons(Q[self.inside_box(Q)][:200])
        raise PoseDesignError(f"only {len(out)} of {drawn} random configurations drawn are {self.allowed_means()}; "
                              f"{purpose} needs {N} (most often: {why or 'outside the box'})")

    def candidate_jacobians(self, candidates, N: int | None) -> np.ndarray:
        """Scaled Jacobians (C x 3K x m) of a candidate set to choose N poses from; every candidate must lie
        inside the workspace box."""
        C = self.as_configurations(candidates)
        if N is not None and not 1 <= N <= len(C):
            raise PoseDesignError(f"cannot choose {N} poses from {len(C)} candidates")
        out = ~self.inside_box(C)
        if out.any():
            raise PoseDesignError(f"candidate {int(np.flatnonzero(out)[0])} lies outside the workspace box")
        return self.scaled(C)

    def problem(self, Q0, criterion: str | None = None, check: bool = True) -> "PoseDesignProblem":
        """The design NLP over N = len(Q0) poses from the start Q0 (rank-checked first unless check is False)."""
        opts = self.options if criterion is None else replace(self.options, criterion=criterion)
        return pose_design(self.chain, Q0, opts, context=self, check=check)


@dataclass(frozen=True, kw_only=True)
class PoseDesignProblem(NlpProblem):
    """The design NLP (module docstring) over x = the N x n joint values, pose by pose. ``context``: the design
    context (identifiable set, scales, Jacobians) the searches of solvers/pose_search.py work on."""

    context: PoseDesign
    n_poses: int
    criterion: str

    @property
    def identifiable(self) -> tuple:
        return self.context.names

    @property
    def scale(self) -> np.ndarray:
        return self.context.scale

    def configurations(self, x) -> np.ndarray:
        """x (N n values, pose by pose) as the N x n configurations."""
        return np.asarray(x, float).reshape(self.n_poses, self.context.chain.n_joints)

    def with_start(self, Q):
        """Same NLP from another start design (clipped into the limits)."""
        Q = self.context.as_configurations(Q)
        if Q.shape[0] != self.n_poses:
            raise PoseDesignError(f"a start of {len(Q)} poses for a design of {self.n_poses}")
        return self.with_x0(np.clip(Q, self.context.lower, self.context.upper).ravel())

    def answer(self, solution) -> np.ndarray:
        """The designed N x n joint configurations [rad, m for prismatic joints] of a solution (check
        ``solution.success``: a failed search returns its start). With the context's constraints (collision,
        visibility), which the NLP sees at most approximately, every pose is checked exactly: PoseDesignError naming the
        poses the cell does not allow (solve with MultiStart, the default then, or a selector: they repair or
        filter)."""
        Q = self.configurations(solution.x)
        if self.context.options.constraints is not None:
            bad = np.flatnonzero(~self.context.feasible(Q))
            if len(bad):
                raise PoseDesignError(
                    f"{solution.method}: {len(bad)} of {len(Q)} designed poses are not allowed by the cell's "
                    f"constraints (poses {', '.join(map(str, bad[:10]))}{' ...' if len(bad) > 10 else ''}); the "
                    f"NLP alone does not see them exactly: solve with MultiStart (it repairs them) or a selector")
        return Q

    def default_method(self):
        """The name of solve()'s method when none is given: 'multistart' under constraints (Ipopt alone sees at most
        their approximation; MultiStart repairs the poses the exact check refuses), else None (the NLP's default,
        Ipopt). A name, not the method: problems state, solvers/ maps the name (solvers.solve.default_method)."""
        return None if self.context.options.constraints is None else "multistart"


_CONTEXTS = BoundedCache(8)


def design_context(chain, options: PoseDesignOptions | None = None) -> PoseDesign:
    """The PoseDesign of `chain` and `options`, from a bounded cache keyed by the chain's structure, nominal
    parameters and limits (a context costs a reference set of Jacobians and a rank test)."""
    opts = options or PoseDesignOptions()
    lo, hi = chain.skeleton.limits
    key = (chain.fingerprint, np.asarray(chain.params.nominal, float).tobytes(), np.asarray(lo, float).tobytes(),
           np.asarray(hi, float).tobytes(), repr(opts))
    return _CONTEXTS.get_or_build(key, lambda: PoseDesign(chain, opts))


@register("pose_design")
def pose_design(chain, data, options: PoseDesignOptions | None = None, context: PoseDesign | None = None,
                check: bool = True) -> PoseDesignProblem:
    """Optimal pose set: max log det (or min trace inverse) of the information matrix over N configurations.

    data: the start design Q0 (N x n joint values); context: a PoseDesign of the chain (default: the cached one of
    these options); check: rank-check Q0 first (a search that does not start from Q0, such as the selectors of
    solvers/pose_search.py, may skip it)."""
    opts = options or (context.options if context is not None else PoseDesignOptions())
    if opts.criterion not in CRITERIA:
        raise PoseDesignError(f"unknown criterion '{opts.criterion}'; use one of {', '.join(CRITERIA)}")
    if context is None:
        context = design_context(chain, opts)
    elif context.chain.fingerprint != chain.fingerprint:
        raise PoseDesignError(f"pose_design: the context was built for chain '{context.chain.name}', not for "
                              f"'{chain.name}' (another structure)")
    elif options is not None and replace(options, criterion=context.options.criterion) != context.options:
        # the context fixes everything but the criterion: other options given with it would be ignored silently
        raise PoseDesignError("pose_design: options other than the criterion differ from the context's; build the "
                              "context with them (design_context(chain, options)) or leave them out")
    ctx = context
    Q0 = ctx.as_configurations(data)
    if check:
        ctx.check(Q0, "start design")  # before optimising: a rank-deficient start has log det = -inf
    N, n = Q0.shape
    F, G = ctx.nlp_functions(N, opts.criterion)
    g_kw, cell_key = {}, ""
    if G is not None:
        lbg, ubg, names = [], [], []
        if ctx.box is not None:
            lbg.append(np.tile(ctx.box[0], N))
            ubg.append(np.tile(ctx.box[1], N))
            names += [f"workspace{i}[{c}]" for i in range(N) for c in "xyz"]
        cell = ctx.cell_constraints()
        if cell is not None and cell.n:  # g_cell(q_i) >= lower + a margin
            lbg.append(np.tile(cell.bound, N))
            ubg.append(np.full(N * cell.n, np.inf))
            names += [f"cell{i}[{nm}]" for i in range(N) for nm in cell.names]
            cell_key = ":cell:" + fingerprint(cell.offsets)  # the rows' shifts are part of g (built solvers)
        g_kw = dict(g=G, lbg=np.concatenate(lbg), ubg=np.concatenate(ubg), g_names=tuple(names))
    return PoseDesignProblem(
        name="pose_design",
        x_names=tuple(f"pose{i}.{j}" for i in range(N) for j in chain.joint_names),
        units=tuple(("m" if k.kind == "P" else "rad") for _ in range(N) for k in chain.skeleton.joints),
        x0=np.clip(Q0, ctx.lower, ctx.upper).ravel(), free=np.ones(N * n, bool),
        lbx=np.tile(ctx.lower, N), ubx=np.tile(ctx.upper, N),
        f=F, p=ctx.x_nominal, expand=False, hessian="limited-memory",  # det/inv of M: an MX graph, L-BFGS
        fingerprint=f"pose_design:{ctx.fingerprint}:{N}:{opts.criterion}" + cell_key,
        info={"chain": chain.name, "model": chain.model, "criterion": opts.criterion, "n_poses": N,
              "n_identifiable": ctx.m},
        context=ctx, n_poses=N, criterion=opts.criterion, **g_kw)


@register_example("pose_design")
def _example():
    """UR5, DH model, one point 5-10 cm off the flange: the D-optimal 10-pose set from a random start."""
    from kinecal.models import Chain, load_robot

    c0 = load_robot("ur5", model="dh")
    chain = Chain(c0.skeleton, "dh", (1,), None, [0.05, 0.03, 0.1, 0.0, 0.0, 0.0], c0.name, c0.pin_model)
    ctx = design_context(chain, PoseDesignOptions(n_reference=100))
    return ctx.problem(ctx.random(10, np.random.default_rng(0)))
