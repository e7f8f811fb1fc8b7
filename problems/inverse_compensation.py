"""inverse_compensation: joint commands that make the real (calibrated) robot reach what the nominal model would.

The controller believes the nominal parameters p_nom; the robot really follows p_real (a calibration result).
For a target pose T_t (by default T_t = T(q_cmd, p_nom), the pose the controller expects at its command q_cmd),
the compensated command q solves

    constraint (default):   min_q  0.5 |q - q_cmd|^2_F + 0.5 w_s |q - q_prev|^2_F
                            s.t.   e(q) = 0,   lower <= q <= upper,   q_j = q_cmd,j for the joints not in F
    least_squares:          min_q  0.5 |e(q) / s|^2 + 0.5 eps |q - q_cmd|^2_F + 0.5 w_s |q - q_prev|^2_F

with F the compensating joints, e the residual of the real robot against the target:
    target 'pose':     e = [p(q, p_real) - p_t [m];  log(R_t' R(q, p_real)) [rad]]
    target 'position': e = D (p(q, p_real) - p_t) [m], D = ``directions`` (k x 3 rows; default the identity): a
                       plane normal as D keeps the tool point on a plane (003 section 2), etc.
q_prev is the previous point of a trajectory (smoothness term, weight w_s; 0 for single targets). The constraint
form puts the residual at the solver tolerance wherever the target is reachable and picks, among the solutions,
the one closest to the command; where Ipopt finds it infeasible the target is unreachable and the least-squares
form gives the closest reachable pose and its residual. The loop over the targets (constraint solve, least-squares
fallback, trajectory warm start) is a method, ``kinecal.solvers.compensation.TargetwiseCompensation``; the problem
maps its Solution back to a ``Compensation`` (``problem.answer(solution)``).

``order``: 'exact' (the default: e as above), 1 or 2: e replaced by its Taylor expansion in q about q_cmd at the
real parameters, e(q_cmd) + J dq (+ 0.5 dq' H_k dq), which is 000 section 4's first-order reverse
transformation [J_real] dq + f = 0 (and a second-order joint-space series); 000's own second-order series in the
parameter errors (eq 4.6-4.9) are the orders 'series1' and 'series2':

    e(q_cmd + dq, p_real) ~ f + J_r dq [+ 1/2 dq' H_r,k dq]                                (000 eq 4.6, 4.7)
    f = e(q_cmd, p_nom) + E dp [+ 1/2 dp' E_k dp],   dp = p_real - p_nom                  (000 eq 4.8)

with J_r, H_r the joint Jacobian and Hessians of the real robot at q_cmd (000: "the correction terms refer to the
real robot") and E, E_k the parameter Jacobian and Hessians of the ideal robot (the source terms "refer to the ideal
robot"); 'series1' keeps the terms in [] out, 'series2' keeps them (second order in the errors). The problem
solves the truncated equation e_series(q) = 0 with the NLP; ``series_correction`` gives 000's closed-form series
inversion of the same equation (eq 4.9, reconstructed: the OCR lost it),

    dq1 = -J_r^-1 f,   dq2 = -J_r^-1 (f + 1/2 dq1' H_r dq1)                     (square J_r: 6 joints, pose target)

which agrees with the NLP solution of 'series2' to third order in the errors. With joint-offset errors only the
exact order gives dq = -dp_offsets (000 eq 4.10) to solver precision.

Data enter as the NLP parameter vector p = [T_t (12: position, then R column by column), q_cmd (n), q_prev (n),
w_s (1), p_real (len(params)), p_nom (len(params))], so one built solver serves every target, trajectory and
calibration (p_nom is read by the series orders only). The problem's own p and x0 are those of its first target;
``problem.for_target(i, ...)`` gives the statement of target i.

    problem = inverse_compensation(chain, CompensationData(p_real, Q))
    answer = problem.answer(solve(problem, TargetwiseCompensation()))       # a Compensation, one row per target
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from kinecal.models import transforms as tf
from kinecal.models.common import BoundedCache, frozen_array
from .measurements import DataError
from .metrics import pose_distance
from .problem import NlpProblem
from .registry import register, register_example

ORDERS = ("exact", 1, 2, "series1", "series2")
REACH_TOL = 1e-9  # |e| [m, rad] below which a target counts as reached (exact order)


class CompensationError(ValueError):
    """A compensation request that does not fit the chain (joint, target, option)."""


@dataclass(frozen=True)
class CompensationOptions:
    target: str = "pose"  # 'pose' or 'position'
    directions: tuple | None = None  # k x 3 position error directions to cancel (target 'position')
    joints: tuple | str | None = None  # compensating joints (default every joint); the others keep the command
    formulation: str = "constraint"  # 'constraint' or 'least_squares'
    order: str | int = "exact"  # 'exact', 1, 2, 'series1' or 'series2' (see the module docstring)
    limits: tuple | None = None  # (lower, upper) per joint, default the skeleton's limits
    residual_scale_m: float = 1e-3  # s of the least-squares form: position [m] (rotation: s / 1 m [rad])
    regularisation: float = 1e-8  # eps of the least-squares form


@dataclass(frozen=True)
class CompensationData:
    """p_real: the real robot's parameters (full vector of chain.params); q_cmd: N x n joint commands of the
    controller; targets: N x 4 x 4 target poses (default T(q_cmd, p_nominal)); p_nominal: default nominal."""

    p_real: np.ndarray
    q_cmd: np.ndarray
    targets: np.ndarray | None = None
    p_nominal: np.ndarray | None = None

    def resolved_targets(self, chain) -> np.ndarray:
        if self.targets is not None:
            T = np.asarray(self.targets, float)
            if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) != len(self.q_cmd):
                raise DataError(f"targets: expected {len(self.q_cmd)} x 4 x 4 poses (one per command), "
                                f"got shape {T.shape}")
            return T
        pn = chain.params.nominal if self.p_nominal is None else np.asarray(self.p_nominal, float)
        return chain.fk_many(self.q_cmd, pn)


def _order(order):
    if order in ORDERS:
        return order
    if isinstance(order, str) and order.strip() in ("1", "2"):
        return int(order)
    raise CompensationError(f"order={order!r}: expected one of 'exact', 1, 2, 'series1', 'series2'")


def compensating_mask(chain, joints) -> np.ndarray:
    names = chain.joint_names
    if joints is None:
        return np.ones(len(names), bool)
    if isinstance(joints, str):
        joints = [s.strip() for s in joints.split(",") if s.strip()]
    for j in joints:
        if j not in names:
            raise CompensationError(f"compensating joint '{j}' is not a joint of the chain ({', '.join(names)})")
    if not len(joints):
        raise CompensationError(f"no compensating joint given; name at least one of {', '.join(names)}")
    return np.array([n in joints for n in names])


def _directions(opts) -> np.ndarray:
    if opts.directions is None:
        return np.eye(3)
    D = np.atleast_2d(np.asarray(opts.directions, float))
    if D.shape[1] != 3 or not 1 <= len(D) <= 3 or not np.all(np.isfinite(D)):
        raise CompensationError(f"directions: expected 1 to 3 rows of 3 numbers, got shape {D.shape}")
    return D


def residual_names(opts) -> tuple:
    if opts.target == "pose":
        return ("x", "y", "z", "rx", "ry", "rz")
    return tuple(f"d{k}" for k in range(len(_directions(opts))))


def _directions_key(opts):
    return None if opts.directions is None else tuple(float(v) for v in np.ravel(opts.directions))


def _function_key(opts, free) -> tuple:
    """Everything besides the chain's structure that shapes f, g and e."""
    return (opts.target, _directions_key(opts), opts.formulation, _order(opts.order),
            tuple(bool(v) for v in free), float(opts.residual_scale_m), float(opts.regularisation))


_FUNCTION_CACHE = BoundedCache(32)


def _functions(chain, opts, free):
    """f(x, p), g(x, p) (g None for least squares) and e(x, p), built once per chain structure and options."""
    order = _order(opts.order)
    key = (chain.fingerprint,) + _function_key(opts, free)
    hit = _FUNCTION_CACHE.get(key)
    if hit is not None:
        return hit
    n, npar = chain.n_joints, len(chain.params)
    x = ca.SX.sym("q", n)
    p = ca.SX.sym("p", 12 + 2 * n + 1 + 2 * npar)
    Tt = _target_matrix(p[0:12])
    q_cmd, q_prev, w_s = p[12:12 + n], p[12 + n:12 + 2 * n], p[12 + 2 * n]
    p_real, p_nom = p[13 + 2 * n:13 + 2 * n + npar], p[13 + 2 * n + npar:]
    e = _target_residual(chain, opts, Tt, x, p_real)
    if order in ("series1", "series2"):
        e = _series_function(chain, opts, order)(x, p[0:12], q_cmd, p_real, p_nom)
    elif order != "exact":
        # Taylor expansion of e in q about the command, at the real parameters (000 section 4 for order 1)
        dq = x - q_cmd
        J = ca.jacobian(e, x)
        e0, J0 = ca.substitute(e, x, q_cmd), ca.substitute(J, x, q_cmd)
        series = e0 + ca.mtimes(J0, dq)
        if order == 2:
            quad = [ca.mtimes([dq.T, ca.substitute(ca.hessian(e[k], x)[0], x, q_cmd), dq]) for k in range(e.shape[0])]
            series = series + 0.5 * ca.vertcat(*quad)
        e = series
    mask = ca.DM(np.asarray(free, float))
    d_cmd, d_prev = (x - q_cmd) * mask, (x - q_prev) * mask
    move = 0.5 * ca.dot(d_cmd, d_cmd)
    smooth = 0.5 * w_s * ca.dot(d_prev, d_prev)
    if opts.formulation == "constraint":
        f = ca.Function("f", [x, p], [move + smooth])
        g = ca.Function("g", [x, p], [e])
    elif opts.formulation == "least_squares":
        es = e / opts.residual_scale_m
        f = ca.Function("f", [x, p], [0.5 * ca.dot(es, es) + opts.regularisation * move + smooth])
        g = None
    else:
        raise CompensationError(f"formulation '{opts.formulation}': expected 'constraint' or 'least_squares'")
    return _FUNCTION_CACHE.put(key, (f, g, ca.Function("e", [x, p], [e])))


def _target_matrix(t12):
    return ca.vertcat(ca.horzcat(ca.reshape(t12[3:12], 3, 3), t12[0:3]), ca.DM([[0, 0, 0, 1]]))


def _target_residual(chain, opts, Tt, q, p_real):
    T = chain.symbolic_fk(q, p_real)
    if opts.target == "pose":
        return tf.pose_error(Tt, T)
    if opts.target == "position":
        return ca.mtimes(ca.DM(_directions(opts)), T[:3, 3] - Tt[:3, 3])
    raise CompensationError(f"target '{opts.target}': expected 'pose' or 'position'")


_SERIES_CACHE = BoundedCache(16)


def _series_terms(chain, opts, order):
    """Function (q_cmd, t12, p_real, p_nom) -> (f, J_r, H_r) of 000 eqs 4.6-4.8 (H_r stacked k x n x n as
    (k n) x n; zero for 'series1'), the source term f expanded in dp = p_real - p_nom about the ideal robot."""
    key = (chain.fingerprint, opts.target, _directions_key(opts), order)
    hit = _SERIES_CACHE.get(key)
    if hit is not None:
        return hit
    n, npar = chain.n_joints, len(chain.params)
    qs, ts, pr, pn = (ca.SX.sym("q", n), ca.SX.sym("t", 12), ca.SX.sym("pr", npar), ca.SX.sym("pn", npar))
    e = _target_residual(chain, opts, _target_matrix(ts), qs, pr)
    m = e.shape[0]
    dp = pr - pn
    at_nom = lambda expr: ca.substitute(expr, pr, pn)  # noqa: E731  (the ideal robot: source terms, eq 4.8)
    E = ca.jacobian(e, pr)
    f = at_nom(e) + ca.mtimes(at_nom(E), dp)
    J = ca.jacobian(e, qs)
    H = ca.DM.zeros(m * n, n)
    if order == "series2":
        f = f + 0.5 * ca.vertcat(*[ca.mtimes([dp.T, at_nom(ca.hessian(e[k], pr)[0]), dp]) for k in range(m)])
        H = ca.vertcat(*[ca.hessian(e[k], qs)[0] for k in range(m)])
    out = ca.Function("series_terms", [qs, ts, pr, pn], [f, J, H], ["q_cmd", "t", "p_real", "p_nom"],
                      ["f", "J_r", "H_r"])
    return _SERIES_CACHE.put(key, out)


def _series_function(chain, opts, order):
    """e_series(q, t12, q_cmd, p_real, p_nom) = f + J_r dq (+ 1/2 dq' H_r,k dq), dq = q - q_cmd (eq 4.6)."""
    n = chain.n_joints
    terms = _series_terms(chain, opts, order)
    q, t, qc, pr, pn = (ca.SX.sym("q", n), ca.SX.sym("t", 12), ca.SX.sym("qc", n),
                        ca.SX.sym("pr", terms.size1_in(2)), ca.SX.sym("pn", terms.size1_in(3)))
    f, J, H = terms(qc, t, pr, pn)
    dq = q - qc
    e = f + ca.mtimes(J, dq)
    if order == "series2":
        m = f.shape[0]
        e = e + 0.5 * ca.vertcat(*[ca.mtimes([dq.T, H[k * n:(k + 1) * n, :], dq]) for k in range(m)])
    return ca.Function("e_series", [q, t, qc, pr, pn], [e])


def series_correction(chain, data: "CompensationData", options: "CompensationOptions | None" = None) -> np.ndarray:
    """000 eq 4.9: closed-form series inversion of eq 4.6, N x n joint corrections dq (rad, m) for order
    'series1' (dq = -J_r^-1 f) or 'series2' (dq = -J_r^-1 (f + 1/2 dq1' H_r dq1), dq1 = -J_r^-1 f).

    Needs a square system: every joint compensating and as many residual components as joints (pose target on
    a 6-joint arm)."""
    opts = options or CompensationOptions(order="series2")
    order = _order(opts.order)
    if order not in ("series1", "series2"):
        raise CompensationError(f"series_correction: order={order!r}, expected 'series1' or 'series2'")
    n = chain.n_joints
    if opts.joints is not None and not compensating_mask(chain, opts.joints).all():
        raise CompensationError("series_correction: every joint must compensate (eq 4.9 inverts the square J_r)")
    Q = np.atleast_2d(np.asarray(data.q_cmd, float))
    if Q.shape[1] != n:
        raise DataError(f"q_cmd: expected N x {n} joint commands, got shape {Q.shape}")
    T = data.resolved_targets(chain)
    p_real = np.asarray(data.p_real, float)
    p_nom = chain.params.nominal if data.p_nominal is None else np.asarray(data.p_nominal, float)
    terms = _series_terms(chain, opts, order)
    out = np.zeros_like(Q)
    for i, q in enumerate(Q):
        t12 = np.concatenate([T[i, :3, 3], T[i, :3, :3].T.ravel()])
        f, J, H = (np.asarray(v) for v in terms(q, t12, p_real, p_nom))
        if J.shape[0] != n:
            raise CompensationError(f"series_correction: {J.shape[0]} residual components for {n} joints: J_r is "
                                    "not square (use the NLP orders)")
        f = f.ravel()
        dq = -np.linalg.solve(J, f)
        if order == "series2":
            Hk = H.reshape(J.shape[0], n, n)
            dq = -np.linalg.solve(J, f + 0.5 * np.einsum("kij,i,j->k", Hk, dq, dq))
        out[i] = dq
    return out


def parameter_vector(T_target, q_cmd, q_prev, w_smooth, p_real, p_nominal) -> np.ndarray:
    """The NLP parameter vector p of one target (layout in the module docstring)."""
    T = np.asarray(T_target, float)
    return np.concatenate([T[:3, 3], T[:3, :3].T.ravel(), np.ravel(q_cmd), np.ravel(q_prev), [float(w_smooth)],
                           np.ravel(p_real), np.ravel(p_nominal)])


def _problem_fingerprint(chain, opts, free) -> str:
    """Equal for statements whose f and g are the same graph: a solver built for one serves the other."""
    return f"inverse_compensation:{chain.fingerprint}:{_function_key(opts, free)!r}"


@dataclass(frozen=True, kw_only=True)
class InverseCompensationProblem(NlpProblem):
    """The compensation NLP of the module docstring over the joints q (x_names: the chain's joints), stated for
    its first target (p, x0); ``for_target(i)`` states target i. Domain data, read-only:

        targets        N x 4 x 4 target poses T_t
        q_cmd          N x n joint commands of the controller [rad, m]
        p_real         the real robot's parameters; p_nominal: the controller's (read by the series orders)
        options        the CompensationOptions it was built with
        residual       e(q, p) of the chosen order; exact_residual: e(q, p) of the exact kinematics (order 'exact')
        residual_names the components of e ('x'..'rz' for a pose target, 'd0'.. for directions)
        chain          the chain (exact kinematics for ``answer``; its structure built f, g)
    """

    targets: np.ndarray
    q_cmd: np.ndarray
    p_real: np.ndarray
    p_nominal: np.ndarray
    options: CompensationOptions
    residual: object
    exact_residual: object
    residual_names: tuple = ()
    chain: object = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        super().__post_init__()
        for k in ("targets", "q_cmd", "p_real", "p_nominal"):
            object.__setattr__(self, k, frozen_array(getattr(self, k)))
        object.__setattr__(self, "residual_names", tuple(self.residual_names))
        N, n = self.q_cmd.shape
        if self.targets.shape != (N, 4, 4) or n != len(self.x0):
            raise CompensationError(f"{self.name}: {self.targets.shape} targets and {self.q_cmd.shape} commands for "
                                    f"{len(self.x0)} joints: expected N x 4 x 4 and N x {len(self.x0)}")

    @property
    def n_targets(self) -> int:
        return len(self.q_cmd)

    @property
    def order(self):
        """The expansion order of e: 'exact', 1, 2, 'series1' or 'series2'."""
        return _order(self.options.order)

    def target_parameters(self, i: int, q_prev=None, smooth: float = 0.0) -> np.ndarray:
        """The NLP parameter vector p of target i (q_prev default its command; smooth: w_s)."""
        q_prev = self.q_cmd[i] if q_prev is None else q_prev
        return parameter_vector(self.targets[i], self.q_cmd[i], q_prev, smooth, self.p_real, self.p_nominal)

    def for_target(self, i: int, x0=None, q_prev=None, smooth: float = 0.0) -> "InverseCompensationProblem":
        """The statement of target i: p of target i, start x0 (default its command; the compensating joints clipped
        into their bounds, the others at the command, which they keep)."""
        x0 = self.q_cmd[i] if x0 is None else np.asarray(x0, float)
        lo = -np.inf if self.lbx is None else self.lbx
        hi = np.inf if self.ubx is None else self.ubx
        x0 = np.where(self.free, np.clip(x0, lo, hi), self.q_cmd[i])
        return replace(self, p=self.target_parameters(i, q_prev, smooth), x0=x0)

    def least_squares_form(self) -> "InverseCompensationProblem":
        """The same statement in the least-squares formulation (the closest reachable pose where e = 0 has no
        solution): same data, bounds and start."""
        if self.options.formulation == "least_squares":
            return self
        opts = replace(self.options, formulation="least_squares")
        f, _, e = _functions(self.chain, opts, self.free)
        return replace(self, f=f, g=None, lbg=None, ubg=None, g_names=(), options=opts, residual=e,
                       fingerprint=_problem_fingerprint(self.chain, opts, self.free))

    def exact_error(self, i: int, q) -> np.ndarray:
        """e(q) of target i with the exact kinematics of the real robot [m, rad], whatever the order."""
        return np.asarray(self.exact_residual(q, self.target_parameters(i))).ravel()

    def answer(self, solution) -> "Compensation":
        """The Compensation of a Solution: of ``TargetwiseCompensation`` (x: the N x n compensated joints stacked
        row by row, per-target status in ``extra``), or of a plain NLP solve of a single-target problem."""
        N, n = self.q_cmd.shape
        x = np.asarray(solution.x, float)
        if x.size != N * n:
            raise CompensationError(f"{self.name}: a Solution of {x.size} values for {N} targets x {n} joints: "
                                    "solve every target with kinecal.solvers.compensation.TargetwiseCompensation()")
        Q = x.reshape(N, n)
        extra = solution.extra
        if "reachable" in extra:
            reachable = np.array(extra["reachable"], bool)
            status, iterations = tuple(extra["status"]), np.array(extra["iterations"], int)
        else:  # one target solved as a plain NLP: reached when solved and (exact order) its residual vanishes
            exact = self.order == "exact"
            reachable = np.array([bool(solution.success) and (not exact or np.linalg.norm(self.exact_error(0, Q[0]))
                                                              <= REACH_TOL)])
            status, iterations = (solution.status,), np.array([solution.iterations])
        pos, rot = pose_distance(self.chain.fk_many(Q, self.p_real), self.targets)
        pos0, rot0 = pose_distance(self.chain.fk_many(self.q_cmd, self.p_real), self.targets)
        residual = np.array([self.exact_error(i, Q[i]) for i in range(N)])
        return Compensation(q=Q.copy(), reachable=reachable, status=status, pos_err_m=pos, rot_err_rad=rot,
                            residual=residual, uncompensated_pos_err_m=pos0, uncompensated_rot_err_rad=rot0,
                            iterations=iterations, build_s=float(solution.build_s), solve_s=float(solution.solve_s),
                            options=self.options, residual_names=self.residual_names)


@register("inverse_compensation")
def inverse_compensation(chain, data: CompensationData,
                         options: CompensationOptions | None = None) -> InverseCompensationProblem:
    """Joint commands that make the real (calibrated) robot reach the nominal model's pose or position."""
    opts = options or CompensationOptions()
    if chain.compliant:
        raise CompensationError("inverse_compensation: chains with gravity compliance (joint inputs beyond q) are "
                                f"not supported (compliant joints: {[chain.joint_names[i] for i in chain.compliant]})")
    n = chain.n_joints
    Q = np.atleast_2d(np.asarray(data.q_cmd, float))
    if Q.shape[1] != n or not len(Q):
        raise DataError(f"q_cmd: expected N x {n} joint commands, got shape {Q.shape}")
    p_real = np.asarray(data.p_real, float)
    if p_real.shape != (len(chain.params),):
        raise DataError(f"p_real: expected {len(chain.params)} parameter values, got shape {p_real.shape}")
    free = compensating_mask(chain, opts.joints)
    f, g, e = _functions(chain, opts, free)
    # the exact kinematics judge every order's result (reachability, reported residuals)
    e_exact = _functions(chain, replace(opts, order="exact", formulation="least_squares"), free)[2]
    lo, hi = chain.skeleton.limits if opts.limits is None else np.asarray(opts.limits, float)
    T = data.resolved_targets(chain)
    p_nom = chain.params.nominal if data.p_nominal is None else np.asarray(data.p_nominal, float)
    m = e.size1_out(0)
    names = residual_names(opts)
    return InverseCompensationProblem(
        name="inverse_compensation",
        x_names=tuple(chain.joint_names),
        units=tuple("rad" if j.kind == "R" else "m" for j in chain.skeleton.joints),
        x0=Q[0], free=free, lbx=np.asarray(lo, float), ubx=np.asarray(hi, float),
        f=f, g=g, p=parameter_vector(T[0], Q[0], Q[0], 0.0, p_real, p_nom),
        lbg=None if g is None else np.zeros(m), ubg=None if g is None else np.zeros(m),
        g_names=() if g is None else tuple(f"target[{c}]" for c in names),
        fingerprint=_problem_fingerprint(chain, opts, free),
        info={"chain": chain.name, "model": chain.model, "target": opts.target, "order": _order(opts.order),
              "formulation": opts.formulation, "n_rows": len(Q)},
        targets=T, q_cmd=Q, p_real=p_real, p_nominal=p_nom, options=opts, residual=e, exact_residual=e_exact,
        residual_names=names, chain=chain,
    )


@register_example("inverse_compensation")
def _example():
    """UR5 (model 'xdh') with simulated g/gamma errors (sd 1 mm, 1 mrad): the pose of one command."""
    from kinecal.models import load_robot

    from . import simulate

    chain = load_robot("ur5", model="xdh")
    p_real = simulate.perturbed_parameters(chain, 1e-3, 1e-3, np.random.default_rng(0),
                                           chain.params.match("*.g,*.gamma"))
    return inverse_compensation(chain, CompensationData(p_real, np.array([[0.3, -1.2, 1.4, -1.0, 1.2, 0.4]])))


# -------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Compensation:
    """Compensated commands (N x n), per row: reachable (bool), solver status, residual position [m] and rotation
    [rad] of the real robot at q against the target (exact kinematics, whatever the order; problems.metrics'
    pose_distance), the residual vector of the chosen target kind (components ``residual_names``), and the
    predicted residual without compensation (q = q_cmd)."""

    q: np.ndarray
    reachable: np.ndarray
    status: tuple
    pos_err_m: np.ndarray
    rot_err_rad: np.ndarray
    residual: np.ndarray
    uncompensated_pos_err_m: np.ndarray
    uncompensated_rot_err_rad: np.ndarray
    iterations: np.ndarray
    build_s: float = 0.0
    solve_s: float = 0.0
    options: CompensationOptions | None = None
    residual_names: tuple = ()
