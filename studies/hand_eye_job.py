"""kinecal handeye: the two frames of a camera-robot setup from a measurement table, the joints at nominal.

    kinecal handeye --setup eye-to-hand --robot ROBOT.urdf --data DATA.csv --base-frame B --tool-frame T --cv 5
    from kinecal.studies.hand_eye_job import hand_eye_calibrate
    he = hand_eye_calibrate(robot=..., data=..., setup="eye_in_hand", form="motion", cv=5)
    he.frames["T_flange_camera"], he.result, he.rows, he.cv_rows; he.save("out/")

The table is the one ``kinecal calibrate`` reads (joint columns, then the marker's or board's pose in the camera:
x,y,z and roll,pitch,yaw / qw,qx,qy,qz / rvx,rvy,rvz). Problems ``hand_eye`` (absolute poses) and
``hand_eye_motion`` (A X = X B) of kinecal.problems.hand_eye, solved by kinecal.solvers.solve.

Weights: the fit runs twice, first at 1 mm / 1 mrad, then at the noise levels its residuals give (one sd for position
[m], one per rotation axis of the measured frame [rad], dof-corrected; medians for a robust loss). Errors per row
are those of the camera's own measurement: position |p_pred - p_meas| [mm] and the angle of R_meas' R_pred [deg] of
the predicted camera-to-marker (or camera-to-board) pose. Cross-validation: row i in fold i mod K, every fold's fit
(noise levels included) from its training rows only; the motion form predicts a held-out row with the board pose
averaged over the training rows (its rotation projected onto SO(3)).
"""
from __future__ import annotations

import json
import os

import numpy as np

SETUP_FLAGS = {"eye-to-hand": "eye_to_hand", "eye-in-hand": "eye_in_hand"}
# the transform each parameter block of the fit is (result.json 'parameters'; T_a_b: frame b in frame a)
PARAMETER_TRANSFORMS = {("eye_to_hand", "absolute"): {"base": "T_camera_base", "tool": "T_flange_marker"},
                        ("eye_in_hand", "absolute"): {"base": "T_board_base", "tool": "T_flange_camera"},
                        ("eye_in_hand", "motion"): {"X": "T_flange_camera"}}
FORMS = ("absolute", "motion")


def add_arguments(parser):
    parser.add_argument("--setup", required=True, choices=tuple(SETUP_FLAGS),
                        help="eye-to-hand: fixed camera, marker on the tool (the table: marker in camera); "
                             "eye-in-hand: camera on the flange, fixed board (the table: board in camera)")
    parser.add_argument("--form", default="absolute", choices=FORMS,
                        help="absolute: both frames from the absolute poses; motion (eye-in-hand): A X = X B over "
                             "consecutive rows, the board's pose not estimated [absolute]")
    parser.add_argument("--robot", default="ur5", help="example-robot-data name, URDF, kinecal-data:NAME [ur5]")
    parser.add_argument("--data", required=True, help="measurement table (CSV or Parquet), kinecal-data:NAME")
    parser.add_argument("--base-frame", default=None, help="robot base frame [robot default]")
    parser.add_argument("--tool-frame", default=None, help="flange (tool) frame the camera/marker is fixed to")
    parser.add_argument("--cv", type=int, default=0, help="K-fold cross-validation, row i in fold i mod K [off]")
    parser.add_argument("--loss", default="l2", help="l2 | huber[:C] | cauchy[:C] | trim:K [l2]")
    parser.add_argument("--camera-frame", default="camera", help="name of the camera frame in the ROS files")
    parser.add_argument("--target-frame", default=None, help="name of the marker/board frame [marker|board]")
    parser.add_argument("--out", default=os.path.join("kinecal-out", "handeye"), help="output directory")


class HandEye:
    """A hand-eye calibration: frames {name: 4x4} (T_a_b: frame b in frame a), their standard errors, the
    per-row and cross-validated errors, the result dict (result.json)."""

    def __init__(self, result, frames, rows, cv_rows, ros_frames):
        self.result, self.frames, self.rows, self.cv_rows, self.ros_frames = result, frames, rows, cv_rows, ros_frames
        self.saved_to = None

    def save(self, out_dir):
        """result.json (last), residuals.csv, residuals_cv.csv (with --cv), calibrated_frames.urdf,
        static_transforms.yaml, static_transform_publisher.sh; every file atomically."""
        from kinecal.models.common import atomic_write
        from kinecal.models.ros_export import fixed_joints_urdf, static_transform_command, tf_static_yaml

        os.makedirs(out_dir, exist_ok=True)
        for stale in ("result.json", "residuals_cv.csv"):
            if os.path.exists(os.path.join(out_dir, stale)):
                os.remove(os.path.join(out_dir, stale))
        atomic_write(os.path.join(out_dir, "residuals.csv"), lambda t: self.rows.to_csv(t, index=False),
                     binary_path=True)
        if self.cv_rows is not None:
            atomic_write(os.path.join(out_dir, "residuals_cv.csv"), lambda t: self.cv_rows.to_csv(t, index=False),
                         binary_path=True)
        comment = f"kinecal handeye ({self.result['setup']}, {self.result['form']} form)"
        files = {
            "calibrated_frames.urdf": fixed_joints_urdf(self.ros_frames, comment=comment),
            "static_transforms.yaml": tf_static_yaml(self.ros_frames),
            "static_transform_publisher.sh": "#!/bin/sh\n# " + comment + "\n" + "".join(
                static_transform_command(f) + " &\n" for f in self.ros_frames) + "wait\n",
        }
        for name, text in files.items():
            atomic_write(os.path.join(out_dir, name), lambda f, t=text: f.write(t))
        self.result["exports"] = sorted(files)

        def dump(f):
            json.dump(self.result, f, indent=1)

        atomic_write(os.path.join(out_dir, "result.json"), dump)
        self.saved_to = out_dir
        return out_dir


def noise_from_residuals(chain, rows, sol, robust: bool, n_free=None):
    """(sd position [m], sd per rotation axis [rad]) of a fit's residuals (kinecal.problems row errors of the
    rows it was fitted to), dof-corrected by the free parameters (``n_free``, default the solution's free count;
    dof = 1 - n_free / (6 N), at least 0.2); medians for a robust loss (|dp| / 1.5382, |rv| / 0.6745)."""
    from kinecal.problems.hand_eye import poses_from_y

    T_pred = chain.fk_many(rows.q, sol.x)  # the chain rows' model X F Z
    T_m = poses_from_y(rows.y)
    from kinecal.models import transforms as tf

    dp = T_pred[:, :3, 3] - T_m[:, :3, 3]
    rv = tf.rotation_logs(np.matmul(T_m[:, :3, :3].transpose(0, 2, 1), T_pred[:, :3, :3]))
    dof = max(1.0 - (int(sol.free.sum()) if n_free is None else int(n_free)) / (6.0 * len(rows)), 0.2)
    if robust:
        sm = np.median(np.linalg.norm(dp, axis=1)) / 1.5382 / np.sqrt(dof)
        sr = np.median(np.abs(rv), axis=0) / 0.6745 / np.sqrt(dof)
    else:
        sm = np.sqrt(np.mean(dp ** 2) / dof)
        sr = np.sqrt(np.mean(rv ** 2, axis=0) / dof)
    return max(float(sm), 1e-7), tuple(float(v) for v in np.maximum(sr, 1e-8))


CHAIN_CAUCHY = "cauchy"  # the loss of the full-chain fit that levels="chain" takes the noise levels from
NOISE_LEVELS = ("frames", "chain")


def chain_noise_levels(chain, crows, sig_frames, x0):
    """(noise levels, None) or (sig_frames, reason) of levels="chain": the residuals of a robust fit of the full
    chain (every parameter of `chain` free, the unidentifiable ones fixed by the solver, Cauchy loss, weights from
    the frames-only levels `sig_frames`, started at the frames-only estimates `x0`), as medians (sd position [m] from
    the median |dp| / 1.5382, sd per rotation axis [rad] from the median |rv| / 0.6745, dof 1 - rank / (6 N)), each
    at most its frames-only level. The frames-only residuals hold the joints' errors, which the frames cannot absorb:
    they overstate the noise (issue 16's simulated design, Calibrator.model_noise_levels, there by plain least
    squares; Cauchy here so that flipped detections do not set the levels). `crows`: the chain rows (chain_rows).
    When the rows cannot support the full chain (fewer measured components than free parameters, or fewer than
    rank + 3: calibrate's test) or its fit fails, the frames-only levels stay."""
    from kinecal.problems import parse_loss
    from kinecal.problems.open_chain_ls import OpenChainOptions, open_chain_ls
    from kinecal.solvers import solve
    from kinecal.solvers.diagnostics import IdentifiabilityError

    spec = open_chain_ls(chain, crows, OpenChainOptions(x0=x0, sigma_pos_m=sig_frames[0],
                                                        sigma_rot_rad=sig_frames[1], loss=parse_loss(CHAIN_CAUCHY)))
    try:
        res = solve(spec, stats=False)
    except IdentifiabilityError:
        return sig_frames, "too few rows for the full chain"
    rank = min(int(res.free.sum()), int(res.rank)) if res.rank else int(res.free.sum())
    if not res.success or int(crows.mask.sum()) - rank < 3:
        return sig_frames, "too few rows for the full chain" if res.success else "the full-chain fit failed"
    sm, sr = noise_from_residuals(chain, crows, res, True, n_free=rank)
    sm = min(sm, sig_frames[0])
    sr = np.minimum(sr, np.broadcast_to(np.asarray(sig_frames[1], float), 3))
    return (sm, tuple(float(v) for v in sr)), None


def fit_absolute(chain, rows, setup, loss, sig=None, levels="frames"):
    """(problem, solution, noise levels) of the hand_eye problem on `rows` (as measured), weighted by `sig` or by
    the noise levels of a first fit at 1 mm / 1 mrad with the same loss (medians for a robust loss, so that outliers
    do not set them). The levels hold the joints' unmodelled errors too: for the frames-only model they are noise.
    levels="chain": then those of chain_noise_levels (a robust full-chain fit's residuals, capped at the former)."""
    from kinecal.problems.hand_eye import HandEyeOptions, chain_rows, hand_eye
    from kinecal.solvers import solve

    if levels not in NOISE_LEVELS:
        raise ValueError(f"levels '{levels}': expected one of {', '.join(NOISE_LEVELS)}")
    x0 = None
    if sig is None:
        p0 = hand_eye(chain, rows, HandEyeOptions(setup=setup, loss=loss))
        s0 = solve(p0)
        sig = noise_from_residuals(chain, chain_rows(rows, setup), s0, loss.kind != "l2")
        x0 = {k: v for k, v in zip(s0.names, s0.x) if k in p0.free_names}
        if levels == "chain":
            sig, _ = chain_noise_levels(chain, chain_rows(rows, setup), sig, x0)
    p = hand_eye(chain, rows, HandEyeOptions(setup=setup, sigma_pos_m=sig[0], sigma_rot_rad=sig[1], loss=loss,
                                             x0=x0))
    return p, solve(p), sig


def _camera_poses_absolute(chain, frames, setup, Q):
    """The camera's predicted measurement per row: T_camera_marker (eye-to-hand) or T_camera_board."""
    from kinecal.models import transforms as tf
    from kinecal.problems.hand_eye import inverse_poses

    from kinecal.problems.hand_eye import flange_poses
    F = flange_poses(chain, Q)
    if setup == "eye_to_hand":
        return np.matmul(np.matmul(tf.inv(frames["T_base_camera"]), F), frames["T_flange_marker"])
    return inverse_poses(np.matmul(np.matmul(tf.inv(frames["T_base_board"]), F), frames["T_flange_camera"]))


def board_from_motion(F, X, C):
    """T_base_board averaged over rows: mean of F_i X C_i, rotation projected onto SO(3)."""
    from kinecal.problems.frames import _project_so3

    W = np.matmul(np.matmul(F, X), C)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = _project_so3(W[:, :3, :3].sum(0)), W[:, :3, 3].mean(0)
    return out


def fit_motion(F, C, loss, sig=None):
    """(problem, solution, noise) of hand_eye_motion over consecutive rows; the solution's covariance and standard
    errors are motion_covariance's (the motions that share a row are correlated)."""
    from kinecal.models import transforms as tf
    from kinecal.problems.hand_eye import HandEyeOptions, hand_eye_motion, pose_from_vector
    from kinecal.solvers import solve

    x0 = None
    if sig is None:
        # the first fit with the same loss: a plain least-squares one would let flipped detections set the noise
        # levels (tens of mm), and the robust loss of the second fit would then down-weight nothing
        p0 = hand_eye_motion(F, C, HandEyeOptions(setup="eye_in_hand", loss=loss))
        s0 = solve(p0)
        x0 = dict(zip(s0.names, s0.x))
        X = pose_from_vector(s0.x)
        A, B = p0.q, p0.y
        from kinecal.problems.hand_eye import poses_from_y

        TA, TB = poses_from_y(A), poses_from_y(B)
        L, Rr = np.matmul(TA, X), np.matmul(X, TB)
        dp = L[:, :3, 3] - Rr[:, :3, 3]
        rv = tf.rotation_logs(np.matmul(Rr[:, :3, :3].transpose(0, 2, 1), L[:, :3, :3]))
        dof = max(1.0 - 6.0 / (6.0 * len(TA)), 0.2)
        robust = loss.kind != "l2"
        sm = (np.median(np.linalg.norm(dp, axis=1)) / 1.5382 if robust else np.sqrt(np.mean(dp ** 2))) / np.sqrt(dof)
        sr = (np.median(np.abs(rv), axis=0) / 0.6745 if robust else np.sqrt(np.mean(rv ** 2, axis=0))) / np.sqrt(dof)
        sig = (max(float(sm), 1e-7), tuple(float(v) for v in np.maximum(sr, 1e-8)))
    p = hand_eye_motion(F, C, HandEyeOptions(setup="eye_in_hand", sigma_pos_m=sig[0], sigma_rot_rad=sig[1],
                                             loss=loss, x0=x0))
    sol = solve(p)
    if sol.covariance is not None and sol.success:
        # the solver's (J'J)^-1 sigma^2 treats the motions as independent; consecutive ones share a row
        from dataclasses import replace

        from kinecal.problems.hand_eye import motion_covariance

        cov = motion_covariance(p, sol.x, sol.row_weights)[0]
        sol = replace(sol, covariance=cov, std_errors=np.sqrt(np.maximum(np.diag(cov), 0.0)))
    return p, sol, sig


def _errors(T_pred, T_meas):
    from kinecal.problems.metrics import pose_distance

    return pose_distance(T_pred, T_meas)


def _frame_std(frame_fn, sol, names):
    """Standard errors of (x, y, z [m], roll, pitch, yaw [rad]) of each frame frame_fn(x) returns, by the delta
    method: the solver's covariance of the free parameters through central differences of the map."""
    from kinecal.problems.hand_eye import vector_from_pose

    if sol.covariance is None:
        return {n: None for n in names}
    free = np.flatnonzero(sol.free)
    x = np.asarray(sol.x, float)
    out = {}
    for n in names:
        J = np.zeros((6, len(free)))
        for k, i in enumerate(free):
            h = 1e-6
            xp, xm = x.copy(), x.copy()
            xp[i] += h
            xm[i] -= h
            d = vector_from_pose(frame_fn(xp)[n]) - vector_from_pose(frame_fn(xm)[n])
            d[3:] = (d[3:] + np.pi) % (2 * np.pi) - np.pi
            J[:, k] = d / (2 * h)
        cov = J @ np.asarray(sol.covariance, float) @ J.T
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
        out[n] = {"xyz_m": sd[:3].tolist(), "rpy_rad": sd[3:].tolist()}
    return out


def _fit(chain, rows, setup, form, loss, levels="frames"):
    """(frames {name: 4x4}, solution, noise, frame_fn for the standard errors)."""
    from kinecal.problems.hand_eye import pose_from_vector, poses_from_y

    if form == "absolute":
        p, sol, sig = fit_absolute(chain, rows, setup, loss, levels=levels)

        from types import SimpleNamespace  # answer() reads a Solution's names and x only

        return (p.answer(sol).frames, sol, sig,
                lambda x: p.answer(SimpleNamespace(names=sol.names, x=x)).frames)
    from kinecal.problems.hand_eye import flange_poses
    F = flange_poses(chain, rows.q)
    C = poses_from_y(rows.y)
    p, sol, sig = fit_motion(F, C, loss)
    X = pose_from_vector(sol.x)
    return ({"T_flange_camera": X, "T_base_board": board_from_motion(F, X, C)}, sol, sig,
            lambda x: {"T_flange_camera": pose_from_vector(x)})


def _predict(chain, frames, setup, Q):
    return _camera_poses_absolute(chain, frames, setup, Q)


def hand_eye_calibrate(robot="ur5", data=None, setup="eye_to_hand", form="absolute", base_frame=None,
                       tool_frame=None, cv=0, loss="l2", camera_frame="camera", target_frame=None, log=None,
                       command=None) -> HandEye:
    """Hand-eye calibration of a measurement table (module docstring); returns a HandEye. Input errors
    (DataError, OptionError) name the culprit: the setup, the form, too few poses, rotations about parallel axes,
    missing or non-numeric columns, a residual that is a quarter of the reach (the other setup, or other units)."""
    import pandas as pd

    from kinecal.models import load_robot
    from kinecal.models.ros_export import FramePose
    from kinecal.problems import DataError, parse_loss, read_table, to_arrays
    from kinecal.problems.hand_eye import SETUPS, poses_from_y
    from kinecal.problems.metrics import rms_metrics
    from .calibration import fold_of_rows, provenance, CalibrateOptions, reach_m
    from .datasets import resolve

    log = log or (lambda *a, **k: None)
    setup = SETUP_FLAGS.get(setup, setup)
    if setup not in SETUPS:
        raise DataError(f"--setup '{setup}': expected eye-to-hand or eye-in-hand")
    if form not in FORMS:
        raise DataError(f"--form '{form}': expected absolute or motion")
    if form == "motion" and setup != "eye_in_hand":
        raise DataError("--form motion (A X = X B) is for --setup eye-in-hand (camera on the flange); eye-to-hand "
                        "data are calibrated from absolute poses (--form absolute)")
    if data is None:
        raise DataError("--data: hand-eye calibration needs a measurement table")
    robot, data = resolve(robot, "robot"), resolve(data, "data")
    L = parse_loss(loss)
    if form == "motion" and L.kind == "trim":
        raise DataError("--loss trim: not available for the motion form (a motion pairs two rows); use huber or "
                        "cauchy")
    chain = load_robot(robot, base_frame, tool_frame, "placement", (1,), (), warn=log)
    df = data if isinstance(data, pd.DataFrame) else read_table(data, warn=log)
    if not any(c in df.columns for c in ("roll", "phix1", "qw", "qw1", "rvx", "rvx1")):
        raise DataError("hand-eye calibration needs the marker's or board's orientation in the camera: columns "
                        "roll,pitch,yaw (or phix1,phiy1,phiz1), qw,qx,qy,qz or rvx,rvy,rvz beside x,y,z")
    rows = to_arrays(df, chain, "pose", warn=log)
    if cv and (cv < 2 or cv > len(rows)):
        raise DataError(f"--cv {cv}: need 2 <= K <= {len(rows)} (the number of rows)")
    from kinecal.problems.hand_eye import MIN_POSES

    if cv and len(rows) - -(-len(rows) // cv) < MIN_POSES:  # the largest fold held out: its training rows
        raise DataError(f"--cv {cv}: {len(rows)} rows leave {len(rows) - -(-len(rows) // cv)} training rows in a fold; "
                        f"a hand-eye fit needs at least {MIN_POSES}: fewer folds (or more rows)")
    T_meas = poses_from_y(rows.y)
    frames, sol, sig, frame_fn = _fit(chain, rows, setup, form, L)
    if not sol.success:
        from .calibration import SolveFailed

        raise SolveFailed(f"the hand-eye solve did not converge ({sol.status}); nothing written as a result")
    pos, rot = _errors(_predict(chain, frames, setup, rows.q), T_meas)
    rms = float(np.sqrt(np.mean(pos ** 2)))
    if rms > 0.25 * reach_m(chain):
        other = "eye-in-hand" if setup == "eye_to_hand" else "eye-to-hand"
        raise DataError(f"the fitted frames leave a position residual of {rms * 1e3:.0f} mm RMS, a quarter of the "
                        f"robot's reach or more: the data do not fit this setup (try --setup {other}), these frames "
                        f"(--base-frame, --tool-frame) or these units (x_mm, '# units: length=mm angle=deg')")
    log(f"kinecal handeye: {setup.replace('_', '-')} ({form}), {len(rows)} rows; noise {sig[0] * 1e3:.3g} mm, "
        f"{', '.join(f'{np.degrees(v):.3g}' for v in sig[1])} deg; train {rms * 1e3:.3f} mm, "
        f"{np.degrees(np.sqrt(np.mean(rot ** 2))):.4f} deg")
    w = sol.row_weights
    table = pd.DataFrame({"row": rows.index.astype(int), "pos_mm": pos * 1e3, "rot_deg": np.degrees(rot)})
    if form == "absolute" and w is not None:
        table["robust_weight"] = np.asarray(w, float)
    cv_rows, cv_metrics = None, None
    if cv:
        fold = fold_of_rows(len(rows), cv)
        idx = np.arange(len(rows))
        parts = []
        for f in range(cv):
            tr, va = rows.subset(idx[fold != f]), rows.subset(idx[fold == f])
            fr_f, sol_f, _, _ = _fit(chain, tr, setup, form, L)
            p, r = _errors(_predict(chain, fr_f, setup, va.q), poses_from_y(va.y))
            parts.append(pd.DataFrame({"row": va.index.astype(int), "fold": f, "pos_mm": p * 1e3,
                                       "rot_deg": np.degrees(r), "success": bool(sol_f.success)}))
        cv_rows = pd.concat(parts, ignore_index=True).sort_values("row").reset_index(drop=True)
        cv_metrics = rms_metrics(cv_rows["pos_mm"].to_numpy() * 1e-3, np.radians(cv_rows["rot_deg"].to_numpy()))
        log(f"cv ({cv} folds): {cv_metrics['pos_rms_mm']:.3f} mm, {cv_metrics['rot_rms_deg']:.4f} deg")
    names = list(frames)
    std = _frame_std(frame_fn, sol, [n for n in names if n in frame_fn(np.asarray(sol.x, float))])
    target = target_frame or ("marker" if setup == "eye_to_hand" else "board")
    sk = chain.skeleton
    link = {"base": sk.base_frame, "flange": sk.tool_frame, "camera": camera_frame, "marker": target,
            "board": target}
    ros = []
    for n in names:
        _, a, b = n.split("_")
        ros.append(FramePose(link[a], link[b], frames[n]))
    from kinecal.models.ros_export import frame_json

    result = {
        "problem": "hand_eye" if form == "absolute" else "hand_eye_motion", "setup": setup, "form": form,
        "robot": robot, "data": data if isinstance(data, str) else None, "base_frame": sk.base_frame,
        "tool_frame": sk.tool_frame, "n_poses": len(rows), "loss": str(L), "success": bool(sol.success),
        "convention": "T_a_b is the pose of frame b in frame a (maps b coordinates to a); xyz [m], rpy [rad] "
                      "(URDF: R = Rz(yaw) Ry(pitch) Rx(roll)), quaternion x, y, z, w",
        "frames": {n: {"parent": f.parent, "child": f.child, "matrix": frames[n].tolist(), **frame_json(f),
                       "std": std.get(n), "estimated": n in std} for n, f in zip(names, ros)},
        "noise_estimate": {"pos_mm": sig[0] * 1e3, "rot_deg_per_axis": np.degrees(sig[1]).tolist()},
        "metrics": {"train": rms_metrics(pos, rot), "cv": cv_metrics},
        "parameters": [{"name": n, "estimate": float(v), "std": None if not np.isfinite(s) else float(s),
                        "transform": PARAMETER_TRANSFORMS[(setup, form)][n.split(".")[0]]}
                       for n, v, s, fr in zip(sol.names, sol.x, sol.std_errors, sol.free) if fr],
        "parameters_are": "the fitted parameters as the solver saw them: x, y, z [m], rx, ry, rz [rad] of "
                          "Trans(x, y, z) RPY(rx, ry, rz) of the transform each one names ('transform'); for the "
                          "absolute form base.* is the inverse of the frame written under 'frames' (T_camera_base "
                          "= T_base_camera^-1 eye-to-hand, T_board_base = T_base_board^-1 eye-in-hand), tool.* "
                          "the tool-side frame itself; 'frames' holds the frames and their sd in the frames asked for",
        "rows": table.to_dict(orient="records"),
        "cv_rows": None if cv_rows is None else cv_rows.to_dict(orient="records"),
        "provenance": {**provenance(CalibrateOptions(robot=robot, data=data if isinstance(data, str) else None),
                                    command), "options": {"setup": setup, "form": form, "cv": cv, "loss": loss}},
    }
    return HandEye(result, frames, table, cv_rows, ros)


def run(args) -> int:
    from .cli import check_output_dir

    check_output_dir(args.out)
    he = hand_eye_calibrate(args.robot, args.data, args.setup, args.form, args.base_frame, args.tool_frame, args.cv,
                            args.loss, args.camera_frame, args.target_frame, log=print, command=None)
    he.save(args.out)
    for n, f in he.result["frames"].items():
        xyz, rpy = np.asarray(f["xyz_m"], float) * 1e3, np.degrees(np.asarray(f["rpy_rad"], float))
        sd = f["std"]
        sd_txt = "" if not sd else (f"  (sd {np.max(sd['xyz_m']) * 1e3:.2g} mm, "
                                    f"{np.degrees(np.max(sd['rpy_rad'])):.2g} deg)")
        print(f"{n}: xyz [{', '.join(f'{v:.3f}' for v in xyz)}] mm, rpy [{', '.join(f'{v:.4f}' for v in rpy)}] "
              f"deg{sd_txt}" + ("" if f["estimated"] else "  (averaged over the rows, not estimated)"))
    print(f"result in {args.out}/result.json; ROS: {args.out}/calibrated_frames.urdf, static_transforms.yaml, "
          f"static_transform_publisher.sh")
    return 0
