"""Study: hand-eye calibration, kinecal against OpenCV's solvers, on the real UR10 file and under gross outliers.

Real: the UR10 file (23 rows, a fixed camera measuring a marker on the tool: eye-to-hand, T_meas = X F(q) Z with
X = T_camera_base, Z = T_flange_marker, F the nominal kinematics). 5 folds, row i in fold i mod 5; every method is
fitted on the training rows of a fold and predicts its held-out rows; RMS pooled over the 23 held-out rows
(position [mm], rotation angle [deg]). Methods:
  - OpenCV calibrateRobotWorldHandEye (Shah, Li): both frames;
  - OpenCV calibrateHandEye (Tsai, Park, Horaud, Andreff, Daniilidis): X, then Z as the mean of F_i^-1 X^-1 T_i
    (rotation projected onto SO(3));
  - each of those refined by unweighted least squares (the hand_eye problem at 1 mm ~ 1 mrad, started there);
  - kinecal handeye (the path: noise-weighted, noise levels from a first fit's residuals);
  - kinecal calibrate's frames-only fit and its calibrated chain (the default method: what the joints add).
The direction conventions of each OpenCV function are checked on noise-free synthetic data first (a UR5 with known
X, Z): the study stops with an error unless every method returns the truth to 1e-9 (m and rad).

Robustness: UR5, eye-to-hand, 30 poses, noise 0.2 mm / 0.02 deg, a fraction (0, 5, 10, 20 %) of the detections
flipped (the planar-target ambiguity of a pose estimate: the rotation turned by 30-90 deg about a random axis in the
marker's plane, the position kept). Errors of X and Z against the truth (position mm, rotation deg), mean over the
draws (200; --quick 4) for kinecal's losses and each OpenCV method; a fit that raised or returned success=False is
counted in the 'failed' column and left out of the means.

    python -m kinecal.studies.hand_eye [OUT_DIR]        kinecal study hand_eye [--quick]

The rotation criterion (issue 20: the path's held-out rotation within 0.02 deg of the best method's): the weighting
variants (ML with one level per rotation axis = the path, one rotation level, ML iterated to its fixed point,
unweighted, OpenCV Tsai) on data simulated like the UR10 file (its 23 configurations, its frames, noise at the levels
of the path's residuals; 200 seeds, --quick 1), compared by the same pooled 5-fold held-out RMS; then on the UR10, the
Pareto of position against rotation RMS over k, the path's rotation noise levels times k (k = 1 the path), and
which k (if any) would meet both parts of the criterion. The variants were designed on the simulation; the Pareto is
read, not used to choose. Last, the path's noise levels against those of a robust (Cauchy) fit of the full chain
(hand_eye_job.chain_noise_levels; calibrate's frames-only weighting comes from its calibrated chain) on the same
simulation with joint errors of 1 mm / 1 mrad added, the case that principle is for (200 seeds, --quick 1): it did
not improve on the path there, so it is not the default and was not run on the UR10.

OpenCV is the optional extra '.[handeye]' (opencv-python-headless); without it the study says so and measures
kinecal's fits only.
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

ROBOT_WORLD = ("Shah", "Li")
HAND_EYE = ("Tsai", "Park", "Horaud", "Andreff", "Daniilidis")
CONVENTION_TOL = 1e-9
FRACTIONS = (0.0, 0.05, 0.10, 0.20)
LOSSES = ("l2", "huber", "cauchy", "trim:0.2")
NOISE_M, NOISE_RAD = 2e-4, np.radians(0.02)
PATH = "kinecal handeye (noise-weighted)"
CHAIN_LEVELS = "noise levels from a robust full-chain fit"
CHAIN = "kinecal calibrate: calibrated chain (default)"
UR10 = dict(robot="kinecal-data:ur10", data="kinecal-data:ur10", base_frame="universe", tool_frame="wrist_3_link")


def opencv():
    """The cv2 module, or None when the '.[handeye]' extra is not installed."""
    try:
        import cv2
    except ImportError:
        return None
    return cv2


def _project_so3(M):
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.asarray(R, float), np.asarray(t, float).ravel()
    return T


def opencv_frames(cv2, method, F, Tm):
    """(X = T_camera_base, Z = T_flange_marker) from OpenCV for eye-to-hand poses Tm_i = X F_i Z.

    calibrateRobotWorldHandEye solves A_i X' = Z' B_i with A = world2cam (T_cam_world), B = base2gripper
    (T_gripper_base), X' = base2world (T_world_base), Z' = gripper2cam (T_cam_gripper). From Tm = X F Z:
    Tm^-1 X = Z^-1 F^-1, so A = Tm^-1 (the camera in the marker), B = F^-1, X' = X, Z' = Z^-1.
    calibrateHandEye (eye-to-hand use, as its documentation says): gripper2base := F^-1 (base2gripper),
    target2cam := Tm; it returns cam2gripper = T_base_camera = X^-1; Z = mean_i F_i^-1 X^-1 Tm_i."""
    from kinecal.problems.hand_eye import inverse_poses

    def Rs(T):
        return [np.ascontiguousarray(M) for M in T[:, :3, :3]]

    def ts(T):
        return [np.ascontiguousarray(v.reshape(3, 1)) for v in T[:, :3, 3]]

    Fi = inverse_poses(F)
    if method in ROBOT_WORLD:
        A = inverse_poses(Tm)
        flag = getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{method.upper()}")
        Rx, tx, Rz, tz = cv2.calibrateRobotWorldHandEye(Rs(A), ts(A), Rs(Fi), ts(Fi), method=flag)
        return _T(Rx, tx), np.linalg.inv(_T(Rz, tz))
    flag = getattr(cv2, f"CALIB_HAND_EYE_{method.upper()}")
    R, t = cv2.calibrateHandEye(Rs(Fi), ts(Fi), Rs(Tm), ts(Tm), method=flag)
    X = np.linalg.inv(_T(R, t))
    Zs = np.matmul(np.matmul(Fi, np.linalg.inv(X)), Tm)
    return X, _T(_project_so3(Zs[:, :3, :3].sum(0)), Zs[:, :3, 3].mean(0))


def methods_of(cv2):
    return [] if cv2 is None else [f"robot-world {m}" for m in ROBOT_WORLD] + [f"hand-eye {m}" for m in HAND_EYE]


def _cv_method(cv2, name, F, Tm):
    return opencv_frames(cv2, name.split()[-1], F, Tm)


def check_conventions(cv2):
    """Every OpenCV method on noise-free synthetic eye-to-hand data (UR5, 12 poses): max |X - X_true|, |Z - Z_true|
    per method; RuntimeError when one exceeds CONVENTION_TOL."""
    from kinecal.problems.hand_eye import _example_setup
    from kinecal.models import transforms as tf

    chain, rows, F, C, truth = _example_setup("eye_to_hand", n=12, seed=5, noise_m=0, noise_rad=0)
    X_true, Z_true = tf.inv(truth["T_base_camera"]), truth["T_flange_marker"]
    out = {}
    for name in methods_of(cv2):
        X, Z = _cv_method(cv2, name, F, C)
        out[name] = float(max(np.abs(X - X_true).max(), np.abs(Z - Z_true).max()))
    bad = {k: v for k, v in out.items() if not v < CONVENTION_TOL}
    if bad:
        raise RuntimeError(f"OpenCV's direction conventions are not reproduced on noise-free data (max error > "
                           f"{CONVENTION_TOL}): {bad}; this study's mapping of their inputs is wrong for this "
                           f"OpenCV version ({cv2.__version__})")
    return out


def refine(chain, rows, X, Z):
    """Unweighted least squares (1 mm ~ 1 mrad, l2) of both frames from (X, Z): the hand_eye problem."""
    from kinecal.problems.hand_eye import HandEyeOptions, hand_eye, vector_from_pose
    from kinecal.solvers import solve

    x0 = dict(zip([f"base.{c}" for c in ("x", "y", "z", "rx", "ry", "rz")], vector_from_pose(X)))
    x0.update(zip([f"tool.{c}" for c in ("x", "y", "z", "rx", "ry", "rz")], vector_from_pose(Z)))
    p = hand_eye(chain, rows, HandEyeOptions(x0=x0))
    sol = solve(p, stats=False)
    fr = p.answer(sol).frames
    return np.linalg.inv(fr["T_base_camera"]), fr["T_flange_marker"], bool(sol.success)


def _held_out(chain, X, Z, rows):
    from kinecal.problems.hand_eye import poses_from_y
    from kinecal.problems.metrics import pose_distance

    from kinecal.problems.hand_eye import flange_poses
    F = flange_poses(chain, rows.q)
    return pose_distance(np.matmul(np.matmul(X, F), Z), poses_from_y(rows.y))


def real_ur10(cv2, quick, log=print):
    """Per-method pooled held-out RMS on the UR10 file (module docstring); (table rows, per-row errors)."""
    import pandas as pd

    from kinecal.models import load_robot
    from kinecal.problems import parse_loss, read_table, to_arrays
    from kinecal.problems.metrics import rms_metrics
    from .calibration import fold_of_rows
    from .datasets import resolve
    from .hand_eye_job import _fit, hand_eye_calibrate

    chain = load_robot(resolve(UR10["robot"], "robot"), UR10["base_frame"], UR10["tool_frame"])
    rows = to_arrays(read_table(resolve(UR10["data"], "data")), chain, "pose", warn=lambda *a: None)
    n, k = len(rows), 5
    fold = fold_of_rows(n, k)
    idx = np.arange(n)
    errs = {}
    for f in range(k):
        tr, va = rows.subset(idx[fold != f]), rows.subset(idx[fold == f])
        from kinecal.problems.hand_eye import flange_poses
        F = flange_poses(chain, tr.q)
        from kinecal.problems.hand_eye import poses_from_y

        Tm = poses_from_y(tr.y)
        for name in methods_of(cv2):
            X, Z = _cv_method(cv2, name, F, Tm)
            errs.setdefault(f"OpenCV {name}", []).append((va.index, *_held_out(chain, X, Z, va)))
            Xr, Zr, ok = refine(chain, tr, X, Z)
            errs.setdefault(f"OpenCV {name} + LS", []).append((va.index, *_held_out(chain, Xr, Zr, va)))
        fr, sol, _, _ = _fit(chain, tr, "eye_to_hand", "absolute", parse_loss("l2"))
        X, Z = np.linalg.inv(fr["T_base_camera"]), fr["T_flange_marker"]
        errs.setdefault(PATH, []).append((va.index, *_held_out(chain, X, Z, va)))
    per_row = []
    for method, parts in errs.items():
        for ix, p, r in parts:
            per_row += [{"method": method, "row": int(i), "pos_mm": a * 1e3, "rot_deg": np.degrees(b)}
                        for i, a, b in zip(ix, p, r)]
    # the path's own CV agrees with this loop (same folds, same fits): a check of the two code paths
    he = hand_eye_calibrate(**{k2: UR10[k2] for k2 in ("robot", "data", "base_frame", "tool_frame")},
                            setup="eye_to_hand", cv=5)
    if not quick:
        from . import calibrate

        cal = calibrate(**UR10, measure="pose", cv=5)
        for label, key in (("kinecal calibrate: frames only (noise from the full model)", "frames_only"),
                           (CHAIN, "calibrated")):
            d = cal.cv_rows
            per_row += [{"method": label, "row": int(r), "pos_mm": float(a), "rot_deg": float(b)}
                        for r, a, b in zip(d["row"], d[f"pos_mm_{key}"], d[f"rot_deg_{key}"])]
    df = pd.DataFrame(per_row)
    table = []
    for method, g in df.groupby("method", sort=False):
        m = rms_metrics(g["pos_mm"].to_numpy() * 1e-3, np.radians(g["rot_deg"].to_numpy()))
        table.append({"method": method, **m, "n_rows": len(g)})
    return table, df, he.result["metrics"]["cv"]


# -- the rotation criterion: the weighting of rotation against position ------------------------------------------
PARETO_SCALES = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 4.0)
SIM_VARIANTS = ("ML, rotation per axis (the path)", "ML, one rotation level", "ML iterated to its fixed point",
                "unweighted (1 mm ~ 1 mrad)")


def _ur10_rows():
    from kinecal.models import load_robot
    from kinecal.problems import read_table, to_arrays
    from .datasets import resolve

    chain = load_robot(resolve(UR10["robot"], "robot"), UR10["base_frame"], UR10["tool_frame"])
    return chain, to_arrays(read_table(resolve(UR10["data"], "data")), chain, "pose", warn=lambda *a: None)


def _frames_fit(chain, tr, sig, x0=None):
    """(X, Z, solution, problem) of the l2 frames-only fit of eye-to-hand rows at noise levels sig = (m, rad)."""
    from kinecal.problems.hand_eye import HandEyeOptions, hand_eye
    from kinecal.solvers import solve
    from kinecal.models import transforms as tf

    p = hand_eye(chain, tr, HandEyeOptions(sigma_pos_m=sig[0], sigma_rot_rad=sig[1], x0=x0))
    sol = solve(p, stats=False)
    fr = p.answer(sol).frames
    return tf.inv(fr["T_base_camera"]), fr["T_flange_marker"], sol, p


def _weighted_variants(chain, tr, scales=(), variants=SIM_VARIANTS):
    """{label: (X, Z)} of frames-only fits of `tr` (eye-to-hand) weighted as the path does (a first fit at 1 mm /
    1 mrad, its residuals' noise levels, a second fit from the first's estimate) with the rotation levels times each
    of `scales` ("rotation levels x k"), and the weighting variants SIM_VARIANTS."""
    from .hand_eye_job import noise_from_residuals

    X0, Z0, s0, p0 = _frames_fit(chain, tr, (1e-3, 1e-3))
    x0 = {k: v for k, v in zip(s0.names, s0.x) if k in p0.free_names}
    sp, sr = noise_from_residuals(chain, tr, s0, False)
    out = {}
    for k in scales:
        out[f"rotation levels x {k:g}"] = _frames_fit(chain, tr, (sp, tuple(k * np.array(sr))), x0)[:2]
    if SIM_VARIANTS[0] in variants:
        out[SIM_VARIANTS[0]] = _frames_fit(chain, tr, (sp, sr), x0)[:2]
    if SIM_VARIANTS[1] in variants:
        out[SIM_VARIANTS[1]] = _frames_fit(chain, tr, (sp, float(np.sqrt(np.mean(np.square(sr))))), x0)[:2]
    if SIM_VARIANTS[2] in variants:
        sig = (sp, sr)
        for _ in range(30):
            Xi, Zi, si, _ = _frames_fit(chain, tr, sig, x0)
            new = noise_from_residuals(chain, tr, si, False)
            done = np.max(np.abs(np.r_[new[0], new[1]] / np.r_[sig[0], sig[1]] - 1)) < 1e-6
            sig = new
            if done:
                break
        out[SIM_VARIANTS[2]] = (Xi, Zi)
    if SIM_VARIANTS[3] in variants:
        out[SIM_VARIANTS[3]] = (X0, Z0)
    return out


def _pooled_cv(chain, rows, fits, k=5):
    """{label: (pos_rms_mm, rot_rms_deg)} pooled over the held-out rows of K folds (row i in fold i mod K) of the
    fits fits(train rows) -> {label: (X, Z)} returns."""
    from kinecal.problems.metrics import rms_metrics
    from .calibration import fold_of_rows

    fold, idx, errs = fold_of_rows(len(rows), k), np.arange(len(rows)), {}
    for f in range(k):
        tr, va = rows.subset(idx[fold != f]), rows.subset(idx[fold == f])
        for label, (X, Z) in fits(tr).items():
            errs.setdefault(label, []).append(_held_out(chain, X, Z, va))
    out = {}
    for label, e in errs.items():
        m = rms_metrics(np.concatenate([a for a, _ in e]), np.concatenate([b for _, b in e]))
        out[label] = (m["pos_rms_mm"], m["rot_rms_deg"])
    return out


def weighting_pareto(scales=PARETO_SCALES):
    """The UR10's pooled held-out (position mm, rotation deg) when the path's rotation noise levels are scaled by k
    (k < 1 weighs rotation more, k = 1 is the path's ML weighting): rows of a table."""
    chain, rows = _ur10_rows()
    res = _pooled_cv(chain, rows, lambda tr: _weighted_variants(chain, tr, scales, ()))
    return [{"rotation_level_scale": k, "pos_rms_mm": res[f"rotation levels x {k:g}"][0],
             "rot_rms_deg": res[f"rotation levels x {k:g}"][1]} for k in scales]


def weighting_simulation(cv2, seeds):
    """The weighting variants (and OpenCV Tsai) on data simulated like the UR10 file: its 23 configurations, its
    frames (the path's fit of all rows), noise at the levels of that fit's residuals (position per component, rotation
    per marker axis); the same 5-fold pooled held-out RMS per seed. Returns per-seed rows. Designed here, before the
    UR10's held-out numbers of any variant were looked at."""
    from kinecal.problems import parse_loss
    from kinecal.problems.hand_eye import flange_poses, poses_from_y
    from .hand_eye_job import _fit

    chain, rows = _ur10_rows()
    fr, _, sig, _ = _fit(chain, rows, "eye_to_hand", "absolute", parse_loss("l2"))
    F = flange_poses(chain, rows.q)
    T0 = np.matmul(np.matmul(np.linalg.inv(fr["T_base_camera"]), F), fr["T_flange_marker"])

    def fits(tr):
        out = _weighted_variants(chain, tr)
        if cv2 is not None:
            out["OpenCV hand-eye Tsai"] = opencv_frames(cv2, "Tsai", flange_poses(chain, tr.q), poses_from_y(tr.y))
        return out

    return _simulated_sessions(chain, rows, lambda rng: T0, sig, fits, seeds)


JOINT_ERROR = 1e-3  # [m] / [rad] per joint parameter of the chain_levels simulation


def chain_levels_simulation(cv2, seeds, joint_error=JOINT_ERROR):
    """The path's weighting (noise levels from the frames-only residuals) against levels="chain" (from a Cauchy fit
    of the full chain: hand_eye_job.chain_noise_levels) on UR10-like data with joint errors the frames cannot absorb:
    weighting_simulation's configurations, frames and noise, every non-frame parameter of the chain off by
    N(0, joint_error) (m or rad) per seed; the same 5-fold pooled held-out RMS. Per-seed rows. The case the
    principle (issue 16's simulated design, Calibrator.model_noise_levels) is for: decided here, not on the UR10."""
    from kinecal.problems import parse_loss
    from kinecal.problems.hand_eye import flange_poses, frame_names, poses_from_y
    from .hand_eye_job import _fit

    chain, rows = _ur10_rows()
    _, sol, sig, _ = _fit(chain, rows, "eye_to_hand", "absolute", parse_loss("l2"))
    names, frames = list(chain.params.names), set(frame_names(chain))
    joints = [i for i, n in enumerate(names) if n not in frames]

    def fits(tr):
        out = {}
        for label, lv in ((SIM_VARIANTS[0], "frames"), (CHAIN_LEVELS, "chain")):
            fr, _, _, _ = _fit(chain, tr, "eye_to_hand", "absolute", parse_loss("l2"), levels=lv)
            out[label] = (np.linalg.inv(fr["T_base_camera"]), fr["T_flange_marker"])
        if cv2 is not None:
            out["OpenCV hand-eye Tsai"] = opencv_frames(cv2, "Tsai", flange_poses(chain, tr.q), poses_from_y(tr.y))
        return out

    def truth(rng):  # every non-frame parameter off by N(0, joint_error), drawn before the noise
        x = np.asarray(sol.x, float).copy()
        x[joints] += rng.normal(0, joint_error, len(joints))
        return chain.fk_many(rows.q, x)

    return _simulated_sessions(chain, rows, truth, sig, fits, seeds)


def _simulated_sessions(chain, rows, truth, sig, fits, seeds):
    """Per-seed rows (seed, method, pooled held-out RMS) of `fits` on sessions simulated at the rows'
    configurations: seed s draws rng = default_rng(100 + s), the true poses truth(rng), then noise of sd sig[0] [m]
    per position component and sig[1] [rad] per marker axis."""
    import pandas as pd

    from kinecal.problems import rows_from_arrays
    from kinecal.problems.hand_eye import noisy_poses

    out = []
    for s in range(seeds):
        rng = np.random.default_rng(100 + s)
        T0 = truth(rng)
        n = len(T0)
        Tn = noisy_poses(T0, rng.normal(0, sig[0], (n, 3)), rng.normal(0, 1, (n, 3)) * np.asarray(sig[1]))
        for label, (pos, rot) in _pooled_cv(chain, rows_from_arrays(rows.q, Tn, "pose"), fits).items():
            out.append({"seed": s, "method": label, "pos_rms_mm": pos, "rot_rms_deg": rot})
    return pd.DataFrame(out)


def _paired_gap(sim, a, b):
    """{column: (mean of a - b over seeds, its standard error)} for the held-out RMS columns."""
    d = sim.pivot(index="seed", columns="method")
    out = {}
    for c in ("pos_rms_mm", "rot_rms_deg"):
        x = d[c][a] - d[c][b]
        out[c] = (float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan"))
    return out


def _sim_summary(sim):
    """Per method: mean held-out RMS (and its standard error over seeds), mean gap to the seed's best rotation RMS,
    the fraction of seeds where that gap exceeds 0.02 deg and where the method has the lowest position RMS."""
    best_rot = sim.groupby("seed")["rot_rms_deg"].transform("min")
    best_pos = sim.groupby("seed")["pos_rms_mm"].transform("min")
    d = sim.assign(gap=sim.rot_rms_deg - best_rot, lowest=sim.pos_rms_mm <= best_pos)
    n = d.seed.nunique()
    g = d.groupby("method", sort=False)
    return [{"method": m, "pos_rms_mm": float(x.pos_rms_mm.mean()), "pos_se": float(x.pos_rms_mm.std() / np.sqrt(n)),
             "rot_rms_deg": float(x.rot_rms_deg.mean()), "rot_se": float(x.rot_rms_deg.std() / np.sqrt(n)),
             "rot_gap_to_best_deg": float(x.gap.mean()), "p_gap_over_0.02": float((x.gap > 0.02).mean()),
             "p_lowest_position": float(x.lowest.mean()), "seeds": n} for m, x in g]


def _flip(R, rng):
    """A flipped detection: R turned by 30-90 deg about a random axis in the marker's x-y plane."""
    from kinecal.problems.hand_eye import _exp

    phi = rng.uniform(0, 2 * np.pi)
    axis = np.array([np.cos(phi), np.sin(phi), 0.0]) * np.radians(rng.uniform(30, 90))
    return R @ _exp(axis)[:3, :3]


def robustness(cv2, draws, log=print):
    """Errors of X and Z against the truth per method and outlier fraction (module docstring)."""
    import pandas as pd

    from kinecal.models import load_robot, transforms as tf
    from kinecal.problems import parse_loss, rows_from_arrays, simulate
    from kinecal.problems.hand_eye import noisy_poses, pose_from_vector
    from kinecal.problems.metrics import pose_distance
    from .hand_eye_job import _fit
    from .progress import Progress

    chain = load_robot("ur5", model="placement")
    out = []
    bar = Progress(draws, "hand_eye robustness: draws")
    for d in range(draws):
        rng = np.random.default_rng(1000 + d)
        Q = simulate.random_configurations(chain, 30, rng)
        from kinecal.problems.hand_eye import flange_poses
        F = flange_poses(chain, Q)
        X = pose_from_vector(np.concatenate([rng.normal(0, 0.5, 3) + [1.5, 0, 1], rng.uniform(-np.pi, np.pi, 3)]))
        Z = pose_from_vector(np.concatenate([rng.normal(0, 0.05, 3), rng.uniform(-np.pi, np.pi, 3)]))
        T0 = np.matmul(np.matmul(X, F), Z)
        Tn = noisy_poses(T0, rng.normal(0, NOISE_M, (30, 3)), rng.normal(0, NOISE_RAD, (30, 3)))
        order = rng.permutation(30)
        for frac in FRACTIONS:
            T = Tn.copy()
            for i in order[:int(round(frac * 30))]:
                T[i, :3, :3] = _flip(T[i, :3, :3], rng)
            rows = rows_from_arrays(Q, T, "pose")
            res = {}
            for loss in LOSSES:
                try:
                    fr, sol, _, _ = _fit(chain, rows, "eye_to_hand", "absolute", parse_loss(loss))
                    res[f"kinecal {loss}"] = (tf.inv(fr["T_base_camera"]), fr["T_flange_marker"], bool(sol.success))
                except (ValueError, RuntimeError) as e:  # a failed fit is counted as failed, never dropped
                    res[f"kinecal {loss}"] = (None, None, f"{type(e).__name__}: {e}")
            for name in methods_of(cv2):
                Xc, Zc = _cv_method(cv2, name, F, T)
                res[f"OpenCV {name}"] = (Xc, Zc, True)
            for method, (Xe, Ze, ok) in res.items():
                if Xe is None or ok is not True:  # an exception or success=False: failed, not in the averages
                    out.append({"draw": d, "outlier_fraction": frac, "method": method,
                                "ok": str(ok) if Xe is None else "success=False"})
                    continue
                px, rx = pose_distance(Xe, X)
                pz, rz = pose_distance(Ze, Z)
                out.append({"draw": d, "outlier_fraction": frac, "method": method, "ok": str(ok),
                            "X_pos_mm": px * 1e3, "X_rot_deg": np.degrees(rx), "Z_pos_mm": pz * 1e3,
                            "Z_rot_deg": np.degrees(rz)})
        bar.step()
    bar.close()
    return pd.DataFrame(out)


def _paired_ratios(d, cols):
    """({fraction: {col: mean error / mean clean error}}, the same: its Monte Carlo standard error) for the outlier
    fractions up to 10 % of one method's draws `d` (rows of successful fits), paired by draw (the same poses and
    noise, outliers added): se of R = mean(a) / mean(a0) by the delta method, sd(a - R a0) / (sqrt(n) mean(a0))."""
    clean = d[d.outlier_fraction == 0.0].set_index("draw")
    ratios, se = {}, {}
    for f in [f for f in FRACTIONS if 0 < f <= 0.10]:
        cur = d[d.outlier_fraction == f].set_index("draw")
        both = clean.index.intersection(cur.index)
        a0, a = clean.loc[both, cols], cur.loc[both, cols]
        R = a.mean() / a0.mean()
        ratios[f] = {c: float(R[c]) for c in cols}
        n = max(len(both), 2)
        se[f] = {c: float((a[c] - R[c] * a0[c]).std(ddof=1) / np.sqrt(n) / a0[c].mean()) for c in cols}
    return ratios, se


def main(out_dir="kinecal-out/hand_eye", quick=False):
    import pandas as pd

    from .style import plt, save

    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    cv2 = opencv()
    notes = []
    if cv2 is None:
        notes.append("OpenCV not installed (pip install 'kinecal[handeye]'): its methods were skipped")
        print("hand_eye: " + notes[-1])
        conventions = None
    else:
        conventions = check_conventions(cv2)
        print(f"OpenCV {cv2.__version__}: conventions reproduced on noise-free data, max error "
              f"{max(conventions.values()):.1e}")
    table, per_row, path_cv = real_ur10(cv2, quick)
    per_row.to_csv(os.path.join(out_dir, "ur10_cv_rows.csv"), index=False)
    tab = pd.DataFrame(table)
    tab.to_csv(os.path.join(out_dir, "ur10_cv.csv"), index=False)
    print("UR10, 5 folds (row i in fold i mod 5), held-out RMS pooled over the 23 rows")
    print(f"{'method':62s}{'pos mm':>9s}{'rot deg':>9s}")
    for r in table:
        print(f"{r['method']:62s}{r['pos_rms_mm']:9.3f}{r['rot_rms_deg']:9.3f}")
    loop = next(r for r in table if r["method"] == PATH)
    if abs(loop["pos_rms_mm"] - path_cv["pos_rms_mm"]) > 1e-9 or abs(loop["rot_rms_deg"] - path_cv["rot_rms_deg"]) > 1e-9:
        raise RuntimeError(f"the study's folds and kinecal handeye --cv 5 disagree: {loop} vs {path_cv}")
    frames_only = [r for r in table if r["method"] != CHAIN]  # the two frames alone (the chain row adds joints)
    best_pos = min(frames_only, key=lambda r: r["pos_rms_mm"])
    best_rot = min(frames_only, key=lambda r: r["rot_rms_deg"])
    real_claims = {"lowest_position": best_pos["method"], "lowest_rotation": best_rot["method"],
                   "path_rotation_over_best_deg": loop["rot_rms_deg"] - best_rot["rot_rms_deg"]}
    print(f"frames only: lowest position RMS {best_pos['method']}; lowest rotation RMS {best_rot['method']} "
          f"({best_rot['rot_rms_deg']:.3f} deg; the path {real_claims['path_rotation_over_best_deg']:+.3f} deg)")
    # the rotation criterion: weighting variants designed on simulated data first, then the UR10's Pareto
    seeds = 1 if quick else 200
    sim = weighting_simulation(cv2, seeds)
    sim.to_csv(os.path.join(out_dir, "weighting_simulation.csv"), index=False)
    sim_tab = _sim_summary(sim)
    print(f"\nweighting on simulated UR10-like data ({seeds} seeds; its 23 configurations, noise at the levels of the "
          f"path's residuals): pooled held-out RMS")
    print(f"{'method':40s}{'pos mm':>9s}{'rot deg':>9s}{'gap deg':>9s}{'P>0.02':>8s}{'P pos':>7s}")
    for r in sim_tab:
        print(f"{r['method']:40s}{r['pos_rms_mm']:9.3f}{r['rot_rms_deg']:9.4f}{r['rot_gap_to_best_deg']:9.4f}"
              f"{r['p_gap_over_0.02']:8.2f}{r['p_lowest_position']:7.2f}")
    csim = chain_levels_simulation(cv2, seeds)
    csim.to_csv(os.path.join(out_dir, "chain_levels_simulation.csv"), index=False)
    csim_tab = _sim_summary(csim)
    csim_gap = _paired_gap(csim, CHAIN_LEVELS, SIM_VARIANTS[0])
    print(f"\nwith joint errors of {JOINT_ERROR * 1e3:g} mm / mrad the frames cannot absorb ({seeds} seeds): the path's "
          f"levels against those of a robust full-chain fit")
    for r in csim_tab:
        print(f"{r['method']:40s}{r['pos_rms_mm']:9.3f}{r['rot_rms_deg']:9.4f}{r['rot_gap_to_best_deg']:9.4f}"
              f"{r['p_gap_over_0.02']:8.2f}{r['p_lowest_position']:7.2f}")
    print(f"full-chain levels minus the path's (paired): {csim_gap['pos_rms_mm'][0]:+.4f} mm, "
          f"{csim_gap['rot_rms_deg'][0]:+.4f} deg")
    pareto = weighting_pareto((0.5, 1.0, 2.0) if quick else PARETO_SCALES)
    pd.DataFrame(pareto).to_csv(os.path.join(out_dir, "ur10_weighting_pareto.csv"), index=False)
    print("UR10 held-out RMS with the path's rotation noise levels scaled by k (k = 1: the path)")
    for r in pareto:
        print(f"  k {r['rotation_level_scale']:5.2f}: {r['pos_rms_mm']:.3f} mm, {r['rot_rms_deg']:.4f} deg")
    others = [r for r in frames_only if r["method"] != PATH]
    best_other_pos = min(r["pos_rms_mm"] for r in others) if others else float("inf")
    real_claims.update({
        "rotation_within_0.02_deg_of_best": bool(real_claims["path_rotation_over_best_deg"] <= 0.02),
        # a weighting that would meet both parts (chosen on these held-out numbers, it would be tuning on the test)
        "pareto_scales_meeting_both": [r["rotation_level_scale"] for r in pareto if r["pos_rms_mm"] < best_other_pos
                                       and r["rot_rms_deg"] <= best_rot["rot_rms_deg"] + 0.02],
        "best_other_position_mm": best_other_pos})
    print(f"rotation within 0.02 deg of the best: {real_claims['rotation_within_0.02_deg_of_best']}; scales k "
          f"meeting both parts: {real_claims['pareto_scales_meeting_both'] or 'none'} (next-best position "
          f"{best_other_pos:.3f} mm)")
    draws = 4 if quick else 200
    rob = robustness(cv2, draws)
    rob.to_csv(os.path.join(out_dir, "robustness_draws.csv"), index=False)
    ok = rob[rob["X_pos_mm"].notna()] if "X_pos_mm" in rob else rob.iloc[:0]
    cols = ["X_pos_mm", "X_rot_deg", "Z_pos_mm", "Z_rot_deg"]
    rtab = ok.groupby(["method", "outlier_fraction"], sort=False)[cols].mean().reset_index()
    failed = rob.groupby(["method", "outlier_fraction"], sort=False)["X_pos_mm"].apply(
        lambda s: int(s.isna().sum())).reset_index(name="failed")
    rtab = rtab.merge(failed, on=["method", "outlier_fraction"], how="right")
    rtab.to_csv(os.path.join(out_dir, "robustness.csv"), index=False)
    print(f"\nrobustness: UR5 eye-to-hand, 30 poses, {draws} draws, mean error against the truth "
          f"(X = camera <- base, Z = flange <- marker)")
    print(f"{'method':34s}{'outliers':>9s}{'X mm':>9s}{'X deg':>9s}{'Z mm':>9s}{'Z deg':>9s}{'failed':>7s}")
    for r in rtab.to_dict(orient="records"):
        print(f"{r['method']:34s}{100 * r['outlier_fraction']:8.0f}%" + "".join(
            f"{r[c]:9.3g}" for c in cols) + f"{r['failed']:7d}")
    claims = {}
    for loss in LOSSES:
        m = rtab[rtab.method == f"kinecal {loss}"].set_index("outlier_fraction")
        clean = m.loc[0.0]
        worst = m.loc[[f for f in FRACTIONS if f <= 0.10]].max()
        ratios, se = _paired_ratios(ok[ok.method == f"kinecal {loss}"], cols)
        claims[f"kinecal {loss}"] = {
            "worst_up_to_10pct_over_clean": {c: float(worst[c] / clean[c]) for c in cols},
            "within_20pct": bool(all(worst[c] <= 1.2 * clean[c] for c in cols)),
            # the same up to three Monte Carlo standard errors of each ratio (the quick study's few draws)
            "within_20pct_at_mc_error": bool(all(ratios[f][c] <= 1.2 + 3 * se[f][c] for f in ratios for c in cols)),
            "failed_up_to_10pct": int(m.loc[[f for f in FRACTIONS if f <= 0.10], "failed"].sum())}
    p = plt()
    fig, axes = p.subplots(1, 2, figsize=(10, 3.8))
    for method, g in rtab.groupby("method", sort=False):
        style = "o-" if method.startswith("kinecal") else "s--"
        axes[0].semilogy(100 * g.outlier_fraction, g.X_pos_mm, style, ms=3.5, label=method)
        axes[1].semilogy(100 * g.outlier_fraction, g.X_rot_deg, style, ms=3.5, label=method)
    axes[0].set_xlabel("flipped detections [%]")
    axes[1].set_xlabel("flipped detections [%]")
    axes[0].set_ylabel("camera frame X: position error [mm]")
    axes[1].set_ylabel("camera frame X: rotation error [deg]")
    axes[1].legend(fontsize=6)
    fig.suptitle(f"UR5 eye-to-hand, 30 poses, noise 0.2 mm / 0.02 deg, {draws} draws: error of X against the truth")
    figs = save(fig, os.path.join(out_dir, "robustness"), pdf=not quick)
    summary = {"ur10_cv": table, "path_cv": path_cv, "ur10_claims": real_claims, "weighting_simulation": sim_tab,
               "chain_levels_simulation": csim_tab, "chain_levels_minus_path": csim_gap,
               "ur10_weighting_pareto": pareto, "opencv": None if cv2 is None else cv2.__version__,
               "conventions_max_error": conventions, "robustness": rtab.to_dict(orient="records"),
               "robust_claims": claims, "notes": notes, "figures": figs, "quick": quick,
               "runtime_s": time.perf_counter() - t0}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1, default=float)
    return summary


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "kinecal-out/hand_eye", quick="--quick" in sys.argv)
