"""studies/calibration.py's fold rules: the nested prior choice's inner folds (5, or leave-one-out when 5-fold inner
training sets would hold fewer measured components than free parameters), the least rows it accepts, and the bounds
of --cv. Written for the mutants mutmut left alive in choose_prior and cross_validate (tests/MUTANTS.md); the
references are the rules as the docstrings state them, computed here from the rows, and the same search run with its
fold count given explicitly."""
import numpy as np
import pytest

from kinecal.models import load_robot
from kinecal.problems import DataError
from kinecal.studies import calibrate
from kinecal.studies.calibration import CalibrateOptions, Calibrator, load_data


def _table(tmp_path, n, seed=0):
    from kinecal.studies.default_method import simulate_table

    path = str(tmp_path / f"sim_{n}_{seed}.csv")
    simulate_table((1.0, 0.5), n, "position", seed, path)  # 1 mm / 0.5 deg joint errors, UR5 positions
    return path


def _calibrator(path):
    cfg = CalibrateOptions(robot="ur5", data=path, measure="position")
    chain = load_robot(cfg.robot, cfg.base_frame, cfg.tool_frame, cfg.model, cfg.markers, cfg.compliance)
    rows = load_data(cfg, chain, lambda *a, **k: None)[0]
    cal = Calibrator(chain, rows.kind, cfg, lambda *a, **k: None)
    return cal, rows, cal.frames_and_noise(rows)[1]


@pytest.mark.parametrize("n", [12, 60])
def test_the_inner_fold_count_follows_the_documented_rule(tmp_path, n):
    """k = n (leave-one-out) when 0.8 x the measured components < the free parameters, else 5: the default's
    table of scores is the one of that k given explicitly, and not the other's (so the count is what decides)."""
    cal, rows, sig = _calibrator(_table(tmp_path, n))
    n_free = int(np.count_nonzero(cal.spec(rows).free))
    measured = int(np.count_nonzero(rows.mask))
    loo = 0.8 * measured < n_free
    assert loo == (n == 12)  # the two cases: 12 rows x 3 components below the free count, 60 rows above
    k = n if loo else 5
    choice, table = cal.choose_prior(rows, sig)
    assert (choice, table) == cal.choose_prior(rows, sig, k=k)
    other = cal.choose_prior(rows, sig, k=5 if loo else 6)[1]
    assert other != table


def test_the_nested_choice_needs_five_rows(tmp_path):
    """Five rows are enough (leave-one-out over 5 folds of one row); four are refused, naming the count and the
    alternatives."""
    cal, rows, sig = _calibrator(_table(tmp_path, 5))
    choice, table = cal.choose_prior(rows, sig)
    assert table and all(v is None or np.isfinite(v) for v in table.values())
    with pytest.raises(DataError) as e:
        cal.choose_prior(rows.subset(np.arange(4)), sig)
    assert str(e.value) == ("--prior auto chooses the prior width by cross-validation inside the 4 training rows: "
                            "at least 5 rows are needed; give the width (--prior-mm/--prior-deg) or use --prior none")


def test_cv_accepts_two_to_n_folds_and_refuses_the_rest(tmp_path):
    """--cv K: 2 <= K <= the number of rows. K = 2 and K = n (leave-one-out) run, every row held out once; K = n + 1
    is refused with the bound in the message, and so is K < 2 by cross_validate itself (the options refuse --cv 1
    before it: a direct caller gets the same one-line error)."""
    from kinecal.studies.calibration import cross_validate

    path = _table(tmp_path, 8)
    kw = dict(robot="ur5", data=path, measure="position", prior_mm=1.0, prior_deg=0.5, loss="l2")
    for k in (2, 8):
        c = calibrate(**kw, cv=k)
        folds = c.result["cv_folds"]
        assert len(folds) == k and sorted(i for f in folds for i in f["rows"]) == list(range(8))
        assert not any("prior_gain_over_frames_only" in f for f in folds)  # a given width: no nested choice
    with pytest.raises(DataError) as e:
        calibrate(**kw, cv=9)
    assert str(e.value) == "--cv 9: need 2 <= K <= 8 (the number of rows)"
    rows = _calibrator(path)[1]
    for k in (1, 0, -2):
        with pytest.raises(DataError) as e:
            cross_validate(None, rows, k, None, None, None, None)
        assert str(e.value) == f"--cv {k}: need 2 <= K <= 8 (the number of rows)"


def test_each_cv_fold_records_its_own_nested_choice(tmp_path):
    """--prior auto under --cv: every fold chooses its width inside its own training rows, and records that
    choice's paired gain over frames only, one term per inner held-out row: the fold's training rows (6 of 12
    with K = 2), not the main fit's 12."""
    c = calibrate(robot="ur5", data=_table(tmp_path, 12), measure="position", cv=2)
    assert c.result["prior"]["mode"] == "auto" and c.result["prior"]["gain_over_frames_only"]["rows"] == 12
    folds = c.result["cv_folds"]
    assert [f["prior_gain_over_frames_only"]["rows"] for f in folds] == [6, 6]


def _pose_table(tmp_path, n, seed=1):
    from kinecal.studies.default_method import simulate_table

    path = str(tmp_path / f"pose_{n}_{seed}.csv")
    simulate_table((1.0, 0.5), n, "pose", seed, path)
    return path


def test_pose_data_paired_gain_sums_to_the_difference_of_the_scores(tmp_path):
    """Pose data: the nested choice's per-row losses (position and rotation terms) summed over the inner held-out
    rows are the candidates' scores, so the paired gain's mean x rows is the frames-only score less the chosen
    pair's (two computations of one sum: per row, and the score's own)."""
    from kinecal.studies.calibration import FRAMES_ONLY

    c = calibrate(robot="ur5", data=_pose_table(tmp_path, 30), measure="pose")
    prior, gain = c.result["prior"], c.result["prior"]["gain_over_frames_only"]
    tried = prior["cv_scores"]
    if prior.get("frames_only"):
        chosen = min(v for k, v in tried.items() if k != FRAMES_ONLY)
    else:
        chosen = tried[f"{prior['sd_mm']:g} mm, {np.radians(prior['sd_deg']) * 1e3:g} mrad"]
    assert gain["rows"] == 30
    assert gain["mean"] * gain["rows"] == pytest.approx(tried[FRAMES_ONLY] - chosen, rel=1e-9)


def test_cv_rows_are_each_folds_held_out_errors(tmp_path):
    """cv_rows, one row per held-out data row: the calibrated columns against the fold's own estimates
    (cv_parameters) through the chain's forward kinematics and scipy's rotation angle of R_meas' R, in mm and deg;
    the frames-only columns' RMS per fold against the fold record's."""
    from scipy.spatial.transform import Rotation

    c = calibrate(robot="ur5", data=_pose_table(tmp_path, 15), measure="pose", prior_mm=1.0, prior_deg=0.5, cv=3,
                  loss="l2")
    rows, cvr, folds = c.train, c.cv_rows, c.result["cv_folds"]
    assert sorted(cvr.row) == list(range(15)) and list(rows.index) == list(range(15))
    for f in range(3):
        sub = cvr[cvr.fold == f]
        T = c.chain.fk_many(rows.q[sub.row.to_numpy()], c.cv_parameters.loc[f].to_numpy())
        y = rows.y[sub.row.to_numpy()]
        pos = np.linalg.norm(T[:, :3, 3] - y[:, :3], axis=1) * 1e3
        Rm = y[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
        rot = np.degrees(Rotation.from_matrix(np.matmul(Rm.transpose(0, 2, 1), T[:, :3, :3])).magnitude())
        np.testing.assert_allclose(sub.pos_mm_calibrated, pos, rtol=0, atol=1e-9)
        np.testing.assert_allclose(sub.rot_deg_calibrated, rot, rtol=0, atol=1e-7)
        fo = folds[f]["frames_only"]
        assert np.sqrt(np.mean(sub.pos_mm_frames_only ** 2)) == pytest.approx(fo["pos_rms_mm"], rel=1e-12)
        assert np.sqrt(np.mean(sub.rot_deg_frames_only ** 2)) == pytest.approx(fo["rot_rms_deg"], rel=1e-12)
        assert fo["pos_rms_mm"] > folds[f]["calibrated"]["pos_rms_mm"]  # two different models' errors


def test_each_candidates_score_is_that_of_its_labelled_widths_fitted_by_ipopt(tmp_path):
    """The nested choice's table {'L mm, A mrad': score}: the score of a label is, summed over the inner folds (row
    i held out by fold i mod 5), |p_err|^2 / sig_pos^2 of the held-out rows at the MAP fit of the fold's training rows
    with a prior of L mm on lengths and A mrad on angles. Recomputed here by the ordinary fit (Ipopt, with its check,
    not the lean inner Gauss-Newton path) for the best, an off-diagonal and the tightest label: a width fitted under another label
    (L and A swapped, a neighbour's width, another unit) gives another score. Plain l2, so no reweighting start
    matters; the fits agree to the Gauss-Newton tolerance, far below the scores' differences between labels."""
    from kinecal.studies.calibration import PRIOR_LADDER, errors

    path = _table(tmp_path, 60, seed=3)
    cfg = CalibrateOptions(robot="ur5", data=path, measure="position", loss="l2")
    chain = load_robot(cfg.robot, cfg.base_frame, cfg.tool_frame, cfg.model, cfg.markers, cfg.compliance)
    rows = load_data(cfg, chain, lambda *a, **k: None)[0]
    cal = Calibrator(chain, rows.kind, cfg, lambda *a, **k: None)
    sig = cal.frames_and_noise(rows)[1]
    _, scores = cal.choose_prior(rows, sig)
    labels = {f"{L:g} mm, {A:g} mrad": (L, A) for L in PRIOR_LADDER for A in PRIOR_LADDER}
    tried = [k for k in scores if k in labels]
    off = [k for k in tried if labels[k][0] != labels[k][1]]
    assert off, "the coordinate search tried no off-diagonal pair on these data: choose other data"
    idx = np.arange(len(rows))

    def refit_score(L, A):
        total = 0.0
        for f in range(5):
            tr, va = rows.subset(idx[idx % 5 != f]), rows.subset(idx[idx % 5 == f])
            frames = cal.frames_and_noise(tr, sig, backend="gn")
            sol = cal.fit(tr, (L * 1e-3, A * 1e-3), frames=frames)[1]
            pos, _ = errors(chain, sol.x, va)
            total += float(np.sum(pos ** 2) / sig[0] ** 2)
        return total

    # the best label, an off-diagonal one, and the tightest lengths tried (where the length prior binds hardest)
    for label in (min(tried, key=lambda k: scores[k]), off[0], min(tried, key=lambda k: labels[k])):
        assert refit_score(*labels[label]) == pytest.approx(scores[label], rel=1e-5), label
    # the check can fail: the off-diagonal label's widths swapped score otherwise, by far more than the tolerance
    L, A = labels[off[0]]
    assert abs(refit_score(A, L) - scores[off[0]]) > 1e-3 * scores[off[0]]
