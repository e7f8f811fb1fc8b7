"""Measurement tables: units, orientation encodings, CSV/Parquet, and a fuzz of the loaders."""
import json
import os

import numpy as np
import pandas as pd
import pytest

from conftest import REAL
from kinecal.models import load_robot
from kinecal.models import transforms as tf
from kinecal.problems import DataError, read_table, to_arrays
from kinecal.studies.cli import main

UR10_CSV = f"{REAL}/ur10/ur10_handeye_23.csv"
UR10 = ["--robot", f"{REAL}/ur10/ur10_robot.urdf", "--base-frame", "universe", "--tool-frame", "wrist_3_link"]


@pytest.fixture(scope="module")
def ur10():
    return load_robot(f"{REAL}/ur10/ur10_robot.urdf", "universe", "wrist_3_link")


def test_units_quaternions_and_rotation_vectors_give_the_same_rows(tmp_path, ur10):
    ref = to_arrays(read_table(UR10_CSV), ur10, "pose", warn=lambda *a: None)
    df = pd.read_csv(UR10_CSV)
    R = [tf.rpy(*a)[:3, :3] for a in df[["phix1", "phiy1", "phiz1"]].to_numpy()]
    import pinocchio as pin

    quats = np.array([pin.Quaternion(Ri).coeffs() for Ri in R])  # x, y, z, w
    rv = np.array([pin.log3(Ri) for Ri in R])
    alt = df.drop(columns=["phix1", "phiy1", "phiz1", "x1", "y1", "z1"]).copy()
    alt["x_mm"], alt["y_mm"], alt["z_mm"] = df.x1 * 1e3, df.y1 * 1e3, df.z1 * 1e3
    alt["qw"], alt["qx"], alt["qy"], alt["qz"] = quats[:, 3], quats[:, 0], quats[:, 1], quats[:, 2]
    alt["elbow_joint_deg"] = np.degrees(alt.pop("elbow_joint"))
    alt.to_csv(tmp_path / "q.csv", index=False)
    rows = to_arrays(read_table(str(tmp_path / "q.csv")), ur10, "pose", warn=lambda *a: None)
    assert np.abs(rows.y - ref.y).max() < 1e-12 and np.abs(rows.q - ref.q).max() < 1e-12
    alt2 = df.drop(columns=["phix1", "phiy1", "phiz1"]).copy()
    alt2["rvx"], alt2["rvy"], alt2["rvz"] = rv.T
    alt2.rename(columns={"x1": "x", "y1": "y", "z1": "z"}).to_parquet(tmp_path / "r.parquet")
    rows = to_arrays(read_table(str(tmp_path / "r.parquet")), ur10, "pose", warn=lambda *a: None)
    assert np.abs(rows.y - ref.y).max() < 1e-12
    # a header comment sets the units of unsuffixed columns
    hdr = df.copy()
    for c in ("x1", "y1", "z1"):
        hdr[c] *= 1e3
    with open(tmp_path / "h.csv", "w") as f:
        f.write("# units: length=mm angle=rad\n")
        hdr.to_csv(f, index=False)
    rows = to_arrays(read_table(str(tmp_path / "h.csv")), ur10, "pose", warn=lambda *a: None)
    assert np.abs(rows.y - ref.y).max() < 1e-12
    # ... and angle=deg reaches the joint columns too (those without a suffix)
    deg = df.copy()
    for c in ("phix1", "phiy1", "phiz1", *ur10.joint_names):
        deg[c] = np.degrees(deg[c])
    with open(tmp_path / "d.csv", "w") as f:
        f.write("# units: length=m angle=deg\n")
        deg.to_csv(f, index=False)
    rows = to_arrays(read_table(str(tmp_path / "d.csv")), ur10, "pose", warn=lambda *a: None)
    assert np.abs(rows.y - ref.y).max() < 1e-12 and np.abs(rows.q - ref.q).max() < 1e-12


def test_a_quaternion_that_is_not_a_rotation_is_named(tmp_path, ur10):
    df = pd.read_csv(UR10_CSV).drop(columns=["phix1", "phiy1", "phiz1"])
    df["qw"], df["qx"], df["qy"], df["qz"] = 1.0, 0.0, 0.0, 0.0
    df.loc[4, "qw"] = 0.5
    df.to_csv(tmp_path / "bad.csv", index=False)
    with pytest.raises(DataError, match=r"row 5: quaternion \(qw, qx, qy, qz\) has norm 0.5"):
        to_arrays(read_table(str(tmp_path / "bad.csv")), ur10, "pose")


def test_convert_round_trip(tmp_path, capsys):
    assert main(["convert", UR10_CSV, str(tmp_path / "d.parquet")]) == 0
    assert main(["convert", str(tmp_path / "d.parquet"), str(tmp_path / "d.csv")]) == 0
    a, b = pd.read_csv(UR10_CSV), pd.read_csv(tmp_path / "d.csv")
    assert list(a.columns) == list(b.columns) and np.abs(a.to_numpy() - b.to_numpy()).max() < 1e-15


def _fuzz_cases(rng):
    good = open(UR10_CSV, "rb").read()
    yield "random bytes", bytes(rng.integers(0, 256, 2000, dtype=np.uint8))
    yield "empty file", b""
    yield "header only", good.split(b"\n")[0] + b"\n"
    for k in (30, 200, len(good) // 2):
        yield f"truncated at {k}", good[:k]
    text = good.decode()
    lines = text.splitlines()
    yield "duplicated column", (lines[0] + ",x1\n" + "\n".join(ln + ",0" for ln in lines[1:])).encode()
    yield "wrong types", text.replace(lines[3].split(",")[7], "elbow", 1).encode()
    yield "huge values", text.replace(lines[2].split(",")[0], "1e308", 1).encode()
    yield "nan", text.replace(lines[5].split(",")[8], "nan", 1).encode()
    yield "utf-16", text.encode("utf-16")
    for i in range(6):
        b = bytearray(good)
        for j in rng.integers(0, len(b), 5):
            b[j] = int(rng.integers(0, 256))
        yield f"corrupted bytes {i}", bytes(b)


def test_fuzz_of_the_loaders_gives_one_line_errors_and_no_result(tmp_path, capsys):
    rng = np.random.default_rng(0)
    n_err = 0
    for name, content in _fuzz_cases(rng):
        for ext in (".csv", ".parquet"):
            path = tmp_path / f"f{ext}"
            path.write_bytes(content)
            out = tmp_path / "out"
            code = main(["calibrate", *UR10, "--data", str(path), "--prior", "none", "--loss", "l2",
                         "--out", str(out)])
            cap = capsys.readouterr()
            assert "Traceback" not in cap.err, name
            if code != 0:
                n_err += 1
                assert code in (2, 3) and cap.err.count("\n") == 1 and cap.err.startswith("kinecal: error:"), \
                    (name, ext, cap.err)
                assert not (out / "result.json").exists(), name
            else:  # a corruption that still parses to a valid table calibrates like any data
                assert json.load(open(out / "result.json"))["success"]
                for f in os.listdir(out):
                    os.remove(out / f)
    assert n_err >= 20
