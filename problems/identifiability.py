"""Which parameters a set of measurements determines: the rank and a base set of an identification Jacobian.

A fact of the statement (its residual and its rows), not of a solver: problems use it to state what they
estimate (pose_design's identifiable set, perturbation_evaluation's base set of error parameters), solvers use
it to fix what the data cannot determine (kinecal.solvers re-exports these names).

Columns of J (one per parameter, rows the measured components) are scaled to unit norm first, so metres and radians
compare; a pivoted QR then decides the rank with a relative tolerance on |R_kk| / s_1. A preference order (glob
patterns, first = most wanted in the base set) decides which parameter of a redundant group is kept: the columns are
taken class by class, each class by pivoted QR on what the kept columns do not already explain.
"""
from __future__ import annotations

import fnmatch
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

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


def identifiability(J, names, tol: float = 1e-8, preference=DEFAULT_PREFERENCE,
                    prefer_stronger: bool = False) -> Identifiability:
    """Rank and a base set of the columns of J (rows: measured components, columns: `names`).

    prefer_stronger: of columns that tie after the unit scaling (equal up to a factor), keep the one with the
    larger raw norm (the data see it most per unit) rather than the one rounding favours; a relative nudge of
    1e-9, far above rounding and far below the rank tolerance. Off by default: the base sets of existing results
    were chosen with rounding as the tie-break."""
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
        if prefer_stronger:
            A = A * (1.0 + 1e-9 * norms[cand] / norms[cand].max())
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


def frozen_joints(Q, joint_names, min_range_rad: float = 1e-3) -> list[tuple[str, float]]:
    """Joints whose range over the data is below `min_range_rad` (rad, or m for prismatic): 002 sec 2.4 - a joint
    that is never moved loses the parameters just before it (they merge with the next link's)."""
    Q = np.atleast_2d(np.asarray(Q, float))
    rng = Q.max(axis=0) - Q.min(axis=0)
    return [(n, float(r)) for n, r in zip(joint_names, rng) if r < min_range_rad]
