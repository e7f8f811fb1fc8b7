"""Result: the immutable outcome of one solve, failed or not."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class SolveError(RuntimeError):
    """A solve that did not converge, raised by ``Result.raise_on_failure``."""


@dataclass(frozen=True)
class Result:
    problem: str
    solver: str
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
    multipliers: dict = field(default_factory=dict)
    std: np.ndarray | None = None  # standard errors (nan for fixed)
    covariance: np.ndarray | None = None  # over the free parameters, in their order
    sigma2: float = float("nan")  # residual variance factor (weighted), 2 f / (m - n_free)
    rank: int = 0
    unidentifiable: tuple = ()  # free parameters the data alone cannot determine
    fixed_by_diagnostic: tuple = ()  # ... that were fixed for that reason (no prior)
    warnings: tuple = ()
    residual_rms: dict = field(default_factory=dict)  # per residual component (weighted units: sd)
    n_rows: int = 0

    @property
    def estimates(self) -> dict:
        return {n: float(v) for n, v in zip(self.names, self.x)}

    @property
    def free_names(self) -> list[str]:
        return [n for n, f in zip(self.names, self.free) if f]

    def raise_on_failure(self) -> "Result":
        if not self.success:
            raise SolveError(f"{self.problem}: the {self.solver} solve did not converge ({self.status}, "
                             f"{self.iterations} iterations, objective {self.objective:.6g})")
        return self

    def table(self):
        import pandas as pd

        std = self.std if self.std is not None else np.full(len(self.x), np.nan)
        return pd.DataFrame({"name": self.names, "unit": self.units, "initial": self.x0, "estimate": self.x,
                             "std": std, "free": self.free})
