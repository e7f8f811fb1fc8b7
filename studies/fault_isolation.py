"""Which joint sensor has moved? `kinecal check`'s test on simulated faults: false alarms, detection, poses needed.

The robot and the reference (once per design, seed SEED): a UR5 (placement model) whose true parameters carry
errors of sd 1 mm / 0.1 deg; a reference calibration from 60 simulated 6D poses with sensor noise 0.5 mm per
position component and 0.05 deg per rotation component (a hand-eye camera; the bundled UR10 camera's rows show
1.8 mm / 0.08-0.19 deg), plain least squares (kinecal.solvers.solve), giving the estimate x_R and its
covariance Sigma_R.

One trial (random stream from (SEED, trial index): every executor gives the same numbers):
  1. the robot as it is now: x_T = x_R - L z with L L' = Sigma_R, z ~ N(0, I) (given the reference, the truth
     differs from it as the reference's estimation error does: the trial draws it, so the false-alarm rate counts
     the reference's own error, not only the new rows' noise);
  2. the fault, in the joint model theta = scale q + offset of models.joint_models: an offset jump (the sensor
     reads `size` more than before: offset = -size), a scale error (scale = 1 + size), or two joints at once;
  3. n_check new poses: readings q uniform within the limits, the robot at theta, measured with the same noise;
  4. the check of problems.sensor_check (frames refitted, every joint's offset and scale tested, alpha = 1 %
     family-wise), each candidate model fitted by one Gauss-Newton step from the reference (``linearised_fit``:
     the changes enter linearly; tests/test_check.py compares it with the full solve). Fault-free trials also
     run the naive tests on the same rows: z with the reference's noise levels taken as exact (right here,
     where they are the true noise; on the UR10 file the new rows' noise is 1.3 x the reference's estimate), z with
     the check's own residual noise (the normal law instead of t), and t without the reference's covariance.
Counted: a false alarm (any change selected without a fault), a detection (every faulted change selected), an
isolation (exactly the faulted changes selected).

    python -m kinecal.studies.fault_isolation [out_dir] [--quick] [--executor SPEC]

writes summary.json, fault_isolation_trials.csv, figures fault_isolation.png/pdf and out_dir/chunks/ (resume).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict, dataclass

import numpy as np

from kinecal.studies.executor import make_executor, worker_cached

D2R = np.pi / 180
SEED = 20261215


@dataclass(frozen=True)
class Design:
    robot: str = "ur5"
    model: str = "placement"
    n_reference: int = 60
    error_mm: float = 1.0
    error_deg: float = 0.1
    noise_mm: float = 0.5
    noise_deg: float = 0.05
    alpha: float = 0.01
    frames: str = "refit"


@dataclass(frozen=True)
class Trial:
    design: Design
    scenario: str  # 'none', 'offset', 'scale', 'two', 'poses'
    faults: tuple  # ((parameter, value in model units: offset rad, scale - 1), ...)
    size: float  # for tables: deg (offsets) or ppm (scales)
    n_check: int


def reference(design: Design) -> dict:
    """The design's chain, its true robot at the reference time, and the reference calibration (estimate,
    covariance over the estimated parameters and its square root), built once per worker."""
    from kinecal.models import load_robot
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
    from kinecal.solvers import solve

    chain = load_robot(design.robot, model=design.model)
    rng = np.random.default_rng(SEED)
    truth = simulate.perturbed_parameters(chain, design.error_mm * 1e-3, design.error_deg * D2R, rng)
    Q = simulate.random_configurations(chain, design.n_reference, rng)
    sp, sr = design.noise_mm * 1e-3, design.noise_deg * D2R
    rows = simulate.measure(chain, Q, truth, "pose", sp, sr, rng)
    sol = solve(open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=sp, sigma_rot_rad=sr)))
    if not sol.success:
        raise RuntimeError(f"the reference calibration did not converge ({sol.status})")
    names = tuple(n for n, f in zip(sol.names, sol.free) if f)
    C = np.asarray(sol.covariance, float)
    ev, V = np.linalg.eigh(C)
    return {"chain": chain, "x_ref": np.asarray(sol.x, float), "names": names, "cov": C,
            "sqrt": V * np.sqrt(np.clip(ev, 0, None)), "idx": [chain.params.index(n) for n in names],
            "sigma": (sp, sr)}


def trial_problem(task: Trial, rng):
    """Steps 1-3 of a trial: the check's problem (problems.sensor_check) of the trial's simulated rows."""
    from kinecal.problems import Rows, simulate
    from kinecal.problems.sensor_check import SensorCheckData, SensorCheckOptions, check_chain, sensor_check

    ds = task.design
    ref = worker_cached(ds, reference)
    chain = ref["chain"]
    x_true = ref["x_ref"].copy()
    x_true[ref["idx"]] -= ref["sqrt"] @ rng.normal(size=len(ref["idx"]))
    cc = check_chain(chain)
    xt = cc.params.vector(dict(zip(chain.params.names, x_true)))
    for name, value in task.faults:
        k = cc.params.index(name)
        xt[k] = (1.0 + value) if name.endswith(".scale") else value
    Q = simulate.random_configurations(chain, task.n_check, rng)
    sp, sr = ref["sigma"]
    meas = simulate.measure(cc, Q, xt, "pose", sp, sr, rng)  # the readings q, the robot at theta(q)
    rows = Rows(Q, meas.y, meas.kind, meas.mask, meas.index)
    problem = sensor_check(chain, SensorCheckData(rows, dict(zip(chain.params.names, ref["x_ref"])), sp, sr,
                                                  ref["names"], ref["cov"]),
                           SensorCheckOptions(alpha=ds.alpha, frames=ds.frames))
    return problem


def run_trial(task: Trial, rng) -> dict:
    """One trial (module docstring): its row of the table."""
    from kinecal.problems.sensor_check import isolate, linearised_fit

    from dataclasses import replace

    problem = trial_problem(task, rng)
    fit, J0 = linearised_fit(problem)
    ans = isolate(problem, fit, J0)
    naive = {}
    if not task.faults:  # the same rows through the naive tests: what the t law and the reference covariance buy
        for label, pb in (("z", replace(problem, statistic="z")),
                          ("z_residual", replace(problem, statistic="z-residual")),
                          ("t_no_ref_cov", replace(problem, s_cov=None, s_names=()))):
            naive[f"false_alarm_{label}"] = bool(isolate(pb, *linearised_fit(pb)).tests)
    selected = sorted(t.parameter for t in ans.tests)
    faulted = sorted(n for n, _ in task.faults)
    est = {t.parameter: t for t in ans.tests}
    first = faulted[0] if faulted else None
    return {"scenario": task.scenario, "size": task.size, "n_check": task.n_check,
            "faults": ";".join(faulted), "selected": ";".join(selected), "n_selected": len(selected),
            "false_alarm": bool(not faulted and selected), "detected": bool(faulted) and set(faulted) <= set(selected),
            "isolated": bool(faulted) and selected == faulted,
            "estimate": float(est[first].change) if first in est else np.nan,
            # the change's interval holds the true change (offset; scale - 1)
            "covered": bool(first in est
                            and est[first].interval[0] <= dict(task.faults)[first] <= est[first].interval[1]),
            "dof": ans.nu, "noise_scale": ans.scale, **naive}


def plan(quick: bool) -> tuple[Design, list[Trial], dict]:
    """The trials of the study (quick: a few of each scenario)."""
    ds = Design()
    n_none, n_each = (100, 8) if quick else (2000, 200)
    offsets = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5)  # deg
    scales = (10, 30, 100, 300, 1000, 3000)  # ppm
    two = (0.01, 0.02, 0.05, 0.1, 0.2)  # deg on each of two joints
    poses = (8, 16, 32, 48, 64, 96, 128)
    n_check = 8
    if quick:
        offsets, scales, two, poses = (0.01, 0.1, 0.5), (100, 3000), (0.05, 0.2), (8, 32)
    j, j2 = "elbow_joint", ("shoulder_lift_joint", "wrist_2_joint")
    tasks = [Trial(ds, "none", (), 0.0, n_check) for _ in range(n_none)]
    for s in offsets:
        tasks += [Trial(ds, "offset", ((f"{j}.offset", -s * D2R),), s, n_check) for _ in range(n_each)]
    for s in scales:
        tasks += [Trial(ds, "scale", ((f"{j}.scale", s * 1e-6),), s, n_check) for _ in range(n_each)]
    for s in two:
        tasks += [Trial(ds, "two", tuple((f"{a}.offset", -s * D2R) for a in j2), s, n_check) for _ in range(n_each)]
    for n in poses:  # twice the trials: the question is where the rate crosses 95 %
        tasks += [Trial(ds, "poses", ((f"{j}.offset", -0.05 * D2R),), 0.05, n) for _ in range(2 * n_each)]
    return ds, tasks, {"offsets_deg": offsets, "scales_ppm": scales, "two_deg": two, "poses": poses,
                       "n_check": n_check, "fault_joint": j, "two_joints": j2, "trials_none": n_none,
                       "trials_each": n_each}


def wilson(k, n, z=1.96):
    """95 % Wilson score interval of a binomial proportion k / n."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (float(c - h), float(c + h))


def _rates(g, col):
    k, n = int(g[col].sum()), len(g)
    lo, hi = wilson(k, n)
    return {"rate": k / n, "k": k, "n": n, "ci95": [lo, hi]}


def _first_at(curve, key, target=0.95):
    for size, r in curve:
        if r["rate"] >= target:
            return size
    return None


def _figure(summary, out_dir):
    from kinecal.studies.style import plt, save

    fig, ax = plt().subplots(1, 3, figsize=(12, 3.6))
    for scen, label in (("offset", "offset jump, elbow_joint"), ("two", "offsets on 2 joints (both found)")):
        c = summary["detection"][scen]
        ax[0].semilogx([r["size"] for r in c], [r["detected"]["rate"] for r in c], "o-", label=label)
    ax[0].axhline(0.95, color="#999999", lw=0.8, ls="--")
    ax[0].set_xlabel("offset change [deg]"), ax[0].set_ylabel("detection rate [-]"), ax[0].legend(fontsize=8)
    c = summary["detection"]["scale"]
    ax[1].semilogx([r["size"] for r in c], [r["detected"]["rate"] for r in c], "s-", color="C2")
    ax[1].axhline(0.95, color="#999999", lw=0.8, ls="--")
    ax[1].set_xlabel("scale error, elbow_joint [ppm]"), ax[1].set_ylabel("detection rate [-]")
    c = summary["poses"]["curve"]
    ax[2].plot([r["n_check"] for r in c], [r["detected"]["rate"] for r in c], "d-", color="C3")
    ax[2].axhline(0.95, color="#999999", lw=0.8, ls="--")
    ax[2].set_xlabel("poses in the check [-]"), ax[2].set_ylabel("rate of finding a 0.05 deg slip [-]")
    fa = summary["false_alarm"]
    fig.suptitle(f"kinecal check on a simulated UR5 (noise 0.5 mm / 0.05 deg, 8 poses unless varied, alpha 1 %): "
                 f"false alarms {100 * fa['rate']:.2f} % of {fa['n']} fault-free trials", fontsize=10)
    return save(fig, os.path.join(out_dir, "fault_isolation"))


def main(out_dir, quick=False, executor="auto"):
    from kinecal.studies.progress import Progress

    os.makedirs(out_dir, exist_ok=True)
    ds, tasks, info = plan(quick)
    ex = make_executor(executor)
    try:
        with Progress(len(tasks), "fault_isolation: trials") as bar:
            df = ex.map_chunks(run_trial, tasks, max(1, len(tasks) // 40), seed=SEED, out_dir=out_dir,
                               on_chunk=lambda c, part: bar.step(len(part)))
        used, st = ex.describe(), ex.last_run
    finally:
        if ex is not executor:
            ex.close()
    df.to_csv(os.path.join(out_dir, "fault_isolation_trials.csv"), index=False)
    none = df[df.scenario == "none"]
    fa = _rates(none, "false_alarm")
    det = {}
    for scen in ("offset", "scale", "two"):
        det[scen] = [{"size": float(s), "detected": _rates(g, "detected"), "isolated": _rates(g, "isolated"),
                      "interval_coverage": _rates(g[g.detected], "covered") if g.detected.any() else None}
                     for s, g in df[df.scenario == scen].groupby("size")]
    poses = [{"n_check": int(n), "detected": _rates(g, "detected"), "isolated": _rates(g, "isolated")}
             for n, g in df[df.scenario == "poses"].groupby("n_check")]
    needed = next((r["n_check"] for r in poses if r["detected"]["rate"] >= 0.95), None)
    summary = {
        "design": asdict(ds), "plan": {k: list(v) if isinstance(v, tuple) else v for k, v in info.items()},
        "seed": SEED, "executor": used, "wall_s": st.wall_s, "n_trials": len(df),
        "false_alarm": {**fa, "nominal": ds.alpha, "within_0.5_2_percent": bool(0.005 <= fa["rate"] <= 0.02),
                        # the same fault-free rows through the naive tests (the reference's noise levels as exact
                        # with the normal law; the t test without the reference's covariance)
                        "z_reference_noise": _rates(none, "false_alarm_z"),
                        "z_residual_noise": _rates(none, "false_alarm_z_residual"),
                        "t_without_reference_covariance": _rates(none, "false_alarm_t_no_ref_cov")},
        "detection": det,
        "smallest_detected_95": {s: _first_at([(r["size"], r["detected"]) for r in det[s]], "detected")
                                 for s in det},
        "poses": {"curve": poses, "slip_deg": 0.05, "needed_for_95_percent": needed},
        "note": "sizes: offsets in deg (the sensor reads that much more), scales in ppm; rates with 95 % Wilson "
                "intervals; detected = every faulted change selected, isolated = exactly those",
    }
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    _figure(summary, out_dir)
    print(f"fault_isolation: {len(df)} trials on {used} in {st.wall_s:.1f} s")
    fa = summary["false_alarm"]
    print(f"  false alarms: {100 * fa['rate']:.2f} % of {fa['n']} fault-free trials (95 % {100 * fa['ci95'][0]:.2f}-"
          f"{100 * fa['ci95'][1]:.2f} %; nominal {100 * ds.alpha:g} %); naive tests: z with the reference's "
          f"(here: the true) noise {100 * fa['z_reference_noise']['rate']:.2f} %, z with the residuals' noise "
          f"{100 * fa['z_residual_noise']['rate']:.2f} %, t without the reference's covariance "
          f"{100 * fa['t_without_reference_covariance']['rate']:.2f} %")
    for scen, unit in (("offset", "deg"), ("scale", "ppm"), ("two", "deg each")):
        print(f"  {scen:6s} " + ", ".join(f"{r['size']:g} {unit}: {r['detected']['rate']:.2f}" for r in det[scen]))
    print(f"  poses to find a 0.05 deg slip with 95 %: {needed} ("
          + ", ".join(f"{r['n_check']}: {r['detected']['rate']:.2f}" for r in poses) + ")")
    return summary


def _cli(argv=None):
    from kinecal.studies.executor import add_executor_argument

    ap = argparse.ArgumentParser(prog="python -m kinecal.studies.fault_isolation", description=__doc__.split("\n")[0])
    ap.add_argument("out_dir", nargs="?", default="kinecal-out/fault_isolation")
    ap.add_argument("--quick", action="store_true")
    add_executor_argument(ap)
    a = ap.parse_args(argv)
    main(a.out_dir, quick=a.quick, executor=a.executor)
    return 0


if __name__ == "__main__":
    sys.exit(_cli())
