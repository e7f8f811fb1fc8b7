"""Solution: the immutable outcome of one solve, failed or not, read by name.

    sol.value("elbow_joint.z"), sol.std("elbow_joint.z"), sol.multiplier("loop1[3].x"), sol.status, sol.success

Facts that other code acts on travel as fields, not as text: ``notices`` (each with its kind, the parameters it
concerns, what each is confounded with and why), ``identifiability`` (rank, base set, singular values),
``row_weights`` (a robust loss's final weight per row). ``warnings`` renders the notices as text for people.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from kinecal.models.common import frozen_array, frozen_mapping


class SolveError(RuntimeError):
    """A solve that did not converge, raised by ``Solution.raise_on_failure``."""


@dataclass(frozen=True)
class ParameterNote:
    """One parameter a notice concerns: ``reason`` 'unobserved' (the data do not touch it), 'confounded' (a
    combination of ``confounded_with`` explains its effect) or another short word."""

    name: str
    reason: str
    confounded_with: tuple = ()

    def __str__(self):
        if self.reason == "unobserved":
            return f"{self.name} (not seen by the data)"
        if self.reason == "its_parameter":  # a drift coefficient (models.drift) of an unidentifiable parameter
            return f"{self.name} (its parameter {', '.join(self.confounded_with)} is not identifiable)"
        return f"{self.name} (with {', '.join(self.confounded_with)})" if self.confounded_with else self.name


@dataclass(frozen=True)
class Notice:
    """A structured warning. kind: 'fixed_unidentifiable' (fixed at the start value: no prior), 'prior_only'
    (set by the prior alone), 'singular_hessian', 'robust_abandoned', or a problem's own kind."""

    kind: str
    message: str
    parameters: tuple = ()  # ParameterNote per parameter concerned

    def __str__(self):
        return self.message


@dataclass(frozen=True)
class Solution:
    problem: str  # registered problem name
    method: str  # 'ipopt-gn', 'ipopt', 'scipy-lm', 'gn', a search's name
    names: tuple
    units: tuple
    x: np.ndarray  # estimate, every parameter (fixed ones at their value)
    x0: np.ndarray
    free: np.ndarray  # the parameters that were estimated
    success: bool
    status: str
    iterations: int
    build_s: float
    solve_s: float
    objective: float
    constraint_violation: float = 0.0
    multipliers: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    std_errors: np.ndarray | None = None  # standard errors, every parameter (nan for fixed)
    covariance: np.ndarray | None = None  # over the free parameters, in their order
    sigma2: float = float("nan")  # residual variance factor (weighted), 2 f / (m - n_free)
    rank: int = 0
    identifiability: object = None  # solvers.diagnostics.Identifiability of the free columns, when checked
    unidentifiable: tuple = ()  # free parameters the data alone cannot determine
    fixed_by_diagnostic: tuple = ()  # ... that were fixed for that reason (no prior)
    notices: tuple = ()  # Notice
    residual_rms: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))  # per component [sd]
    n_rows: int = 0
    row_weights: np.ndarray | None = None  # robust loss: final weight per row (1 = clean); None for l2
    extra: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))  # a method's own outputs

    def __post_init__(self):
        for k in ("x", "x0", "std_errors", "covariance", "row_weights"):
            object.__setattr__(self, k, frozen_array(getattr(self, k)))
        object.__setattr__(self, "free", frozen_array(self.free, bool))
        for k in ("multipliers", "residual_rms", "extra"):
            object.__setattr__(self, k, frozen_mapping(getattr(self, k)))
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "notices", tuple(self.notices))

    # -- by name ---------------------------------------------------------------------------------------------
    def _index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"{self.problem}: no parameter named '{name}'") from None

    def value(self, name: str) -> float:
        return float(self.x[self._index(name)])

    def std(self, name: str) -> float:
        """Standard error of `name` (nan when fixed or not computed)."""
        i = self._index(name)
        return float("nan") if self.std_errors is None else float(self.std_errors[i])

    def multiplier(self, name: str) -> float:
        """Lagrange multiplier of the constraint `name` (e.g. 'loop1[3].x')."""
        try:
            return float(self.multipliers[name])
        except KeyError:
            raise KeyError(f"{self.problem}: no constraint named '{name}'") from None

    @property
    def estimates(self) -> dict:
        return {n: float(v) for n, v in zip(self.names, self.x)}

    @property
    def free_names(self) -> list[str]:
        return [n for n, f in zip(self.names, self.free) if f]

    @property
    def warnings(self) -> tuple:
        """The notices as text."""
        return tuple(n.message for n in self.notices)

    def raise_on_failure(self) -> "Solution":
        if not self.success:
            raise SolveError(f"{self.problem}: the {self.method} solve did not converge ({self.status}, "
                             f"{self.iterations} iterations, objective {self.objective:.6g})")
        return self

    def table(self):
        import pandas as pd

        std = self.std_errors if self.std_errors is not None else np.full(len(self.x), np.nan)
        return pd.DataFrame({"name": self.names, "unit": self.units, "initial": self.x0, "estimate": self.x,
                             "std": std, "free": self.free})
