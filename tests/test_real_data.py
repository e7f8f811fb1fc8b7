"""Both real data sets, calibrated from the nominal URDF with unknown base and tool frames, 5-fold CV (row i in
fold i mod 5). FIGAROH 1.0.2 on the same folds (pooled held-out RMS): UR10 4.20 mm / 0.433 deg (frames only 4.49 /
0.573), TIAGo 3.99 mm (frames only 4.46). The README's numbers (kinecal 0.3: UR10 3.81 mm / 0.404 deg, TIAGo
3.54 mm) are deterministic: held to 1 %; the paired comparison with FIGAROH's committed per-row errors too."""
import json
import os

import numpy as np
import pandas as pd
import pytest

from conftest import REAL
from kinecal.studies.cli import main


def _run(tmp_path, args):
    assert main(["calibrate", *args, "--cv", "5", "--out", str(tmp_path)]) == 0
    return json.load(open(tmp_path / "result.json"))


def _widths(result):
    """The prior widths chosen in each CV fold, (mm on lengths, mrad on angles), rounded to the ladder's digits."""
    return [(round(f["sd_mm"], 6), round(f["sd_deg"] * 3.141592653589793 / 0.18, 6)) for f in
            result["prior"]["per_fold"]]


def _paired(tmp_path, dataset):
    """kinecal's per-row CV errors (residuals_cv.csv) merged on the row with FIGAROH's committed ones."""
    from kinecal.studies.real_data_uncertainty import FIGAROH_ROWS

    ours = pd.read_csv(tmp_path / "residuals_cv.csv")
    theirs = pd.read_csv(FIGAROH_ROWS)
    m = ours.merge(theirs[theirs.dataset == dataset], on="row", suffixes=("", "_figaroh"))
    assert len(m) == len(ours) and (m.fold == m.fold_figaroh).all()  # the same rows in the same folds
    return m


def test_tiago_beats_frames_only_and_figaroh(tmp_path):
    r = _run(tmp_path, ["--robot", f"{REAL}/tiago/tiago_48_schunk.urdf", "--data",
                        f"{REAL}/tiago/tiago_qualisys_34.csv", "--base-frame", "universe", "--tool-frame",
                        "wrist_ft_tool_link", "--measure", "position"])
    cv = r["metrics"]["cv"]
    assert r["success"] and r["n_poses_train"] == 34
    assert cv["calibrated"]["pos_rms_mm"] < cv["frames_only"]["pos_rms_mm"]
    assert cv["calibrated"]["pos_rms_mm"] < 3.99  # FIGAROH's best on these folds
    assert cv["calibrated"]["pos_rms_mm"] == pytest.approx(3.54, rel=0.01)  # the README's number
    # issue 17 (speed): faster code gives the same result as the code it started from (commit f042d8a): pooled
    # CV RMS to 1e-6 mm and the same prior widths in every fold [mm, mrad]
    assert cv["calibrated"]["pos_rms_mm"] == pytest.approx(3.5407653289752146, abs=1e-6)
    assert cv["frames_only"]["pos_rms_mm"] == pytest.approx(4.455330432068522, abs=1e-6)
    assert _widths(r) == [(3.0, 10.0), (3.0, 1.0), (3.0, 10.0), (30.0, 0.3), (10.0, 10.0)]
    m = _paired(tmp_path, "tiago")
    assert np.sqrt(np.mean(m.pos_mm ** 2)) == pytest.approx(3.99, abs=0.005)
    assert (m.pos_mm_calibrated < m.pos_mm).sum() == 26  # README: kinecal better on 26 of 34 rows


def test_ur10_beats_frames_only_and_figaroh(tmp_path):
    r = _run(tmp_path, ["--robot", f"{REAL}/ur10/ur10_robot.urdf", "--data", f"{REAL}/ur10/ur10_handeye_23.csv",
                        "--base-frame", "universe", "--tool-frame", "wrist_3_link", "--measure", "pose"])
    cv = r["metrics"]["cv"]
    assert cv["calibrated"]["pos_rms_mm"] < cv["frames_only"]["pos_rms_mm"]
    assert cv["calibrated"]["rot_rms_deg"] < cv["frames_only"]["rot_rms_deg"]
    # frames only matches FIGAROH's frames-only fit (4.49 mm / 0.573 deg) or better
    assert cv["frames_only"]["pos_rms_mm"] < 4.5 and cv["frames_only"]["rot_rms_deg"] < 0.6
    assert cv["calibrated"]["pos_rms_mm"] < 4.20 and cv["calibrated"]["rot_rms_deg"] < 0.433  # FIGAROH's best
    assert cv["calibrated"]["pos_rms_mm"] == pytest.approx(3.81, rel=0.01)  # the README's numbers
    assert cv["calibrated"]["rot_rms_deg"] == pytest.approx(0.404, rel=0.01)
    # issue 17: the numbers of the code the speed work started from (commit f042d8a), to 1e-6 mm / deg
    assert cv["calibrated"]["pos_rms_mm"] == pytest.approx(3.8128680543585705, abs=1e-6)
    assert cv["calibrated"]["rot_rms_deg"] == pytest.approx(0.40363635858877156, abs=1e-6)
    assert cv["frames_only"]["pos_rms_mm"] == pytest.approx(4.179155252439531, abs=1e-6)
    assert _widths(r) == [(10.0, 10.0), (10.0, 10.0), (1000.0, 1000.0), (0.3, 3.0), (0.3, 3.0)]
    # paired with FIGAROH: the README's claim that the position gain is outside the rows' noise
    from kinecal.studies.real_data_uncertainty import bootstrap_interval

    m = _paired(tmp_path, "ur10")
    lo, hi = bootstrap_interval(m.pos_mm_calibrated, 2000, np.random.default_rng(0), paired_with=m.pos_mm)
    assert hi < 0 and (m.pos_mm_calibrated < m.pos_mm).sum() == 18


def test_bootstrap_interval_covers_the_pooled_rms_at_its_level():
    """The percentile interval of the pooled RMS covers the true RMS of the law about 95 % of the time (n = 30
    normal errors, sd 1: RMS 1), and a paired interval of a method against itself is [0, 0]."""
    from kinecal.studies.real_data_uncertainty import bootstrap_interval

    rng = np.random.default_rng(3)
    hits = 0
    trials = 300
    for _ in range(trials):
        lo, hi = bootstrap_interval(rng.normal(size=(30, 3)).ravel() / np.sqrt(1.0), 400, rng)
        hits += lo <= 1.0 <= hi
    assert 0.88 <= hits / trials <= 0.99  # percentile bootstrap of n = 90 values: a little under 95 %
    v = rng.normal(size=20)
    assert bootstrap_interval(v, 200, rng, paired_with=v) == [0.0, 0.0]


def test_the_committed_figaroh_rows_are_what_figaroh_gives(tmp_path):
    """Run outside CI: FIGAROH's venv (1 GB) is made by the shared tools' setup.sh; skipped without it."""
    from kinecal.studies import figaroh_rows

    tools = figaroh_rows.default_tools()
    py = os.environ.get("FIGAROH_PYTHON") or os.path.join(os.path.expanduser("~"), ".cache", "kinecal-figaroh",
                                                          "venv", "bin", "python")
    if not (os.path.exists(py) and os.path.exists(os.path.join(tools, "cv.py"))):
        pytest.skip("FIGAROH's venv or its side-by-side driver is not on this machine")
    out = tmp_path / "rows.csv"
    assert figaroh_rows.main(["--tools", tools, "--python", py, "--out", str(out)]) == 0
    fresh, committed = pd.read_csv(out), pd.read_csv(figaroh_rows.OUT)
    pd.testing.assert_frame_equal(fresh, committed, rtol=1e-9)
