"""Measurement tables: pandas DataFrames with joint columns (named as in the URDF) and measured quantities.

Columns (metres, radians):
  joints          one column per joint of the base-to-tool path, named as the joint
  pose / marker 1 ``x,y,z`` + ``roll,pitch,yaw``  or  ``x1,y1,z1`` + ``phix1,phiy1,phiz1``
                  (orientation: ROS fixed-axis RPY, R = Rz(yaw) Ry(pitch) Rx(roll))
  further markers ``x2,y2,z2``, ``x3,y3,z3``, ... (positions of other points of the same rigid body)

``to_arrays`` validates a table (missing or non-numeric columns, NaN/inf, rotations, joint limits) and returns the
row arrays a problem puts into its NlpSpec. Every error names the column and the row.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd

from kinecal.models import transforms as tf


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
    """Arrays of one data set. q: N x n [rad|m]; y: N x ny measured values (pose: position then the rotation
    matrix, column-major; position: 3 per marker); mask: N x nr (1 = measured)."""

    q: np.ndarray
    y: np.ndarray
    kind: str
    mask: np.ndarray
    index: np.ndarray  # original row labels

    def __len__(self):
        return len(self.q)

    def subset(self, idx) -> "Rows":
        idx = np.asarray(idx)
        return Rows(self.q[idx], self.y[idx], self.kind, self.mask[idx], self.index[idx])


def _marker_columns(df, m):
    if m == 1 and all(c in df.columns for c in ("x", "y", "z")):
        return ["x", "y", "z"], ["roll", "pitch", "yaw"]
    return [f"x{m}", f"y{m}", f"z{m}"], [f"phix{m}", f"phiy{m}", f"phiz{m}"]


def _numeric(df, col):
    s = pd.to_numeric(df[col], errors="coerce")
    bad = s.isna() & df[col].notna()
    if bad.any():
        i = int(np.flatnonzero(bad.to_numpy())[0])
        raise DataError(f"column '{col}' is not numeric (row {i + 1}: {df[col].iloc[i]!r})")
    v = s.to_numpy(float)
    nonfinite = ~np.isfinite(v)
    if nonfinite.any():
        rows = np.flatnonzero(nonfinite)[:5] + 1
        raise DataError(f"column '{col}' has NaN, missing or infinite values (rows {', '.join(map(str, rows))}"
                        f"{' ...' if nonfinite.sum() > 5 else ''}); drop or fix those rows")
    return v


def to_arrays(df: pd.DataFrame, chain, measure: str = "pose", markers=None, warn=print) -> Rows:
    """Validate a measurement table against a chain and return its Rows."""
    markers = tuple(markers or chain.markers)
    kind, comp_mask = parse_measure(measure, markers)
    if not isinstance(df, pd.DataFrame):
        raise DataError(f"measurements must be a pandas DataFrame, got {type(df).__name__}")
    if len(df) == 0:
        raise DataError("the measurement table has no rows")
    joints = chain.joint_names
    missing = [j for j in joints if j not in df.columns]
    if missing:
        raise DataError(f"missing joint column(s) {', '.join(missing)} (the base-to-tool path of "
                        f"{chain.name} needs {', '.join(joints)})")
    q = np.column_stack([_numeric(df, j) for j in joints])
    used = set(joints)
    ys = []
    for m in markers:
        pc, rc = _marker_columns(df, m)
        miss = [c for c in pc + (rc if kind == "pose" else []) if c not in df.columns]
        if miss:
            raise DataError(f"missing measurement column(s) {', '.join(miss)} for marker {m} ({kind} data)")
        P = np.column_stack([_numeric(df, c) for c in pc])
        used |= set(pc)
        if kind == "pose":
            ang = np.column_stack([_numeric(df, c) for c in rc])
            used |= set(rc)
            Rs = np.stack([tf.rpy(*a)[:3, :3] for a in ang])
            ys.append(np.column_stack([P, Rs.transpose(0, 2, 1).reshape(len(df), 9)]))
        else:
            ys.append(P)
    y = np.column_stack(ys)
    # joint limits: a warning, the data may still be right
    lo, hi = chain.skeleton.limits
    out = (q < lo - 1e-9) | (q > hi + 1e-9)
    for k in np.flatnonzero(out.any(axis=0)):
        rows = np.flatnonzero(out[:, k])[:5] + 1
        warn(f"warning: joint '{joints[k]}' outside its limits [{lo[k]:.4g}, {hi[k]:.4g}] in row(s) "
             f"{', '.join(map(str, rows))}")
    # columns not used: joints off the path and further markers are named on one line, anything else warned
    other_joints = [c for c in df.columns if c not in used and (c.endswith("_joint") or c.startswith("joint"))]
    marker_cols = [c for c in df.columns if c not in used and c[:-1] in ("x", "y", "z", "phix", "phiy", "phiz")
                   and c[-1].isdigit()]
    rest = [c for c in df.columns if c not in used and c not in other_joints and c not in marker_cols
            and c not in ("roll", "pitch", "yaw")]
    if other_joints or marker_cols:
        warn("ignored columns (joints off the path, other markers): " + ", ".join(other_joints + marker_cols))
    if rest:
        warn("warning: unrecognised column(s) ignored: " + ", ".join(rest))
    mask = np.tile(comp_mask.astype(float), (len(df), 1))
    return Rows(q, y, kind, mask, df.index.to_numpy())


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
