"""Conjoint rotation of 003 section 2: the paper's closed forms against kinecal's compensation NLP on wrist models.

Part 1, non-perpendicularity of axes 5-6 (Gelios 20: gamma5 = 0.088 deg, d6 = 166.0818 mm, a6 = 31.704 mm).
The wrist (joints 5, 6) is kinecal's extended-DH chain (model 'xdh'); the real 5-6 angle is 90 deg - gamma5,
which in kinecal's DH frames is an error of ``joint5.alpha`` (Ry(gamma) of 003 eq 6 turns, in these frames, about
a line parallel to axis 5 and leaves the angle alone). The TCP sits a6 off axis 6 along axis 5 and d6 along axis
6. As joint 5 turns, the tilted axis 6 carries the TCP off the "nominal plane": the plane through the TCP at
theta5 = 0 that a perpendicular axis 5 would keep it on (normal n = the part of axis 5 perpendicular to axis 6 at
theta5 = 0). Joint 6 alone compensates: delta_theta6(theta5) keeps n . (TCP - TCP_0) = 0, from
  (a) 003 eq 7 as printed, d6 t (1 - cos th5) - a6 sin(dth6) sin(th5) t = a6 (1 - cos dth6), t = tan(gamma5),
      by a bracketing root finder (the root with the sign of theta5), and the closed form eq 8-9;
  (b) problems.inverse_compensation (target 'position', direction n, compensating joint joint6, bounds on the
      branch with the sign of theta5).
Eq 7 is cos(d) - s sin(d) = P and eq 8 solves cos(d) + s sin(d) = P (s = sin(th5) t, P of eq 9): they differ in
the sign of the sin(th5) term, i.e. in the direction joint 6 is counted. (b) decides which one describes
kinecal's wrist (right-handed joint axes). Odd polynomials of order 3 and 5 are fitted by least squares
(003 eq 13-15) to the adopted branch over |theta5| <= 90 deg (degrees in, degrees out) and compared with eq 16.

Part 2, non-coaxiality of axes 4-6 (Delta = 0.3263 mm, d6 = 166.0351 mm, l4 = 32.5382 mm, l6 = 32.212 mm): a
joints 4-5-6 chain (model 'placement') whose axis 6 is shifted Delta off axis 4; B on axis 4, A on axis 6 and the
TCP C form the triangle of 003 fig 3 (|BC| = l4, |AC| = l6, |AB| = Delta). Target: the TCP moves on joint 4's
circle, TCP(th6) = the nominal TCP turned by th6 about axis 4 (003: theta6 = theta4). Joints 5 and 6 compensate
(in-plane position, 2 equations); where the NLP is infeasible the target is unreachable: the no-solution limit.
Compared with eq 11-12 (and our reading of the garbled eq 10, written out in ``eq10_11``). Coaxiality before/after:
the distance of the centre of a circle fitted to the TCP trajectory (|th6| <= 150 deg, as a CPA analysis does)
from axis 4, for the uncompensated, the exactly compensated and the polynomial-compensated robot.
"""
from __future__ import annotations

import json
import os
import sys

import numpy as np

D2R = np.pi / 180
GAMMA5_DEG, D6_56, A6 = 0.088, 0.1660818, 0.031704  # [deg], [m], [m]
DELTA, D6_46, L4, L6 = 0.3263e-3, 0.1660351, 0.0325382, 0.032212  # [m]
EQ16 = (4.618e-12, -1.2e-6, 0.091)  # coefficients of theta5^5, ^3, ^1 [deg]


# ------------------------------------------------------------------------------------------------ part 1: 5-6
def eq7_residual(dth6, th5, gamma=GAMMA5_DEG * D2R, d6=D6_56, a6=A6):
    """Eq 7 as printed, LHS - RHS [m]."""
    t = np.tan(gamma)
    return d6 * t - d6 * np.cos(th5) * t - a6 * np.sin(dth6) * np.sin(th5) * t - a6 + a6 * np.cos(dth6)


def eq8_implicit_residual(dth6, th5, gamma=GAMMA5_DEG * D2R, d6=D6_56, a6=A6):
    """The equation eq 8 solves exactly, a6 (cos d + s sin d - P) [m] (eq 7 with the sin(th5) term's sign flipped)."""
    t = np.tan(gamma)
    return d6 * t - d6 * np.cos(th5) * t + a6 * np.sin(dth6) * np.sin(th5) * t - a6 + a6 * np.cos(dth6)


def eq7_root(th5, **kw):
    """Root of eq 7 with the sign of theta5 (brentq on [0, 90 deg] or [-90 deg, 0]) [rad]."""
    from scipy.optimize import brentq

    if th5 == 0:
        return 0.0
    lo, hi = (1e-15, np.pi / 2) if th5 > 0 else (-np.pi / 2, -1e-15)
    return brentq(lambda d: eq7_residual(d, th5, **kw), lo, hi, xtol=1e-16, rtol=4 * np.finfo(float).eps,
                  maxiter=200)


def eq8_closed_form(th5, gamma=GAMMA5_DEG * D2R, d6=D6_56, a6=A6):
    """Eq 8-9: dth6 = -asin((-s P +- sqrt(s^2 - P^2 + 1)) / (s^2 + 1)), the root with the sign of theta5 [rad]."""
    t = np.tan(gamma)
    s = np.sin(th5) * t
    P = 1 - (d6 * t - d6 * t * np.cos(th5)) / a6
    root = np.sqrt(s * s - P * P + 1)
    r1 = -np.arcsin((-s * P + root) / (s * s + 1))
    r2 = -np.arcsin((-s * P - root) / (s * s + 1))
    return np.where(np.sign(r1) == np.sign(th5), r1, r2) if np.ndim(th5) else (r1 if np.sign(r1) == np.sign(th5) else r2)


def wrist56(gamma_sign=+1):
    """Extended-DH wrist (joints 5, 6), the nominal and real parameter vectors, the nominal-plane normal n and the
    TCP at theta5 = 0."""
    from kinecal.models import Chain, skeleton_from_dh

    sk = skeleton_from_dh([(0, 0, 0, -90 * D2R), (-90 * D2R, D6_56, A6, 0)], ["joint5", "joint6"],
                          limits=[(-np.pi, np.pi)] * 2, source="003 wrist 5-6")
    chain = Chain(sk, "xdh", name="wrist56")
    p_nom = chain.params.nominal
    p_real = p_nom.copy()
    k = chain.params.index("joint5.alpha")
    # the 5-6 angle is |alpha5|: bring it from 90 deg to 90 - gamma5
    p_real[k] -= gamma_sign * np.sign(p_nom[k]) * GAMMA5_DEG * D2R
    T0 = chain.fk([0.0, 0.0], p_real)
    u0, z5 = T0[:3, 2], np.array([0.0, 0.0, 1.0])  # axis 6 at theta5 = 0; axis 5 (the chain's base z)
    n = z5 - (z5 @ u0) * u0
    return chain, p_nom, p_real, n / np.linalg.norm(n), T0


def nlp_branch(chain, p_real, n, T0, th5):
    """delta_theta6 from kinecal's compensation NLP, the branch with the sign of theta5 [rad], and the result."""
    from kinecal.problems.inverse_compensation import CompensationData, CompensationOptions, inverse_compensation
    from kinecal.solvers import solve
    from kinecal.solvers.compensation import TargetwiseCompensation

    out = np.zeros(len(th5))
    ok = np.ones(len(th5), bool)
    plane = np.zeros(len(th5))
    for sign in (+1, -1):
        idx = np.flatnonzero(np.sign(th5) == sign)
        if not len(idx):
            continue
        lim = ((-np.pi, 0.0), (np.pi, np.pi / 2)) if sign > 0 else ((-np.pi, -np.pi / 2), (np.pi, 0.0))
        Q = np.column_stack([th5[idx], np.zeros(len(idx))])
        # start inside the branch, away from the other root
        opts = CompensationOptions(target="position", directions=(tuple(n),), joints=("joint6",),
                                   limits=(np.array(lim[0]), np.array(lim[1])))
        Qs = Q.copy()
        Qs[:, 1] = sign * 0.05
        data = CompensationData(p_real, Qs, targets=np.repeat(T0[None], len(idx), 0))
        problem = inverse_compensation(chain, data, opts)
        r = problem.answer(solve(problem, TargetwiseCompensation(ipopt_options={"ipopt.tol": 1e-14})))
        out[idx], ok[idx], plane[idx] = r.q[:, 1], r.reachable, r.residual[:, 0]
    return out, ok, plane


def odd_fit(x_deg, y_deg, order):
    """Least-squares odd polynomial (003 eq 13-15: w = (J'J)^-1 J' y, via lstsq), coefficients highest first."""
    powers = list(range(order, 0, -2))
    J = np.column_stack([x_deg ** k for k in powers])
    w = np.linalg.lstsq(J, y_deg, rcond=None)[0]
    return w, J @ w, powers


def part56(quick=False):
    th5_deg = np.linspace(-90, 90, 37 if quick else 181)
    th5 = th5_deg * D2R
    d7 = np.array([eq7_root(t) for t in th5])
    d8 = np.array([eq8_closed_form(t) for t in th5])
    res7 = np.abs(eq7_residual(d7, th5))
    res8 = np.abs(eq8_implicit_residual(d8, th5))
    res7_at_d8 = np.abs(eq7_residual(d8, th5))
    gamma_sign, solved = None, None
    for s in (+1, -1):  # the tilt direction that lets joint 6 bring the TCP back (the other has no solution)
        chain, p_nom, p_real, n, T0 = wrist56(s)
        dn, ok, plane = nlp_branch(chain, p_real, n, T0, th5)
        if ok.all():
            gamma_sign, solved = s, (chain, p_real, n, T0, dn, plane)
            break
    if solved is None:
        raise RuntimeError("no tilt direction of axis 6 lets joint 6 alone keep the TCP on the nominal plane")
    chain, p_real, n, T0, dn, plane = solved
    dev7, dev8 = np.abs(dn - d7).max(), np.abs(dn - d8).max()
    adopted = "eq7" if dev7 < dev8 else "eq8"
    d_adopt = d7 if adopted == "eq7" else d8
    fits = {}
    for name, d in (("eq7", d7), ("eq8", d8), ("nlp", dn)):
        for order in (3, 5):
            w, y, _ = odd_fit(th5_deg, np.degrees(d), order)
            fits[(name, order)] = (w, np.sqrt(np.mean((y - np.degrees(d)) ** 2)), y)
    eq16 = EQ16[0] * th5_deg ** 5 + EQ16[1] * th5_deg ** 3 + EQ16[2] * th5_deg

    def tcp_um(d_cmd):
        """|n . (TCP - TCP_0)| [um] of the real wrist at joint 6 = d_cmd."""
        T = chain.fk_many(np.column_stack([th5, d_cmd]), p_real)
        return np.abs((T[:, :3, 3] - T0[:3, 3]) @ n) * 1e6

    rows = {"theta5_deg": th5_deg, "dth6_eq7_deg": np.degrees(d7), "dth6_eq8_deg": np.degrees(d8),
            "dth6_nlp_deg": np.degrees(dn), "dth6_eq16_deg": eq16,
            "dth6_poly3_deg": fits[(adopted, 3)][2], "dth6_poly5_deg": fits[(adopted, 5)][2],
            "eq7_residual_m": res7, "nlp_plane_residual_m": plane,
            "tcp_off_plane_uncompensated_um": tcp_um(np.zeros_like(th5)),
            "tcp_off_plane_poly3_um": tcp_um(fits[(adopted, 3)][2] * D2R),
            "tcp_off_plane_poly5_um": tcp_um(fits[(adopted, 5)][2] * D2R),
            "tcp_off_plane_eq16_um": tcp_um(eq16 * D2R), "tcp_off_plane_eq7_um": tcp_um(d7),
            "tcp_off_plane_eq8_um": tcp_um(d8)}
    # the 5-6 angle the compensated motion behaves like: the tilt of the TCP path's plane, from the worst drift
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    summary = {
        "gamma5_deg": GAMMA5_DEG, "d6_mm": D6_56 * 1e3, "a6_mm": A6 * 1e3, "theta5_range_deg": [-90, 90],
        "n_points": len(th5), "axis6_tilt_direction": gamma_sign,
        "adopted_equation": adopted,
        "nlp_vs_eq7_max_deg": float(np.degrees(dev7)), "nlp_vs_eq8_max_deg": float(np.degrees(dev8)),
        "eq7_residual_max_m": float(res7.max()), "eq8_own_equation_residual_max_m": float(res8.max()),
        "eq7_residual_at_eq8_roots_max_m": float(res7_at_d8.max()),
        "nlp_plane_residual_max_m": float(np.abs(plane).max()),
        "poly3_coefficients": fits[(adopted, 3)][0].tolist(), "poly3_rms_deg": float(fits[(adopted, 3)][1]),
        "poly5_coefficients": fits[(adopted, 5)][0].tolist(), "poly5_rms_deg": float(fits[(adopted, 5)][1]),
        "poly5_powers": [5, 3, 1],
        "poly5_coefficients_eq7": fits[("eq7", 5)][0].tolist(), "poly5_coefficients_eq8": fits[("eq8", 5)][0].tolist(),
        "poly5_rms_deg_eq8": float(fits[("eq8", 5)][1]),
        "eq16_coefficients_printed": list(EQ16),
        "eq16_max_deviation_deg": float(np.abs(eq16 - np.degrees(d_adopt)).max()),
        "eq16_max_deviation_from_eq8_deg": float(np.abs(eq16 - np.degrees(d8)).max()),
        "tcp_off_plane_rms_um": {k: rms(rows[f"tcp_off_plane_{k}_um"]) for k in
                                 ("uncompensated", "poly3", "poly5", "eq16", "eq7", "eq8")},
        "tcp_off_plane_max_um": {k: float(np.max(rows[f"tcp_off_plane_{k}_um"])) for k in
                                 ("uncompensated", "poly3", "poly5", "eq16", "eq7", "eq8")},
    }
    return summary, rows


# ------------------------------------------------------------------------------------------------ part 2: 4-6
def triangle(delta=DELTA, l4=L4, l6=L6):
    """Angle ABC at B [rad] of the triangle B (axis 4), A (axis 6), C (TCP), and AH, A's distance from BC [m]."""
    cb = (l4 ** 2 + delta ** 2 - l6 ** 2) / (2 * l4 * delta)
    b = np.arccos(np.clip(cb, -1, 1))
    return b, delta * np.sin(b)


def wrist456(delta=DELTA, l4=L4, l6=L6, d6=D6_46):
    """Joints 4-5-6 (axes 4 and 6 coaxial at theta5 = 0 in the nominal), model 'placement'; the real axis 6 is
    shifted to A (joint6.x, joint6.y) and the tool offset keeps the TCP at C for q = 0."""
    from kinecal.models import Chain, skeleton_from_dh

    rows = [(0, 0, 0, 90 * D2R), (0, 0, 0, -90 * D2R), (0, d6, 0, 0)]
    sk = skeleton_from_dh(rows, ["joint4", "joint5", "joint6"], limits=[(-np.pi, np.pi)] * 3, source="003 wrist 4-6")
    chain = Chain(sk, "placement", tool_nominal=(0, -l4, 0, 0, 0, 0), name="wrist456")
    b, _ = triangle(delta, l4, l6)
    A = delta * np.array([np.sin(b), -np.cos(b)])  # C = (0, -l4): A at angle b from BC, on the +x side
    p_real = chain.params.vector({"joint6.x": A[0], "joint6.y": A[1], "tool.x": -A[0], "tool.y": -l4 - A[1]})
    return chain, chain.params.nominal, p_real, A


def eq10_11(th6, delta=DELTA, l4=L4, l6=L6, d6=D6_46):
    """003 eq 10-12 as we read them (eq 10 is garbled in the source): with Q of eq 12 and ind = sign(theta6),
        dth6 = ind acos((l4 cos th6 - Delta cos Q) / l6) - th6                                   (eq 11)
        dth5 = asin((l4 sin th6 + Delta sin Q - ind l6 sin(acos((l4 cos th6 - Delta cos Q) / l6))) / d6)  (eq 10)
    nan where the acos has no solution."""
    Q = (np.arccos((l4 ** 2 + delta ** 2 - l6 ** 2) / (2 * l4 * delta))
         + np.arccos((l4 ** 2 + l6 ** 2 - delta ** 2) / (2 * l4 * l6)))
    ind = np.where(th6 >= 0, 1.0, -1.0)
    c = (l4 * np.cos(th6) - delta * np.cos(Q)) / l6
    with np.errstate(invalid="ignore"):
        ac = np.where(np.abs(c) <= 1, np.arccos(np.clip(c, -1, 1)), np.nan)
        d6_ = ind * ac - th6
        d5 = np.arcsin((l4 * np.sin(th6) + delta * np.sin(Q) - ind * l6 * np.sin(ac)) / d6)
    return d5, d6_, Q


def circle_centre(P):
    """Algebraic (Kasa) circle fit of planar points P (N x 2): the centre."""
    A = np.column_stack([P[:, 0], P[:, 1], np.ones(len(P))])
    sol = np.linalg.lstsq(A, -(P[:, 0] ** 2 + P[:, 1] ** 2), rcond=None)[0]
    return -0.5 * sol[:2]


def cpa_axis_offset(P, z_ref):
    """CPA-style axis of a 3D TCP trajectory P (N x 3): plane by SVD, circle in it (Kasa); the distance [m] from
    axis 4 (the z axis) of the point where the fitted axis crosses the height z_ref."""
    c0 = P.mean(axis=0)
    normal = np.linalg.svd(P - c0)[2][2]
    e1 = np.cross(normal, [1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.cross(normal, [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    uv = np.column_stack([(P - c0) @ e1, (P - c0) @ e2])
    cu, cv = circle_centre(uv)
    centre = c0 + cu * e1 + cv * e2
    t = (z_ref - centre[2]) / normal[2]
    hit = centre + t * normal
    return float(np.hypot(hit[0], hit[1]))


def part46(quick=False):
    from kinecal.problems import pose_distance
    from kinecal.problems.inverse_compensation import CompensationData, CompensationOptions, inverse_compensation
    from kinecal.solvers import solve
    from kinecal.solvers.compensation import TargetwiseCompensation

    def compensate(data):
        """The Compensation of joints 5 and 6 for the targets of `data` (options `opts` below)."""
        problem = inverse_compensation(chain, data, opts)
        return problem.answer(solve(problem, TargetwiseCompensation()))

    chain, p_nom, p_real, A = wrist456()
    step = 5.0 if quick else 1.0
    th6_deg = np.arange(-180, 180 + 1e-9, step)
    th6 = th6_deg * D2R
    Q = np.column_stack([np.zeros_like(th6), np.zeros_like(th6), th6])
    # target: the nominal TCP turned by theta6 about axis 4 (joint 4 of the nominal model)
    Qt = np.column_stack([th6, np.zeros_like(th6), np.zeros_like(th6)])
    T = chain.fk_many(Qt, p_nom)
    opts = CompensationOptions(target="position", directions=((1, 0, 0), (0, 1, 0)), joints=("joint5", "joint6"))
    r = compensate(CompensationData(p_real, Q, targets=T))
    d5n, d6n = r.q[:, 1], r.q[:, 2] - th6
    # the frontier between reachable and not, refined by bisection on |theta6|
    frontier = None
    pos_ok = r.reachable[th6_deg >= 0]
    if not pos_ok.all():
        k = int(np.argmin(pos_ok))
        lo, hi = th6_deg[th6_deg >= 0][k - 1] * D2R, th6_deg[th6_deg >= 0][k] * D2R
        for _ in range(8 if quick else 20):
            mid = 0.5 * (lo + hi)
            rm = compensate(CompensationData(p_real, np.array([[0, 0, mid]]),
                                             targets=chain.fk_many(np.array([[mid, 0, 0]]), p_nom)))
            lo, hi = (mid, hi) if rm.reachable[0] else (lo, mid)
        frontier = float(np.degrees(0.5 * (lo + hi)))
    d5c, d6c, Qang = eq10_11(th6)
    closed_ok = np.isfinite(d6c)
    both = closed_ok & r.reachable
    # closed-form existence limit: |l4 cos th6 - Delta cos Q| = l6
    c_lim = float(np.degrees(np.arccos((DELTA * np.cos(Qang) - L6) / L4)))

    # coaxiality: circle fits of the in-plane TCP path over |theta6| <= 150 deg
    win = np.abs(th6_deg) <= 150 + 1e-9
    T_un = chain.fk_many(Q, p_real)
    T_ex = chain.fk_many(r.q, p_real)
    centre_un = circle_centre(T_un[win, :2, 3])
    centre_ex = circle_centre(T_ex[win, :2, 3])
    # polynomial maps of dth5, dth6 in theta6 (order 5, all powers) fitted on |theta6| <= 150 deg
    x = th6_deg[win]
    maps = {}
    for name, d in (("dth5", d5n[win]), ("dth6", d6n[win])):
        w = np.polyfit(x, np.degrees(d), 7)
        maps[name] = w
    Qp = Q.copy()
    Qp[:, 1] = np.polyval(maps["dth5"], th6_deg) * D2R
    Qp[:, 2] = th6 + np.polyval(maps["dth6"], th6_deg) * D2R
    T_po = chain.fk_many(Qp, p_real)
    centre_po = circle_centre(T_po[win, :2, 3])
    z_ref = float(T[0, 2, 3])
    cpa = {k: cpa_axis_offset(TT[win, :3, 3], z_ref) * 1e3 for k, TT in
           (("uncompensated", T_un), ("exact", T_ex), ("poly7", T_po))}
    offs = d6n[both] - d6c[both]
    dev = lambda TT: pose_distance(TT, T)[0] * 1e3  # noqa: E731  TCP position error [mm]
    inplane = lambda TT: np.linalg.norm(TT[:, :2, 3] - T[:, :2, 3], axis=1) * 1e3  # noqa: E731
    summary = {
        "delta_mm": DELTA * 1e3, "d6_mm": D6_46 * 1e3, "l4_mm": L4 * 1e3, "l6_mm": L6 * 1e3,
        "triangle_angle_B_deg": float(np.degrees(triangle()[0])), "AH_mm": float(triangle()[1] * 1e3),
        "eq12_Q_deg": float(np.degrees(Qang)),
        "no_solution_limit_deg": frontier, "closed_form_limit_deg": c_lim,
        "n_unreachable": int((~r.reachable).sum()), "n_points": len(th6),
        "nlp_vs_eq11_dth6_max_deg": float(np.degrees(np.abs(d6n[both] - d6c[both]).max())) if both.any() else None,
        "nlp_vs_eq10_dth5_max_deg": float(np.degrees(np.abs(d5n[both] - d5c[both]).max())) if both.any() else None,
        "eq11_constant_offset_deg": float(np.degrees(np.median(offs))) if both.any() else None,
        "eq11_spread_after_offset_deg": float(np.degrees(np.ptp(offs))) if both.any() else None,
        "angle_BCA_deg": float(np.degrees(np.arcsin(triangle()[1] / L6))),
        "nlp_vs_eq10_abs_dth5_max_deg": float(np.degrees(np.abs(np.abs(d5n[both]) - np.abs(d5c[both])).max()))
        if both.any() else None,
        "coaxiality_before_mm": float(np.linalg.norm(centre_un) * 1e3),
        "coaxiality_after_mm": float(np.linalg.norm(centre_ex) * 1e3),
        "coaxiality_after_poly7_mm": float(np.linalg.norm(centre_po) * 1e3),
        "coaxiality_cpa3d_mm": cpa,
        "tcp_deviation_max_mm": {"uncompensated": float(dev(T_un)[win].max()),
                                 "exact": float(dev(T_ex)[win & r.reachable].max()),
                                 "poly7": float(dev(T_po)[win].max())},
        "tcp_inplane_deviation_max_mm": {"uncompensated": float(inplane(T_un)[win].max()),
                                         "exact": float(inplane(T_ex)[win & r.reachable].max()),
                                         "poly7": float(inplane(T_po)[win].max())},
        "paper": {"coaxiality_before_mm": 0.342, "coaxiality_after_mm": 0.142, "no_solution_limit_deg": 150},
    }
    rows = {"theta6_deg": th6_deg, "reachable": r.reachable, "dth5_nlp_deg": np.degrees(d5n),
            "dth6_nlp_deg": np.degrees(d6n), "dth5_eq10_deg": np.degrees(d5c), "dth6_eq11_deg": np.degrees(d6c),
            "tcp_dev_uncompensated_mm": dev(T_un), "tcp_dev_exact_mm": dev(T_ex), "tcp_dev_poly7_mm": dev(T_po)}
    return summary, rows


# ------------------------------------------------------------------------------------------------ main
def main(out_dir="kinecal-out/conjoint_rotation", quick=False) -> dict:
    import pandas as pd

    from kinecal.studies.style import plt, save

    os.makedirs(out_dir, exist_ok=True)
    s56, r56 = part56(quick)
    s46, r46 = part46(quick)
    pd.DataFrame(r56).to_csv(os.path.join(out_dir, "non_perpendicularity_56.csv"), index=False)
    pd.DataFrame(r46).to_csv(os.path.join(out_dir, "non_coaxiality_46.csv"), index=False)
    summary = {
        "poly5_coefficients": s56["poly5_coefficients"], "poly5_rms_deg": s56["poly5_rms_deg"],
        "eq16_max_deviation_deg": s56["eq16_max_deviation_deg"],
        "coaxiality_before_mm": s46["coaxiality_before_mm"], "coaxiality_after_mm": s46["coaxiality_after_mm"],
        "no_solution_limit_deg": s46["no_solution_limit_deg"],
        "non_perpendicularity_56": s56, "non_coaxiality_46": s46, "quick": quick,
    }
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)

    p = plt()
    fig, ax = p.subplots(1, 2, figsize=(9, 3.4))
    x = r56["theta5_deg"]
    ax[0].plot(x, r56["dth6_eq7_deg"], label="eq 7 root (sign of theta5)")
    ax[0].plot(x, r56["dth6_eq8_deg"], "--", label="eq 8-9 closed form")
    ax[0].plot(x, r56["dth6_nlp_deg"], ":", lw=2, label="kinecal NLP (xdh wrist)")
    ax[0].plot(x, r56["dth6_eq16_deg"], "k.", ms=3, label="eq 16 (printed)")
    ax[0].set_xlabel("theta5 [deg]"), ax[0].set_ylabel("delta theta6 [deg]"), ax[0].legend()
    for k in ("uncompensated", "poly3", "poly5", "eq16"):
        ax[1].semilogy(x, np.maximum(r56[f"tcp_off_plane_{k}_um"], 1e-6), label=k)
    ax[1].set_xlabel("theta5 [deg]"), ax[1].set_ylabel("TCP off the nominal plane [um]"), ax[1].legend()
    fig.suptitle("003 axes 5-6 non-perpendicularity (gamma5 0.088 deg): eq 7, eq 8, NLP, fits")
    save(fig, os.path.join(out_dir, "non_perpendicularity_56"))
    fig, ax = p.subplots(1, 2, figsize=(9, 3.4))
    x = r46["theta6_deg"]
    ax[0].plot(x, r46["dth5_nlp_deg"], label="dth5 NLP")
    ax[0].plot(x, r46["dth6_nlp_deg"], label="dth6 NLP")
    ax[0].plot(x, r46["dth5_eq10_deg"], "--", label="dth5 eq 10 (our reading)")
    ax[0].plot(x, r46["dth6_eq11_deg"], "--", label="dth6 eq 11")
    ax[0].set_xlabel("theta6 [deg]"), ax[0].set_ylabel("correction [deg]"), ax[0].legend()
    for k in ("uncompensated", "exact", "poly7"):
        ax[1].semilogy(x, np.maximum(r46[f"tcp_dev_{k}_mm"], 1e-9), label=k)
    ax[1].set_xlabel("theta6 [deg]"), ax[1].set_ylabel("TCP distance from joint-4 circle [mm]"), ax[1].legend()
    fig.suptitle("003 axes 4-6 non-coaxiality (Delta 0.3263 mm): joints 5+6 compensating")
    save(fig, os.path.join(out_dir, "non_coaxiality_46"))

    print(f"conjoint rotation (003 section 2) -> {out_dir}")
    print(f"  5-6: adopted {s56['adopted_equation']}; NLP vs eq 7 {s56['nlp_vs_eq7_max_deg']:.2e} deg, vs eq 8 "
          f"{s56['nlp_vs_eq8_max_deg']:.2e} deg; eq 7 residual {s56['eq7_residual_max_m']:.1e} m")
    print(f"  poly5 {np.array(s56['poly5_coefficients'])} (rms {s56['poly5_rms_deg']:.2e} deg); eq 8 branch "
          f"{np.array(s56['poly5_coefficients_eq8'])}; eq 16 max deviation {s56['eq16_max_deviation_deg']:.4f} deg")
    print("  TCP off plane rms [um]: " + ", ".join(f"{k} {v:.3g}" for k, v in s56["tcp_off_plane_rms_um"].items()))
    print(f"  4-6: coaxiality {s46['coaxiality_before_mm']:.4f} -> {s46['coaxiality_after_mm']:.2e} mm (exact), "
          f"{s46['coaxiality_after_poly7_mm']:.2e} mm (poly 7); no solution past {s46['no_solution_limit_deg']} deg "
          f"(eq 11 domain {s46['closed_form_limit_deg']:.2f} deg)")
    return summary


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "kinecal-out/conjoint_rotation")
