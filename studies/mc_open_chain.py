"""Monte Carlo of open-chain calibration of a UR5 (DH model): 6D pose vs position-only measurements.

Each draw d (random stream from SeedSequence([seed, d]), so every executor gives the same numbers):
  1. true robot = nominal DH parameters + N(0, 1 mm) on lengths, N(0, 0.1 deg) on angles (every parameter);
  2. n_poses training configurations uniform within the joint limits, n_holdout held-out ones;
  3. the same training configurations measured twice: as 6D poses (noise 0.02 mm / 0.002 deg per component)
     and as flange positions only (0.02 mm);
  4. each data set stated as an ``open_chain_ls`` problem and solved by ``kinecal.solvers.solve`` (Ipopt with the
     Gauss-Newton Hessian), with the identifiability check of that draw's data (parameters the data cannot
     determine are fixed at nominal);
  5. held-out flange position error |p(q, x_est) - p(q, x_true)| [mm] and rotation angle of R_true' R_est [deg]
     on the held-out configurations (``problems.metrics.pose_distance``), and the same for the uncalibrated
     nominal model.

Every worker loads the chain once, from the design in the task (``worker_cached``); the compiled solver of each
measurement kind is built at the worker's first solve and reused for all its draws (kinecal.solvers caches built
back ends by the problem's residual fingerprint, so a new draw's data never rebuilds it).

The full run (1000 draws) also benchmarks the executors on the same 1000 draws: wall time serial vs processes
(2 workers) vs dask LocalCluster (2 worker processes on 127.0.0.1), the speedups, the overhead fractions, and
whether the three tables are identical.

    python -m kinecal.studies.mc_open_chain [out_dir] [--executor SPEC] [--quick] [--no-benchmark]

writes summary.json, mc_open_chain_draws.csv, the figure mc_open_chain.png/pdf and out_dir/chunks/ (resume).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass

import numpy as np

from kinecal.studies.executor import add_executor_argument, clear_worker_cache, make_executor, worker_cached

D2R = np.pi / 180
SEED = 20240610


@dataclass(frozen=True)
class Design:
    """The simulation design of the study (the worker cache key): robot, model structure, poses, errors, noise."""
    robot: str = "ur5"
    model: str = "dh"
    n_poses: int = 100
    n_holdout: int = 50
    error_mm: float = 1.0
    error_deg: float = 0.1
    noise_mm: float = 0.02
    noise_deg: float = 0.002
    kinds: tuple = ("pose", "position")


@dataclass(frozen=True)
class Draw:
    design: Design
    draw: int


def _options(design: Design):
    from kinecal.problems import OpenChainOptions

    return OpenChainOptions(sigma_pos_m=design.noise_mm * 1e-3, sigma_rot_rad=design.noise_deg * D2R)


def load_chain(design: Design):
    """The design's chain, loaded in the worker from the description (nothing CasADi is pickled)."""
    from kinecal.models import load_robot

    return load_robot(design.robot, model=design.model)


def _holdout_errors(chain, Qh, x, T_true):
    """Held-out position error [mm] and rotation angle [deg] of parameters x against the true poses T_true."""
    from kinecal.problems import pose_distance

    pos, rot = pose_distance(chain.fk_many(Qh, x), T_true)
    return pos * 1e3, rot / D2R


def run_draw(task: Draw, rng) -> list[dict]:
    """One Monte Carlo draw: one row per measurement kind (see the module docstring)."""
    from kinecal.problems import open_chain_ls, simulate
    from kinecal.solvers import solve

    ds = task.design
    chain = worker_cached(ds, load_chain)
    opts = _options(ds)
    truth = simulate.perturbed_parameters(chain, ds.error_mm * 1e-3, ds.error_deg * D2R, rng)
    Q = simulate.random_configurations(chain, ds.n_poses, rng)
    Qh = simulate.random_configurations(chain, ds.n_holdout, rng)
    T_true = chain.fk_many(Qh, truth)
    dp0, dr0 = _holdout_errors(chain, Qh, chain.params.nominal, T_true)
    out = []
    for kind in ds.kinds:
        rows = simulate.measure(chain, Q, truth, kind, ds.noise_mm * 1e-3, ds.noise_deg * D2R, rng)
        sol = solve(open_chain_ls(chain, rows, opts), stats=False)  # no covariance: only the estimate is used
        dp, dr = _holdout_errors(chain, Qh, sol.x, T_true)
        out.append({"draw": task.draw, "kind": kind, "success": bool(sol.success), "iterations": int(sol.iterations),
                    "rank": int(sol.rank), "n_fixed": len(sol.unidentifiable),
                    "holdout_pos_rms_mm": float(np.sqrt(np.mean(dp ** 2))), "holdout_pos_max_mm": float(dp.max()),
                    "holdout_rot_rms_deg": float(np.sqrt(np.mean(dr ** 2))),
                    "nominal_pos_rms_mm": float(np.sqrt(np.mean(dp0 ** 2))),
                    "nominal_rot_rms_deg": float(np.sqrt(np.mean(dr0 ** 2)))})
    return out


def tasks_for(design: Design, n_draws: int) -> list[Draw]:
    return [Draw(design, d) for d in range(n_draws)]


def study_chunk_size(n_draws: int) -> int:
    """40 chunks whatever the executor, so a study started on one executor resumes on any other (the chunk
    files are keyed by chunk size). 1000 draws of ~0.1 s: 25 draws = ~2.5 s per chunk, against a scheduling
    cost of milliseconds per chunk."""
    return max(1, n_draws // 40)


def run(design: Design, n_draws: int, executor="serial", seed: int = SEED, out_dir=None, chunk_size=None):
    """(table, RunStats) of n_draws draws on `executor` (a spec string, Executor or dask Client)."""
    chunk_size = chunk_size or study_chunk_size(n_draws)
    ex = make_executor(executor)
    try:
        df = ex.map_chunks(run_draw, tasks_for(design, n_draws), chunk_size, seed=seed, out_dir=out_dir)
        return df, ex.last_run
    finally:
        if ex is not executor:
            ex.close()


def _same(a, b) -> bool:
    """Tables equal to the last bit (NaN == NaN)."""
    import pandas as pd

    try:
        pd.testing.assert_frame_equal(a, b, check_exact=True)
        return True
    except AssertionError:
        return False


def benchmark(design: Design, n_draws: int, workers: int = 2, seed: int = SEED, reference=None,
              rounds: int = 2) -> dict:
    """Wall time of the same n_draws draws on serial, processes:W and a dask LocalCluster of W processes.

    Each run starts cold (serial: this process's loaded chains and built solvers forgotten; processes: a new
    pool, so the time includes spawning the workers, their imports and their NLP builds; dask: a new cluster whose start is
    timed separately, workers start with empty caches). Chunk files go to a temporary folder (no resume).
    The machine is shared: the three executors run interleaved (serial, processes, dask, serial, ...) for
    `rounds` rounds and each keeps its fastest round (every round's time is reported), so a burst of foreign
    load does not land on one executor only."""
    from kinecal.solvers import clear_caches
    from kinecal.studies.executor import DaskExecutor, local_dask_cluster

    try:
        import distributed
    except ImportError:
        distributed = None
    runs, tables, all_rounds = {}, {}, {}
    with tempfile.TemporaryDirectory(prefix="kinecal-bench-") as tmp:
        def timed(name, k, executor, extra=None):
            load = os.getloadavg()[0]
            t0 = time.perf_counter()
            df, st = run(design, n_draws, executor, seed, os.path.join(tmp, f"{name}-{k}"))
            wall = time.perf_counter() - t0
            tables.setdefault(name, []).append(df)
            rec = {**st.as_dict(), "wall_s": wall, "map_wall_s": st.wall_s, "loadavg_1min_before": load,
                   **(extra or {})}
            rec["workers_used"] = len(rec.pop("workers"))
            all_rounds.setdefault(name, []).append(wall)
            if name not in runs or wall < runs[name]["wall_s"]:
                runs[name] = rec

        for k in range(rounds):
            clear_worker_cache()
            clear_caches()
            timed("serial", k, "serial")
            timed("processes", k, f"processes:{workers}")
            if distributed is not None:
                t0 = time.perf_counter()
                cluster = local_dask_cluster(workers)
                client = distributed.Client(cluster)
                start_s = time.perf_counter() - t0
                try:
                    timed("dask", k, DaskExecutor(client), {"cluster_start_s": start_s})
                finally:
                    client.close()
                    cluster.close()
    serial = runs["serial"]["wall_s"]
    for name, r in runs.items():
        r["speedup_vs_serial"] = serial / r["wall_s"]
        r["rounds_wall_s"] = all_rounds[name]
    ref = reference if reference is not None else tables["serial"][0]
    return {
        "n_draws": n_draws, "workers": workers, "cores_available": os.cpu_count(), "rounds": rounds,
        "runs": runs,
        "wall_s": {k: r["wall_s"] for k, r in runs.items()},
        "speedup_vs_serial": {k: r["speedup_vs_serial"] for k, r in runs.items() if k != "serial"},
        "overhead_fraction": {k: r["overhead_fraction"] for k, r in runs.items()},
        "scheduling_overhead_fraction": {k: r["scheduling_overhead_fraction"] for k, r in runs.items()},
        "identical_tables": {k: all(_same(ref, t) for t in ts) for k, ts in tables.items()},
        "target_speedup_1_6": bool(all(r["speedup_vs_serial"] >= 1.6 for k, r in runs.items() if k != "serial")),
        "dask_installed": distributed is not None,
        "note": "wall_s: fastest of the rounds of the whole study run (chunking, for processes the worker spawn, "
                "imports and NLP builds, result assembly, chunk files); dask's cluster start is cluster_start_s, "
                "not included. cpu_share > 1 in the serial run: idle BLAS threads spinning on the other core",
    }


def _figure(df, out_dir, n_draws, design):
    from kinecal.studies.style import plt, save

    fig, ax = plt().subplots(figsize=(6.5, 4.0))
    bins = np.linspace(0.0, float(df["holdout_pos_rms_mm"].quantile(0.99)) * 1e3, 60)  # shared bins; 1 % clipped
    for kind in design.kinds:
        v = df.loc[df["kind"] == kind, "holdout_pos_rms_mm"] * 1e3
        ax.hist(v, bins=bins, alpha=0.6, label=f"{kind} measurements")
    ax.set_xlabel("held-out flange position error, RMS over configurations [um]")
    ax.set_ylabel("draws [-]")
    ax.set_title(f"UR5 {design.model.upper()} calibration from {design.n_poses} poses: 6D pose vs position only\n"
                 f"{n_draws} Monte Carlo draws (errors 1 mm / 0.1 deg, noise 0.02 mm / 0.002 deg)")
    ax.legend()
    return save(fig, os.path.join(out_dir, "mc_open_chain"))


def main(out_dir, quick=False, executor="auto", benchmark_executors=None, n_draws=None):
    """The study (resumable in out_dir/chunks) on `executor`; the full run also benchmarks serial / processes /
    dask on the same draws (benchmark_executors: default True unless quick)."""
    os.makedirs(out_dir, exist_ok=True)
    design = Design(n_poses=30, n_holdout=20) if quick else Design()
    n = n_draws or (12 if quick else 1000)
    ex = make_executor(executor)
    try:
        t0 = time.perf_counter()
        df, st = run(design, n, ex, SEED, out_dir)
        wall = time.perf_counter() - t0
        used = ex.describe()
    finally:
        if ex is not executor:
            ex.close()
    df.to_csv(os.path.join(out_dir, "mc_open_chain_draws.csv"), index=False)
    by_kind = {}
    for kind, g in df.groupby("kind"):
        e = g["holdout_pos_rms_mm"]
        by_kind[kind] = {"draws": int(len(g)), "success_rate": float(g["success"].mean()),
                         "holdout_pos_rms_mm": {"mean": float(e.mean()), "sd": float(e.std()),
                                                "median": float(e.median()), "p95": float(e.quantile(0.95))},
                         "holdout_rot_rms_deg_mean": float(g["holdout_rot_rms_deg"].mean()),
                         "nominal_pos_rms_mm_mean": float(g["nominal_pos_rms_mm"].mean()),
                         "rank_median": float(g["rank"].median()), "n_fixed_median": float(g["n_fixed"].median())}
    # "problem": the simulation design (the key name of earlier summaries)
    summary = {"problem": asdict(design), "n_draws": n, "seed": SEED, "executor": used,
               "run": {**st.as_dict(), "wall_s": wall}, "by_kind": by_kind}
    summary["run"].pop("workers")
    do_bench = (not quick) if benchmark_executors is None else bool(benchmark_executors)
    if do_bench:
        summary["benchmark"] = benchmark(design, n, reference=df)
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    _figure(df, out_dir, n, design)

    print(f"{n} draws on {used}: {wall:.1f} s ({st.chunks_resumed} of {st.n_chunks} chunks resumed)")
    for kind, s in by_kind.items():
        h = s["holdout_pos_rms_mm"]
        print(f"  {kind:9s} held-out pos RMS [mm]: mean {h['mean']:.5f} sd {h['sd']:.5f} p95 {h['p95']:.5f} "
              f"| nominal {s['nominal_pos_rms_mm_mean']:.3f} | success {s['success_rate']:.3f}")
    if do_bench:
        b = summary["benchmark"]
        for k, r in b["runs"].items():
            print(f"  {k:9s} {r['wall_s']:7.2f} s  speedup {r['speedup_vs_serial']:.2f}x  overhead "
                  f"{r['overhead_fraction']:.3f}  scheduling {r['scheduling_overhead_fraction']:.4f}  cpu share "
                  f"{r['cpu_share']:.2f}  load before {r['loadavg_1min_before']:.1f}  identical "
                  f"{b['identical_tables'][k]}")
    return summary


def _cli(argv=None):
    ap = argparse.ArgumentParser(prog="python -m kinecal.studies.mc_open_chain", description=__doc__.split("\n")[0])
    ap.add_argument("out_dir", nargs="?", default="kinecal-out/mc_open_chain")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--draws", type=int, default=None, help="number of draws [1000; quick: 12]")
    ap.add_argument("--no-benchmark", action="store_true", help="skip the serial/processes/dask benchmark")
    add_executor_argument(ap)
    a = ap.parse_args(argv)
    main(a.out_dir, quick=a.quick, executor=a.executor, n_draws=a.draws,
         benchmark_executors=False if a.no_benchmark else None)
    return 0


if __name__ == "__main__":
    sys.exit(_cli())
