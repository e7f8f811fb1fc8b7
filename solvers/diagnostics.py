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
        txt = " ".join(f"{'+' if c > 0 else '-'} {'' if abs(abs(c) - 1) < 1e-3 else f'{abs(c):.3g}*'}{n}"
                       for _, c, n in terms[:max_terms])
        out.append(txt[2:] if txt.startswith("+ ") else txt)
    return out


def frozen_joints(Q, joint_names, min_range_rad: float = 1e-3) -> list[tuple[str, float]]:
    """Joints whose range over the data is below `min_range_rad` (rad, or m for prismatic): 002 sec 2.4 - a joint
    that is never moved loses the parameters just before it (they merge with the next link's)."""
    Q = np.atleast_2d(np.asarray(Q, float))
    rng = Q.max(axis=0) - Q.min(axis=0)
    return [(n, float(r)) for n, r in zip(joint_names, rng) if r < min_range_rad]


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
