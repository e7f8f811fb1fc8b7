"""perturbation_orders: where 000's truncated series are good enough (forward expansion, error evaluation,
reverse compensation), on the Stanford arm (000's example) and a UR5, both with Paul DH models.

Error magnitude s from 1e-5 to 1e-1 along random unit directions u (angles dp = s u [rad], lengths dp = s l u [m]
with the length scale l = 1 m), at well-conditioned configurations (joint Jacobian's smallest singular value
> 0.05; the Stanford arm's prismatic joint kept in [0.3, 0.9] m, away from the shoulder):

1. forward: |T(p0 + dp) - T_1| and |T(p0 + dp) - T_2| (max abs entry of the 4x4 difference, models.expansion);
   log-log slopes fitted over s in [1e-4, 1e-2] (expected 2 and 3).
2. evaluation (000 sec 3, problems.perturbation_evaluation): 4 spread configurations, truth on the identifiable
   base set, noise-free poses: |dp_est - dp| of the linear and the series-inversion (eq 3.7) estimates.
3. compensation (000 sec 4, problems.inverse_compensation): the real robot p0 + dp reaching the ideal pose at
   q_cmd: residual position error after order 1 ([J_r] dq + f = 0, exact f), 'series1' (f first order in dp),
   'series2' (eq 4.6-4.8 solved by the NLP), eq 4.9 (closed-form series inversion) and 'exact'.
4. conditioning: condition number of the stacked K (identifiable columns, unit-scaled) of 4 configurations within a
   radius r of one configuration versus 4 spread ones; the overdetermined version with more poses.
5. realistic errors (1 mm, 0.1 deg normal on the 24 DH parameters): residual position error after each order.
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from kinecal.models import load_robot
from kinecal.models import transforms as tf
from kinecal.models.expansion import Expansion

ORDERS = (("order1", 1), ("series1", "series1"), ("order2", 2), ("series2", "series2"), ("exact", "exact"))
FIT_RANGE = (1e-4, 1e-2)


def good_configurations(chain, n, rng, smin=0.05):
    """n configurations within the limits (prismatic joints in [0.3, 0.9] m) with a well-conditioned Jacobian."""
    import casadi as ca

    q = ca.SX.sym("q", chain.n_joints)
    T = chain.symbolic_fk(q, chain.params.nominal)
    J = ca.Function("J", [q], [ca.jacobian(ca.vertcat(T[:3, 3], tf.rotation_log(T[:3, :3])), q)])
    lo, hi = (np.array(v, float) for v in chain.skeleton.limits)
    for i, j in enumerate(chain.skeleton.joints):
        if j.kind == "P":
            lo[i], hi[i] = 0.3, 0.9
        else:
            lo[i], hi[i] = max(lo[i], -2.8), min(hi[i], 2.8)
    out = []
    while len(out) < n:
        x = lo + (hi - lo) * rng.random(chain.n_joints)
        if np.linalg.svd(np.array(J(x)), compute_uv=False)[-1] > smin:
            out.append(x)
    return np.array(out)


def unit_direction(chain, names, rng, length_m=1.0):
    u = rng.normal(size=len(names))
    u /= np.linalg.norm(u)
    return np.array([u[k] * (length_m if chain.params[chain.params.index(n)].unit == "m" else 1.0)
                     for k, n in enumerate(names)])


def slope(s, y, lo=FIT_RANGE[0], hi=FIT_RANGE[1]):
    s, y = np.asarray(s), np.asarray(y)
    k = (s >= lo * 0.999) & (s <= hi * 1.001) & (y > 0)
    return float(np.polyfit(np.log10(s[k]), np.log10(y[k]), 1)[0])


def forward_remainders(chain, S, rng, n_dir=4, n_conf=3):
    ex = Expansion(chain)
    Q = good_configurations(chain, n_conf, rng)
    rows = []
    for d in range(n_dir):
        u = unit_direction(chain, ex.names, rng)
        for q in Q:
            T1, T2 = ex.taylor(q, np.zeros(len(u)), order=0), None
            K, L = ex.K(q), ex.L(q)
            for s in S:
                dp = s * u
                Te = ex.exact(q, dp)
                T1 = ex.taylor(q, 0 * dp, order=0) + np.tensordot(dp, K, 1)
                T2 = T1 + 0.5 * np.einsum("i,ijab,j->ab", dp, L, dp)
                rows.append({"robot": chain.name, "s": s, "direction": d, "first_order": np.abs(Te - T1).max(),
                             "second_order": np.abs(Te - T2).max()})
    return rows


def evaluate(chain, rows, options=None, methods=("linear", "series", "exact"), identifiable=None) -> dict:
    """Error estimates by each method: {'names', 'identifiable', 'conditioning', method: dp (m,) ...}.

    linear: dp = K^+ dx;  series (eq 3.7): dp = K^+ (dx - 1/2 dp1' L dp1) (closed forms, no solver);  newton:
    Gauss-Newton on the quadratic residual (expansion 2);  exact: Gauss-Newton on the exact pose residual. Only
    the identifiable columns (a base set, or ``identifiable``) are estimated; the others stay 0."""
    from dataclasses import replace

    from kinecal.problems.perturbation_evaluation import (CLOSED_FORMS, PerturbationOptions, closed_form_estimates,
                                                          perturbation_evaluation)
    from kinecal.solvers import GaussNewton, solve

    opts = options or PerturbationOptions()
    out = closed_form_estimates(chain, rows, opts, methods=[m for m in methods if m in CLOSED_FORMS],
                                identifiable=identifiable)
    names, ident = out["names"], out["identifiable"]
    for method, order in (("newton", 2), ("exact", "exact")):
        if method not in methods:
            continue
        problem = perturbation_evaluation(chain, rows, replace(opts, errors=tuple(ident), expansion=order))
        sol = solve(problem, GaussNewton(compile=False, check=False))
        dp = dict(zip(problem.error_names, problem.answer(sol)))
        out[method] = np.array([dp[n] if n in ident else 0.0 for n in names])
        out[method + "_success"] = bool(sol.success)
    return out


def evaluation_errors(chain, S, rng, n_dir=3):
    from kinecal.problems import simulate
    from kinecal.problems.perturbation_evaluation import closed_form_estimates, error_names, identifiable_errors

    Q = good_configurations(chain, 4, rng)
    names = error_names(chain, None)
    ident = identifiable_errors(chain, Q)
    rows = []
    for d in range(n_dir):
        u = unit_direction(chain, list(ident), rng)
        for s in S:
            p = chain.params.nominal.copy()
            truth = np.zeros(len(names))
            for k, n in enumerate(ident):
                p[chain.params.index(n)] += s * u[k]
                truth[names.index(n)] = s * u[k]
            out = closed_form_estimates(chain, simulate.measure(chain, Q, p, "pose"), identifiable=ident)
            rows.append({"robot": chain.name, "s": s, "direction": d,
                         "linear": np.abs(out["linear"] - truth).max(), "series": np.abs(out["series"] - truth).max()})
    return rows, ident


def compensation_residuals(chain, p_real, Q):
    from kinecal.problems.inverse_compensation import CompensationData, CompensationOptions, series_correction
    from kinecal.solvers.compensation import compensate

    data = CompensationData(p_real, Q)
    T_nom = chain.fk_many(Q)
    out = {}
    for label, order in ORDERS:
        r = compensate(chain, data, CompensationOptions(order=order))
        out[label] = r.pos_err_m
        out["uncompensated"] = r.uncompensated_pos_err_m
    dq = series_correction(chain, data, CompensationOptions(order="series2"))
    out["eq4_9"] = np.linalg.norm(chain.fk_many(Q + dq, p_real)[:, :3, 3] - T_nom[:, :3, 3], axis=1)
    return out


def compensation_sweep(chain, S, rng, n_conf=3):
    names = [p.name for p in chain.structure.params]
    Q = good_configurations(chain, n_conf, rng)
    u = unit_direction(chain, names, rng)
    rows = []
    for s in S:
        p = chain.params.nominal.copy()
        for k, n in enumerate(names):
            p[chain.params.index(n)] += s * u[k]
        res = compensation_residuals(chain, p, Q)
        rows.append({"robot": chain.name, "s": s, **{k: float(np.max(v)) for k, v in res.items()}})
    return rows


def conditioning_study(chain, rng, radii, n_over=(4, 8, 16, 32)):
    from kinecal.problems import simulate
    from kinecal.problems.perturbation_evaluation import conditioning, error_names, expansion_of, identifiable_errors

    names = error_names(chain, None)
    ex = expansion_of(chain, names)
    spread = good_configurations(chain, 4, rng)
    ident = identifiable_errors(chain, spread)
    cols = [names.index(n) for n in ident]
    rows = [{"robot": chain.name, "set": "spread", "radius_rad": np.nan,
             "cond_scaled": conditioning(ex.stacked(spread)[0][:, cols])["cond_scaled"]}]
    q0 = spread[0]
    for r in radii:
        Qn = q0 + r * rng.uniform(-1, 1, (4, chain.n_joints))
        rows.append({"robot": chain.name, "set": "nearby", "radius_rad": r,
                     "cond_scaled": conditioning(ex.stacked(Qn)[0][:, cols])["cond_scaled"]})
    # overdetermined: N poses, 10 um / 10 urad noise, truth 1 mm / 1 mrad on the base set
    over = []
    p = chain.params.nominal.copy()
    truth = np.zeros(len(names))
    for n in ident:
        k = chain.params.index(n)
        truth[names.index(n)] = rng.normal() * 1e-3
        p[k] += truth[names.index(n)]
    for N in n_over:
        Q = good_configurations(chain, N, rng)
        rows_m = simulate.measure(chain, Q, p, "pose", 1e-5, 1e-5, rng)
        out = evaluate(chain, rows_m, methods=("linear", "series", "exact"), identifiable=ident)
        over.append({"robot": chain.name, "n_poses": N, "cond_scaled": out["conditioning"]["cond_scaled"],
                     **{f"{m}_err_max": float(np.abs(out[m] - truth).max()) for m in ("linear", "series", "exact")}})
    return rows, over


def realistic(chain, rng, n_conf):
    from kinecal.problems import simulate

    names = [p.name for p in chain.structure.params]
    p = simulate.perturbed_parameters(chain, 1e-3, np.deg2rad(0.1), rng, names)
    Q = good_configurations(chain, n_conf, rng)
    res = compensation_residuals(chain, p, Q)
    return {k: {"max_mm": float(np.max(v) * 1e3), "rms_mm": float(np.sqrt(np.mean(v ** 2)) * 1e3)}
            for k, v in res.items()}


def _figure(df, cols, labels, title, ylabel, stem, slopes=None):
    from kinecal.studies.style import plt, save

    p = plt()
    fig, axes = p.subplots(1, df["robot"].nunique(), figsize=(4.6 * df["robot"].nunique(), 3.5), squeeze=False)
    for ax, (robot, g) in zip(axes[0], df.groupby("robot", sort=False)):
        med = g.groupby("s")[cols].median()
        for c, lab in zip(cols, labels):
            text = lab if not slopes or c not in slopes[robot] else f"{lab} (slope {slopes[robot][c]:.2f})"
            ax.loglog(med.index, med[c], "o-", ms=3, label=text)
        ax.axvspan(*FIT_RANGE, color="#dddddd", alpha=0.4, lw=0)
        ax.set_xlabel("error magnitude s [rad, m at l = 1 m]")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title}: {robot}")
        ax.legend()
    return save(fig, stem)


def main(out_dir, quick=False):
    import pandas as pd

    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(0)
    S = np.logspace(-5, -1, 9 if quick else 17)
    robots = [load_robot("stanford", model="dh"), load_robot("ur5", model="dh")]
    fwd, est, comp, cond, over = [], [], [], [], []
    identifiable = {}
    for chain in robots:
        fwd += forward_remainders(chain, S, rng, n_dir=2 if quick else 4, n_conf=2 if quick else 3)
        e, ident = evaluation_errors(chain, S, rng, n_dir=1 if quick else 3)
        est += e
        identifiable[chain.name] = list(ident)
        comp += compensation_sweep(chain, np.array([1e-4, 1e-3, 1e-2]) if quick else S, rng, n_conf=2 if quick else 3)
        c, o = conditioning_study(chain, rng, [0.3, 0.1, 0.03, 0.01], (4, 8) if quick else (4, 8, 16, 32))
        cond += c
        over += o
    fwd, est, comp = pd.DataFrame(fwd), pd.DataFrame(est), pd.DataFrame(comp)
    cond, over = pd.DataFrame(cond), pd.DataFrame(over)
    for name, df in (("forward_remainders", fwd), ("evaluation_errors", est), ("compensation_residuals", comp),
                     ("conditioning", cond), ("overdetermined", over)):
        df.to_csv(os.path.join(out_dir, f"perturbation_{name}.csv"), index=False)

    def slopes(df, cols):
        return {r: {c: slope(g.groupby("s")[c].median().index, g.groupby("s")[c].median().values) for c in cols}
                for r, g in df.groupby("robot", sort=False)}

    comp_cols = ["order1", "series1", "order2", "series2", "eq4_9", "uncompensated"]
    summary = {
        "quick": bool(quick), "fit_range_s": list(FIT_RANGE), "length_scale_m": 1.0,
        "notes": {"taylor_factor": "L_ij = d2T/dp_i dp_j with the Taylor factor 1/2 (000 eq 2.22 prints none)",
                  "eq4_9": "reconstructed (lost in the OCR): dq2 = -J_r^-1 (f + 1/2 dq1' H_r dq1), dq1 = -J_r^-1 f",
                  "identifiability": "the 24 DH errors are rank deficient from pose data on both arms; the "
                                     "evaluation estimates the base set listed in identifiable_errors"},
        "forward_slopes": slopes(fwd, ["first_order", "second_order"]),
        "evaluation_slopes": slopes(est, ["linear", "series"]),
        "compensation_slopes": slopes(comp, comp_cols),
        "identifiable_errors": identifiable,
        "unidentifiable_errors": {c.name: [p.name for p in c.structure.params if p.name not in identifiable[c.name]]
                                  for c in robots},
        "conditioning": {r: {"spread": float(g[g.set == "spread"].cond_scaled.iloc[0]),
                             "nearby": {f"{rad:g}": float(v) for rad, v in
                                        zip(g[g.set == "nearby"].radius_rad, g[g.set == "nearby"].cond_scaled)}}
                         for r, g in cond.groupby("robot", sort=False)},
        "overdetermined": over.to_dict(orient="records"),
        "realistic_1mm_0.1deg": {c.name: realistic(c, np.random.default_rng(7), 2 if quick else 12) for c in robots},
    }
    _figure(fwd, ["first_order", "second_order"], ["first-order remainder", "second-order remainder"],
            "forward expansion remainder (median)", "max |T_exact - T_k| [m or 1]",
            os.path.join(out_dir, "perturbation_forward"), summary["forward_slopes"])
    _figure(est, ["linear", "series"], ["linear (K only)", "series inversion (eq 3.7)"],
            "error evaluation, 4 poses", "max |dp_est - dp| [rad or m]", os.path.join(out_dir, "perturbation_evaluation"),
            summary["evaluation_slopes"])
    _figure(comp, comp_cols + ["exact"], ["order 1", "series1", "order 2 (joint)", "series2 (NLP)", "eq 4.9",
                                          "uncompensated", "exact NLP"],
            "compensation residual (max)", "position residual [m]", os.path.join(out_dir, "perturbation_compensation"),
            summary["compensation_slopes"])
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=2, default=float)
    print(f"perturbation_orders ({time.perf_counter() - t0:.1f} s)")
    for r in summary["forward_slopes"]:
        fs, es, cs = summary["forward_slopes"][r], summary["evaluation_slopes"][r], summary["compensation_slopes"][r]
        print(f"{r:9s} forward slopes {fs['first_order']:.2f} {fs['second_order']:.2f} | estimate slopes linear "
              f"{es['linear']:.2f} series {es['series']:.2f} | compensation order1 {cs['order1']:.2f} series2 "
              f"{cs['series2']:.2f} eq4.9 {cs['eq4_9']:.2f}")
        print(f"{'':9s} cond(K) spread {summary['conditioning'][r]['spread']:.3g}, nearby "
              + ", ".join(f"r={k}: {v:.3g}" for k, v in summary["conditioning"][r]["nearby"].items()))
        real = summary["realistic_1mm_0.1deg"][r]
        print(f"{'':9s} 1 mm/0.1 deg, max pos residual [mm]: "
              + ", ".join(f"{k} {v['max_mm']:.3g}" for k, v in real.items()))
    return summary


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "kinecal-out/perturbation_orders")
