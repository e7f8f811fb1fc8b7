"""Named parameter vectors: (name, nominal value, unit, free or fixed).

Names follow one grammar everywhere: ``<block>.<component>``, e.g. ``shoulder_lift_joint.rz``, ``joint3.alpha``,
``base.x``, ``tool.rz``. Units are ``m`` or ``rad``. Free versus fixed is a list of names (globs allowed), never an
edit of the model.
"""
from __future__ import annotations

import fnmatch
import re
from dataclasses import dataclass, replace

import numpy as np


UNITS = ("m", "rad", "1", "rad/(N m)", "m/N")


# units of a drift model's covariate (models.drift.covariate_unit): a joint's, the column suffixes' (_C and _K: K),
# or '(column)' for a column without a known suffix
COVARIATE_UNITS = ("rad", "m", "K", "s", "min", "h", "kg", "g", "N")
_DRIFT_UNIT = re.compile(r"^(?P<head>.+)/(?P<cov>" + "|".join(COVARIATE_UNITS) + r"|\((?P<col>.+)\))"
                         r"(?:\^(?P<d>[2-9]|[1-9][0-9]+))?$")
_DRIFT_NAME = re.compile(r"^[^@]+@(?P<col>.+)\^(?P<d>[1-9][0-9]*)$")


def _drift_unit(unit: str, name: str) -> bool:
    """A coefficient of a drift model (models.drift), ``<parameter>@<covariate>^<d>``: its unit is a unit of UNITS
    per the covariate's unit to the power d (m/K, rad/rad^2, m/(load) for a column 'load' without a known suffix)."""
    m, n = _DRIFT_UNIT.match(unit), _DRIFT_NAME.match(name)
    if not m or not n or m.group("head") not in UNITS:
        return False
    if m.group("col") is not None and m.group("col") != n.group("col"):
        return False  # '(column)' is the covariate's own name
    return int(m.group("d") or 1) == int(n.group("d"))


class ParameterError(ValueError):
    """A parameter name, value or selection that does not fit the model."""


@dataclass(frozen=True)
class Param:
    name: str
    nominal: float
    unit: str  # "m" or "rad"
    free: bool = True


class ParamVector:
    """An ordered, immutable set of named parameters. ``with_free``/``with_nominal`` return new vectors."""

    def __init__(self, params):
        params = tuple(params)
        seen = set()
        for p in params:
            if p.name in seen:
                raise ParameterError(f"duplicate parameter name '{p.name}'")
            if p.unit not in UNITS and not _drift_unit(p.unit, p.name):
                raise ParameterError(f"parameter '{p.name}' has unit '{p.unit}'; expected one of {', '.join(UNITS)}"
                                     + (", or (a drift coefficient <parameter>@<covariate>^<d>) one of them per the "
                                        f"covariate's unit ({', '.join(COVARIATE_UNITS)}, or '(covariate)') to the "
                                        "power d" if "@" in p.name else ""))
            seen.add(p.name)
        self._params = params
        self._index = {p.name: i for i, p in enumerate(params)}

    # -- access ----------------------------------------------------------------------------------
    def __len__(self):
        return len(self._params)

    def __iter__(self):
        return iter(self._params)

    def __getitem__(self, key):
        if isinstance(key, str):
            return self._params[self.index(key)]
        return self._params[key]

    def __contains__(self, name):
        return name in self._index

    def index(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            close = fnmatch.filter(self.names, name.split(".")[0] + ".*")
            hint = f" (parameters of that block: {', '.join(close)})" if close else ""
            raise ParameterError(f"unknown parameter '{name}'{hint}") from None

    @property
    def names(self) -> list[str]:
        return [p.name for p in self._params]

    @property
    def nominal(self) -> np.ndarray:
        return np.array([p.nominal for p in self._params], dtype=float)

    @property
    def units(self) -> list[str]:
        return [p.unit for p in self._params]

    @property
    def free_mask(self) -> np.ndarray:
        return np.array([p.free for p in self._params], dtype=bool)

    @property
    def free_names(self) -> list[str]:
        return [p.name for p in self._params if p.free]

    # -- selection -------------------------------------------------------------------------------
    def match(self, patterns) -> list[str]:
        """Names matching any of the glob patterns (``'base.*'``, ``'*.rz'``); a pattern matching
        nothing is an error naming it."""
        if isinstance(patterns, str):
            patterns = [s for s in patterns.split(",") if s.strip()]
        out = []
        for pat in patterns:
            pat = pat.strip()
            hits = [n for n in self.names if fnmatch.fnmatchcase(n, pat)]
            if not hits:
                raise ParameterError(f"'{pat}' matches no parameter of this model "
                                     f"(blocks: {', '.join(sorted({n.split('.')[0] for n in self.names}))})")
            out += [h for h in hits if h not in out]
        return out

    def with_free(self, free=None, fix=None) -> "ParamVector":
        """Set the free set: ``free`` (names/globs) frees exactly those when given (all others fixed);
        then ``fix`` fixes the names/globs it lists."""
        params = list(self._params)
        if free is not None:
            keep = set(self.match(free))
            params = [replace(p, free=p.name in keep) for p in params]
        if fix is not None:
            drop = set(self.match(fix))
            params = [replace(p, free=p.free and p.name not in drop) for p in params]
        return ParamVector(params)

    def with_nominal(self, values) -> "ParamVector":
        values = np.asarray(values, float)
        if values.shape != (len(self),):
            raise ParameterError(f"expected {len(self)} nominal values, got shape {values.shape}")
        return ParamVector([replace(p, nominal=float(v)) for p, v in zip(self._params, values)])

    def vector(self, values: dict | None = None) -> np.ndarray:
        """Full vector from the nominal values, overridden by a {name: value} dict."""
        out = self.nominal
        for k, v in (values or {}).items():
            out[self.index(k)] = v
        return out

    def as_dict(self, values) -> dict:
        return {n: float(v) for n, v in zip(self.names, values)}
