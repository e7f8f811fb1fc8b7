"""Measured data that a user gets wrong (issue 15), built from the real data files: positions in millimetres and
joints in degrees without a unit suffix, a URDF whose frames share a name, a header padded with spaces. Each is
either read right with a one-line note or a one-line error (exit 2) that names the columns and how to declare
them; never a result that looks right, never a traceback, nothing written."""
import os

import numpy as np
import pandas as pd
import pytest

from conftest import REAL
from kinecal.models import ChainError, load_robot
from kinecal.models.skeleton import find_frame
from kinecal.problems.measurements import (NO_PLAUSIBILITY, DataError, chain_reach, check_plausibility,
                                           read_table, rows_from_arrays, to_arrays)
from kinecal.studies.cli import main

UR10_URDF = f"{REAL}/ur10/ur10_robot.urdf"
UR10_CSV = f"{REAL}/ur10/ur10_handeye_23.csv"
TIAGO_URDF = f"{REAL}/tiago/tiago_48_schunk.urdf"
TIAGO_CSV = f"{REAL}/tiago/tiago_qualisys_34.csv"
UR10 = ["--robot", UR10_URDF, "--base-frame", "universe", "--tool-frame", "wrist_3_link", "--measure", "pose"]
TIAGO = ["--robot", TIAGO_URDF, "--base-frame", "universe", "--tool-frame", "wrist_ft_tool_link",
         "--measure", "position"]
UR10_JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
               "wrist_3_joint"]
TIAGO_ARM = [f"arm_{i}_joint" for i in range(1, 8)]


def quiet(*a, **k):
    pass


@pytest.fixture(scope="module")
def ur10():
    return load_robot(UR10_URDF, "universe", "wrist_3_link")


@pytest.fixture(scope="module")
def tiago():
    return load_robot(TIAGO_URDF, "universe", "wrist_ft_tool_link")


def rows_of(df, chain, measure, tmp_path, name="d.csv", header=None, warn=quiet):
    path = tmp_path / name
    with open(path, "w") as f:
        if header:
            f.write(header + "\n")
        df.to_csv(f, index=False)
    return to_arrays(read_table(str(path)), chain, measure, warn=warn)


def positions_in_mm(df):
    return df.assign(**{c: df[c] * 1e3 for c in df.columns if c[0] in "xyz" and c[1:].isdigit()})


def run(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def assert_one_line_error(code, err):
    assert code == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("kinecal: error: "), err
    return lines[0]


def assert_nothing_written(out_dir, urdf):
    assert not os.path.exists(os.path.join(out_dir, "result.json"))
    assert not os.path.exists(urdf) and not os.path.exists(os.path.splitext(urdf)[0] + ".calibration.json")


# --- the bundled files are plausible --------------------------------------------------------------------------
def test_bundled_files_pass_the_plausibility_check(ur10, tiago):
    warned = []
    assert check_plausibility(ur10, to_arrays(read_table(UR10_CSV), ur10, "pose", warn=warned.append)) == []
    rows = to_arrays(read_table(TIAGO_CSV), tiago, "position", warn=warned.append)
    assert check_plausibility(tiago, rows) == []
    # TIAGo's torso_lift_joint at 0.350184 against 0.35 stays the warning of to_arrays, not an error
    assert any("torso_lift_joint" in w and "outside its limits" in w for w in warned)
    assert 1.0 < chain_reach(ur10) < 2.0 and 0.8 < chain_reach(tiago) < 1.6


# --- positions in millimetres without a suffix ----------------------------------------------------------------
@pytest.mark.parametrize("robot", ["ur10", "tiago"])
def test_positions_in_mm_without_suffix_are_an_error_naming_the_columns(robot, ur10, tiago, tmp_path):
    chain, csv, measure = (ur10, UR10_CSV, "pose") if robot == "ur10" else (tiago, TIAGO_CSV, "position")
    rows = rows_of(positions_in_mm(pd.read_csv(csv)), chain, measure, tmp_path)
    with pytest.raises(DataError) as e:
        check_plausibility(chain, rows)
    msg = str(e.value)
    assert "\n" not in msg
    assert "x1, y1, z1" in msg and "millimetres" in msg and "x1_mm, y1_mm, z1_mm" in msg
    assert "# units: length=mm" in msg and NO_PLAUSIBILITY in msg
    if robot == "tiago":  # the header would also convert the prismatic torso joint: the message says so
        assert "torso_lift_joint_m" in msg


def test_positions_in_mm_declared_are_plausible(ur10, tiago, tmp_path):
    mm = positions_in_mm(pd.read_csv(UR10_CSV))
    ref = to_arrays(read_table(UR10_CSV), ur10, "pose", warn=quiet)
    suffixed = mm.rename(columns={c: c + "_mm" for c in ("x1", "y1", "z1")})
    for rows in (rows_of(suffixed, ur10, "pose", tmp_path, "s.csv"),
                 rows_of(mm, ur10, "pose", tmp_path, "h.csv", header="# units: length=mm")):
        assert check_plausibility(ur10, rows) == []
        assert np.allclose(rows.y, ref.y)
    t = positions_in_mm(pd.read_csv(TIAGO_CSV))
    t = t.rename(columns={c: c + "_mm" for c in t.columns if c[0] in "xyz"})
    assert check_plausibility(tiago, rows_of(t, tiago, "position", tmp_path, "t.csv")) == []


def test_positions_in_cm_name_centimetres(ur10, tmp_path):
    df = pd.read_csv(UR10_CSV)
    df = df.assign(**{c: df[c] * 100 for c in ("x1", "y1", "z1")})
    with pytest.raises(DataError, match="x1_cm, y1_cm, z1_cm"):
        check_plausibility(ur10, rows_of(df, ur10, "pose", tmp_path))


# --- joints in degrees without a suffix -----------------------------------------------------------------------
def test_joints_in_degrees_without_suffix_are_an_error_naming_the_columns(ur10, tiago, tmp_path):
    df = pd.read_csv(UR10_CSV)
    df[UR10_JOINTS] = np.degrees(df[UR10_JOINTS])
    warned = []
    rows = rows_of(df, ur10, "pose", tmp_path, warn=warned.append)
    with pytest.raises(DataError) as e:
        check_plausibility(ur10, rows)
    msg = str(e.value)
    assert "\n" not in msg and "degrees" in msg and NO_PLAUSIBILITY in msg
    assert ", ".join(UR10_JOINTS) in msg and ", ".join(j + "_deg" for j in UR10_JOINTS) in msg
    assert "# units: angle=deg" in msg
    # TIAGo: the arm in degrees, the prismatic torso in metres
    t = pd.read_csv(TIAGO_CSV)
    t[TIAGO_ARM] = np.degrees(t[TIAGO_ARM])
    with pytest.raises(DataError) as e:
        check_plausibility(tiago, rows_of(t, tiago, "position", tmp_path, "t.csv"))
    msg = str(e.value)
    assert ", ".join(j + "_deg" for j in TIAGO_ARM) in msg and "torso_lift_joint" not in msg


def test_joints_in_degrees_declared_are_plausible(ur10, tmp_path):
    ref = to_arrays(read_table(UR10_CSV), ur10, "pose", warn=quiet)
    df = pd.read_csv(UR10_CSV)
    df[UR10_JOINTS] = np.degrees(df[UR10_JOINTS])
    suffixed = df.rename(columns={j: j + "_deg" for j in UR10_JOINTS})
    rows = rows_of(suffixed, ur10, "pose", tmp_path, "s.csv")
    assert check_plausibility(ur10, rows) == [] and np.allclose(rows.q, ref.q)
    # the header converts every angle column without a suffix: the orientation too
    phi = ["phix1", "phiy1", "phiz1"]
    df[phi] = np.degrees(df[phi])
    rows = rows_of(df, ur10, "pose", tmp_path, "h.csv", header="# units: angle=deg")
    assert check_plausibility(ur10, rows) == [] and np.allclose(rows.q, ref.q) and np.allclose(rows.y, ref.y)


def test_prismatic_joint_in_mm_is_an_error(tiago, tmp_path):
    t = pd.read_csv(TIAGO_CSV)
    t["torso_lift_joint"] *= 1e3
    with pytest.raises(DataError, match="torso_lift_joint_mm"):
        check_plausibility(tiago, rows_of(t, tiago, "position", tmp_path))


def test_orientation_in_degrees_is_an_error(ur10, tmp_path):
    df = pd.read_csv(UR10_CSV)
    phi = ["phix1", "phiy1", "phiz1"]
    df[phi] = np.degrees(df[phi])
    with pytest.raises(DataError, match="phix1_deg, phiy1_deg, phiz1_deg"):
        check_plausibility(ur10, rows_of(df, ur10, "pose", tmp_path))


def test_joint_limit_excursions_small_warn_large_fail(ur10, tmp_path):
    df = pd.read_csv(UR10_CSV)
    lo, hi = ur10.skeleton.limits[:, 2]  # elbow_joint [-pi, pi]
    rng = hi - lo
    df.loc[3, "elbow_joint"] = hi + 0.04 * rng  # 4 % of the range past: to_arrays' warning, plausible
    warned = []
    rows = rows_of(df, ur10, "pose", tmp_path, warn=warned.append)
    assert check_plausibility(ur10, rows) == []
    assert any("elbow_joint" in w for w in warned)
    df.loc[3, "elbow_joint"] = hi + 0.06 * rng  # 6 %: an error naming the joint and the row
    with pytest.raises(DataError) as e:
        check_plausibility(ur10, rows_of(df, ur10, "pose", tmp_path, "b.csv"))
    msg = str(e.value)
    assert "'elbow_joint' is past its limits" in msg and "row(s) 4" in msg and "degrees" not in msg


def test_rows_from_arrays_are_checked_with_generic_names(ur10):
    rows = to_arrays(read_table(UR10_CSV), ur10, "pose", warn=quiet)
    T = np.zeros((len(rows), 4, 4))
    T[:, :3, :3] = rows.y[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
    T[:, :3, 3] = rows.y[:, :3] * 1e3
    T[:, 3, 3] = 1
    with pytest.raises(DataError, match="x1_mm"):
        check_plausibility(ur10, rows_from_arrays(rows.q, T, "pose"))
    T[:, :3, 3] = rows.y[:, :3]
    assert check_plausibility(ur10, rows_from_arrays(rows.q, T, "pose")) == []


def test_a_point_far_from_the_others_is_a_warning(ur10, tmp_path):
    df = pd.read_csv(UR10_CSV)
    df.loc[5, "x1"] += 20.0
    w = check_plausibility(ur10, rows_of(df, ur10, "pose", tmp_path))
    assert len(w) == 1 and "row(s) 6" in w[0]


# --- a header padded with spaces ------------------------------------------------------------------------------
def padded(df):
    return df.rename(columns={c: (f" {c}" if i % 2 else f"{c} ") for i, c in enumerate(df.columns)})


@pytest.mark.parametrize("ext", ["csv", "parquet"])
def test_padded_header_names_are_stripped_with_one_note(ur10, tmp_path, ext):
    path = str(tmp_path / f"p.{ext}")
    df = padded(pd.read_csv(UR10_CSV))
    df.to_csv(path, index=False) if ext == "csv" else df.to_parquet(path)
    ref = to_arrays(read_table(UR10_CSV), ur10, "pose", warn=quiet)
    notes = []
    rows = to_arrays(read_table(path), ur10, "pose", warn=notes.append)  # read_table's note through to_arrays
    assert np.allclose(rows.q, ref.q) and np.allclose(rows.y, ref.y)
    assert len(notes) == 1 and "padded with spaces" in notes[0] and "' y1'" in notes[0]
    direct = []
    read_table(path, warn=direct.append)  # or straight to read_table's own warn
    assert direct == notes


@pytest.mark.parametrize("ext", ["csv", "parquet"])
def test_names_equal_after_stripping_are_duplicates(tmp_path, ext):
    df = pd.read_csv(UR10_CSV)
    df.columns = list(df.columns[:-1]) + [" x1"]
    path = str(tmp_path / f"d.{ext}")
    df.to_csv(path, index=False) if ext == "csv" else df.to_parquet(path)
    with pytest.raises(DataError, match="duplicated column"):
        read_table(path)


# --- a URDF whose frames share a name -------------------------------------------------------------------------
def ur10_with_shared_name(tmp_path, same=True):
    """The UR10 URDF with a joint renamed to 'tool0', the name of a link: the fixed joint flange-tool0 (whose
    child is the tool0 link: one placement) or wrist_3-flange (the flange, turned against tool0)."""
    with open(UR10_URDF) as f:
        text = f.read()
    old = '<joint name="flange-tool0"' if same else '<joint name="wrist_3-flange"'
    assert old in text
    path = tmp_path / ("same.urdf" if same else "diff.urdf")
    path.write_text(text.replace(old, '<joint name="tool0"'))
    return str(path)


def test_frames_of_one_name_at_one_placement_are_one_frame(tmp_path):
    import pinocchio as pin

    urdf = ur10_with_shared_name(tmp_path, same=True)
    pm = pin.buildModelFromUrdf(urdf)
    fid, note = find_frame(pm, "tool0", "tool")
    assert pm.frames[fid].type == pin.FrameType.BODY
    assert note == ("tool frame 'tool0': 2 frames have this name (FIXED_JOINT, BODY) at one placement; "
                    "using the BODY frame")
    assert find_frame(pm, "wrist_3_link", "tool")[1] is None
    notes = []
    chain = load_robot(urdf, "universe", "tool0", warn=notes.append)
    assert notes == [note] and chain.skeleton.notes == (note,)
    ref = load_robot(UR10_URDF, "universe", "tool0")
    q = np.random.default_rng(0).uniform(-2, 2, 6)
    assert np.allclose(np.asarray(chain.skeleton.fk(q), float), np.asarray(ref.skeleton.fk(q), float))
    # as the base frame too
    load_robot(urdf, "tool0", "base_link", warn=notes.append)
    assert notes[-1].startswith("base frame 'tool0'")


def test_frames_of_one_name_at_different_placements_are_a_one_line_error(tmp_path):
    urdf = ur10_with_shared_name(tmp_path, same=False)
    with pytest.raises(ChainError) as e:
        load_robot(urdf, "universe", "tool0")
    msg = str(e.value)
    assert "\n" not in msg and "different placements" in msg
    assert "FIXED_JOINT on joint 'wrist_3_joint'" in msg and "BODY on joint 'wrist_3_joint'" in msg
    assert "rpy (0, 0, 0) deg" in msg and "rpy (90, 0, 90) deg" in msg
    with pytest.raises(ChainError, match="unknown tool frame 'tool00'; did you mean: tool0, flange-tool0"):
        load_robot(urdf, "universe", "tool00")
    load_robot(urdf, "universe", "wrist_3_link")  # the shared name elsewhere in the tree is no matter


# --- the same mistakes through the command line ---------------------------------------------------------------
def test_cli_padded_header_calibrates_and_says_so(tmp_path, capsys):
    path = tmp_path / "p.csv"
    padded(pd.read_csv(UR10_CSV)).to_csv(path, index=False)
    code, out, err = run(["calibrate", *UR10, "--data", str(path), "--prior", "none", "--out", str(tmp_path / "o")],
                         capsys)
    assert code == 0, err
    assert sum("padded with spaces" in ln for ln in out.splitlines()) == 1
    assert (tmp_path / "o" / "result.json").exists()


def test_cli_shared_frame_name_one_placement_calibrates_and_names_the_frame(tmp_path, capsys):
    urdf = ur10_with_shared_name(tmp_path, same=True)
    args = [a if a != UR10_URDF else urdf for a in UR10]
    args[args.index("wrist_3_link")] = "tool0"
    code, out, err = run(["calibrate", *args, "--data", UR10_CSV, "--prior", "none", "--out", str(tmp_path / "o")],
                         capsys)
    assert code == 0, err
    assert sum("using the BODY frame" in ln for ln in out.splitlines()) == 1
    assert (tmp_path / "o" / "result.json").exists()


def test_cli_shared_frame_name_different_placements_is_one_line(tmp_path, capsys):
    urdf = ur10_with_shared_name(tmp_path, same=False)
    args = [a if a != UR10_URDF else urdf for a in UR10]
    args[args.index("wrist_3_link")] = "tool0"
    out_dir, exported = str(tmp_path / "o"), str(tmp_path / "cal.urdf")
    code, _, err = run(["calibrate", *args, "--data", UR10_CSV, "--out", out_dir, "--export-urdf", exported],
                         capsys)
    line = assert_one_line_error(code, err)
    assert "tool frame 'tool0'" in line and "FIXED_JOINT" in line and "BODY" in line
    assert_nothing_written(out_dir, exported)


@pytest.mark.parametrize("robot", ["ur10", "tiago"])
def test_cli_positions_in_mm_are_refused(robot, tmp_path, capsys):
    csv, args = (UR10_CSV, UR10) if robot == "ur10" else (TIAGO_CSV, TIAGO)
    path = tmp_path / "mm.csv"
    positions_in_mm(pd.read_csv(csv)).to_csv(path, index=False)
    out_dir, exported = str(tmp_path / "o"), str(tmp_path / "cal.urdf")
    code, _, err = run(["calibrate", *args, "--data", str(path), "--out", out_dir, "--export-urdf", exported],
                         capsys)
    line = assert_one_line_error(code, err)
    assert "x1, y1, z1" in line and "x1_mm" in line and NO_PLAUSIBILITY in line
    assert_nothing_written(out_dir, exported)


@pytest.mark.parametrize("robot", ["ur10", "tiago"])
def test_cli_joints_in_degrees_are_refused(robot, tmp_path, capsys):
    csv, args, joints = (UR10_CSV, UR10, UR10_JOINTS) if robot == "ur10" else (TIAGO_CSV, TIAGO, TIAGO_ARM)
    df = pd.read_csv(csv)
    df[joints] = np.degrees(df[joints])
    path = tmp_path / "deg.csv"
    df.to_csv(path, index=False)
    out_dir, exported = str(tmp_path / "o"), str(tmp_path / "cal.urdf")
    code, _, err = run(["calibrate", *args, "--data", str(path), "--out", out_dir, "--export-urdf", exported],
                         capsys)
    line = assert_one_line_error(code, err)
    assert ", ".join(joints) in line and f"{joints[0]}_deg" in line and NO_PLAUSIBILITY in line
    assert_nothing_written(out_dir, exported)


def test_cli_no_plausibility_lets_declared_real_cases_through(tmp_path, capsys):
    """The switch named in the message skips the check (here on the bundled file, which passes either way)."""
    code, _, err = run(["calibrate", *UR10, "--data", UR10_CSV, "--prior", "none", NO_PLAUSIBILITY,
                          "--out", str(tmp_path / "o")], capsys)
    assert code == 0, err
