"""Benchmark: open-chain pose calibration of a UR5 (placement model, 48 parameters) with 100 / 1000 / 10000 poses
(and 10^5 in the full run: one repeat each, memory bounded by the chunk size).

Compared on the same compiled residual and Jacobian, the same data and the same free set (identifiability checked
once, untimed, then ``check=False``):
  * kinecal: Ipopt with the Gauss-Newton Hessian from the chunked evaluator (default backend);
  * scipy:   ``scipy.optimize.least_squares(method="lm")`` on the stacked residuals / Jacobian;
  * gn:      the plain damped Gauss-Newton loop on (f, J'r, J'J).
Each is ``kinecal.solvers.solve(problem, method, check=False)`` with the method IpoptGaussNewton(), ScipyLM() or
GaussNewton(); times are best of k repeats of ``Solution.solve_s`` (solve only). Build = the least-squares back end
of the problem's residual (code generation + gcc, or loading the cached shared library), built with the solver and
compiled-function caches in memory cleared: "cold" once per run with an empty $KINECAL_CACHE, waiting for the row
kernel's build (which a calibration runs in the background), "warm" per N with the disk cache filled; the column
`evaluator` says which code ran the passes (the row kernel, unless the compiler or the machine has none), and
`pass_threads` on how many threads a pass over several chunks ran (KINECAL_PASS_THREADS=1: one, to compare).
Check = ``check_identifiability(problem)``, best of k. Total = problem statement (column spec_s) + warm build +
``solve(problem)`` with its identifiability check (check_solve_s: wall clock of the call a user makes, best of k,
no evaluation cached; the check's pass over the data serves the solve's first evaluation); total_parts_s is the sum
of the separately timed parts (spec + build + check + solve, the check's pass then counted twice).
Peak memory: tracemalloc peak of Python/numpy allocations during one extra (untimed) kinecal solve, and the process
max RSS at the end of each N.

    python -m kinecal.studies.bench_open_chain     # writes kinecal-out/bench_open_chain/{summary.json,bench.csv,bench.png,bench.pdf}
"""
from __future__ import annotations

import json
import os
import resource
import tempfile
import time
import tracemalloc

import numpy as np

SIGMA_POS_M = 2e-5
SIGMA_ROT_RAD = np.radians(0.002)
AGREE_TOL = 1e-6  # max |x_kinecal - x_scipy| over all parameters [m or rad]


def _problem(chain, N, seed):
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate

    rng = np.random.default_rng(seed)
    Q = simulate.random_configurations(chain, N, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    rows = simulate.measure(chain, Q, truth, "pose", SIGMA_POS_M, SIGMA_ROT_RAD, rng)
    t0 = time.perf_counter()
    problem = open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=SIGMA_POS_M, sigma_rot_rad=SIGMA_ROT_RAD))
    return problem, truth, time.perf_counter() - t0


def _build(problem, wait=False):
    """(back end, seconds) of building the solver of `problem` with the solver and compiled-function caches in
    memory cleared (the compiled library then comes from the disk cache, or from gcc when that is empty; a row
    kernel this process has loaded stays loaded). wait: for the row kernel's build too
    (it runs in the background otherwise, and the passes run on the row interpreter until it is there: a cold
    build that did not wait would have the next timings measure the interpreter beside a compiler)."""
    from kinecal.solvers import clear_caches
    from kinecal.models import codegen as _ev
    from kinecal.solvers.methods import least_squares_backend

    clear_caches()
    _ev._COMPILED.clear()
    old = os.environ.get("KINECAL_ROW_KERNEL")
    if wait and old is None:
        os.environ["KINECAL_ROW_KERNEL"] = "wait"
    try:
        t0 = time.perf_counter()
        backend = least_squares_backend(problem)
        return backend, time.perf_counter() - t0
    finally:
        if wait and old is None:
            os.environ.pop("KINECAL_ROW_KERNEL", None)


def _path(backend) -> str:
    """Which code evaluates the passes: the row kernel, the row interpreter or CasADi's compiled map."""
    info = backend.evaluator.info
    return "row kernel" if info.get("row_kernel_lanes") else ("row interpreter" if info.get("row_interpreter")
                                                              else "casadi map")


def _best(backend, problem, method, repeats):
    """Best-of-`repeats` solve time of ``solve(problem, method, check=False)`` on the built `backend` (the one the
    solver cache hands out); returns (best_s, last Solution, evaluator passes of the last solve: full passes
    (residuals, J'r, J'J), residual-only passes (f alone, after a rejected trial point))."""
    from kinecal.solvers import solve

    ev = backend.evaluator
    best, res, passes = np.inf, None, (0, 0)
    for _ in range(repeats):
        n0, nf0 = ev.n_evals, ev.n_f_evals
        ev.clear_cache()  # no evaluation cached from a previous solve
        res = solve(problem, method, check=False)
        passes = (ev.n_evals - n0, ev.n_f_evals - nf0)
        best = min(best, res.solve_s)
    return best, res, passes


def _peak_mb(backend, problem):
    from kinecal.solvers import solve

    backend.evaluator.clear_cache()
    tracemalloc.start()
    try:
        solve(problem, check=False)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / 2 ** 20


def _maxrss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB


def _figure(df, out_dir):
    from kinecal.studies.style import plt, save

    fig = plt().figure(figsize=(6.5, 4.2))
    ax = fig.add_subplot(111)
    for col, label, m in [("kinecal_s", "kinecal (Ipopt, GN Hessian)", "o-"), ("scipy_s", "scipy least_squares (lm)", "s-"),
                          ("gn_s", "plain Gauss-Newton", "^-"), ("build_warm_s", "build, warm cache", "x--"),
                          ("total_s", "kinecal total (spec+build+checked solve)", "d:")]:
        ax.loglog(df["poses"], df[col], m, label=label)
    ax.axhline(df["build_cold_s"].dropna().iloc[0], color="k", lw=0.8, ls="--", label="build, cold cache (once)")
    ax.set_xlabel("number of measured poses N [-]")
    ax.set_ylabel("wall time [s]")
    ax.set_title("UR5 placement model (48 params), pose calibration: time vs number of poses\n"
                 "kinecal Ipopt vs scipy LM vs plain GN (same compiled residual/Jacobian, best of repeats)")
    ax.legend()
    return save(fig, os.path.join(out_dir, "bench"))


def main(out_dir, quick=False, large=True):
    """quick: 100 and 1000 poses, one repeat (tests); large: add 10^5 poses to the full run (scipy once)."""
    import pandas as pd

    from kinecal.models import load_robot
    from kinecal.solvers import GaussNewton, IpoptGaussNewton, ScipyLM, check_identifiability, solve
    from kinecal.solvers.evaluator import pass_threads

    os.makedirs(out_dir, exist_ok=True)
    Ns = (100, 1000) if quick else ((100, 1000, 10000, 100000) if large else (100, 1000, 10000))
    chain = load_robot("ur5", model="placement")

    old_cache = os.environ.get("KINECAL_CACHE")
    cold_dir = tempfile.mkdtemp(prefix="kinecal-bench-cache-")
    os.environ["KINECAL_CACHE"] = cold_dir
    rows, cold_s = [], None
    try:
        for N in Ns:
            reps = 1 if (quick or N > 10000) else 3
            problem, truth, spec_s = _problem(chain, N, seed=N)
            if cold_s is None:  # empty disk cache, empty memory cache: generate C code and compile (the kernel too)
                _, cold_s = _build(problem, wait=True)
            backend, warm_s = _build(problem)  # disk cache hit, memory cache cleared
            check_s = np.inf
            for _ in range(reps):  # best of k, as the solves
                backend.evaluator.clear_cache()
                t0 = time.perf_counter()
                free, _ident, _notices = check_identifiability(problem)
                check_s = min(check_s, time.perf_counter() - t0)
            problem2 = problem.with_free(free)

            k_s, k_res, (k_passes, k_f_passes) = _best(backend, problem2, IpoptGaussNewton(), reps)
            g_s, g_res, (g_passes, _) = _best(backend, problem2, GaussNewton(), reps)
            s_reps = reps if (N < 10000 or quick) else (2 if N == 10000 else 1)
            s_s, s_res, _ = _best(backend, problem2, ScipyLM(), s_reps)
            peak = _peak_mb(backend, problem2)
            cs_s, cs_res = np.inf, None
            for _ in range(reps):  # check + solve as one call (what users run)
                backend.evaluator.clear_cache()
                t0 = time.perf_counter()
                cs_res = solve(problem, IpoptGaussNewton())
                cs_s = min(cs_s, time.perf_counter() - t0)

            dx = float(np.max(np.abs(k_res.x - s_res.x)))
            fr = k_res.free
            err_true = float(np.max(np.abs(k_res.x[fr] - truth[fr]))) if len(truth) == len(k_res.x) else float("nan")
            rows.append(dict(
                poses=N, n_free=int(free.sum()), evaluator=_path(backend), pass_threads=pass_threads(),
                kinecal_s=k_s, scipy_s=s_s, gn_s=g_s,
                speedup_vs_scipy=s_s / k_s, build_cold_s=cold_s if N == Ns[0] else np.nan, build_warm_s=warm_s,
                spec_s=spec_s, check_s=check_s, check_solve_s=cs_s, total_s=spec_s + warm_s + cs_s,
                total_parts_s=spec_s + warm_s + check_s + k_s,
                max_abs_dx_check_solve=float(np.max(np.abs(cs_res.x - k_res.x))),
                kinecal_iter=k_res.iterations, scipy_nfev=s_res.iterations, gn_iter=g_res.iterations,
                kinecal_passes=k_passes, kinecal_f_passes=k_f_passes, gn_passes=g_passes,
                kinecal_ok=k_res.success, scipy_ok=s_res.success, gn_ok=g_res.success,
                kinecal_status=k_res.status, max_abs_dx_vs_scipy=dx,
                max_abs_dx_gn_vs_scipy=float(np.max(np.abs(g_res.x - s_res.x))),
                max_abs_err_vs_truth=err_true, peak_mem_mb=peak, maxrss_mb=_maxrss_mb(),
                repeats=reps, scipy_repeats=s_reps))
    finally:
        if old_cache is None:
            os.environ.pop("KINECAL_CACHE", None)
        else:
            os.environ["KINECAL_CACHE"] = old_cache

    df = pd.DataFrame(rows)
    df.to_csv(os.path.join(out_dir, "bench.csv"), index=False)
    by = {int(r.poses): r for r in df.itertuples()}

    def col(c):
        return {str(N): float(getattr(by[N], c)) for N in Ns}

    def ratio(c, a, b):
        return float(getattr(by[b], c) / getattr(by[a], c))

    growth = {}
    for a, b in zip(Ns[:-1], Ns[1:]):
        growth[f"solve_{a}_to_{b}"] = ratio("kinecal_s", a, b)
        growth[f"build_{a}_to_{b}"] = ratio("build_warm_s", a, b)
        growth[f"total_{a}_to_{b}"] = ratio("total_s", a, b)
        growth[f"scipy_{a}_to_{b}"] = ratio("scipy_s", a, b)
    big = 10000 if 10000 in by else Ns[-1]
    ga, gb = (1000, 10000) if 10000 in by else (Ns[-2], Ns[-1])
    agree = bool(all(r.kinecal_ok and r.scipy_ok and r.max_abs_dx_vs_scipy <= AGREE_TOL
                     and r.max_abs_dx_check_solve == 0.0 for r in df.itertuples()))  # (same iterates: bit for bit)
    summary = {
        "poses": list(Ns), "quick": bool(quick),
        "evaluator": {str(N): by[N].evaluator for N in Ns}, "pass_threads": int(df["pass_threads"].iloc[0]),
        "speedup_vs_scipy": col("speedup_vs_scipy"),
        "build_s": {str(N): {"cold": float(cold_s) if N == Ns[0] else None, "warm": float(by[N].build_warm_s)} for N in Ns},
        "build_cold_s": float(cold_s),
        "solve_s": col("kinecal_s"), "scipy_s": col("scipy_s"), "gn_s": col("gn_s"), "total_s": col("total_s"),
        "iterations": {str(N): {"kinecal": int(by[N].kinecal_iter), "scipy_nfev": int(by[N].scipy_nfev),
                                "gn": int(by[N].gn_iter)} for N in Ns},
        "peak_mem_mb": col("peak_mem_mb"), "maxrss_mb": col("maxrss_mb"),
        "max_abs_dx_vs_scipy": col("max_abs_dx_vs_scipy"),
        "growth": growth,
        "targets": {
            # in quick mode (no N=10000) the speedup and growth targets are evaluated at the largest N measured
            "speedup_at_10000_ge_3": bool(by[big].speedup_vs_scipy >= 3),
            "never_slower_at_100": bool(by[Ns[0]].kinecal_s <= by[Ns[0]].scipy_s),
            "linear_growth_le_12x": bool(ratio("kinecal_s", ga, gb) <= 1.2 * gb / ga),
            "evaluated_at": {"speedup": big, "growth": f"{ga}_to_{gb}"},
            # issue 17, targets 3 and 4 (evaluated at the largest N up to 10^4 measured)
            "check_le_solve": bool(by[big].check_s <= by[big].kinecal_s),
            "total_5x_faster_than_scipy_solve": bool(by[big].scipy_s >= 5 * by[big].total_s),
            "speedup_ge_15_at_10000": bool(by[big].speedup_vs_scipy >= 15),
            "speedup_ge_5_at_100": bool(by[Ns[0]].speedup_vs_scipy >= 5),
        },
        "check_s": col("check_s"), "check_solve_s": col("check_solve_s"), "total_parts_s": col("total_parts_s"),
        "scipy_over_total": {str(N): float(by[N].scipy_s / by[N].total_s) for N in Ns},
        "scipy_over_total_parts": {str(N): float(by[N].scipy_s / by[N].total_parts_s) for N in Ns},
        "max_abs_dx_check_solve": col("max_abs_dx_check_solve"),
        "estimates_agree": agree, "agree_tol": AGREE_TOL,
        "all_succeeded": bool(df[["kinecal_ok", "scipy_ok", "gn_ok"]].all().all()),
    }
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    _figure(df, out_dir)

    show = df[["poses", "kinecal_s", "scipy_s", "gn_s", "speedup_vs_scipy", "build_warm_s", "check_s",
               "check_solve_s", "total_s",
               "kinecal_iter", "scipy_nfev", "gn_iter", "peak_mem_mb", "maxrss_mb", "max_abs_dx_vs_scipy"]]
    print(f"build cold (codegen + gcc, once, the row kernel included): {cold_s:.2f} s; passes on "
          f"{', '.join(sorted(set(df['evaluator'])))}, {summary['pass_threads']} thread(s) for several chunks")
    print(show.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print("targets:", summary["targets"], "| estimates agree:", agree)
    print(f"at {big} poses: check {by[big].check_s:.3f} s vs solve {by[big].kinecal_s:.3f} s; scipy's solve / kinecal's "
          f"total (spec+build+solve with its check) = {by[big].scipy_s / by[big].total_s:.1f}x (parts timed apart: "
          f"{by[big].scipy_s / by[big].total_parts_s:.1f}x); speed-up {by[big].speedup_vs_scipy:.1f}x "
          f"(at {Ns[0]}: {by[Ns[0]].speedup_vs_scipy:.1f}x)")
    return summary


if __name__ == "__main__":
    main("kinecal-out/bench_open_chain")
