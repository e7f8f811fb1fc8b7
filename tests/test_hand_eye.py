"""Hand-eye calibration (problems/hand_eye.py, studies/hand_eye_job.py, kinecal handeye).

References: the transforms that generated the simulated data (truth, independent of the fit), a Monte Carlo of the
fit against its reported standard errors, pinocchio-free composition of the written URDF origins
(Trans(xyz) RPY(rpy) from the text) and the other formulation (absolute poses against A X = X B)."""
import json
import re

import numpy as np
import pytest

from kinecal.models import transforms as tf
from kinecal.models.ros_export import pose_from_text
from kinecal.problems import DataError, frame_from_rows
from kinecal.problems.hand_eye import (HandEyeOptions, _example_setup, hand_eye, hand_eye_motion, inverse_poses,
                                       poses_from_y)
from kinecal.solvers import solve
from kinecal.studies.cli import main
from kinecal.studies.hand_eye_job import hand_eye_calibrate


@pytest.mark.parametrize("setup", ["eye_to_hand", "eye_in_hand"])
def test_absolute_recovers_truth_noise_free(setup):
    chain, rows, _, _, truth = _example_setup(setup, noise_m=0, noise_rad=0)
    p = hand_eye(chain, rows, HandEyeOptions(setup=setup))
    sol = solve(p)
    assert sol.success
    frames = p.answer(sol).frames
    assert set(frames) == set(truth)
    for k in truth:
        assert np.abs(frames[k] - truth[k]).max() < 1e-9, k


def test_motion_form_recovers_truth_and_agrees_with_absolute():
    chain, rows, F, C, truth = _example_setup("eye_in_hand", noise_m=0, noise_rad=0)
    p = hand_eye_motion(F, C)
    sol = solve(p)
    assert sol.success and np.abs(p.answer(sol).frames["T_flange_camera"] - truth["T_flange_camera"]).max() < 1e-9
    # with noise the two formulations estimate the same frame to within its standard error
    chain, rows, F, C, truth = _example_setup("eye_in_hand", n=25, seed=3)
    he_a = hand_eye_calibrate("ur5", frame_from_rows(rows, chain.joint_names), "eye_in_hand", "absolute")
    he_m = hand_eye_calibrate("ur5", frame_from_rows(rows, chain.joint_names), "eye_in_hand", "motion")
    d = np.linalg.norm(he_a.frames["T_flange_camera"][:3, 3] - he_m.frames["T_flange_camera"][:3, 3])
    sd = np.linalg.norm(he_m.result["frames"]["T_flange_camera"]["std"]["xyz_m"])
    assert d < 3 * sd


def test_standard_errors_match_monte_carlo():
    """The solver's sd of each of the 12 frame parameters against their spread over 60 noise draws on the same
    poses (known noise, so the weights are right): a 60-draw sd is within 9 % of the truth at 1 sigma, the bounds
    are about 3 sigma."""
    from kinecal.problems import rows_from_arrays
    from kinecal.problems.hand_eye import noisy_poses

    chain, rows, _, C0, _ = _example_setup("eye_to_hand", n=15, seed=0, noise_m=0, noise_rad=0)
    rng = np.random.default_rng(7)
    est, sds = [], []
    for _ in range(60):
        Cn = noisy_poses(C0, rng.normal(0, 2e-4, (len(C0), 3)), rng.normal(0, np.radians(0.02), (len(C0), 3)))
        p = hand_eye(chain, rows_from_arrays(rows.q, Cn, "pose"),
                     HandEyeOptions(sigma_pos_m=2e-4, sigma_rot_rad=np.radians(0.02)))
        sol = solve(p)
        free = np.asarray(sol.free)
        est.append(np.asarray(sol.x)[free])
        sds.append(np.asarray(sol.std_errors)[free])
    # the solver's sd is scaled by each draw's residual variance factor: compare with its RMS over the draws
    ratio = np.std(est, axis=0, ddof=1) / np.sqrt(np.mean(np.square(sds), axis=0))
    assert len(ratio) == 12 and np.all((ratio > 0.7) & (ratio < 1.3)), ratio


def test_motion_form_standard_errors_match_monte_carlo():
    """The motion form's reported sd (kinecal handeye --form motion: noise levels estimated, motion_covariance)
    against the spread of its estimates over 160 noise draws on the same 15 poses: a 160-draw sd is within 5.6 %
    of the truth at 1 sigma, so 0.8-1.2 is over 3 sigma. The solver's own sd (motions taken as independent, but
    consecutive ones share a row) fail the same test: in position the spread is ~1.4-1.9x it."""
    from kinecal.problems.hand_eye import noisy_poses
    from kinecal.problems import parse_loss
    from kinecal.studies.hand_eye_job import fit_motion

    _, _, F, C0, _ = _example_setup("eye_in_hand", n=15, seed=0, noise_m=0, noise_rad=0)
    rng = np.random.default_rng(7)
    est, sds, plain = [], [], []
    for _ in range(160):
        Cn = noisy_poses(C0, rng.normal(0, 2e-4, (15, 3)), rng.normal(0, np.radians(0.02), (15, 3)))
        p, sol, _ = fit_motion(F, Cn, parse_loss("l2"))
        assert sol.success
        est.append(np.asarray(sol.x))
        sds.append(np.asarray(sol.std_errors))
        plain.append(np.asarray(solve(p).std_errors))
    spread = np.std(est, axis=0, ddof=1)
    ratio = spread / np.sqrt(np.mean(np.square(sds), axis=0))
    assert np.all((ratio > 0.8) & (ratio < 1.2)), ratio
    assert np.max(spread / np.sqrt(np.mean(np.square(plain), axis=0))) > 1.3


def test_motion_covariance_levels_and_a_dense_twin():
    """motion_covariance's camera noise levels against the truth that generated the data (0.2 mm, 0.02 deg; 40
    poses, about 10 % sampling error), and its block formulas against a dense twin: D = dr/de by central differences
    of the residual over each camera pose's error (applied by noisy_poses), Cov(r) = D S D', the moment equations
    tr(P_c (I - Hat) D S D' (I - Hat)) = r' P_c r solved densely, V = H^-1 J' Cov(r) J H^-1."""
    from kinecal.problems.hand_eye import motion_covariance, motion_residual_function, motions, noisy_poses, y_from_poses

    _, _, F, C, _ = _example_setup("eye_in_hand", n=40, seed=2)
    p = hand_eye_motion(F, C, HandEyeOptions(setup="eye_in_hand", sigma_pos_m=3e-4, sigma_rot_rad=np.radians(0.03)))
    x = np.asarray(solve(p).x)
    cov, (sp, sr) = motion_covariance(p, x)
    assert abs(sp / 2e-4 - 1) < 0.3 and abs(sr / np.radians(0.02) - 1) < 0.3, (sp, np.degrees(sr))

    f = motion_residual_function()

    def res(xx, Cc):
        A, B, _ = motions(F, Cc)
        return np.concatenate([np.asarray(f(xx, a, b, w)).ravel() for a, b, w in zip(y_from_poses(A), y_from_poses(B), p.w)])

    r, h = res(x, C), 1e-6
    J = np.column_stack([(res(x + h * e, C) - res(x - h * e, C)) / (2 * h) for e in np.eye(6)])
    D = np.zeros((len(r), 6 * len(C)))
    for i in range(len(C)):
        for c in range(6):
            e = np.zeros((len(C), 6))
            e[i, c] = h
            D[:, 6 * i + c] = (res(x, noisy_poses(C, e[:, :3], e[:, 3:])) - res(x, noisy_poses(C, -e[:, :3], -e[:, 3:]))) / (2 * h)
    Hinv = np.linalg.inv(J.T @ J)
    M = np.eye(len(r)) - J @ Hinv @ J.T
    comp = np.tile(np.r_[1, 1, 1, 0, 0, 0], len(r) // 6).astype(bool)
    Sp, Sr = (np.diag(np.tile(b, len(C))) for b in (np.r_[1.0, 1, 1, 0, 0, 0], np.r_[0.0, 0, 0, 1, 1, 1]))
    mom = np.array([[np.trace(np.diag(sel.astype(float)) @ M @ D @ S @ D.T @ M) for S in (Sp, Sr)]
                    for sel in (comp, ~comp)])
    s2 = np.linalg.solve(mom, [np.sum(r[comp] ** 2), np.sum(r[~comp] ** 2)])
    assert np.allclose([sp, sr], np.sqrt(s2), rtol=1e-5)
    V = Hinv @ J.T @ D @ (s2[0] * Sp + s2[1] * Sr) @ D.T @ J @ Hinv
    assert np.allclose(cov, V, rtol=1e-5, atol=1e-6 * np.abs(V).max())


def test_errors_named():
    chain, rows, F, C, _ = _example_setup("eye_to_hand")
    df = frame_from_rows(rows, chain.joint_names)
    with pytest.raises(DataError, match="at least 3 poses"):
        hand_eye_calibrate("ur5", df.iloc[:2], "eye_to_hand")
    q = np.tile(rows.q[:1], (8, 1))
    q[:, 5] = np.linspace(-2, 2, 8)  # only wrist 3 turns: one rotation axis
    from kinecal.problems import rows_from_arrays
    Fq = chain.fk_many(q, chain.params.nominal)
    with pytest.raises(DataError, match="parallel axes only"):
        hand_eye(chain, rows_from_arrays(q, Fq, "pose"))
    with pytest.raises(DataError, match="orientation"):
        hand_eye_calibrate("ur5", df.drop(columns=["roll", "pitch", "yaw"]), "eye_to_hand")
    with pytest.raises(DataError, match="try --setup eye-to-hand"):  # eye-to-hand data read as eye-in-hand
        hand_eye_calibrate("ur5", df, "eye_in_hand")
    with pytest.raises(DataError, match="eye-in-hand"):
        hand_eye_calibrate("ur5", df, "eye_to_hand", "motion")
    with pytest.raises(DataError, match="missing joint column"):
        hand_eye_calibrate("ur5", df.drop(columns=[chain.joint_names[2]]), "eye_to_hand")


def test_cli_outputs(tmp_path, capsys):
    chain, rows, _, _, truth = _example_setup("eye_in_hand", n=20, seed=1)
    csv = tmp_path / "board.csv"
    frame_from_rows(rows, chain.joint_names).to_csv(csv, index=False)
    out = tmp_path / "out"
    assert main(["handeye", "--setup", "eye-in-hand", "--data", str(csv), "--cv", "4", "--out", str(out)]) == 0
    r = json.loads((out / "result.json").read_text())
    assert set(r["frames"]) == {"T_flange_camera", "T_base_board"}
    for name, f in r["frames"].items():
        T = np.array(f["matrix"])
        # within a few sd of the truth that generated the data (noise 0.2 mm / 0.02 deg)
        assert np.linalg.norm(T[:3, 3] - truth[name][:3, 3]) < 5 * np.linalg.norm(f["std"]["xyz_m"]) + 1e-6
    assert [c["fold"] for c in r["cv_rows"]] == [i % 4 for i in range(20)]
    assert r["metrics"]["cv"]["pos_rms_mm"] > r["metrics"]["train"]["pos_rms_mm"] * 0.8
    assert len(r["rows"]) == 20
    # 'parameters' are the fitted blocks, each naming its transform: base.* the inverse of T_base_board
    par = {q["name"]: q for q in r["parameters"]}
    for block, frame, inverse in (("base", "T_base_board", True), ("tool", "T_flange_camera", False)):
        v = [par[f"{block}.{c}"]["estimate"] for c in ("x", "y", "z", "rx", "ry", "rz")]
        T = tf.mul(tf.trans(*v[:3]), tf.rpy(*v[3:]))
        assert {par[f"{block}.{c}"]["transform"] for c in ("x", "rz")} == {"T_board_base" if inverse else frame}
        M = np.array(r["frames"][frame]["matrix"])
        assert np.abs(T - (np.linalg.inv(M) if inverse else M)).max() < 1e-12
    # the URDF snippet's origins, composed from their text, are the frames to 1e-12
    urdf = (out / "calibrated_frames.urdf").read_text()
    origins = re.findall(r'<parent link="([^"]+)"/>\s*<child link="([^"]+)"/>\s*<origin xyz="([^"]+)" rpy="([^"]+)"',
                         urdf)
    assert len(origins) == 2
    by_child = {f["child"]: np.array(f["matrix"]) for f in r["frames"].values()}
    for parent, child, xyz, rpy in origins:
        assert np.abs(pose_from_text(xyz.split(), rpy.split()) - by_child[child]).max() < 1e-12
    assert f"--frame-id {chain.skeleton.tool_frame} --child-frame-id camera" in (out / "static_transform_publisher.sh").read_text()
    # bad input: one line, status 2
    assert main(["handeye", "--setup", "eye-to-hand", "--data", str(csv), "--out", str(out)]) == 2
    assert "try --setup eye-in-hand" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--cv", "40"], "--cv 40: need 2 <= K <= 23"),
    (["--loss", "foo"], "unknown loss 'foo'"),
    (["--tool-frame", "nolink"], "unknown tool frame 'nolink'"),
    (["--setup", "eye-in-hand", "--form", "motion", "--loss", "trim:2"], "not available for the motion form"),
    (["--setup", "eye-to-hand", "--form", "motion"], "--form motion .* is for --setup eye-in-hand"),
])
def test_cli_bad_input_one_line(extra, message, capsys, tmp_path):
    argv = ["handeye", "--setup", "eye-to-hand", "--robot", "kinecal-data:ur10", "--data", "kinecal-data:ur10",
            "--base-frame", "universe", "--tool-frame", "wrist_3_link", "--out", str(tmp_path)] + extra
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("kinecal: error:") and re.search(message, err), err
    assert not (tmp_path / "result.json").exists()


def test_motion_form_with_a_robust_loss_resists_flipped_detections():
    """Eye-in-hand, motion form, 2 of 20 detections flipped (as the hand_eye study flips them): with the Huber loss
    the camera frame stays near the truth. Its noise levels come from a first fit with the same loss: with a plain
    least-squares first fit the flips set them (tens of mm) and the robust loss down-weighted nothing."""
    from kinecal.studies.hand_eye import _flip

    chain, rows, _, _, truth = _example_setup("eye_in_hand", n=20, seed=4)
    from kinecal.problems import rows_from_arrays

    rng = np.random.default_rng(1)
    T = poses_from_y(rows.y)
    for i in (5, 13):
        T[i, :3, :3] = _flip(T[i, :3, :3], rng)
    flipped = rows_from_arrays(rows.q, T, "pose")
    assert np.abs(poses_from_y(flipped.y)[5] - T[5]).max() < 1e-12  # the flip is in the table
    df = frame_from_rows(flipped, chain.joint_names)
    robust = hand_eye_calibrate("ur5", df, "eye_in_hand", "motion", loss="huber").frames["T_flange_camera"]
    plain = hand_eye_calibrate("ur5", df, "eye_in_hand", "motion", loss="l2").frames["T_flange_camera"]
    err = lambda Tf: np.linalg.norm(Tf[:3, 3] - truth["T_flange_camera"][:3, 3])  # noqa: E731
    assert err(robust) < 2e-3 and err(plain) > 5 * err(robust)


def _with_joint_errors(n, seed, joint_error=1e-3, noise_m=2e-4, noise_rad=np.radians(0.02)):
    """UR5 eye-to-hand rows whose chain has joint errors (every non-frame parameter off by N(0, joint_error) m or
    rad) that the two frames cannot absorb, plus sensor noise (noise_m, noise_rad per component)."""
    from kinecal.models import load_robot
    from kinecal.problems import rows_from_arrays, simulate
    from kinecal.problems.hand_eye import frame_names, noisy_poses

    chain = load_robot("ur5", model="placement")
    rng = np.random.default_rng(seed)
    Q = simulate.random_configurations(chain, n, rng)
    names = list(chain.params.names)
    x = np.array(chain.params.nominal, float)
    x[[names.index(f) for f in frame_names(chain)]] = [1.5, 0, 1, 0.3, -2.0, 0.5, 0.01, 0.03, 0.12, 0.2, -0.1, 1.0]
    j = [k for k, nm in enumerate(names) if nm not in set(frame_names(chain))]
    x[j] += rng.normal(0, joint_error, len(j))
    T = noisy_poses(chain.fk_many(Q, x), rng.normal(0, noise_m, (n, 3)), rng.normal(0, noise_rad, (n, 3)))
    return chain, rows_from_arrays(Q, T, "pose")


def test_chain_noise_levels_see_the_sensor_noise_under_joint_errors():
    """levels="chain" (not the default: on UR10-like simulated data it did not improve the held-out errors): the
    residuals of a Cauchy fit of the full chain give the sensor's noise (0.2 mm, 0.02 deg) where the frames-only
    residuals hold the 1 mm / 1 mrad joint errors too (ten times the noise); with too few rows for the full chain
    the frames-only levels stay."""
    from kinecal.problems import parse_loss
    from kinecal.studies.hand_eye_job import chain_noise_levels, noise_from_residuals

    chain, rows = _with_joint_errors(40, 3)
    p0 = hand_eye(chain, rows, HandEyeOptions(loss=parse_loss("cauchy")))
    s0 = solve(p0)
    sig = noise_from_residuals(chain, rows, s0, True)
    x0 = {k: v for k, v in zip(s0.names, s0.x) if k in p0.free_names}
    (sm, sr), why = chain_noise_levels(chain, rows, sig, x0)
    assert why is None
    assert sig[0] > 5 * 2e-4  # the frames-only level holds the joint errors
    # a median of 40 |normal| values has a relative sd of about 1.25 / sqrt(40) = 0.2 (per rotation axis); the
    # position level's median of 40 three-component norms about half that
    assert abs(sm / 2e-4 - 1) < 0.3 and np.all(np.abs(np.degrees(sr) / 0.02 - 1) < 0.4)
    assert sm <= sig[0] and np.all(np.asarray(sr) <= np.asarray(sig[1]))
    few_chain, few = _with_joint_errors(5, 4)  # 30 measured components for 48 free parameters
    p0 = hand_eye(few_chain, few, HandEyeOptions())
    s0 = solve(p0)
    sig = noise_from_residuals(few_chain, few, s0, False)
    x0 = {k: v for k, v in zip(s0.names, s0.x) if k in p0.free_names}
    assert chain_noise_levels(few_chain, few, sig, x0) == (sig, "too few rows for the full chain")
