"""hand_eye, hand_eye_motion: the two frames of a camera-robot setup, without the joints (robot-world hand-eye).

Notation: T_a_b is the pose of frame b in frame a (it maps b coordinates to a coordinates), F_i = T_base_flange at
row i (the robot's nominal forward kinematics), C_i the pose the camera measured at row i.

hand_eye (absolute poses; the chain's frames-only least squares, open_chain_ls with only base.* and tool.* free):

    eye-to-hand (fixed camera, marker on the tool):   C_i = T_camera_marker,i = X F_i Z
                 X = T_camera_base (base.*),  Z = T_flange_marker (tool.*)
    eye-in-hand (camera on the flange, fixed board):  C_i = T_camera_board,i;  C_i^-1 = T_board_base F_i T_flange_camera
                 fitted as C_i^-1 = X F_i Z with X = T_board_base (base.*), Z = T_flange_camera (tool.*)

  per-row residual w * [p(X F_i Z) - p_m ; log(R_m' R(X F_i Z))] [m, rad], w = 1/sd (open_chain_ls). For
  eye-in-hand the residual is that of the inverted measurement: its position holds the camera's rotation error times
  the camera-board distance, which a position sd estimated from these residuals absorbs (consistent, not the
  efficient weighting of the camera's own errors).

hand_eye_motion (relative motions, eye-in-hand: AX = XB, the board's pose not wanted):

    A_k = F_i^-1 F_j (flange motion), B_k = C_i C_j^-1 (camera motion, C = T_camera_board), X = T_flange_camera
    r_k = w * [p(A_k X) - p(X B_k) ; log(R(X B_k)' R(A_k X))]      [m, rad]

Either needs rotations about at least two non-parallel axes (about one axis only, the translation along it is not
determined): ``check_motions`` says so before any fit.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import casadi as ca
import numpy as np

from kinecal.models import transforms as tf
from .loss import Loss
from .measurements import DataError, Rows
from .problem import LeastSquaresProblem
from .registry import register, register_example

SETUPS = ("eye_to_hand", "eye_in_hand")
FRAME_COMPONENTS = ("x", "y", "z", "rx", "ry", "rz")
MIN_POSES = 3  # two motions about non-parallel axes
MIN_AXIS_SPREAD_DEG = 2.0  # rotation axes within this angle of one line count as parallel
MIN_MOTION_DEG = 1.0  # smaller relative rotations carry no axis


@dataclass(frozen=True)
class HandEyeOptions:
    setup: str = "eye_to_hand"  # eye_to_hand | eye_in_hand
    sigma_pos_m: float | tuple = 1e-3  # sd of a measured position component [m]
    sigma_rot_rad: float | tuple = 1e-3  # sd of a measured rotation component [rad] (or one per axis)
    loss: Loss = Loss("l2")
    x0: dict | None = None  # start {name: value}; default: the closed form (register_frames / Park-Martin)


def pose_from_vector(v):
    """Trans(x, y, z) RPY(rx, ry, rz) of a 6-vector (floats or CasADi): the base/tool blocks' parameterisation."""
    return tf.mul(tf.trans(v[0], v[1], v[2]), tf.rpy(v[3], v[4], v[5]))


def vector_from_pose(T) -> np.ndarray:
    T = np.asarray(T, float)
    return np.concatenate([T[:3, 3], tf.rpy_from_matrix(T[:3, :3])])


def poses_from_y(y) -> np.ndarray:
    """N x 4 x 4 poses from rows of (p [m], R column-major)."""
    y = np.atleast_2d(np.asarray(y, float))
    T = np.zeros((len(y), 4, 4))
    T[:, 3, 3] = 1
    T[:, :3, 3] = y[:, :3]
    T[:, :3, :3] = y[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
    return T


def y_from_poses(T) -> np.ndarray:
    T = np.asarray(T, float)
    return np.column_stack([T[:, :3, 3], T[:, :3, :3].transpose(0, 2, 1).reshape(len(T), 9)])


def inverse_poses(T) -> np.ndarray:
    """Rigid inverses of a stack of poses (transforms.inv_many)."""
    return tf.inv_many(T)


def check_motions(F, what="the robot's flange poses"):
    """DataError unless there are >= MIN_POSES poses whose relative rotations turn about at least two axes more
    than MIN_AXIS_SPREAD_DEG apart (F: N x 4 x 4). Axes of the motions from the first pose and between consecutive
    poses; rotations below MIN_MOTION_DEG carry no axis."""
    F = np.asarray(F, float)
    if len(F) < MIN_POSES:
        raise DataError(f"hand-eye calibration needs at least {MIN_POSES} poses (two motions about non-parallel "
                        f"axes), got {len(F)}")
    R = F[:, :3, :3]
    rel = np.concatenate([np.matmul(R[:1].transpose(0, 2, 1), R[1:]), np.matmul(R[:-1].transpose(0, 2, 1), R[1:])])
    w = tf.rotation_logs(rel)
    ang = np.linalg.norm(w, axis=1)
    axes = w[ang > np.radians(MIN_MOTION_DEG)] / ang[ang > np.radians(MIN_MOTION_DEG), None]
    if len(axes) == 0:
        raise DataError(f"{what} do not rotate (every relative rotation below {MIN_MOTION_DEG} deg): the frames are "
                        f"not determined; rotate the tool about at least two different axes between poses")
    s = np.linalg.svd(axes, compute_uv=False)
    spread = np.degrees(np.arcsin(min(1.0, s[1] / s[0]))) if len(s) > 1 else 0.0
    if len(s) < 2 or spread < MIN_AXIS_SPREAD_DEG:
        raise DataError(f"{what} rotate about parallel axes only (spread {spread:.2g} deg < {MIN_AXIS_SPREAD_DEG} "
                        f"deg): the translation along that axis is not determined; rotate the tool about at least "
                        f"two different axes between poses")
    return float(spread)


class HandEyeAnswer(NamedTuple):
    """The fitted frames as 4x4 transforms [m] by name (T_a_b: frame b in frame a), and the setup."""
    setup: str
    frames: dict


def _frames_of(setup, base, tool) -> dict:
    if setup == "eye_to_hand":
        return {"T_base_camera": tf.inv(base), "T_flange_marker": tool}
    return {"T_flange_camera": tool, "T_base_board": tf.inv(base)}


@dataclass(frozen=True, kw_only=True)
class HandEyeProblem(LeastSquaresProblem):
    """open_chain_ls with only the frames free; ``answer`` names the two transforms of the setup."""
    setup: str = "eye_to_hand"

    def answer(self, solution) -> HandEyeAnswer:
        x = dict(zip(solution.names, np.asarray(solution.x, float)))
        base = pose_from_vector([x[f"base.{c}"] for c in FRAME_COMPONENTS])
        tool = pose_from_vector([x[f"tool.{c}"] for c in FRAME_COMPONENTS])
        return HandEyeAnswer(self.setup, _frames_of(self.setup, base, tool))


def flange_poses(chain, Q) -> np.ndarray:
    """F_i = T_base_flange of each row: the chain's nominal kinematics with its base and tool blocks at identity."""
    p = np.array(chain.params.nominal, float)
    names = list(chain.params.names)
    for n in frame_names(chain):
        p[names.index(n)] = 0.0
    return chain.fk_many(Q, p)


def frame_names(chain) -> list[str]:
    return [f"{b}.{c}" for b in ("base", "tool") for c in FRAME_COMPONENTS]


def chain_rows(rows: Rows, setup: str) -> Rows:
    """The rows the chain's frames-only fit reads: as measured (eye-to-hand) or inverted (eye-in-hand)."""
    if setup not in SETUPS:
        raise DataError(f"setup '{setup}': expected one of {', '.join(SETUPS)}")
    if rows.kind != "pose":
        raise DataError("hand-eye calibration needs whole poses (position and orientation of the marker or board: "
                        "x,y,z with roll,pitch,yaw or qw,qx,qy,qz or rvx,rvy,rvz), got position data")
    if setup == "eye_to_hand":
        return rows
    return Rows(rows.q, y_from_poses(inverse_poses(poses_from_y(rows.y))), rows.kind, rows.mask, rows.index,
                rows.info)


def frames_start(F, T) -> tuple:
    """(X, Z) of T_i = X F_i Z in closed form: Z from the motions, (F_i^-1 F_j) Z = Z (T_i^-1 T_j) (Park-Martin over
    consecutive rows), then X = mean_i T_i Z^-1 F_i^-1 (rotation projected onto SO(3))."""
    from .frames import _project_so3

    A, B, _ = motions(F, inverse_poses(T))  # B_k = T_i^-1 T_j: motions() forms C_i C_j^-1 with C = T^-1
    Z = park_martin(A, B)
    Xs = np.matmul(np.matmul(T, tf.inv(Z)), inverse_poses(F))
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = _project_so3(Xs[:, :3, :3].sum(0)), Xs[:, :3, 3].mean(0)
    return X, Z


def closed_form_start(chain, rows, F) -> dict:
    """The start of the frames fit: of register_frames (alternating means; it can stall when the tool frame turns
    the marker far from the flange's axes) and frames_start (from the motions), the one whose poses are closer to
    the measured ones (sum of |dp|^2 [m^2] + |log dR|^2 [rad^2])."""
    from .frames import register_frames

    T = poses_from_y(rows.y)
    X, Z = frames_start(F, T)
    cand = [register_frames(chain, rows), {**{f"base.{c}": v for c, v in zip(FRAME_COMPONENTS, vector_from_pose(X))},
                                           **{f"tool.{c}": v for c, v in zip(FRAME_COMPONENTS, vector_from_pose(Z))}}]

    def cost(x0):
        Xc = pose_from_vector([x0[f"base.{c}"] for c in FRAME_COMPONENTS])
        Zc = pose_from_vector([x0[f"tool.{c}"] for c in FRAME_COMPONENTS])
        P = np.matmul(np.matmul(Xc, F), Zc)
        dp = P[:, :3, 3] - T[:, :3, 3]
        rv = tf.rotation_logs(np.matmul(T[:, :3, :3].transpose(0, 2, 1), P[:, :3, :3]))
        return float(np.sum(dp ** 2) + np.sum(rv ** 2))

    return min(cand, key=cost)


@register("hand_eye")
def hand_eye(chain, rows: Rows, options: HandEyeOptions | None = None) -> HandEyeProblem:
    """Hand-eye / robot-world calibration from absolute poses: the two frames, the joints at nominal."""
    from .frames import register_frames
    from .open_chain_ls import OpenChainOptions, open_chain_ls

    opts = options or HandEyeOptions()
    if len(chain.markers) != 1:
        raise DataError("hand-eye calibration reads one marker (or board) pose per row")
    r = chain_rows(rows, opts.setup)
    F = flange_poses(chain, r.q)
    check_motions(F)
    x0 = opts.x0 if opts.x0 is not None else closed_form_start(chain, r, F)
    base = open_chain_ls(chain, r, OpenChainOptions(free=tuple(frame_names(chain)), x0=x0,
                                                    sigma_pos_m=opts.sigma_pos_m, sigma_rot_rad=opts.sigma_rot_rad,
                                                    loss=opts.loss))
    kw = {f.name: getattr(base, f.name) for f in fields(base)}
    kw.update(name="hand_eye", setup=opts.setup, info={**dict(base.info), "setup": opts.setup})
    return HandEyeProblem(**kw)


# -- relative motions: AX = XB ---------------------------------------------------------------------------------
_MOTION_RESIDUAL = []


def motion_residual_function() -> ca.Function:
    """(x, q, y, w) -> r of one motion: x the 6 parameters of X, q = A and y = B as (p [m], R column-major)."""
    if _MOTION_RESIDUAL:
        return _MOTION_RESIDUAL[0]
    x, q, y, w = ca.SX.sym("x", 6), ca.SX.sym("q", 12), ca.SX.sym("y", 12), ca.SX.sym("w", 6)

    def T(v):
        return ca.vertcat(ca.horzcat(ca.reshape(v[3:12], 3, 3), v[0:3]), ca.DM([[0, 0, 0, 1]]))

    X = pose_from_vector(x)
    r = tf.pose_error(ca.mtimes(X, T(y)), ca.mtimes(T(q), X)) * w
    f = ca.Function("hand_eye_motion_residual", [x, q, y, w], [r], ["x", "q", "y", "w"], ["r"])
    _MOTION_RESIDUAL.append(f)
    return f


def motions(F, C, pairs=None):
    """(A, B, pairs): A_k = F_i^-1 F_j, B_k = C_i C_j^-1 for the pairs (i, j) (default: consecutive rows)."""
    F, C = np.asarray(F, float), np.asarray(C, float)
    pairs = np.array([(i, i + 1) for i in range(len(F) - 1)] if pairs is None else pairs, int).reshape(-1, 2)
    i, j = pairs[:, 0], pairs[:, 1]
    A = np.matmul(inverse_poses(F[i]), F[j])
    B = np.matmul(C[i], inverse_poses(C[j]))
    return A, B, pairs


def park_martin(A, B) -> np.ndarray:
    """Closed-form X of A X = X B (Park and Martin 1994): R_X from the rotation vectors, alpha_k = R_X beta_k
    (orthogonal Procrustes), then t_X from (R_A - I) t_X = R_X t_B - t_A (linear least squares)."""
    a, b = tf.rotation_logs(A[:, :3, :3]), tf.rotation_logs(B[:, :3, :3])
    H = b.T @ a  # rotation only: alpha = R beta (no centring)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    M = (A[:, :3, :3] - np.eye(3)).reshape(-1, 3)
    rhs = (np.einsum("ij,nj->ni", R, B[:, :3, 3]) - A[:, :3, 3]).reshape(-1)
    t = np.linalg.lstsq(M, rhs, rcond=None)[0]
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, t
    return X


_MOTION_DERIVATIVES = []


def motion_derivatives_function() -> ca.Function:
    """(x, q, ci, cj, w) -> (r, dr/dx, dr/de_i, dr/de_j) of one motion B = C_i C_j^-1 (q = A, ci and cj the camera
    poses as (p [m], R column-major)), e the measurement error of a camera pose as noisy_poses applies it:
    p + e[:3] [m], R Exp(e[3:]) [rad] (at e = 0, Exp and RPY agree to first order)."""
    if not _MOTION_DERIVATIVES:
        x, w = ca.SX.sym("x", 6), ca.SX.sym("w", 6)
        q, ci, cj = ca.SX.sym("q", 12), ca.SX.sym("ci", 12), ca.SX.sym("cj", 12)
        ei, ej = ca.SX.sym("ei", 6), ca.SX.sym("ej", 6)

        def T(v, e):
            R = ca.mtimes(ca.reshape(v[3:12], 3, 3), tf.rpy(e[3], e[4], e[5])[:3, :3])
            return ca.vertcat(ca.horzcat(R, v[0:3] + e[0:3]), ca.DM([[0, 0, 0, 1]]))

        B = ca.mtimes(T(ci, ei), tf.inv(T(cj, ej)))
        r = motion_residual_function()(x, q, ca.vertcat(B[:3, 3], ca.reshape(B[:3, :3], 9, 1)), w)
        r0 = ca.substitute(r, ca.vertcat(ei, ej), ca.DM.zeros(12))
        jac = [ca.substitute(ca.jacobian(r, v), ca.vertcat(ei, ej), ca.DM.zeros(12)) for v in (x, ei, ej)]
        _MOTION_DERIVATIVES.append(ca.Function("hand_eye_motion_derivatives", [x, q, ci, cj, w], [r0, *jac],
                                               ["x", "q", "ci", "cj", "w"], ["r", "J", "Di", "Dj"]))
    return _MOTION_DERIVATIVES[0]


def motion_covariance(problem, x, row_weights=None):
    """(covariance of X's 6 parameters [m, rad], (sd position [m], sd rotation [rad]) of a camera pose) allowing for
    the rows that motions share: consecutive motions C_i C_j^-1 and C_j C_k^-1 both hold C_j's measurement error,
    so their residuals are correlated and (J'J)^-1 sigma^2 is too small.

    Linearised at x, the weighted residuals are r = D e, e the camera poses' errors (independent across rows, each
    with covariance S = diag(s_p^2 I3, s_r^2 I3): position [m], rotation [rad] as noisy_poses applies them) and
    D = dr/de (two 6 x 6 blocks per motion: Cov(r) = D S D' is block-tridiagonal for consecutive pairs). Then

        Cov(x) = H^-1 J' D S D' J H^-1,   H = J'J   (J = dr/dx, weighted)

    with s_p^2, s_r^2 the moment estimates that make the expected position and rotation residual sums of squares,
    E[r' P_c r] = tr(P_c (I - J H^-1 J') D S D' (I - J H^-1 J')), equal their values at x (P_c selects the three
    position or rotation components). `row_weights`: a robust fit's final per-motion weights omega, applied as
    sqrt(omega) (the weighted least squares they end with). Every product is over the 6 x 6 blocks: O(motions)."""
    w = np.asarray(problem.w, float)
    if row_weights is not None:
        w = w * np.sqrt(np.asarray(row_weights, float))[:, None]
    K = len(w)
    C = y_from_poses(problem.camera_poses)
    pairs = np.asarray(problem.pairs, int)
    out = motion_derivatives_function().map(K)(np.asarray(x, float), problem.q.T, C[pairs[:, 0]].T,
                                               C[pairs[:, 1]].T, w.T)
    r = np.asarray(out[0]).T  # K x 6
    J, Di, Dj = (np.asarray(o).reshape(6, K, 6).transpose(1, 0, 2) for o in out[1:])  # K x 6 (r) x 6
    Hinv = np.linalg.inv(np.einsum("kci,kcj->ij", J, J))
    n = len(C)
    U = np.zeros((n, 6, 6))  # U_l = sum over the motions k that hold row l of J_k' D_kl
    np.add.at(U, pairs[:, 0], np.einsum("kci,kce->kie", J, Di))
    np.add.at(U, pairs[:, 1], np.einsum("kci,kce->kie", J, Dj))
    basis = [np.r_[1.0, 1, 1, 0, 0, 0], np.r_[0.0, 0, 0, 1, 1, 1]]  # S = s_p^2 diag(b_p) + s_r^2 diag(b_r)
    sel = basis  # the residual's position / rotation components
    JSJ = [np.einsum("kci,c,kcj->ij", J, P, J) for P in sel]
    moments, JDSDJ = np.zeros((2, 2)), []
    for b, Sb in enumerate(basis):
        G = np.einsum("lie,e,lje->ij", U, Sb, U)  # J' D S_b D' J
        JDSDJ.append(G)
        T = np.einsum("kce,e,kde->kcd", Di, Sb, Di) + np.einsum("kce,e,kde->kcd", Dj, Sb, Dj)  # diag blocks of D S D'
        V = np.einsum("kie,e,kce->kic", U[pairs[:, 0]], Sb, Di) + np.einsum("kie,e,kce->kic", U[pairs[:, 1]], Sb, Dj)
        for c, P in enumerate(sel):  # (J' D S_b D')_(:, k) = V_k
            moments[c, b] = (np.einsum("c,kcc->", P, T) - 2 * np.einsum("kci,ij,kjc,c->", J, Hinv, V, P)
                             + np.trace(JSJ[c] @ Hinv @ G @ Hinv))
    rss = np.array([np.sum(r[:, :3] ** 2), np.sum(r[:, 3:] ** 2)])
    s2 = np.linalg.solve(moments, rss)
    if not np.all(s2 > 0):  # the two levels not separable from these data: one scale, the weights' own ratio
        ratio = np.mean(1 / w[:, 3:] ** 2) / np.mean(1 / w[:, :3] ** 2)
        s2 = np.array([1.0, ratio]) * rss.sum() / (moments @ np.array([1.0, ratio])).sum()
    cov = Hinv @ (s2[0] * JDSDJ[0] + s2[1] * JDSDJ[1]) @ Hinv
    return cov, (float(np.sqrt(s2[0])), float(np.sqrt(s2[1])))


class MotionAnswer(NamedTuple):
    setup: str
    frames: dict


@dataclass(frozen=True, kw_only=True)
class HandEyeMotionProblem(LeastSquaresProblem):
    pairs: np.ndarray | None = None  # (i, j) row pairs of each motion
    camera_poses: np.ndarray | None = None  # the measured camera poses C (N x 4 x 4) the motions were formed from

    def answer(self, solution) -> MotionAnswer:
        return MotionAnswer("eye_in_hand", {"T_flange_camera": pose_from_vector(np.asarray(solution.x, float))})


@register("hand_eye_motion")
def hand_eye_motion(F, C, options: HandEyeOptions | None = None, pairs=None) -> HandEyeMotionProblem:
    """Eye-in-hand calibration from relative motions, A X = X B (the board's pose not estimated)."""
    opts = options or HandEyeOptions(setup="eye_in_hand")
    if opts.setup != "eye_in_hand":
        raise DataError("the relative-motion form A X = X B is the eye-in-hand setup (camera on the flange); "
                        "eye-to-hand data are calibrated from absolute poses")
    F, C = np.asarray(F, float), np.asarray(C, float)
    if F.shape != C.shape or F.ndim != 3 or F.shape[1:] != (4, 4):
        raise DataError(f"flange poses {F.shape} and camera poses {C.shape} must both be N x 4 x 4")
    check_motions(F)
    A, B, pairs = motions(F, C, pairs)
    x0 = vector_from_pose(park_martin(A, B))
    if opts.x0 is not None:
        x0 = np.array([opts.x0.get(f"X.{c}", v) for c, v in zip(FRAME_COMPONENTS, x0)])
    w = np.concatenate([1 / np.broadcast_to(np.asarray(opts.sigma_pos_m, float), 3),
                        1 / np.broadcast_to(np.asarray(opts.sigma_rot_rad, float), 3)])
    return HandEyeMotionProblem(
        name="hand_eye_motion", x_names=tuple(f"X.{c}" for c in FRAME_COMPONENTS),
        units=("m", "m", "m", "rad", "rad", "rad"), x0=x0, free=np.ones(6, bool),
        residual=motion_residual_function(), fingerprint="hand_eye_motion:v1",
        q=y_from_poses(A), y=y_from_poses(B), w=np.tile(w, (len(A), 1)), residual_names=FRAME_COMPONENTS,
        loss=opts.loss, pairs=pairs, camera_poses=C, info={"kind": "pose", "setup": "eye_in_hand", "form": "motion"})


def _example_setup(setup, n=15, seed=0, noise_m=2e-4, noise_rad=np.radians(0.02)):
    """A UR5 with a camera: (chain, rows, flange poses, camera poses, truth {name: 4x4})."""
    from kinecal.models import load_robot
    from . import simulate
    from .measurements import rows_from_arrays

    chain = load_robot("ur5", model="placement")
    rng = np.random.default_rng(seed)
    Q = simulate.random_configurations(chain, n, rng)
    F = flange_poses(chain, Q)
    X = pose_from_vector([1.2, -0.3, 0.8, 0.3, -2.0, 0.5])  # camera <- base / board <- base
    Z = pose_from_vector([0.01, 0.03, 0.12, 0.2, -0.1, 1.0])  # flange <- marker / flange <- camera
    T = np.matmul(np.matmul(X, F), Z)
    C = T if setup == "eye_to_hand" else inverse_poses(T)
    dp = rng.normal(0, noise_m, (n, 3))
    dr = rng.normal(0, noise_rad, (n, 3))
    Cn = noisy_poses(C, dp, dr)
    rows = rows_from_arrays(Q, Cn, "pose")
    return chain, rows, F, Cn, _frames_of(setup, X, Z)


def noisy_poses(C, dp, dr):
    """Measured poses as the residual models them: position p + dp [m], rotation R Exp(dr) (dr [rad] in the
    measured frame, so that log(R_m' R) = -dr)."""
    out = np.array(C, float)
    out[:, :3, 3] += dp
    out[:, :3, :3] = np.array([R @ _exp(r)[:3, :3] for R, r in zip(out[:, :3, :3], dr)])
    return out


def _exp(r):
    """The rotation by the rotation vector r (Rodrigues) as a 4x4 transform."""
    r = np.asarray(r, float)
    th = np.linalg.norm(r)
    T = np.eye(4)
    if th > 0:
        k = np.asarray(tf.skew(r / th), float)
        T[:3, :3] = np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k
    return T


@register_example("hand_eye")
def _example():
    """UR5 with a fixed camera and a marker on the tool, 15 simulated poses (0.2 mm / 0.02 deg noise)."""
    chain, rows, _, _, _ = _example_setup("eye_to_hand")
    return hand_eye(chain, rows, HandEyeOptions(sigma_pos_m=2e-4, sigma_rot_rad=np.radians(0.02)))


@register_example("hand_eye_motion")
def _example_motion():
    """UR5 with a camera on the flange and a fixed board, 15 simulated poses, 14 consecutive motions."""
    _, _, F, C, _ = _example_setup("eye_in_hand")
    return hand_eye_motion(F, C, HandEyeOptions(setup="eye_in_hand", sigma_pos_m=3e-4,
                                                sigma_rot_rad=np.radians(0.03)))
