"""NlpSpec: the declarative statement of one calibration NLP, independent of how it is solved."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class NlpSpec:
    """A calibration NLP.

    Decision variables x (named, with units); the ones not ``free`` stay at ``x0``. When the objective is a sum of
    squares over measurement rows, ``residual`` is a CasADi Function ``(x, q, y, w) -> r`` of ONE row and ``rows``
    holds the per-row data (``q``: N x nq joints, ``y``: N x ny measured values, ``w``: N x nr weights, 1/sd, 0 where
    a component is not measured): the objective is 0.5 sum_rows |r|^2 plus the Gaussian prior
    0.5 sum ((x - prior_mean) / prior_sd)^2 (prior_sd = inf: no prior). The data enter as parameters of the NLP, so
    one solver serves many data sets. General problems give ``f``/``g`` Functions of (x, p) instead.
    """

    problem: str
    x_names: tuple
    units: tuple
    x0: np.ndarray
    free: np.ndarray
    residual: object = None
    rows: dict = field(default_factory=dict)
    residual_names: tuple = ()
    prior_mean: np.ndarray | None = None
    prior_sd: np.ndarray | None = None
    lbx: np.ndarray | None = None
    ubx: np.ndarray | None = None
    f: object = None
    g: object = None
    p: np.ndarray | None = None
    lbg: np.ndarray | None = None
    ubg: np.ndarray | None = None
    g_names: tuple = ()
    meta: dict = field(default_factory=dict)

    @property
    def n_rows(self) -> int:
        return 0 if not self.rows else len(self.rows["q"])

    @property
    def free_names(self) -> list[str]:
        return [n for n, f in zip(self.x_names, self.free) if f]

    def with_rows(self, **rows) -> "NlpSpec":
        """Same NLP, other data (the solver built for it is reused)."""
        from dataclasses import replace

        return replace(self, rows={**self.rows, **rows})

    def with_free(self, free) -> "NlpSpec":
        from dataclasses import replace

        return replace(self, free=np.asarray(free, bool))

    def with_x0(self, x0) -> "NlpSpec":
        from dataclasses import replace

        return replace(self, x0=np.asarray(x0, float))

    def with_prior(self, mean, sd) -> "NlpSpec":
        from dataclasses import replace

        return replace(self, prior_mean=None if mean is None else np.asarray(mean, float),
                       prior_sd=None if sd is None else np.asarray(sd, float))
