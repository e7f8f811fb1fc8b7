"""The default method for measured data: the nested prior choice (two widths, the extended ladder, "frames only"
as a candidate), the cross-validation that cannot leak, and the default_method study's 5 % bar (quick)."""
import json

import numpy as np
import pandas as pd
import pytest

from conftest import REAL
from kinecal.studies import calibrate
from kinecal.studies.calibration import FRAMES_ONLY, MOVE_GAIN, PRIOR_LADDER, fold_of_rows

UR10 = dict(robot=f"{REAL}/ur10/ur10_robot.urdf", base_frame="universe", tool_frame="wrist_3_link", measure="pose")
UR10_CSV = f"{REAL}/ur10/ur10_handeye_23.csv"


def test_cross_validation_cannot_leak(tmp_path):
    """Rows of one fold corrupted (50 mm in the measured position, 5 deg in a joint): the parameters that predict
    that fold are fitted without it, so they do not change at all; the other folds' parameters do."""
    df = pd.read_csv(UR10_CSV)
    bad = np.flatnonzero(fold_of_rows(len(df), 5) == 2)
    corrupt = df.copy()
    corrupt.loc[bad, ["x1", "y1", "z1"]] += 0.05
    corrupt.loc[bad, "elbow_joint"] += np.radians(5.0)
    corrupt.to_csv(tmp_path / "corrupt.csv", index=False)
    clean = calibrate(**UR10, data=UR10_CSV, cv=5)
    dirty = calibrate(**UR10, data=str(tmp_path / "corrupt.csv"), cv=5, no_plausibility=True)
    assert list(clean.cv_parameters.index) == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(clean.cv_parameters.loc[2].to_numpy(), dirty.cv_parameters.loc[2].to_numpy())
    for f in (0, 1, 3, 4):  # the corrupted rows were training rows there
        assert np.max(np.abs(clean.cv_parameters.loc[f] - dirty.cv_parameters.loc[f])) > 1e-6
    # and the corrupted fold's held-out errors are those of the same model on the corrupted rows: large
    rows = dirty.cv_rows[dirty.cv_rows.fold == 2]
    assert set(rows.row) == set(bad) and rows.pos_mm_calibrated.min() > 20


def test_seeded_fold_assignment_keeps_fold_sizes_and_every_row_once():
    for n, k in ((23, 5), (34, 5), (12, 3)):
        a, b = fold_of_rows(n, k, seed=7), fold_of_rows(n, k, seed=7)
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a, fold_of_rows(n, k, seed=8))
        np.testing.assert_array_equal(np.bincount(a, minlength=k), np.bincount(np.arange(n) % k, minlength=k))


def _simulated_table(tmp_path, n, err_mm, err_deg, seed=0, kind="position"):
    from kinecal.studies.default_method import simulate_table

    path = str(tmp_path / f"sim_{n}_{seed}.csv")
    truth = simulate_table((err_mm, err_deg), n, kind, seed, path)
    return path, truth


def test_large_joint_errors_extend_the_grid_beyond_10(tmp_path):
    """Joint errors of several degrees (here 7 deg sd, 120 mrad) need an angle width far beyond the old grid's top
    (10 mrad): the choice leaves it, and the widths tried are recorded."""
    path, _ = _simulated_table(tmp_path, 60, 20.0, 7.0)
    cal = calibrate(robot="ur5", data=path, measure="position")
    prior = cal.result["prior"]
    assert prior["mode"] == "auto" and not prior.get("frames_only")
    tried = prior["cv_scores"]
    assert any(float(k.split(" mm")[0]) > 10 or float(k.split(", ")[1].split(" mrad")[0]) > 10
               for k in tried if k != FRAMES_ONLY)
    mrad = np.radians(prior["sd_deg"]) * 1e3
    assert mrad > 10 or prior["sd_mm"] > 10
    assert FRAMES_ONLY in tried
    # the choice: no candidate tried scores more than MOVE_GAIN below it (the search moves only for that gain)
    chosen = tried[f"{prior['sd_mm']:g} mm, {mrad:g} mrad"]
    assert chosen * (1 - MOVE_GAIN) <= min(tried.values())
    # the paired gain over frames only is per inner held-out row: its mean times the rows is the difference of the
    # two candidates' scores (sums over the same rows); 60 rows, 5 inner folds: every row held out once
    gain = prior["gain_over_frames_only"]
    assert gain["rows"] == 60 and gain["se"] > 0
    assert gain["mean"] * gain["rows"] == pytest.approx(tried[FRAMES_ONLY] - chosen, rel=1e-9)


def test_frames_only_is_chosen_where_the_joints_cannot_be_supported(tmp_path):
    """Tiny joint errors (1 um, 0.1 mdeg) far below the noise, few rows: calibrating the joints can only add noise;
    the nested choice returns the frames-only model itself and says so."""
    path, _ = _simulated_table(tmp_path, 12, 0.001, 0.0001, seed=3)
    log = []
    cal = calibrate(robot="ur5", data=path, measure="position", log=log.append)
    prior = cal.result["prior"]
    assert prior.get("frames_only") is True and prior["sd_mm"] == 0.0
    # frames only won: the best width pair's paired gain over it is not positive (leave-one-out: 12 rows)
    gain = prior["gain_over_frames_only"]
    assert gain["rows"] == 12 and gain["mean"] <= 0
    best_pair = min(v for k, v in prior["cv_scores"].items() if k != FRAMES_ONLY)
    assert gain["mean"] * 12 == pytest.approx(prior["cv_scores"][FRAMES_ONLY] - best_pair, rel=1e-9)
    np.testing.assert_array_equal(cal.solution.x, cal.frames_solution.x)
    assert any("frames-only model is the answer" in m for m in log)
    json.dumps(cal.result, allow_nan=False)


def test_the_ladder_spans_the_documented_range():
    assert PRIOR_LADDER[0] == 0.001 and PRIOR_LADDER[-1] == 1000.0
    assert all(b > a for a, b in zip(PRIOR_LADDER, PRIOR_LADDER[1:]))


def test_default_method_study_quick_meets_its_bar(tmp_path):
    from kinecal.studies import default_method

    s = default_method.main(str(tmp_path), quick=True)
    assert s["cases"] == 2
    bad = [(r["errors"], r["rows"], r["kind"], round(r["ratio"], 3)) for r in s["table"] if not r["within_bar"]]
    assert not bad, f"default more than 5 % worse than the best alternative in {bad}"
    # against the truth: the joints at nominal are far off the true robot when its joints carry degrees of error
    import json

    cases = json.load(open(tmp_path / "cases.json"))
    for r in cases:
        # variant (a), parsimony toward frames only: a fold is switched only where its paired gain is within c SE;
        # with none switched it is the default itself (the same fold models, the same held-out rows)
        assert len(r["paired_t"]) == 5 and all(t is not None for t in r["paired_t"])
        for c in (1, 2):
            p = r[f"parsimony_{c}se"]
            assert p["folds_switched"] == sum(t <= c for t in r["paired_t"])
            if p["folds_switched"] == 0:
                assert p["ratio"] == pytest.approx(r["ratio"], rel=1e-12)
                assert p["truth_ratio"] == pytest.approx(r["truth_ratio"], rel=1e-12)
        assert 0 <= r["ratio_sd"] and r["ratio_lo"] <= r["ratio_hi"]
    assert s["yardstick"]["12"]["cases"] == 2
    large = next(r for r in cases if r["errors"] == "large")
    assert large["truth_best_alternative"] != "frames only"
    # 7 deg joint errors: the frames alone are orders of magnitude off the true robot, the calibrated model is not
    assert large["truth"]["frames only"] > 100 * large["truth"]["default"]


def test_model_error_is_zero_for_the_truth_and_grows_with_its_distance():
    from kinecal.models import load_robot
    from kinecal.problems import simulate
    from kinecal.studies.default_method import NOISE_MM, model_error

    chain = load_robot("ur5")
    truth = simulate.perturbed_parameters(chain, 1e-3, 1e-3, np.random.default_rng(0))
    assert model_error(chain, [truth], truth, "pose", 0) < 1e-9
    # a pure base translation of d moves every pose by d: the position term is d^2 / (3 sig^2) exactly
    shifted = truth.copy()
    shifted[chain.params.index("base.x")] += 3 * NOISE_MM * 1e-3
    assert abs(model_error(chain, [shifted], truth, "position", 0) - np.sqrt(3.0)) < 1e-9


def test_a_stalled_ipopt_is_accepted_only_at_the_minimum():
    """Ipopt's stall statuses count as converged only when the Gauss-Newton decrement g' H^-1 g / 2 (the decrease
    a further step would give) is below 1e-10 of the objective: checked on f = |A z - b|^2 / 2 + c."""
    from kinecal.solvers.least_squares import _at_minimum

    rng = np.random.default_rng(1)
    A, b = rng.normal(size=(20, 4)) * np.array([1, 1e3, 1e-3, 1]), rng.normal(size=20)
    H = A.T @ A
    z_star = np.linalg.solve(H, A.T @ b)

    def fg(z):
        r = A @ z - b
        return 0.5 * r @ r, A.T @ r

    f, g = fg(z_star)
    assert _at_minimum(f, g, H)
    for dz in (1e-3, 1e-6):
        f, g = fg(z_star + dz * rng.normal(size=4))
        assert not _at_minimum(f, g, H)
    f, g = fg(z_star + np.array([0, 0, 1e-9, 0]))  # a move along the weakest direction below rounding: still there
    assert _at_minimum(f, g, H)


def test_cv_seed_and_rotation_noise_are_checked_options():
    from kinecal.studies.calibration import CalibrateOptions, OptionError

    with pytest.raises(OptionError, match="give --cv too"):
        CalibrateOptions(cv_seed=3)
    with pytest.raises(OptionError, match="--cv-seed must be >= 0"):
        CalibrateOptions(cv=5, cv_seed=-1)
    with pytest.raises(OptionError, match="--rotation-noise: 'one' is not one of per-axis, single"):
        CalibrateOptions(rotation_noise="one")


def test_one_rotation_noise_level_is_the_pooled_one(tmp_path):
    """--rotation-noise single: one level for the three axes, between the per-axis ones (pooled median-based)."""
    per_axis = calibrate(**UR10, data=UR10_CSV, prior="none").result["noise_estimate"]["rot_deg_per_axis"]
    single = calibrate(**UR10, data=UR10_CSV, prior="none", rotation_noise="single").result["noise_estimate"]
    v = single["rot_deg_per_axis"]
    assert v[0] == v[1] == v[2] and min(per_axis) < v[0] < max(per_axis)


def test_ratio_spread_is_the_sampling_spread_of_a_cv_error_ratio():
    """The paired bootstrap of sqrt(mean a / mean b): exact ratios do not spread; for independent rows its sd is the
    delta-method standard error sd(log ratio) x ratio, sd(log ratio)^2 = (v_a / a^2 + v_b / b^2 - 2 c_ab / (a b)) /
    (4 n), to the Monte Carlo error of 2000 resamples (~2 %) plus the delta method's O(1/n) at n = 400."""
    from kinecal.studies.default_method import ratio_spread

    rng = np.random.default_rng(5)
    b = rng.chisquare(3, size=12)
    assert ratio_spread(4 * b, b, 0) == pytest.approx((0.0, 2.0, 2.0), abs=1e-12)
    n = 400
    z = rng.normal(size=(n, 2))
    a, b = np.exp(z[:, 0]), np.exp(0.6 * z[:, 0] + 0.8 * z[:, 1])  # correlated, positive, skewed
    C = np.cov(a, b)
    ratio = np.sqrt(a.mean() / b.mean())
    se = ratio * np.sqrt((C[0, 0] / a.mean() ** 2 + C[1, 1] / b.mean() ** 2 - 2 * C[0, 1] / (a.mean() * b.mean()))
                         / (4 * n))
    sd, lo, hi = ratio_spread(a, b, 1)
    assert sd == pytest.approx(se, rel=0.08)
    assert lo < ratio < hi and hi - lo == pytest.approx(2 * 1.96 * se, rel=0.12)


def test_the_evidence_of_vanishing_widths_is_that_of_frames_only(tmp_path):
    """Variant (b)'s log evidence (studies.default_method.log_evidence): as both widths w -> 0 the joints are held at
    nominal and log Z(w) -> log Z(frames only), the model with no joint parameters (the prior's log det and its
    normalisation cancel, the profiled noise has the same degrees of freedom); the gap closes as w^2 (the joints'
    share of J'J + P is w^2 J'J / sig^2): 100x per decade. A wrong sign, log det or dof leaves an O(1) gap."""
    from kinecal.models import load_robot
    from kinecal.problems import to_arrays
    from kinecal.problems.measurements import read_table
    from kinecal.studies.calibration import CalibrateOptions, Calibrator
    from kinecal.studies.default_method import log_evidence

    path, _ = _simulated_table(tmp_path, 12, 0.1, 0.01, kind="pose")
    chain = load_robot("ur5")
    rows = to_arrays(read_table(path), chain, "pose", None)
    cal = Calibrator(chain, "pose", CalibrateOptions(robot="ur5", data=path, measure="pose"), log=lambda *a, **kw: None)
    frames = cal.frames_and_noise(rows)
    f0 = log_evidence(cal, rows, frames, None, None)[0]
    gap = {w: log_evidence(cal, rows, frames, w, w)[0] - f0 for w in (1e-7, 1e-8)}
    assert 0 < gap[1e-8] < 1e-3
    assert gap[1e-7] / gap[1e-8] == pytest.approx(100, rel=0.05)
    # and the data do support joint parameters of the simulated size (0.1 mm, 0.17 mrad): far more evidence at 0.1
    assert log_evidence(cal, rows, frames, 1e-4, 1e-4)[0] > f0 + 10
