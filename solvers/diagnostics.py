"""Diagnostics of the identification Jacobian: rank, unidentifiable parameters, base-parameter selection.

Columns are scaled to unit norm first (so metres and radians compare), then a pivoted QR decides the rank with a
relative tolerance on |R_kk| / |R_00|. A preference order (glob patterns, first = most wanted in the base set)
decides which parameter of a redundant group is kept: columns are taken class by class, each class by pivoted QR
on what the kept columns do not already explain.
"""
from __future__ import annotations

import fnmatch
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla


class IdentifiabilityError(ValueError):
    """The data cannot determine the parameters asked for (and no prior makes the problem well posed)."""


DEFAULT_PREFERENCE = ("base.*", "tool*.*")


@dataclass(frozen=True)
class Identifiability:
    rank: int
    n_params: int
    identifiable: tuple  # names of a base set, in the order chosen
    unidentifiable: tuple  # the rest (a minimal set whose removal restores full rank)
    singular_values: np.ndarray  # of the column-scaled Jacobian
    condition_number: float
    zero_columns: tuple  # parameters the data do not touch at all


def _classes(names, preference):
    order = []
    for pat in preference:
        cls = [i for i, n in enumerate(names) if fnmatch.fnmatchcase(n, pat) and not any(i in c for c in order)]
        if cls:
            order.append(cls)
    rest = [i for i in range(len(names)) if not any(i in c for c in order)]
    if rest:
        order.append(rest)
    return order


def identifiability(J, names, tol: float = 1e-8, preference=DEFAULT_PREFERENCE) -> Identifiability:
    """Rank and a base set of the columns of J (rows: measured components, columns: `names`)."""
    J = np.asarray(J, float)
    names = list(names)
    norms = np.linalg.norm(J, axis=0)
    scale_ref = norms.max() if norms.size else 1.0
    zero = [i for i, nv in enumerate(norms) if nv <= 1e-12 * max(scale_ref, 1e-300)]
    Js = J / np.where(norms > 0, norms, 1.0)
    Js[:, zero] = 0.0
    s = np.linalg.svd(Js, compute_uv=False) if Js.size else np.zeros(0)
    keep: list[int] = []
    Q = np.zeros((J.shape[0], 0))
    for cls in _classes(names, preference):
        cand = [i for i in cls if i not in zero]
        if not cand:
            continue
        A = Js[:, cand] - Q @ (Q.T @ Js[:, cand])
        if A.shape[0] == 0:
            continue
        _, R, piv = sla.qr(A, mode="economic", pivoting=True)
        d = np.abs(np.diag(R))
        k = int(np.sum(d > tol * max(1.0, s[0] if s.size else 1.0)))
        chosen = [cand[p] for p in piv[:k]]
        keep += chosen
        if chosen:
            Q, _ = np.linalg.qr(Js[:, keep])
    rank = len(keep)
    cond = float(s[0] / s[rank - 1]) if rank and s[rank - 1] > 0 else float("inf")
    unid = tuple(names[i] for i in range(len(names)) if i not in keep)
    return Identifiability(rank, len(names), tuple(names[i] for i in keep), unid, s, cond,
                           tuple(names[i] for i in zero))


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
        out.append(" ".join(f"{'+' if c > 0 else '-'} {abs(c):.3g}*{n}" for _, c, n in terms[:max_terms]).lstrip("+ "))
    return out
