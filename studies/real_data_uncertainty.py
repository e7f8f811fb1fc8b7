"""Study: the real-data headline numbers with their uncertainty, and paired against FIGAROH on the same rows.

For each bundled real data set (UR10 hand-eye, 23 pose rows; TIAGo motion capture, 34 position rows), the default
of ``kinecal calibrate --data ... --cv 5``:
  - the README's number: 5-fold CV with row i in fold i mod 5, pooled held-out RMS (sqrt of the mean square over
    every fold's rows) of the position error [mm] and, for pose data, of the rotation angle [deg];
  - its spread over fold assignments: the same CV over S seeded random assignments (``--cv-seed 0..S-1``, same
    fold sizes): mean, sd, min, max;
  - a 95 % bootstrap interval of the pooled RMS: B resamples of the rows (with replacement) of the per-row held-out
    errors, percentiles 2.5 and 97.5 (the rows' sampling error; it ignores that the folds' models change with them);
  - paired with FIGAROH 1.0.2 ``full_map`` (its best model) on the same rows and folds, from the committed per-row
    file (studies/figaroh_rows.py writes it): the difference of pooled RMS (kinecal - FIGAROH) with a 95 % paired
    bootstrap interval (the same resampled rows for both), and the number of rows where each is better;
  - the variants of the README's table (not quick): other losses, no prior, fixed widths, other model structures,
    one rotation noise level instead of one per axis (alone and with plain least squares), gravity compliance.
The defaults were chosen by looking at these two files' cross-validated numbers: these intervals say how much of
a difference between methods is noise, not how the defaults do on other robots (see the default_method study).

    python -m kinecal.studies.real_data_uncertainty [OUT_DIR]        kinecal study real_data_uncertainty [--quick]
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REAL = os.path.join(HERE, "data", "real")
FIGAROH_ROWS = os.path.join(REAL, "figaroh_full_map_cv_rows.csv")
DATASETS = {
    "ur10": dict(robot=os.path.join(REAL, "ur10", "ur10_robot.urdf"), data=os.path.join(REAL, "ur10",
                 "ur10_handeye_23.csv"), base_frame="universe", tool_frame="wrist_3_link", measure="pose"),
    "tiago": dict(robot=os.path.join(REAL, "tiago", "tiago_48_schunk.urdf"), data=os.path.join(REAL, "tiago",
                  "tiago_qualisys_34.csv"), base_frame="universe", tool_frame="wrist_ft_tool_link", measure="position"),
}
# the README's table of alternatives: (the flags, calibrate() keywords, data sets); None = both
VARIANTS = (
    ("--loss l2", dict(loss="l2"), None),
    ("--loss huber", dict(loss="huber"), None),
    ("--loss cauchy:2.385", dict(loss="cauchy:2.385"), None),
    ("--loss trim:2", dict(loss="trim:2"), None),
    ("--prior none --loss l2", dict(prior="none", loss="l2"), None),
    ("--model poe --prior none --loss l2", dict(model="poe", prior="none", loss="l2"), None),
    ("--prior none", dict(prior="none"), None),
    ("--prior-mm 1 --prior-deg 0.0573", dict(prior_mm=1.0, prior_deg=0.0573), None),
    ("--prior-mm 3 --prior-deg 0.172", dict(prior_mm=3.0, prior_deg=0.172), None),
    ("--model mdh", dict(model="mdh"), None),
    ("--model complete", dict(model="complete"), None),
    ("--rotation-noise single", dict(rotation_noise="single"), ("ur10",)),
    ("--prior none --loss l2 --rotation-noise single", dict(prior="none", loss="l2", rotation_noise="single"),
     ("ur10",)),
    ("--compliance shoulder_lift_joint", dict(compliance=("shoulder_lift_joint",)), ("ur10",)),
    ("--compliance shoulder_lift_joint,elbow_joint", dict(compliance=("shoulder_lift_joint", "elbow_joint")),
     ("ur10",)),
)
K = 5


def pooled_rms(v) -> float:
    v = np.asarray(v, float)
    return float(np.sqrt(np.mean(v ** 2)))


def bootstrap_interval(values, B, rng, paired_with=None) -> list[float]:
    """95 % percentile interval of pooled_rms(values[idx]) (minus pooled_rms(paired_with[idx]) when paired) over B
    resamples idx of the rows with replacement."""
    v = np.asarray(values, float)
    n = len(v)
    idx = rng.integers(0, n, size=(B, n))
    stat = np.sqrt(np.mean(v[idx] ** 2, axis=1))
    if paired_with is not None:
        w = np.asarray(paired_with, float)
        stat = stat - np.sqrt(np.mean(w[idx] ** 2, axis=1))
    return [float(np.percentile(stat, 2.5)), float(np.percentile(stat, 97.5))]


def one_dataset(name, seeds, B, variants, log):
    import pandas as pd

    from .calibration import calibrate

    spec = DATASETS[name]
    pose = spec["measure"] == "pose"
    rng = np.random.default_rng(0)
    base = calibrate(**spec, cv=K)
    rows = base.cv_rows
    out = {"rows": int(len(rows)), "cv": base.metrics["cv"]}
    qs = [("pos_mm", "position [mm]")] + ([("rot_deg", "rotation [deg]")] if pose else [])
    out["bootstrap95"] = {f"{q}_{m}": bootstrap_interval(rows[f"{q}_{m}"], B, rng)
                          for q, _ in qs for m in ("calibrated", "frames_only")}
    per_seed = []
    for s in seeds:
        m = calibrate(**spec, cv=K, cv_seed=s).metrics["cv"]["calibrated"]
        per_seed.append({"seed": s, "pos_rms_mm": m["pos_rms_mm"], "rot_rms_deg": m.get("rot_rms_deg")})
        log(f"  {name}: fold assignment seed {s}: {m['pos_rms_mm']:.3f} mm"
            + (f" / {m['rot_rms_deg']:.3f} deg" if pose else ""))
    df = pd.DataFrame(per_seed)
    out["fold_assignments"] = {"n": len(seeds), "per_seed": per_seed, **{
        key: {"mean": float(df[key].mean()), "sd": float(df[key].std(ddof=1)) if len(df) > 1 else None,
              "min": float(df[key].min()), "max": float(df[key].max())}
        for key in (["pos_rms_mm", "rot_rms_deg"] if pose else ["pos_rms_mm"])}}
    if os.path.exists(FIGAROH_ROWS):
        fg = pd.read_csv(FIGAROH_ROWS)
        fg = fg[fg.dataset == name]
        merged = rows.merge(fg, on="row", suffixes=("", "_figaroh"))
        if len(merged) != len(rows) or not (merged.fold == merged.fold_figaroh).all():
            raise RuntimeError(f"{name}: FIGAROH's rows or folds differ from kinecal's ({FIGAROH_ROWS})")
        paired = {}
        for q, _ in qs:
            k, f = merged[f"{q}_calibrated"].to_numpy(), merged[q].to_numpy()
            paired[q] = {"kinecal": pooled_rms(k), "figaroh": pooled_rms(f), "difference": pooled_rms(k) - pooled_rms(f),
                         "difference_bootstrap95": bootstrap_interval(k, B, rng, paired_with=f),
                         "rows_kinecal_better": int(np.sum(k < f)), "rows_figaroh_better": int(np.sum(f < k))}
        out["paired_figaroh"] = paired
    out["variants"] = {}
    for label, kw, only in variants:
        if only is not None and name not in only:
            continue
        m = calibrate(**{**spec, **kw}, cv=K).metrics["cv"]["calibrated"]
        out["variants"][label] = {"pos_rms_mm": m["pos_rms_mm"], "rot_rms_deg": m.get("rot_rms_deg")}
        log(f"  {name}: {label}: {m['pos_rms_mm']:.3f} mm" + (f" / {m['rot_rms_deg']:.3f} deg" if pose else ""))
    return out


def main(out_dir, quick=False, log=None):
    log = log or (lambda m: print(m, flush=True))
    from .style import plt, save

    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    seeds = range(3) if quick else range(20)
    B = 200 if quick else 2000
    results = {name: one_dataset(name, seeds, B, () if quick else VARIANTS, log) for name in DATASETS}
    # figure: per data set, the pooled held-out position RMS of each fold assignment, the README's, the bootstrap
    # interval and FIGAROH's
    p = plt()
    fig, axes = p.subplots(1, len(results), figsize=(8, 3.4))
    for ax, (name, r) in zip(np.atleast_1d(axes), results.items()):
        vals = [s["pos_rms_mm"] for s in r["fold_assignments"]["per_seed"]]
        ax.plot(np.zeros(len(vals)), vals, "o", alpha=0.5, label=f"{len(vals)} random fold assignments")
        lo, hi = r["bootstrap95"]["pos_mm_calibrated"]
        ax.errorbar([0.3], [r["cv"]["calibrated"]["pos_rms_mm"]], yerr=[[r["cv"]["calibrated"]["pos_rms_mm"] - lo],
                    [hi - r["cv"]["calibrated"]["pos_rms_mm"]]], fmt="s", color="C1", capsize=4,
                    label="row i in fold i mod 5, 95 % bootstrap")
        if "paired_figaroh" in r:
            ax.plot([0.6], [r["paired_figaroh"]["pos_mm"]["figaroh"]], "D", color="C3", label="FIGAROH full_map")
        ax.plot([0.9], [r["cv"]["frames_only"]["pos_rms_mm"]], "v", color="#999999", label="frames only")
        ax.set_xticks([])
        ax.set_xlim(-0.3, 1.2)
        ax.set_title(f"{name}: pooled held-out position RMS")
        ax.set_ylabel("mm")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    figs = save(fig, os.path.join(out_dir, "real_data_uncertainty"))
    summary = {"datasets": results, "resamples": B, "fold_assignment_seeds": list(seeds), "figures": figs,
               "quick": quick, "runtime_s": time.perf_counter() - t0,
               "note": "the defaults were chosen after looking at these two files' cross-validated numbers"}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    for name, r in results.items():
        c, fa = r["cv"]["calibrated"], r["fold_assignments"]["pos_rms_mm"]
        lo, hi = r["bootstrap95"]["pos_mm_calibrated"]
        log(f"{name}: {c['pos_rms_mm']:.2f} mm (95 % bootstrap {lo:.2f}-{hi:.2f}); over {len(seeds)} fold "
            f"assignments mean {fa['mean']:.2f}, range {fa['min']:.2f}-{fa['max']:.2f}")
        if "paired_figaroh" in r:
            d = r["paired_figaroh"]["pos_mm"]
            log(f"  vs FIGAROH: {d['difference']:+.2f} mm (95 % paired bootstrap {d['difference_bootstrap95'][0]:+.2f} "
                f"to {d['difference_bootstrap95'][1]:+.2f}); rows better: kinecal {d['rows_kinecal_better']}, "
                f"FIGAROH {d['rows_figaroh_better']}")
    return summary


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join("kinecal-out", "real_data_uncertainty"))
