"""Simulated calibration data: seeded random poses within joint limits, a perturbed "true" robot, noisy measurements.

Randomness only from an explicit seed (numpy Generator); the same seed gives the same numbers.
"""
from __future__ import annotations

import numpy as np

from kinecal.models import transforms as tf
from .measurements import Rows, rows_from_arrays


def random_configurations(chain, n: int, rng, margin: float = 0.05) -> np.ndarray:
    """n joint configurations uniform within the limits (shrunk by `margin` of the range at each end)."""
    lo, hi = chain.skeleton.limits
    span = hi - lo
    return lo + span * margin + rng.random((n, chain.n_joints)) * span * (1 - 2 * margin)


def perturbed_parameters(chain, sd_m: float, sd_rad: float, rng, names=None) -> np.ndarray:
    """A "true" parameter vector: the nominal plus normal errors (sd_m on lengths, sd_rad on angles and unitless
    direction components) on `names` (default: every parameter)."""
    p = chain.params.nominal
    names = chain.params.names if names is None else names
    for n in names:
        k = chain.params.index(n)
        p[k] += rng.normal() * (sd_m if chain.params[k].unit == "m" else sd_rad)
    return p


def _rotate_noise(R, sd_rad, rng):
    v = rng.normal(size=3) * sd_rad
    ang = np.linalg.norm(v)
    if ang == 0:
        return R
    return R @ tf.axis_angle(v / ang, ang)[:3, :3]


def measure(chain, Q, p_true, kind: str = "pose", noise_m: float = 0.0, noise_rad: float = 0.0, rng=None) -> Rows:
    """Measurements of the true robot at configurations Q, with normal noise (sd per component)."""
    rng = rng if rng is not None else np.random.default_rng(0)
    if kind == "pose":
        T = chain.fk_many(Q, p_true).copy()
        # per row: 3 position draws, then 3 rotation draws (the order of the row-by-row loop this replaces, so a
        # seed gives the same data); the rotation noise is R @ exp([v]x), by Rodrigues' formula as in axis_angle
        d = rng.normal(size=(len(T), 6))
        T[:, :3, 3] += d[:, :3] * noise_m
        v = d[:, 3:] * noise_rad
        ang = np.linalg.norm(v, axis=1)
        turn = ang != 0
        if turn.any():
            u = v[turn] / ang[turn, None]
            z = np.zeros(len(u))
            W = np.stack([np.stack([z, -u[:, 2], u[:, 1]], 1), np.stack([u[:, 2], z, -u[:, 0]], 1),
                          np.stack([-u[:, 1], u[:, 0], z], 1)], 1)
            a = ang[turn, None, None]
            dR = np.eye(3) + np.sin(a) * W + (1 - np.cos(a)) * np.matmul(W, W)
            T[turn, :3, :3] = np.matmul(T[turn, :3, :3], dR)
        return rows_from_arrays(Q, T, "pose")
    P = chain.points_many(Q, p_true)
    P = P + rng.normal(size=P.shape) * noise_m
    return rows_from_arrays(Q, P, "position")
