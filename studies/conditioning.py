"""Study: how close-together poses and nearly singular configurations hurt a calibration (002's future work).

UR5, DH model, one measured point off the last axis, position data with noise 0.02 mm, the identifiable parameters of
a 300-pose random reference estimated (as in the pose_design study). Two families of 30-pose sets:
  (a) shrink: q_i = q_c + r u_i, u_i uniform in [-1, 1]^6, around one generic configuration q_c, r from 1 rad down
      to 1e-3 rad;
  (b) singularity: every pose at distance delta from the elbow singularity (sin q3 = 0), the other joints random:
      "stretched" q3 = +-delta (joint 3 then moves over 2 delta only), and "stretched or folded" q3 in
      {+-delta, pi +- delta} (joint 3 keeps a large range, so only the singularity is approached).
For each set: the condition number and log det of the column-scaled identification Jacobian (fixed column scales of the
reference), the Cramer-Rao parameter error and held-out position RMS, and a Monte Carlo (true robot = nominal + 1 mm /
1 mrad on the identifiable parameters; Gauss-Newton calibration from the noisy data): parameter error as the RMS over
parameters of (estimate - truth) / (1 mm or 1 mrad) -- 1 means the calibration is as wrong as the nominal model --
and the held-out position RMS at 200 random test poses. Writes summary.json, conditioning.csv, conditioning.{png,pdf}.

    python -m kinecal.studies.conditioning [OUT_DIR]        kinecal study conditioning [--quick]
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

N_POSES = 30


def _sets(ctx, family, values, rng):
    n = ctx.chain.n_joints
    q_c = ctx.random(1, np.random.default_rng(4242))[0]
    for v in values:
        if family == "shrink":
            Q = q_c + v * (2 * rng.random((N_POSES, n)) - 1)
        else:
            Q = ctx.random(N_POSES, rng)
            sign = rng.choice([-1.0, 1.0], N_POSES)
            if family == "stretched":
                Q[:, 2] = sign * v
            else:  # stretched (q3 near 0) or folded (q3 near pi), alternately
                base = np.where(np.arange(N_POSES) % 2 == 0, 0.0, np.pi)
                Q[:, 2] = base + sign * v
                Q[:, 2] = np.where(Q[:, 2] > np.pi, Q[:, 2] - 2 * np.pi, Q[:, 2])
        yield v, Q


def main(out_dir, quick=False, seed=0):
    import pandas as pd

    from kinecal.problems import simulate
    from kinecal.problems.pose_design import PoseDesign, PoseDesignOptions
    from kinecal.solvers.observability import ObservabilityError, design_criteria, parameter_covariance, position_crb
    from .pose_design import NOISE_M, TRUE_SD_M, TRUE_SD_RAD, MonteCarlo, chain_for
    from .style import plt, save

    os.makedirs(out_dir, exist_ok=True)
    t0 = time.perf_counter()
    ctx = PoseDesign(chain_for("ur5", "dh"), PoseDesignOptions(seed=seed))
    Q_test = ctx.random(100 if quick else 200, np.random.default_rng(seed + 1000))
    mc = MonteCarlo(ctx, Q_test, compile=not quick)
    sd = np.array([TRUE_SD_M if ctx.chain.params[n].unit == "m" else TRUE_SD_RAD for n in ctx.names])
    draws = 5 if quick else 40
    values = {"shrink": np.logspace(0, -3, 3 if quick else 10),
              "stretched": np.logspace(np.log10(0.5), -3, 3 if quick else 10),
              "stretched_or_folded": np.logspace(np.log10(0.5), -3, 3 if quick else 10)}
    rows = []
    for family, vals in values.items():
        rng = np.random.default_rng(seed + len(family))
        for v, Q in _sets(ctx, family, vals, rng):
            c = design_criteria(ctx, Q)
            G = ctx.jacobians(Q_test)[:, :3, :]
            try:
                C = parameter_covariance(ctx.jacobians(Q).reshape(-1, ctx.m), NOISE_M)
                crb_par = float(np.sqrt(np.mean(np.diag(C) / sd ** 2)))
                crb_pos = float(np.sqrt(np.mean(position_crb(G, C))))
            except ObservabilityError:
                crb_par = crb_pos = float("inf")
            par_err, pos_err, fails = [], [], mc.failed
            for _ in range(draws):
                x_true = simulate.perturbed_parameters(ctx.chain, TRUE_SD_M, TRUE_SD_RAD, rng, ctx.names)
                res = mc.calibrate(Q, x_true, rng)
                d = (res.x - x_true)[ctx.index] / sd
                par_err.append(float(np.mean(d * d)))
                pos_err.append(mc.heldout_mse(res.x, x_true))
            rows.append({"family": family, "value_rad": float(v), "condition_number": c.condition_number,
                         "log_det": c.log_det, "O1": c.O1, "crb_param_error_rel": crb_par,
                         "mc_param_error_rel": float(np.sqrt(np.mean(par_err))),
                         "crb_heldout_rms_mm": crb_pos * 1e3,
                         "mc_heldout_rms_mm": float(np.sqrt(np.mean(pos_err))) * 1e3,
                         "failed_calibrations": mc.failed - fails, "draws": draws})
    df = pd.DataFrame(rows)
    df.to_csv(os.path.join(out_dir, "conditioning.csv"), index=False)
    p = plt()
    fig, axes = p.subplots(2, 2, figsize=(10, 6.5))
    titles = {"shrink": "30 poses within +-r of one configuration",
              "stretched": "elbow near singular: q3 = +-delta",
              "stretched_or_folded": "elbow near singular: q3 in {+-delta, pi+-delta}"}
    colors = {"shrink": "#1f77b4", "stretched": "#d62728", "stretched_or_folded": "#2ca02c"}
    for col, fams in enumerate([["shrink"], ["stretched", "stretched_or_folded"]]):
        for fam in fams:
            d = df[df["family"] == fam]
            axes[0][col].loglog(d["value_rad"], d["condition_number"], "o-", color=colors[fam], label=titles[fam])
            axes[1][col].loglog(d["value_rad"], d["mc_param_error_rel"], "o", color=colors[fam],
                                label=f"Monte Carlo: {fam}")
            axes[1][col].loglog(d["value_rad"], d["crb_param_error_rel"], "-", color=colors[fam],
                                label=f"Cramer-Rao: {fam}")
        xl = "spread r of the poses [rad]" if col == 0 else "distance delta of q3 from the singularity [rad]"
        for r in (0, 1):
            axes[r][col].set_xlabel(xl)
            axes[r][col].legend()
        axes[0][col].set_ylabel("condition number (column-scaled)")
        axes[1][col].set_ylabel("param. error RMS / (1 mm, 1 mrad)")
        axes[1][col].axhline(1.0, color="k", lw=0.8, ls=":")
    axes[0][0].set_title("UR5 DH, 30 poses, noise 0.02 mm: pose set shrinking")
    axes[0][1].set_title("UR5 DH, 30 poses, noise 0.02 mm: near the elbow singularity")
    figures = save(fig, os.path.join(out_dir, "conditioning"))
    summary = {"study": "conditioning", "quick": quick, "robot": "ur5", "model": "dh", "n_poses": N_POSES,
               "noise_mm": NOISE_M * 1e3, "draws": draws, "identifiable": list(ctx.names),
               "rows": rows, "figures": figures, "elapsed_s": time.perf_counter() - t0}
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=1, default=float)
    print(df.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    return summary


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "kinecal-out/conditioning")
