"""Observability criteria of an identification Jacobian and the Cramer-Rao bound of a calibration.

Rows of J are measured components (metres, one row per measured coordinate of each pose), columns the identifiable
parameters (metres or radians). The criteria are taken on the column-scaled Jacobian J_s = J diag(1/c): with a FIXED
scale c (``column_scale`` of a reference pose set: the RMS of each column per row), criteria of different pose sets
compare; c = None scales each design by its own column RMS. With s_1 >= ... >= s_m the singular values of J_s, M = J_s'J_s
and n the number of poses (Sun and Hollerbach's survey):

    D   = log det M = 2 sum log s_i                      (D-optimal: the volume of the confidence ellipsoid)
    E   = s_m                                            (E-optimal: its longest axis)
    A   = trace M^-1 = sum 1 / s_i^2                     (A-optimal: the mean parameter variance)
    condition_number = s_1 / s_m
    O1  = (s_1 ... s_m)^(1/m) / sqrt(n)                  (Borm-Menq)
    O2  = s_m / s_1                                      (Driels-Pathre)
    O3  = s_m                                            (Nahvi)
    O4  = s_m^2 / s_1                                    (noise amplification, Nahvi-Hollerbach)
    O5  = 1 / sum (1 / s_i)                              (Sun-Hollerbach)

Cramer-Rao bound: with measurement noise of standard deviation sigma (m) per component, unbiased estimates of the
parameters have covariance C >= sigma^2 (J'J)^-1 (J unscaled, in parameter units); the tool position at a test pose t,
with position Jacobian G_t (3 x m), then errs by dp_t with E|dp_t|^2 = trace(G_t C G_t'), and the achievable held-out
RMS over T test poses is sqrt(1/T sum_t trace(G_t C G_t')) (metres): what least squares attains in the linear regime.
``design_criteria`` and ``design_predicted_rms`` take them on a pose-design context (problems/pose_design.py).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


class ObservabilityError(ValueError):
    """An input to a criterion is malformed (wrong shape, non-finite, nothing to identify)."""


def _as_jacobian(J, what="J"):
    J = np.asarray(J, float)
    if J.ndim == 3:  # per pose (N x rows_per_pose x m): stack the poses
        J = J.reshape(-1, J.shape[-1])
    if J.ndim != 2 or J.shape[1] == 0:
        raise ObservabilityError(f"{what} must be (rows x parameters) or (poses x rows x parameters) with at least "
                                 f"one parameter, got shape {np.shape(J)}")
    if not np.all(np.isfinite(J)):
        bad = np.argwhere(~np.isfinite(J))[0]
        raise ObservabilityError(f"{what} has a non-finite entry at row {bad[0]}, column {bad[1]}")
    return J


def column_scale(J_reference) -> np.ndarray:
    """The RMS of each column per row of a reference Jacobian (parameter units -> metres per row): the fixed scale
    c that makes the columns of different pose sets comparable. A column that is zero is an error (the parameter
    is not seen by the reference set: it cannot be scaled, nor identified)."""
    J = _as_jacobian(J_reference, "J_reference")
    c = np.sqrt(np.mean(J * J, axis=0))
    if np.any(c <= 1e-300):
        raise ObservabilityError(f"columns {np.flatnonzero(c <= 1e-300).tolist()} of the reference Jacobian are zero: "
                                 f"those parameters are not seen by the reference poses")
    return c


@dataclass(frozen=True)
class Criteria:
    n_poses: int
    n_params: int
    log_det: float  # D
    min_singular: float  # E
    trace_inverse: float  # A
    condition_number: float
    O1: float
    O2: float
    O3: float
    O4: float
    O5: float
    singular_values: tuple

    def as_dict(self, spectrum: bool = False) -> dict:
        d = asdict(self)
        if not spectrum:
            d.pop("singular_values")
        return d


def criteria_from_singular_values(s, n_poses: int) -> Criteria:
    """All criteria from the singular values of the column-scaled Jacobian (any order) and the number of poses."""
    s = np.sort(np.asarray(s, float).ravel())[::-1]
    if s.size == 0:
        raise ObservabilityError("no singular values: there is no parameter to identify")
    if n_poses < 1:
        raise ObservabilityError(f"n_poses must be >= 1, got {n_poses}")
    m = s.size
    s1, sm = float(s[0]), float(s[-1])
    tiny = sm <= 1e-14 * max(s1, 1e-300)  # rank deficient: the zero direction makes D, A and the O's degenerate
    with np.errstate(divide="ignore"):
        logs = np.log(s)
    return Criteria(
        n_poses=int(n_poses), n_params=m,
        log_det=float(-np.inf if tiny else 2 * logs.sum()),
        min_singular=sm,
        trace_inverse=float(np.inf if tiny else np.sum(1 / s ** 2)),
        condition_number=float(np.inf if tiny else s1 / sm),
        O1=float(0.0 if tiny else np.exp(logs.mean()) / np.sqrt(n_poses)),
        O2=float(0.0 if tiny else sm / s1),
        O3=sm,
        O4=float(0.0 if tiny else sm ** 2 / s1),
        O5=float(0.0 if tiny else 1 / np.sum(1 / s)),
        singular_values=tuple(float(v) for v in s),
    )


def criteria(J, n_poses: int | None = None, scale=None) -> Criteria:
    """Criteria of J (rows x m, or poses x rows x m) scaled by columns: J_s = J / scale (scale None: J's own column
    RMS). n_poses defaults to the first dimension of a 3-D J, else to the number of rows."""
    J3 = np.asarray(J, float)
    if n_poses is None:
        n_poses = J3.shape[0]
    J = _as_jacobian(J)
    c = np.sqrt(np.mean(J * J, axis=0)) if scale is None else np.asarray(scale, float)
    if c.shape != (J.shape[1],):
        raise ObservabilityError(f"scale has {c.size} entries for {J.shape[1]} parameters")
    c = np.where(c > 0, c, 1.0)
    return criteria_from_singular_values(np.linalg.svd(J / c, compute_uv=False), n_poses)


def parameter_covariance(J, sigma_m: float) -> np.ndarray:
    """Cramer-Rao bound sigma^2 (J'J)^-1 of the parameters (J unscaled, unweighted: metres per parameter unit).
    Raises ObservabilityError when J'J is singular (the design does not identify the parameters)."""
    J = _as_jacobian(J)
    if not sigma_m > 0:
        raise ObservabilityError(f"sigma_m must be > 0, got {sigma_m}")
    # through the SVD: the inverse of J'J without squaring the condition number
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    if s.size < J.shape[1] or s[-1] <= 1e-12 * s[0]:
        raise ObservabilityError(f"the information matrix is singular (rank {int(np.sum(s > 1e-12 * s[0]))} of "
                                 f"{J.shape[1]}): no Cramer-Rao bound")
    return sigma_m ** 2 * (Vt.T / s ** 2) @ Vt


def position_crb(G_test, covariance) -> np.ndarray:
    """E|dp_t|^2 = trace(G_t C G_t') per test pose (m^2), G_test: T x 3 x m position Jacobians."""
    G = np.asarray(G_test, float)
    if G.ndim != 3 or G.shape[2] != np.shape(covariance)[0]:
        raise ObservabilityError(f"G_test must be (poses x 3 x {np.shape(covariance)[0]}), got {G.shape}")
    return np.einsum("tij,jk,tik->t", G, np.asarray(covariance, float), G)


def predicted_rms(J_design, G_test, sigma_m: float) -> float:
    """Achievable held-out position RMS (metres): sqrt(mean_t trace(G_t C G_t')) with C the Cramer-Rao bound of
    the design J_design (unscaled) for measurement noise sigma_m per component."""
    return float(np.sqrt(np.mean(position_crb(G_test, parameter_covariance(J_design, sigma_m)))))


# -- of a pose design (problems/pose_design.py: its identifiable columns and fixed column scales) --------------------
def design_criteria(design, Q) -> Criteria:
    """The criteria of the pose set Q (N x n) under a PoseDesign context: its identifiable columns, scaled by its
    fixed column scales (so that the criteria of different pose sets compare)."""
    Q = design.as_configurations(Q)
    return criteria(design.jacobians(Q), n_poses=len(Q), scale=design.scale)


def design_predicted_rms(design, Q, Q_test, sigma_m: float) -> float:
    """Cramer-Rao held-out RMS [m] of the first marker's position over the test poses Q_test after calibrating
    the design's identifiable parameters from Q with noise sigma_m [m] per component."""
    return predicted_rms(design.jacobians(Q).reshape(-1, design.m), design.jacobians(Q_test)[:, :3, :], sigma_m)


def design_predicted_rotation_rms(design, Q, Q_test, sigma_m: float) -> float:
    """Cramer-Rao held-out RMS [rad] of the tool frame's rotation angle over the test poses Q_test, for a design
    of pose (6D) data: sqrt(mean_t trace(G_t C G_t')) with G_t the rotation rows d log(R_t(x_nominal)' R_t(x)) / dx
    [rad per parameter unit] and C the Cramer-Rao bound of the design at sigma_m [m] per position component (and
    sigma_m / design.rotation_weight [rad] per rotation component: the ratio the design was made for)."""
    if getattr(design, "measure", "position") != "pose":
        raise ObservabilityError("a rotation RMS needs a design for pose data (measure='pose')")
    G = design.jacobians(Q_test)[:, 3:6, :] / design.rotation_weight
    C = parameter_covariance(design.jacobians(Q).reshape(-1, design.m), sigma_m)
    return float(np.sqrt(np.mean(position_crb(G, C))))
