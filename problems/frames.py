"""Closed-form initial guess of the unknown base (world-to-base) and tool (flange-to-measured-frame) transforms.

Pose data: alternate B = mean_i(T_m,i T^-1 F_i^-1) and T = mean_i(F_i^-1 B^-1 T_m,i) (rotations averaged by
projecting the sum onto SO(3)). Position data: alternate the rigid registration (Kabsch) of B * F_i * t onto the
measured points and the linear least squares for the tool point t given B. F_i is the nominal kinematics.
"""
from __future__ import annotations

import numpy as np

from kinecal.models import marker_block, transforms as tf


def _project_so3(M):
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def kabsch(A, B):
    """Rigid (R, t) minimising sum |R a_i + t - b_i|^2 (rows of A, B are points)."""
    ca_, cb = A.mean(0), B.mean(0)
    H = (A - ca_).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca_


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def register_frames(chain, rows, p=None, iterations: int = 30) -> dict:
    """Initial values {name: value} for ``base.*`` and each marker's ``tool*.*`` block, from the data."""
    p = chain.params.nominal if p is None else np.asarray(p, float).copy()
    names = chain.params.names
    # flange poses: the chain with identity base and tool blocks
    for blk in ["base"] + [marker_block(m) for m in chain.markers]:
        for c in ("x", "y", "z", "rx", "ry", "rz"):
            p[names.index(f"{blk}.{c}")] = 0.0
    F = chain.fk_many(rows.q, p)
    out = {}
    if rows.kind == "pose":
        Tm = np.zeros((len(rows), 4, 4))
        Tm[:, 3, 3] = 1
        Tm[:, :3, 3] = rows.y[:, :3]
        Tm[:, :3, :3] = rows.y[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
        B, Tt = np.eye(4), np.eye(4)
        Finv = tf.inv_many(F)
        # only the top three rows of each product are used (its rotation and translation): the products of the top
        # rows alone, into buffers made once (the same dot products, so the same bits, as the full 4 x 4 products'
        # top rows: tests/test_whole_process.py; ~20 % less time, 0.25 s at 20000 rows)
        Tm3, Finv3 = np.ascontiguousarray(Tm[:, :3]), np.ascontiguousarray(Finv[:, :3])
        X, Y = np.empty((len(rows), 3, 4)), np.empty((len(rows), 3, 4))
        for _ in range(iterations):
            Bs = np.matmul(np.matmul(Tm3, tf.inv(Tt), out=X), Finv, out=Y)  # (T_m,i T^-1 F_i^-1)[:3]
            B = _T(_project_so3(Bs[:, :, :3].sum(0)), Bs[:, :, 3].mean(0))
            Ts = np.matmul(np.matmul(Finv3, tf.inv(B), out=X), Tm, out=Y)  # (F_i^-1 B^-1 T_m,i)[:3]
            Tt = _T(_project_so3(Ts[:, :, :3].sum(0)), Ts[:, :, 3].mean(0))
        tools = {chain.markers[0]: Tt}
    else:
        K = len(chain.markers)
        Pm = rows.y.reshape(len(rows), K, 3)
        t = np.zeros((K, 3))
        B = np.eye(4)
        for _ in range(iterations):
            pred = np.einsum("nij,kj->nki", F[:, :3, :3], t) + F[:, None, :3, 3]
            R, tt = kabsch(pred.reshape(-1, 3), Pm.reshape(-1, 3))
            B = _T(R, tt)
            # t_k from B^-1 P_m = R_F t + p_F (linear least squares over the rows)
            local = (Pm - tt) @ R  # rows: R' (P - tt)
            for k in range(K):
                A = F[:, :3, :3].reshape(-1, 3)
                b = (local[:, k, :] - F[:, :3, 3]).reshape(-1)
                t[k] = np.linalg.lstsq(A, b, rcond=None)[0]
        tools = {m: _T(np.eye(3), t[k]) for k, m in enumerate(chain.markers)}
    rpyB = tf.rpy_from_matrix(B[:3, :3])
    out.update({f"base.{c}": float(v) for c, v in zip(("x", "y", "z", "rx", "ry", "rz"), [*B[:3, 3], *rpyB])})
    for m, Tt in tools.items():
        blk = marker_block(m)
        r = tf.rpy_from_matrix(Tt[:3, :3])
        out.update({f"{blk}.{c}": float(v) for c, v in zip(("x", "y", "z", "rx", "ry", "rz"), [*Tt[:3, 3], *r])})
    return out
