"""Which parameters a set of measurements determines: the rank and a base set of an identification Jacobian.

A fact of the statement (its residual and its rows), not of a solver: problems use it to state what they
estimate (pose_design's identifiable set, perturbation_evaluation's base set of error parameters), solvers use
it to fix what the data cannot determine (kinecal.solvers re-exports these names).

Columns of J (one per parameter, rows the measured components) are scaled to unit norm first, so metres and radians
compare; a pivoted QR then decides the rank with a relative tolerance on |R_kk| / s_1. A preference order (glob
patterns, first = most wanted in the base set) decides which parameter of a redundant group is kept: the columns are
taken class by class, each class by pivoted QR on what the kept columns do not already explain.

A drift coefficient (models.drift: ``<parameter>@<covariate>^<d>``) of an unidentifiable parameter p_k is left
out when a parameter that absorbs p_k has a coefficient of the same covariate and degree. Its column is
J_k (c - c_ref)^d, and J_k = sum_j b_j J_j over the absorbing parameters j row by row, so its column is
sum_j b_j (J_j (c - c_ref)^d): the absorbing coefficients' columns, plus the share of the absorbers without one.
That share alone makes it pass the rank test: a stand-in for slopes that were not asked for, with a standard error
of 1/b_j times the others' (--drift 'temperature_C:*.z' on a UR5: shoulder_pan_joint.z's slope, absorbed by base.z
and a little of base.y, estimated at +-8e-5 m/K with sd 1.4e-4 m/K against the other slopes' 4e-7). When no absorber
has such a coefficient, the column is a new direction and the rank test decides (an upper arm that sags with the
shoulder angle: elbow_joint.ry is absorbed by constants, its series in the angle is identifiable). The base set is
recomputed without the coefficients left out until none is left to leave out.
"""
from __future__ import annotations

import fnmatch
import sys
from dataclasses import dataclass

import numpy as np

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
    follow_parameter: tuple = ()  # drift coefficients left out: their parameter is absorbed by drifting ones


def drift_parameter(name: str):
    """The parameter a drift coefficient ``<parameter>@<covariate>^<d>`` belongs to, or None for a constant."""
    return name.split("@", 1)[0] if "@" in name else None


def identification_point(names, x) -> np.ndarray:
    """Where the rank test reads J: x with every drift coefficient at 0 (its nominal, the constant model). At fitted
    slopes of microns per kelvin the constants' exact confounding (a joint's rx and rz about its own axis) is split
    at second order only, singular values ~1e-6 of the largest that the 1e-8 rank test would count and a fit would
    wander along (measured on a warming UR5 with '*.z': rank 40 at the slopes, 36 at zero); at zero the test sees
    the model's structure, the slopes' columns J_k (c - c_ref)^d included."""
    x = np.array(x, float)
    for i, n in enumerate(names):
        if drift_parameter(n) is not None:
            x[i] = 0.0
    return x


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
    parent = {i: names.index(drift_parameter(n)) for i, n in enumerate(names)
              if drift_parameter(n) is not None and drift_parameter(n) in names}
    out: set[int] = set()  # coefficients left out: stand-ins for the absorbing parameters' coefficients
    while True:
        Ju = Js.copy()
        Ju[:, sorted(out)] = 0.0
        s = np.linalg.svd(Ju, compute_uv=False) if Ju.size else np.zeros(0)
        keep = _base_set(Ju, names, norms, s, tol, preference, prefer_stronger, set(zero) | out)
        more = {i for i in keep if i in parent and parent[i] not in keep
                and _absorbed_by_drifting(Js, names, keep, parent, i)}
        if not more:
            break
        out |= more
    rank = len(keep)
    cond = float(s[0] / s[rank - 1]) if rank and s[rank - 1] > 0 else float("inf")
    unid = tuple(names[i] for i in range(len(names)) if i not in keep)
    return Identifiability(rank, len(names), tuple(names[i] for i in keep), unid, s, cond,
                           tuple(names[i] for i in zero), tuple(names[i] for i in sorted(out)))


def _absorbed_by_drifting(Js, names, keep, parent, i) -> bool:
    """Whether a kept constant that absorbs coefficient i's parameter (weight above 1e-3 in the least-squares
    combination of the kept constants' unit columns, as diagnostics.confounded_with reads it) has a coefficient of
    the same covariate and degree."""
    k = parent[i]
    suffix = names[i].split("@", 1)[1]
    const = [j for j in keep if j not in parent]
    if not const:
        return False
    b = np.linalg.lstsq(Js[:, const], Js[:, k], rcond=None)[0]
    return any(abs(bj) > 1e-3 and f"{names[j]}@{suffix}" in names for j, bj in zip(const, b))


def _base_set(Js, names, norms, s, tol, preference, prefer_stronger, skip) -> list:
    """Indices of a base set of the unit-norm columns Js (class by class, pivoted QR), the columns `skip` left out."""
    keep: list[int] = []
    Q = np.zeros((Js.shape[0], 0))
    for cls in _classes(names, preference):
        cand = [i for i in cls if i not in skip]
        if not cand:
            continue
        A = Js[:, cand] - Q @ (Q.T @ Js[:, cand])
        if A.shape[0] == 0:
            continue
        if prefer_stronger:
            A = A * (1.0 + 1e-9 * norms[cand] / norms[cand].max())
        R, piv = pivoted_qr(A)
        d = np.abs(np.diag(R))
        k = int(np.sum(d > tol * max(1.0, s[0] if s.size else 1.0)))
        chosen = [cand[p] for p in piv[:k]]
        keep += chosen
        if chosen:
            Q, _ = np.linalg.qr(Js[:, keep])
    return keep


_GEQP3 = []  # [LAPACK dgeqp3 of scipy's _flapack, or None: scipy.linalg.qr], filled on first use


def _geqp3():
    """scipy's f2py wrapper of LAPACK dgeqp3, loaded from its extension file alone (the module scipy.linalg.qr calls),
    or None when that file cannot be found or loaded (then scipy.linalg.qr itself). Importing the package
    scipy.linalg costs ~0.2 s of CPU on every calibrate process (it imports scipy's array-API layer, which imports
    all of numpy's submodules, f2py and numpy.ma among them); the extension alone needs only numpy."""
    if not _GEQP3:
        fn = None
        try:
            import importlib.machinery
            import importlib.util
            import os

            spec = importlib.util.find_spec("scipy")  # (a top-level name: found, not imported)
            folder = os.path.join(os.path.dirname(spec.origin), "linalg")
            for suffix in importlib.machinery.EXTENSION_SUFFIXES:
                path = os.path.join(folder, "_flapack" + suffix)
                if os.path.isfile(path):
                    name = "scipy.linalg._flapack"
                    there = name in sys.modules
                    loader = importlib.machinery.ExtensionFileLoader(name, path)
                    try:
                        mod = importlib.util.module_from_spec(
                            importlib.util.spec_from_file_location(name, path, loader=loader))
                        loader.exec_module(mod)
                    finally:  # (CPython files a single-phase extension in sys.modules as it loads: a submodule
                        if not there:  # without its package there, which a later import of scipy.linalg would
                            sys.modules.pop(name, None)  # find half set up; it loads its own copy instead)
                    fn = mod.dgeqp3
                    break
        except Exception:  # noqa: BLE001  any layout or loading surprise: scipy.linalg.qr, the same numbers
            fn = None
        _GEQP3.append(fn)
    return _GEQP3[0]


def pivoted_qr(A):
    """(R, piv) of the column-pivoted QR A[:, piv] = Q R (LAPACK dgeqp3; R upper triangular, min(M, N) x N, |R_kk|
    non-increasing; piv 0-based), bit for bit what ``scipy.linalg.qr(A, mode="economic", pivoting=True)`` returns
    but Q (the same routine of the same library with the same workspace query, as scipy.linalg's safecall makes it;
    tests/test_identifiability_unit.py compares the bytes). Non-finite entries are a ValueError, as scipy's check;
    an empty or non-float64 A goes to scipy.linalg.qr."""
    a = np.asarray_chkfinite(A)
    geqp3 = _geqp3() if a.ndim == 2 and a.dtype == np.float64 and a.size else None
    if geqp3 is None:
        import scipy.linalg as sla

        _, R, piv = sla.qr(a, mode="economic", pivoting=True)
        return R, piv
    M, N = a.shape
    try:
        lwork = geqp3(a, lwork=-1, overwrite_a=False)[-2][0].real.astype(np.int_)  # the workspace query
        qr, piv, _, _, info = geqp3(a, lwork=lwork, overwrite_a=False)
    except (TypeError, IndexError, AttributeError):  # another scipy's wrapper signature: scipy.linalg.qr from now on
        _GEQP3[0] = None
        return pivoted_qr(a)
    if info < 0:
        raise ValueError(f"illegal value in {-info}th argument of internal geqp3")
    piv -= 1  # (1-based from LAPACK)
    return (np.triu(qr) if M < N else np.triu(qr[:N, :])), piv


def frozen_joints(Q, joint_names, min_range_rad: float = 1e-3) -> list[tuple[str, float]]:
    """Joints whose range over the data is below `min_range_rad` (rad, or m for prismatic): 002 sec 2.4 - a joint
    that is never moved loses the parameters just before it (they merge with the next link's)."""
    Q = np.atleast_2d(np.asarray(Q, float))
    rng = Q.max(axis=0) - Q.min(axis=0)
    return [(n, float(r)) for n, r in zip(joint_names, rng) if r < min_range_rad]
