"""read_table(plain=True): a CSV of plain numbers read without pandas (issue 17, target 1: pandas' import was ~0.2 s
of the UR10 job). It must give what pandas' reader gives, bit for bit, and hand every other file to pandas, so that
its values, warnings and errors stay pandas' own."""
from __future__ import annotations

import os

import numpy as np
import pandas as pd
import pytest

from conftest import REAL
from kinecal.problems import DataError, read_table, to_arrays
from kinecal.problems.measurements import NumberTable

REAL_FILES = [os.path.join(REAL, "ur10", "ur10_handeye_23.csv"), os.path.join(REAL, "tiago", "tiago_qualisys_34.csv")]


def _same_table(a, b):
    """Same columns, attrs and bits (NaN and -0.0 included)."""
    assert list(a.columns) == list(b.columns)
    assert a.attrs == b.attrs
    assert np.array_equal(np.asarray(a.index), np.asarray(b.index))
    for c in a.columns:
        x, y = np.asarray(a[c], float), np.asarray(b[c], float)
        assert x.view(np.int64).tolist() == y.view(np.int64).tolist(), c


@pytest.mark.parametrize("path", REAL_FILES, ids=["ur10", "tiago"])
def test_the_real_files_read_without_pandas_are_what_pandas_reads(path):
    plain, df = read_table(path, plain=True), read_table(path)
    assert isinstance(plain, NumberTable) and isinstance(df, pd.DataFrame)
    _same_table(plain, df)


def test_the_ur10_rows_are_the_same_bits_from_either_table():
    from kinecal.models import load_robot
    from kinecal.studies.datasets import resolve
    from kinecal.studies.hand_eye import UR10

    chain = load_robot(resolve(UR10["robot"], "robot"), UR10["base_frame"], UR10["tool_frame"])
    notes_a, notes_b = [], []
    a = to_arrays(read_table(REAL_FILES[0], plain=True), chain, "pose", warn=notes_a.append)
    b = to_arrays(read_table(REAL_FILES[0]), chain, "pose", warn=notes_b.append)
    for name in ("q", "y", "mask", "index"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert getattr(a, name).dtype == getattr(b, name).dtype, name
    assert a.info == b.info and notes_a == notes_b


@pytest.mark.skipif(tuple(int(v) for v in pd.__version__.split(".")[:2]) < (3, 1),
                    reason="pandas before 3.1 parses with precise_xstrtod, not correctly rounded on long mantissas "
                           "(this reader is Python's float: correctly rounded)")
def test_number_texts_parse_to_pandas_bits(tmp_path):
    rng = np.random.default_rng(7)
    v = np.concatenate([rng.normal(size=3000) * 10.0 ** rng.integers(-12, 8, 3000), [0.0, -0.0, 1e-320, 1e300]])
    texts = ([repr(float(x)) for x in v] + [f"{x:.17g}" for x in v] + [f"{x:.4f}" for x in v] + [f"{x:.30e}" for x in v]
             + ["1.", ".5", "-.5", "+2", "007", "1E5", "1e-5", "-0", "123456789012345678901234567890", "1e400",
                "-1e400"])
    k = 4
    texts += ["0"] * (-len(texts) % k)
    lines = [",".join(texts[i:i + k]) for i in range(0, len(texts), k)]
    p = tmp_path / "t.csv"
    p.write_text("a,b,c,d\n" + "\n".join(lines) + "\n")
    plain = read_table(str(p), plain=True)
    assert isinstance(plain, NumberTable)
    _same_table(plain, read_table(str(p)))


@pytest.mark.parametrize("body", [
    "1,2\n3,\n",  # a missing value: pandas' NaN, then to_arrays' error naming column and row
    "1,2\nnan,4\n", "1,2\ninf,4\n", "1,2\n1_0,4\n", "1,2\n 1,4\n", "1,2\n1 ,4\n", "1,2\nabc,4\n",
    "1,2\n\u0663,4\n", "1,2\n\uff11.5,4\n",  # digits other than ASCII's, which float() reads
    "1,2\n\"3\",4\n", "1,2\n\n3,4\n", "1,2\n3,4 # a note\n", "1,2\r\n3,4\r\n", "1,2\n3,4,5\n", "1,2\n3\n",
    "1,2\n# a comment between rows\n3,4\n", "1,2\n0x10,4\n", "1,2\n1e,4\n", "1,2\n.,4\n", "1,2\n3,4\n\n\n",
], ids=lambda b: repr(b)[:24])
def test_anything_else_is_read_by_pandas_with_its_values_and_errors(tmp_path, body):
    p = tmp_path / "t.csv"
    p.write_text("a,b\n" + body, newline="")
    def outcome(plain):
        try:
            return read_table(str(p), plain=plain)
        except DataError as e:
            return str(e)

    got, ref = outcome(True), outcome(False)
    if isinstance(ref, str):  # pandas refuses it (a row of 3 fields under 2 names): the same message
        assert got == ref
    else:
        assert isinstance(got, pd.DataFrame)
        pd.testing.assert_frame_equal(got, ref)


@pytest.mark.parametrize("head", ["\ufeffa,b\n", "a,\n", "a,b#c\n", '"a",b\n'], ids=["bom", "unnamed", "hash", "quote"])
def test_headers_pandas_reads_its_own_way_go_to_pandas(tmp_path, head):
    p = tmp_path / "t.csv"
    p.write_text(head + "1,2\n3,4\n", encoding="utf-8")
    assert isinstance(read_table(str(p), plain=True), pd.DataFrame)


def test_negative_zeros_read_as_pandas_types_their_columns(tmp_path):
    p = tmp_path / "t.csv"  # a: integers (pandas: int64, its -0 a 0); b: floats (-0 stays -0.0); c: -0 among floats
    p.write_text("a,b,c\n1,0.5,-0\n-0,-0.0,2.5\n+0,-0,-3\n")
    plain = read_table(str(p), plain=True)
    assert isinstance(plain, NumberTable)
    _same_table(plain, read_table(str(p)))
    assert np.signbit(plain["b"][1]) and not np.signbit(plain["a"][1]) and np.signbit(plain["c"][0])


def test_units_suffixes_and_padded_names_read_alike(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("# units: length=mm angle=deg\n# robot: test\n x , y,z,roll,pitch ,yaw,j1_rad,j2,z2_m\n"
                 "1000,2.5,-3,90,0,45,0.5,10,1.5\n-1.25e3,0,7,-90,1,2,0.25,-10,2\n")
    notes_a, notes_b = [], []
    a, b = read_table(str(p), warn=notes_a.append, plain=True), read_table(str(p), warn=notes_b.append)
    assert isinstance(a, NumberTable)
    _same_table(a, b)
    assert notes_a == notes_b and "padded with spaces" in notes_a[0]
    assert a["x"][0] == 1.0 and a["roll"][0] == np.pi / 2 and a["z2"][1] == 2.0
    # without warn, the notes ride on the table for to_arrays, as on a DataFrame
    assert read_table(str(p), plain=True).attrs["notes"] == read_table(str(p)).attrs["notes"]


def test_the_errors_of_a_plain_file_are_the_errors_of_pandas_reading_it(tmp_path):
    from kinecal.models import load_robot
    from kinecal.studies.datasets import resolve
    from kinecal.studies.hand_eye import UR10

    chain = load_robot(resolve(UR10["robot"], "robot"), UR10["base_frame"], UR10["tool_frame"])
    src = read_table(REAL_FILES[0])
    bad = src.drop(columns=["elbow_joint"]).assign(x1=src["x1"] * 1e5)  # a joint missing, implausible x1 values
    p = tmp_path / "bad.csv"
    bad.to_csv(p, index=False)
    errors = []
    for plain in (True, False):
        with pytest.raises(DataError) as e:
            to_arrays(read_table(str(p), plain=plain), chain, "pose", warn=lambda *a: None)
        errors.append(str(e.value))
    assert errors[0] == errors[1] and "elbow_joint" in errors[0]
    p.write_text("x1,y1\n")  # a header alone: empty, by either reader
    for plain in (True, False):
        with pytest.raises(DataError, match="empty"):
            read_table(str(p), plain=plain)
