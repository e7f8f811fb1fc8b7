"""Errors in variables: the joint readings are measurements too (the implicit-loop view of Wampler, Hollerbach
and Arai, 1995), an option of open_chain_ls (``OpenChainOptions(joint_noise_rad=...)``).

Model of one row: the reading q_m = q + e, e ~ N(0, diag(s^2)) (s [rad] per joint, 0 for an exact input such as
a gravity torque), and the sensor's y = f(x, q) + v, v ~ N(0, diag(1 / w^2)) (w = 1/sd per component, 0 where not
measured). In weighted units r0(x, q) = w * (f(x, q) - y) and the row's corrections u = e / s (scaled, ~ N(0, I))
enter through A = d r0 / d q * diag(s) (nr x nq). The maximum-likelihood fit of x and of every row's u,

    min_x  sum_rows min_u  |r0(x, q_m + s u)|^2 + |u|^2,

keeps its NLP's shape independent of N (the design's rule): each row's u is eliminated inside the per-row
residual Function, which therefore keeps the interface r(x, q, y, w) of LeastSquaresProblem and needs no solver
change. The row's q input is augmented, q_e = [q, s] (2 nq values), so one built (and compiled) Function serves
every noise level and Monte Carlo draw.

  steps = 0 (default): one Gauss-Newton step from u = 0, i.e. the first-order (linearised implicit-loop, total
      least squares) form. Its value is the whitened residual
          r = L^-1 r0(x, q_m),   L L' = M = I + A A'   (Cholesky, M = the row's covariance in weighted units:
                                                        Sigma_row = Sigma_y + J_q diag(s^2) J_q')
      so |r|^2 = r0' M^-1 r0 = min_u |r0 + A u|^2 + |u|^2 (the Schur complement of the row's u block).
  steps = k >= 1: the row's u iterated k more Gauss-Newton steps, u <- u - (I - A'M^-1 A)(A' r0 + u) (the
      push-through form of (A'A + I)^-1, only nr x nr factors), re-linearised at q_m + s u each time; the residual
      is then L^-1 (r0 - A u) at the last u, whose square is the exact profile |r0|^2 + |u|^2 at a fixed point.

The Gauss-Newton Hessian the solvers form from this residual, J'J with J = dr/dx, is the Fisher information of the
marginal model up to the term of the covariance's dependence on x (0.5 tr(M^-1 dM M^-1 dM), second order in s);
its inverse gives the standard errors of the EIV model.

Log-determinant. The marginal likelihood has, per row, -0.5 (|r|^2 + log det M) with M depending on x through J_q.
With s given, log det M changes with x only through the change of J_q, by O(s^2 |dJ_q|), negligible against |r|^2
for calibration-sized parameter errors: the fit over x omits it (so it stays a least-squares problem). When s is
estimated it decides the answer (|r|^2 alone falls without bound as s grows), so ``profile_nll`` includes it: the
search solvers.profile.estimate_joint_noise_scale minimises sum_rows (|r|^2 + log det M) over one common factor c
of s (``with_scale``: c * s0), re-fitting x at each c (a profile likelihood; x itself is fitted without the log
det term). This module states the likelihood; the search is a solver's.

Measured (studies/errors_in_variables.py, tests): the Monte Carlo spread reaches the Cramer-Rao bound of this model
(0.99-1.01) where least squares loses up to 1.9x; the iterated form moved the estimates by < 0.02 bound sd at
0.05 deg. Not removed by either form, nor by a correction of the mean curvature 0.5 s^2 d2r0/dq2: with the joint
noise on two joints only (0.05 deg, 40 rows) the estimates carry a bias of ~0.2 of their sd (rms over the
parameters; the functional model's incidental corrections), small against least squares' 6x larger spread there.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from kinecal.models.common import BoundedCache

_CACHE = BoundedCache(32)


class JointNoiseError(ValueError):
    """A joint-noise specification that is not valid (names the joint or the value)."""


def _forward(L, b):
    """L^-1 b for a lower-triangular symbolic L (forward substitution: nr is 3-18)."""
    n = b.numel()
    out = []
    for i in range(n):
        v = b[i]
        for j in range(i):
            v = v - L[i, j] * out[j]
        out.append(v / L[i, i])
    return ca.vertcat(*out)


def _backward(L, b):
    """L'^-1 b for a lower-triangular symbolic L (back substitution)."""
    n = b.numel()
    out = [None] * n
    for i in reversed(range(n)):
        v = b[i]
        for j in range(i + 1, n):
            v = v - L[j, i] * out[j]
        out[i] = v / L[i, i]
    return ca.vertcat(*out)


def _row_terms(g, x, q, s, y, w):
    """(r0, A, L) of one row at joints q: r0 the weighted residual, A = dr0/dq diag(s), L = chol(I + A A').
    g: Function (x, q, y, w) -> (r0, dr0/dq), so that q may be an expression (a corrected reading)."""
    r0, Jq = g(x, q, y, w)
    A = Jq @ ca.diag(s)
    M = ca.DM.eye(r0.numel()) + A @ A.T
    L = ca.chol(M).T  # CasADi's chol is the upper factor R, M = R'R
    return r0, A, L


def eiv_functions(chain, kind: str, steps: int = 0):
    """(residual, logdet): Functions of (x, q_e, y, w), q_e = [q; s] (2 n_inputs): the row's EIV residual (nr
    components, module docstring) and log det M of its covariance in weighted units (at the last linearisation).
    Built once per chain structure, measurement kind and number of steps."""
    from .open_chain_ls import residual_function

    key = (chain.fingerprint, kind, int(steps))
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    base = residual_function(chain, kind)
    nq = base.size1_in(1)
    x = ca.SX.sym("x", base.size1_in(0))
    qe = ca.SX.sym("q", 2 * nq)
    y = ca.SX.sym("y", base.size1_in(2))
    w = ca.SX.sym("w", base.size1_in(3))
    q, s = qe[:nq], qe[nq:]
    qs = ca.SX.sym("qs", nq)
    rs = base(x, qs, y, w)
    g = ca.Function("r0_jq", [x, qs, y, w], [rs, ca.jacobian(rs, qs)])
    r0, A, L = _row_terms(g, x, q, s, y, w)
    u = ca.SX.zeros(nq)
    for _ in range(int(steps)):
        # GN step of min_u |r0(q + s u)|^2 + |u|^2 from the current u and its linearisation (r0, A)
        grad = A.T @ r0 + u
        u = u - (grad - A.T @ _backward(L, _forward(L, A @ grad)))  # (A'A + I)^-1 g = (I - A'M^-1 A) g
        r0, A, L = _row_terms(g, x, q + s * u, s, y, w)
    r = _forward(L, r0 - A @ u)
    logdet = 2 * ca.sum1(ca.log(ca.diag(L)))
    names = ["x", "q", "y", "w"]
    fr = ca.Function(f"eiv_residual_{steps}", [x, qe, y, w], [r], names, ["r"])
    fl = ca.Function(f"eiv_logdet_{steps}", [x, qe, y, w], [logdet], names, ["logdet"])
    return _CACHE.put(key, (fr, fl))


def noise_vector(chain, joint_noise_rad) -> np.ndarray:
    """s per input of the chain's kinematics [rad]: one value for every joint, a sequence of n_joints values, or a
    {joint name: sd} mapping (joints not named: 0); gravity-torque inputs of compliant joints get 0 (exact)."""
    names = [j.name for j in chain.skeleton.joints]
    n = len(names)
    if isinstance(joint_noise_rad, dict):
        unknown = [k for k in joint_noise_rad if k not in names]
        if unknown:
            raise JointNoiseError(f"joint noise: no joint named {', '.join(map(repr, unknown))}; the joints are "
                                  f"{', '.join(names)}")
        s = np.array([float(joint_noise_rad.get(k, 0.0)) for k in names])
    else:
        s = np.broadcast_to(np.asarray(joint_noise_rad, float), (n,)) if np.ndim(joint_noise_rad) == 0 else \
            np.asarray(joint_noise_rad, float)
        if s.shape != (n,):
            raise JointNoiseError(f"joint noise: {s.size} values for the {n} joints {', '.join(names)}")
    bad = [f"{k}={v}" for k, v in zip(names, s) if not (np.isfinite(v) and v >= 0)]
    if bad:
        raise JointNoiseError(f"joint noise sd must be >= 0 and finite: {', '.join(bad)}")
    return np.concatenate([s, np.zeros(chain.n_inputs - n)])


def augmented_inputs(chain, Q, s) -> np.ndarray:
    """The rows' q_e = [inputs(Q), s] (N x 2 n_inputs) the EIV residual reads."""
    qi = chain.inputs(Q)
    return np.hstack([qi, np.broadcast_to(np.asarray(s, float), qi.shape)])


def statement_parts(chain, rows, opts, prediction):
    """(residual, q_e, fingerprint tag, prediction of (x, q_e), info) for open_chain_ls with joint noise."""
    s = noise_vector(chain, opts.joint_noise_rad)
    steps = int(opts.eiv_steps)
    if steps < 0:
        raise JointNoiseError(f"eiv_steps must be >= 0, got {opts.eiv_steps}")
    fr, fl = eiv_functions(chain, rows.kind, steps)
    if prediction is not None:  # the same model value, read from the first half of q_e
        x = ca.SX.sym("x", prediction.size1_in(0))
        qe = ca.SX.sym("q", 2 * prediction.size1_in(1))
        prediction = ca.Function("prediction", [x, qe], [prediction(x, qe[: prediction.size1_in(1)])],
                                 ["x", "q"], ["y"])
    info = {"eiv": True, "eiv_steps": steps, "joint_noise_rad": tuple(float(v) for v in s),
            "eiv_functions": (fr, fl)}
    return fr, augmented_inputs(chain, rows.q, s), f":eiv{steps}", prediction, info


def with_scale(problem, c: float):
    """The same EIV problem with every joint sd multiplied by c (a solver built for it is reused)."""
    q = np.array(problem.q, float)
    nq = q.shape[1] // 2
    s0 = np.asarray(problem.info["joint_noise_rad"], float)
    q[:, nq:] = s0 * c
    return problem.with_rows(q=q)


def profile_nll(problem, x) -> float:
    """sum_rows (|r|^2 + log det M) at x: -2 log-likelihood of the marginal model up to a constant (rows with
    all weights zero contribute 0). ``problem`` must be an EIV open_chain_ls problem (info['eiv'])."""
    fr, fl = problem.info["eiv_functions"]
    N = problem.n_rows
    # the maps over the N rows built once per structure and N (a profile search calls this at every point)
    fr_N, fl_N = _CACHE.get_or_build(("map", problem.fingerprint, N), lambda: (fr.map(N), fl.map(N)))
    args = (np.asarray(x, float), problem.q.T, problem.y.T, problem.w.T)
    r = np.asarray(fr_N(*args))
    ld = np.asarray(fl_N(*args))
    return float(np.sum(r ** 2) + np.sum(ld))


def with_sensor_scale(problem, a: float):
    """The same problem with every sensor sd multiplied by a (weights w / a; a solver built for it is reused)."""
    return problem.with_rows(w=np.asarray(problem.w, float) / float(a))


def marginal_nll(problem, x) -> float:
    """profile_nll + sum over the measured components of log(1 / w^2): -2 log-likelihood of the marginal model up to
    a constant that depends on neither the joint sds nor the sensor sds (log det Sigma_row = log det Sigma_y +
    log det M, Sigma_y = diag(1 / w^2)), so it compares fits at different sensor levels (with_sensor_scale)."""
    w = np.asarray(problem.w, float)
    return profile_nll(problem, x) - 2.0 * float(np.sum(np.log(w[w > 0])))


def joint_share(chain, kind: str, x, Q, s) -> np.ndarray:
    """Per row, the variance each residual component gets from the joint noise, diag(J_q diag(s^2) J_q') (N x nr:
    m^2 for positions, rad^2 for the rotation components of pose rows, about the axes of the measured frame), at
    parameters x and joints Q (n_joints columns). What a residual-based estimate of the sensor noise must not count."""
    from .open_chain_ls import residual_function

    base = residual_function(chain, kind)
    key = ("share", chain.fingerprint, kind)
    f = _CACHE.get(key)
    if f is None:
        xs = ca.SX.sym("x", base.size1_in(0))
        qe = ca.SX.sym("q", 2 * base.size1_in(1))
        nq = base.size1_in(1)
        q, sv = qe[:nq], qe[nq:]
        if kind == "pose":
            T = chain.symbolic_fk(q, xs)
            y0 = ca.vertcat(T[:3, 3], ca.reshape(T[:3, :3], 9, 1))
        else:
            y0 = ca.vertcat(*[chain.symbolic_fk(q, xs, m)[:3, 3] for m in chain.markers])
        # the model's own value as the measurement, held fixed (the residual's sensitivity to q at zero error)
        yc = ca.SX.sym("y", y0.numel())
        r = base(xs, q, yc, ca.DM.ones(base.size1_in(3)))
        A = ca.jacobian(r, q) @ ca.diag(sv)
        g = ca.Function("share_y", [xs, qe, yc], [ca.sum2(A * A)])
        f = _CACHE.put(key, (ca.Function("share_y0", [xs, qe], [y0]), g))
    fy, g = f
    qe = augmented_inputs(chain, Q, noise_vector(chain, s))
    N = len(qe)
    y0 = np.asarray(fy.map(N)(np.asarray(x, float), qe.T))
    return np.asarray(g.map(N)(np.asarray(x, float), qe.T, y0)).T
