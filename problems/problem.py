"""Problems are statements: the two shapes of a calibration NLP, immutable all the way down.

    LeastSquaresProblem   min_x 0.5 sum_rows rho(|r(x, q_i, y_i, w_i)|) + 0.5 sum_k ((x_k - mu_k) / sd_k)^2
                          one per-row residual Function r(x, q, y, w) (w = 1/sd per component, 0 = not measured),
                          the rows (q, y, w), a Gaussian prior (sd = inf: none), bounds, a loss rho (l2 default)
    NlpProblem            min_x f(x, p)  s.t.  lbg <= g(x, p) <= ubg,  lbx <= x <= ubx
                          CasADi Functions f, g of (x, p), constraints named (e.g. 'loop1[3].x'), data p

In both, the parameters not ``free`` stay at ``x0``. Arrays are read-only copies and mappings read-only views,
so nothing can change under a solver built for a problem. A problem knows nothing of how it is solved
(``kinecal.solvers.solve(problem, method=None)``); a variant maps the Solution back to its own answer (the fixture
estimate, the passive joints, the designed poses) with ``problem.answer(solution)``, overridden by its subclass.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from types import MappingProxyType

import numpy as np

from kinecal.models.common import fingerprint as _fingerprint
from kinecal.models.common import frozen_array, frozen_mapping
from .loss import Loss

_L2 = Loss("l2")


class ProblemError(ValueError):
    """A problem statement that is inconsistent (shapes, names, bounds)."""


def _check_names(x_names, n):
    if len(x_names) != n:
        raise ProblemError(f"{len(x_names)} parameter names for {n} values")
    seen = set()
    for nm in x_names:
        if nm in seen:
            raise ProblemError(f"duplicate parameter name '{nm}'")
        seen.add(nm)


@dataclass(frozen=True, kw_only=True)
class _Statement:
    name: str  # the registered problem name
    x_names: tuple
    units: tuple
    x0: np.ndarray
    free: np.ndarray
    lbx: np.ndarray | None = None
    ubx: np.ndarray | None = None
    info: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))  # descriptive facts (kind, model)

    def _freeze(self, **arrays):
        object.__setattr__(self, "x_names", tuple(self.x_names))
        object.__setattr__(self, "units", tuple(self.units))
        object.__setattr__(self, "x0", frozen_array(self.x0))
        object.__setattr__(self, "free", frozen_array(self.free, bool))
        for k in ("lbx", "ubx"):
            object.__setattr__(self, k, frozen_array(getattr(self, k)))
        for k, dt in arrays.items():
            object.__setattr__(self, k, frozen_array(getattr(self, k), dt))
        object.__setattr__(self, "info", frozen_mapping(self.info))
        n = len(self.x0)
        _check_names(self.x_names, n)
        if len(self.units) != n or self.free.shape != (n,):
            raise ProblemError(f"{self.name}: units ({len(self.units)}) and free ({self.free.shape}) must match the "
                               f"{n} parameters")

    @property
    def free_names(self) -> list[str]:
        return [n for n, f in zip(self.x_names, self.free) if f]

    def index(self, name: str) -> int:
        try:
            return self.x_names.index(name)
        except ValueError:
            raise ProblemError(f"{self.name}: no parameter named '{name}'") from None

    def with_free(self, free):
        """Same statement, another free set (a mask over x_names, or names)."""
        if not isinstance(free, np.ndarray) and free is not None and all(isinstance(v, str) for v in free):
            names = set(free)
            free = np.array([n in names for n in self.x_names])
        return replace(self, free=np.asarray(free, bool))

    def with_x0(self, x0):
        """Same statement, another start (a full vector, or a dict of values by name)."""
        if isinstance(x0, dict):
            v = np.array(self.x0, float)
            for k, val in x0.items():
                v[self.index(k)] = val
            x0 = v
        return replace(self, x0=np.asarray(x0, float))

    def answer(self, solution):
        """The variant's own answer from a Solution (default: the Solution itself)."""
        return solution


@dataclass(frozen=True, kw_only=True)
class LeastSquaresProblem(_Statement):
    """Sum of squares over measurement rows (module docstring). ``residual``: CasADi Function (x, q, y, w) -> r of
    ONE row; q: N x nq, y: N x ny, w: N x nr; ``residual_names``: the nr components. ``prediction`` (optional):
    Function (x, q) -> y of one row, the model's value of the measurement, so that r(x, q, prediction(x, q), w) = 0;
    given, the identifiability check reads the Jacobian at data the model fits exactly at x0 (the linearised
    model) instead of at the measured y, whose residual would otherwise leak into the rank test (partial masks)."""

    residual: object
    q: np.ndarray
    y: np.ndarray
    w: np.ndarray
    residual_names: tuple = ()
    prior_mean: np.ndarray | None = None
    prior_sd: np.ndarray | None = None
    loss: Loss = _L2
    fingerprint: str = ""  # of the residual Function's structure: solvers built for it are reused by value
    prediction: object = None  # Function (x, q) -> y of one row, or None (the check then reads J at the data)

    def __post_init__(self):
        self._freeze(q=float, y=float, w=float, prior_mean=float, prior_sd=float)
        object.__setattr__(self, "residual_names", tuple(self.residual_names))
        if not self.fingerprint:
            object.__setattr__(self, "fingerprint", _fingerprint(self.residual))
        N = len(self.q)
        if self.q.ndim != 2 or self.y.shape[:1] != (N,) or self.w.shape[:1] != (N,):
            raise ProblemError(f"{self.name}: rows q {self.q.shape}, y {self.y.shape}, w {self.w.shape} must have "
                               f"the same number of rows")
        for what, a in (("prior_mean", self.prior_mean), ("prior_sd", self.prior_sd)):
            if a is not None and a.shape != self.x0.shape:
                raise ProblemError(f"{self.name}: {what} has shape {a.shape}, expected {self.x0.shape}")
        if not isinstance(self.loss, Loss):
            raise ProblemError(f"{self.name}: loss must be a kinecal.problems.Loss, got {self.loss!r}")

    @property
    def n_rows(self) -> int:
        return len(self.q)

    @property
    def has_prior(self) -> bool:
        return self.prior_sd is not None and bool(np.any(np.isfinite(self.prior_sd[self.free])))

    def prior_precision(self):
        """(1 / sd^2 per parameter, 0 where there is no prior; the prior mean, x0 unless given). ProblemError for
        an sd that is not positive (inf means no prior)."""
        x0 = np.array(self.x0, float)
        if self.prior_sd is None:
            return np.zeros(len(x0)), x0
        sd = self.prior_sd
        bad = [n for n, v in zip(self.x_names, sd) if not v > 0]
        if bad:
            raise ProblemError(f"prior sd must be positive (inf for no prior): {', '.join(bad[:5])}")
        prec = np.where(np.isfinite(sd), 1.0 / np.where(np.isfinite(sd), sd, 1.0) ** 2, 0.0)
        return prec, (x0 if self.prior_mean is None else np.array(self.prior_mean, float))

    def with_rows(self, q=None, y=None, w=None):
        """Same statement, other data (a solver built for it is reused)."""
        return replace(self, q=self.q if q is None else q, y=self.y if y is None else y, w=self.w if w is None else w)

    def with_prior(self, mean, sd):
        return replace(self, prior_mean=mean, prior_sd=sd)

    def with_loss(self, loss: Loss):
        return replace(self, loss=loss)


@dataclass(frozen=True, kw_only=True)
class NlpProblem(_Statement):
    """General NLP (module docstring). ``expand``: the graph is small and does not grow with the data, so
    SX-expanding it pays; ``hessian``: 'exact' or 'limited-memory' (when the exact one is too costly to form)."""

    f: object
    g: object = None
    p: np.ndarray | None = None
    lbg: np.ndarray | None = None
    ubg: np.ndarray | None = None
    g_names: tuple = ()
    expand: bool = True
    hessian: str = "exact"
    fingerprint: str = ""  # of f and g: solvers built for them are reused by value

    def __post_init__(self):
        self._freeze(p=float, lbg=float, ubg=float)
        if not self.fingerprint:
            object.__setattr__(self, "fingerprint", _fingerprint(self.f, self.g))
        object.__setattr__(self, "g_names", tuple(self.g_names))
        if self.hessian not in ("exact", "limited-memory"):
            raise ProblemError(f"{self.name}: hessian '{self.hessian}': expected 'exact' or 'limited-memory'")
        if self.g is not None and self.g_names and self.lbg is not None and len(self.g_names) != self.lbg.size:
            raise ProblemError(f"{self.name}: {len(self.g_names)} constraint names for {self.lbg.size} constraints")

    @property
    def n_rows(self) -> int:
        return int(self.info.get("n_rows", 0))

    def with_p(self, p):
        """Same statement, other data (a solver built for it is reused)."""
        return replace(self, p=p)
