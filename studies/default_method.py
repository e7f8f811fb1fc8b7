"""Study: does the default method for measured data hold on data nobody tuned it on?

The default of ``kinecal calibrate --data`` (per-axis rotation noise levels, the Cauchy loss, prior widths on
lengths and angles chosen by nested cross-validation, "frames only" among the candidates) was adopted after looking
at the two bundled real data sets. Here it meets simulated data it has never seen: a UR5 (example-robot-data),
placement model, every parameter perturbed by normal errors, small (sd 0.1 mm on lengths, 0.01 deg on angles) or
large (20 mm, 7 deg), 12 or 60 rows, position or pose data, measurement noise sd 0.02 mm per position component and
0.002 deg per rotation axis, seeds 0..S-1.

Each case is written as a measurement table and calibrated through ``calibrate(data=...)`` exactly as the CLI does,
with 5-fold CV (row i in fold i mod 5). Compared on the same folds:
  - frames only (the CV column of the default run: the joints at nominal);
  - plain least squares (``prior='none', loss='l2'``);
  - every fixed width s on PRIOR_LADDER (s mm on lengths and s mrad on angles, the default's loss): the best one is
    the "best fixed width in hindsight", chosen on the outer held-out rows (which no real user can do).
CV error of a method = sqrt(mean over held-out rows of |p_err|^2 / (3 sig_p^2)) for position data and
sqrt(mean(|p_err|^2 / (3 sig_p^2) + |r_err|^2 / (3 sig_r^2)) / 2) for pose data (1 = the noise level; sig_* the
simulation's noise). The claim: the default's CV error is within 5 % of the best of the three in every case.
Also reported: position [mm] and rotation [deg] CV RMS, the prior chosen by each outer fold, the run time.

On a dozen rows the CV error is a noisy yardstick: each outer fold holds two or three rows, and the best fixed width
"in hindsight" is the minimum of 13 such noisy scores, chosen on the very rows it is scored on (biased low). The data
are simulated, so each method is also measured against the truth that generated them: the model error of a method =
sqrt(mean over the K fold models and PROBE_POSES fresh random poses of |p_model - p_true|^2 / (3 sig_p^2)) (pose data:
with the rotation term, as above); noise-free, so 0 = the true robot (the CV error's square is about this one's
square plus 1, the held-out rows' own noise). Each method's value uses the very fold models its CV error scored:
the hindsight width is still the one chosen by CV error; "truth_oracle_width" is the width best by model error.

    python -m kinecal.studies.default_method [OUT_DIR]        kinecal study default_method [--quick]
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time

import numpy as np

NOISE_MM, NOISE_DEG = 0.02, 0.002
ERRORS = {"small": (0.1, 0.01), "large": (20.0, 7.0)}  # sd of the placement errors: mm on lengths, deg on angles
ROW_COUNTS = (12, 60)
KINDS = ("position", "pose")
QUICK_CASES = ((12, "pose"),)
BAR = 1.05  # the default's CV error within 5 % of the best alternative
K = 5
PROBE_POSES = 400  # fresh random poses at which the fold models are compared with the truth


def cv_error(cv_rows, kind, column) -> float:
    """Normalised pooled CV error of one method (see the module docstring)."""
    p2 = np.mean(np.square(cv_rows[f"pos_mm_{column}"].to_numpy())) / (3 * NOISE_MM ** 2)
    if kind == "position":
        return float(np.sqrt(p2))
    r2 = np.mean(np.square(cv_rows[f"rot_deg_{column}"].to_numpy())) / (3 * NOISE_DEG ** 2)
    return float(np.sqrt((p2 + r2) / 2))


def _rms(cv_rows, column, what):
    v = cv_rows[f"{what}_{column}"].to_numpy()
    return float(np.sqrt(np.nanmean(np.square(v)))) if np.isfinite(v).any() else None


def model_error(chain, fold_x, truth, kind, seed) -> float:
    """Model error of a method's fold models against the truth (module docstring), at PROBE_POSES fresh poses."""
    from kinecal.models import transforms as tf
    from kinecal.problems import simulate

    Q = simulate.random_configurations(chain, PROBE_POSES, np.random.default_rng(10_000 + seed))
    T0 = chain.fk_many(Q, truth)
    p2, r2 = [], []
    for x in fold_x:
        T = chain.fk_many(Q, np.asarray(x, float))
        p2.append(np.mean(np.sum((T[:, :3, 3] - T0[:, :3, 3]) ** 2, axis=1)) / (3 * (NOISE_MM * 1e-3) ** 2))
        if kind == "pose":  # angle of R_true^T R_model, every pose
            r2.append(np.mean([np.sum(tf.rotation_log(T0[i, :3, :3].T @ T[i, :3, :3]) ** 2) for i in range(len(Q))])
                      / (3 * np.radians(NOISE_DEG) ** 2))
    p2 = float(np.mean(p2))
    return float(np.sqrt(p2)) if kind == "position" else float(np.sqrt((p2 + float(np.mean(r2))) / 2))


def frames_only_fold_models(calibration, k) -> list:
    """The frames-only fit of each outer fold's training rows (row i in fold i mod k, as the CV), every parameter."""
    from .calibration import Calibrator

    rows, cal = calibration.train, Calibrator(calibration.chain, calibration.train.kind, calibration.options,
                                              log=lambda *a, **kw: None)
    idx = np.arange(len(rows))
    return [np.array(cal.frames_and_noise(rows.subset(idx[idx % k != f])).solution.x, float) for f in range(k)]


def simulate_table(errors, n_rows, kind, seed, path):
    """The measurement table of one case (UR5 joint columns, x y z [roll pitch yaw] or x1 y1 z1), written to path."""
    from kinecal.models import load_robot
    from kinecal.problems import simulate
    from kinecal.problems.measurements import frame_from_rows, write_table

    chain = load_robot("ur5")
    rng = np.random.default_rng(seed)
    Q = simulate.random_configurations(chain, n_rows, rng)
    truth = simulate.perturbed_parameters(chain, errors[0] * 1e-3, np.radians(errors[1]), rng)
    rows = simulate.measure(chain, Q, truth, kind, NOISE_MM * 1e-3, np.radians(NOISE_DEG), rng)
    write_table(frame_from_rows(rows, chain.skeleton.joint_names), path)
    return truth


def run_case(size, n_rows, kind, seed, work, widths):
    """Every method on one case; returns a record."""
    from .calibration import SolveFailed, calibrate, prior_text

    path = os.path.join(work, f"{size}_{n_rows}_{kind}_{seed}.csv")
    truth = simulate_table(ERRORS[size], n_rows, kind, seed, path)
    common = dict(robot="ur5", data=path, measure=kind, cv=K)
    t0 = time.perf_counter()
    default = calibrate(**common)
    t_default = time.perf_counter() - t0
    cvr = default.cv_rows
    rec = {"errors": size, "rows": n_rows, "kind": kind, "seed": seed,
           "default": cv_error(cvr, kind, "calibrated"), "frames_only": cv_error(cvr, kind, "frames_only"),
           "default_pos_mm": _rms(cvr, "calibrated", "pos_mm"), "default_rot_deg": _rms(cvr, "calibrated", "rot_deg"),
           "frames_only_pos_mm": _rms(cvr, "frames_only", "pos_mm"),
           "default_priors": [prior_text(_choice(f["prior"])) for f in default.result["cv_folds"]],
           "default_s": t_default}
    chain = default.chain

    def truth_error(calibration):
        return model_error(chain, calibration.cv_parameters.to_numpy(), truth, kind, seed)

    truth_of = {"default": truth_error(default), "frames only": model_error(
        chain, frames_only_fold_models(default, K), truth, kind, seed)}
    from kinecal.problems import DataError
    from kinecal.solvers.diagnostics import IdentifiabilityError

    try:
        plain_cal = calibrate(**common, prior="none", loss="l2")
        plain = plain_cal.cv_rows
        rec["plain_ls"] = cv_error(plain, kind, "calibrated")
        rec["plain_ls_pos_mm"] = _rms(plain, "calibrated", "pos_mm")
        truth_of["plain least squares"] = truth_error(plain_cal)
    except (DataError, IdentifiabilityError, SolveFailed) as e:  # refused (fewer measured components than
        # parameters) or not converged: plain least squares has no answer
        rec["plain_ls"], rec["plain_ls_pos_mm"], rec["plain_ls_refused"] = None, None, str(e)
    fixed, fixed_truth, failed = {}, {}, []
    for s in widths:
        try:
            c = calibrate(**common, prior_mm=s, prior_deg=float(np.degrees(s * 1e-3)))
            fixed[s], fixed_truth[s] = cv_error(c.cv_rows, kind, "calibrated"), truth_error(c)
        except SolveFailed:  # a width whose fit does not converge is no alternative a user would keep
            failed.append(s)
    rec["fixed_failed"] = failed
    best_s = min(fixed, key=fixed.get)
    rec.update({"best_fixed": fixed[best_s], "best_fixed_width": best_s,
                "fixed": {f"{s:g}": v for s, v in fixed.items()}})
    alternatives = {"frames only": rec["frames_only"], "plain least squares": rec["plain_ls"],
                    f"fixed {best_s:g} mm|mrad (hindsight)": rec["best_fixed"]}
    alternatives = {k: v for k, v in alternatives.items() if v is not None}
    rec["best_alternative"] = min(alternatives, key=alternatives.get)
    rec["ratio"] = rec["default"] / alternatives[rec["best_alternative"]]
    rec["within_bar"] = bool(rec["ratio"] <= BAR)
    # against the truth: the same methods' fold models (the hindsight width as chosen by CV error)
    truth_of[f"fixed {best_s:g} mm|mrad (hindsight)"] = fixed_truth[best_s]
    rec["truth"] = truth_of
    rec["truth_oracle_width"] = min(fixed_truth, key=fixed_truth.get)
    rec["truth_oracle"] = fixed_truth[rec["truth_oracle_width"]]
    rec["fixed_truth"] = {f"{s:g}": v for s, v in fixed_truth.items()}
    rec["default_truth"] = truth_of["default"]
    others = {k: v for k, v in truth_of.items() if k != "default"}
    rec["truth_best_alternative"] = min(others, key=others.get)
    rec["truth_ratio"] = truth_of["default"] / others[rec["truth_best_alternative"]]
    rec["truth_within_bar"] = bool(rec["truth_ratio"] <= BAR)
    return rec


def _choice(prior_json):
    from .calibration import FRAMES_ONLY

    if prior_json.get("frames_only"):
        return FRAMES_ONLY
    if prior_json.get("sd_mm") is None:
        return None
    return prior_json["sd_mm"] * 1e-3, np.radians(prior_json["sd_deg"])


def plot(records, out_dir, n_seeds) -> list:
    """The figure: every method's CV error per case (top); the default's ratio to the best alternative by CV error
    and by model error against the truth, with the 5 % bar (bottom)."""
    from .style import plt, save

    p = plt()
    fig, (ax, ax2) = p.subplots(2, 1, figsize=(7.5, 6.4), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    labels = [f"{r['errors']}\n{r['rows']} {r['kind'][:3]}\ns{r['seed']}" for r in records]
    x = np.arange(len(records))
    for name, key, mk in (("default", "default", "o"), ("frames only", "frames_only", "s"),
                          ("plain least squares", "plain_ls", "^"), ("best fixed width (hindsight)", "best_fixed", "x")):
        ax.semilogy(x, [np.nan if r[key] is None else r[key] for r in records], mk, label=name, ms=5)
    ax.set_ylabel("CV error / noise level")
    ax.set_title(f"UR5 placement, simulated: default vs alternatives ({n_seeds} seed(s))")
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.01), frameon=False)
    ax2.plot(x, [r["ratio"] for r in records], "o", label="by CV error", ms=5)
    ax2.plot(x, [r["truth_ratio"] for r in records], "D", mfc="none", label="by model error vs truth", ms=5)
    ax2.axhline(BAR, color="0.4", ls="--", lw=1)
    ax2.axhline(1.0, color="0.7", lw=0.8)
    ax2.set_ylabel("default / best alternative")
    ax2.set_xticks(x, labels, fontsize=6)
    ax2.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return save(fig, os.path.join(out_dir, "default_method"))


def main(out_dir, quick=False, log=None):
    log = log or (lambda m: print(m, flush=True))
    import pandas as pd

    from .calibration import PRIOR_LADDER
    from .progress import Progress

    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    seeds = range(1) if quick else range(3)
    widths = PRIOR_LADDER[::2] if quick else PRIOR_LADDER  # quick: every other width (0.001, 0.01, ..., 1000)
    cases = [(e, n, k, s) for s in seeds for e in ERRORS for n in ROW_COUNTS for k in KINDS]
    if quick:  # two of the eight: both error sizes on 12 pose rows (the full run takes minutes per case)
        cases = [c for c in cases if (c[1], c[2]) in QUICK_CASES]
    records = []
    with tempfile.TemporaryDirectory() as work, Progress(len(cases), "default_method: cases") as bar:
        for case in cases:
            records.append(run_case(*case, work, widths))
            r = records[-1]
            bar.step(note=f"{r['errors']} {r['rows']} {r['kind']}: {r['ratio']:.3f}")
            if not bar.enabled:  # a log file or CI: one line per case instead of the counter
                log(f"  {r['errors']:5s} errors, {r['rows']:2d} {r['kind']:8s} rows, seed {r['seed']}: default "
                    f"{r['default']:.4g}, best alternative {r['best_alternative']} -> ratio {r['ratio']:.3f}")
    df = pd.DataFrame([{k: v for k, v in r.items() if k not in ("fixed", "default_priors", "truth", "fixed_truth")} for r in records])
    df.to_csv(os.path.join(out_dir, "default_method.csv"), index=False)
    with open(os.path.join(out_dir, "cases.json"), "w") as f:
        json.dump(records, f, indent=1)
    figs = plot(records, out_dir, len(seeds))
    worst = max(records, key=lambda r: r["ratio"])
    summary = {"cases": len(records), "within_bar": int(sum(r["within_bar"] for r in records)), "bar": BAR,
               "all_within_bar": all(r["within_bar"] for r in records), "worst_ratio": worst["ratio"],
               "worst_case": {k: worst[k] for k in ("errors", "rows", "kind", "seed", "best_alternative")},
               "median_ratio": float(np.median([r["ratio"] for r in records])),
               "truth_within_bar": int(sum(r["truth_within_bar"] for r in records)),
               "worst_truth_ratio": max(r["truth_ratio"] for r in records),
               "probe_poses": PROBE_POSES,
               "noise": {"pos_mm": NOISE_MM, "rot_deg": NOISE_DEG}, "errors": ERRORS,
               "fixed_widths": list(widths), "table": df.to_dict(orient="records"), "figures": figs, "quick": quick,
               "runtime_s": time.perf_counter() - t0}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    cols = ["errors", "rows", "kind", "seed", "default", "frames_only", "plain_ls", "best_fixed", "best_fixed_width",
            "ratio", "within_bar", "default_truth", "truth_ratio", "truth_within_bar"]
    print(df[cols].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print(f"default within {100 * (BAR - 1):.0f} % of the best alternative in {summary['within_bar']}/{len(records)} "
          f"cases; worst ratio {worst['ratio']:.3f} ({worst['errors']}, {worst['rows']} {worst['kind']} rows, seed "
          f"{worst['seed']}, best: {worst['best_alternative']})")
    print(f"against the truth (fold models at {PROBE_POSES} fresh poses): default within {100 * (BAR - 1):.0f} % of the "
          f"best alternative in {summary['truth_within_bar']}/{len(records)} cases; worst ratio "
          f"{summary['worst_truth_ratio']:.3f}")
    return summary


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join("kinecal-out", "default_method"))
