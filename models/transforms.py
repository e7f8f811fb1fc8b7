"""Homogeneous transforms that work the same on floats, numpy arrays and CasADi SX/MX.

Every function returns a 4x4 homogeneous matrix (numpy ``ndarray`` for numeric input, the CasADi
type of the input otherwise). Angles in radians, lengths in metres.

    rx(a), ry(a), rz(a)        rotation about a local axis
    tx(d), ty(d), tz(d)        translation along a local axis
    trans(v)                   translation by a 3-vector
    rpy(r, p, y)               ROS fixed-axis roll-pitch-yaw: R = Rz(y) Ry(p) Rx(r)
    axis_angle(w, q)           rotation by q about the unit axis w (Rodrigues)
    exp6(w, v, q)              SE(3) exponential of the twist (w, v) times q
    inv(T)                     rigid inverse
and the error maps used by the residuals and metrics: ``rotation_log`` (SO(3) log, smooth at identity),
``pose_error`` (position difference + rotation vector).
"""
from __future__ import annotations

import numpy as np

try:  # casadi is a hard dependency, but keep the numeric path importable on its own
    import casadi as ca

    _CA_TYPES = (ca.SX, ca.MX, ca.DM)
except ImportError:  # pragma: no cover
    ca = None
    _CA_TYPES = ()


def is_symbolic(*xs) -> bool:
    """True when any argument is a CasADi matrix (SX, MX or DM)."""
    return any(isinstance(x, _CA_TYPES) for x in xs)


def _sym_type(*xs):
    for x in xs:
        if isinstance(x, (ca.SX, ca.MX)) if ca else False:
            return type(x)
    return ca.DM if ca else None


def _sin(x):
    return ca.sin(x) if is_symbolic(x) else np.sin(x)


def _cos(x):
    return ca.cos(x) if is_symbolic(x) else np.cos(x)


def matrix(rows, *like):
    """Build a matrix from nested rows, symbolic when any entry (or `like`) is symbolic."""
    flat = [e for row in rows for e in row]
    if is_symbolic(*flat, *like):
        return ca.vertcat(*[ca.horzcat(*row) for row in rows])
    return np.array(rows, dtype=float)


def eye4(*like):
    if is_symbolic(*like):
        return _sym_type(*like).eye(4)
    return np.eye(4)


def rx(a):
    c, s = _cos(a), _sin(a)
    return matrix([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]], a)


def ry(a):
    c, s = _cos(a), _sin(a)
    return matrix([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]], a)


def rz(a):
    c, s = _cos(a), _sin(a)
    return matrix([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], a)


def trans(x, y=None, z=None):
    """Translation by (x, y, z) [m]; ``trans(v)`` with a 3-vector also works."""
    if y is None:
        x, y, z = x[0], x[1], x[2]
    return matrix([[1, 0, 0, x], [0, 1, 0, y], [0, 0, 1, z], [0, 0, 0, 1]], x, y, z)


def tx(d):
    return trans(d, 0, 0)


def ty(d):
    return trans(0, d, 0)


def tz(d):
    return trans(0, 0, d)


def rpy(r, p, y):
    """ROS fixed-axis RPY: R = Rz(y) Ry(p) Rx(r) (pinocchio ``rpy.rpyToMatrix``)."""
    return mul(rz(y), ry(p), rx(r))


def mul(*Ts):
    """Product of transforms, numeric or symbolic."""
    out = Ts[0]
    for T in Ts[1:]:
        if is_symbolic(out, T):
            out = ca.mtimes(out, T)
        else:
            out = out @ T
    return out


def inv(T):
    """Inverse of a rigid transform: [R' , -R' p]."""
    if is_symbolic(T):
        R = T[:3, :3]
        p = T[:3, 3]
        top = ca.horzcat(R.T, -ca.mtimes(R.T, p))
        return ca.vertcat(top, ca.horzcat(0, 0, 0, 1))
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def inv_many(T) -> np.ndarray:
    """Rigid inverses of a stack of transforms (N x 4 x 4): [R_i', -R_i' p_i]."""
    T = np.asarray(T, float)
    out = np.zeros_like(T)
    Rt = T[:, :3, :3].transpose(0, 2, 1)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, T[:, :3, 3])
    out[:, 3, 3] = 1
    return out


def skew(w):
    return matrix([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], *w)


def axis_angle(w, q):
    """Rotation by q [rad] about the unit axis w (3 numbers): Rodrigues' formula, 4x4."""
    W = skew(w)
    sym = is_symbolic(q, *w)
    I3 = (_sym_type(q, *w).eye(3) if sym else np.eye(3))
    WW = ca.mtimes(W, W) if sym else W @ W
    R = I3 + _sin(q) * W + (1 - _cos(q)) * WW
    return _homog(R, [0, 0, 0])


def exp6(w, v, q):
    """SE(3) exponential exp([xi] q) of the unit twist xi = (w, v) (|w| = 1, or w = 0 for a translation).

    For a revolute twist, v = -w x r for a point r on the axis; the translation is
    (I - R) (w x v) + w w' v q.
    """
    sym = is_symbolic(q, *w, *v)
    Rm = axis_angle(w, q)[:3, :3]
    if sym:
        wv = ca.vertcat(*w)
        vv = ca.vertcat(*v)
        I3 = _sym_type(q, *w, *v).eye(3)
        p = ca.mtimes(I3 - Rm, ca.cross(wv, vv)) + ca.mtimes(wv, ca.mtimes(wv.T, vv)) * q
    else:
        wv = np.asarray(w, float)
        vv = np.asarray(v, float)
        p = (np.eye(3) - Rm) @ np.cross(wv, vv) + wv * (wv @ vv) * q
    return _homog(Rm, p)


def _homog(R, p):
    if is_symbolic(R, p) or is_symbolic(*[p[i] for i in range(3)]):
        pv = p if is_symbolic(p) else ca.vertcat(*[p[i] for i in range(3)])
        return ca.vertcat(ca.horzcat(R, pv), ca.horzcat(0, 0, 0, 1))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def rotation_log(R):
    """SO(3) logarithm as a rotation vector [rad], smooth at the identity (safe to differentiate).

    theta / sin(theta) * vee(R - R')/2, with theta/sin(theta) replaced by its Taylor series
    1 + u/3 + 2u^2/15 (u = 1 - cos theta) near the identity, where the closed form is 0/0.
    Valid for rotation angles below pi.
    """
    if is_symbolic(R):
        v = 0.5 * ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])
        c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1)
        u = 1 - c
        cs = ca.fmin(ca.fmax(c, -1 + 1e-12), 1 - 1e-6)  # keep the exact branch finite everywhere
        exact = ca.acos(cs) / ca.sqrt(1 - cs * cs)
        series = 1 + u / 3 + 2 * u * u / 15
        return ca.if_else(u < 1e-6, series, exact) * v
    R = np.asarray(R, float)
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    c = np.clip(0.5 * (np.trace(R) - 1), -1.0, 1.0)
    s = np.linalg.norm(v)
    theta = np.arctan2(s, c)
    if s < 1e-12:
        if c > 0:
            return v
        # rotation by pi: axis from the symmetric part
        B = 0.5 * (R + np.eye(3))
        axis = B[np.argmax(np.diag(B))]
        return np.pi * axis / np.linalg.norm(axis)
    return theta / s * v


def rotation_angle(R) -> float:
    """Angle [rad] of a rotation matrix, robust near 0 and pi (numeric only)."""
    R = np.asarray(R, float)
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    c = 0.5 * (np.trace(R) - 1)
    return float(np.arctan2(np.linalg.norm(v), c))


def rotation_angles(R) -> np.ndarray:
    """``rotation_angle`` of each of N rotation matrices (N x 3 x 3) [rad], vectorised (numeric only)."""
    R = np.asarray(R, float)
    v = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    c = 0.5 * (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1)
    return np.arctan2(np.linalg.norm(v, axis=1), c)


def rotation_logs(R) -> np.ndarray:
    """``rotation_log`` of each of N rotation matrices (N x 3 x 3): N x 3 rotation vectors [rad], vectorised
    (numeric only; the rare rotation by pi row by row)."""
    R = np.asarray(R, float)
    v = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    c = np.clip(0.5 * (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1), -1.0, 1.0)
    s = np.linalg.norm(v, axis=1)
    small = s < 1e-12
    out = np.arctan2(s, c)[:, None] / np.where(small, 1.0, s)[:, None] * v
    out[small] = v[small]
    for i in np.flatnonzero(small & (c <= 0)):
        out[i] = rotation_log(R[i])
    return out


def pose_error(T_meas, T_est):
    """6-vector error of an estimated pose against a measured one:
    (p_est - p_meas [m], log(R_meas' R_est) [rad], the rotation vector in the measured frame)."""
    if is_symbolic(T_meas, T_est):
        dp = T_est[:3, 3] - T_meas[:3, 3]
        dR = ca.mtimes(T_meas[:3, :3].T, T_est[:3, :3])
        return ca.vertcat(dp, rotation_log(dR))
    T_meas = np.asarray(T_meas)
    T_est = np.asarray(T_est)
    return np.concatenate([T_est[:3, 3] - T_meas[:3, 3], rotation_log(T_meas[:3, :3].T @ T_est[:3, :3])])


def rpy_from_matrix(R):
    """Inverse of ``rpy`` (ROS/URDF convention), numeric; pitch in [-pi/2, pi/2]. Accurate to rounding even at
    pitch = +-pi/2 (common in URDF origins): roll is solved last from Rx(roll) = Ry(pitch)' Rz(yaw)' R, so it absorbs
    the error of an ill-conditioned yaw."""
    R = np.asarray(R, float)
    c = np.hypot(R[0, 0], R[1, 0])
    pitch = np.arctan2(-R[2, 0], c)
    yaw = np.arctan2(R[1, 0], R[0, 0]) if c > 1e-300 else 0.0
    M = (ry(pitch)[:3, :3].T @ rz(yaw)[:3, :3].T) @ R
    roll = np.arctan2(M[2, 1] - M[1, 2], M[1, 1] + M[2, 2])
    return np.array([roll, pitch, yaw])


def is_rotation(R, tol=1e-6) -> bool:
    R = np.asarray(R, float)
    return R.shape == (3, 3) and np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol
