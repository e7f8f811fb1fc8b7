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
form gives the closest reachable pose and its residual (``compensate`` does that and reports it).

``order``: 'exact' (the default: e as above), 1 or 2: e replaced by its Taylor expansion in q about q_cmd at the
real parameters, e(q_cmd) + J dq (+ 0.5 dq' H_k dq), which is 000 section 4's first-order reverse
transformation [J_real] dq + f = 0 (and a second-order joint-space series); 000's own second-order series in the
parameter errors (eq 4.6-4.9) is issue 6's to add here as another ``order`` value, not as a copy of this problem.

Data enter as the NLP parameter vector p = [T_t (12: position, then R column by column), q_cmd (n), q_prev (n),
w_s (1), p_real (len(params))], so one built solver serves every target, trajectory and calibration.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from kinecal.models import transforms as tf
from .measurements import DataError
from .registry import register
from .spec import NlpSpec

ORDERS = ("exact", 1, 2)


class CompensationError(ValueError):
    """A compensation request that does not fit the chain (joint, target, option)."""


@dataclass(frozen=True)
class CompensationOptions:
    target: str = "pose"  # 'pose' or 'position'
    directions: tuple | None = None  # k x 3 position error directions to cancel (target 'position')
    joints: tuple | str | None = None  # compensating joints (default every joint); the others keep the command
    formulation: str = "constraint"  # 'constraint' or 'least_squares'
    order: str | int = "exact"  # 'exact', 1 or 2 (see the module docstring)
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
    if order in ("exact", 1, 2):
        return order
    if isinstance(order, str) and order.strip() in ("1", "2"):
        return int(order)
    raise CompensationError(f"order={order!r}: expected one of 'exact', 1, 2")


def compensating_mask(chain, joints) -> np.ndarray:
    names = chain.joint_names
    if joints is None:
        return np.ones(len(names), bool)
    if isinstance(joints, str):
        joints = [s.strip() for s in joints.split(",") if s.strip()]
    for j in joints:
        if j not in names:
            raise CompensationError(f"compensating joint '{j}' is not a joint of the chain ({', '.join(names)})")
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


_FUNCTION_CACHE: dict = {}


def _functions(chain, opts, free):
    """f(x, p), g(x, p) (g None for least squares) and e(x, p), built once per chain and options."""
    order = _order(opts.order)
    key = (id(chain), opts.target, None if opts.directions is None else tuple(np.ravel(opts.directions)),
           opts.formulation, order, tuple(free), opts.residual_scale_m, opts.regularisation)
    hit = _FUNCTION_CACHE.get(key)
    if hit is not None and hit[0] is chain:
        return hit[1]
    n, npar = chain.n_joints, len(chain.params)
    x = ca.SX.sym("q", n)
    p = ca.SX.sym("p", 12 + 2 * n + 1 + npar)
    Tt = ca.vertcat(ca.horzcat(ca.reshape(p[3:12], 3, 3), p[0:3]), ca.DM([[0, 0, 0, 1]]))
    q_cmd, q_prev, w_s, p_real = p[12:12 + n], p[12 + n:12 + 2 * n], p[12 + 2 * n], p[13 + 2 * n:]
    T = chain.symbolic_fk(x, p_real)
    if opts.target == "pose":
        e = tf.pose_error(Tt, T)
    elif opts.target == "position":
        e = ca.mtimes(ca.DM(_directions(opts)), T[:3, 3] - Tt[:3, 3])
    else:
        raise CompensationError(f"target '{opts.target}': expected 'pose' or 'position'")
    if order != "exact":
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
    out = (f, g, ca.Function("e", [x, p], [e]))
    _FUNCTION_CACHE[key] = (chain, out)
    return out


def parameter_vector(T_target, q_cmd, q_prev, w_smooth, p_real) -> np.ndarray:
    """The NLP parameter vector p of one target (layout in the module docstring)."""
    T = np.asarray(T_target, float)
    return np.concatenate([T[:3, 3], T[:3, :3].T.ravel(), np.ravel(q_cmd), np.ravel(q_prev), [float(w_smooth)],
                           np.ravel(p_real)])


@register("inverse_compensation")
def inverse_compensation(chain, data: CompensationData, options: CompensationOptions | None = None) -> NlpSpec:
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
    lo, hi = chain.skeleton.limits if opts.limits is None else np.asarray(opts.limits, float)
    T = data.resolved_targets(chain)
    m = e.size1_out(0)
    names = residual_names(opts)
    return NlpSpec(
        problem="inverse_compensation",
        x_names=tuple(chain.joint_names),
        units=tuple("rad" if j.kind == "R" else "m" for j in chain.skeleton.joints),
        x0=Q[0].copy(), free=free, lbx=np.asarray(lo, float), ubx=np.asarray(hi, float),
        f=f, g=g, p=parameter_vector(T[0], Q[0], Q[0], 0.0, p_real),
        lbg=None if g is None else np.zeros(m), ubg=None if g is None else np.zeros(m),
        g_names=() if g is None else tuple(f"target[{c}]" for c in names),
        meta={"residual": e, "targets": T, "q_cmd": Q, "p_real": p_real, "options": opts, "chain": chain.name},
    )


# -------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Compensation:
    """Compensated commands (N x n), per row: reachable (bool), solver status, residual position [m] and rotation
    [rad] of the real robot at q against the target (exact kinematics, whatever the order), the residual vector
    of the chosen target kind, and the predicted residual without compensation (q = q_cmd)."""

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
    meta: dict = field(default_factory=dict)


def compensate(chain, data: CompensationData, options: CompensationOptions | None = None, trajectory=False,
               smooth: float = 0.0, reach_tol: float = 1e-9, solver_options: dict | None = None) -> Compensation:
    """Solve inverse_compensation for every row of data.q_cmd with one built solver (re-solved with p = target).

    trajectory=True warm-starts each point from the previous solution (shifted by the command's increment) and
    adds the smoothness term with weight ``smooth``. A row is reachable when its constraint solve succeeds with
    |e| <= reach_tol [m, rad] (exact kinematics, for the exact order); otherwise the least-squares form is solved
    from the same start and the row is reachable when its residual is within reach_tol, else reported with
    reachable False and the closest pose found. Ipopt's tol defaults to 1e-12 here (``solver_options``)."""
    from kinecal.solvers import NlpSolver

    opts = options or CompensationOptions()
    spec = inverse_compensation(chain, data, opts)
    # joint limits are hard: no bound relaxation (Ipopt relaxes by 1e-8 by default)
    solver_options = {"ipopt.tol": 1e-12, "ipopt.bound_relax_factor": 0.0, **(solver_options or {})}
    solver = NlpSolver(spec, ipopt_options=solver_options)
    ls_solver, ls_spec = None, None
    T, Q, p_real = spec.meta["targets"], spec.meta["q_cmd"], spec.meta["p_real"]
    N, n = Q.shape
    e_exact = _functions(chain, replace(opts, order="exact", formulation="least_squares"), spec.free)[2]
    out_q = np.zeros((N, n))
    reach = np.zeros(N, bool)
    status, iters, res_rows = [], np.zeros(N, int), []
    solve_s = 0.0
    prev = None
    for i in range(N):
        q_prev = Q[i] if prev is None else prev
        x0 = Q[i] if (prev is None or not trajectory) else prev + (Q[i] - Q[i - 1])
        x0 = np.where(spec.free, np.clip(x0, spec.lbx, spec.ubx), Q[i])
        p = parameter_vector(T[i], Q[i], q_prev, smooth if trajectory else 0.0, p_real)
        sp = replace(spec, p=p, x0=x0)
        r = solver.solve(sp) if opts.formulation == "constraint" else None
        ok = r is not None and r.success
        if ok:
            err = np.asarray(e_exact(r.x, p)).ravel()
            ok = np.linalg.norm(err) <= reach_tol if opts.order == "exact" else True
        if r is None or not ok:
            if ls_solver is None:
                ls_spec = inverse_compensation(chain, data, replace(opts, formulation="least_squares"))
                ls_solver = NlpSolver(ls_spec, ipopt_options=solver_options)
            r2 = ls_solver.solve(replace(ls_spec, p=p, x0=x0))
            solve_s += r2.solve_s
            err = np.asarray(e_exact(r2.x, p)).ravel()
            # reachable when the least-squares form drives the residual to zero (order 'exact': exact kinematics)
            ok = bool(r2.success and (opts.order != "exact" or np.linalg.norm(err) <= reach_tol))
            r = r2
        solve_s += r.solve_s
        out_q[i], reach[i] = r.x, ok
        status.append(r.status)
        iters[i] = r.iterations
        prev = r.x
    Tr = chain.fk_many(out_q, p_real)
    T0 = chain.fk_many(Q, p_real)
    pos, rot = _pose_errors(Tr, T)
    pos0, rot0 = _pose_errors(T0, T)
    res_rows = np.array([np.asarray(e_exact(out_q[i], parameter_vector(T[i], Q[i], Q[i], 0.0, p_real))).ravel()
                         for i in range(N)])
    return Compensation(q=out_q, reachable=reach, status=tuple(status), pos_err_m=pos, rot_err_rad=rot,
                        residual=res_rows, uncompensated_pos_err_m=pos0, uncompensated_rot_err_rad=rot0,
                        iterations=iters, build_s=solver.build_s + (ls_solver.build_s if ls_solver else 0.0),
                        solve_s=solve_s, meta={"options": opts, "residual_names": residual_names(opts)})


def _pose_errors(T, T_target):
    pos = np.linalg.norm(T[:, :3, 3] - T_target[:, :3, 3], axis=1)
    rot = np.array([tf.rotation_angle(T_target[i, :3, :3].T @ T[i, :3, :3]) for i in range(len(T))])
    return pos, rot
