"""Study: robust losses against gross outliers (simulated), and the rows they flag in the real TIAGo file.

Simulated: UR5, full placement model, position data of a point 50/30/100 mm off the flange, 60 training poses,
noise 0.02 mm per component; a fraction (0, 5, 10, 20 %) of the rows gets a gross error of 5-50 mm in a random
direction. Each loss (l2, huber, cauchy with their 95 %-efficiency constants in noise sd, trim:0.2) is fitted with
the same built solver; held-out RMS = position error of the calibrated model against the true robot (noise-free)
over 200 test poses, i.e. the accuracy a user gets. The claim checked: robust losses stay within 20 % of the
outlier-free error up to 10 % outliers, L2 does not.
Real: the TIAGo file with the default pipeline of ``kinecal calibrate`` and each loss: the down-weighted rows.
The simulated seeds are tasks of studies/executor.py (one per seed, each drawing from its own
np.random.default_rng(seed)): the same numbers on every executor, a progress line on a terminal.

    python -m kinecal.studies.robustness [OUT_DIR] [EXECUTOR]   kinecal study robustness [--quick] [--executor SPEC]
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from .executor import worker_cached

LOSSES = ("l2", "huber", "cauchy", "trim:0.2")
FRACTIONS = (0.0, 0.05, 0.10, 0.20)
NOISE_M = 2e-5
TOOL_POINT = [0.05, 0.03, 0.1, 0.0, 0.0, 0.0]


def simulate_case(chain, free, truth, Q, Qtest, frac, rng):
    """Rows with outliers, and per loss: held-out RMS [mm], parameter error, flagged rows (recall, false alarms)."""
    from kinecal.problems import OpenChainOptions, open_chain_ls, parse_loss, simulate
    from kinecal.solvers import GaussNewton, solve

    rows = simulate.measure(chain, Q, truth, "position", NOISE_M, 0, rng)
    n_out = int(round(frac * len(Q)))
    bad = rng.choice(len(Q), n_out, replace=False) if n_out else np.array([], int)
    y = rows.y.copy()
    for i in bad:
        d = rng.normal(size=3)
        y[i] += d / np.linalg.norm(d) * rng.uniform(5e-3, 50e-3)
    from dataclasses import replace

    rows = replace(rows, y=y)
    spec = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=NOISE_M))
    P_true = chain.points_many(Qtest, truth)
    out = {}
    for name in LOSSES:
        res = solve(spec.with_loss(parse_loss(name)), GaussNewton(check=False))
        w = np.ones(len(Q)) if res.row_weights is None else res.row_weights
        err = np.linalg.norm(chain.points_many(Qtest, res.x) - P_true, axis=2)
        flagged = set(np.flatnonzero(w < 0.5).tolist())
        out[name] = {"holdout_rms_mm": float(np.sqrt(np.mean(err ** 2)) * 1e3),
                     "param_error": float(np.linalg.norm((res.x - truth)[res.free])),
                     "success": bool(res.success), "outliers": int(n_out),
                     "flagged_true": len(flagged & set(bad.tolist())),
                     "flagged_false": len(flagged - set(bad.tolist()))}
    return out


def real_tiago(log=print):
    """Rows flagged in the TIAGo file by each robust loss (all 34 rows, prior sd 3 mm / 3 mrad, no CV), through
    the calibrate job (kinecal.studies.calibrate)."""
    from .calibration import calibrate

    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "real", "tiago")
    out = {}
    for loss in LOSSES[1:]:
        cal = calibrate(robot=os.path.join(here, "tiago_48_schunk.urdf"), base_frame="universe",
                        tool_frame="wrist_ft_tool_link", measure="position",
                        data=os.path.join(here, "tiago_qualisys_34.csv"), loss=loss, prior_mm=3.0,
                        prior_deg=float(np.degrees(3e-3)))
        w, rows = cal.solution.row_weights, cal.train
        out[loss] = {"flagged_rows": [{"row": int(rows.index[i]), "weight": round(float(w[i]), 3)}
                                      for i in np.argsort(w) if w[i] < 0.5]}
        log(f"  TIAGo, {loss}: flagged " + (", ".join(f"{f['row']} ({f['weight']})" for f in out[loss]["flagged_rows"])
                                           or "none"))
    return out


def study_chain():
    """The study's chain: UR5, full placement model, one measured point TOOL_POINT off the flange."""
    from kinecal.models import Chain, load_robot

    c0 = load_robot("ur5")
    return Chain(c0.skeleton, "placement", (1,), None, TOOL_POINT, "ur5")


CHAIN_KEY = ("robustness", "ur5", "placement", tuple(TOOL_POINT))  # the worker cache key of study_chain()


def _chain(_key):
    return study_chain()


@dataclass(frozen=True)
class SeedTask:
    """One simulated seed: its poses, true robot, and every outlier fraction x loss (the executor's payload)."""
    seed: int
    fractions: tuple
    free: tuple  # the parameters estimated (identifiable from seed 0's poses)


def seed_poses(chain, rng):
    """(training poses, test poses, true parameters), drawn in this order from the seed's stream."""
    from kinecal.problems import simulate

    Q = simulate.random_configurations(chain, 60, rng)
    Qtest = simulate.random_configurations(chain, 200, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    return Q, Qtest, truth


def estimated_parameters(chain, seed=0) -> tuple:
    """The parameters estimated in every seed: those identifiable from the first seed's training poses."""
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
    from kinecal.solvers import check_identifiability

    Q0, _, _ = seed_poses(chain, np.random.default_rng(seed))
    nominal = simulate.measure(chain, Q0, chain.params.nominal, "position", 0, 0)
    spec = open_chain_ls(chain, nominal, OpenChainOptions(sigma_pos_m=NOISE_M))
    free_mask, _, _ = check_identifiability(spec)
    return tuple(n for n, f in zip(spec.x_names, free_mask) if f)


def run_seed(task: SeedTask, _rng=None) -> list[dict]:
    """The rows of one seed. Its numbers come from np.random.default_rng(seed) (the study's stream since its first
    version), not from the executor's generator: they depend on the payload only, so every executor returns them."""
    chain = worker_cached(CHAIN_KEY, _chain)
    rng = np.random.default_rng(task.seed)
    Q, Qtest, truth = seed_poses(chain, rng)
    out = []
    for frac in task.fractions:
        for loss, r in simulate_case(chain, list(task.free), truth, Q, Qtest, frac, rng).items():
            out.append({"seed": task.seed, "outlier_fraction": frac, "loss": loss, **r})
    return out


def main(out_dir, quick=False, executor="serial"):
    """The study; the simulated seeds run on `executor` (spec string, Executor or dask Client: same numbers)."""
    import pandas as pd

    from .progress import map_tasks
    from .style import plt, save

    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    chain = worker_cached(CHAIN_KEY, _chain)
    seeds = range(2) if quick else range(10)
    fracs = (0.0, 0.10) if quick else FRACTIONS
    free = estimated_parameters(chain, seeds[0])
    df = map_tasks(executor, run_seed, [SeedTask(s, tuple(fracs), free) for s in seeds], "robustness: seeds",
                   chunk_size=1)
    df.to_csv(os.path.join(out_dir, "robustness.csv"), index=False)
    table = df.groupby(["outlier_fraction", "loss"])[["holdout_rms_mm", "param_error", "flagged_true",
                                                      "flagged_false"]].mean().reset_index()
    base = {loss: float(table[(table.outlier_fraction == 0) & (table.loss == loss)]["holdout_rms_mm"].iloc[0])
            for loss in LOSSES}
    clean = base["l2"]
    claims = {}
    for loss in LOSSES:
        worst = max(float(table[(table.outlier_fraction == f) & (table.loss == loss)]["holdout_rms_mm"].iloc[0])
                    for f in fracs if f <= 0.10)
        claims[loss] = {"worst_holdout_up_to_10pct_mm": worst, "ratio_to_outlier_free_l2": worst / clean,
                        "within_20pct": worst <= 1.2 * clean}
    real = {} if quick else real_tiago()
    p = plt()
    fig, ax = p.subplots(figsize=(6, 3.6))
    for loss in LOSSES:
        t = table[table.loss == loss]
        ax.semilogy(100 * t.outlier_fraction, t.holdout_rms_mm, "o-", label=loss)
    ax.set_xlabel("rows with a 5-50 mm gross error [%]")
    ax.set_ylabel("held-out position RMS vs true robot [mm]")
    ax.set_title(f"UR5 placement model, 60 position rows, noise 0.02 mm, {len(seeds)} seeds: loss vs outliers")
    ax.legend()
    figs = save(fig, os.path.join(out_dir, "robustness"))
    summary = {"table": table.to_dict(orient="records"), "outlier_free_l2_holdout_mm": clean, "claims": claims,
               "tiago_flagged": real, "figures": figs, "quick": quick, "runtime_s": time.perf_counter() - t0}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(table.to_string(index=False))
    for loss, c in claims.items():
        print(f"  {loss:9s} worst held-out up to 10% outliers {c['worst_holdout_up_to_10pct_mm']:.4f} mm "
              f"({c['ratio_to_outlier_free_l2']:.2f}x the outlier-free L2): {'ok' if c['within_20pct'] else 'no'}")
    return summary


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join("kinecal-out", "robustness"),
         executor=sys.argv[2] if len(sys.argv) > 2 else "serial")
