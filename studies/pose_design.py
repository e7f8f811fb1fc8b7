"""Study: pose-set design. Random, greedy, DETMAX-exchange and NLP-optimised pose sets on a UR5 and the 7-joint arm.

Both robots with the DH model and one measured point off the last axis (position data, noise 0.02 mm per
component). The identifiable parameters (the base set of a 300-pose random reference) are estimated; the rest stay
nominal. For each N from the smallest that identifies them up to 100 and each method:
  - the criteria of the design (D, E, A, condition number, O1..O5 on the column-scaled Jacobian, fixed scales);
  - the predicted (Cramer-Rao) held-out RMS: sqrt(mean over 200 fixed test poses of trace(G_t C G_t')), C the CRB of
    the parameters (solvers/observability.py);
  - the Monte Carlo held-out RMS: per draw a true robot (nominal + 1 mm / 1 mrad on the identifiable parameters),
    noisy measurements at the design, a Gauss-Newton calibration, and the position error of the calibrated model
    against the true robot (noise-free) at the test poses; the RMS over draws and test poses. For 'random' each
    draw uses a new random set, and the prediction is the RMS of the draws' predictions (same average);
  - the time to design.
Checks: Monte Carlo / predicted within 0.9-1.15; NLP predicted RMS >= 30% below random at equal N; the 20-pose NLP
design beats random 60-pose sets. The pose-data case (summary's ``pose_data``, pose_design_pose_data.csv; the position
results are those without it): the UR5's tool frame at TOOL_POINT measured in 6D (0.02 mm, 0.001 deg per
component), every method at N = 20, predicted vs Monte Carlo held-out position and rotation RMS (ratios within
0.9-1.15). The accuracy bars' bound (summary's ``accuracy_bound``, pose_design_bound.csv; accuracy_bound): for
position and pose data on the UR5 and N in 10..60, the least Cramer-Rao held-out RMS any N poses of a 4000-pose pool
can have (the optimal approximate I-design, c*/N), against random N and 2N poses, exchange and NLP designs. Writes
summary.json, pose_design.csv, pose_design_pose_data.csv, pose_design_bound.csv, heldout_rms.{png,pdf},
observability.{png,pdf}.

Each (robot, N, method) cell (its design and its Monte Carlo draws, from its own seeded stream) is a task of
studies/executor.py: the same numbers on every executor, a progress line on a terminal.

    python -m kinecal.studies.pose_design [OUT_DIR] [EXECUTOR]   kinecal study pose_design [--quick] [--executor SPEC]
    kinecal design --robot ur5 --model dh --poses 20 --method nlp --out DIR      (add_arguments / run)
"""
from __future__ import annotations

import json
import os
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

TOOL_POINT = [0.05, 0.03, 0.1, 0.0, 0.0, 0.0]  # the measured point, off the last axis [m, rad]
NOISE_M = 2e-5  # 0.02 mm per component
TRUE_SD_M, TRUE_SD_RAD = 1e-3, 1e-3  # the true robot's errors on the identifiable parameters
ROBOTS = (("ur5", "dh", "UR5"), ("puma7", "dh", "7-joint arm"))
METHODS = ("random", "greedy", "exchange", "nlp")
RATIO_RANGE = (0.9, 1.15)
# the pose-data (6D) case: the UR5's tool frame, position sd NOISE_M and rotation sd NOISE_RAD per component
NOISE_RAD = float(np.deg2rad(1e-3))  # 0.001 deg
POSE_CASE = ("ur5", "dh", "UR5", 20)  # robot, model, label, N
POSE_SEED_OFFSET = 104729  # the pose cells' streams differ from the position cells' of the same N and method


def chain_for(robot, model, tool=TOOL_POINT):
    from kinecal.models import Chain, load_robot

    c0 = load_robot(robot, model=model)
    if tool is None:
        return c0
    return Chain(c0.skeleton, model, (1,), None, list(tool), c0.name, c0.pin_model)


class MonteCarlo:
    """Calibrations of simulated true robots from noisy data at a design (position, or 6D pose when the context's
    measure is 'pose': rotation sd noise_m / ctx.rotation_weight [rad], the ratio the design was made for);
    held-out error at Q_test."""

    def __init__(self, ctx, Q_test, noise_m=NOISE_M, compile=True):
        from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
        from kinecal.solvers import GaussNewton

        self.ctx, self.Q_test, self.noise_m = ctx, Q_test, noise_m
        self.kind = getattr(ctx, "measure", "position")
        self.noise_rad = noise_m / ctx.rotation_weight if self.kind == "pose" else 0.0
        if self.kind == "pose":
            self.opts = OpenChainOptions(sigma_pos_m=noise_m, sigma_rot_rad=self.noise_rad, free=tuple(ctx.names))
        else:
            self.opts = OpenChainOptions(sigma_pos_m=noise_m, free=tuple(ctx.names))
        self._open, self._sim = open_chain_ls, simulate
        # compiled residuals pay off over hundreds of draws; quick runs skip the ~1 s compilation
        self.method = GaussNewton(compile=compile, check=False)
        self.failed = 0  # failed calibrations of every caller (a cell counts its own: draw_counted)
        self._lock = threading.Lock()

    def calibrate(self, Q, x_true, rng):
        """The Solution of one calibration from noisy measurements (the context's kind) of the true robot x_true
        at Q."""
        from kinecal.solvers import solve

        if self.kind == "pose":
            rows = self._sim.measure(self.ctx.chain, Q, x_true, "pose", noise_m=self.noise_m, noise_rad=self.noise_rad,
                                     rng=rng)
        else:
            rows = self._sim.measure(self.ctx.chain, Q, x_true, "position", noise_m=self.noise_m, rng=rng)
        sol = solve(self._open(self.ctx.chain, rows, self.opts), self.method)
        if not sol.success:
            with self._lock:  # the threads of a worker share this object (worker_cached)
                self.failed += 1
        return sol

    def heldout_mse(self, x, x_true) -> float:
        """Mean squared position error [m^2] of parameters x against the true robot (noise-free) at Q_test."""
        from kinecal.problems import row_errors

        pos, _ = row_errors(self.ctx.chain, x, self._sim.measure(self.ctx.chain, self.Q_test, x_true, "position"))
        return float(np.mean(pos ** 2))

    def heldout_pose_mse(self, x, x_true) -> tuple:
        """(mean squared position error [m^2], mean squared rotation angle [rad^2]) of the tool frame of
        parameters x against the true robot (noise-free) at Q_test."""
        from kinecal.problems import row_errors

        pos, rot = row_errors(self.ctx.chain, x, self._sim.measure(self.ctx.chain, self.Q_test, x_true, "pose"))
        return float(np.mean(pos ** 2)), float(np.mean(rot ** 2))

    def draw_pose(self, Q, rng) -> tuple:
        """(held-out position MSE [m^2], rotation MSE [rad^2], success) of one calibration from 6D pose data."""
        x_true = self._sim.perturbed_parameters(self.ctx.chain, TRUE_SD_M, TRUE_SD_RAD, rng, self.ctx.names)
        sol = self.calibrate(Q, x_true, rng)
        return (*self.heldout_pose_mse(sol.x, x_true), bool(sol.success))

    def draw(self, Q, rng) -> float:
        """Mean squared held-out position error [m^2] of one calibration."""
        return self.draw_counted(Q, rng)[0]

    def draw_counted(self, Q, rng) -> tuple:
        """(mean squared held-out position error [m^2], whether the calibration succeeded) of one calibration: the
        caller counts its own failures (``failed`` also holds those of other threads sharing this object)."""
        x_true = self._sim.perturbed_parameters(self.ctx.chain, TRUE_SD_M, TRUE_SD_RAD, rng, self.ctx.names)
        sol = self.calibrate(Q, x_true, rng)
        return self.heldout_mse(sol.x, x_true), bool(sol.success)


def design(ctx, method, N, rng, candidates=None, starts=4, info=None):
    """(Q, seconds) of one design method on a PoseDesign context: 'random', 'greedy', 'exchange' (candidate set:
    max(20 N, 200) random poses unless given) or 'nlp' (MultiStart from `starts` random designs). `info`, a dict,
    receives the NLP's facts under the cell's constraints (``nlp_facts``)."""
    from kinecal.problems.pose_design import PoseDesignError
    from kinecal.solvers import solve
    from kinecal.solvers.pose_search import ExchangeSelection, GreedySelection, MultiStart

    if method not in METHODS:
        raise PoseDesignError(f"unknown design method '{method}'; use one of {', '.join(METHODS)}")
    if N < ctx.min_poses:
        ctx.check(ctx.random(N, rng), f"{N} poses")
    t0 = time.perf_counter()
    if method == "random":
        return ctx.random(N, rng), time.perf_counter() - t0
    if method == "nlp":
        problem = ctx.problem(ctx.random(N, rng))
        search = MultiStart(starts=starts, rng=rng)
    else:
        C = ctx.random(max(20 * N, 200), rng) if candidates is None else ctx.as_configurations(candidates)
        problem = ctx.problem(C[:N], check=False)  # the selectors choose N of the candidates, from no start
        search = GreedySelection(C) if method == "greedy" else ExchangeSelection(C)
    sol = solve(problem, search)
    if not sol.success:
        raise PoseDesignError(sol.status)
    if info is not None and method == "nlp":
        info.update(nlp_facts(ctx, sol))
    return problem.answer(sol), time.perf_counter() - t0


def nlp_facts(ctx, sol) -> dict:
    """What the cell's constraints did in a MultiStart design (empty without constraints): per start, how many
    poses of the NLP's answer the exact check refused (``nlp_infeasible_exact``, each then repaired), the start
    chosen, and the NLP's own cell rows (problems/cell_nlp.py; None when the NLP does not see the cell)."""
    if ctx.options.constraints is None or "repaired" not in sol.extra:
        return {}
    cell = ctx.cell_constraints()
    k = sol.extra["best_start"]
    return {"cell_in_nlp": None if cell is None else {
                "rows_per_pose": cell.n, "sphere_pairs_per_pose": cell.n_spheres,
                "spheres": {b.name: len(b.centres) for b in cell.bodies.values()},
                "loosened_sphere_pairs": cell.loosened},
            "nlp_infeasible_exact": list(sol.extra["repaired"]), "best_start": k,
            "repaired": int(sol.extra["repaired"][k]) if k is not None else None,
            "nlp_status": [s.status for s in sol.extra["solutions"]]}


@dataclass(frozen=True)
class Setting:
    """What a worker needs to rebuild a robot's design context (the worker cache key)."""
    robot: str
    model: str
    n_test: int
    seed: int
    compile: bool
    measure: str = "position"  # 'pose': the design and the Monte Carlo are for 6D data (NOISE_M, NOISE_RAD)


@dataclass(frozen=True)
class Cell:
    """One (robot, N, method) cell of the study (the executor's payload): its design and Monte Carlo draws."""
    setting: Setting
    label: str
    N: int
    method: str
    draws: int
    starts: int


def build_setting(st: Setting):
    """(PoseDesign context, test poses, MonteCarlo) of a setting, built once per process."""
    from kinecal.problems.pose_design import PoseDesign, PoseDesignOptions

    if st.measure == "pose":
        opts = PoseDesignOptions(seed=st.seed, measure="pose", sigma_pos_m=NOISE_M, sigma_rot_rad=NOISE_RAD)
    else:
        opts = PoseDesignOptions(seed=st.seed)
    ctx = PoseDesign(chain_for(st.robot, st.model), opts)
    Q_test = ctx.random(st.n_test, np.random.default_rng(st.seed + 1000))
    return ctx, Q_test, MonteCarlo(ctx, Q_test, compile=st.compile)


def run_cell(cell: Cell, _rng=None) -> dict:
    """One cell's row. Its numbers come from np.random.default_rng(seed + 7919 N + method index), the study's
    stream per cell since its first version, not from the executor's generator: they depend on the payload only,
    so every executor returns them (failed_calibrations: this cell's failed Monte Carlo calibrations)."""
    from .executor import worker_cached
    from kinecal.solvers.observability import design_criteria, design_predicted_rms

    st, N, method, draws = cell.setting, cell.N, cell.method, cell.draws
    ctx, Q_test, mc = worker_cached(st, build_setting)
    failed = 0  # this cell's own: mc is shared by the worker's threads, its total counts theirs too
    rng = np.random.default_rng(st.seed + 7919 * N + METHODS.index(method))
    mse, pred2, crit, design_s = [], [], [], 0.0
    Q = None
    if method != "random":
        Q, design_s = design(ctx, method, N, rng, starts=cell.starts)
    t0 = time.perf_counter()
    for d in range(draws):
        Qd = ctx.random(N, rng) if method == "random" else Q
        if method == "random" or d == 0:
            pr = design_predicted_rms(ctx, Qd, Q_test, NOISE_M)
            c = design_criteria(ctx, Qd)
        pred2.append(pr ** 2)
        crit.append(c.as_dict())
        e, ok = mc.draw_counted(Qd, rng)
        mse.append(e)
        failed += not ok
    mc_s = time.perf_counter() - t0
    if method == "random":
        design_s = 0.0  # a random set costs nothing to design
    pred = float(np.sqrt(np.mean(pred2)))
    mcr = float(np.sqrt(np.mean(mse)))
    med = {k: float(np.median([c[k] for c in crit])) for k in crit[0] if k not in ("n_poses", "n_params")}
    return {"robot": st.robot, "label": cell.label, "model": st.model, "method": method, "N": N, "m": ctx.m,
            "predicted_rms_mm": pred * 1e3, "monte_carlo_rms_mm": mcr * 1e3, "ratio_mc_pred": mcr / pred,
            "design_s": design_s, "monte_carlo_s": mc_s, "draws": draws, **med,
            "failed_calibrations": failed}


def run_pose_cell(cell: Cell, _rng=None) -> dict:
    """One cell of the pose-data case: its design (for 6D data), Cramer-Rao held-out position and rotation RMS
    and their Monte Carlo (calibrations from simulated 6D data at the design), from the payload's own stream."""
    from .executor import worker_cached
    from kinecal.solvers.observability import design_predicted_rms, design_predicted_rotation_rms

    st, N, method, draws = cell.setting, cell.N, cell.method, cell.draws
    ctx, Q_test, mc = worker_cached(st, build_setting)
    rng = np.random.default_rng(st.seed + POSE_SEED_OFFSET + 7919 * N + METHODS.index(method))
    Q, design_s = (None, 0.0) if method == "random" else design(ctx, method, N, rng, starts=cell.starts)
    p2, r2, mp, mr, failed = [], [], [], [], 0
    t0 = time.perf_counter()
    for d in range(draws):
        Qd = ctx.random(N, rng) if method == "random" else Q
        if method == "random" or d == 0:
            pp = design_predicted_rms(ctx, Qd, Q_test, NOISE_M)
            pr = design_predicted_rotation_rms(ctx, Qd, Q_test, NOISE_M)
        p2.append(pp ** 2)
        r2.append(pr ** 2)
        e_p, e_r, ok = mc.draw_pose(Qd, rng)
        mp.append(e_p)
        mr.append(e_r)
        failed += not ok
    pred_p, pred_r = float(np.sqrt(np.mean(p2))), float(np.sqrt(np.mean(r2)))
    mc_p, mc_r = float(np.sqrt(np.mean(mp))), float(np.sqrt(np.mean(mr)))
    return {"robot": st.robot, "label": cell.label, "model": st.model, "measure": "pose", "method": method, "N": N,
            "m": ctx.m, "predicted_rms_mm": pred_p * 1e3, "monte_carlo_rms_mm": mc_p * 1e3,
            "ratio_mc_pred": mc_p / pred_p, "predicted_rot_rms_deg": float(np.degrees(pred_r)),
            "monte_carlo_rot_rms_deg": float(np.degrees(mc_r)), "ratio_rot_mc_pred": mc_r / pred_r,
            "design_s": design_s, "monte_carlo_s": time.perf_counter() - t0, "draws": draws,
            "failed_calibrations": failed}


def pose_case(draws, n_test, starts, seed, executor):
    """The pose-data case's summary: every method at N = POSE_CASE's, predicted vs Monte Carlo held-out position
    and rotation RMS, the ratio checks and the designed / random gains."""
    from .progress import map_tasks

    robot, model, label, N = POSE_CASE
    st = Setting(robot, model, n_test, seed, draws >= 100, "pose")
    cells = [Cell(st, label, N, m, draws, starts) for m in METHODS]
    rows = map_tasks(executor, run_pose_cell, cells, "pose_design: pose-data cells",
                     chunk_size=1).to_dict(orient="records")
    out = {"robot": robot, "model": model, "N": N, "noise_mm": NOISE_M * 1e3, "noise_deg": float(np.degrees(NOISE_RAD)),
           "m": int(rows[0]["m"]), "rows": rows, "ratios_outside": []}
    for r in rows:
        print(f"{label:12s} N={N:3d} {r['method']:8s} pose data: pred {r['predicted_rms_mm']:.4f} mm "
              f"{r['predicted_rot_rms_deg']:.5f} deg  MC {r['monte_carlo_rms_mm']:.4f} mm "
              f"{r['monte_carlo_rot_rms_deg']:.5f} deg  ratios {r['ratio_mc_pred']:.3f} {r['ratio_rot_mc_pred']:.3f}")
        for k in ("ratio_mc_pred", "ratio_rot_mc_pred"):
            if not RATIO_RANGE[0] <= r[k] <= RATIO_RANGE[1]:
                out["ratios_outside"].append({"method": r["method"], "which": k, "ratio": float(r[k])})
    by = {r["method"]: r for r in rows}
    out["gain_random_over_nlp_position"] = by["random"]["predicted_rms_mm"] / by["nlp"]["predicted_rms_mm"]
    out["gain_random_over_nlp_rotation"] = by["random"]["predicted_rot_rms_deg"] / by["nlp"]["predicted_rot_rms_deg"]
    out["all_ratios_within"] = not out["ratios_outside"]
    return out


def robot_cells(robot, model, label, ns, designed_ns, draws, n_test, starts, seed):
    """(cells of one robot in the study's order, its Setting, its context)."""
    from .executor import worker_cached

    st = Setting(robot, model, n_test, seed, draws >= 100)  # compiled residuals pay off over hundreds of draws
    ctx = worker_cached(st, build_setting)[0]  # the serial executor reuses it
    ns = sorted({ctx.min_poses if n == "min" else int(n) for n in ns})
    designed_ns = sorted({ctx.min_poses if n == "min" else int(n) for n in designed_ns})
    cells = [Cell(st, label, N, method, draws, starts) for N in ns for method in METHODS
             if method == "random" or N in designed_ns]
    return cells, st, ctx


def _log_row(row, log=print):
    log(f"{row['label']:12s} N={row['N']:3d} {row['method']:8s} pred {row['predicted_rms_mm']:.4f} mm  MC "
        f"{row['monte_carlo_rms_mm']:.4f} mm  ratio {row['ratio_mc_pred']:.3f}  logdet {row['log_det']:.1f}  "
        f"cond {row['condition_number']:.1f}  design {row['design_s']:.2f} s")


def _figures(df, out_dir):
    from .style import plt, save

    p = plt()
    labels = list(dict.fromkeys(df["label"]))
    colors = {"random": "#999999", "greedy": "#2ca02c", "exchange": "#ff7f0e", "nlp": "#1f77b4"}
    fig, axes = p.subplots(1, len(labels), figsize=(5 * len(labels), 3.6), squeeze=False)
    for ax, lab in zip(axes[0], labels):
        d = df[df["label"] == lab]
        for m in METHODS:
            dm = d[d["method"] == m].sort_values("N")
            if dm.empty:
                continue
            ax.plot(dm["N"], dm["predicted_rms_mm"], "-", color=colors[m], label=f"{m} (Cramer-Rao)")
            ax.plot(dm["N"], dm["monte_carlo_rms_mm"], "o", color=colors[m], ms=4, mfc="none",
                    label=f"{m} (Monte Carlo)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("number of measured poses N")
        ax.set_ylabel("held-out position RMS [mm]")
        ax.set_title(f"{lab}, DH, position, noise 0.02 mm: held-out RMS after calibration")
        ax.legend(ncol=2)
    paths = save(fig, os.path.join(out_dir, "heldout_rms"))
    idx = ["O1", "O2", "O3", "O4", "O5"]
    fig, axes = p.subplots(len(labels), 5, figsize=(16, 3.0 * len(labels)), squeeze=False)
    for r, lab in enumerate(labels):
        d = df[df["label"] == lab]
        for c, o in enumerate(idx):
            ax = axes[r][c]
            for m in METHODS:
                dm = d[d["method"] == m].sort_values("N")
                if not dm.empty:
                    ax.plot(dm["N"], dm[o], "o-", color=colors[m], ms=3, label=m)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("number of measured poses N")
            ax.set_ylabel(f"{o} (column-scaled, dimensionless)")
            ax.set_title(f"{lab}: {o} against N")
            if c == 0:
                ax.legend()
    paths += save(fig, os.path.join(out_dir, "observability"))
    return paths


def _checks(df):
    out = {"ratio_range": list(RATIO_RANGE), "ratios_outside": [], "nlp_vs_random": [], "nlp20_vs_random60": []}
    for _, r in df.iterrows():
        if not RATIO_RANGE[0] <= r["ratio_mc_pred"] <= RATIO_RANGE[1]:
            out["ratios_outside"].append({"robot": r["robot"], "method": r["method"], "N": int(r["N"]),
                                          "ratio": float(r["ratio_mc_pred"])})
    for robot in dict.fromkeys(df["robot"]):
        d = df[df["robot"] == robot]
        for N in sorted(set(d[d["method"] == "nlp"]["N"])):
            rn = d[(d["method"] == "nlp") & (d["N"] == N)].iloc[0]
            rr = d[(d["method"] == "random") & (d["N"] == N)].iloc[0]
            red = 1 - rn["predicted_rms_mm"] / rr["predicted_rms_mm"]
            out["nlp_vs_random"].append({"robot": robot, "N": int(N), "reduction_predicted": float(red),
                                         "reduction_monte_carlo": float(1 - rn["monte_carlo_rms_mm"]
                                                                        / rr["monte_carlo_rms_mm"]),
                                         "meets_30pct": bool(red >= 0.3)})
        a, b = d[(d["method"] == "nlp") & (d["N"] == 20)], d[(d["method"] == "random") & (d["N"] == 60)]
        if len(a) and len(b):
            out["nlp20_vs_random60"].append({"robot": robot, "nlp20_predicted_mm": float(a.iloc[0]["predicted_rms_mm"]),
                                             "random60_predicted_mm": float(b.iloc[0]["predicted_rms_mm"]),
                                             "nlp20_mc_mm": float(a.iloc[0]["monte_carlo_rms_mm"]),
                                             "random60_mc_mm": float(b.iloc[0]["monte_carlo_rms_mm"]),
                                             "nlp20_beats": bool(a.iloc[0]["predicted_rms_mm"]
                                                                 < b.iloc[0]["predicted_rms_mm"])})
    out["all_ratios_within"] = not out["ratios_outside"]
    return out


def main(out_dir, quick=False, seed=0, executor="serial"):
    """The study; its (robot, N, method) cells run on `executor` (spec string, Executor or dask Client: the same
    numbers on every one)."""
    import pandas as pd

    os.makedirs(out_dir, exist_ok=True)
    t0 = time.perf_counter()
    if quick:
        ns, designed, draws, n_test, starts = [20, 60], [20], 15, 60, 1
    else:
        ns, designed, draws, n_test, starts = ["min", 12, 20, 30, 60, 100], ["min", 12, 20, 30, 60, 100], 200, 200, 4
    rows, info = [], {}
    cells, robots = [], []
    for robot, model, label in ROBOTS:  # every robot's cells in one map: the long NLP designs balance out
        c, st, ctx = robot_cells(robot, model, label, ns, designed, draws, n_test, starts, seed)
        cells += c
        robots.append((robot, ctx))
    from .progress import map_tasks

    cell_rows = map_tasks(executor, run_cell, cells, "pose_design: cells", chunk_size=1).to_dict(orient="records")
    for robot, ctx in robots:
        failed = 0
        for r in cell_rows:
            if r["robot"] == robot:
                failed += int(r.pop("failed_calibrations"))
                rows.append(r)
                _log_row(r)
        info[robot] = {"identifiable": list(ctx.names), "m": ctx.m, "min_poses": ctx.min_poses,
                       "failed_calibrations": failed}
    df = pd.DataFrame(rows)
    df.to_csv(os.path.join(out_dir, "pose_design.csv"), index=False)
    figures = _figures(df, out_dir)
    checks = _checks(df)
    results = {}
    for _, r in df.iterrows():
        results.setdefault(r["robot"], {}).setdefault(r["method"], {})[str(int(r["N"]))] = {
            "predicted_rms_mm": float(r["predicted_rms_mm"]), "monte_carlo_rms_mm": float(r["monte_carlo_rms_mm"]),
            "design_s": float(r["design_s"]), "ratio_mc_pred": float(r["ratio_mc_pred"]),
            **{k: float(r[k]) for k in ("log_det", "min_singular", "trace_inverse", "condition_number",
                                         "O1", "O2", "O3", "O4", "O5")}}
    summary = {"study": "pose_design", "quick": quick, "noise_mm": NOISE_M * 1e3, "draws": draws, "test_poses": n_test,
               "nlp_starts": starts, "true_sd_mm": TRUE_SD_M * 1e3, "true_sd_mrad": TRUE_SD_RAD * 1e3,
               "robots": info, "results": results, "checks": checks, "figures": figures}
    # the pose-data (6D) case, apart from the position results (which it leaves as they were)
    summary["pose_data"] = pose_case(draws, n_test, starts, seed, executor)
    pd.DataFrame(summary["pose_data"]["rows"]).to_csv(os.path.join(out_dir, "pose_design_pose_data.csv"), index=False)
    # the accuracy bars' bound (issue 21 item 5): full table in the full mode, a tiny one in the quick mode
    bound_kw = dict(ns=(10, 20), pool=300, draws=5, n_test=n_test) if quick else dict(nlp_ns=BOUND_NS)
    summary["accuracy_bound"] = {m: accuracy_bound(m, seed=seed, **bound_kw) for m in ("position", "pose")}
    pd.DataFrame([{"measure": m, **{k: v for k, v in r.items() if k != "criteria"}}
                  for m, b in summary["accuracy_bound"].items() for r in b["rows"]]).to_csv(
        os.path.join(out_dir, "pose_design_bound.csv"), index=False)
    summary["elapsed_s"] = time.perf_counter() - t0
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=1, default=float)
    print(df[["label", "method", "N", "predicted_rms_mm", "monte_carlo_rms_mm", "ratio_mc_pred", "log_det",
              "condition_number", "design_s"]].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print(json.dumps(checks, indent=1))
    return summary


# -- CLI: kinecal design ------------------------------------------------------------------------------------------
def add_arguments(parser):
    parser.add_argument("--robot", default="ur5", help="example-robot-data name, URDF path, DH .csv, puma7, ...")
    parser.add_argument("--model", default="dh", help="model structure (dh, mdh, placement, poe, ...)")
    parser.add_argument("--poses", type=int, required=True, help="number of poses N to measure")
    parser.add_argument("--method", choices=METHODS, default="nlp")
    parser.add_argument("--out", required=True, help="output folder: poses.csv and design.json")
    parser.add_argument("--noise-mm", type=float, default=0.02, help="measurement noise sd per component [mm]")
    parser.add_argument("--noise-deg", type=float, default=1e-3,
                        help="rotation measurement noise sd per component [deg], for --measure pose [0.001]")
    parser.add_argument("--tool-mm", default=None,
                        help="measured point in the flange frame 'x,y,z' [mm] (default: the robot's tool frame)")
    parser.add_argument("--criterion", choices=("D", "A"), default="D")
    parser.add_argument("--starts", type=int, default=4, help="NLP starts")
    parser.add_argument("--candidates", type=int, default=None, help="candidate poses for greedy/exchange (20 N)")
    parser.add_argument("--workspace-lo-mm", default=None, help="workspace box lower corner 'x,y,z' [mm]")
    parser.add_argument("--workspace-hi-mm", default=None, help="workspace box upper corner 'x,y,z' [mm]")
    parser.add_argument("--test-poses", type=int, default=200, help="random test poses for the predicted RMS")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--measure", choices=("position", "pose"), default="position",
                        help="measured data the design is for: 'position' of the point (--tool-mm) or 6D 'pose' of "
                             "the tool frame (rotation rows weighted by --noise-mm / --noise-deg) [position]")
    cell = parser.add_argument_group("the cell: collision-free and visible poses (problems/pose_constraints.py)")
    cell.add_argument("--collision", action="store_true",
                      help="only self-collision-free poses (the URDF's collision geometry; adjacent links and the "
                           "SRDF's disabled pairs excluded), and free of the --environment obstacles")
    cell.add_argument("--environment", default=None, metavar="CELL.toml",
                      help="obstacles (boxes, spheres, a table plane) in the URDF's world frame; with --collision")
    cell.add_argument("--srdf", default=None, metavar="FILE",
                      help="SRDF whose disable_collisions pairs are not checked (default: the robot's own, if any)")
    cell.add_argument("--clearance", type=float, default=None, metavar="MM",
                      help="minimum distance between checked bodies [mm] (default: the environment file's, else 0)")
    cell.add_argument("--package-dir", action="append", default=[], metavar="PKG=DIR",
                      help="folder of the ROS package PKG, for package://PKG/... meshes of a URDF and $(find PKG) "
                           "of a .xacro --robot (repeatable)")
    cell.add_argument("--tool-radius", type=float, default=None, metavar="MM",
                      help="radius of the tool in the collision check: a capsule from the flange to the measured "
                           "point (--tool-mm) [mm] (default 10); with --collision")
    cell.add_argument("--sensor", default=None, metavar="SENSOR.toml",
                      help="camera or tracker: only poses where it sees the measured point")
    cell.add_argument("--no-cell-nlp", action="store_true",
                      help="the NLP does not see the cell's constraints (by default their smooth "
                           "approximation, problems/cell_nlp.py); its refused poses are all repaired afterwards")
    cell.add_argument("--joint-speed", default="30", metavar="DEG_PER_S",
                      help="joint speed(s) for the measuring order and time: one value or one per joint "
                           "[deg/s; mm/s for prismatic joints]")
    cell.add_argument("--dwell", type=float, default=2.0, metavar="S",
                      help="settle and measure time per pose [s], for the estimated measuring time")
    return parser


def _mm3(s, what):
    from kinecal.problems.pose_design import PoseDesignError

    if s is None:
        return None
    try:
        v = [float(t) / 1e3 for t in s.split(",")]
    except ValueError:
        raise PoseDesignError(f"{what}: expected 'x,y,z' in mm, got '{s}'") from None
    if len(v) != 3:
        raise PoseDesignError(f"{what}: expected 3 values 'x,y,z' in mm, got {len(v)}")
    if not np.all(np.isfinite(v)):
        raise PoseDesignError(f"{what}: '{s}' has a value that is not a finite number")
    return tuple(v)


def _check_args(args):
    """The numbers of `kinecal design` in their ranges, and --out usable, before any work (PoseDesignError)."""
    import math

    from kinecal.problems.pose_design import PoseDesignError

    for flag, v in (("--poses", args.poses), ("--starts", args.starts), ("--test-poses", args.test_poses)):
        if v < 1:
            raise PoseDesignError(f"{flag} {v}: must be at least 1")
    if args.candidates is not None and args.candidates < args.poses:
        raise PoseDesignError(f"--candidates {args.candidates}: the search chooses --poses {args.poses} of them, "
                              f"so it needs at least {args.poses}")
    if not (math.isfinite(args.noise_mm) and args.noise_mm > 0):
        raise PoseDesignError(f"--noise-mm {args.noise_mm}: the measurement noise sd must be positive and finite")
    noise_deg = getattr(args, "noise_deg", 1e-3)
    if getattr(args, "measure", "position") == "pose" and not (math.isfinite(noise_deg) and noise_deg > 0):
        raise PoseDesignError(f"--noise-deg {noise_deg}: the rotation noise sd must be positive and finite")
    clearance = getattr(args, "clearance", None)
    if clearance is not None and not (math.isfinite(clearance) and clearance >= 0):
        raise PoseDesignError(f"--clearance {clearance}: the minimum clearance must be a non-negative number of mm")
    dwell = getattr(args, "dwell", 0.0)
    if not (math.isfinite(dwell) and dwell >= 0):
        raise PoseDesignError(f"--dwell {dwell}: the time per pose must be a non-negative number of seconds")
    from .cli import check_output_dir

    check_output_dir(args.out)


def _joint_speeds(text, chain):
    """--joint-speed 'v' or 'v1,...,vn' [deg/s, mm/s for prismatic joints] as rad/s (m/s) per joint."""
    from kinecal.problems.pose_design import PoseDesignError

    try:
        v = np.array([float(t) for t in str(text).split(",")])
    except ValueError:
        raise PoseDesignError(f"--joint-speed '{text}': expected one number or one per joint, in deg/s") from None
    n = chain.n_joints
    if len(v) not in (1, n):
        raise PoseDesignError(f"--joint-speed '{text}': {len(v)} values for {n} joints "
                              f"({', '.join(chain.joint_names)}); give one or {n}")
    if not np.all(np.isfinite(v) & (v > 0)):
        raise PoseDesignError(f"--joint-speed '{text}': speeds must be positive and finite")
    v = np.broadcast_to(v, (n,)).astype(float)
    return np.array([s / 1e3 if j.kind == "P" else np.deg2rad(s) for s, j in zip(v, chain.skeleton.joints)])


RANDOM_BASELINE_DRAWS = 10  # random designs under the same constraints, the comparison in design.json
PATH_STEP_DEG = 2.0  # the moves of the measuring order are collision-checked at samples this far apart per joint


class DesignWarning(UserWarning):
    """A designed measuring order that a robot cannot follow as it is (a move through a collision)."""


def run(args) -> int:
    import pandas as pd

    from kinecal.problems.pose_constraints import cell_constraints, parse_package_dirs
    from kinecal.problems.pose_design import PoseDesign, PoseDesignError, PoseDesignOptions
    from kinecal.solvers.observability import design_criteria, design_predicted_rms, design_predicted_rotation_rms
    from kinecal.solvers.pose_search import joint_tour

    _check_args(args)
    tool = _mm3(args.tool_mm, "--tool-mm")
    packages = parse_package_dirs(getattr(args, "package_dir", ()))
    robot = str(args.robot)
    if robot.endswith(".xacro"):  # expanded once: its $(find PKG) and the URDF's package:// meshes use one PKG=DIR
        from kinecal.models.xacro_input import urdf_from_xacro

        robot = urdf_from_xacro(robot, None, packages)
    chain = chain_for(robot, args.model, None if tool is None else list(tool) + [0.0, 0.0, 0.0])
    speeds = _joint_speeds(getattr(args, "joint_speed", "30"), chain)
    measure, noise_deg = getattr(args, "measure", "position"), getattr(args, "noise_deg", 1e-3)
    constraints = cell_constraints(
        chain, robot, collision=getattr(args, "collision", False), environment=getattr(args, "environment", None),
        sensor=getattr(args, "sensor", None), clearance_mm=getattr(args, "clearance", None),
        srdf=getattr(args, "srdf", None), package_dirs=packages, tool_radius_mm=getattr(args, "tool_radius", None))
    ctx = PoseDesign(chain, PoseDesignOptions(criterion=args.criterion, seed=args.seed,
                                              workspace_lo_m=_mm3(args.workspace_lo_mm, "--workspace-lo-mm"),
                                              workspace_hi_m=_mm3(args.workspace_hi_mm, "--workspace-hi-mm"),
                                              constraints=constraints, measure=measure,
                                              nlp_constraints=not getattr(args, "no_cell_nlp", False),
                                              sigma_pos_m=args.noise_mm / 1e3, sigma_rot_rad=np.deg2rad(noise_deg)))
    rng = np.random.default_rng(args.seed)
    cand = ctx.random(args.candidates, rng) if args.candidates is not None else None
    facts = {}
    Q, design_s = design(ctx, args.method, args.poses, rng, candidates=cand, starts=args.starts, info=facts)
    ctx.check(Q, f"the {args.method} design")
    ok = ctx.feasible(Q)
    if not ok.all():  # the searches only return allowed poses: this is the exact check on what is written
        raise PoseDesignError(f"the {args.method} design has {int((~ok).sum())} pose(s) the cell does not allow")
    Q_test = ctx.random(args.test_poses, np.random.default_rng(args.seed + 1000))
    pred = design_predicted_rms(ctx, Q, Q_test, args.noise_mm / 1e3)
    crit = design_criteria(ctx, Q)
    # the comparison: random designs of N poses under the same constraints (rejection-sampled), RMS of their
    # predictions (as in the pose_design study)
    rb = np.random.default_rng(args.seed + 2000)
    Q_random = [ctx.random(len(Q), rb) for _ in range(RANDOM_BASELINE_DRAWS)]
    pred_random = float(np.sqrt(np.mean([design_predicted_rms(ctx, Qr, Q_test, args.noise_mm / 1e3) ** 2
                                         for Qr in Q_random])))
    rot = {}
    if measure == "pose":  # the held-out rotation of the tool frame too (the random baseline from the same sets)
        pr = design_predicted_rotation_rms(ctx, Q, Q_test, args.noise_mm / 1e3)
        prr = float(np.sqrt(np.mean([design_predicted_rotation_rms(ctx, Qr, Q_test, args.noise_mm / 1e3) ** 2
                                     for Qr in Q_random])))
        rot = {"noise_deg": noise_deg, "predicted_rot_rms_deg": float(np.degrees(pr)),
               "random_predicted_rot_rms_deg": float(np.degrees(prr)), "gain_random_over_design_rot": prr / pr}
    col = None if constraints is None else constraints.collision
    step = np.deg2rad(PATH_STEP_DEG)
    tour = joint_tour(Q, speeds, None if col is None else (lambda a, b: col.path_free(a, b, step)))
    dwell = getattr(args, "dwell", 2.0)
    Qt = Q[tour.order]
    os.makedirs(args.out, exist_ok=True)
    df = pd.DataFrame(Qt, columns=chain.joint_names)
    df.insert(0, "pose", np.arange(len(Qt)))
    csv = os.path.join(args.out, "poses.csv")
    df.to_csv(csv, index=False, float_format="%.9f")
    units = ["m" if j.kind == "P" else "rad" for j in chain.skeleton.joints]
    info = {"robot": args.robot, "model": args.model, "measure": measure, "method": args.method,
            "criterion": args.criterion, "n_poses": len(Q), "joint_units": units,
            "noise_mm": args.noise_mm, "predicted_rms_mm": pred * 1e3, "test_poses": args.test_poses,
            "random_predicted_rms_mm": pred_random * 1e3, "random_draws": RANDOM_BASELINE_DRAWS,
            "gain_random_over_design": pred_random / pred, **rot,
            "design_s": design_s, "identifiable": list(ctx.names), "criteria": crit.as_dict(), "poses_csv": csv,
            "constraints": None if constraints is None else constraints.describe(), **facts,
            "order": {"method": "nearest neighbour + 2-opt, open path, move time max_j |dq_j| / speed_j",
                      "joint_speed": speeds.tolist(), "joint_speed_units": [f"{u}/s" for u in units],
                      "design_index": tour.order.tolist(), "move_time_s": tour.time_s,
                      "move_time_design_order_s": float(np.sum(np.max(np.abs(np.diff(Q, axis=0)) / speeds, axis=1))),
                      "joint_travel": dict(zip(chain.joint_names, tour.travel.tolist())),
                      "total_joint_travel": float(np.sum(tour.travel)), "dwell_s": dwell,
                      "measuring_time_s": tour.time_s + dwell * len(Q),
                      "moves_checked": col is not None, "move_check_step_deg": PATH_STEP_DEG,
                      "moves_in_collision": [[int(np.flatnonzero(tour.order == a)[0]), int(np.flatnonzero(
                          tour.order == b)[0])] for a, b in tour.blocked]}}
    with open(os.path.join(args.out, "design.json"), "w") as fh:
        json.dump(info, fh, indent=1)
    print(f"{args.method} design of {len(Q)} poses for {args.robot} ({args.model}, {ctx.m} identifiable "
          f"parameters) in {design_s:.2f} s: {csv}")
    print(f"predicted held-out position RMS {pred * 1e3:.4f} mm at noise {args.noise_mm} mm "
          f"(Cramer-Rao, {args.test_poses} random test poses; random designs of {len(Q)} poses: "
          f"{pred_random * 1e3:.4f} mm); log det {crit.log_det:.2f}, condition number {crit.condition_number:.1f}")
    if rot:
        print(f"6D pose data: predicted held-out rotation RMS {rot['predicted_rot_rms_deg']:.5f} deg at noise "
              f"{noise_deg} deg (random designs: {rot['random_predicted_rot_rms_deg']:.5f} deg)")
    if constraints is not None:
        what = [w for w, c in (("collision-free", constraints.collision), ("visible", constraints.visibility)) if c]
        print(f"every pose {' and '.join(what)} (exact check); ", end="")
    print(f"measuring order: {tour.time_s:.1f} s of moves at the given joint speeds + {dwell:g} s per pose = "
          f"{tour.time_s + dwell * len(Q):.1f} s")
    if tour.blocked:
        import warnings

        steps = ", ".join(f"{int(np.flatnonzero(tour.order == a)[0])}->{int(np.flatnonzero(tour.order == b)[0])}"
                          for a, b in tour.blocked)
        warnings.warn(DesignWarning(f"{len(tour.blocked)} move(s) of the measuring order collide on the straight "
                                    f"joint-space path (steps {steps} of poses.csv): plan those moves with via "
                                    f"points"))
    return 0


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "kinecal-out/pose_design",
         executor=sys.argv[2] if len(sys.argv) > 2 else "serial")


# -- the accuracy bars' upper bound (issue 21 item 5) -------------------------------------------------------------
BOUND_NS = (10, 20, 30, 40, 60)
BARS = {"random_over_design": 1.43}  # issue 21 item 5; the other bar: RMS_design(N) <= RMS_random(2N)


def i_optimal_weights(Ms, A, tol=1e-3, max_iter=20000):
    """Optimal approximate (continuous) I-design over a candidate pool: the weights w (w >= 0, sum 1) minimising
    phi(w) = trace(M(w)^-1 A), M(w) = sum_i w_i M_i (Ms: C x m x m per-candidate information, A: m x m, the
    reference set's information mean_t G_t'G_t).

    Multiplicative iterations w_i <- w_i (d_i / phi)^(1/2), d_i = trace(M^-1 A M^-1 M_i) = -dphi/dw_i (so that
    sum_i w_i d_i = phi); stopping rule: the Kiefer-Wolfowitz equivalence theorem (w optimal iff max_i d_i <= phi),
    here max_i d_i <= (1 + tol) phi. Returns (w, phi(w), lower, max_i d_i / phi, iterations) with
    lower = 2 phi - max_i d_i <= min_w phi (phi is convex: phi(w*) >= phi(w) - sum_i (w*_i - w_i) d_i
    >= 2 phi(w) - max_i d_i), a certified lower bound of the pool's optimum whatever the iterations reached.
    For N poses of the pool with information M_N = sum of theirs, trace(M_N^-1 A) = phi(uniform on them) / N
    >= lower / N."""
    Ms, A = np.asarray(Ms, float), np.asarray(A, float)
    w = np.full(len(Ms), 1.0 / len(Ms))
    for it in range(1, max_iter + 1):
        Minv = np.linalg.inv(np.einsum("i,ijk->jk", w, Ms))
        B = Minv @ A @ Minv
        d = np.einsum("jk,ikj->i", B, Ms)
        phi = float(np.trace(Minv @ A))
        ratio = float(d.max() / phi)
        if ratio <= 1 + tol:
            break
        w = w * np.sqrt(np.maximum(d, 0) / phi)
        w /= w.sum()
    return w, phi, 2 * phi - float(d.max()), ratio, it


def _criterion(J, A):
    """trace((J'J)^-1 A) of a design's stacked (weighted, unscaled) Jacobian J: rows x m."""
    return float(np.trace(np.linalg.solve(J.T @ J, A)))


def accuracy_bound(measure="position", ns=BOUND_NS, pool=4000, draws=50, n_test=200, seed=0, robot="ur5",
                   model="dh", tol=1e-3, nlp_ns=(), starts=1):
    """For each N: the predicted (Cramer-Rao) held-out position RMS [mm] of random N-pose designs (RMS over
    `draws` sets, the study's convention), of random 2N-pose designs, of the DETMAX exchange design over the pool,
    and the least RMS any N poses of the pool can have, sigma sqrt(c*/N), c* the certified lower bound of the
    optimal approximate I-design over `pool` allowed random poses (i_optimal_weights; A from the study's test
    poses). For N in nlp_ns also the NLP design (MultiStart, `starts`; its poses are added to the pool, so that the
    bound covers it too). Hence the bound on the gain random / design, and whether the two bars (gain >= 1.43;
    N designed at least as accurate as 2N random) are within reach. measure 'pose': 6D data (the study's pose-data
    setting), and the rotation RMS [deg] too (its own A, its own bound)."""
    from kinecal.solvers.observability import design_predicted_rms
    from kinecal.solvers.pose_search import exchange_indices, greedy_indices

    t0 = time.perf_counter()
    ctx, Q_test, _ = build_setting(Setting(robot, model, n_test, seed, False, measure))
    rng = np.random.default_rng(seed + 31337 + (measure == "pose"))
    C = ctx.random(pool, rng)
    nlp = {N: design(ctx, "nlp", N, rng, starts=starts)[0] for N in nlp_ns}
    at = {}  # the NLP designs' rows in the pool
    for N, Q in nlp.items():
        at[N] = np.arange(len(C), len(C) + N)
        C = np.vstack([C, Q])
    J = ctx.jacobians(C)  # C x rows x m, rotation rows weighted by rotation_weight (unscaled parameters)
    Gt = ctx.jacobians(Q_test)
    # scale the columns for conditioning: trace(M^-1 A) is unchanged when M and A are scaled alike
    Js, Gs = J / ctx.scale, Gt / ctx.scale
    Ms = np.einsum("cri,crj->cij", Js, Js)
    As = {"position": np.einsum("tri,trj->ij", Gs[:, :3], Gs[:, :3]) / len(Q_test)}
    if measure == "pose":
        Gr = Gs[:, 3:6] / ctx.rotation_weight  # [rad per unit]: with sigma_pos its RMS is in rad
        As["rotation"] = np.einsum("tri,trj->ij", Gr, Gr) / len(Q_test)
    units = {"position": (NOISE_M * 1e3, "mm"), "rotation": (float(np.degrees(NOISE_M)), "deg")}
    out = {"measure": measure, "robot": robot, "model": model, "pool": len(C), "draws": draws, "m": ctx.m,
           "noise_mm": NOISE_M * 1e3, "rows": []}
    # the greedy and exchange designs depend on the pool, not on the criterion's test matrix A: one search per N
    selected = {}
    for N in ns:
        gi = greedy_indices(Js, N)
        selected[N] = (gi, exchange_indices(Js, gi)[0])
    for what, A in As.items():
        w, phi, lower, ratio, its = i_optimal_weights(Ms, A, tol=tol)
        out[f"{what}_c_star"] = {"phi": phi, "lower": lower, "kw_ratio": ratio, "iterations": its,
                                 "support": int(np.sum(w > 1e-4 / len(w)))}
        f, unit = units[what]
        for N in ns:
            rms = lambda c: f * float(np.sqrt(c))  # noqa: E731
            rr = np.random.default_rng(seed + 7919 * N + (measure == "pose"))
            rand = [np.mean([_criterion(Js[rr.choice(pool, n, replace=False)].reshape(-1, ctx.m), A)
                             for _ in range(draws)]) for n in (N, 2 * N)]
            gi, ei = selected[N]
            c_greedy, c_exch = (_criterion(Js[i].reshape(-1, ctx.m), A) for i in (gi, ei))
            bound = rms(lower / N)
            row = {"what": what, "unit": unit, "N": N, "random_N": rms(rand[0]), "random_2N": rms(rand[1]),
                   "greedy": rms(c_greedy), "exchange": rms(c_exch), "best_possible": bound,
                   "gain_exchange": rms(rand[0]) / rms(c_exch), "gain_bound": rms(rand[0]) / bound,
                   "meets_1_43_possible": bool(rms(rand[0]) / bound >= BARS["random_over_design"]),
                   "design_N_vs_random_2N_possible": bool(bound <= rms(rand[1])),
                   "exchange_vs_random_2N": bool(rms(c_exch) <= rms(rand[1])),
                   "criteria": {"greedy": c_greedy, "exchange": c_exch, "c_star_over_N": lower / N}}
            if N in nlp:
                c_nlp = _criterion(Js[at[N]].reshape(-1, ctx.m), A)
                row.update(nlp=rms(c_nlp), gain_nlp=rms(rand[0]) / rms(c_nlp),
                           nlp_vs_random_2N=bool(rms(c_nlp) <= rms(rand[1])))
                row["criteria"]["nlp"] = c_nlp
            out["rows"].append(row)
            print(f"bound {measure:8s} {what:8s} N={N:3d} random {row['random_N']:.4g} random2N "
                  f"{row['random_2N']:.4g} exchange {row['exchange']:.4g} best {bound:.4g} {unit}: gain exchange "
                  f"{row['gain_exchange']:.3f}, bound {row['gain_bound']:.3f}")
    # design_predicted_rms is the study's prediction: the pool's own formula must agree with it
    Q10 = C[:max(10, ctx.min_poses)]
    out["check_prediction_mm"] = [design_predicted_rms(ctx, Q10, Q_test, NOISE_M) * 1e3,
                                  NOISE_M * 1e3 * float(np.sqrt(_criterion(Js[:len(Q10)].reshape(-1, ctx.m),
                                                                            As["position"])))]
    out["elapsed_s"] = time.perf_counter() - t0
    return out
