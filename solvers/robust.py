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
C = sqrt(chi2_m quantile 0.99) (m = 3: 2.80 and 3.37; m = 6: 3.55 and 4.20), so a clean row is rarely
down-weighted and almost never below one half.
A fixed point of the reweighting, sum_i w(s_i) J_i' r_i = 0, is a stationary point of sum_i rho(s_i): the same
Gauss-Newton/Ipopt solver serves every loss, each reweighted solve warm-started from the last.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

DEFAULT_QUANTILE = {"huber": 0.95, "cauchy": 0.99}


class LossError(ValueError):
    pass


@dataclass(frozen=True)
class Loss:
    kind: str  # l2 | huber | cauchy | trim
    c: float | None = None  # None: the chi^2 default for each row's number of components

    def constant(self, m):
        if self.c is not None:
            return np.full(np.shape(m), self.c, float)
        from scipy.special import gammaincinv  # chi2_m quantile q = 2 P^-1(m/2, q); lighter than scipy.stats

        return np.sqrt(2.0 * gammaincinv(np.maximum(m, 1) / 2.0, DEFAULT_QUANTILE[self.kind]))

    def weights(self, s, m=3):
        s = np.asarray(s, float)
        if self.kind == "huber":
            return np.minimum(1.0, self.constant(m) / np.maximum(s, 1e-300))
        if self.kind == "cauchy":
            return 1.0 / (1.0 + (s / self.constant(m)) ** 2)
        return np.ones_like(s)

    def __str__(self):
        return self.kind if self.kind == "l2" or self.c is None else f"{self.kind}:{self.c:g}"


def parse_loss(text: str) -> Loss:
    """'l2', 'huber', 'huber:2', 'cauchy:3', 'trim:5' (rows) or 'trim:0.1' (fraction of the rows)."""
    text = (text or "l2").strip().lower()
    kind, _, arg = text.partition(":")
    if kind == "l2" and not arg:
        return Loss("l2")
    if kind in ("huber", "cauchy"):
        try:
            c = float(arg) if arg else None
        except ValueError:
            raise LossError(f"--loss {text}: the constant after ':' must be a number (in noise sd)") from None
        if c is not None and not (c > 0 and np.isfinite(c)):
            raise LossError(f"--loss {text}: the constant must be positive")
        return Loss(kind, c)
    if kind == "trim":
        try:
            k = float(arg)
        except ValueError:
            raise LossError(f"--loss {text}: trim needs a row count or fraction, e.g. trim:3 or trim:0.1") from None
        if not np.isfinite(k) or k <= 0:
            raise LossError(f"--loss {text}: trim count must be a positive finite number")
        return Loss("trim", k)
    raise LossError(f"unknown loss '{text}': use l2, huber[:C], cauchy[:C] or trim:K")


def row_norms(r, w):
    """|r_i| over the measured components of each row (r: N x nr weighted residuals)."""
    return np.sqrt(np.sum(np.where(w != 0, r, 0.0) ** 2, axis=1))


def solve_robust(solver, spec, loss: Loss, backend="ipopt", max_rounds: int = 30, tol: float = 1e-3,
                 omega0=None, **kw):
    """(Result, row weights) of the robust fit; the Result is the last weighted least-squares solve.
    `omega0`: row weights to start from (a previous, similar fit's), else 1."""
    w0 = np.asarray(spec.rows["w"], float)
    if loss.kind == "l2":
        return solver.solve(spec, backend=backend, **kw), np.ones(len(w0))
    N = len(w0)
    omega = np.ones(N) if omega0 is None or len(omega0) != N else np.asarray(omega0, float)
    cur = replace(spec, rows={**spec.rows, "w": w0 * np.sqrt(omega)[:, None]})
    # the reweighting rounds run the plain Gauss-Newton loop; the requested back end makes the final solve
    res = first = solver.solve(cur, backend="gn", **kw)
    if not res.success:  # never a silent fall-back to least squares: the Result says so
        res = solver.solve(spec, backend=backend, **kw)
        return replace(res, warnings=res.warnings + (f"robust loss {loss} abandoned: its first reweighted solve "
                                                     f"failed ({first.status}); this is the plain least-squares fit",)
                       ), np.ones(N)
    cur = replace(cur, free=first.free)  # later rounds keep the free set the identifiability check chose
    for _ in range(max_rounds):
        r, _ = solver.jacobian(spec, res.x)  # residuals with the original weights (noise sd units)
        s = row_norms(r, w0)
        if loss.kind == "trim":
            k = int(round(loss.c * N)) if loss.c < 1 else int(loss.c)
            if k >= N - 1:
                raise LossError(f"trim:{loss.c:g} would drop {k} of {N} rows")
            new = np.ones(N)
            new[np.argsort(-s)[:k]] = 0.0
        else:
            new = loss.weights(s, np.count_nonzero(w0, axis=1))
        change = np.max(np.abs(new - omega))
        omega = new
        cur = replace(cur, x0=res.x, rows={**spec.rows, "w": w0 * np.sqrt(omega)[:, None]})
        res = solver.solve(cur, backend="gn", check=False, stats=False)
        if not res.success or change < tol:
            break
    if backend != "gn" or kw.get("stats", True):  # the last round ran without statistics
        res = solver.solve(replace(cur, x0=res.x), backend=backend, check=False, stats=kw.get("stats", True))
    # the identifiability verdict is the first solve's (later rounds keep its free set)
    res = replace(res, rank=first.rank, unidentifiable=first.unidentifiable,
                  fixed_by_diagnostic=first.fixed_by_diagnostic,
                  warnings=first.warnings + tuple(w for w in res.warnings if w not in first.warnings))
    return res, omega
