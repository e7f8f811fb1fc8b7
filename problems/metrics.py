"""Per-row error metrics, written once, next to the residuals they measure.

    pose_distance(T, T_ref)        position error |t - t_ref| [m] and rotation angle of R_ref' R [rad], per pose
    row_errors(chain, x, rows)     the same of a chain at parameters x against measured rows (masked components
                                   left out; position data: one error per marker, rotation nan)
    rms_metrics(pos, rot)          {'pos_rms_mm': sqrt(mean pos^2) [mm], 'rot_rms_deg': sqrt(mean rot^2) [deg]}
"""
from __future__ import annotations

import numpy as np

from kinecal.models import transforms as tf


def pose_distance(T, T_ref):
    """(pos [m], rot [rad]) arrays over the N poses of T and T_ref (N x 4 x 4, or one 4 x 4 each)."""
    T, T_ref = np.asarray(T, float), np.asarray(T_ref, float)
    single = T.ndim == 2
    T, T_ref = T.reshape(-1, 4, 4), T_ref.reshape(-1, 4, 4)
    pos = np.linalg.norm(T[:, :3, 3] - T_ref[:, :3, 3], axis=1)
    rot = tf.rotation_angles(np.matmul(T_ref[:, :3, :3].transpose(0, 2, 1), T[:, :3, :3]))
    return (float(pos[0]), float(rot[0])) if single else (pos, rot)


def row_errors(chain, x, rows, fk=None):
    """Per-row position error [m] and rotation angle [rad] (nan for position data) of parameters x on rows.
    Partial rotation data: the norm of the measured components of the rotation vector. fk: the chain's kinematics
    at x on these rows when the caller has them already (``chain.fk_many(rows.q, x)`` for pose data,
    ``chain.points_many(rows.q, x)`` otherwise; the same numbers without a second evaluation)."""
    m = rows.mask != 0
    if rows.kind == "pose":
        T = chain.fk_many(rows.q, x) if fk is None else fk
        pos = np.linalg.norm((T[:, :3, 3] - rows.y[:, :3]) * m[:, :3], axis=1)
        Rm = rows.y[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
        dR = np.matmul(Rm.transpose(0, 2, 1), T[:, :3, :3])  # R_meas' R_est per row
        if m[:, 3:].all():
            rot = tf.rotation_angles(dR)
        elif m[:, 3:].any():
            rot = np.linalg.norm(tf.rotation_logs(dR) * m[:, 3:], axis=1)
        else:
            rot = np.full(len(T), np.nan)
        return pos, rot
    P = chain.points_many(rows.q, x) if fk is None else fk
    Pm = rows.y.reshape(len(rows), -1, 3)
    return np.linalg.norm((P - Pm) * m.reshape(len(rows), -1, 3), axis=2).ravel(), np.full(len(rows), np.nan)


def rms_metrics(pos, rot=None):
    """RMS of per-row errors: pos [m] -> 'pos_rms_mm'; rot [rad] -> 'rot_rms_deg' (None when all nan or absent)."""
    out = {"pos_rms_mm": float(np.sqrt(np.mean(np.square(pos))) * 1e3)}
    out["rot_rms_deg"] = None if rot is None or np.all(np.isnan(rot)) else float(
        np.degrees(np.sqrt(np.nanmean(np.square(rot)))))
    return out
