"""Study: noisy joint readings, ordinary least squares (OLS: joints taken as exact) against errors in variables
(EIV: problems.errors_in_variables, each row's joint corrections eliminated), against the Cramer-Rao bound.

Simulated: UR5, full placement model, position data of a point 50/30/100 mm off the flange, N_TRAIN poses (fixed,
seed 0) and a true robot with errors of 1 mm / 0.1 deg on every parameter; the estimated parameters are the base
set identifiable from those poses. Each Monte Carlo draw adds sensor noise (NOISE_M per position component) and
joint-reading noise sigma_q (the same on every joint) to the measurements, at every level of SIGMA_Q_DEG, and fits
both models (sensor and joint sds known). Parameter error: x_hat - x_ref, x_ref the same base set fitted to the
noise-free data at the true joints (what an unbiased estimator aims at). Held-out error: RMS position error of the
calibrated model against the true robot at the true joints over N_TEST other poses [mm].
Cramer-Rao bound of the EIV model: inv(J'J), J the Jacobian of the whitened residual (at x_ref, the true joints and
noise-free data), i.e. Fisher information sum_rows J_x' (Sigma_y + J_q Sigma_q J_q')^-1 J_x; the held-out bound
sqrt(mean_test trace(J_test CRB J_test')). Per level and model: MC sd / CRB per parameter (its mean and range; MC
sd = root mean square error over the draws), reported SE / MC sd, held-out RMS.
"EIV starts to matter" at the smallest sigma_q whose OLS held-out RMS is 5 % above EIV's.

Scaling benchmark: the EIV solve (Ipopt Gauss-Newton, compiled, the solver built once) at 10^3, 3x10^3 and 10^4
rows, its log-log slope (target <= 1.1); and the two eliminations measured against each other (first-order whitened
residual vs two more Gauss-Newton steps on each row's corrections: estimates and time).
The Monte Carlo draws are tasks of studies/executor.py (the generator of draw i depends only on (seed, i)).

    python -m kinecal.studies.errors_in_variables [OUT_DIR] [EXECUTOR]   kinecal study errors_in_variables [--quick]
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from .executor import worker_cached

NOISE_M = 2e-5  # sensor sd per position component [m]
SIGMA_Q_DEG = (0.0, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05)  # joint-reading sd, every joint [deg]
TOOL_POINT = [0.05, 0.03, 0.1, 0.0, 0.0, 0.0]
N_TRAIN, N_TEST = 100, 200
MATTERS = 1.05  # OLS held-out RMS this much above EIV's: EIV matters


def study_chain():
    from kinecal.models import Chain, load_robot

    c0 = load_robot("ur5")
    return Chain(c0.skeleton, "placement", (1,), None, TOOL_POINT, "ur5")


@dataclass(frozen=True)
class Setup:
    """The fixed part of the study (the executor's payload names it; each worker builds it once)."""
    n_train: int = N_TRAIN
    n_test: int = N_TEST
    compile: bool = True


def _build(setup: Setup):
    """(chain, Q, Qtest, truth, free names, x_ref, true test points) from seed 0."""
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
    from kinecal.solvers import GaussNewton, solve

    chain = study_chain()
    rng = np.random.default_rng(0)
    Q = simulate.random_configurations(chain, setup.n_train, rng)
    Qtest = simulate.random_configurations(chain, setup.n_test, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    clean = simulate.measure(chain, Q, truth, "position", 0, 0)
    ref = solve(open_chain_ls(chain, clean, OpenChainOptions(sigma_pos_m=NOISE_M)), GaussNewton(compile=setup.compile))
    free = tuple(n for n, f in zip(ref.names, ref.free) if f)
    return chain, Q, Qtest, truth, free, np.asarray(ref.x), chain.points_many(Qtest, truth)[:, 0, :], clean


def setup_of(setup: Setup):
    return worker_cached(("errors_in_variables", setup), lambda key: _build(key[1]))


@dataclass(frozen=True)
class Draw:
    setup: Setup
    levels: tuple  # sigma_q [deg]


def _fit(chain, rows, free, sq_rad, x0, compile, steps=0):
    from kinecal.problems import OpenChainOptions, open_chain_ls
    from kinecal.solvers import GaussNewton, solve

    spec = open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=NOISE_M, joint_noise_rad=sq_rad,
                                                       eiv_steps=steps)).with_free(list(free)).with_x0(x0)
    return solve(spec, GaussNewton(check=False, compile=compile))


def run_draw(task: Draw, rng) -> list[dict]:
    """One Monte Carlo draw: at every sigma_q level, the sensor and joint noise, OLS and EIV fits."""
    from dataclasses import replace

    from kinecal.problems import simulate

    chain, Q, Qtest, truth, free, x_ref, P_test, clean = setup_of(task.setup)
    idx = [chain.params.index(n) for n in free]
    out = []
    for lvl in task.levels:
        sq = np.radians(lvl)
        rows = simulate.measure(chain, Q, truth, "position", NOISE_M, 0, rng)
        rows = replace(rows, q=rows.q + rng.normal(size=rows.q.shape) * sq)
        for model, jn in (("OLS", None), ("EIV", sq)):
            res = _fit(chain, rows, free, jn, x_ref, task.setup.compile)
            d = (res.x - x_ref)[idx]
            err = np.linalg.norm(chain.points_many(Qtest, res.x)[:, 0, :] - P_test, axis=1)
            row = {"sigma_q_deg": lvl, "model": model, "success": bool(res.success),
                   "holdout_rms_mm": float(np.sqrt(np.mean(err ** 2)) * 1e3)}
            row.update({f"d:{n}": float(v) for n, v in zip(free, d)})
            row.update({f"se:{n}": float(v) for n, v in zip(free, res.std_errors[idx])})
            out.append(row)
    return out


def crb(setup: Setup, sq_rad):
    """(CRB covariance of the free parameters, held-out RMS bound [mm]) of the EIV model at sigma_q (module doc)."""
    from kinecal.problems import OpenChainOptions, open_chain_ls
    from kinecal.solvers import LeastSquaresEvaluator

    chain, Q, Qtest, truth, free, x_ref, P_test, clean = setup_of(setup)
    spec = open_chain_ls(chain, clean, OpenChainOptions(sigma_pos_m=NOISE_M, joint_noise_rad=sq_rad))
    ev = LeastSquaresEvaluator(spec.residual, compile=setup.compile)
    ev.set_data(spec.q, spec.y, spec.w)
    idx = [chain.params.index(n) for n in free]
    _, J = ev.residuals_and_jacobian(x_ref)
    C = np.linalg.inv(J[:, idx].T @ J[:, idx])
    # held-out: the test points' Jacobian (unweighted position, metres) through the same residual with w = 1
    test = open_chain_ls(chain, _rows_at(chain, Qtest, x_ref), OpenChainOptions(sigma_pos_m=1.0))
    ev2 = LeastSquaresEvaluator(test.residual, compile=setup.compile)
    ev2.set_data(test.q, test.y, test.w)
    _, Jt = ev2.residuals_and_jacobian(x_ref)
    Jt = Jt[:, idx]
    ms = np.einsum("ij,jk,ik->", Jt, C, Jt) / len(Qtest)
    return C, float(np.sqrt(ms) * 1e3)


def _rows_at(chain, Q, x):
    from kinecal.problems import simulate

    return simulate.measure(chain, Q, x, "position", 0, 0)


def summarise(df, setup: Setup, levels):
    """Per level and model: MC sd / CRB (mean, min, max over the parameters), reported SE / MC sd (median),
    held-out RMS (mean over draws) and its bound."""
    free = setup_of(setup)[4]
    out = []
    for lvl in levels:
        C, hold_bound = crb(setup, np.radians(lvl) if lvl > 0 else 0.0)
        sd_crb = np.sqrt(np.diag(C))
        for model in ("OLS", "EIV"):
            t = df[(df.sigma_q_deg == lvl) & (df.model == model)]
            d = t[[f"d:{n}" for n in free]].to_numpy()
            se = t[[f"se:{n}" for n in free]].to_numpy()
            mc = np.sqrt(np.mean(d ** 2, axis=0))
            ratio = mc / sd_crb
            out.append({"sigma_q_deg": lvl, "model": model, "draws": len(t), "success": float(t.success.mean()),
                        "mc_over_crb_mean": float(np.mean(ratio)), "mc_over_crb_min": float(np.min(ratio)),
                        "mc_over_crb_max": float(np.max(ratio)),
                        "se_over_mc_median": float(np.median(np.mean(se, axis=0) / mc)),
                        "se_over_mc_min": float(np.min(np.mean(se, axis=0) / mc)),
                        "se_over_mc_max": float(np.max(np.mean(se, axis=0) / mc)),
                        "holdout_rms_mm": float(np.sqrt(np.mean(t.holdout_rms_mm ** 2))),
                        "holdout_bound_mm": hold_bound})
    return out


def bench_scaling(sizes=(1000, 3000, 10000), sq_deg=0.01, repeats=3, compile=True, log=print):
    """EIV solve times (Ipopt Gauss-Newton, the solver built once for the structure) at each number of rows, and
    the log-log slope of the best of `repeats` solves (each on new noise) against N; OLS's for reference."""
    from dataclasses import replace

    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
    from kinecal.solvers import IpoptGaussNewton, solve

    chain = study_chain()
    free = setup_of(Setup(compile=compile))[4]
    rng = np.random.default_rng(1)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    sq = np.radians(sq_deg)
    out = []
    for model, jn in (("EIV", sq), ("OLS", None)):
        for N in sizes:
            Q = simulate.random_configurations(chain, N, rng)
            times, iters, t_build = [], [], None
            for k in range(repeats + 1):
                rows = simulate.measure(chain, Q, truth, "position", NOISE_M, 0, rng)
                rows = replace(rows, q=rows.q + rng.normal(size=rows.q.shape) * sq)
                spec = open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=NOISE_M, joint_noise_rad=jn))
                spec = spec.with_free(list(free))
                t0 = time.perf_counter()
                res = solve(spec, IpoptGaussNewton(check=False, compile=compile))
                dt = time.perf_counter() - t0
                if k == 0:
                    t_build = dt  # the first call builds (and compiles) the solver of this N
                else:
                    times.append(dt)
                    iters.append(res.iterations)
            out.append({"model": model, "rows": N, "solve_s": float(min(times)), "first_call_s": float(t_build),
                        "iterations": int(np.median(iters))})
            log(f"  {model} {N:6d} rows: solve {min(times):.3f} s ({int(np.median(iters))} iterations), first call "
                f"{t_build:.2f} s")
    slopes = {}
    for model in ("EIV", "OLS"):
        t = [r for r in out if r["model"] == model]
        slopes[model] = float(np.polyfit(np.log([r["rows"] for r in t]), np.log([r["solve_s"] for r in t]), 1)[0])
    return out, slopes


def compare_steps(setup: Setup, sq_deg, draws=10, seed=7):
    """First-order (eiv_steps=0) against iterated (eiv_steps=2) elimination on the same draws: the largest
    difference of the estimates in CRB sds, and the solve times."""
    from dataclasses import replace

    from kinecal.problems import simulate

    chain, Q, Qtest, truth, free, x_ref, P_test, clean = setup_of(setup)
    idx = [chain.params.index(n) for n in free]
    C, _ = crb(setup, np.radians(sq_deg))
    sd = np.sqrt(np.diag(C))
    rng = np.random.default_rng(seed)
    diff, times = [], {0: [], 2: []}
    build = {}
    for k in range(draws):
        rows = simulate.measure(chain, Q, truth, "position", NOISE_M, 0, rng)
        rows = replace(rows, q=rows.q + rng.normal(size=rows.q.shape) * np.radians(sq_deg))
        xs = {}
        for steps in (0, 2):
            t0 = time.perf_counter()
            xs[steps] = _fit(chain, rows, free, np.radians(sq_deg), x_ref, setup.compile, steps).x
            (times[steps] if k else build.setdefault(steps, [])).append(time.perf_counter() - t0)
        diff.append(np.abs((xs[2] - xs[0])[idx]) / sd)
    return {"sigma_q_deg": sq_deg, "draws": draws, "max_diff_in_crb_sd": float(np.max(diff)),
            "solve_s_first_order": float(np.median(times[0])) if draws > 1 else None,
            "solve_s_iterated": float(np.median(times[2])) if draws > 1 else None,
            "first_call_s_first_order": build[0][0], "first_call_s_iterated": build[2][0]}


def main(out_dir, quick=False, executor="serial"):
    """The study (module docstring); the Monte Carlo draws run on `executor` (same numbers on every executor)."""
    import pandas as pd

    from .progress import map_tasks
    from .style import plt, save

    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    setup = Setup(n_train=40, n_test=50, compile=False) if quick else Setup()
    levels = (0.0, 0.002, 0.02) if quick else SIGMA_Q_DEG
    n_draws = 8 if quick else 300
    df = map_tasks(executor, run_draw, [Draw(setup, tuple(levels))] * n_draws, "errors_in_variables: draws",
                   seed=18)
    df.to_csv(os.path.join(out_dir, "draws.csv"), index=False)
    table = pd.DataFrame(summarise(df, setup, levels))
    table.to_csv(os.path.join(out_dir, "summary_table.csv"), index=False)

    def val(lvl, model, col):
        return float(table[(table.sigma_q_deg == lvl) & (table.model == model)][col].iloc[0])

    matters = next((lvl for lvl in levels if lvl > 0 and val(lvl, "OLS", "holdout_rms_mm")
                    > MATTERS * val(lvl, "EIV", "holdout_rms_mm")), None)
    eiv_ratios = [val(lv, "EIV", "mc_over_crb_mean") for lv in levels]
    share_mm = None
    if matters is not None:  # the joints' share of a position component there, against the sensor's NOISE_M
        from kinecal.problems.errors_in_variables import joint_share

        chain, Q, _, _, _, x_ref, _, _ = setup_of(setup)
        share_mm = float(np.sqrt(np.mean(joint_share(chain, "position", x_ref, Q, np.radians(matters)))) * 1e3)
    sizes = (200, 500) if quick else (1000, 3000, 10000)
    print("scaling (EIV and OLS, Ipopt Gauss-Newton):")
    bench, slopes = bench_scaling(sizes, repeats=1 if quick else 3, compile=not quick)
    steps = compare_steps(setup, levels[-1], draws=2 if quick else 10)
    # the figure: held-out error and its bound, and the honesty of the reported errors, against sigma_q
    p = plt()
    fig, (a1, a2) = p.subplots(1, 2, figsize=(10, 3.8))
    xs = [max(lv, levels[1] / 3) for lv in levels]  # sigma_q = 0 drawn at the left edge of the log axis
    for model, mk in (("OLS", "o-"), ("EIV", "s-")):
        t = table[table.model == model]
        a1.loglog(xs, t.holdout_rms_mm, mk, label=f"{model} (Monte Carlo)")
        a2.semilogx(xs, t.mc_over_crb_mean, mk, label=f"{model}: MC sd / CRB (mean over parameters)")
        a2.semilogx(xs, t.se_over_mc_median, mk[0] + ":", label=f"{model}: reported SE / MC sd (median)")
    a1.loglog(xs, table[table.model == "EIV"].holdout_bound_mm, "k--", label="Cramer-Rao bound (EIV model)")
    a1.axhline(NOISE_M * 1e3, color="0.6", lw=0.8)
    if matters is not None:
        a1.axvline(matters, color="r", lw=0.8, ls=":", label=f"EIV matters from {matters:g} deg")
    a1.set_xlabel("joint-reading noise sd sigma_q [deg] (leftmost point: 0)")
    a1.set_ylabel("held-out position RMS vs true robot [mm]")
    a1.legend()
    a2.axhspan(0.9, 1.15, color="g", alpha=0.1)
    a2.set_xlabel("joint-reading noise sd sigma_q [deg] (leftmost point: 0)")
    a2.set_ylabel("ratio")
    a2.legend()
    fig.suptitle(f"Joints taken as exact (OLS) vs errors in variables (EIV): UR5 placement model, {setup.n_train} "
                 f"position rows,\nsensor noise {NOISE_M * 1e3:g} mm per component, the same sigma_q on every joint, "
                 f"{n_draws} Monte Carlo draws")
    figs = save(fig, os.path.join(out_dir, "errors_in_variables"), pdf=not quick)
    summary = {"table": table.to_dict(orient="records"), "eiv_matters_from_sigma_q_deg": matters,
               "joint_share_rms_mm_there": share_mm,
               "eiv_mc_over_crb_range": [float(min(eiv_ratios)), float(max(eiv_ratios))],
               "eiv_within_0.9_1.15": bool(min(eiv_ratios) >= 0.9 and max(eiv_ratios) <= 1.15),
               "scaling": bench, "scaling_slope": slopes, "scaling_target_met": bool(slopes["EIV"] <= 1.1),
               "steps_comparison": steps, "noise_m": NOISE_M, "n_train": setup.n_train, "n_test": setup.n_test,
               "draws": n_draws, "figures": figs, "quick": quick, "runtime_s": time.perf_counter() - t0}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    cols = ["sigma_q_deg", "model", "holdout_rms_mm", "holdout_bound_mm", "mc_over_crb_mean", "mc_over_crb_min",
            "mc_over_crb_max", "se_over_mc_median", "se_over_mc_min", "se_over_mc_max"]
    print(table[cols].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print(f"EIV Monte Carlo / Cramer-Rao bound (mean over parameters) {min(eiv_ratios):.3f}-{max(eiv_ratios):.3f} "
          f"over sigma_q (target 0.9-1.15)")
    print(f"EIV starts to matter (OLS held-out RMS > {MATTERS:g}x EIV's) at sigma_q = "
          + (f"{matters:g} deg (the joints' share of a position component there: {share_mm:.3g} mm rms, the sensor's "
             f"{NOISE_M * 1e3:g} mm)" if matters is not None else "none of the levels"))
    print(f"scaling: log-log slope of the EIV solve time over {sizes[0]}-{sizes[-1]} rows {slopes['EIV']:.2f} "
          f"(target <= 1.1; OLS {slopes['OLS']:.2f})")
    print(f"first-order vs iterated elimination at sigma_q = {steps['sigma_q_deg']:g} deg: estimates differ by at "
          f"most {steps['max_diff_in_crb_sd']:.3g} CRB sd")
    return summary


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join("kinecal-out", "errors_in_variables"),
         executor=sys.argv[2] if len(sys.argv) > 2 else "serial")
