"""Robust losses as part of a least-squares statement: rho of each row's residual norm s = |r_i| (module
docstring of kinecal.solvers.robust for the algorithm that minimises them).

    l2         rho(s) = s^2 / 2                                 weight 1
    huber:C    rho(s) = s^2 / 2 (s <= C), C s - C^2 / 2 (s > C)    weight min(1, C / s)
    cauchy:C   rho(s) = C^2 / 2 log(1 + (s / C)^2)              weight 1 / (1 + (s / C)^2)
    trim:K     the K rows with the largest s are dropped (K < 1: a fraction of the rows)
Default constants (no C given) follow the row's chi^2 law: huber C = sqrt(chi2_m quantile 0.95), cauchy
C = sqrt(chi2_m quantile 0.99) (m = 3: 2.80 and 3.37; m = 6: 3.55 and 4.10).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

DEFAULT_QUANTILE = {"huber": 0.95, "cauchy": 0.99}


class LossError(ValueError):
    pass


# _chi_quantile's values at the rows' usual component counts m = 1..6 and the default quantiles, as scipy 1.17
# computes them (tests/test_loss.py checks the table against scipy.special.gammaincinv): importing scipy.special
# costs ~0.08 s of a command's start for two numbers
_CHI_QUANTILES = {
    0.95: {1: 1.9599639845400538, 2: 2.447746830680816, 3: 2.7954834829151074, 4: 3.080215745168048,
           5: 3.327235743604043, 6: 3.54846265920102},
    0.99: {1: 2.575829303548901, 2: 3.0348542587702925, 3: 3.3682141752187276, 4: 3.6437211935036444,
           5: 3.884105105347819, 6: 4.100230948345584},
}


@functools.lru_cache(maxsize=64)
def _chi_quantile(m: float, q: float) -> float:
    """sqrt of the chi^2_m quantile q = 2 P^-1(m/2, q) (a robust loss's default constant, asked for at every
    reweighting round; the table above for m = 1..6 at the default quantiles)."""
    known = _CHI_QUANTILES.get(q, {}).get(m)
    if known is not None:
        return known
    from scipy.special import gammaincinv  # lighter than scipy.stats

    return float(np.sqrt(2.0 * gammaincinv(m / 2.0, q)))


@dataclass(frozen=True)
class Loss:
    kind: str  # l2 | huber | cauchy | trim
    c: float | None = None  # None: the chi^2 default for each row's number of components

    def constant(self, m):
        if self.c is not None:
            return np.full(np.shape(m), self.c, float)
        m = np.maximum(np.asarray(m), 1)
        values = {k: _chi_quantile(float(k), DEFAULT_QUANTILE[self.kind]) for k in np.unique(m)}  # a few m per call
        return np.vectorize(values.__getitem__, otypes=[float])(m) if m.ndim else np.float64(values[m.item()])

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
