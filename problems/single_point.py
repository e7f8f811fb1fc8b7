"""single_point_fixture: completing a calibration made with a single point sensor (002 section 2.5).

A single point sensor (fixed pointer, touch probe, proximity trip point) calibrates the arm up to the *sensor* frame
s: after calibration wT_s(q) is known, but the tool frame is not. An orientation fixture o with physical points
S_0..S_{M-1} (measured in the fixture frame) is held by the tool; each touch i brings fixture point k(i) to a fixed
pointer at the unknown world position X:

    X = wT_s,i  sT_o  S_k(i)                                      (002 eq 79-80; lengths in one unit, e.g. inches)

Unknowns: X (3) and sT_o (the fixture frame in the sensor frame, a rigid transform). Parameterisation (a proper
SE(3) chart around an initial guess R0):  sT_o = [Exp(w) R0 | t],  x = (X, t, w)  [length, length, rad].

Formulations (statements here; how they are solved lives in kinecal.solvers)
  * ``single_point_fixture``: least squares over any number N >= 4 of touches (each point may be touched several
    times from different approach orientations):  min_x 0.5 sum_i |(wT_s,i sT_o S_k(i) - X) / sigma|^2.
    A ``FixtureProblem`` (an NlpProblem with ``f(x, p)``, solved by Ipopt with the exact Hessian by default);
    ``problem.as_least_squares()`` states the same sum with its per-touch residual (a ``FixtureLeastSquaresProblem``
    for the least-squares methods). ``problem.answer(solution)`` gives a ``FixtureEstimate`` (X, sT_o, rms);
  * ``linear_estimate``: the closed form used as the initial guess. With sT_F = [M | t'] in the fixture's canonical
    frame F (origin S_a, x towards S_b, xy plane through S_c), each touch is linear in (X, t', columns of M):
    R_i (M S'_k + t') - X = -p_i; for a planar fixture only M's first two columns appear (12 unknowns: four
    touches determine them exactly), then M is projected onto SO(3). Four touches of a non-planar fixture have no
    closed form (15 unknowns): the problem is then stated without a start (x0 nan, ``info['initial_guess']``
    says so) and the caller gives one, e.g. from the report's four-touch root solve:
    ``est = problem.answer(solve(problem, FourTouchRoot())); problem = problem.with_initial_guess(est.X, est.sT_o)``;
  * the report's exactly determined four-touch "zero crossing" solve is a method on the same problem:
    ``solve(problem, kinecal.solvers.FourTouchRoot())`` (solvers/root_solve.py);
  * ``single_point_fixture_combined``: the point-sensor open-chain calibration of an arm (position data of the
    sensor point) and the fixture unknowns in one NLP (see ``combined_fixture``); its answer a ``CombinedEstimate``.

Bad input raises ``FixtureError`` (a ``DataError``) naming the touch or the fixture point.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from kinecal.models import transforms as tf
from kinecal.models.common import BoundedCache, frozen_array
from .measurements import DataError
from .problem import LeastSquaresProblem, NlpProblem
from .registry import register, register_example


class FixtureError(DataError):
    """Orientation-fixture data that cannot determine X and sT_o (bad points, too few touches, non-rigid poses)."""


X_NAMES = ("X.x", "X.y", "X.z", "sTo.x", "sTo.y", "sTo.z", "sTo.wx", "sTo.wy", "sTo.wz")
RIGID_TOL = 1e-5  # |R'R - I| and |det R - 1| allowed in a measured wT_s (the report prints 7 digits)


# ---------------------------------------------------------------------------------------------- geometry helpers
def screw_rotation(x: float, y: float, angle_rad: float) -> np.ndarray:
    """3x3 rotation by `angle_rad` about the unit axis (x, y, sqrt(1 - x^2 - y^2)) (002's screw-axis convention)."""
    z2 = 1.0 - x * x - y * y
    if z2 < 0:
        raise FixtureError(f"screw axis (x, y) = ({x}, {y}) has x^2 + y^2 > 1: no unit axis")
    return tf.axis_angle([x, y, np.sqrt(z2)], angle_rad)[:3, :3]


def exp_so3(w):
    """Exp of the rotation vector w [rad] (3x3), smooth at w = 0 (series there), numeric or CasADi."""
    if tf.is_symbolic(w):
        th2 = ca.dot(w, w)
        th = ca.sqrt(ca.fmax(th2, 1e-24))  # clamped: the exact branch stays finite (if_else evaluates both)
        a = ca.if_else(th2 < 1e-10, 1 - th2 / 6 + th2 * th2 / 120, ca.sin(th) / th)
        b = ca.if_else(th2 < 1e-10, 0.5 - th2 / 24 + th2 * th2 / 720, (1 - ca.cos(th)) / (th * th))
        W = ca.vertcat(ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0))
        return ca.SX.eye(3) + a * W + b * ca.mtimes(W, W) if isinstance(w, ca.SX) else \
            ca.MX.eye(3) + a * W + b * ca.mtimes(W, W)
    w = np.asarray(w, float)
    th = np.linalg.norm(w)
    if th < 1e-15:
        return np.eye(3)
    return tf.axis_angle(w / th, th)[:3, :3]


def project_so3(M) -> np.ndarray:
    """Nearest rotation to the 3x3 matrix M (Frobenius norm)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def homogeneous(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def rigid_inverse(T) -> np.ndarray:
    return tf.inv(np.asarray(T, float))


def matrix_error(A, B) -> float:
    """The report's matrix error: the entrywise sum of absolute values of A - B (mixes lengths and unitless
    rotation entries)."""
    return float(np.abs(np.asarray(A, float) - np.asarray(B, float)).sum())


# ---------------------------------------------------------------------------------------------- validation
def check_fixture_points(S, tol: float = 1e-9) -> np.ndarray:
    """The fixture points as an M x 3 array; raises FixtureError when fewer than 3, not finite, two coincide or all
    lie on one line (then the rotation about that line, i.e. the fixture frame, is undefined)."""
    S = np.asarray(S, float)
    if S.ndim != 2 or S.shape[1] != 3:
        raise FixtureError(f"fixture points must be an M x 3 array (x, y, z in the fixture frame), got shape "
                           f"{S.shape}")
    bad = np.flatnonzero(~np.isfinite(S).all(axis=1))
    if bad.size:
        raise FixtureError(f"fixture point S{bad[0]} is not finite: {S[bad[0]]}")
    if len(S) < 3:
        raise FixtureError(f"{len(S)} fixture point(s): at least 3 non-collinear points are needed to define the "
                           f"fixture frame")
    scale = max(np.ptp(S, axis=0).max(), 1e-300)
    for i in range(len(S)):
        for j in range(i + 1, len(S)):
            if np.linalg.norm(S[i] - S[j]) <= tol * scale or np.linalg.norm(S[i] - S[j]) == 0:
                raise FixtureError(f"fixture points S{i} and S{j} coincide ({S[i]}): each point must be distinct")
    _noncollinear_triple(S, range(len(S)), tol, what="fixture points")
    return S


def _noncollinear_triple(S, idx, tol=1e-9, what="fixture points"):
    """Indices (a, b, c) of the first non-collinear triple among points idx (in order); FixtureError if none."""
    idx = list(idx)
    scale = max(max(np.linalg.norm(S[i] - S[j]) for i in idx for j in idx), 1e-300)
    a = idx[0]
    for b in idx[1:]:
        if np.linalg.norm(S[b] - S[a]) <= tol * scale:
            continue
        u = (S[b] - S[a]) / np.linalg.norm(S[b] - S[a])
        for c in idx:
            if c in (a, b):
                continue
            if np.linalg.norm(np.cross(u, S[c] - S[a])) > 1e-6 * scale:
                return a, b, c
    names = ", ".join(f"S{i}" for i in idx)
    raise FixtureError(f"{what} {names} are collinear: the fixture frame is undefined (any rotation about their "
                       f"line fits); use at least three points that span a plane")


def check_rigid(T, name: str, tol: float = RIGID_TOL) -> np.ndarray:
    """T as a 4x4 array; FixtureError naming `name` when it is not a rigid transform."""
    T = np.asarray(T, float)
    if T.shape != (4, 4):
        raise FixtureError(f"{name}: expected a 4x4 transform, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise FixtureError(f"{name} has NaN or infinite entries")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise FixtureError(f"{name} is not a rigid transform: last row {T[3]} is not (0, 0, 0, 1)")
    R = T[:3, :3]
    orth = np.abs(R.T @ R - np.eye(3)).max()
    det = np.linalg.det(R)
    if orth > tol or abs(det - 1) > tol:
        raise FixtureError(f"{name} is not a rigid transform: |R'R - I| = {orth:.3g}, det R = {det:.6g} "
                           f"(tolerance {tol:g}); a scaled, sheared or reflected pose cannot come from a calibrated "
                           f"arm")
    return T


@dataclass(frozen=True)
class FixtureData:
    """Touch data: ``wT_s`` (N x 4 x 4) the calibrated sensor pose at each touch, ``point_index`` (N) which fixture
    point touched the pointer, ``points`` (M x 3) the fixture points in the fixture frame (same length unit)."""

    wT_s: np.ndarray
    point_index: np.ndarray
    points: np.ndarray

    def __post_init__(self):
        validate_touches(self.wT_s, self.point_index, self.points)


def validate_touches(wT_s, point_index, points, min_touches: int = 4):
    """Raise FixtureError for unusable touch data (each message names the touch or the point)."""
    S = check_fixture_points(points)
    T = np.asarray(wT_s, float)
    k = np.asarray(point_index)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise FixtureError(f"wT_s must be an N x 4 x 4 array of sensor poses, got shape {T.shape}")
    if k.shape != (len(T),):
        raise FixtureError(f"point_index must give one fixture point per touch ({len(T)} touches), got shape "
                           f"{k.shape}")
    if len(T) < min_touches:
        raise FixtureError(f"{len(T)} touch(es): at least {min_touches} are needed (X and sT_o have 9 unknowns, "
                           f"3 equations per touch)")
    for i in range(len(T)):
        if not float(k[i]).is_integer() or not 0 <= int(k[i]) < len(S):
            raise FixtureError(f"touch {i}: point index {k[i]} is not one of the fixture points S0..S{len(S) - 1}")
        check_rigid(T[i], f"touch {i} (wT_s touching S{int(k[i])})")
    touched = sorted(set(int(v) for v in k))
    if len(touched) < 3:
        raise FixtureError(f"only fixture point(s) {', '.join(f'S{v}' for v in touched)} were touched: touch at "
                           f"least three non-collinear points")
    _noncollinear_triple(S, touched, what="the touched fixture points")
    return T, k.astype(int), S


# ---------------------------------------------------------------------------------------------- canonical frame
def canonical_frame(S, idx=None):
    """(F, (a, b, c)): the frame with origin S_a, x towards S_b, xy plane through S_c, expressed in the fixture
    frame (S_i = F S'_i). For the report's fixture (S0 = 0, S1 on x, S2 in the xy plane) F = I."""
    S = np.asarray(S, float)
    a, b, c = _noncollinear_triple(S, range(len(S)) if idx is None else idx)
    x = (S[b] - S[a]) / np.linalg.norm(S[b] - S[a])
    z = np.cross(x, S[c] - S[a])
    z /= np.linalg.norm(z)
    return homogeneous(np.column_stack([x, np.cross(z, x), z]), S[a]), (a, b, c)


# ---------------------------------------------------------------------------------------------- closed forms
def linear_estimate(data: FixtureData):
    """Closed-form (X, sT_o) from the linear equations R_i (M S'_k + t') - X = -p_i (module docstring); M projected
    onto SO(3). Exact for noise-free data. Raises FixtureError when the touches do not determine the unknowns (e.g.
    every touch with the same approach orientation: then X and the fixture translation trade off)."""
    T, k, S = data.wT_s, np.asarray(data.point_index, int), np.asarray(data.points, float)
    F, _ = canonical_frame(S, sorted(set(k.tolist())))
    Sp = (rigid_inverse(F) @ np.column_stack([S, np.ones(len(S))]).T).T[:, :3]
    scale = np.abs(Sp).max()
    planar = np.abs(Sp[:, 2]).max() <= 1e-9 * scale
    ncol = 12 if planar else 15
    A = np.zeros((3 * len(T), ncol))
    b = np.zeros(3 * len(T))
    for i, (Ti, ki) in enumerate(zip(T, k)):
        Ri, s = Ti[:3, :3], Sp[ki]
        blk = [-np.eye(3), Ri, s[0] * Ri, s[1] * Ri] + ([] if planar else [s[2] * Ri])
        A[3 * i:3 * i + 3] = np.hstack(blk)
        b[3 * i:3 * i + 3] = -Ti[:3, 3]
    if A.shape[0] < ncol:
        return None  # e.g. four touches of a non-planar fixture: fewer equations than unknowns
    sv = np.linalg.svd(A / np.maximum(np.linalg.norm(A, axis=0), 1e-300), compute_uv=False)
    if sv[-1] < 1e-9 * sv[0]:
        raise FixtureError(f"the {len(T)} touches do not determine X and sT_o (linear system rank deficient, "
                           f"singular value ratio {sv[-1] / sv[0]:.2g}): touch the points from different approach "
                           f"orientations")
    z = np.linalg.lstsq(A, b, rcond=None)[0]
    X, tp, m1, m2 = z[0:3], z[3:6], z[6:9], z[9:12]
    m3 = np.cross(m1, m2) if planar else z[12:15]
    if planar:
        m3 = m3 / max(np.linalg.norm(m3), 1e-300)
    sTF = homogeneous(project_so3(np.column_stack([m1, m2, m3])), tp)
    return X, sTF @ rigid_inverse(F)


# ---------------------------------------------------------------------------------------------- least squares
@dataclass(frozen=True)
class FixtureOptions:
    sigma: float = 1.0  # sd of one component of the touch residual [length unit]: weights 1/sigma
    length_unit: str = "m"  # the unit of X, translations and S (the report: "in")
    X0: tuple | None = None  # initial guess of X (default: the linear closed form)
    sT_o0: np.ndarray | None = None  # initial guess of sT_o (4x4; its rotation is the chart centre R0)


_TOUCH_FUNCTIONS = BoundedCache(16)  # the per-touch residual, and the objective per number of touches


def touch_residual() -> ca.Function:
    """Per-touch residual (x, q, y, w) -> r = w * (wT_s sT_o(x) S - X): q = [R0 (9, column-major), wT_s rotation
    (9, column-major), wT_s translation (3)], y = the touched fixture point S (3), w = weights (3)."""
    return _TOUCH_FUNCTIONS.get_or_build("residual", _build_touch_residual)


def _build_touch_residual() -> ca.Function:
    x = ca.SX.sym("x", 9)
    q = ca.SX.sym("q", 21)
    y = ca.SX.sym("y", 3)
    w = ca.SX.sym("w", 3)
    R0 = ca.reshape(q[0:9], 3, 3)
    Rs = ca.reshape(q[9:18], 3, 3)
    R = ca.mtimes(exp_so3(x[6:9]), R0)
    r = (ca.mtimes(Rs, ca.mtimes(R, y) + x[3:6]) + q[18:21] - x[0:3]) * w
    return ca.Function("touch_residual", [x, q, y, w], [r], ["x", "q", "y", "w"], ["r"])


def touch_objective(n: int) -> ca.Function:
    """f(x, p) = 0.5 sum_i |r_i|^2 over n touches; p = the n rows [q (21), y (3), w (3)] stacked column-major
    (27 x n). The per-touch residual is mapped, so the graph does not grow with n."""
    def build():
        r = touch_residual()
        x = ca.MX.sym("x", 9)
        p = ca.MX.sym("p", 27 * n)
        P = ca.reshape(p, 27, n)
        R = r.map(n)(x, P[0:21, :], P[21:24, :], P[24:27, :])
        return ca.Function(f"touch_objective_{n}", [x, p], [0.5 * ca.sumsqr(R)], ["x", "p"], ["f"])

    return _TOUCH_FUNCTIONS.get_or_build(("objective", int(n)), build)


def touch_rows(data, R0, sigma: float) -> dict:
    """The rows of the per-touch residual: q (N x 21), y (N x 3), w (N x 3) (see ``touch_residual``), from the
    touches of `data` (a FixtureData, or a fixture problem)."""
    T, k, S = data.wT_s, np.asarray(data.point_index, int), np.asarray(data.points, float)
    N = len(T)
    q = np.hstack([np.tile(np.asarray(R0, float).T.reshape(1, 9), (N, 1)),
                   T[:, :3, :3].transpose(0, 2, 1).reshape(N, 9), T[:, :3, 3]])
    return {"q": q, "y": S[k], "w": np.full((N, 3), 1.0 / sigma)}


def _objective_data(rows: dict) -> np.ndarray:
    """p of ``touch_objective``: the rows [q, y, w] as the columns of a 27 x N matrix, flattened column-major."""
    return np.column_stack([rows["q"], rows["y"], rows["w"]]).T.ravel(order="F")


@dataclass(frozen=True)
class FixtureEstimate:
    """The answer of a fixture problem: X, sT_o (4x4; from the four-touch root solve as the report forms it, not
    exactly orthonormal), the unweighted touch residual rms [length unit] and the Solution it came from."""

    X: np.ndarray
    sT_o: np.ndarray
    residual_rms: float
    solution: object


@dataclass(frozen=True, kw_only=True)
class _FixtureStatement:
    """What both forms of the fixture problem share: the chart centre R0 and the touches (read-only copies)."""

    R0: np.ndarray  # 3x3 rotation: sT_o = [Exp(w) R0 | t]
    wT_s: np.ndarray  # N x 4 x 4 calibrated sensor poses
    point_index: np.ndarray  # N: the fixture point of each touch
    points: np.ndarray  # M x 3 fixture points [length unit]
    sigma: float = 1.0  # sd of a touch residual component [length unit]

    def _freeze_touches(self):
        object.__setattr__(self, "R0", frozen_array(self.R0))
        object.__setattr__(self, "wT_s", frozen_array(self.wT_s))
        object.__setattr__(self, "point_index", frozen_array(self.point_index, int))
        object.__setattr__(self, "points", frozen_array(self.points))

    @property
    def touches(self) -> FixtureData:
        return FixtureData(self.wT_s, self.point_index, self.points)

    @property
    def length_unit(self) -> str:
        return self.units[0]

    def fixture_pose(self, x):
        """(X, sT_o) of a parameter vector x = (X, t, w): sT_o = [Exp(w) R0 | t]."""
        x = np.asarray(x, float)
        return x[0:3].copy(), homogeneous(exp_so3(x[6:9]) @ self.R0, x[3:6])

    def chart(self, X, sT_o) -> np.ndarray:
        """x = (X, t, w) of (X, sT_o), the rotation projected on SO(3) first: w = Log(R R0')."""
        R = project_so3(np.asarray(sT_o, float)[:3, :3])
        return np.concatenate([np.asarray(X, float), np.asarray(sT_o, float)[:3, 3], tf.rotation_log(R @ self.R0.T)])

    def touch_errors(self, X, sT_o) -> np.ndarray:
        """wT_s,i sT_o S_k(i) - X per touch (N x 3) [length unit], unweighted."""
        S = np.column_stack([self.points[self.point_index], np.ones(len(self.point_index))])
        P = np.einsum("nij,jk,nk->ni", self.wT_s, np.asarray(sT_o, float), S)[:, :3]
        return P - np.asarray(X, float)

    def answer(self, solution) -> FixtureEstimate:
        """X, sT_o and the touch residual rms (sqrt of the mean square over the 3N components) of a Solution. A
        method that forms sT_o itself (the four-touch root solve) returns it in ``solution.extra['sT_o']``."""
        X, sT_o = self.fixture_pose(solution.x)
        if "sT_o" in solution.extra:
            sT_o = np.array(solution.extra["sT_o"], float)
        rms = float(np.sqrt(np.mean(self.touch_errors(X, sT_o) ** 2)))
        return FixtureEstimate(X=X, sT_o=sT_o, residual_rms=rms, solution=solution)

    def with_initial_guess(self, X, sT_o):
        """The same statement started at (X, sT_o): the chart is re-centred on sT_o's rotation (projected on
        SO(3)), x0 = (X, t, 0). E.g. from the four-touch root solve when no closed form exists."""
        sT_o = np.asarray(sT_o, float)
        if sT_o.shape != (4, 4) or not np.isfinite(sT_o).all() or not np.isfinite(X).all():
            raise FixtureError(f"{self.name}: the initial guess must be a finite X (3) and a finite 4x4 sT_o, got "
                               f"X = {np.asarray(X)} and sT_o of shape {sT_o.shape}")
        R0 = project_so3(sT_o[:3, :3])
        x0 = np.concatenate([np.asarray(X, float), sT_o[:3, 3], np.zeros(3)])
        return self._recentred(R0, x0, touch_rows(self, R0, self.sigma), {**self.info, "initial_guess": "given"})


@dataclass(frozen=True, kw_only=True)
class FixtureProblem(_FixtureStatement, NlpProblem):
    """min_x f(x, p) = 0.5 sum_i |(wT_s,i [Exp(w) R0 | t] S_k(i) - X) / sigma|^2, x = (X, t, w) [length, length,
    rad]; p = the per-touch rows (``touch_objective``). ``answer(solution)``: a FixtureEstimate."""

    def __post_init__(self):
        super().__post_init__()
        self._freeze_touches()

    def as_least_squares(self) -> "FixtureLeastSquaresProblem":
        """The same sum of squares stated with its per-touch residual (for the least-squares methods)."""
        rows = touch_rows(self, self.R0, self.sigma)
        return FixtureLeastSquaresProblem(
            name=self.name, x_names=self.x_names, units=self.units, x0=self.x0, free=self.free, lbx=self.lbx,
            ubx=self.ubx, info=self.info, residual=touch_residual(), fingerprint="single_point_fixture:touch_residual",
            q=rows["q"], y=rows["y"], w=rows["w"], residual_names=("x", "y", "z"), R0=self.R0, wT_s=self.wT_s,
            point_index=self.point_index, points=self.points, sigma=self.sigma)

    def _recentred(self, R0, x0, rows, info):
        return replace(self, R0=R0, x0=x0, p=_objective_data(rows), info=info)


@dataclass(frozen=True, kw_only=True)
class FixtureLeastSquaresProblem(_FixtureStatement, LeastSquaresProblem):
    """The fixture problem as rows of the per-touch residual r = (wT_s [Exp(w) R0 | t] S - X) / sigma
    (``touch_residual``); the same x, chart and answer as FixtureProblem."""

    def __post_init__(self):
        super().__post_init__()
        self._freeze_touches()

    def _recentred(self, R0, x0, rows, info):
        return replace(self, R0=R0, x0=x0, q=rows["q"], info=info)


@register("single_point_fixture")
def single_point_fixture(chain, data: FixtureData, options: FixtureOptions | None = None) -> FixtureProblem:
    """Single-point sensor + orientation fixture: X and sT_o from N >= 4 touches by least squares (002 2.5)."""
    if chain is not None:
        raise FixtureError("single_point_fixture takes the calibrated sensor poses wT_s as data (chain=None); for "
                           "the arm and the fixture in one NLP use single_point_fixture_combined")
    if not isinstance(data, FixtureData):
        data = FixtureData(*data)
    opts = options or FixtureOptions()
    if opts.sigma <= 0 or not np.isfinite(opts.sigma):
        raise FixtureError(f"sigma must be a positive length, got {opts.sigma}")
    no_guess = np.full(3, np.nan)
    guess = "linear closed form"
    if opts.sT_o0 is not None:
        sT0 = check_rigid(opts.sT_o0, "initial guess sT_o0")
        guess = "given"
        if opts.X0 is not None:
            X0 = np.asarray(opts.X0, float)
        else:
            lin = linear_estimate(data)
            X0 = lin[0] if lin is not None else no_guess
    else:
        lin = linear_estimate(data)
        if lin is None:  # no closed form (4 touches of a non-planar fixture): the caller supplies the start
            lin = (no_guess, homogeneous(np.eye(3), no_guess))
            guess = ("none: four touches of a non-planar fixture have no linear closed form; start from "
                     "problem.with_initial_guess(X, sT_o), e.g. from the four-touch root solve")
        X0 = np.asarray(opts.X0, float) if opts.X0 is not None else lin[0]
        sT0 = lin[1]
    R0 = sT0[:3, :3]
    rows = touch_rows(data, R0, opts.sigma)
    N = len(data.wT_s)
    u = opts.length_unit
    return FixtureProblem(
        name="single_point_fixture", x_names=X_NAMES, units=(u, u, u, u, u, u, "rad", "rad", "rad"),
        x0=np.concatenate([X0, sT0[:3, 3], np.zeros(3)]), free=np.ones(9, bool),
        f=touch_objective(N), p=_objective_data(rows), fingerprint=f"single_point_fixture:touch_objective:{N}",
        R0=R0, wT_s=data.wT_s, point_index=data.point_index, points=data.points, sigma=opts.sigma,
        info={"n_touches": N, "n_rows": N, "length_unit": u, "initial_guess": guess,
              "chart": "sT_o = [Exp(w) R0 | t], x = (X, t, w)"})


def _example_touches(rng, S, X, sT_o, k, spread_rad, noise):
    """wT_s = [R | p] with R a random approach orientation (rotation vector of norm <= spread) and p such that
    X = wT_s sT_o S_k, plus N(0, noise) on p."""
    T = []
    for kk in k:
        w = rng.normal(size=3)
        R = exp_so3(w / np.linalg.norm(w) * rng.uniform(0.2, 1.0) * spread_rad)
        T.append(homogeneous(R, X - R @ (sT_o[:3, :3] @ S[kk] + sT_o[:3, 3]) + rng.normal(size=3) * noise))
    return np.stack(T)


@register_example("single_point_fixture")
def _fixture_example() -> FixtureProblem:
    """Eight touches (four fixture points 0.1 m apart, each twice, approach orientations within 40 deg), touch
    noise 0.1 mm [m]."""
    rng = np.random.default_rng(0)
    S = 0.1 * np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    sT_o = homogeneous(exp_so3([0.3, -0.2, 0.5]), [0.02, -0.01, 0.08])
    k = np.arange(8) % 4
    T = _example_touches(rng, S, np.array([0.6, 0.1, 0.3]), sT_o, k, np.radians(40), 1e-4)
    return single_point_fixture(None, FixtureData(T, k, S), FixtureOptions(sigma=1e-4))


# ---------------------------------------------------------------------------------------------- combined problem
@dataclass(frozen=True)
class CombinedData:
    """Arm calibration rows (position of the sensor point, ``Rows`` of kind 'position') and the fixture touches:
    ``touch_q`` (N x n joints when fixture point ``point_index[i]`` touched the pointer), ``points`` (M x 3)."""

    rows: object
    touch_q: np.ndarray
    point_index: np.ndarray
    points: np.ndarray


@dataclass(frozen=True)
class CombinedOptions:
    free: tuple | None = None  # chain parameters to estimate (an identifiable set; default: all not absent)
    sigma_pos: float = 1e-4  # sd of a measured sensor-point coordinate [m]
    sigma_touch: float = 1e-4  # sd of a touch residual component [m]
    x0: dict | None = None  # initial chain parameters by name
    X0: tuple | None = None
    sT_o0: np.ndarray | None = None  # 4x4 initial guess (chart centre)


@dataclass(frozen=True)
class CombinedEstimate:
    """The answer of the combined problem: the chain parameter vector (every parameter, in chain.params order), X
    [m], sT_o (4x4) and the Solution it came from."""

    params: np.ndarray
    X: np.ndarray
    sT_o: np.ndarray
    solution: object


@dataclass(frozen=True, kw_only=True)
class CombinedFixtureProblem(NlpProblem):
    """x = (chain parameters (n_chain), X, t, w) with sT_o = [Exp(w) R0 | t] (see ``combined_fixture``)."""

    R0: np.ndarray  # 3x3 chart centre of sT_o's rotation
    n_chain: int  # number of chain parameters at the front of x

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "R0", frozen_array(self.R0))

    def answer(self, solution) -> CombinedEstimate:
        x = np.asarray(solution.x, float)
        n = self.n_chain
        return CombinedEstimate(params=x[:n].copy(), X=x[n:n + 3].copy(),
                                sT_o=homogeneous(exp_so3(x[n + 6:n + 9]) @ self.R0, x[n + 3:n + 6]),
                                solution=solution)


@register("single_point_fixture_combined")
def combined_fixture(chain, data: CombinedData, options: CombinedOptions | None = None) -> CombinedFixtureProblem:
    """Point-sensor arm calibration (position data) and orientation-fixture unknowns X, sT_o in one NLP.

    x = (chain parameters, X, t, w);  f = 0.5 sum_j |(P_s(q_j) - y_j) / sigma_pos|^2
                                       + 0.5 sum_i |(wT_s(q_i) sT_o S_k(i) - X) / sigma_touch|^2  [m]
    wT_s(q) is the chain's marker-1 frame (the sensor frame): its rotation block tool.r* is not observable from the
    sensor point and is confounded with sT_o's rotation, so it stays fixed at its nominal.
    """
    from .open_chain_ls import structurally_absent

    opts = options or CombinedOptions()
    rows = data.rows
    if rows.kind != "position" or rows.y.shape[1] != 3:
        raise FixtureError("the combined problem takes position data of one sensor point (Rows of kind "
                           "'position', one marker)")
    S = check_fixture_points(data.points)
    Qt = np.atleast_2d(np.asarray(data.touch_q, float))
    k = np.asarray(data.point_index)
    if Qt.shape[1] != chain.n_joints:
        raise FixtureError(f"touch_q has {Qt.shape[1]} columns; the chain has {chain.n_joints} joints")
    if len(Qt) < 4:
        raise FixtureError(f"{len(Qt)} touch(es): at least 4 are needed")
    if k.shape != (len(Qt),):
        raise FixtureError(f"point_index must give one fixture point per touch ({len(Qt)} touches)")
    for i, v in enumerate(k):
        if not float(v).is_integer() or not 0 <= int(v) < len(S):
            raise FixtureError(f"touch {i}: point index {v} is not one of the fixture points S0..S{len(S) - 1}")
    _noncollinear_triple(S, sorted(set(int(v) for v in k)), what="the touched fixture points")
    k = k.astype(int)
    pv = chain.params
    absent = set(structurally_absent(chain, "position"))
    if opts.free is None:
        free_chain = np.array([n not in absent for n in pv.names])
    else:
        unknown = [n for n in opts.free if n not in pv.names]
        if unknown:
            raise FixtureError(f"unknown chain parameter(s) {', '.join(unknown)}")
        free_chain = np.array([n in opts.free for n in pv.names])
    x0_chain = pv.vector(opts.x0)
    # fixture initial guess from the nominal arm, unless given
    if opts.sT_o0 is None:
        Tn = chain.fk_many(Qt, x0_chain)
        Tn[:, :3, :3] = np.stack([project_so3(R) for R in Tn[:, :3, :3]])
        lin = linear_estimate(FixtureData(Tn, k, S))
        if lin is None:
            raise FixtureError(f"{len(Qt)} touches of a non-planar fixture have no linear closed form for the "
                               f"initial guess: give CombinedOptions(X0=..., sT_o0=...)")
        X0, sT0 = lin
    else:
        if opts.X0 is None:
            raise FixtureError("CombinedOptions: sT_o0 was given without X0; give both initial guesses")
        sT0 = check_rigid(opts.sT_o0, "initial guess sT_o0")
    if opts.X0 is not None:
        X0 = np.asarray(opts.X0, float)
    R0 = sT0[:3, :3]
    npar, nq = len(pv), chain.n_inputs
    xs = ca.SX.sym("x", npar + 9)
    qs = ca.SX.sym("q", nq)
    ys = ca.SX.sym("y", 3)
    T = chain.symbolic_fk(qs, xs[:npar])
    r_pos = ca.Function("r_pos", [xs, qs, ys], [(T[:3, 3] - ys) / opts.sigma_pos])
    fx = xs[npar:]
    R = ca.mtimes(exp_so3(fx[6:9]), ca.DM(R0))
    r_touch = ca.Function("r_touch", [xs, qs, ys],
                          [(ca.mtimes(T[:3, :3], ca.mtimes(R, ys) + fx[3:6]) + T[:3, 3] - fx[0:3])
                           / opts.sigma_touch])
    Nc, Nt = len(rows.q), len(Qt)
    x = ca.MX.sym("x", npar + 9)
    p = ca.MX.sym("p", (nq + 3) * (Nc + Nt))
    Pc = ca.reshape(p[:(nq + 3) * Nc], nq + 3, Nc)
    Pt = ca.reshape(p[(nq + 3) * Nc:], nq + 3, Nt)
    f = 0.5 * (ca.sumsqr(r_pos.map(Nc)(x, Pc[:nq, :], Pc[nq:, :]))
               + ca.sumsqr(r_touch.map(Nt)(x, Pt[:nq, :], Pt[nq:, :])))
    fun = ca.Function("combined_fixture_f", [x, p], [f], ["x", "p"], ["f"])
    data_c = np.column_stack([chain.inputs(rows.q), rows.y])
    data_t = np.column_stack([chain.inputs(Qt), S[k]])
    pdata = np.concatenate([data_c.ravel(), data_t.ravel()])  # row-major rows = column-major (nq+3) x N
    return CombinedFixtureProblem(
        name="single_point_fixture_combined",
        x_names=tuple(pv.names) + X_NAMES, units=tuple(pv.units) + ("m",) * 6 + ("rad",) * 3,
        x0=np.concatenate([x0_chain, X0, sT0[:3, 3], np.zeros(3)]),
        free=np.concatenate([free_chain, np.ones(9, bool)]), f=fun, p=pdata, R0=R0, n_chain=npar,
        info={"n_rows": Nc, "n_touches": Nt, "structurally_absent": sorted(absent), "chain": chain.name,
              "model": chain.model, "chart": "sT_o = [Exp(w) R0 | t]"})


@register_example("single_point_fixture_combined")
def _combined_example() -> CombinedFixtureProblem:
    """UR5 (DH) with a sensor point 5 cm past the flange: 20 noisy sensor-point positions (0.1 mm) of an arm whose
    link lengths and tool offset are off by ~1 mm, and 8 touches (four fixture points 0.1 m apart, each twice);
    the touch configurations are found by inverse kinematics of the true arm."""
    from scipy.optimize import least_squares

    from kinecal.models import Chain, load_robot

    from . import simulate

    rng = np.random.default_rng(0)
    dh = load_robot("ur5", model="dh")
    chain = Chain(dh.skeleton, "dh", (1,), None, (0.0, 0.0, 0.05, 0.0, 0.0, 0.0), dh.name, dh.pin_model)
    free = ("tool.x", "tool.y", "tool.z", "shoulder_lift_joint.a", "elbow_joint.a")
    truth = simulate.perturbed_parameters(chain, 1e-3, 0.0, rng, names=free)
    rows = simulate.measure(chain, simulate.random_configurations(chain, 20, rng), truth, "position", 1e-4, 0, rng)
    S = 0.1 * np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    sT_o = homogeneous(exp_so3([0.3, -0.2, 0.5]), [0.02, -0.03, 0.06])
    q_home = np.array([0.3, -1.3, 1.6, -1.9, -1.5, 0.2])
    T_home = chain.fk(q_home, truth) @ sT_o
    X = T_home[:3, :3] @ S.mean(0) + T_home[:3, 3]
    k = np.arange(8) % 4
    Qt = []
    for kk in k:  # a pose that brings S_k to X, tilted from home; IK of the true arm (6D, from home)
        R = T_home[:3, :3] @ exp_so3(rng.normal(size=3) * 0.2)
        target = homogeneous(R, X - R @ S[kk]) @ rigid_inverse(sT_o)
        sol = least_squares(lambda q: tf.pose_error(target, chain.fk(q, truth)), q_home, method="lm",
                            xtol=1e-15, ftol=1e-15, gtol=1e-15)
        Qt.append(sol.x)
    return combined_fixture(chain, CombinedData(rows, np.array(Qt), k, S),
                            CombinedOptions(free=free, sigma_pos=1e-4, sigma_touch=1e-4))
