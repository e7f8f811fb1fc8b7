"""Errors in variables (problems/errors_in_variables.py): the whitened residual against pinocchio and finite
differences, the iterated elimination against a per-row minimisation, sigma_q = 0 against least squares, Monte Carlo
spread against the reported errors and the Cramer-Rao bound, the joint-noise estimate, the study and the CLI."""
import json
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
from scipy.optimize import minimize

from kinecal.models import load_pinocchio_model, load_robot, pinocchio_configuration
from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
from kinecal.problems import errors_in_variables as eiv
from kinecal.solvers import GaussNewton, LeastSquaresEvaluator, estimate_joint_noise_scale, solve
from kinecal.studies.cli import main

SIG_Y = 2e-5


@pytest.fixture(scope="module")
def ur5():
    return load_robot("ur5", model="placement")


def _pin_pose(pm, chain, q):
    d = pm.createData()
    pin.framesForwardKinematics(pm, d, pinocchio_configuration(pm, chain, q))
    Tb = d.oMf[pm.getFrameId(chain.skeleton.base_frame)].homogeneous
    Tt = d.oMf[pm.getFrameId(chain.skeleton.tool_frame)].homogeneous
    return np.linalg.inv(Tb) @ Tt


def test_whitened_residual_against_pinocchio_and_finite_differences(ur5, rng):
    """r = L^-1 r0 with L L' = I + A A', A = dr0/dq diag(s): r0 from pinocchio's pose (position error and log3 of
    R_m' R), dr0/dq by central differences of it, at nominal parameters; a masked component stays 0."""
    pm = load_pinocchio_model("ur5")
    s = np.radians([0.05, 0.02, 0.0, 0.01, 0.03, 0.1])
    Q = simulate.random_configurations(ur5, 3, rng)
    rows = simulate.measure(ur5, Q, ur5.params.nominal, "pose", 1e-4, 1e-3, rng)
    w = np.tile(np.r_[np.full(3, 1 / 5e-5), np.full(3, 1 / 1e-3)], (3, 1))
    w[1, 5] = 0.0  # row 1 does not measure rz
    f, _ = eiv.eiv_functions(ur5, "pose")
    for i in range(3):
        Tm = np.eye(4)
        Tm[:3, 3], Tm[:3, :3] = rows.y[i, :3], rows.y[i, 3:12].reshape(3, 3).T

        def r0(q):
            T = _pin_pose(pm, ur5, q)
            return w[i] * np.r_[T[:3, 3] - Tm[:3, 3], pin.log3(Tm[:3, :3].T @ T[:3, :3])]

        h = 1e-6
        Jq = np.column_stack([(r0(Q[i] + h * e) - r0(Q[i] - h * e)) / (2 * h) for e in np.eye(6)])
        A = Jq * s
        ref = np.linalg.solve(np.linalg.cholesky(np.eye(6) + A @ A.T), r0(Q[i]))
        got = np.asarray(f(ur5.params.nominal, np.r_[Q[i], s], rows.y[i], w[i])).ravel()
        assert np.abs(got - ref).max() < 1e-6 * np.abs(ref).max()
        assert np.linalg.norm(ref) < 0.9 * np.linalg.norm(r0(Q[i]))  # M >= I: the joint noise weighs the row down
        if i == 1:
            assert got[5] == 0.0


def test_iterated_elimination_is_the_per_row_minimum(ur5, rng):
    """eiv_steps=2: |r|^2 = min_u |r0(q + s u)|^2 + |u|^2 (pinocchio positions, scipy's minimiser) where the first-
    order form is off by the curvature in q; with large joint noise (1 deg) the difference is visible."""
    pm = load_pinocchio_model("ur5")
    s = np.radians(np.full(6, 1.0))
    q = simulate.random_configurations(ur5, 1, rng)[0]
    y = _pin_pose(pm, ur5, q + rng.normal(size=6) * s)[:3, 3] + rng.normal(size=3) * 1e-4
    w = np.full(3, 1 / 1e-4)

    def obj(u):
        return np.sum((w * (_pin_pose(pm, ur5, q + s * u)[:3, 3] - y)) ** 2) + u @ u

    best = minimize(obj, np.zeros(6), method="BFGS", options={"gtol": 1e-10}).fun
    vals = {k: float(np.sum(np.asarray(eiv.eiv_functions(ur5, "position", k)[0](
        ur5.params.nominal, np.r_[q, s], y, w)) ** 2)) for k in (0, 2)}
    assert abs(vals[2] - best) < 1e-6 * best
    assert abs(vals[0] - best) > 10 * abs(vals[2] - best)


def test_zero_joint_noise_is_least_squares_to_rounding(ur5, rng):
    Q = simulate.random_configurations(ur5, 30, rng)
    truth = simulate.perturbed_parameters(ur5, 1e-3, np.radians(0.1), rng)
    rows = simulate.measure(ur5, Q, truth, "pose", SIG_Y, np.radians(0.002), rng)
    o = OpenChainOptions(sigma_pos_m=SIG_Y, sigma_rot_rad=np.radians(0.002))
    a = solve(open_chain_ls(ur5, rows, o), GaussNewton(compile=False))
    b = solve(open_chain_ls(ur5, rows, replace(o, joint_noise_rad=0.0)), GaussNewton(compile=False))
    assert np.array_equal(a.free, b.free)
    assert np.abs(a.x - b.x).max() < 1e-12 and abs(a.objective - b.objective) < 1e-9 * a.objective
    f = a.free
    assert np.allclose(a.std_errors[f], b.std_errors[f], rtol=1e-9, atol=0)


def test_monte_carlo_spread_against_the_reported_errors_and_the_bound(ur5):
    """Sensor noise 0.02 mm, joint-reading noise 0.05 deg on the two shoulder joints (the others exact), 40 position
    rows, 100 draws. EIV: Monte Carlo rms error / Cramer-Rao bound of the EIV model 0.9-1.15 (mean over the
    parameters; MC error of that mean ~3 %), its reported SEs within 15 % of its spread (median). OLS, taking the
    joints as exact: the spread is several times the bound (measured 6.1x)."""
    rng = np.random.default_rng(3)
    Q = simulate.random_configurations(ur5, 40, rng)
    truth = simulate.perturbed_parameters(ur5, 1e-3, np.radians(0.1), rng)
    s = np.radians([0.05, 0.05, 0, 0, 0, 0])
    o = OpenChainOptions(sigma_pos_m=SIG_Y)
    clean = simulate.measure(ur5, Q, truth, "position", 0, 0)
    ref = solve(open_chain_ls(ur5, clean, o), GaussNewton(compile=False))  # the truth in the estimated base set
    free = ref.free
    spec = open_chain_ls(ur5, clean, replace(o, joint_noise_rad=tuple(s)))
    ev = LeastSquaresEvaluator(spec.residual, compile=False)
    ev.set_data(spec.q, spec.y, spec.w)
    J = ev.residuals_and_jacobian(ref.x)[1][:, free]
    crb = np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
    d, se = {"OLS": [], "EIV": []}, {"OLS": [], "EIV": []}
    for _ in range(100):
        rows = simulate.measure(ur5, Q, truth, "position", SIG_Y, 0, rng)
        rows = replace(rows, q=rows.q + rng.normal(size=rows.q.shape) * s)
        for m, jn in (("OLS", None), ("EIV", tuple(s))):
            p = open_chain_ls(ur5, rows, replace(o, joint_noise_rad=jn)).with_free(free).with_x0(ref.x)
            r = solve(p, GaussNewton(check=False, compile=False))
            assert r.success
            d[m].append((r.x - ref.x)[free])
            se[m].append(r.std_errors[free])
    mc = {m: np.sqrt(np.mean(np.square(d[m]), axis=0)) for m in d}
    assert 0.9 <= np.mean(mc["EIV"] / crb) <= 1.15
    assert 0.85 <= np.median(np.mean(se["EIV"], axis=0) / mc["EIV"]) <= 1.15
    assert np.mean(mc["OLS"] / crb) > 3


def test_the_joint_noise_estimate_recovers_the_simulated_level(ur5):
    """Profile likelihood (log det included) over one common sd: 150 position rows, 0.03 deg on every joint."""
    rng = np.random.default_rng(5)
    Q = simulate.random_configurations(ur5, 150, rng)
    truth = simulate.perturbed_parameters(ur5, 1e-3, np.radians(0.1), rng)
    rows = simulate.measure(ur5, Q, truth, "position", SIG_Y, 0, rng)
    rows = replace(rows, q=rows.q + rng.normal(size=rows.q.shape) * np.radians(0.03))
    p = open_chain_ls(ur5, rows, OpenChainOptions(sigma_pos_m=SIG_Y, joint_noise_rad=np.radians(0.01)))
    p = p.with_free(solve(p, GaussNewton(compile=False, stats=False)).free)
    gn = GaussNewton(check=False, stats=False, compile=False)
    c, x, table, at_bound = estimate_joint_noise_scale(p, gn)
    assert abs(c * 0.01 - 0.03) < 0.1 * 0.03  # the estimate's sd is ~ 0.03 / sqrt(2 x 150 x 3 / 2) ~ 5 %
    assert min(table.values()) == table[c] and at_bound is None
    # a search range that excludes the maximum: it ends at the bound and says so (calibrate turns it into a notice)
    capped = estimate_joint_noise_scale(p, gn, bounds=(1e-3, 1.0))
    assert capped.at_bound == "upper" and capped.c == pytest.approx(1.0, rel=0.03)


def test_calibrate_with_joint_noise_auto_from_python():
    from kinecal.studies import calibrate

    cal = calibrate(measure="position", poses=120, holdout=0, noise_mm=0.01, joint_noise="auto",
                    joint_noise_sim_deg=0.04, backend="gn")
    jn = cal.result["joint_noise"]
    assert jn["mode"] == "auto" and set(jn["deg"]) == {j.name for j in cal.chain.skeleton.joints}
    assert all(abs(v - 0.04) < 0.006 for v in jn["deg"].values())
    ols = calibrate(measure="position", poses=120, holdout=0, noise_mm=0.01, joint_noise_sim_deg=0.04, backend="gn")
    assert ols.result["joint_noise"] is None
    truth = np.array([p["truth"] for p in cal.result["parameters"]])
    free = np.isfinite(cal.solution.std_errors)
    err = {k: np.sqrt(np.mean((c.solution.x - truth)[free] ** 2)) for k, c in (("eiv", cal), ("ols", ols))}
    assert err["eiv"] < err["ols"]


@pytest.mark.parametrize("value,needle", [("nosuch_joint=0.1", "nosuch_joint"), ("-0.1", ">= 0"),
                                          ("elbow_joint=-1", "elbow_joint"), ("abc", "number"),
                                          ("1,2", "NAME=DEG")])
def test_cli_joint_noise_errors_are_one_line(tmp_path, capsys, value, needle):
    code = main(["calibrate", "--measure", "position", "--joint-noise", value, "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and "--joint-noise" in err and "Traceback" not in err


def test_study_quick(tmp_path):
    from kinecal.studies import errors_in_variables as st

    s = st.main(str(tmp_path), quick=True)
    saved = json.load(open(tmp_path / "summary.json"))
    assert saved["eiv_matters_from_sigma_q_deg"] == s["eiv_matters_from_sigma_q_deg"]
    t = {(r["sigma_q_deg"], r["model"]): r for r in s["table"]}
    # sigma_q = 0: the two models are the same fit; at the largest level EIV beats OLS on held-out error
    assert t[(0.0, "OLS")]["holdout_rms_mm"] == pytest.approx(t[(0.0, "EIV")]["holdout_rms_mm"], rel=1e-9)
    assert t[(0.02, "EIV")]["holdout_rms_mm"] < t[(0.02, "OLS")]["holdout_rms_mm"]
    assert set(s["scaling_slope"]) == {"EIV", "OLS"} and (tmp_path / "errors_in_variables.png").exists()


def test_sensor_noise_level_from_residuals_leaves_out_the_joint_share(ur5):
    """Measured data: the sensor sd is estimated from the residuals; with --joint-noise the joints' share of them
    (diag(J_q S J_q'), checked against a Monte Carlo of the FK in the helper's own test below) is taken out. Sensor
    0.02 mm, joints 0.003 deg (a share of ~0.026 mm), 400 rows: the estimate's sd is ~8 %."""
    from kinecal.studies.calibration import CalibrateOptions, Calibrator

    rng = np.random.default_rng(11)
    Q = simulate.random_configurations(ur5, 400, rng)
    truth = simulate.perturbed_parameters(ur5, 1e-3, np.radians(0.1), rng)
    rows = simulate.measure(ur5, Q, truth, "position", 2e-5, 0, rng)
    rows = replace(rows, q=rows.q + rng.normal(size=rows.q.shape) * np.radians(0.003))
    est = {}
    for jn in (None, "0.003"):
        cal = Calibrator(ur5, "position", CalibrateOptions(measure="position", joint_noise=jn, loss="l2"), log=None)
        res = solve(cal.spec(rows, sigma_pos_m=2e-5), GaussNewton(compile=False))
        est[jn] = cal.noise_levels(res, rows)[0]
    assert abs(est["0.003"] - 2e-5) < 0.2 * 2e-5 and est[None] > 1.4 * 2e-5


def test_joint_share_against_monte_carlo(ur5, rng):
    Q = simulate.random_configurations(ur5, 4, rng)
    s = np.radians([0.05, 0.0, 0.02, 0.1, 0.0, 0.05])
    share = eiv.joint_share(ur5, "pose", ur5.params.nominal, Q, s)[:, :3]
    P0 = ur5.fk_many(Q)[:, :3, 3]
    d = np.array([ur5.fk_many(Q + rng.normal(size=Q.shape) * s)[:, :3, 3] - P0 for _ in range(4000)])
    assert np.allclose(np.var(d, axis=0), share, rtol=0.1)  # 4000 draws: a variance to ~2.2 % (sd), 10 % = 4.5 sd


def _measured_csv(ur5, path, seed, n=150, sensor_m=1e-5, joints_deg=0.04, truth_seed=7):
    """A measurement table as a user writes it (CSV: joints, x1, y1, z1) from simulated rows, so the truth is known:
    position rows, sensor sd `sensor_m`, every joint reading off by N(0, joints_deg^2); the robot's errors drawn
    from `truth_seed` (one robot for several sessions), the poses and noise from `seed`."""
    from kinecal.problems.measurements import frame_from_rows

    truth = simulate.perturbed_parameters(ur5, 1e-3, np.radians(0.1), np.random.default_rng(truth_seed))
    rng = np.random.default_rng(seed)
    Q = simulate.random_configurations(ur5, n, rng)
    rows = simulate.measure(ur5, Q, truth, "position", sensor_m, 0, rng)
    rows = replace(rows, q=rows.q + rng.normal(size=rows.q.shape) * np.radians(joints_deg))
    frame_from_rows(rows, ur5.joint_names).to_csv(path, index=False)
    return str(path)


def test_joint_noise_auto_on_measured_data_estimates_the_sensor_and_joint_noise_together(ur5, tmp_path):
    """--data (the sensor noise is not known): 150 position rows, sensor 0.01 mm, joints 0.04 deg. A Monte Carlo of
    12 seeds (a robot drawn per seed): the 2-D profile likelihood's joint estimate had mean 0.0387, sd 0.0012 deg
    (the ML bias, ~ -3 %, is the dof the fit takes); taking the sensor levels of the exact-joint residuals as known
    (the joints' share inside them: the code before) gave 0.0205-0.0253 deg. Tolerance: the bias plus 3 Monte Carlo
    sd, |sd - 0.04| < 0.005 deg, which the old estimate fails on every seed. The sensor noise is below what 150 rows
    resolve against a 0.34 mm joint share: its level must be at most a few times the truth (an upper bound), not the
    residual level with the share (0.34 mm)."""
    from kinecal.solvers import estimate_joint_noise_scale
    from kinecal.studies import calibrate
    from kinecal.studies.calibration import AUTO_JOINT_NOISE_DEG, CalibrateOptions, Calibrator

    for seed in (1, 2):
        path = _measured_csv(ur5, tmp_path / f"jn{seed}.csv", seed)
        cal = calibrate(robot="ur5", data=path, measure="position", joint_noise="auto", loss="l2", prior="none",
                        backend="gn")
        jn = cal.result["joint_noise"]
        assert jn["mode"] == "auto" and len(set(jn["deg"].values())) == 1
        assert abs(jn["deg"]["elbow_joint"] - 0.04) < 0.005
        assert 0.0 < cal.result["noise_estimate"]["pos_mm"] < 0.05
        # the previous code: the joint factor searched with the exact-joint sensor levels held fixed
        old = Calibrator(ur5, "position", CalibrateOptions(measure="position", loss="l2"), log=None)
        fr = old.frames_and_noise(cal.train)
        assert fr.noise[0] * 1e3 > 0.2  # the joints' share is in these levels
        spec = old._joint_noise_spec(cal.train, fr, np.full(6, np.radians(AUTO_JOINT_NOISE_DEG)))
        biased = estimate_joint_noise_scale(spec).c * AUTO_JOINT_NOISE_DEG
        assert abs(biased - 0.04) > 0.005


def test_joint_noise_auto_resolves_a_sensor_level_the_joints_do_not_swamp(ur5, tmp_path):
    """Sensor 0.1 mm, joints 0.01 deg (a share of ~0.08 mm per component), 200 rows: both levels from one profile
    likelihood. Monte Carlo of 6 seeds: sensor mean 0.097, sd 0.0063 mm; joints mean 0.0100, sd 0.0005 deg.
    Tolerances: the mean's offset plus 3 of those sd (0.022 mm, 0.0016 deg). The exact-joint level (the sensor
    level before, ~0.13 mm) is outside its tolerance."""
    from kinecal.studies import calibrate

    path = _measured_csv(ur5, tmp_path / "jn.csv", 3, n=200, sensor_m=1e-4, joints_deg=0.01)
    cal = calibrate(robot="ur5", data=path, measure="position", joint_noise="auto", loss="l2", prior="none",
                    backend="gn")
    assert abs(cal.result["noise_estimate"]["pos_mm"] - 0.1) < 0.022
    assert abs(cal.result["joint_noise"]["deg"]["elbow_joint"] - 0.01) < 0.0016
    assert not cal.result["joint_noise"]["notices"]


def test_check_against_an_errors_in_variables_reference_uses_its_joint_noise(ur5, tmp_path, capsys):
    """`kinecal check --reference R`, R calibrated with --joint-noise 0.04 (sensor 0.01 mm): new rows of the same
    robot and noise. The check's fits are EIV with the reference's joint noise, so its noise scale (residual sd over
    the reference's model) is ~1: sd ~ 1 / sqrt(2 dof) ~ 4 % on 150 x 3 components, and the reference's sensor level
    is itself the floor of a noise it cannot resolve, so 0.7-1.3; with exact joints in the check it was 8x. Nothing
    moved. The report shows the joint noise."""
    ref = _measured_csv(ur5, tmp_path / "ref.csv", 1)
    new = _measured_csv(ur5, tmp_path / "new.csv", 2)
    assert main(["calibrate", "--robot", "ur5", "--data", ref, "--measure", "position", "--joint-noise", "0.04",
                 "--loss", "l2", "--prior", "none", "--backend", "gn", "--out", str(tmp_path / "R")]) == 0
    code = main(["check", "--reference", str(tmp_path / "R"), "--data", new, "--out", str(tmp_path / "C")])
    out = capsys.readouterr().out
    doc = json.load(open(tmp_path / "C" / "check.json"))
    assert code == 0 and not doc["moved"] and "errors in variables" in out
    assert 0.7 < doc["noise_scale"] < 1.3, doc["noise_scale"]
    assert doc["noise_reference"]["joint_deg"]["elbow_joint"] == pytest.approx(0.04)
    # the same reference read as exact joints (what the check did before): the scale is far from 1
    res = json.load(open(tmp_path / "R" / "result.json"))
    res["joint_noise"] = None
    (tmp_path / "R0").mkdir()
    json.dump(res, open(tmp_path / "R0" / "result.json", "w"))
    main(["check", "--reference", str(tmp_path / "R0"), "--data", new, "--out", str(tmp_path / "C0")])
    assert json.load(open(tmp_path / "C0" / "check.json"))["noise_scale"] > 3
    assert main(["report", str(tmp_path / "R")]) == 0
    html = open(tmp_path / "R" / "report.html").read()
    assert "joint readings (errors in variables, given): 0.0400 deg on every joint" in html


def test_a_given_joint_noise_that_explains_the_residuals_says_the_sensor_floor_decided(ur5, tmp_path):
    """--joint-noise 0.08 on rows with 0.04 deg: the joints' share (4x the true one) exceeds the residual variance,
    so the sensor level is its floor, 10 % of the residual level: a notice says so (before: silent)."""
    from kinecal.studies import calibrate

    path = _measured_csv(ur5, tmp_path / "jn.csv", 1)
    lines = []
    cal = calibrate(robot="ur5", data=path, measure="position", joint_noise="0.08", loss="l2", prior="none",
                    backend="gn", log=lines.append)
    assert any("position level is at its floor" in n for n in cal.result["joint_noise"]["notices"])
    assert any(line.startswith("notice: sensor noise") for line in lines)
    same = calibrate(robot="ur5", data=path, measure="position", joint_noise="0.01", loss="l2", prior="none",
                     backend="gn")
    assert same.result["joint_noise"]["notices"] == []  # a share well below the residuals: no floor
