"""Diagnostics of the identification Jacobian: rank and base set (re-exported), null space, confounders.

The rank and the base set (``identifiability``, pivoted QR on unit-norm columns with a preference order) are
defined in kinecal.problems.identifiability; here: readable null-space directions and what absorbs a redundant
parameter, for the solver's notices.
"""
from __future__ import annotations

import numpy as np

# the rank test and the base-set choice are facts of a statement (problems use them too): they live in
# problems/identifiability.py and are re-exported here for the solvers and their users
from kinecal.problems.identifiability import DEFAULT_PREFERENCE, Identifiability  # noqa: F401
from kinecal.problems.identifiability import frozen_joints, identifiability  # noqa: F401


class IdentifiabilityError(ValueError):
    """The data cannot determine the parameters asked for (and no prior makes the problem well posed)."""


def null_space_combinations(J, names, tol: float = 1e-8, max_terms: int = 6) -> list[str]:
    """Readable null-space directions of the column-scaled J, e.g. ``'joint2.d - joint3.d'``."""
    J = np.asarray(J, float)
    norms = np.linalg.norm(J, axis=0)
    Js = J / np.where(norms > 0, norms, 1.0)
    _, s, Vt = np.linalg.svd(Js)
    r = int(np.sum(s > tol * s[0]))
    out = []
    for v in Vt[r:]:
        v = v / np.where(norms > 0, norms, 1.0)  # back to parameter units
        v = v / np.abs(v).max()
        terms = [(abs(c), c, names[i]) for i, c in enumerate(v) if abs(c) > 1e-6]
        terms.sort(reverse=True)
        txt = " ".join(f"{'+' if c > 0 else '-'} {'' if abs(abs(c) - 1) < 1e-3 else f'{abs(c):.3g}*'}{n}"
                       for _, c, n in terms[:max_terms])
        out.append(txt[2:] if txt.startswith("+ ") else txt)
    return out


def confounded_with(J, names, target: str, identifiable=None, limit: int = 3) -> list[str]:
    """The identifiable parameters that absorb `target`: its column of J written as a combination of theirs
    (least squares on column-scaled J), the largest contributions first."""
    J = np.asarray(J, float)
    names = list(names)
    norms = np.linalg.norm(J, axis=0)
    Js = J / np.where(norms > 0, norms, 1.0)
    base = [names.index(n) for n in (identifiable if identifiable is not None else names) if n != target]
    c = np.linalg.lstsq(Js[:, base], Js[:, names.index(target)], rcond=None)[0]
    order = np.argsort(-np.abs(c))
    return [names[base[i]] for i in order[:limit] if abs(c[i]) > 1e-3]
