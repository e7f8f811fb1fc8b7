"""Closed-loop calibration (002 section 2.3): one problem, three ways to keep the loops closed.

Data: N measurements, each with the measured joints q_k (``mechanism.measured_names``) and the measured values
y_k (``mechanism.measurement_names``, e.g. tip positions P.x P.y P.z [m]). Unknowns: the free parameters theta and,
per measurement, the passive joints a_k. With r_k = (y(theta, q_k, a_k) - y_k) / sd and c_k = c(theta, q_k, a_k) the
(reduced) loop-closure residuals,

    Lagrange()        min 0.5 sum_k |r_k|^2            s.t. c_k = 0 for every k  (Ipopt; multipliers by name
                                                        '<loop>[k].<component>', Lagrangian f + lambda' g)
    Penalty(weight)   min 0.5 sum_k |r_k|^2 + 0.5 weight sum_k |c_k|^2             (002 eq 32)
    Eliminate()       min 0.5 sum_k |r_k(theta, q_k, a_k(theta))|^2,  c(theta, q_k, a_k(theta)) = 0 solved per
                      measurement by a CasADi Newton rootfinder (derivatives da/dtheta = -c_a^-1 c_theta by the
                      implicit function theorem), an unconstrained least squares in theta only.

Redundant closure equations: at the initial guess the Jacobian of each measurement's closure residuals with respect
to its passive joints is factored (QR with column pivoting of its transpose); components outside the pivoted
independent set, e.g. z, rx, ry of a planar loop written as spatial, are dropped for every measurement, with a
``ClosureReductionWarning`` and ``problem.reduction`` saying which. Eliminate needs the reduced system to be
square (one independent equation per passive joint).

Assembly branches: a closed loop can have several solutions for the passive joints (a five-bar has two). The
passive initial guesses are chosen per measurement (``branch_seeds``): the loop is closed at the initial parameters
from the previous row's solution (continuation) and from a fixed set of starts, and the solution whose predicted
measurement is nearest the measured one is kept. The branch of a solution is the sign of det(dc/da) of the reduced
square system; the answer reports every row whose solution ended on another branch than its seed.

The statement is a ``ClosedLoopProblem`` (an NlpProblem with the mechanism, the data and the kept closure
components as typed fields); ``kinecal.solvers.solve(problem)`` solves it (Ipopt, exact Hessian, SX-expanded
unless Eliminate: the problem's ``expand`` hint) and ``problem.answer(solution)`` maps the Solution back to a
``ClosedLoopAnswer``: parameters by name, passive joints per row, residual RMS [m], closure violation, multipliers,
assembly branches.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field, fields
from types import MappingProxyType

import casadi as ca
import numpy as np
import scipy.linalg as sla

from kinecal.models.closed import FrameDef, JointDef, LoopDef, MeasurementDef, Mechanism, MechanismError
from kinecal.models.common import frozen_array, frozen_mapping
from kinecal.models.params import Param
from .measurements import DataError
from .problem import NlpProblem, ProblemError
from .registry import register, register_example


@dataclass(frozen=True)
class Lagrange:
    """Closure as equality constraints c_k = 0 in the NLP (Ipopt's multipliers reported by name)."""

    label = "lagrange"


@dataclass(frozen=True)
class Penalty:
    """Closure residual squared, times ``weight``, added to the objective (002 eq 32)."""

    weight: float = 1e6

    @property
    def label(self):
        return f"penalty:{self.weight:g}"


@dataclass(frozen=True)
class Eliminate:
    """Passive joints solved from the loops per measurement (Newton rootfinder), least squares in theta only."""

    abstol: float = 1e-13
    max_iter: int = 50
    label = "eliminate"


class ClosureReductionWarning(UserWarning):
    """Redundant closure equations were detected and dropped."""


@dataclass(frozen=True)
class ClosedLoopOptions:
    enforce: object = field(default_factory=Lagrange)
    free: object = None  # names/globs of the parameters to estimate (default: the mechanism's free ones)
    fix: object = None  # names/globs to hold at their initial value
    theta0: object = None  # initial parameter vector (default: the nominal values)
    sd: float = 1.0  # measurement standard deviation [m]: residuals are divided by it
    passive_guess: object = None  # (N, n_passive) initial passive joints; default: branch_seeds
    seed_strategy: str = "measured"  # measured | previous | single (the last two only to show what goes wrong)
    n_starts: int = 12
    rank_tol: float = 1e-8


def parse_enforce(text: str):
    """'lagrange' | 'penalty:W' | 'eliminate' (the CLI's --enforce)."""
    t = text.strip().lower()
    if t == "lagrange":
        return Lagrange()
    if t == "eliminate":
        return Eliminate()
    if t.startswith("penalty"):
        _, _, w = t.partition(":")
        try:
            return Penalty(float(w) if w else 1e6)
        except ValueError:
            raise DataError(f"--enforce {text!r}: the penalty weight '{w}' is not a number") from None
    raise DataError(f"--enforce {text!r}: expected lagrange, penalty:WEIGHT or eliminate")


def data_arrays(mech: Mechanism, data):
    """(Qm (N, n_measured), Y (N, n_y)) from a DataFrame with one column per measured joint and per measured
    component (``mech.measurement_names``), or from a dict {'q': ..., 'y': ...}."""
    if isinstance(data, dict):
        Qm, Y = np.atleast_2d(np.asarray(data["q"], float)), np.atleast_2d(np.asarray(data["y"], float))
    else:
        cols = list(data.columns)
        for c in mech.measured_names + mech.measurement_names:
            if c not in cols:
                raise DataError(f"measurement table: missing column '{c}' (needs the measured joints "
                                f"{mech.measured_names} and {mech.measurement_names})")
        Qm = data[mech.measured_names].to_numpy(float)
        Y = data[mech.measurement_names].to_numpy(float)
    if Qm.shape[1] != len(mech.measured) or Y.shape[1] != len(mech.measurement_names) or len(Qm) != len(Y):
        raise DataError(f"data shapes q {Qm.shape}, y {Y.shape} do not fit {len(mech.measured)} measured joints and "
                        f"{len(mech.measurement_names)} measured components")
    for name, A in (("q", Qm), ("y", Y)):
        bad = np.argwhere(~np.isfinite(A))
        if bad.size:
            raise DataError(f"data '{name}': non-finite value at row {bad[0][0]}, column {bad[0][1]}")
    return Qm, Y


def _closure_jacobians(mech, theta, Qm, A):
    _, _, cj = mech.functions()
    N = len(Qm)
    c, J = cj.map(N)(A.T, Qm.T, theta)
    c = np.asarray(c).T
    J = np.asarray(J).reshape(c.shape[1], N, len(mech.passive)).transpose(1, 0, 2)
    return c, J


def select_closure(mech, theta, Qm, A, tol=1e-8):
    """Independent closure components at (theta, A): returns (kept indices, message or '')."""
    _, J = _closure_jacobians(mech, theta, Qm, A)
    names = mech.closure_names
    scale = max(1.0, float(np.max(np.abs(J))))
    keep_sets = []
    for Jk in J:
        _, R, piv = sla.qr(Jk.T, mode="economic", pivoting=True)
        r = int(np.sum(np.abs(np.diag(R)) > tol * scale))
        keep_sets.append(tuple(sorted(piv[:r])))
    # one selection for every measurement: the most frequent, checked to have full rank on every row
    cand = max(set(keep_sets), key=keep_sets.count)
    ranks = [np.linalg.matrix_rank(Jk, tol * scale) for Jk in J]
    for k, Jk in enumerate(J):
        if np.linalg.matrix_rank(Jk[list(cand)], tol * scale) < ranks[k]:
            cand = tuple(sorted(set(cand) | set(keep_sets[k])))
    dropped = [i for i in range(len(names)) if i not in cand]
    msg = ""
    if dropped:
        per_loop = {}
        for i in dropped:
            per_loop.setdefault(names[i][0], []).append(names[i][1])
        msg = "; ".join(f"loop '{L}': closure components {', '.join(c)} are redundant (the Jacobian with respect to "
                        f"the passive joints has rank {max(ranks)} of {len(names)} at the initial guess) and were "
                        f"dropped" for L, c in per_loop.items())
    return list(cand), msg


def branch_signs(mech, theta, Qm, A, keep):
    """sign det(dc_keep/da) per row (0 when the reduced system is not square): the assembly branch."""
    if len(keep) != len(mech.passive):
        return np.zeros(len(Qm), int)
    _, J = _closure_jacobians(mech, theta, Qm, A)
    return np.sign(np.linalg.det(J[:, keep, :])).astype(int)


def _starts(n_passive, n_starts, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-np.pi, np.pi, n_passive) for _ in range(n_starts)]


def branch_seeds(mech, theta, Qm, Y, keep, strategy="measured", n_starts=12, seed=0):
    """Passive-joint initial guesses per measurement, closed at theta.

    measured: each row is closed from the previous row's solution and from ``n_starts`` fixed starts; the closed
              solution whose predicted measurement is nearest the row's measured values is kept (it picks the
              assembly branch from the data, e.g. from the measured tip).
    previous: continuation only (row k starts from row k-1's solution); single: every row from one start.
    Raises LoopClosureError naming the loop when a row cannot be closed from any start."""
    N, na = len(Qm), len(mech.passive)
    _, meas, _ = mech.functions()
    starts = _starts(na, n_starts, seed)
    if strategy == "single":
        A, res = mech.close(Qm, theta, np.tile(starts[0], (N, 1)), rows=keep)
        if np.any(res > 1e-8):
            mech.check_closable(Qm, theta, [np.tile(s, (N, 1)) for s in starts])
        return A
    sols = mech.check_closable(Qm, theta, [np.tile(s, (N, 1)) for s in starts])
    A = np.zeros((N, na))
    prev = None
    for k in range(N):
        cands = []
        if prev is not None:
            a, r = mech.close(Qm[k:k + 1], theta, prev[None, :], rows=keep)
            if r[0] < 1e-8:
                cands.append(a[0])
        if strategy == "measured" or not cands:
            cands += [s[0][k] for s in sols if s[1][k] < 1e-8]
        if strategy == "previous" and prev is not None and len(cands) > 0:
            A[k] = cands[0]
        else:
            err = [np.linalg.norm(np.asarray(meas(a, Qm[k], theta)).ravel() - Y[k]) for a in cands]
            A[k] = cands[int(np.argmin(err))]
        A[k] = np.mod(A[k] + np.pi, 2 * np.pi) - np.pi  # wrap: the angles of one branch differ by 2 pi at most
        prev = A[k]
    return A


@dataclass(frozen=True)
class ClosedLoopAnswer:
    """The domain answer of one closed-loop solve (``ClosedLoopProblem.answer``).

    theta: every parameter by name (fixed ones at their value); passive: (N, n_passive) passive joints [rad or m];
    rms_residual / max_abs_residual: of y(theta, q_k, a_k) - y_k over every measured component [m];
    closure_violation: max |c_k| over the kept closure components [m or rad]; max_abs_multiplier: of the closure
    constraints (Lagrange; None otherwise); branch: sign det(dc/da) per row; rows_on_other_branch: 0-based rows
    whose branch differs from their seed's."""

    enforce: str
    success: bool
    status: str
    iterations: int
    objective: float
    rms_residual: float
    max_abs_residual: float
    closure_violation: float
    max_abs_multiplier: float | None
    theta: MappingProxyType
    passive: np.ndarray
    branch: tuple
    rows_on_other_branch: tuple
    solve_s: float
    build_s: float

    def __post_init__(self):
        object.__setattr__(self, "theta", frozen_mapping(self.theta))
        object.__setattr__(self, "passive", frozen_array(self.passive))
        object.__setattr__(self, "branch", tuple(int(b) for b in self.branch))
        object.__setattr__(self, "rows_on_other_branch", tuple(int(k) for k in self.rows_on_other_branch))

    def to_dict(self) -> dict:
        """The answer as plain values (theta a dict, branch and rows lists, passive an array), for JSON."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["theta"] = dict(self.theta)
        d["branch"], d["rows_on_other_branch"] = list(self.branch), list(self.rows_on_other_branch)
        return d


@dataclass(frozen=True, kw_only=True)
class ClosedLoopProblem(NlpProblem):
    """The closed-loop NLP (module docstring) and what maps its solution back.

    x = [theta; a_0; ...; a_{N-1}] (Lagrange, Penalty; a_k the passive joints of row k) or x = theta (Eliminate);
    p = [vec(Qm') ; vec(Y')] (+ the rootfinder's starts vec(A0') for Eliminate). Fields: the mechanism, the
    enforcement, the data Qm (N, n_measured) and Y (N, n_y), the measurement sd [m], the passive seeds A0 and
    their branches, the kept closure component indices ``keep`` (into ``mechanism.closure_names``) and the
    ``reduction`` message (empty when none was dropped), and CasADi Functions of (x, p): ``residuals`` -> R
    (n_y, N) in sd units, ``closure`` -> C (n_keep, N) (Lagrange, Penalty), ``rootfinder`` -> A (n_passive, N)
    (Eliminate)."""

    mechanism: Mechanism
    enforce: object
    Qm: np.ndarray
    Y: np.ndarray
    sd: float
    A0: np.ndarray
    seed_branch: np.ndarray
    keep: tuple
    reduction: str = ""
    theta_names: tuple
    passive_names: tuple
    closure_components: tuple  # '<loop>.<component>' of the kept closure equations
    residuals: object
    closure: object = None
    rootfinder: object = None

    def __post_init__(self):
        super().__post_init__()
        for k in ("Qm", "Y", "A0"):
            object.__setattr__(self, k, frozen_array(getattr(self, k)))
        object.__setattr__(self, "seed_branch", frozen_array(self.seed_branch, int))
        for k in ("keep", "theta_names", "passive_names", "closure_components"):
            object.__setattr__(self, k, tuple(getattr(self, k)))
        # p carries the same rows as Qm and Y (the answer reads those): a with_p / replace that changed one
        # without the other would map the solution back against other data
        nq, ny = self.Qm.size, self.Y.size
        if (self.p is None or self.p.size < nq + ny or not np.array_equal(self.p[:nq], self.Qm.ravel())
                or not np.array_equal(self.p[nq:nq + ny], self.Y.ravel())):
            raise ProblemError(f"{self.name}: the data p do not hold the rows Qm {self.Qm.shape} and Y "
                               f"{self.Y.shape}; restate the problem with closed_loop(mechanism, data) for new data")

    @property
    def n_theta(self) -> int:
        return len(self.theta_names)

    def passive_solution(self, x) -> np.ndarray:
        """(N, n_passive) passive joints at x (Eliminate: closed by the rootfinder at theta)."""
        N, na = len(self.Qm), len(self.passive_names)
        if self.rootfinder is not None:
            return np.asarray(self.rootfinder(x, self.p)).T.reshape(N, na)
        return np.asarray(x[self.n_theta:], float).reshape(N, na)

    def answer(self, solution) -> ClosedLoopAnswer:
        """Parameters, passive joints, residual RMS [m], closure violation, multipliers and branches of a solve."""
        mech = self.mechanism
        x = solution.x
        theta = x[:self.n_theta]
        A = self.passive_solution(x)
        R = np.asarray(self.residuals(x, self.p)) * self.sd
        c_all = np.array([mech.closure(qk, ak, theta) for qk, ak in zip(self.Qm, A)])
        viol = float(np.max(np.abs(c_all[:, list(self.keep)]))) if c_all.size else 0.0
        br = branch_signs(mech, theta, self.Qm, A, list(self.keep))
        flipped = np.flatnonzero((br != self.seed_branch) & (self.seed_branch != 0))
        mult = np.array(list(solution.multipliers.values())) if solution.multipliers else np.zeros(0)
        return ClosedLoopAnswer(
            enforce=self.enforce.label, success=bool(solution.success), status=solution.status,
            iterations=int(solution.iterations), objective=float(solution.objective),
            rms_residual=float(np.sqrt(np.mean(R ** 2))), max_abs_residual=float(np.max(np.abs(R))),
            closure_violation=viol, max_abs_multiplier=float(np.max(np.abs(mult))) if mult.size else None,
            theta={n: float(v) for n, v in zip(self.theta_names, theta)}, passive=A, branch=br,
            rows_on_other_branch=flipped, solve_s=float(solution.solve_s), build_s=float(solution.build_s))


@register("closed_loop")
def closed_loop(mechanism: Mechanism, data, options: ClosedLoopOptions | None = None) -> ClosedLoopProblem:
    """Closed-loop calibration: Lagrange (constraints), Penalty (weighted closure) or Eliminate (rootfinder)."""
    o = options or ClosedLoopOptions()
    mech = mechanism
    if not isinstance(mech, Mechanism):
        raise MechanismError(f"closed_loop needs a Mechanism (kinecal.models.closed), got {type(mech).__name__}")
    enforce = o.enforce
    if not isinstance(enforce, (Lagrange, Penalty, Eliminate)):
        raise DataError(f"closed_loop: enforce={enforce!r} is not Lagrange(), Penalty(weight) or Eliminate()")
    if isinstance(enforce, Penalty) and not (np.isfinite(enforce.weight) and enforce.weight > 0):
        raise DataError(f"Penalty weight {enforce.weight} must be positive and finite")
    Qm, Y = data_arrays(mech, data)
    N, na, ny = len(Qm), len(mech.passive), Y.shape[1]
    params = mech.params.with_free(free=o.free, fix=o.fix) if (o.free or o.fix) else mech.params
    theta0 = params.nominal if o.theta0 is None else np.asarray(o.theta0, float)
    if theta0.shape != (len(params),):
        raise DataError(f"theta0 has shape {theta0.shape}; expected ({len(params)},) for {params.names}")
    all_rows = list(range(len(mech.closure_names)))
    if o.passive_guess is not None:
        A0 = np.asarray(o.passive_guess, float)
        if A0.shape != (N, na):
            raise DataError(f"passive_guess has shape {A0.shape}; expected ({N}, {na}) for {mech.passive_names}")
        mech.check_closable(Qm, theta0, [A0])
    else:
        A0 = branch_seeds(mech, theta0, Qm, Y, all_rows, o.seed_strategy, o.n_starts)
    keep, msg = select_closure(mech, theta0, Qm, A0, o.rank_tol)
    if msg:
        warnings.warn(msg, ClosureReductionWarning, stacklevel=2)
    names = mech.closure_names
    comp_names = [f"{names[i][0]}[{{k}}].{names[i][1]}" for i in keep]
    nc = len(keep)
    seed_branch = branch_signs(mech, theta0, Qm, A0, keep)

    clo, meas, _ = mech.functions()
    th = ca.SX.sym("theta", len(params))
    a = ca.SX.sym("a", na)
    q = ca.SX.sym("q", len(mech.measured))
    yk = ca.SX.sym("y", ny)
    c_sel = clo(a, q, th)[keep]
    r_row = ca.Function("r_row", [th, a, q, yk], [(meas(a, q, th) - yk) / o.sd])
    c_row = ca.Function("c_row", [th, a, q], [c_sel])
    n_th = len(params)
    data_p = np.concatenate([Qm.ravel(), Y.ravel()])

    xs = ca.MX.sym("x", n_th + (0 if isinstance(enforce, Eliminate) else N * na))
    pm = ca.MX.sym("p", data_p.size + (N * na if isinstance(enforce, Eliminate) else 0))
    Qp = ca.reshape(pm[:Qm.size], len(mech.measured), N)  # column k = row k (row-major ravel)
    Yp = ca.reshape(pm[Qm.size:Qm.size + Y.size], ny, N)
    thx = xs[:n_th]
    x_names = list(params.names)
    units = list(params.units)
    free = list(params.free_mask)
    x0 = list(theta0)
    g = None
    lbg = ubg = None
    g_names = ()
    closure_fn = rootfinder_fn = None
    if isinstance(enforce, Eliminate):
        if nc != na:
            raise MechanismError(f"Eliminate needs one independent closure equation per passive joint: {nc} "
                                 f"equations for {na} passive joints ({', '.join(mech.passive_names)}); use "
                                 f"Lagrange() or Penalty()")
        z = ca.SX.sym("z", len(mech.measured) + n_th)
        G = ca.Function("G", [a, z], [clo(a, z[:len(mech.measured)], z[len(mech.measured):])[keep]])
        rf = ca.rootfinder("rf", "newton", G, {"abstol": enforce.abstol, "max_iter": enforce.max_iter,
                                               "error_on_fail": True})
        Ap = ca.reshape(pm[data_p.size:], na, N)
        th_rep = ca.repmat(thx, 1, N)
        A_sol = rf.map(N)(Ap, ca.vertcat(Qp, th_rep))
        R = r_row.map(N)(th_rep, A_sol, Qp, Yp)
        fexpr = 0.5 * ca.sumsqr(R)
        p_full = np.concatenate([data_p, A0.ravel()])
        rootfinder_fn = ca.Function("passive", [xs, pm], [A_sol])
        expand = False  # the rootfinder is a call node: it cannot be SX-expanded
    else:
        Ax = ca.reshape(xs[n_th:], na, N)
        th_rep = ca.repmat(thx, 1, N)
        R = r_row.map(N)(th_rep, Ax, Qp, Yp)
        C = c_row.map(N)(th_rep, Ax, Qp)
        fexpr = 0.5 * ca.sumsqr(R)
        if isinstance(enforce, Penalty):
            fexpr = fexpr + 0.5 * enforce.weight * ca.sumsqr(C)
        else:
            g = ca.Function("g", [xs, pm], [ca.vec(C)])  # row-major over (row k, component)
            lbg = ubg = np.zeros(N * nc)
            g_names = tuple(cn.format(k=k) for k in range(N) for cn in comp_names)
        for k in range(N):
            for j in mech.passive:
                x_names.append(f"{j.name}[{k}]")
                units.append("rad" if j.type == "revolute" else "m")
        free += [True] * (N * na)
        x0 += list(A0.ravel())
        p_full = data_p
        closure_fn = ca.Function("C", [xs, pm], [C])
        expand = True
    f = ca.Function("f", [xs, pm], [fexpr])
    return ClosedLoopProblem(
        name="closed_loop", x_names=tuple(x_names), units=tuple(units), x0=np.asarray(x0, float),
        free=np.asarray(free, bool), f=f, g=g, p=p_full, lbg=lbg, ubg=ubg, g_names=g_names, expand=expand,
        info={"kind": "closed_loop", "mechanism": mech.name, "enforce": enforce.label, "n_rows": N},
        mechanism=mech, enforce=enforce, Qm=Qm, Y=Y, sd=float(o.sd), A0=A0, seed_branch=seed_branch, keep=keep,
        reduction=msg, theta_names=params.names, passive_names=mech.passive_names,
        closure_components=[f"{names[i][0]}.{names[i][1]}" for i in keep],
        residuals=ca.Function("R", [xs, pm], [R]), closure=closure_fn, rootfinder=rootfinder_fn)


# -- the registered example: a textbook planar five-bar ---------------------------------------------------------------
def planar_five_bar() -> Mechanism:
    """Two motors on the ground, q1 at the origin and q2 at (base.d, 0); proximal links 1 (from q1) and 4 (from q2),
    distal links 2 and 3 meeting at the tip P, all joints about z. Tree: ground -q1- link1 -a1- link2 -a2- link3
    -a3- link4 -q2- ground_copy; the loop closes ground_copy (turned by 180 deg) with the frame at (base.d, 0), planar
    (x, y, rot z). With theta2 the world angle of the motor-2 link (from q2 towards its elbow), q2 = -theta2.
    Lengths [m], offsets [rad]."""
    params = [Param("q1.offset", 0.0, "rad"), Param("link1.length", 1.0, "m"), Param("link2.length", 1.6, "m"),
              Param("link3.length", 1.4, "m"), Param("link4.length", 0.9, "m"), Param("q2.offset", 0.0, "rad"),
              Param("base.d", 0.8, "m")]
    bodies = ["ground", "link1", "link2", "link3", "link4", "ground_copy"]
    joints = [JointDef("q1", "revolute", "ground", "link1", "z", True, (("rz", "q1.offset"),)),
              JointDef("a1", "revolute", "link1", "link2", "z", False, (("tx", "link1.length"),)),
              JointDef("a2", "revolute", "link2", "link3", "z", False, (("tx", "link2.length"),)),
              JointDef("a3", "revolute", "link3", "link4", "z", False, (("tx", "link3.length"),)),
              JointDef("q2", "revolute", "link4", "ground_copy", "z", True,
                       (("tx", "link4.length"), ("rz", "q2.offset")))]
    frames = [FrameDef("m2", "ground", (("tx", "base.d"),)), FrameDef("m2_closure", "ground_copy", (("rz", np.pi),)),
              FrameDef("tip", "link3")]
    return Mechanism(params, bodies, joints, frames, [LoopDef("five_bar", "m2", "m2_closure", "planar", "xy")],
                     [MeasurementDef("P", "tip", "position")], root="ground", name="planar_five_bar")


def planar_five_bar_rows(mech: Mechanism, n: int, rng) -> dict:
    """n rows of the planar five-bar at its nominal values, motor angles within +-20 deg of 90 deg, the tip on the
    upper branch (above the elbows), exact: {'q': (n, 2) [rad], 'y': (n, 3) tip positions [m]}."""
    v = dict(zip(mech.params.names, mech.params.nominal))
    th1, th2 = np.radians(rng.uniform(70, 110, (2, n)))
    E1 = v["link1.length"] * np.stack([np.cos(th1 + v["q1.offset"]), np.sin(th1 + v["q1.offset"])], 1)
    E2 = np.array([v["base.d"], 0.0]) + v["link4.length"] * np.stack([np.cos(th2), np.sin(th2)], 1)
    # tip: the upper intersection of the circles |P - E1| = link2.length and |P - E2| = link3.length
    l2, l3 = v["link2.length"], v["link3.length"]
    e = E2 - E1
    d = np.linalg.norm(e, axis=1, keepdims=True)
    along = (l2 ** 2 - l3 ** 2 + d ** 2) / (2 * d)
    across = np.sqrt(l2 ** 2 - along ** 2)
    P = E1 + along * e / d + across * np.stack([-e[:, 1], e[:, 0]], 1) / d
    # q2 reads theta2 through the joint offset: theta2 = -(q2 + q2.offset)
    q = np.stack([th1, -th2 - v["q2.offset"]], 1)
    return {"q": q, "y": np.column_stack([P, np.zeros(n)])}


@register_example("closed_loop")
def _example() -> ClosedLoopProblem:
    """The planar five-bar, 8 exact rows, Lagrange, every parameter free from a start 2 cm / 1 deg off."""
    mech = planar_five_bar()
    data = planar_five_bar_rows(mech, 8, np.random.default_rng(0))
    start = mech.params.nominal + np.array([0.01, 0.02, -0.02, 0.02, -0.01, -0.01, 0.02])
    return closed_loop(mech, data, ClosedLoopOptions(enforce=Lagrange(), theta0=start))
