"""Parameters that vary (002 section 1.4.1): a UR5 that warms up during its calibration, and a link that bends with
the shoulder angle, fitted by the drift model (models.drift, ``--drift``) and by the constant model.

Part 1, thermal drift. Simulated session of ``SESSION_S`` = 2 h, rows evenly spaced in time, the temperature of the
arm rising as T(t) = T0 + DT (1 - exp(-t / TAU_S)), T0 = 20 degC, DT = 15 K, TAU_S = 40 min (a warm-up of a few
time constants). Every link grows at steel's rate ALPHA = 11.5e-6 /K: the translation t_i of each constant
transform C_i = (R_i, t_i) of the skeleton becomes t_i (1 + ALPHA (T - T0)), which in the placement model is the
error R_i' t_i ALPHA (T - T0) on the placement of the joint that follows it (the tool block for the last one); the
base mount does not grow. Upper arm 0.425 m: 73 um over the 15 K. On top of that the usual constant errors (sd 1 mm
on lengths, 0.1 deg on angles, every placement parameter) and pose noise 0.02 mm / 0.002 deg (the calibrate
defaults). The truth is computed row by row with the constant chain at that row's parameters, not by the drift
model that is fitted.

Fits (open_chain_ls, Ipopt + Gauss-Newton, weights from the true noise, unidentifiable parameters fixed by the
rank diagnostics): ``constant`` (today's model), ``temperature`` (drift 'temperature_C:*.[xyz]': a slope per
translation parameter), ``time`` (drift 'time_s:*.[xyz]', a slope per second: the proxy when no thermometer is
read; the warm-up is not linear in time) and ``time^2`` (degree 2 in time). Splits: ``cold->warm`` trains on the
rows below the median temperature and tests on the rest, ``warm->cold`` the reverse, ``interleaved`` even rows
against odd. Held-out pos/rot RMS, and the separability of the slopes: how many the rank diagnostics keep beyond the
constant model's rank, which they fix (and what absorbs them), and the recovered slopes against the truth.

Part 2, a link that bends with the shoulder angle. The upper arm sags under its weight: the elbow joint's
placement turns about its y axis (parallel to the lift axis) by ry(q) = BEND (cos q_shoulder_lift - mean),
BEND = 0.5 mrad (0.2 mm at the forearm's end), with the shoulder lift in its working range LIFT_RANGE = [-pi, 0]
(the upper arm above the horizontal; over the full +-2 pi of the URDF no low-degree polynomial follows a cosine).
Fitted by the constant model, the series model ('shoulder_lift_joint:elbow_joint.ry:2' and ':3', degree 2 and 3
about the data's mean angle), and the gravity-compliance block (``--compliance shoulder_lift_joint,elbow_joint``:
a joint offset k tau(q), tau the nominal gravity torque, which depends on the elbow angle too: not this shape);
held-out on the interleaved split.
"""
from __future__ import annotations

import json
import os

import numpy as np

ALPHA = 11.5e-6  # [1/K] linear expansion of steel
T0, DT = 20.0, 15.0  # [degC], [K]
SESSION_S, TAU_S = 7200.0, 2400.0  # [s]
NOISE_M, NOISE_RAD = 2e-5, np.radians(0.002)
BEND = 5e-4  # [rad] amplitude of the upper arm's sag, as a rotation of the elbow placement
LIFT_RANGE = (-np.pi, 0.0)  # [rad] shoulder-lift angles of part 2 (the upper arm above the horizontal)
BEND_FITS = ("shoulder_lift_joint:elbow_joint.ry:2", "shoulder_lift_joint:elbow_joint.ry:3")
DRIFT_FITS = {"constant": (), "temperature": ("temperature_C:*.[xyz]",), "time": ("time_s:*.[xyz]",),
              "time^2": ("time_s:*.[xyz]:2",)}


def _noisy(T, rng):
    """Poses measured with normal noise: NOISE_M per position component, rotation R exp([v]) with v ~ N(0,
    NOISE_RAD^2 I) (the noise model of problems.simulate.measure)."""
    from kinecal.models import transforms as tf

    T = np.array(T, float)
    d = rng.normal(size=(len(T), 6))
    T[:, :3, 3] += d[:, :3] * NOISE_M
    for r in range(len(T)):
        v = d[r, 3:] * NOISE_RAD
        T[r, :3, :3] = T[r, :3, :3] @ tf.axis_angle(v / np.linalg.norm(v), np.linalg.norm(v))[:3, :3]
    return T


def thermal_slopes(chain, alpha=ALPHA) -> dict:
    """{placement parameter: slope [m/K]}: a constant C_i = (R_i, t_i) growing to (R_i, t_i (1 + alpha dT)) is
    C_i Trans(R_i' t_i alpha dT), the placement error of the joint after it (the tool block after the last)."""
    sk = chain.skeleton
    blocks = [j.name for j in sk.joints] + ["tool"]
    out = {}
    for blk, C in zip(blocks, sk.constants):
        C = np.asarray(C, float)
        s = alpha * C[:3, :3].T @ C[:3, 3]
        for c, v in zip("xyz", s):
            out[f"{blk}.{c}"] = float(v)
    return out


def warmup_table(chain, n, rng, slopes=None):
    """A measurement table (joints, pose, temperature_C, time_s) of a warming session and the truth (p0 at T0, slopes).
    The pose of row r is the constant chain's at p0 + slopes (T_r - T0), plus noise."""
    from kinecal.problems import simulate
    from kinecal.problems.measurements import frame_from_rows, rows_from_arrays

    slopes = thermal_slopes(chain) if slopes is None else slopes
    Q = simulate.random_configurations(chain, n, rng)
    p0 = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    t = np.linspace(0.0, SESSION_S, n)
    temp = T0 + DT * (1 - np.exp(-t / TAU_S))
    s = np.zeros(len(p0))
    for name, v in slopes.items():
        s[chain.params.index(name)] = v
    T = _noisy(np.array([chain.fk(q, p0 + s * (c - T0)) for q, c in zip(Q, temp)]), rng)
    df = frame_from_rows(rows_from_arrays(Q, T, "pose"), chain.joint_names)
    df["temperature_C"], df["time_s"] = temp, t
    return df, p0, s


def fit(chain, train_df, test_df, drift=(), fix=None):
    """(chain used, Solution, held-out {pos_rms_mm, rot_rms_deg}, per-row held-out position error [m]) of the
    open-chain fit of `train_df` with the drift terms."""
    from kinecal.models.drift import covariate_columns, with_drift
    from kinecal.problems import OpenChainOptions, open_chain_ls, register_frames, to_arrays
    from kinecal.problems.metrics import rms_metrics, row_errors
    from kinecal.solvers import IpoptGaussNewton, solve

    def quiet(*a, **k):
        return None

    cols = covariate_columns(chain, drift)
    tr = to_arrays(train_df, chain, "pose", covariates=cols, warn=quiet)
    te = to_arrays(test_df, chain, "pose", covariates=cols, warn=quiet)
    ch = with_drift(chain, drift, tr.q)
    x0 = register_frames(ch, tr)
    problem = open_chain_ls(ch, tr, OpenChainOptions(sigma_pos_m=NOISE_M, sigma_rot_rad=NOISE_RAD, x0=x0, fix=fix))
    sol = solve(problem, IpoptGaussNewton(compile=False))  # a few hundred rows: compiling would cost more than it saves
    pos, rot = row_errors(ch, sol.x, te)
    return problem, sol, rms_metrics(pos, rot), pos


def splits(df):
    n = len(df)
    cold = df["temperature_C"].to_numpy() < np.median(df["temperature_C"])
    idx = np.arange(n)
    return {"cold->warm": (df[cold], df[~cold]), "warm->cold": (df[~cold], df[cold]),
            "interleaved": (df[idx % 2 == 0], df[idx % 2 == 1])}


def separability(problem, sol, slopes_true):
    """Slopes kept and fixed by the rank diagnostics, and the kept ones against the truth, z = (est - true) / SE.
    A kept slope can carry the slope of a parameter it is confounded with (base.z absorbs shoulder_pan_joint.z): its
    truth is the true slopes' effect on the data written in the kept slopes, the least-squares solution of
    J_kept a = J_all s_true over the training rows' Jacobian at the estimate (exact when the fixed columns are
    combinations of the kept ones, as the rank test found)."""
    from kinecal.solvers.methods import least_squares_backend

    names = [n for n in sol.names if "@" in n]
    fixed = [n for n in names if n in set(sol.unidentifiable) or not sol.free[sol.names.index(n)]]
    kept = [n for n in names if n not in fixed]
    conf = {}
    for note in sol.notices:
        for p in note.parameters:
            if "@" in p.name:
                conf[p.name] = list(p.confounded_with)
    _, J = least_squares_backend(problem, compile=False).jacobian(problem, sol.x)
    J = np.asarray(J, float)
    col = {n: sol.names.index(n) for n in names}
    s_all = np.array([slopes_true.get(n.split("@")[0], 0.0) for n in names])
    equiv = np.linalg.lstsq(J[:, [col[n] for n in kept]], J[:, [col[n] for n in names]] @ s_all, rcond=None)[0]
    rows = [{"slope": n, "estimate": sol.value(n), "std": sol.std(n), "own_truth": slopes_true.get(n.split("@")[0], 0.0),
             "truth": float(e)} for n, e in zip(kept, equiv)]
    return {"n_slopes": len(names), "kept": kept, "fixed": fixed, "confounded_with": conf, "recovered": rows}


def slope_monte_carlo(chain, n, seeds, slopes_true):
    """z = (estimate - truth) / SE of every kept slope of the temperature model, pooled over fresh sessions
    (interleaved split, seeds 1000 + k): the reported standard errors against the scatter they claim."""
    z = []
    for k in range(seeds):
        df, _, _ = warmup_table(chain, n, np.random.default_rng(1000 + k))
        tr, te = splits(df)["interleaved"]
        problem, sol, _, _ = fit(chain, tr, te, DRIFT_FITS["temperature"])
        rec = separability(problem, sol, slopes_true)["recovered"]
        z += [(r["estimate"] - r["truth"]) / r["std"] for r in rec]
    z = np.array(z)
    return {"sessions": seeds, "n": int(len(z)), "mean": float(z.mean()), "rms": float(np.sqrt(np.mean(z ** 2))),
            "mc_error_rms": float(1 / np.sqrt(2 * len(z)))}


def rank_table(chain, df):
    """Rank and condition number (the rank test of solvers.check_identifiability, column-scaled Jacobian at the start) of the constant,
    temperature, time and temperature + time models on the session's rows, and on the same rows with a linear
    temperature ramp, where a slope per kelvin and one per second are the same column up to a factor."""
    from kinecal.models.drift import covariate_columns, with_drift
    from kinecal.problems import OpenChainOptions, open_chain_ls, to_arrays
    from kinecal.solvers.methods import least_squares_backend

    out = []
    ramp = df.copy()
    ramp["temperature_C"] = T0 + DT * ramp["time_s"] / SESSION_S
    for session, d in (("exponential warm-up", df), ("linear ramp", ramp)):
        for name, drift in (("constant", ()), ("temperature", DRIFT_FITS["temperature"]),
                            ("time", DRIFT_FITS["time"]),
                            ("temperature+time", DRIFT_FITS["temperature"] + DRIFT_FITS["time"])):
            rows = to_arrays(d, chain, "pose", covariates=covariate_columns(chain, drift), warn=lambda *a: None)
            ch = with_drift(chain, drift, rows.q)
            problem = open_chain_ls(ch, rows, OpenChainOptions(sigma_pos_m=NOISE_M, sigma_rot_rad=NOISE_RAD))
            _, ident, _ = least_squares_backend(problem, compile=False).check_identifiability(problem)
            out.append({"session": session, "model": name, "rank": int(ident.rank), "n_params": int(ident.n_params),
                        "condition_number": float(ident.condition_number)})
    return out


def bend_table(chain, n, rng, bend=BEND):
    """Rows of a UR5 whose elbow placement turns about y by bend (cos q_lift - mean cos q_lift), plus the constant
    errors and noise of part 1 (the temperature stays at T0)."""
    from kinecal.problems import simulate
    from kinecal.problems.measurements import frame_from_rows, rows_from_arrays

    Q = simulate.random_configurations(chain, n, rng)
    lift = chain.joint_names.index("shoulder_lift_joint")
    Q[:, lift] = rng.uniform(LIFT_RANGE[0], LIFT_RANGE[1], n)  # the working range: the upper arm above horizontal
    p0 = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    k = chain.params.index("elbow_joint.ry")
    c = np.cos(Q[:, lift])
    c = c - c.mean()
    T = []
    for q, ci in zip(Q, c):
        p = p0.copy()
        p[k] += bend * ci
        T.append(chain.fk(q, p))
    T = _noisy(np.array(T), rng)
    return frame_from_rows(rows_from_arrays(Q, T, "pose"), chain.joint_names)


def main(out_dir="kinecal-out/thermal_drift", quick=False, seed=0) -> dict:
    import pandas as pd

    from kinecal.models import load_robot
    from kinecal.studies.style import plt, save

    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(seed)
    chain = load_robot("ur5", model="placement")
    n = 60 if quick else 240
    df, p0, s_true = warmup_table(chain, n, rng)
    slopes_true = thermal_slopes(chain)
    df.to_csv(os.path.join(out_dir, "warmup_rows.csv"), index=False)
    records, per_row, sep = [], [], {}
    fits = DRIFT_FITS if not quick else {k: DRIFT_FITS[k] for k in ("constant", "temperature", "time")}
    for split, (tr, te) in splits(df).items():
        for name, drift in fits.items():
            problem, sol, m, pos = fit(chain, tr, te, drift)
            records.append({"split": split, "model": name, "drift": ";".join(drift), "n_train": len(tr),
                            "n_test": len(te), "success": bool(sol.success), "rank": int(sol.rank),
                            "n_params_free": int(sol.free.sum()), **m})
            if split == "cold->warm":
                per_row.append(pd.DataFrame({"model": name, "temperature_C": te["temperature_C"].to_numpy(),
                                             "pos_mm": pos * 1e3}))
            if name == "temperature":
                sep[split] = separability(problem, sol, slopes_true)
    table = pd.DataFrame(records)
    table.to_csv(os.path.join(out_dir, "holdout.csv"), index=False)
    rows_cw = pd.concat(per_row, ignore_index=True)
    rows_cw.to_csv(os.path.join(out_dir, "cold_to_warm_rows.csv"), index=False)
    rank_const = int(table[(table.split == "interleaved") & (table.model == "constant")]["rank"].iloc[0])
    rank_temp = int(table[(table.split == "interleaved") & (table.model == "temperature")]["rank"].iloc[0])
    rec = pd.DataFrame(sep["interleaved"]["recovered"])
    rec["z"] = (rec["estimate"] - rec["truth"]) / rec["std"]
    rec.to_csv(os.path.join(out_dir, "slopes.csv"), index=False)

    ranks = rank_table(chain, df)
    pd.DataFrame(ranks).to_csv(os.path.join(out_dir, "ranks.csv"), index=False)
    mc = slope_monte_carlo(chain, n, 2 if quick else 20, slopes_true)

    # part 2: a link that bends with the shoulder angle
    nb = 60 if quick else 240
    bdf = bend_table(chain, nb, rng)
    idx = np.arange(nb)
    tr, te = bdf[idx % 2 == 0], bdf[idx % 2 == 1]
    from kinecal.models import Chain

    # the same robot with the compliance block (as load_robot(..., compliance=...) builds it, without reloading)
    comp = Chain(chain.skeleton, "placement", chain.markers, name=chain.name, pin_model=chain.pin_model,
                 compliance=("shoulder_lift_joint", "elbow_joint"))
    bend = []
    for name, ch, drift in (("constant", chain, ()), ("series q_lift^2", chain, BEND_FITS[:1]),
                            ("series q_lift^3", chain, BEND_FITS[1:]), ("compliance", comp, ())):
        c2, sol, m, _ = fit(ch, tr, te, drift)
        extra = {n: (sol.value(n), sol.std(n)) for n in sol.names if "@" in n or n.endswith(".k")}
        bend.append({"model": name, "success": bool(sol.success), "rank": int(sol.rank), **m,
                     "extra": {k: {"estimate": v[0], "std": v[1]} for k, v in extra.items()}})
    bend_t = pd.DataFrame([{k: v for k, v in b.items() if k != "extra"} for b in bend])
    bend_t.to_csv(os.path.join(out_dir, "bend_holdout.csv"), index=False)

    def cell(split, model, key="pos_rms_mm"):
        sel = table[(table.split == split) & (table.model == model)]
        return float(sel[key].iloc[0]) if len(sel) else None

    summary = {
        "robot": "ur5", "model": "placement", "seed": seed, "quick": quick, "n_rows": n,
        "warmup": {"T0_C": T0, "DT_K": DT, "session_s": SESSION_S, "tau_s": TAU_S, "alpha_per_K": ALPHA,
                   "noise_mm": NOISE_M * 1e3, "noise_deg": float(np.degrees(NOISE_RAD)),
                   "errors": "sd 1 mm / 0.1 deg on every placement parameter"},
        "holdout": {split: {m: {"pos_rms_mm": cell(split, m), "rot_rms_deg": cell(split, m, "rot_rms_deg")}
                            for m in fits} for split in splits(df)},
        "noise_floor_pos_mm": float(NOISE_M * 1e3 * np.sqrt(3)),
        "rank": {"constant": rank_const, "temperature": rank_temp, "slopes_identifiable": rank_temp - rank_const},
        "separability": sep["interleaved"],
        "ranks": ranks, "slope_z_monte_carlo": mc,
        "slope_z": {"n": int(len(rec)), "mean": float(rec["z"].mean()) if len(rec) else None,
                    "rms": float(np.sqrt(np.mean(rec["z"] ** 2))) if len(rec) else None},
        "bend": {"bend_rad": BEND, "holdout": bend},
    }
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)

    p = plt()
    fig, ax = p.subplots(1, 3, figsize=(13, 3.6))
    sp = list(splits(df))
    w = 0.8 / len(fits)
    for k, m in enumerate(fits):
        ax[0].bar(np.arange(len(sp)) + k * w, [cell(s_, m) for s_ in sp], w, label=m)
    ax[0].axhline(summary["noise_floor_pos_mm"], color="k", ls=":", lw=1, label="noise floor")
    ax[0].set_xticks(np.arange(len(sp)) + w * (len(fits) - 1) / 2, sp)
    ax[0].set_ylabel("held-out position RMS [mm]"), ax[0].legend()
    ax[0].set_title(f"warm-up {DT:g} K: held-out error by split and model")
    for m in fits:
        d = rows_cw[rows_cw.model == m].sort_values("temperature_C")
        ax[1].plot(d["temperature_C"], d["pos_mm"], ".", ms=4, label=m)
    ax[1].set_xlabel("temperature of the held-out row [degC]"), ax[1].set_ylabel("position error [mm]")
    ax[1].set_title("trained on the cold half, tested on the warm half"), ax[1].legend()
    ax[2].bar(np.arange(len(bend)), [b["pos_rms_mm"] for b in bend], 0.6, color=["#999999", "#1f77b4", "#17becf", "#ff7f0e"])
    ax[2].axhline(summary["noise_floor_pos_mm"], color="k", ls=":", lw=1)
    ax[2].set_xticks(np.arange(len(bend)), [b["model"].replace(" ", "\n", 1) for b in bend])
    ax[2].set_ylabel("held-out position RMS [mm]")
    ax[2].set_title(f"upper arm sag {BEND * 1e3:g} mrad x cos(lift angle), interleaved split")
    fig.suptitle(f"UR5, simulated {n} poses (placement model, noise 0.02 mm / 0.002 deg): the drift model "
                 "(--drift) against the constant model and the compliance block")
    summary["figures"] = [os.path.basename(f) for f in save(fig, os.path.join(out_dir, "thermal_drift"), pdf=not quick)]
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(f"thermal_drift -> {out_dir}")
    print(table[["split", "model", "rank", "pos_rms_mm", "rot_rms_deg"]].to_string(index=False))
    print(f"slopes identifiable: {rank_temp - rank_const} of {sep['interleaved']['n_slopes']}; recovered slopes "
          f"z rms {summary['slope_z']['rms']:.3f} (this session), {mc['rms']:.3f} +- {mc['mc_error_rms']:.3f} over "
          f"{mc['sessions']} sessions ({mc['n']} slopes)")
    print(pd.DataFrame(ranks).to_string(index=False))
    print(bend_t.to_string(index=False))
    return summary


if __name__ == "__main__":
    import sys

    main(sys.argv[1] if len(sys.argv) > 1 else "kinecal-out/thermal_drift", quick="--quick" in sys.argv)
