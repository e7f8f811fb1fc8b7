"""Measurement tables: pandas DataFrames with joint columns (named as in the URDF) and measured quantities.

Columns (metres, radians unless said otherwise):
  joints          one column per joint of the base-to-tool path, named as the joint
  pose / marker 1 ``x,y,z`` + ``roll,pitch,yaw``  or  ``x1,y1,z1`` + ``phix1,phiy1,phiz1``
                  (orientation: ROS fixed-axis RPY, R = Rz(yaw) Ry(pitch) Rx(roll)), or a unit quaternion
                  ``qw,qx,qy,qz`` (``qw1,...``), or a rotation vector ``rvx,rvy,rvz`` (``rvx1,...``) [rad]
  further markers ``x2,y2,z2``, ``x3,y3,z3``, ... (positions of other points of the same rigid body)
Units: a column suffix ``_mm``, ``_m``, ``_deg`` or ``_rad`` (``x_mm``, ``elbow_joint_deg``), or a header comment
``# units: length=mm angle=deg`` for the columns without a suffix; values are converted to metres and radians on
load (``read_table``).

``to_arrays`` validates a table (missing or non-numeric columns, NaN/inf, rotations, joint limits) and returns the
row arrays a problem puts into its LeastSquaresProblem. Every error names the column and the row.
``check_plausibility`` checks the units of those rows against the robot (joint limits, 2 pi, the chain's reach)
before any fit: one-line errors that say which columns look like which unit and how to declare it.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

import numpy as np

from kinecal.models import transforms as tf
from kinecal.models.common import atomic_write


class DataError(ValueError):
    """Measurement data that cannot be used as it is."""


POSE_COMPONENTS = ("x", "y", "z", "rx", "ry", "rz")


def parse_measure(measure: str, markers=(1,)):
    """'pose' | 'position' | a comma list of pose components (partial measurement, e.g. 'x,y,z,rz').

    Returns (kind, mask): kind 'pose' or 'position'; mask the measured components of one row's residual."""
    if measure == "pose":
        if len(markers) != 1:
            raise DataError("pose measurements use one marker; give --markers with a single marker or "
                            "--measure position")
        return "pose", np.ones(6, bool)
    if measure == "position":
        return "position", np.ones(3 * len(markers), bool)
    comps = [c.strip() for c in measure.split(",") if c.strip()]
    bad = [c for c in comps if c not in POSE_COMPONENTS]
    if bad or not comps:
        raise DataError(f"unknown measured component(s) {', '.join(bad) or '(none)'}: use pose, position or a "
                        f"list of {', '.join(POSE_COMPONENTS)}")
    if any(c.startswith("r") for c in comps):
        return "pose", np.array([c in comps for c in POSE_COMPONENTS])
    return "position", np.tile(np.array([c in comps for c in ("x", "y", "z")]), len(markers))


@dataclass(frozen=True)
class Rows:
    """Arrays of one data set. q: N x n [rad|m] (for a drift model: the joints, then its covariate columns, in their
    own units); y: N x ny measured values (pose: position then the rotation matrix, column-major; position: 3 per
    marker); mask: N x nr (1 = measured)."""

    q: np.ndarray
    y: np.ndarray
    kind: str
    mask: np.ndarray
    index: np.ndarray  # original row labels
    # where the rows came from (to_arrays): column names, declared units, raw angle ranges; check_plausibility
    # reads it to name the columns in its messages. None for rows built from arrays.
    info: dict | None = field(default=None, compare=False, repr=False)

    def __len__(self):
        return len(self.q)

    def subset(self, idx) -> "Rows":
        idx = np.asarray(idx)
        return Rows(self.q[idx], self.y[idx], self.kind, self.mask[idx], self.index[idx], self.info)


_LENGTH = {"mm": 1e-3, "m": 1.0, "cm": 1e-2, "in": 0.0254}
_ANGLE = {"deg": np.pi / 180, "rad": 1.0}
_ANGLE_COLS = re.compile(r"^(roll|pitch|yaw|phi[xyz]\d*|rv[xyz]\d*)$")
_LENGTH_COLS = re.compile(r"^[xyz]\d*$")


class NumberTable:
    """A measurement table of plain numbers, read without pandas (read_table's ``plain``): what to_arrays,
    normalise_units and header_unit_columns read of a DataFrame. columns: the names in file order; ``table[name]``:
    that column as float64 [the file's units until normalise_units]; index: the row labels 0..N-1; attrs: as a
    DataFrame's. Importing pandas (with pyarrow) costs ~0.2 s of a calibrate process that needs no DataFrame."""

    def __init__(self, columns: dict):
        self._data = {str(k): np.asarray(v, float) for k, v in columns.items()}
        self.columns = list(self._data)
        n = len(next(iter(self._data.values()))) if self._data else 0
        self.index = np.arange(n)
        self.attrs = {}

    def __getitem__(self, name):
        return self._data[name]

    def __len__(self):
        return len(self.index)

    @property
    def shape(self):
        return len(self), len(self.columns)


# a field of a plain-number CSV: decimal digits with an optional sign, point and exponent (no spaces, quotes, NaN
# words or digit separators: such files are pandas' to read, with its rules and messages)
_PLAIN_NUMBER = r"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?"  # (ASCII digits: float() takes others)
_PLAIN_INTEGER = re.compile(r"[-+]?[0-9]+")


def _plain_numbers(path: str, names: list):
    """The columns of a CSV file whose every data field is a plain number (_PLAIN_NUMBER) and whose every line has
    the header's field count, as float64 arrays (Python's correctly rounded float parsing: the values pandas' reader
    gives from pandas 3.1 on, compared bit for bit in tests/test_measurements_plain.py; older pandas can differ in
    the last bit of a 17-digit text; an integer column's -0 is +0.0, as pandas' int64); None for any other file
    (comment text after the header, blank lines, quotes, carriage returns, a byte-order mark, empty or named values,
    ...), which read_table gives to pandas."""
    with open(path, encoding="utf-8", newline="") as f:
        text = f.read()
    if "\r" in text or '"' in text or text.startswith("\ufeff") or "" in names or any("#" in n for n in names):
        return None
    lines = text.split("\n")
    k = 0
    while k < len(lines) and lines[k].startswith("#"):
        k += 1
    body = lines[k + 1:]
    if body and body[-1] == "":
        body.pop()
    if not body:
        return None
    row = re.compile(rf"{_PLAIN_NUMBER}(?:,{_PLAIN_NUMBER}){{{len(names) - 1}}}")
    if not all(row.fullmatch(ln) for ln in body):
        return None
    fields = ",".join(body).split(",")
    values = np.array(fields, dtype=float).reshape(len(body), len(names))
    # a column of integers is int64 to pandas: its "-0" is 0, +0.0 once a float (only a negative zero can differ)
    for j in np.flatnonzero(((values == 0) & np.signbit(values)).any(axis=0)):
        if all(_PLAIN_INTEGER.fullmatch(t) for t in fields[j::len(names)]):
            values[:, j] += 0.0
    return {n: values[:, j] for j, n in enumerate(names)}


def read_table(path: str, warn=None, plain: bool = False):
    """A measurement table from CSV or Parquet, with units converted to metres and radians.

    Errors (DataError) name the file and what is wrong with it: unreadable or empty, duplicated columns, an unknown
    unit. Joint columns with an angle suffix are converted; a header unit comment applies to measured columns.
    Column names padded with spaces (`` shoulder_pan_joint``, ``x `` as FIGAROH writes them) are stripped, with a
    one-line note: to `warn` if given, else kept in ``df.attrs["notes"]`` for ``to_arrays`` to pass to its own.
    Returns a pandas DataFrame; with `plain`, a CSV file of plain numbers (every field a decimal number, every line
    complete) as a NumberTable instead, the same values read without importing pandas (what a calibrate job needs
    of it: to_arrays takes either)."""
    if not os.path.exists(path):
        raise DataError(f"data file not found: {path}")
    header_units = {}
    try:
        df = None
        if path.endswith(".parquet"):
            require_parquet(path)
            import pandas as pd

            df = pd.read_parquet(path)
        else:
            with open(path, "rb") as f:
                head = f.read(4096)
            if b"\x00" in head:
                raise DataError(f"{path}: not a text CSV file (binary content); use .parquet for Parquet files")
            text_head = head.decode("utf-8", errors="replace")
            for line in text_head.splitlines():
                if not line.startswith("#"):
                    break
                m = re.match(r"#\s*units\s*:\s*(.*)", line, re.I)
                if m:
                    for kv in m.group(1).replace(",", " ").split():
                        if "=" not in kv:
                            raise DataError(f"{path}: units comment '{line.strip()}': expected length=mm angle=deg")
                        k, v = kv.split("=", 1)
                        header_units[k.strip().lower()] = v.strip().lower()
            with open(path, encoding="utf-8") as f:
                first = next((ln for ln in f if not ln.startswith("#")), "")
            names = first.rstrip("\n").split(",")
            cols = [c.strip() for c in names]
            dup = sorted({c for c in cols if cols.count(c) > 1 and c})
            if dup:
                raise DataError(f"{path}: duplicated column(s) {', '.join(dup)}")
            columns = _plain_numbers(path, names) if plain else None
            if columns is not None:
                df = NumberTable(columns)
            else:
                import pandas as pd

                df = pd.read_csv(path, comment="#")
    except DataError:
        raise
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a UTF-8 text CSV file") from None
    except (ValueError, OSError) as e:  # (pandas' ParserError and EmptyDataError are ValueErrors)
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DataError(f"{path}: cannot be read as a measurement table ({msg})") from None
    except Exception as e:  # pyarrow raises its own error types for corrupt files
        if type(e).__module__.startswith(("pyarrow", "fastparquet")):
            raise DataError(f"{path}: not a readable Parquet file ({type(e).__name__})") from None
        raise
    if df.shape[1] == 0 or len(df) == 0:
        raise DataError(f"{path}: the table is empty")
    notes = []
    names = [str(c) for c in df.columns]
    stripped = [c.strip() for c in names]
    if stripped != names:
        dup = sorted({c for c in stripped if stripped.count(c) > 1 and c})
        if dup:  # (a CSV's are caught above, on the header line; a Parquet file's here)
            raise DataError(f"{path}: duplicated column(s) {', '.join(dup)}")
        padded = [repr(c) for c, t in zip(names, stripped) if c != t]
        if isinstance(df, NumberTable):
            df = NumberTable({t: df[c] for c, t in zip(names, stripped)})
        else:
            df.columns = stripped
        notes.append(f"{path}: {len(padded)} column name(s) padded with spaces, read without them: "
                     + ", ".join(padded[:4]) + (" ..." if len(padded) > 4 else ""))
    df = normalise_units(df, header_units, path)
    if notes:
        if warn is not None:
            for n in notes:
                warn(n)
        else:
            df.attrs["notes"] = notes
    return df


def normalise_units(df, header_units=None, source="table"):
    """Column suffixes (_mm, _deg, ...) and header units converted away: metres and radians, plain names. A
    DataFrame gives a DataFrame, a NumberTable a NumberTable."""
    header_units = header_units or {}
    lu = header_units.get("length", "m")
    au = header_units.get("angle", "rad")
    if lu not in _LENGTH or au not in _ANGLE:
        raise DataError(f"{source}: unknown unit in the header (length={lu}, angle={au}); "
                        f"lengths: {', '.join(_LENGTH)}; angles: {', '.join(_ANGLE)}")
    out, original, declared = {}, {}, {}
    for c in df.columns:
        name, factor = str(c), None
        m = re.match(r"^(.*)_(mm|m|cm|deg|rad)$", name)
        if m and not name.endswith("_arm") and m.group(1):
            name, unit = m.group(1), m.group(2)
            factor = _LENGTH.get(unit, _ANGLE.get(unit))
            declared[name] = unit
        elif _LENGTH_COLS.match(name):
            factor = _LENGTH[lu]
        elif _ANGLE_COLS.match(name):
            factor = _ANGLE[au]
        if name in out:
            raise DataError(f"{source}: column '{c}' duplicates '{name}' after unit conversion")
        col = df[c]
        if factor not in (None, 1.0) and isinstance(df, NumberTable):
            col = col * factor
        elif factor not in (None, 1.0):
            import pandas as pd

            col = pd.to_numeric(col, errors="coerce").where(col.notna()) * factor
            bad = col.isna() & df[c].notna()
            if bad.any():
                i = int(np.flatnonzero(bad.to_numpy())[0])
                raise DataError(f"column '{c}' is not numeric (row {i + 1}: {df[c].iloc[i]!r})")
        out[name] = col
        original[name] = str(c)
    if isinstance(df, NumberTable):
        res = NumberTable(out)
    else:
        import pandas as pd

        res = pd.DataFrame(out, index=df.index)
    res.attrs["columns"] = original  # plain name -> the column's name in the file
    res.attrs["units"] = declared  # plain name -> the unit of its suffix
    res.attrs["header_units"] = dict(header_units)
    # joint columns are only known with the chain: to_arrays applies these to the unsuffixed ones
    res.attrs["joint_units"] = {"angle": _ANGLE[au], "length": _LENGTH[lu],
                                "suffixed": sorted(str(c) for c in df.columns if re.match(r"^.*_(mm|m|cm|deg|rad)$",
                                                                                          str(c)))}
    return res


def require_parquet(path: str):
    """Parquet is read and written by pyarrow, an optional extra (170 MB): a DataError naming the file and the
    extra to install when it is missing."""
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise DataError(f"{path}: Parquet files need pyarrow, which is not installed: pip install 'kinecal[parquet]' "
                        f"(or use CSV)") from None


def header_unit_columns(df: pd.DataFrame) -> list:
    """Columns of a read_table result whose unit only a chain can settle: without a suffix, not a measured
    position, angle or quaternion column, in a table whose header comment declares units other than metres and
    radians. These are the joint columns (to_arrays applies the header's angle or length unit to each by its joint
    type); a table written without the chain would hold them in the header's units under names that read as SI."""
    hu = df.attrs.get("header_units") or {}
    if hu.get("length", "m") == "m" and hu.get("angle", "rad") == "rad":
        return []
    declared = df.attrs.get("units") or {}
    return [str(c) for c in df.columns if c not in declared and not _LENGTH_COLS.match(str(c))
            and not _ANGLE_COLS.match(str(c)) and not re.match(r"^q[wxyz]\d*$", str(c))]


def write_table(df: pd.DataFrame, path: str):
    """CSV or Parquet by extension, written atomically (a reader never sees half a table)."""
    if path.endswith(".parquet"):
        require_parquet(path)
        atomic_write(path, lambda tmp: df.to_parquet(tmp, index=False), binary_path=True)
    else:
        atomic_write(path, lambda tmp: df.to_csv(tmp, index=False), binary_path=True)


def _marker_columns(df, m):
    """(position columns, orientation columns) of marker m; marker 1 takes plain or '1'-suffixed names."""
    if m == 1 and all(c in df.columns for c in ("x", "y", "z")):
        pos = ["x", "y", "z"]
    else:
        pos = [f"x{m}", f"y{m}", f"z{m}"]
    suffixes = ("", "1") if m == 1 else (str(m),)
    candidates = ([["roll", "pitch", "yaw"]] if m == 1 else []) + [
        names for sfx in suffixes for names in ([f"phix{sfx}", f"phiy{sfx}", f"phiz{sfx}"] if sfx else None,
                                                [f"q{c}{sfx}" for c in "wxyz"], [f"rv{c}{sfx}" for c in "xyz"])
        if names]
    for rot in candidates:
        if all(c in df.columns for c in rot):
            return pos, rot
    return pos, (["phix1", "phiy1", "phiz1"] if m == 1 and pos[0] == "x1" else
                 ["roll", "pitch", "yaw"] if m == 1 else [f"phix{m}", f"phiy{m}", f"phiz{m}"])


def _rotations(df, cols):
    """Rotation matrices (N x 3 x 3) from rpy, quaternion or rotation-vector columns; a non-rotation is an error."""
    vals = np.column_stack([_numeric(df, c) for c in cols])
    if len(cols) == 4:  # quaternion (w, x, y, z)
        nrm = np.linalg.norm(vals, axis=1)
        bad = np.flatnonzero(np.abs(nrm - 1) > 1e-3)
        if bad.size:
            raise DataError(f"row {bad[0] + 1}: quaternion ({', '.join(cols)}) has norm {nrm[bad[0]]:.4g}, "
                            f"not a rotation (norm 1)")
        w, x, y, z = (vals / nrm[:, None]).T
        return np.stack([np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
                         for w, x, y, z in zip(w, x, y, z)]) if len(vals) else np.zeros((0, 3, 3))
    if cols[0].startswith("rv"):
        out = []
        for v in vals:
            a = np.linalg.norm(v)
            out.append(np.eye(3) if a < 1e-15 else tf.axis_angle(v / a, a)[:3, :3])
        return np.stack(out)
    return np.stack([tf.rpy(*a)[:3, :3] for a in vals])


PLAUSIBLE = 1e4  # |value| above this (metres, radians) is a unit or data error, not a measurement


def _floats(df, col, label="column") -> np.ndarray:
    """A table's column as float64: a NumberTable's as it is (numbers already), a DataFrame's by pd.to_numeric, a
    DataError naming the column (`label` 'column') and the first row that is not a number."""
    if isinstance(df, NumberTable):
        return df[col]
    import pandas as pd

    s = pd.to_numeric(df[col], errors="coerce")
    bad = s.isna() & df[col].notna()
    if bad.any():
        i = int(np.flatnonzero(bad.to_numpy())[0])
        raise DataError(f"{label} '{col}' is not numeric (row {i + 1}: {df[col].iloc[i]!r})")
    return s.to_numpy(float)


def _numeric(df, col):
    v = _floats(df, col)
    nonfinite = ~np.isfinite(v)
    if nonfinite.any():
        rows = np.flatnonzero(nonfinite)[:5] + 1
        raise DataError(f"column '{col}' has NaN, missing or infinite values (rows {', '.join(map(str, rows))}"
                        f"{' ...' if nonfinite.sum() > 5 else ''}); drop or fix those rows")
    huge = np.abs(v) > PLAUSIBLE
    if huge.any():
        i = int(np.flatnonzero(huge)[0])
        raise DataError(f"column '{col}' row {i + 1}: {v[i]:.4g} is not a plausible value in metres or radians "
                        f"(wrong units? give them as a suffix, e.g. '{col}_mm')")
    return v


def covariate_values(df, column: str) -> np.ndarray:
    """A covariate column of a table (temperature_C, time_s, load_kg, ...: models.drift) as floats, in its own unit.
    Missing column, non-numeric, NaN or infinite values: a DataError naming the column and the rows."""
    if column not in df.columns:
        raise DataError(f"--drift: no column '{column}' in the table and no joint of that name (columns: "
                        f"{_names_text([str(c) for c in df.columns])})")
    v = _floats(df, column, "covariate column")
    nonfinite = ~np.isfinite(v)
    if nonfinite.any():
        raise DataError(f"covariate column '{column}' has NaN, missing or infinite values (row(s) "
                        f"{_rows_text(np.flatnonzero(nonfinite) + 1)}): a drift model needs its value in every row; "
                        f"drop or fix those rows")
    return v


def to_arrays(df, chain, measure: str = "pose", markers=None, warn=print, covariates=None) -> Rows:
    """Validate a measurement table (a pandas DataFrame, or read_table's NumberTable) against a chain and return its
    Rows.

    covariates: table columns read after the joints (Rows.q = joints, then these columns in their own units), for
    a drift model (models.drift); default: the chain's own ``covariate_columns`` (none for a constant chain)."""
    covariates = tuple(getattr(chain, "covariate_columns", ()) if covariates is None else covariates)
    markers = tuple(markers or chain.markers)
    kind, comp_mask = parse_measure(measure, markers)
    if not isinstance(df, NumberTable):
        import pandas as pd

        if not isinstance(df, pd.DataFrame):
            raise DataError(f"measurements must be a pandas DataFrame, got {type(df).__name__}")
    if len(df) == 0:
        raise DataError("the measurement table has no rows")
    for note in df.attrs.get("notes", ()):  # read_table's notes (names stripped of spaces) when it had no warn
        warn(note)
    joints = chain.joint_names
    missing = [j for j in joints if j not in df.columns]
    if missing:
        raise DataError(f"missing joint column(s) {', '.join(missing)} (the base-to-tool path of "
                        f"{chain.name} needs {', '.join(joints)})")
    q = np.column_stack([_numeric(df, j) for j in joints])
    ju = df.attrs.get("joint_units")
    if ju:  # header units (# units: length=mm angle=deg) on joint columns without a suffix
        suffixed = {re.sub(r"_(mm|m|cm|deg|rad)$", "", c) for c in ju["suffixed"]}
        for k, jt in enumerate(chain.skeleton.joints):
            if jt.name not in suffixed:
                q[:, k] *= ju["angle"] if jt.kind == "R" else ju["length"]
    used = set(joints)
    if covariates:
        q = np.column_stack([q] + [covariate_values(df, c) for c in covariates])
        used |= set(covariates)
    ys = []
    position_columns, angles_max = [], {}
    for m in markers:
        pc, rc = _marker_columns(df, m)
        miss = [c for c in pc + (rc if kind == "pose" else []) if c not in df.columns]
        if miss:
            raise DataError(f"missing measurement column(s) {', '.join(miss)} for marker {m} ({kind} data)")
        measured = [c for c in list(pc) + (list(rc) if kind == "pose" else []) if c in covariates]
        if measured:  # a row would be predicted from its own measurement (held-out and CV rows included)
            raise DataError(f"--drift: '{measured[0]}' is a measured column ({kind} of marker {m}), not a covariate: "
                            f"a drift model may not read the measurement it predicts")
        P = np.column_stack([_numeric(df, c) for c in pc])
        used |= set(pc)
        position_columns.append(list(pc))
        if kind == "pose":
            Rs = _rotations(df, rc)
            used |= set(rc)
            if len(rc) == 3:  # angles (rpy, phi, rotation vector): their largest magnitude, for the unit check
                angles_max.update({c: float(np.abs(_numeric(df, c)).max()) for c in rc})
            ys.append(np.column_stack([P, Rs.transpose(0, 2, 1).reshape(len(df), 9)]))
        else:
            ys.append(P)
    y = np.column_stack(ys)
    # joint limits: a warning, the data may still be right
    lo, hi = chain.skeleton.limits
    out = (q[:, :len(joints)] < lo - 1e-9) | (q[:, :len(joints)] > hi + 1e-9)
    out[:, [not j.limited for j in chain.skeleton.joints]] = False  # default limits (continuous joints, DH tables)
    for k in np.flatnonzero(out.any(axis=0)):
        rows = np.flatnonzero(out[:, k])[:5] + 1
        warn(f"warning: joint '{joints[k]}' outside its limits [{lo[k]:.4g}, {hi[k]:.4g}] in row(s) "
             f"{', '.join(map(str, rows))}")
    # columns not used: joints off the path and further markers are named on one line, anything else warned
    other_joints = [c for c in df.columns if c not in used and (c.endswith("_joint") or c.startswith("joint"))]
    marker_cols = [c for c in df.columns if c not in used and re.match(r"^(x|y|z|phi[xyz]|q[wxyz]|rv[xyz])\d+$", c)]
    rest = [c for c in df.columns if c not in used and c not in other_joints and c not in marker_cols
            and c not in ("roll", "pitch", "yaw", "qw", "qx", "qy", "qz", "rvx", "rvy", "rvz")]
    if other_joints or marker_cols:
        warn("ignored columns (joints off the path, other markers): " + _names_text(other_joints + marker_cols))
    if rest:
        warn("warning: unrecognised column(s) ignored: " + _names_text(rest))
    mask = np.tile(comp_mask.astype(float), (len(df), 1))
    hu = dict(df.attrs.get("header_units") or {})
    units = dict(df.attrs.get("units") or {})
    info = {"columns": {c: (df.attrs.get("columns") or {}).get(c, c) for c in used},
            "joint_units": {j.name: units.get(j.name, hu.get("angle" if j.kind == "R" else "length"))
                            for j in chain.skeleton.joints},
            "position_columns": position_columns,
            "length_units": {c: units.get(c, hu.get("length")) for pc in position_columns for c in pc},
            "angles_max": angles_max, "covariates": list(covariates),
            "angle_units": {c: units.get(c, hu.get("angle")) for c in angles_max}}
    return Rows(q, y, kind, mask, np.asarray(df.index), info)


# ---------------------------------------------------------------------------------------------------------------
# plausibility of the units, before any fit
NO_PLAUSIBILITY = "--no-plausibility"  # the switch that skips check_plausibility (named in its errors)
LIMIT_TOLERANCE = 0.05  # joint values past a limit by more than this fraction of the joint's range: an error
REACH_FACTOR = 10.0  # measured points spread more than this times the chain's reach (+ margin): not metres
TOOL_MARGIN = 0.5  # [m] added to the reach for the unknown tool frame (marker offset, camera, probe)
_UNIT_WORD = {"deg": "degrees", "mm": "millimetres", "cm": "centimetres", "in": "inches"}


def chain_reach(chain) -> float:
    """Upper bound [m] of the distance from the first joint to the tool frame: the lengths of the constant
    transforms from the first joint on (the skeleton's constants) plus the travel of the prismatic joints."""
    sk = chain.skeleton
    r = sum(float(np.linalg.norm(np.asarray(C, float)[:3, 3])) for C in sk.constants[1:])
    return r + sum(max(abs(j.lower), abs(j.upper)) for j in sk.joints if j.kind == "P")


def _median_spread(P):
    """Median distance of the points (rows) from their coordinate-wise median."""
    return float(np.median(np.linalg.norm(P - np.median(P, axis=0), axis=1))) if len(P) else 0.0


def _row_numbers(rows: Rows, positions):
    """1-based row numbers of the table (from the rows' labels when they are integers, else the positions)."""
    positions = np.asarray(positions, int)
    try:
        return np.asarray(rows.index, int)[positions] + 1
    except (TypeError, ValueError):
        return positions + 1


def _names_text(names, k=12):
    """The first k names and how many more: one terminal line however wide the table."""
    return ", ".join(names[:k]) + (f", ... ({len(names)} in all)" if len(names) > k else "")


def _rows_text(numbers, k=5):
    numbers = np.asarray(numbers)
    return ", ".join(map(str, numbers[:k])) + (" ..." if len(numbers) > k else "")


def check_plausibility(chain, rows: Rows, table_info: dict | None = None) -> list[str]:
    """Units of measured data checked against the robot before any fit; returns warnings, raises DataError.

    Errors (one line, naming the columns, the unit they look like and how to declare it, and NO_PLAUSIBILITY):
      - a joint past a limit by more than LIMIT_TOLERANCE of its range (joints without known limits: revolute
        against +-2 pi, prismatic against their default range widened by itself); the column "looks like degrees"
        (millimetres, for a prismatic joint) when most of its values are past and all fit once converted;
      - orientation angles (roll/pitch/yaw, phi, rotation vector) beyond 2 pi + 5 %: degrees;
      - measured points whose median distance from their median point is more than REACH_FACTOR times the chain's
        reach (chain_reach + TOOL_MARGIN): not metres; the unit named is the one that brings their spread nearest
        to the spread of the nominal robot's tool at the same joint values.
    Warnings: single points beyond any reach of the others, points that barely move while the tool moves.
    Small joint excursions (to_arrays' warnings) are not repeated. `table_info`: the rows' provenance
    (Rows.info, which to_arrays fills: column names, declared units); rows from arrays get generic names."""
    info = table_info if table_info is not None else (rows.info or {})
    cols = info.get("columns") or {}
    joint_units = info.get("joint_units") or {}
    sk = chain.skeleton
    q = np.asarray(rows.q, float)
    problems, warnings = [], []
    switch = f"if the values are right, run with {NO_PLAUSIBILITY}"

    # joints ------------------------------------------------------------------------------------------------
    looks = {}  # unit -> [(joint, original column, example)]
    past = []
    for k, j in enumerate(sk.joints):
        v = q[:, k]
        lo, hi = float(j.lower), float(j.upper)
        if not j.limited:
            lo, hi = ((-2 * np.pi, 2 * np.pi) if j.kind == "R" else (lo - (hi - lo), hi + (hi - lo)))
        tol = LIMIT_TOLERANCE * (hi - lo)
        bad = (v < lo - tol) | (v > hi + tol)
        if not bad.any():
            continue
        col = cols.get(j.name, j.name)
        declared = joint_units.get(j.name)
        worst = int(np.argmax(np.maximum(lo - v, v - hi)))
        unit = None
        if declared is None and bad.mean() > 0.5:
            for u in (("deg",) if j.kind == "R" else ("mm", "cm")):
                f = _ANGLE.get(u, _LENGTH.get(u))
                if np.all((v * f >= lo - tol) & (v * f <= hi + tol)):
                    unit = u
                    break
        lim = f"[{lo:.4g}, {hi:.4g}] {'rad' if j.kind == 'R' else 'm'}" + ("" if j.limited else " (no limits known)")
        if unit:
            row = _row_numbers(rows, [worst])[0]
            looks.setdefault(unit, []).append((j.name, col, f"{col}: {v[worst]:.4g} in row {row}, limits {lim}"))
        else:
            past.append(f"joint '{col}'{f' (declared {declared})' if declared else ''} is past its limits {lim} by "
                        f"{max(lo - v[worst], v[worst] - hi):.4g} (more than {LIMIT_TOLERANCE:.0%} of its range) in "
                        f"row(s) {_rows_text(_row_numbers(rows, np.flatnonzero(bad)))}")
    for unit, items in looks.items():
        names = [c for _, c, _ in items]
        suffixed = [f"{n}_{unit}" for n, _, _ in items]
        kind = "angle" if unit == "deg" else "length"
        problems.append(f"joint column(s) {', '.join(names)} look like {_UNIT_WORD[unit]} ({items[0][2]}): name them "
                        f"{', '.join(suffixed)} or add the header line `# units: {kind}={unit}` (it applies to every "
                        f"{kind} column without a suffix)")
    problems += past

    # orientation angles ------------------------------------------------------------------------------------
    angle_units = info.get("angle_units") or {}
    deg_cols = [c for c, a in (info.get("angles_max") or {}).items()
                if a > 2 * np.pi * (1 + LIMIT_TOLERANCE) and angle_units.get(c) is None]
    if deg_cols:
        orig = [cols.get(c, c) for c in deg_cols]
        problems.append(f"orientation column(s) {', '.join(orig)} look like degrees (up to "
                        f"{max(info['angles_max'][c] for c in deg_cols):.4g}, beyond 2 pi): name them "
                        f"{', '.join(o + '_deg' for o in orig)} or add the header line `# units: angle=deg`")

    # positions ---------------------------------------------------------------------------------------------
    reach = chain_reach(chain)
    bound = REACH_FACTOR * (reach + TOOL_MARGIN)
    pos_cols = info.get("position_columns") or [[f"{c}{m + 1}" for c in "xyz"] for m in range(
        rows.y.shape[1] // 3 if rows.kind == "position" else 1)]
    length_units = info.get("length_units") or {}
    pris = [cols.get(j.name, j.name) for j in sk.joints if j.kind == "P" and joint_units.get(j.name) is None]
    fk_spread = None
    if not looks and not past and len(rows):  # the nominal tool's spread at the data's joints (when they are sane)
        idx = np.linspace(0, len(q) - 1, min(len(q), 200)).round().astype(int)
        F = np.array([np.asarray(sk.fk(qi), float)[:3, 3] for qi in q[idx]])
        fk_spread = _median_spread(F)
    for m, names in enumerate(pos_cols):
        c0 = 3 * m
        measured = np.asarray(rows.mask, float)[:, c0:c0 + 3].all(axis=0) if rows.mask is not None else np.ones(3, bool)
        if not measured.any():
            continue
        P = np.asarray(rows.y, float)[:, c0:c0 + 3][:, measured]
        sel = [n for n, ok in zip(names, measured) if ok]
        orig = [cols.get(n, n) for n in sel]
        spread = _median_spread(P)
        declared = sorted({length_units.get(n) for n in sel} - {None})
        if spread > bound:
            if declared:
                problems.append(f"measured points {', '.join(orig)} (declared {'/'.join(declared)}) spread "
                                f"{spread:.4g} m around their median, more than {REACH_FACTOR:.0f}x the reach of the "
                                f"chain ({reach:.3g} m + {TOOL_MARGIN} m for the tool): wrong units?")
                continue
            ref = fk_spread if fk_spread and fk_spread > 1e-3 else max(reach, 0.1) / 2
            unit = min(("mm", "cm", "in"), key=lambda u: abs(np.log(spread * _LENGTH[u] / ref)))
            problems.append(f"columns {', '.join(orig)} look like {_UNIT_WORD[unit]}: the measured points spread "
                            f"{spread:.4g} m around their median, more than {REACH_FACTOR:.0f}x the reach of the chain "
                            f"({reach:.3g} m + {TOOL_MARGIN} m for the tool); name them "
                            f"{', '.join(o + '_' + unit for o in orig)} or add the header line "
                            f"`# units: length={unit}`" + (f" (it applies to every length column without a suffix: "
                                                          f"name the prismatic joint column(s) "
                                                          f"{', '.join(c + '_m' for c in pris)} then)" if pris else ""))
            continue
        d = np.linalg.norm(P - np.median(P, axis=0), axis=1)
        far = np.flatnonzero(d > 2 * (reach + TOOL_MARGIN))
        if far.size:
            warnings.append(f"row(s) {_rows_text(_row_numbers(rows, far))}: measured point ({', '.join(orig)}) up to "
                            f"{d.max():.4g} m from the others, beyond the reach of the chain ({reach:.3g} m): a data "
                            f"error?")
        if fk_spread is not None and fk_spread > 0.05 and spread < fk_spread / 100:
            warnings.append(f"the measured points ({', '.join(orig)}) spread {spread * 1e3:.3g} mm around their median "
                            f"while the nominal tool moves {fk_spread * 1e3:.3g} mm: lengths in metres declared as "
                            f"millimetres?")
    if problems:
        raise DataError("implausible measurement data: " + "; ".join(problems) + f"; {switch}")
    return warnings


def rows_from_arrays(q, T_or_P, kind="pose") -> Rows:
    """Rows from arrays: q (N x n) and poses (N x 4 x 4) or positions (N x K x 3)."""
    q = np.atleast_2d(np.asarray(q, float))
    A = np.asarray(T_or_P, float)
    if kind == "pose":
        y = np.column_stack([A[:, :3, 3], A[:, :3, :3].transpose(0, 2, 1).reshape(len(A), 9)])
        mask = np.ones((len(q), 6))
    else:
        y = A.reshape(len(A), -1)
        mask = np.ones((len(q), y.shape[1]))
    return Rows(q, y, kind, mask, np.arange(len(q)))


def frame_from_rows(rows: Rows, joint_names, marker_cols=None) -> pd.DataFrame:
    """A measurement table (the documented columns) from Rows."""
    import pandas as pd

    df = pd.DataFrame(rows.q, columns=list(joint_names))
    if rows.kind == "pose":
        df["x"], df["y"], df["z"] = rows.y[:, 0], rows.y[:, 1], rows.y[:, 2]
        R = rows.y[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
        a = np.array([tf.rpy_from_matrix(Ri) for Ri in R])
        df["roll"], df["pitch"], df["yaw"] = a[:, 0], a[:, 1], a[:, 2]
    else:
        K = rows.y.shape[1] // 3
        for k in range(K):
            for c, name in enumerate("xyz"):
                df[f"{name}{k + 1}"] = rows.y[:, 3 * k + c]
    return df
