"""Robust estimation on the least-squares machinery: M-estimators by iteratively reweighted least squares, and
trimming.

With the row residual s_i = |r_i| (the weighted residual of one measured row of m components, so in units of its
noise sd; for a clean row s_i^2 follows chi^2 with m degrees of freedom):
    l2         rho(s) = s^2 / 2                                 weight 1
    huber:C    rho(s) = s^2 / 2 (s <= C), C s - C^2 / 2 (s > C)    weight min(1, C / s)
    cauchy:C   rho(s) = C^2 / 2 log(1 + (s / C)^2)              weight 1 / (1 + (s / C)^2)
    trim:K     the K rows with the largest s are dropped (K < 1: a fraction of the rows); refitted until the
               dropped set no longer changes (least trimmed squares by concentration steps).
Default constants (no C given) follow the row's chi^2 law: huber C = sqrt(chi2_m quantile 0.95), cauchy
C = sqrt(chi2_m quantile 0.99) (m = 3: 2.80 and 3.37; m = 6: 3.55 and 4.10), so a clean row is rarely
down-weighted and almost never below one half.
A fixed point of the reweighting, sum_i w(s_i) J_i' r_i = 0, is a stationary point of sum_i rho(s_i): the same
Gauss-Newton/Ipopt solver serves every loss, each reweighted solve warm-started from the last.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from kinecal.problems.loss import Loss, LossError

from .solution import Notice

def row_norms(r, w):
    """|r_i| over the measured components of each row (r: N x nr weighted residuals)."""
    return np.sqrt(np.sum(np.where(w != 0, r, 0.0) ** 2, axis=1))


def solve_robust(backend, problem, backend_name="ipopt", max_rounds: int = 30, change_tol: float = 1e-3, omega0=None,
                 **kw):
    """Solution of the robust fit of `problem` (its ``loss``) on a LeastSquaresBackend: the last weighted
    least-squares solve, with ``row_weights`` the final weight per row. `omega0`: row weights to start from (a
    previous, similar fit's), else 1."""
    loss: Loss = problem.loss
    w0 = problem.w
    if loss.kind == "l2":
        return backend.solve(problem, backend=backend_name, **kw)
    N = len(w0)
    omega = np.ones(N) if omega0 is None or len(omega0) != N else np.asarray(omega0, float)
    cur = replace(problem, w=w0 * np.sqrt(omega)[:, None])
    # the reweighting rounds run the plain Gauss-Newton loop; the requested back end makes the final solve
    res = first = backend.solve(cur, backend="gn", **kw)
    if not res.success:  # never a silent fall-back to least squares: the Solution says so
        res = backend.solve(problem, backend=backend_name, **kw)
        note = Notice("robust_abandoned", f"robust loss {loss} abandoned: its first reweighted solve failed "
                                          f"({first.status}); this is the plain least-squares fit")
        return replace(res, notices=res.notices + (note,), row_weights=np.ones(N))
    cur = replace(cur, free=first.free)  # later rounds keep the free set the identifiability check chose
    for _ in range(max_rounds):
        # residuals with the original weights (noise sd units)
        new = reweighted(loss, row_norms(backend.residuals(problem, res.x), w0), w0)
        change = np.max(np.abs(new - omega))
        omega = new
        cur = replace(cur, x0=res.x, w=w0 * np.sqrt(omega)[:, None])
        res = backend.solve(cur, backend="gn", check=False, stats=False)
        if not res.success or change < change_tol:
            break
    if backend_name != "gn" or kw.get("stats", True):  # the last round ran without statistics
        res = backend.solve(replace(cur, x0=res.x), backend=backend_name, check=False, stats=kw.get("stats", True),
                            ipopt_options=kw.get("ipopt_options"))
    # the identifiability verdict is the first solve's (later rounds keep its free set)
    return replace(res, rank=first.rank, identifiability=first.identifiability, unidentifiable=first.unidentifiable,
                   fixed_by_diagnostic=first.fixed_by_diagnostic,
                   notices=first.notices + tuple(w for w in res.notices if w not in first.notices),
                   row_weights=omega)


def reweighted(loss: Loss, s, w0) -> np.ndarray:
    """The next round's row weights from the row norms s of the residuals (noise sd units): trim drops the
    round(c N) (c < 1) or c largest rows, the other losses weigh each row by loss.weights."""
    N = len(s)
    if loss.kind == "trim":
        k = int(round(loss.c * N)) if loss.c < 1 else int(loss.c)
        if k >= N - 1:
            raise LossError(f"trim:{loss.c:g} would drop {k} of {N} rows")
        new = np.ones(N)
        new[np.argsort(-s)[:k]] = 0.0
        return new
    return loss.weights(s, np.count_nonzero(w0, axis=1))


def robust_gn_estimate(backend, problem, max_rounds: int = 30, change_tol: float = 1e-3, omega0=None):
    """(x, success, row weights) of ``solve_robust(backend, problem, 'gn', check=False, stats=False, ...)``
    without building problems or Solutions per round (LeastSquaresBackend.gn_estimate): the same rounds, the same
    weights, the same numbers; for the inner fits of a cross-validation. Row weights: None for l2 (as
    Solution.row_weights), ones when the first reweighted solve failed (the plain fit is returned, as
    solve_robust does)."""
    from .evaluator import one_blas_thread

    # one BLAS-thread scope for all the rounds (gn_estimate's own scopes are then free; entering one costs ~20 us):
    # the products run on one thread either way, and the residuals and row norms between rounds use no BLAS
    with one_blas_thread():
        return _robust_gn_estimate(backend, problem, max_rounds, change_tol, omega0)


def _robust_gn_estimate(backend, problem, max_rounds, change_tol, omega0):
    loss: Loss = problem.loss
    w0 = problem.w
    free = np.asarray(problem.free, bool)
    prec, mean = problem.prior_precision()
    own_mean = problem.prior_mean is not None  # else the prior mean is each solve's start (prior_precision)

    def gn(w, x_start):
        return backend.gn_estimate(problem, w, x_start, free, (prec, mean if own_mean else np.array(x_start)))

    x0 = np.array(problem.x0, float)
    if loss.kind == "l2":
        x, ok = gn(w0, x0)
        return x, ok, None
    N = len(w0)
    omega = np.ones(N) if omega0 is None or len(omega0) != N else np.asarray(omega0, float)
    x, ok = gn(w0 * np.sqrt(omega)[:, None], x0)
    if not ok:  # solve_robust's plain least-squares fit, never silent (the caller sees success and the weights)
        x, ok = gn(w0, x0)
        return x, ok, np.ones(N)
    for _ in range(max_rounds):
        # residuals with the original weights (noise sd units)
        new = reweighted(loss, row_norms(backend.residuals(problem, x), w0), w0)
        change = np.max(np.abs(new - omega))
        omega = new
        x, ok = gn(w0 * np.sqrt(omega)[:, None], x)
        if not ok or change < change_tol:
            break
    return x, ok, omega
