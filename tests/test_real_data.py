"""Both real data sets, calibrated from the nominal URDF with unknown base and tool frames, 5-fold CV (row i in
fold i mod 5). FIGAROH 1.0.2 on the same folds (pooled held-out RMS): UR10 4.20 mm / 0.433 deg (frames only 4.49 /
0.573), TIAGo 3.99 mm (frames only 4.46)."""
import json

from conftest import REAL
from kinecal.studies.cli import main


def _run(tmp_path, args):
    assert main(["calibrate", *args, "--cv", "5", "--out", str(tmp_path)]) == 0
    return json.load(open(tmp_path / "result.json"))


def test_tiago_beats_frames_only_and_figaroh(tmp_path):
    r = _run(tmp_path, ["--robot", f"{REAL}/tiago/tiago_48_schunk.urdf", "--data",
                        f"{REAL}/tiago/tiago_qualisys_34.csv", "--base-frame", "universe", "--tool-frame",
                        "wrist_ft_tool_link", "--measure", "position"])
    cv = r["metrics"]["cv"]
    assert r["success"] and r["n_poses_train"] == 34
    assert cv["calibrated"]["pos_rms_mm"] < cv["frames_only"]["pos_rms_mm"]
    assert cv["calibrated"]["pos_rms_mm"] < 3.99  # FIGAROH's best on these folds


def test_ur10_beats_frames_only_and_figaroh(tmp_path):
    r = _run(tmp_path, ["--robot", f"{REAL}/ur10/ur10_robot.urdf", "--data", f"{REAL}/ur10/ur10_handeye_23.csv",
                        "--base-frame", "universe", "--tool-frame", "wrist_3_link", "--measure", "pose"])
    cv = r["metrics"]["cv"]
    assert cv["calibrated"]["pos_rms_mm"] < cv["frames_only"]["pos_rms_mm"]
    assert cv["calibrated"]["rot_rms_deg"] < cv["frames_only"]["rot_rms_deg"]
    # frames only matches FIGAROH's frames-only fit (4.49 mm / 0.573 deg) or better
    assert cv["frames_only"]["pos_rms_mm"] < 4.5 and cv["frames_only"]["rot_rms_deg"] < 0.6
    assert cv["calibrated"]["pos_rms_mm"] < 4.20 and cv["calibrated"]["rot_rms_deg"] < 0.433  # FIGAROH's best
