"""`kinecal report DIR`: one self-contained HTML page from a result directory of `kinecal calibrate --out DIR`.

The page leads with what a user asks first, "how good is my robot now": one sentence and one figure of the accuracy
on rows the model was not fitted to, before (frames only: the nominal kinematics with the base and tool frames
fitted) and after calibration, cross-validated when the result has folds, else on the held-out rows (training rows
only, and said so, when it has neither). Then the per-row held-out errors (residuals_cv.csv, or result.json's
cv_rows), the parameters with the one list of unidentifiable ones, the diagnostics (fit details, warnings other
than that list, the prior-width grid in mm and deg, predicted vs achieved accuracy, distributions, the 3D residual
vectors on equal axes, calibrate's per-row figure), links to the exported files (relative to the page), and the
provenance (version, command, date, data checksums) last. Axes are logarithmic where the errors they show span
more than a factor 30.

Input files: result.json (metrics, parameters with std and truth, identifiability, prior, noise estimate, CV folds,
robust row weights, the number of training observations, provenance; read as fields, never from warning text, and
checked against RESULT_SCHEMA first, so that a hand-edited file is told which key is wrong),
residuals.csv (per measurement row and marker: position error [mm] and rotation angle [deg], frames-only fit and
calibrated model, training and held-out sets) and, when present, residuals.png (the per-row figure of calibrate).
Optional inputs, used when present and reported as missing otherwise (nothing is made up in their place):
  residuals_cv.csv      per row and marker: its fold and held-out errors [mm, deg], frames only and calibrated
                        -> the per-row held-out table and figure (without it: result.json's cv_rows, else the
                        held-out rows of residuals.csv);
  covariance.csv        square table over the free parameters (index and header = parameter names, SI units)
                        -> correlation coefficients rho_ij = C_ij / sqrt(C_ii C_jj), pairs with |rho| > 0.95 flagged;
  residuals.csv columns x_mm, y_mm, z_mm (measured point in the base frame) and dx_mm, dy_mm, dz_mm (calibrated
                        prediction minus measurement) -> 3D plot of the residual vectors over the workspace.

Predicted accuracy (linearised least squares, measurement noise sd sigma per component, r identifiable
parameters, m scalar observations in the training set (result.json "n_observations"), a new pose drawn like the
training poses; the errors are norms over the measured components, n_pos of x, y, z per point, the measured
rotation axes k):
  E|e_pos|^2 = n_pos sigma_pos^2 (1 + r/m)          -> predicted held-out position RMS [mm],
  E theta^2  = sum_measured k sigma_rot,k^2 (1 + r/m) -> predicted held-out rotation RMS [deg];
the training residuals shrink by (1 - r/m) instead. The term r/m is the mean parameter-uncertainty contribution
(trace of the hat matrix over m); with a prior (MAP) the effective count is below r, so this is an upper bound.
Achieved accuracy is what the held-out rows and the cross-validation folds measured.

The page embeds every figure as a base64 PNG and its CSS inline: no external resource, no script (its only links
are to the files of the result directory).
"""
from __future__ import annotations

import base64
import html
import json
import math
import os
import sys

import numpy as np

from kinecal.models.common import atomic_write

REQUIRED_FILES = ("result.json", "parameters.csv", "residuals.csv")
RESIDUAL_COLUMNS = ("set", "row", "marker", "pos_mm_frames_only", "pos_mm_calibrated", "rot_deg_frames_only",
                    "rot_deg_calibrated")
VECTOR_COLUMNS = ("x_mm", "y_mm", "z_mm", "dx_mm", "dy_mm", "dz_mm")
CORRELATION_FLAG = 0.95  # |rho| above this: the pair is hard to separate with these data


class ReportError(ValueError):
    """The directory is not a (complete, readable) result directory of `kinecal calibrate`."""


# ------------------------------------------------------------------------------------------------ loading
NUM, INT, STR, BOOL, ANY = "a number", "a whole number", "a string", "true or false", "anything"


class Opt:
    """A schema node that may also be null."""

    def __init__(self, node):
        self.node = node


class Req:
    """A key of a schema object that must be present."""

    def __init__(self, node):
        self.node = node


_METRIC = {"pos_rms_mm": Req(Opt(NUM)), "rot_rms_deg": Opt(NUM)}
_FILE = Opt({"path": Opt(STR), "sha256": Opt(STR)})
# what the report (and compensate) read from result.json, with its JSON type: a hand-edited file or one of another
# program is told where it differs instead of failing half-way through the page. Keys not listed are not read.
RESULT_SCHEMA = {
    "robot": Opt(STR), "model": Opt(STR), "base_frame": Opt(STR), "tool_frame": Opt(STR), "measure": Req(STR),
    "success": Opt(BOOL), "status": Opt(STR), "iterations": Opt(INT), "total_s": Opt(NUM),
    "n_poses_train": Req(INT), "n_poses_holdout": Opt(INT), "n_params": Opt(INT), "n_params_free": Opt(INT),
    "rank": Opt(INT), "n_observations": Opt(INT), "kinecal_version": Opt(STR),
    "unidentifiable": Opt([STR]), "fixed_by_diagnostic": Opt([STR]), "warnings": Opt([ANY]), "loss": Opt(STR),
    "notices": Opt([{"kind": Opt(STR), "message": Opt(STR)}]), "exports": Opt(ANY),
    "outliers": Opt([{"row": Opt(INT), "weight": Opt(NUM)}]),
    # the prior-width grid is read generically (prior_grid): a {width: score} mapping or a list of records
    "prior": Opt({"mode": Opt(STR), "sd_mm": Opt(NUM), "sd_deg": Opt(NUM), "cv_scores": Opt(ANY), "grid": Opt(ANY),
                  "per_fold": Opt([{"fold": Opt(INT), "sd_mm": Opt(NUM), "sd_deg": Opt(NUM)}])}),
    "noise_estimate": Opt({"pos_mm": Opt(NUM), "rot_deg_per_axis": Opt([NUM])}),
    "metrics": Req({"train": Req(_METRIC), "train_frames_only": Opt(_METRIC), "nominal": Opt(_METRIC),
                    "holdout": Opt(_METRIC),
                    "cv": Opt({"frames_only": Req(_METRIC), "calibrated": Req(_METRIC)})}),
    "parameters": Req([{"name": Req(STR), "estimate": Req(NUM), "unit": Opt(STR), "nominal": Opt(NUM),
                        "std": Opt(NUM), "truth": Opt(NUM)}]),
    "cv_folds": Opt([{"fold": Req(INT), "rows": Opt([ANY]), "success": Opt(BOOL),
                      "prior": Opt({"sd_mm": Opt(NUM), "sd_deg": Opt(NUM)}),
                      "frames_only": Req(_METRIC), "calibrated": Req(_METRIC)}]),
    "identifiability": Opt({"rank": Opt(INT), "n_free": Opt(INT),
                            "unidentifiable": Opt([{"name": Req(STR), "reason": Opt(STR),
                                                    "confounded_with": Opt([STR]), "handled": Opt(STR)}])}),
    "robust": Opt({"loss": Opt(STR), "row_weights": Opt([{"row": Opt(INT), "weight": Opt(NUM)}])}),
    "provenance": Opt({"kinecal_version": Opt(STR), "command": Opt([ANY]), "config": _FILE, "date": Opt(STR),
                       "files": Opt({"data": _FILE, "robot": _FILE}), "options": Opt({"*": ANY})}),
}


def _json_text(v, limit=40) -> str:
    t = json.dumps(v)
    return t if len(t) <= limit else t[:limit] + "..."


def _schema_error(value, node, where="") -> str:
    """The first place where `value` differs from the schema `node`, as "'key.sub[i]' must be ..."; '' if none."""
    if isinstance(node, Req):
        node = node.node
    if isinstance(node, Opt):
        if value is None:
            return ""
        node = node.node
    if isinstance(node, dict):
        if not isinstance(value, dict):
            return f"'{where}' must be an object, got {_json_text(value)}"
        for k, sub in node.items():
            if k == "*":  # every value of a free-form object
                errs = (_schema_error(v, sub, f"{where}.{kk}") for kk, v in value.items())
            elif k in value:
                errs = (_schema_error(value[k], sub, f"{where}.{k}" if where else k),)
            elif isinstance(sub, Req):
                return f"'{where}' has no key '{k}'" if where else f"missing key '{k}'"
            else:
                continue
            err = next((e for e in errs if e), "")
            if err:
                return err
        return ""
    if isinstance(node, list):
        if not isinstance(value, list):
            return f"'{where}' must be a list, got {_json_text(value)}"
        return next((e for e in (_schema_error(v, node[0], f"{where}[{i}]") for i, v in enumerate(value)) if e), "")
    ok = {NUM: isinstance(value, (int, float)) and not isinstance(value, bool),
          INT: isinstance(value, int) and not isinstance(value, bool),
          STR: isinstance(value, str), BOOL: isinstance(value, bool), ANY: True}[node]
    return "" if ok else f"'{where}' must be {node}, got {_json_text(value)}"


def check_result(result, path, schema=None):
    """ReportError naming the first key of `result` (a result.json document) that is missing or of the wrong JSON
    type for `schema` (default RESULT_SCHEMA: what the report reads)."""
    if not isinstance(result, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(result).__name__}; not a result of "
                          f"`kinecal calibrate`")
    err = _schema_error(result, schema or RESULT_SCHEMA)
    if err:
        raise ReportError(f"{path}: {err} (edited by hand, or not written by `kinecal calibrate`)")
    return result


def _first_line(e) -> str:
    text = str(e).strip()
    return text.splitlines()[0].strip() if text else type(e).__name__


def read_result_json(result_dir, schema=None, flag=None):
    """The result.json of a result directory, checked against `schema` (default RESULT_SCHEMA); ReportError
    naming the directory or the file (and `flag`, the option that named the directory) otherwise."""
    where = f"{flag} {result_dir}" if flag else result_dir
    if not os.path.isdir(result_dir):
        raise ReportError(f"not a result directory: {where} does not exist or is not a directory "
                          f"(expected the --out directory of `kinecal calibrate`)")
    path = os.path.join(result_dir, "result.json")
    if not os.path.isfile(path):
        raise ReportError(f"not a result directory: {where} has no result.json (`kinecal calibrate --out DIR` "
                          f"writes {', '.join(REQUIRED_FILES)})")
    try:
        with open(path, encoding="utf-8") as f:
            result = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ReportError(f"{path}: not readable as JSON ({_first_line(e)})") from None
    return check_result(result, path, schema)


def _read_csv(path, **kw):
    """pandas.read_csv with every way of failing on a bad file as one ReportError naming it."""
    import pandas as pd

    try:
        with open(path, "rb") as f:
            if b"\x00" in f.read(4096):
                raise ReportError(f"{path}: not a text CSV file (binary content)")
        return pd.read_csv(path, **kw)
    except (OSError, UnicodeDecodeError, ValueError, pd.errors.ParserError, pd.errors.EmptyDataError) as e:
        if isinstance(e, ReportError):
            raise
        raise ReportError(f"{path}: not readable as CSV ({_first_line(e)})") from None


def load_result_dir(result_dir):
    """(result dict, residuals DataFrame, covariance DataFrame or None) of a result directory; ReportError
    naming the missing or unreadable file, or the key of result.json that is missing or of the wrong type."""
    import pandas as pd

    if not os.path.isdir(result_dir):
        raise ReportError(f"not a result directory: {result_dir} does not exist or is not a directory "
                          f"(expected the --out directory of `kinecal calibrate`)")
    for name in REQUIRED_FILES:
        if not os.path.isfile(os.path.join(result_dir, name)):
            raise ReportError(f"not a result directory: {os.path.join(result_dir, name)} is missing "
                              f"(`kinecal calibrate --out DIR` writes {', '.join(REQUIRED_FILES)})")
    result = read_result_json(result_dir)
    path = os.path.join(result_dir, "residuals.csv")
    res = _read_csv(path)
    missing = [c for c in RESIDUAL_COLUMNS if c not in res.columns]
    if missing:
        raise ReportError(f"{path}: missing column(s) {', '.join(missing)}")
    for c in RESIDUAL_COLUMNS[3:]:
        if not pd.api.types.is_numeric_dtype(res[c]):
            raise ReportError(f"{path}: column {c} is not numeric")
    cov = None
    path = os.path.join(result_dir, "covariance.csv")
    if os.path.isfile(path):
        cov = _read_csv(path, index_col=0)
        if list(cov.index) != list(cov.columns) or not all(pd.api.types.is_numeric_dtype(cov[c]) for c in cov):
            raise ReportError(f"{path}: expected a square numeric table with the same parameter names as "
                              f"index and header")
    return result, res, cov


CV_COLUMNS = ("row", "marker", "fold", "pos_mm_frames_only", "pos_mm_calibrated", "rot_deg_frames_only",
              "rot_deg_calibrated")


def load_cv_rows(result_dir, result):
    """The per-row cross-validation errors: residuals_cv.csv of the result directory, else result.json's
    "cv_rows" records, else None (no cross-validation). ReportError naming the file when it lacks a column."""
    import pandas as pd

    path = os.path.join(result_dir, "residuals_cv.csv")
    if os.path.isfile(path):
        d = _read_csv(path)
        where = path
    elif isinstance(result.get("cv_rows"), list) and result["cv_rows"]:
        d = pd.DataFrame([r for r in result["cv_rows"] if isinstance(r, dict)])
        where = os.path.join(result_dir, "result.json") + " cv_rows"
    else:
        return None
    missing = [c for c in CV_COLUMNS if c not in d.columns]
    if missing:
        raise ReportError(f"{where}: missing column(s) {', '.join(missing)}")
    d = d.copy()
    for c in CV_COLUMNS:
        d[c] = pd.to_numeric(d[c], errors="coerce")
        if c in CV_COLUMNS[:3] and d[c].isna().any():
            raise ReportError(f"{where}: column {c} must hold whole numbers")
    return d


# ------------------------------------------------------------------------------------------------ numbers
def error_statistics(res):
    """Per (set, fit): number of points and RMS / mean / median / 95th percentile / max of the position error
    [mm] and the rotation angle [deg] (None for position data). RMS = sqrt(mean e^2) as in result.json."""
    out = []
    for set_name in ("train", "holdout"):
        d = res[res["set"] == set_name]
        if d.empty:
            continue
        for fit in ("frames_only", "calibrated"):
            row = {"set": set_name, "fit": fit, "n": int(len(d))}
            for q, unit in (("pos", "mm"), ("rot", "deg")):
                v = d[f"{q}_{unit}_{fit}"].to_numpy(float)
                v = v[np.isfinite(v)]
                if len(v) == 0:
                    row[q] = None
                    continue
                row[q] = {"rms": float(np.sqrt(np.mean(v ** 2))), "mean": float(np.mean(v)),
                          "median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(np.max(v))}
            out.append(row)
    return out


def measured_components(result, res):
    """What one training row measures, from the measure option ('pose', 'position' or a component list such as
    'x,y,z,rz'): {'n_pos': position components per point, 'rot_axes': indices (0 x, 1 y, 2 z) of the measured
    rotation axes, 'per_row': scalar observations per row}; None when the option cannot be read."""
    from kinecal.problems.measurements import DataError, parse_measure

    markers = max(1, int(res.loc[res["set"] == "train", "marker"].nunique()))
    try:
        kind, mask = parse_measure(str(result.get("measure", "pose")), tuple(range(markers)))
    except DataError:
        return None
    mask = np.asarray(mask, bool)
    return {"n_pos": int(np.count_nonzero(mask[:3])),
            "rot_axes": tuple(int(k) for k in np.flatnonzero(mask[3:6])) if kind == "pose" else (),
            "per_row": int(np.count_nonzero(mask))}


def predicted_accuracy(result, res):
    """Predicted train / held-out RMS from the noise estimate, the rank and m (see the module docstring); None
    entries where result.json lacks what the prediction needs ('missing' names it). m is result.json's
    "n_observations"; a result without it (older kinecal) gives rows x observations per row of the measure."""
    noise = result.get("noise_estimate") or {}
    ident = result.get("identifiability") or {}
    rank = ident.get("rank", result.get("rank"))
    comps = measured_components(result, res)
    m = result.get("n_observations")
    if m is None and comps and result.get("n_poses_train"):
        m = int(result["n_poses_train"]) * comps["per_row"]
    out = {"pos_floor_mm": None, "pos_train_mm": None, "pos_new_mm": None,
           "rot_floor_deg": None, "rot_train_deg": None, "rot_new_deg": None, "r": rank, "m": m,
           "n_pos": comps and comps["n_pos"], "rot_axes": comps and comps["rot_axes"]}
    out["missing"] = [what for what, v in (("the rank", rank), ("the number of observations", m),
                                           ("the position noise estimate", noise.get("pos_mm")),
                                           ("the measured components", comps)) if v is None]
    if not rank or not m or not comps:
        return out
    shrink, grow = math.sqrt(max(1 - rank / m, 0.0)), math.sqrt(1 + rank / m)
    if noise.get("pos_mm") is not None and comps["n_pos"]:
        floor = math.sqrt(comps["n_pos"]) * float(noise["pos_mm"])
        out.update(pos_floor_mm=floor, pos_train_mm=floor * shrink, pos_new_mm=floor * grow)
    if noise.get("rot_deg_per_axis") and comps["rot_axes"]:
        sig = np.asarray(noise["rot_deg_per_axis"], float)[list(comps["rot_axes"])]
        floor = math.sqrt(float(np.sum(np.square(sig))))
        out.update(rot_floor_deg=floor, rot_train_deg=floor * shrink, rot_new_deg=floor * grow)
    return out


def correlations(cov, flag=CORRELATION_FLAG):
    """(correlation DataFrame, [(name_i, name_j, rho)] with |rho| > flag, sorted by |rho| descending)."""
    C = cov.to_numpy(float)
    d = np.sqrt(np.clip(np.diag(C), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        R = C / np.outer(d, d)
    names = list(cov.index)
    pairs = [(names[i], names[j], float(R[i, j])) for i in range(len(names)) for j in range(i + 1, len(names))
             if np.isfinite(R[i, j]) and abs(R[i, j]) > flag]
    pairs.sort(key=lambda t: -abs(t[2]))
    import pandas as pd

    return pd.DataFrame(R, index=names, columns=names), pairs


def unidentifiable_records(result):
    """[{name, reason, confounded_with, handled}] of result.json's "identifiability" (reason 'unobserved' or
    'confounded', handled 'fixed' or 'prior'). An older result without it: its name lists, reason unknown (None)
    and nothing on what absorbs each."""
    ident = result.get("identifiability")
    if isinstance(ident, dict) and isinstance(ident.get("unidentifiable"), list):
        return [{"name": u["name"], "reason": u.get("reason"), "confounded_with": list(u.get("confounded_with") or []),
                 "handled": u.get("handled")} for u in ident["unidentifiable"]]
    fixed = set(result.get("fixed_by_diagnostic") or [])
    return [{"name": n, "reason": None, "confounded_with": [], "handled": "fixed" if n in fixed else "prior"}
            for n in result.get("unidentifiable") or []]


def partners_of_unidentifiable(records):
    """{parameter: [unidentifiable parameters it absorbs]}: the inverse of each record's confounded_with."""
    out = {}
    for u in records:
        for partner in u["confounded_with"]:
            out.setdefault(partner, []).append(u["name"])
    return out


def display_scale(unit):
    """(factor, display unit): lengths in mm, angles in deg, everything else as stored."""
    return {"m": (1e3, "mm"), "rad": (180 / math.pi, "deg")}.get(unit, (1.0, unit or ""))


# ------------------------------------------------------------------------------------------------ figures
def _png(fig, tight=True):
    from kinecal.studies.style import png_base64

    return png_base64(fig, tight=tight)


def histogram_figure(res, title):
    """Histograms of the position error [mm] (and rotation angle [deg]) per set, frames only vs calibrated, on
    log-spaced bins (calibrated and frames-only errors differ by orders of magnitude on simulated data)."""
    from kinecal.studies.style import plt

    p = plt()
    quantities = [("pos", "mm", "position error")]
    if res["rot_deg_calibrated"].notna().any():
        quantities.append(("rot", "deg", "rotation error"))
    sets = [s for s in ("train", "holdout") if (res["set"] == s).any()]
    fig, axes = p.subplots(len(sets), len(quantities), figsize=(5.2 * len(quantities), 2.9 * len(sets)),
                           squeeze=False)
    for i, set_name in enumerate(sets):
        d = res[res["set"] == set_name]
        for j, (q, unit, label) in enumerate(quantities):
            ax = axes[i][j]
            a = d[f"{q}_{unit}_frames_only"].to_numpy(float)
            b = d[f"{q}_{unit}_calibrated"].to_numpy(float)
            both = np.concatenate([a, b])
            both = both[np.isfinite(both) & (both > 0)]
            if len(both) == 0:
                ax.text(0.5, 0.5, "no finite errors", ha="center", transform=ax.transAxes)
                continue
            lo, hi = both.min(), both.max()
            log = hi > 20 * lo  # log bins only when the errors span orders of magnitude (simulated data)
            bins = np.geomspace(lo * 0.9, hi * 1.1, 30) if log else np.linspace(0, hi * 1.05, 25)
            # stepfilled: one polygon per histogram instead of a patch per bin (half the drawing time)
            ax.hist(a[np.isfinite(a)], bins=bins, alpha=0.6, color="#999999", label="frames only",
                    histtype="stepfilled")
            ax.hist(b[np.isfinite(b)], bins=bins, alpha=0.7, color="#1f77b4", label="calibrated",
                    histtype="stepfilled")
            if log:
                ax.set_xscale("log")
            ax.set_xlabel(f"{label} per {'point' if q == 'pos' else 'pose'} [{unit}]" + (" (log scale)" if log else ""))
            ax.set_ylabel("count")
            ax.set_title(f"{'training' if set_name == 'train' else 'held-out'} rows ({len(d)})")
            ax.legend()
    fig.suptitle(title)
    return _png(fig)


def vector_figure(res, title, png=True):
    """3D quiver of the calibrated residual vectors at the measured points [mm] on equal axes (one mm as long along
    x, y and z); arrows scaled so that the largest is 15% of the workspace extent (the factor is in the title)."""
    from kinecal.studies.style import plt

    p = plt()
    fig = p.figure(figsize=(7.5, 6.0))
    ax = fig.add_subplot(projection="3d")
    P = res[["x_mm", "y_mm", "z_mm"]].to_numpy(float)
    V = res[["dx_mm", "dy_mm", "dz_mm"]].to_numpy(float)
    ok = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(V), axis=1)
    P, V, sets = P[ok], V[ok], res["set"].to_numpy()[ok]
    extent = float(np.max(np.ptp(P, axis=0))) if len(P) > 1 else 1.0
    vmax = float(np.max(np.linalg.norm(V, axis=1))) if len(V) else 1.0
    scale = 0.15 * extent / vmax if vmax > 0 else 1.0
    for s, color in (("train", "#1f77b4"), ("holdout", "#d62728")):
        k = sets == s
        if not k.any():
            continue
        ax.scatter(*P[k].T, s=8, color=color, label=f"{'training' if s == 'train' else 'held-out'} points")
        ax.quiver(*P[k].T, *(V[k] * scale).T, color=color, arrow_length_ratio=0.25, linewidth=0.9)
    if len(P):  # equal axes: one mm is as long along x, y and z, so the workspace is not distorted
        ends = np.vstack([P, P + V * scale])
        centre, half = (ends.max(axis=0) + ends.min(axis=0)) / 2, max(float(np.max(np.ptp(ends, axis=0))) / 2, 1e-9)
        for set_lim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
            set_lim(c - half, c + half)
        ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    ax.legend(loc="upper left")
    ax.set_title(f"{title}\narrows: calibrated minus measured, magnified x{scale:.3g} (longest {vmax:.3g} mm)")
    return _png(fig) if png else fig


def parameter_figure(params):
    """Estimate minus nominal with 2-sigma bars (and truth minus nominal when simulated), lengths [mm] and
    angles [deg] on separate axes."""
    from kinecal.studies.style import plt

    p = plt()
    frames = ("base.", "tool.")
    joint = [q for q in params if not q["name"].startswith(frames)]
    params = joint or params  # the frames are registration, often far larger: in the table, not on this scale
    groups = [(u, [q for q in params if q.get("unit") == u]) for u in ("m", "rad")]
    groups = [(u, g) for u, g in groups if g]
    if not groups:
        return None
    fig, axes = p.subplots(len(groups), 1, figsize=(11, 2.8 * len(groups)), squeeze=False)
    for ax, (unit, g) in zip(axes[:, 0], groups):
        f, du = display_scale(unit)
        x = np.arange(len(g))
        dev = np.array([(q["estimate"] - q["nominal"]) * f for q in g])
        sd = np.array([np.nan if q.get("std") is None else 2 * q["std"] * f for q in g])
        ax.errorbar(x, dev, yerr=np.nan_to_num(sd), fmt="s", ms=3.5, color="#1f77b4", ecolor="#1f77b4",
                    elinewidth=0.8, capsize=2, label="estimate - nominal (bars: 2 std)")
        if all("truth" in q for q in g):
            ax.plot(x, [(q["truth"] - q["nominal"]) * f for q in g], "x", color="#d62728", ms=5,
                    label="truth - nominal")
        ax.set_xticks(x)
        ax.set_xticklabels([q["name"] for q in g], rotation=90, fontsize=6.5)
        ax.set_ylabel(f"deviation [{du}]")
        ax.set_title(f"{'length' if unit == 'm' else 'angle'} parameters of the joints: identified deviation "
                     f"from nominal{' (base and tool frames: see the table)' if joint else ''}")
        ax.legend(fontsize=7)
    return _png(fig)


# ------------------------------------------------------------------------------------------------ HTML
CSS = """
body{font-family:DejaVu Sans,Helvetica,Arial,sans-serif;font-size:13px;color:#222;margin:0;background:#fff}
main{max-width:1150px;margin:0 auto;padding:16px 24px 40px}
h1{font-size:21px;margin:8px 0 4px}h2{font-size:16px;margin:26px 0 8px;border-bottom:2px solid #1f77b4;
padding-bottom:3px}h3{font-size:13.5px;margin:14px 0 6px}
p.meta{color:#555;margin:2px 0 10px}
table{border-collapse:collapse;margin:6px 0 10px;font-size:12px;display:block;max-width:100%;overflow-x:auto}
th,td{border:1px solid #ccc;padding:3px 7px;text-align:right;white-space:nowrap}
th{background:#eef3f8}td.l,th.l{text-align:left}td.w{white-space:normal;min-width:150px;max-width:240px}
tr:nth-child(even) td{background:#fafafa}
tr.fixed td{color:#888}tr.flag td{background:#fff3d6}
.note{background:#fff8e1;border-left:4px solid #e0a800;padding:6px 10px;margin:8px 0}
.ok{background:#e9f6ec;border-left:4px solid #2e9e44;padding:6px 10px;margin:8px 0}
.bad{background:#fdecea;border-left:4px solid #d62728;padding:6px 10px;margin:8px 0}
figure{margin:10px 0}figure img{max-width:100%;height:auto;border:1px solid #ddd}
figcaption{color:#555;font-size:12px;margin-top:3px}
ul.warn li{margin:3px 0}
p.headline{font-size:15px;line-height:1.45;padding:8px 12px}
section#answer figure{margin:4px 0 6px}
code{font-size:12px}
#provenance-table td{white-space:normal;word-break:break-all;max-width:980px}
"""


def _e(v):
    return html.escape(str(v))


def _f(v, digits=4):
    """A number for a table cell: '-' for missing, `digits` significant digits, scientific outside 1e-4..1e5."""
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    v = float(v)
    if v == 0:
        return "0"
    if abs(v) >= 1e5 or abs(v) < 1e-4:
        return f"{v:.{digits - 1}e}"
    return f"{v:.{max(0, digits - 1 - math.floor(math.log10(abs(v))))}f}"


def _table(headers, rows, table_id=None, row_classes=None, left=1, text_last=False):
    """HTML table; the first `left` columns (and the last one if `text_last`) left-aligned, numbers right;
    cells are escaped here."""
    tid = f' id="{table_id}"' if table_id else ""
    n = len(headers)
    is_text = [i < left or (text_last and i == n - 1) for i in range(n)]
    out = [f"<table{tid}><thead><tr>"]
    cls = ['l w' if text_last and i == n - 1 else 'l' for i in range(n)]  # w: a free-text column that wraps
    out += [f'<th class="{cls[i]}">{_e(h)}</th>' if is_text[i] else f"<th>{_e(h)}</th>" for i, h in enumerate(headers)]
    out.append("</tr></thead><tbody>")
    for k, r in enumerate(rows):
        rcls = f' class="{row_classes[k]}"' if row_classes and row_classes[k] else ""
        out.append(f"<tr{rcls}>" + "".join(f'<td class="{cls[i]}">{_e(c)}</td>' if i < n and is_text[i] else
                                          f"<td>{_e(c)}</td>" for i, c in enumerate(r)) + "</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _figure(b64, caption, fig_id):
    return (f'<figure id="{fig_id}"><img alt="{_e(caption)}" src="data:image/png;base64,{b64}">'
            f"<figcaption>{_e(caption)}</figcaption></figure>")


def _metric(m, key):
    return None if not m else m.get(key)


def headline(result):
    """The answer to "how good is the robot now": {'basis', 'label', 'before', 'after', 'held_out'} where before /
    after are the {pos_rms_mm, rot_rms_deg} of the frames-only fit (nominal kinematics, base and tool frames fitted)
    and of the calibrated model, on the most honest rows result.json has: the cross-validation folds (every row
    predicted by a model fitted without it), else the held-out rows, else (held_out False) the training rows."""
    m = result["metrics"]
    if m.get("cv"):
        k = len(result.get("cv_folds") or [])
        return {"basis": "cv", "label": f"{k}-fold cross-validation" if k else "cross-validation",
                "before": m["cv"]["frames_only"], "after": m["cv"]["calibrated"], "held_out": True,
                "rows": f"all {result['n_poses_train']} rows, each predicted by a model fitted without it"}
    if m.get("holdout"):
        return {"basis": "holdout", "label": "held-out rows", "before": m.get("nominal"), "after": m["holdout"],
                "held_out": True, "rows": f"{result.get('n_poses_holdout', '?')} rows not used in the fit"}
    return {"basis": "train", "label": "training rows", "before": m.get("train_frames_only"), "after": m["train"],
            "held_out": False, "rows": f"the {result['n_poses_train']} rows of the fit"}


def _change(before, after):
    """'5 % smaller', '179x smaller', '12 % larger' from two RMS values."""
    if before is None or after is None or not before:
        return None
    if after <= before:
        return f"{before / after:.3g}&times; smaller" if after > 0 and before / after >= 3 else \
            f"{100 * (1 - after / before):.0f} % smaller"
    return f"{100 * (after / before - 1):.0f} % larger"


def headline_html(result, pose):
    """One sentence: held-out accuracy before and after (cross-validated when available)."""
    h = headline(result)
    b, a = h["before"] or {}, h["after"] or {}
    parts = []
    for key, unit, what in (("pos_rms_mm", " mm", "position"), ("rot_rms_deg", "&deg;", "rotation")):
        if key == "rot_rms_deg" and not pose:
            continue
        if a.get(key) is None:
            continue
        ch = _change(b.get(key), a[key])
        parts.append(f"{what} <b>{_f(b.get(key), 3)}{unit} &rarr; {_f(a[key], 3)}{unit}</b> RMS"
                     + (f" ({ch})" if ch else ""))
    worse = (b.get("pos_rms_mm") is not None and a.get("pos_rms_mm") is not None
             and a["pos_rms_mm"] > b["pos_rms_mm"])
    cls = "bad" if worse else ("ok" if h["held_out"] else "note")
    lead = (f"Accuracy on new poses ({_e(h['label'])}, {_e(h['rows'])}): " if h["held_out"] else
            "Training accuracy only (no held-out rows and no cross-validation, which flatters the calibrated "
            "model; run with <code>--cv 5</code>): ")
    tail = ("; before: the nominal kinematics with the base and tool frames fitted, after: the calibrated model."
            + (" The calibrated model predicts <b>worse</b> than the nominal one." if worse else ""))
    return f'<p class="{cls} headline" id="headline">{lead}{", ".join(parts)}{tail}</p>'


def _log_scale(values, span=30.0):
    """Whether positive `values` span more than a factor `span` (then a log axis shows both ends)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x) and x > 0], float)
    return len(v) > 1 and v.max() > span * v.min()


def accuracy_figure(result, res, cv_rows, title, png=True):
    """RMS error before (frames only) and after calibration as bars, on the training rows, the held-out rows and
    the cross-validation folds (those that exist), each row's own error a dot over its bar; position [mm] and,
    for pose data, rotation [deg]; a log axis when the errors span more than a factor 30."""
    from kinecal.studies.style import plt

    p = plt()
    m = result["metrics"]
    tr, ho = res[res["set"] == "train"], res[res["set"] == "holdout"]
    groups = [("training", m.get("train_frames_only"), m.get("train"), tr)]
    if m.get("holdout"):
        groups.append(("held-out", m.get("nominal"), m["holdout"], ho))
    if m.get("cv"):
        k = len(result.get("cv_folds") or [])
        groups.append((f"{k}-fold CV" if k else "CV", m["cv"]["frames_only"], m["cv"]["calibrated"], cv_rows))
    quantities = [("pos", "mm", "pos_rms_mm", "position error [mm]")]
    if res["rot_deg_calibrated"].notna().any():
        quantities.append(("rot", "deg", "rot_rms_deg", "rotation error [deg]"))
    fig, axes = p.subplots(1, len(quantities), figsize=(max(5.3 * len(quantities), 7.5), 3.3), squeeze=False)
    colors = {"frames_only": "#9a9a9a", "calibrated": "#1f77b4"}
    rng = np.random.default_rng(0)  # jitter of the dots only
    for ax, (q, unit, key, label) in zip(axes[0], quantities):
        values = []
        for g, (name, before, after, rows) in enumerate(groups):
            for j, (fit, metric) in enumerate((("frames_only", before), ("calibrated", after))):
                x = g + (j - 0.5) * 0.38
                rms = (metric or {}).get(key)
                if rms is None:
                    continue
                ax.bar(x, rms, width=0.36, color=colors[fit], alpha=0.55 if fit == "frames_only" else 0.8,
                       label=("frames only" if fit == "frames_only" else "calibrated") + " (RMS)" if g == 0 else None)
                ax.annotate(_f(rms, 3), (x, rms), ha="center", va="bottom", fontsize=7.5, xytext=(0, 2),
                            textcoords="offset points", zorder=5,
                            bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.85))
                values.append(rms)
                if rows is not None and len(rows):
                    v = rows[f"{q}_{unit}_{fit}"].to_numpy(float)
                    v = v[np.isfinite(v)]
                    ax.plot(x + rng.uniform(-0.12, 0.12, len(v)), v, "o", ms=2.4, color="k", alpha=0.45,
                            label="one row" if g == 0 and j == 0 else None)
                    values += v.tolist()
        ax.set_xticks(range(len(groups)))
        ax.set_xticklabels([f"{name}\n({len(rows) if rows is not None else 0} rows)" for name, _, _, rows in groups])
        top = max(values) if values else 1.0
        if _log_scale(values):
            ax.set_yscale("log")
            ax.set_ylim(top=top * 3)  # room for the value labels
            ax.set_ylabel(label + " (log scale)")
        else:
            ax.set_ylabel(label)
            ax.set_ylim(0, top * 1.12)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.93), ncol=3, fontsize=7.5, frameon=False)
    return _png(fig, tight=False) if png else fig


def held_out_rows(result, res, cv_rows):
    """(DataFrame of per-row held-out errors, what they are): the cross-validation rows (residuals_cv.csv) when
    there are any, else the held-out rows of residuals.csv, else None."""
    if cv_rows is not None and len(cv_rows):
        return cv_rows, "cv"
    ho = res[res["set"] == "holdout"]
    if len(ho):
        return ho, "holdout"
    return None, None


def row_errors_figure(rows, kind, title, png=True):
    """Per-row held-out error, frames only (grey) and calibrated (coloured by cross-validation fold), a line
    joining the two of each row; position [mm] and rotation [deg]; a log axis when they span more than 30x."""
    from kinecal.studies.style import plt

    p = plt()
    has_rot = rows["rot_deg_calibrated"].notna().any()
    fig, axes = p.subplots(1, 2 if has_rot else 1, figsize=(10.5 if has_rot else 6, 3.2), squeeze=False)
    x = rows["row"].to_numpy(float)
    if rows["marker"].nunique() > 1:  # several markers of one row side by side
        x = x + 0.15 * (rows["marker"].to_numpy(float) - rows["marker"].min())
    for ax, (q, unit, label) in zip(axes[0], [("pos", "mm", "position"), ("rot", "deg", "rotation")][:1 + has_rot]):
        a = rows[f"{q}_{unit}_frames_only"].to_numpy(float)
        b = rows[f"{q}_{unit}_calibrated"].to_numpy(float)
        ax.vlines(x, np.minimum(a, b), np.maximum(a, b), color="#cccccc", lw=0.8)
        ax.plot(x, a, "o", ms=3.5, color="#9a9a9a", label="frames only")
        if kind == "cv":
            ax.scatter(x, b, s=16, marker="s", c=rows["fold"].to_numpy(int) + 1, cmap="tab10", vmin=0.5, vmax=10.5,
                       label="calibrated (colour: fold)")
        else:
            ax.scatter(x, b, s=16, marker="s", color="#1f77b4", label="calibrated")
        log = _log_scale(np.concatenate([a, b]))
        if log:
            ax.set_yscale("log")
        else:
            ax.set_ylim(bottom=0)
        ax.set_xlabel("measurement row")
        ax.set_ylabel(f"held-out {label} error [{unit}]" + (" (log scale)" if log else ""))
        ax.legend(fontsize=7)
    fig.suptitle(title)
    return _png(fig) if png else fig


def row_table(rows, kind, weights, limit=25):
    """(headers, table rows) of the per-row held-out errors, the largest calibrated position errors first
    (at most `limit`); `weights`: {row: robust weight in the final fit} or None."""
    has_rot = rows["rot_deg_calibrated"].notna().any()
    multi = rows["marker"].nunique() > 1
    d = rows.sort_values("pos_mm_calibrated", ascending=False, kind="stable").head(limit)
    headers = (["row"] + (["marker"] if multi else []) + (["fold"] if kind == "cv" else [])
               + ["position frames only [mm]", "position calibrated [mm]", "change [mm]"]
               + (["rotation frames only [deg]", "rotation calibrated [deg]"] if has_rot else [])
               + (["robust weight (final fit)"] if weights else []))
    out = []
    for _, r in d.iterrows():
        out.append([int(r["row"])] + ([int(r["marker"])] if multi else []) + ([int(r["fold"]) + 1] if kind == "cv"
                                                                              else [])
                   + [_f(r["pos_mm_frames_only"]), _f(r["pos_mm_calibrated"]),
                      _f(r["pos_mm_calibrated"] - r["pos_mm_frames_only"])]
                   + ([_f(r["rot_deg_frames_only"]), _f(r["rot_deg_calibrated"])] if has_rot else [])
                   + ([_f(weights.get(int(r["row"])), 3)] if weights else []))
    return headers, out


def prior_grid(prior):
    """(headers, rows) of the prior-width grid that the inner cross-validation scored, from result.json's prior
    record, in the units a user reads (lengths mm, angles deg), with the chosen width marked; None if there is no
    grid. Read generically: a list of records (prior "grid", or "cv_scores" as a list) with any columns, or the
    {width: score} mapping where a width 's' is s mm on lengths and s mrad on angles and '(a, b)' is a mm and
    b mrad. Columns named *_mrad or *_rad are shown in deg, *_m in mm; unknown columns are shown as they are."""
    import re

    scores, grid = prior.get("cv_scores"), prior.get("grid")
    records = []
    if isinstance(grid, list):
        records = [dict(r) for r in grid if isinstance(r, dict)]
    elif isinstance(scores, list):
        records = [dict(r) for r in scores if isinstance(r, dict)]
    elif isinstance(scores, dict):
        for k, v in scores.items():
            nums = [float(t) for t in re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", str(k))]
            rec = ({"sd_mm": nums[0], "sd_mrad": nums[-1]} if len(nums) in (1, 2) else {"width": k})
            rec["score"] = v
            records.append(rec)
    if not records:
        return None
    keys = []
    for r in records:
        keys += [k for k in r if k not in keys and k != "chosen"]
    names = {"sd_mm": "prior sd, lengths [mm]", "sd_mrad": "prior sd, angles [deg]", "sd_deg": "prior sd, angles [deg]",
             "sd_m": "prior sd, lengths [mm]", "sd_rad": "prior sd, angles [deg]",
             "score": "CV score (normalised squared error)"}

    def column(k):
        """(header, factor to the display unit)."""
        for suffix, unit, f in (("_mrad", "deg", 0.18 / math.pi), ("_rad", "deg", 180 / math.pi), ("_mm", "mm", 1.0),
                                ("_deg", "deg", 1.0), ("_m", "mm", 1e3)):
            if k.endswith(suffix):
                return names.get(k, f"{k[:-len(suffix)]} [{unit}]"), f
        return names.get(k, k), None

    cols = [column(k) for k in keys]
    if any(r.get("chosen") for r in records):
        chosen = next(i for i, r in enumerate(records) if r.get("chosen"))
    else:
        sc = [r.get("score") if isinstance(r.get("score"), (int, float)) else math.inf for r in records]
        chosen = int(np.argmin(sc)) if np.isfinite(min(sc)) else None
    rows = []
    for i, r in enumerate(records):
        cells = []
        for k, (_, f) in zip(keys, cols):
            v = r.get(k)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                cells.append("-" if v is None else str(v))
            elif f is None and isinstance(v, int):  # a count
                cells.append(str(v))
            else:
                cells.append(_f(v * f if f is not None else v, 3))
        rows.append(cells + (["chosen" if i == chosen else ""]))
    return [h for h, _ in cols] + [""], rows


EXPORTED = (("result.json", "every number of this page, as fields"), ("parameters.csv", "the parameters"),
            ("covariance.csv", "covariance of the free parameters [SI units]"),
            ("residuals.csv", "per row: errors, measured point, calibrated error vector"),
            ("residuals_cv.csv", "per row: its fold and held-out errors"),
            ("residuals.png", "per-row errors (figure)"), ("residuals.pdf", "per-row errors (figure, PDF)"))


def files_html(result_dir, result, out_html):
    """Links (relative to the page) to the files of the result directory and the exported URDF / DH table."""
    from urllib.parse import quote

    here = os.path.dirname(os.path.abspath(out_html or os.path.join(result_dir, "report.html")))
    items = [(os.path.join(result_dir, n), what) for n, what in EXPORTED]
    ex = result.get("exports") if isinstance(result.get("exports"), dict) else {}
    urdf = ex.get("urdf") if isinstance(ex.get("urdf"), dict) else {}
    for path, what in ((urdf.get("urdf_out"), "calibrated URDF"), (urdf.get("sidecar"), "URDF export record"),
                       (ex.get("dh") if isinstance(ex.get("dh"), str) else None, "calibrated DH table")):
        if isinstance(path, str):
            items.append((path, what))
    ur = ex.get("ur_kinematics") if isinstance(ex.get("ur_kinematics"), dict) else {}
    ros = ex.get("ros_frames") if isinstance(ex.get("ros_frames"), dict) else {}
    ros_files = ros.get("files") if isinstance(ros.get("files"), dict) else {}
    for path, what in ((ur.get("path"), "UR kinematics file (ur_description's kinematics_params_file)"),
                       *((p, f"ROS frames: {k.replace('_', ' ')}") for k, p in ros_files.items())):
        if isinstance(path, str):
            items.append((path, what))
    links = [f'<li><a href="{_e(quote(os.path.relpath(os.path.abspath(p), here)))}">{_e(os.path.basename(p))}</a> '
             f"&mdash; {_e(what)}</li>" for p, what in items if os.path.isfile(p)]
    return ['<h2 id="files">Files</h2>', '<ul id="file-links">' + "".join(links) + "</ul>"]


def render_html(result_dir, result, res, cov, cv_rows=None, out_html=None):
    """The report page as a string. First what a user asks, "how good is my robot now" (held-out accuracy before
    and after, one sentence and one figure), then the per-row held-out errors, the parameters, the diagnostics,
    the files and the provenance. `cv_rows`: residuals_cv.csv as a DataFrame (None: read from result_dir or
    result.json); `out_html`: where the page goes (its links to the files are relative to it)."""
    s = result
    m = s["metrics"]
    if cv_rows is None:
        cv_rows = load_cv_rows(result_dir, s)
    pose = s["measure"] == "pose" or res["rot_deg_calibrated"].notna().any()
    robot = os.path.basename(str(s.get("robot", "?")))
    title = f"kinecal calibration report: {robot}, {s.get('model', '?')} model, {s['measure']} data"
    parts = [f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{_e(title)}</title>"
             f"<style>{CSS}</style></head><body><main>", f"<h1>{_e(title)}</h1>"]
    prior = s.get("prior") or {}
    simulated = all("truth" in q for q in s["parameters"]) and bool(s["parameters"])
    parts.append(f'<p class="meta">{_e(s.get("base_frame", "?"))} &rarr; {_e(s.get("tool_frame", "?"))}; '
                 f"{s['n_poses_train']} training rows, {s.get('n_poses_holdout', 0)} held-out; "
                 f"{'simulated data (truth known)' if simulated else 'measured data'}; "
                 f'<a href="#provenance">version, command, date, data checksums</a> at the bottom.</p>')
    if s.get("success") is False:
        parts.append('<p class="bad">The solve did not succeed: the numbers below are not a calibration.</p>')

    # ---- 1. the answer: held-out accuracy before and after, one sentence and one figure
    parts.append('<section id="answer">')
    parts.append(headline_html(s, pose))
    parts.append(_figure(accuracy_figure(s, res, cv_rows, f"{robot}: RMS error before (frames only) and after "
                                                          f"calibration"),
                         "Bars: RMS error of the frames-only fit (nominal kinematics, base and tool frames fitted) "
                         "and of the calibrated model; dots: single rows. Held-out and cross-validation errors are "
                         "of rows the model was not fitted to.", "fig-answer"))
    rows = []
    for label, key, where in (("nominal kinematics, frames fitted", "nominal", "held-out"),
                              ("frames only", "train_frames_only", "training"),
                              ("calibrated", "train", "training"),
                              ("calibrated", "holdout", "held-out")):
        d = m.get(key)
        if d:
            rows.append([label, where] + [_f(d.get("pos_rms_mm"))] + ([_f(d.get("rot_rms_deg"))] if pose else []))
    if m.get("cv"):
        k = len(s.get("cv_folds") or [])
        for label, key in (("frames only", "frames_only"), ("calibrated", "calibrated")):
            d = m["cv"][key]
            rows.append([label, f"{k}-fold cross-validation"] + [_f(d.get("pos_rms_mm"))]
                        + ([_f(d.get("rot_rms_deg"))] if pose else []))
    parts.append(_table(["fit", "evaluated on", "position RMS [mm]"] + (["rotation RMS [deg]"] if pose else []),
                        rows, "error-table", left=2))
    parts.append("</section>")

    # ---- 2. per-row held-out errors
    parts.append('<h2 id="rows">Per-row held-out errors</h2>')
    hrows, kind = held_out_rows(s, res, cv_rows)
    robust = s.get("robust") if isinstance(s.get("robust"), dict) else {}
    weights = {w.get("row"): w.get("weight") for w in robust.get("row_weights") or [] if w.get("weight") is not None}
    if hrows is None:
        parts.append('<p class="note" id="no-held-out">No held-out rows and no cross-validation: there is no '
                     "per-row error on rows the model was not fitted to. Run with <code>--cv 5</code>.</p>")
    else:
        what = ("residuals_cv.csv: each row predicted by the fold's model, fitted without it" if kind == "cv"
                else "the held-out rows of residuals.csv")
        parts.append(_figure(row_errors_figure(hrows, kind, f"{robot}: held-out error per row"),
                             f"Per-row held-out errors, frames only vs calibrated ({what})", "fig-held-out-rows"))
        headers, trows = row_table(hrows, kind, weights)
        parts.append(f"<p>The {len(trows)} largest calibrated position errors"
                     + (f" of {len(hrows)}" if len(hrows) > len(trows) else "") + ", largest first"
                     + ("; the robust weight is the row's weight in the final fit on all rows" if weights else "")
                     + ".</p>")
        parts.append(_table(headers, trows, "row-table", left=1 + (kind == "cv")))
    folds = s.get("cv_folds") or []
    if folds:
        # the prior of each fold: prior.per_fold (an older result: the fold's own record)
        fold_prior = {p.get("fold"): p for p in prior.get("per_fold") or []}
        frows = []
        for f in folds:
            fp = fold_prior.get(f["fold"], f.get("prior") or {})
            frows.append([f["fold"] + 1, len(f.get("rows", [])), _f(fp.get("sd_mm"), 3), _f(fp.get("sd_deg"), 3),
                          _f(f["frames_only"]["pos_rms_mm"]), _f(f["calibrated"]["pos_rms_mm"])]
                         + ([_f(f["frames_only"].get("rot_rms_deg")), _f(f["calibrated"].get("rot_rms_deg"))]
                            if pose else [])
                         + ["yes" if f.get("success") else "NO"])
        parts.append("<h3>Cross-validation folds (validation rows of each fold)</h3>")
        parts.append(_table(["fold", "rows", "prior sd [mm]", "prior sd [deg]", "pos RMS frames only [mm]",
                             "pos RMS calibrated [mm]"]
                            + (["rot RMS frames only [deg]", "rot RMS calibrated [deg]"] if pose else [])
                            + ["converged"], frows, "cv-folds"))

    # ---- 3. parameters (with the one list of the unidentifiable ones)
    parts.append('<h2 id="parameters">Parameters</h2>')
    ident = s.get("identifiability") if isinstance(s.get("identifiability"), dict) else {}
    records = unidentifiable_records(s)
    unid = [u["name"] for u in records]
    fixed = [u["name"] for u in records if u["handled"] == "fixed"]
    parts.append(_table(["parameters", "free", "rank", "unidentifiable", "fixed by the diagnostic", "prior"],
                        [[s.get("n_params", len(s["parameters"])), ident.get("n_free", s.get("n_params_free", "-")),
                          ident.get("rank", s.get("rank", "-")), len(unid), len(fixed), prior.get("mode", "-")]],
                        "ident-table", left=0))

    def why(u):
        if u["reason"] == "unobserved":
            return " (not seen by the data)"
        if u["reason"] == "its_parameter":  # a drift coefficient (problems.identifiability)
            return f" (its parameter {', '.join(u['confounded_with'])} is not identifiable)"
        return f" (with {', '.join(u['confounded_with'])})" if u["confounded_with"] else ""

    if unid:
        handled = ("fixed at their start values" if len(fixed) == len(unid) else
                   "set by the prior alone" if not fixed else f"{len(fixed)} fixed, the others set by the prior")
        parts.append(f"<p id=\"unidentifiable\">Not identifiable from these data ({len(unid)}, {_e(handled)}; each "
                     "with the parameters that absorb it): " + ", ".join(
                         f"<code>{_e(u['name'])}</code>{_e(why(u))}" for u in records) + ".</p>")
    else:
        parts.append('<p class="ok">Every free parameter is identifiable from these data.</p>')
    corr_pairs, flagged = [], set()
    if cov is not None:
        _, corr_pairs = correlations(cov)
        flagged = {n for a, b, _ in corr_pairs for n in (a, b)}
    has_truth = simulated
    prow, pcls = [], []
    fixed_set, unid_set = set(fixed), set(unid)
    unobserved = {u["name"] for u in records if u["reason"] == "unobserved"}
    partners = partners_of_unidentifiable(records)
    for q in s["parameters"]:
        f, du = display_scale(q.get("unit", ""))
        std = q.get("std")
        status = []
        if q["name"] in fixed_set:
            status.append("fixed (not seen by the data)" if q["name"] in unobserved else "fixed (unidentifiable)")
        elif q["name"] in unid_set:
            status.append("prior only")
        if q["name"] in partners:
            absorbed = partners[q["name"]]
            more = f" +{len(absorbed) - 2}" if len(absorbed) > 2 else ""
            status.append("absorbs " + ", ".join(absorbed[:2]) + more)
        if q["name"] in flagged:
            status.append("correlated")
        r = [q["name"], du, _f(q.get("nominal", 0) * f), _f(q["estimate"] * f),
             _f((q["estimate"] - q.get("nominal", 0)) * f), _f(None if std is None else std * f)]
        if has_truth:
            err = q["estimate"] - q["truth"]
            r += [_f(q["truth"] * f), _f(err * f), "-" if not std else f"{abs(err) / std:.2f}"]
        prow.append(r + ["; ".join(status)])
        pcls.append("fixed" if q["name"] in fixed_set else ("flag" if q["name"] in flagged else ""))
    headers = ["name", "unit", "nominal", "estimate", "estimate - nominal", "std"]
    if has_truth:
        headers += ["truth", "estimate - truth", "|error| / std"]
    pf = parameter_figure(s["parameters"])
    if pf:
        parts.append(_figure(pf, "Identified deviation from nominal per parameter with 2-std bars"
                             + (" and the simulated truth" if has_truth else ""), "fig-params"))
    parts.append(_table(headers + ["status"], prow, "param-table", pcls, left=2, text_last=True))
    drift = s.get("drift") if isinstance(s.get("drift"), list) else []
    if drift:  # --drift: what the coefficients mean needs the reference values
        parts.append('<h3 id="drift">Parameters that vary (--drift)</h3>')
        parts.append("<p>Each parameter matching a term's glob is p(c) = p0 + &sum;<sub>d</sub> a<sub>d</sub> "
                     "(c &minus; c_ref)<sup>d</sup>: p0 (the parameter's row above) is its value at c = c_ref, "
                     "a<sub>d</sub> the rows <code>&lt;parameter&gt;@&lt;covariate&gt;^d</code>.</p>")
        parts.append(_table(["covariate", "glob", "degree", "c_ref", "covariate unit"],
                            [[d.get("column", "?"), d.get("glob", "?"), d.get("degree", "?"),
                              _f(d.get("ref"), 6), d.get("covariate_unit", "")] for d in drift], "drift-table",
                            left=2))
    parts.append("<p>Lengths in mm, angles in deg (stored in m and rad). std: the standard error of the estimate "
                 "from the fit's covariance ('-' where the parameter was fixed; equal to the prior sd where the data "
                 "do not determine it). 'absorbs X': X is not identifiable and moves together with this parameter "
                 "(result.json's identifiability record), so this estimate carries X's error too"
                 + ("; that is why estimate - truth can be many std for such parameters while the predicted poses "
                    "are right (see the held-out errors)" if has_truth else "") + ".</p>")
    if cov is None:
        parts.append('<p class="note" id="corr-note">Correlations not available: this result directory has no '
                     "<code>covariance.csv</code> (result.json holds only the standard errors), so no correlation "
                     "between parameters is computed or flagged here.</p>")
    elif corr_pairs:
        parts.append(f"<h3>Strongly correlated pairs (|&rho;| &gt; {CORRELATION_FLAG})</h3>")
        parts.append(_table(["parameter", "parameter", "correlation"],
                            [[a, b, f"{r:+.4f}"] for a, b, r in corr_pairs[:40]], "corr-table", left=2))
        if len(corr_pairs) > 40:
            parts.append(f"<p>... and {len(corr_pairs) - 40} more pairs.</p>")
    else:
        parts.append(f'<p class="ok" id="corr-note">No pair of free parameters correlated beyond '
                     f"|&rho;| = {CORRELATION_FLAG}.</p>")

    # ---- 4. diagnostics: how the fit was made, predicted vs achieved, distributions, residual figures
    parts.append('<h2 id="diagnostics">Diagnostics</h2>')
    prior_txt = prior.get("mode", "?")
    if prior.get("sd_mm") is not None:
        prior_txt += f" (sd {_f(prior['sd_mm'], 3)} mm on lengths, {_f(prior.get('sd_deg'), 3)} deg on angles)"
    noise = s.get("noise_estimate") or {}
    noise_txt = "-" if noise.get("pos_mm") is None else f"{_f(noise['pos_mm'], 3)} mm per position component"
    if noise.get("rot_deg_per_axis"):
        noise_txt += ", " + " / ".join(_f(v, 3) for v in noise["rot_deg_per_axis"]) + " deg about x / y / z"
    jn = s.get("joint_noise") if isinstance(s.get("joint_noise"), dict) else None
    if jn and isinstance(jn.get("deg"), dict) and jn["deg"]:  # errors in variables: the joints' noise too
        sds = {k: v for k, v in jn["deg"].items() if isinstance(v, (int, float))}
        same = len(set(sds.values())) == 1
        noise_txt += ("; joint readings (errors in variables, " + ("estimated" if jn.get("mode") == "auto" else "given")
                      + "): " + (f"{_f(next(iter(sds.values())), 3)} deg on every joint" if same else
                                 ", ".join(f"{k} {_f(v, 3)} deg" for k, v in sds.items())))
        for n in jn.get("notices") or ():
            noise_txt += f" ({n})"
    parts.append(
        f'<p class="meta" id="fit-details">result directory <code>{_e(os.path.abspath(result_dir))}</code>; prior: '
        f"{_e(prior_txt)}; noise estimate: {_e(noise_txt)}; solver status {_e(s.get('status', '?'))} after "
        f"{_e(s.get('iterations', '?'))} iterations, total {_f(s.get('total_s'), 3)} s.</p>")
    loss = robust.get("loss", s.get("loss"))
    if loss not in (None, "l2"):
        outliers = s.get("outliers") or []
        wl = [w.get("weight") for w in robust.get("row_weights") or [] if w.get("weight") is not None]
        spread = (f" (row weights of all {len(wl)} training rows: lowest {_f(min(wl), 3)}, "
                  f"{sum(w < 1 for w in wl)} below 1)" if wl else "")
        parts.append(f"<p>Robust loss <code>{_e(loss)}</code>: {len(outliers)} training row(s) down-weighted "
                     f"below 0.5{spread}.</p>")
        if outliers:
            parts.append(_table(["row", "weight"], [[o.get("row"), _f(o.get("weight"), 3)] for o in outliers],
                                "outlier-table", left=0))
    # warnings other than the unidentifiable parameters (listed once, above); an older result has no kinds
    notices = s.get("notices")
    if isinstance(notices, list):
        warnings = [n.get("message") for n in notices if isinstance(n, dict)
                    and n.get("kind") not in ("fixed_unidentifiable", "prior_only")]
    else:
        warnings = list(s.get("warnings") or [])
    if warnings:
        parts.append("<h3>Warnings</h3><ul class=\"warn\">" + "".join(f"<li>{_e(w)}</li>" for w in warnings)
                     + "</ul>")
    grid = prior_grid(prior)
    if grid:
        parts.append("<h3>Prior width chosen by inner cross-validation</h3>")
        parts.append(_table(grid[0], grid[1], "prior-scores", left=0))

    pred = predicted_accuracy(s, res)
    parts.append('<h3 id="accuracy">Predicted vs achieved accuracy</h3>')
    if pred["m"] is None or pred["pos_floor_mm"] is None:
        parts.append('<p class="note" id="no-prediction">No prediction: result.json lacks '
                     + _e(", ".join(pred["missing"]) or "a measured position component") + ".</p>")
    else:
        arows = [["position RMS [mm]", _f(pred["pos_floor_mm"]), _f(pred["pos_train_mm"]),
                  _f(_metric(m, "train") and m["train"]["pos_rms_mm"]), _f(pred["pos_new_mm"]),
                  _f(_metric(m.get("holdout"), "pos_rms_mm")), _f(_metric((m.get("cv") or {}).get("calibrated"),
                                                                          "pos_rms_mm"))]]
        if pose and pred["rot_floor_deg"] is not None:
            arows.append(["rotation RMS [deg]", _f(pred["rot_floor_deg"]), _f(pred["rot_train_deg"]),
                          _f(m["train"].get("rot_rms_deg")), _f(pred["rot_new_deg"]),
                          _f(_metric(m.get("holdout"), "rot_rms_deg")),
                          _f(_metric((m.get("cv") or {}).get("calibrated"), "rot_rms_deg"))])
        parts.append(_table(["quantity", "noise floor", "predicted training", "achieved training",
                             "predicted new poses", "achieved held-out", "achieved cross-validation"], arows,
                            "accuracy-table"))
        basis = ("the simulation's given noise" if simulated else
                 "the noise estimated from the frames-only residuals (model errors included)")
        axes = "".join("xyz"[k] for k in pred["rot_axes"] or ())
        parts.append(f"<p id=\"accuracy-basis\">Predicted from {_e(basis)}, rank r = {pred['r']} and m = {pred['m']} "
                     f"scalar training observations: noise floor sqrt({pred['n_pos']})&middot;&sigma;<sub>pos</sub> "
                     f"({pred['n_pos']} measured position components"
                     + (f"; rotation: sqrt(&Sigma;&sigma;<sub>k</sub><sup>2</sup>) over the measured axes {_e(axes)}"
                        if pose and pred["rot_floor_deg"] is not None else "") + "), "
                     "training &times; sqrt(1 &minus; r/m), new "
                     "poses &times; sqrt(1 + r/m) (linearised least squares; an upper bound on the "
                     "parameter-uncertainty term when a prior is used).</p>")
        achieved = _metric(m.get("holdout"), "pos_rms_mm") or _metric((m.get("cv") or {}).get("calibrated"),
                                                                      "pos_rms_mm")
        if achieved is not None:
            ratio = achieved / pred["pos_new_mm"]
            if ratio > 1.5:
                cls, verdict = "note", ("unexplained error remains: model error, outliers or a noise level set "
                                        "too low")
            elif simulated:
                cls, verdict = "ok", "consistent with the simulated noise: the model explains the data down to it"
            elif ratio >= 0.75:
                cls, verdict = "ok", ("consistent with the noise estimate (which, taken from the frames-only "
                                      "residuals, includes model error: compare the frames-only CV error too)")
            else:
                cls, verdict = "ok", ("below the prediction: the noise estimate comes from the frames-only "
                                      "residuals and so includes the model errors that the calibration removed")
            parts.append(f'<p class="{cls}" id="accuracy-verdict">achieved / predicted position RMS on new poses: '
                         f"{ratio:.2f} ({'held-out rows' if m.get('holdout') else 'cross-validation'}) &mdash; "
                         f"{_e(verdict)}.</p>")

    stats = error_statistics(res)
    srows = []
    for r in stats:
        for q, unit in (("pos", "mm"), ("rot", "deg")):
            d = r[q]
            if d is None:
                continue
            srows.append([f"{'position' if q == 'pos' else 'rotation'} [{unit}]",
                          {"train": "training", "holdout": "held-out"}[r["set"]],
                          r["fit"].replace("_", " "), r["n"], _f(d["rms"]), _f(d["mean"]), _f(d["median"]),
                          _f(d["p95"]), _f(d["max"])])
    parts.append("<h3>Distribution per point, from residuals.csv</h3>")
    parts.append(_table(["error", "rows", "fit", "points", "RMS", "mean", "median", "95th pct", "max"], srows,
                        "error-stats", left=3))
    parts.append(_figure(histogram_figure(res, f"{robot}: error per measurement, frames only vs calibrated"),
                         "Histograms of the per-point errors, frames-only fit vs calibrated model, "
                         + ("training and held-out rows" if (res["set"] == "holdout").any() else "training rows"),
                         "fig-hist"))
    if all(c in res.columns for c in VECTOR_COLUMNS) and res[list(VECTOR_COLUMNS)].notna().all(axis=1).any():
        parts.append(_figure(vector_figure(res, f"{robot}: residual vectors over the workspace"),
                             "Calibrated residual vectors at the measured points (base frame, equal axes)", "fig-3d"))
    else:
        parts.append('<p class="note" id="no-3d">No 3D plot of the residual vectors: residuals.csv holds the '
                     "error magnitudes only, not the measured positions or the error components (columns "
                     f"{', '.join(VECTOR_COLUMNS)}), and nothing is plotted in their place.</p>")
    png = os.path.join(result_dir, "residuals.png")
    if os.path.isfile(png):
        with open(png, "rb") as f:
            parts.append(_figure(base64.b64encode(f.read()).decode("ascii"),
                                 "Per-row errors as written by kinecal calibrate (residuals.png)", "fig-rows"))
    parts += files_html(result_dir, s, out_html)
    parts += provenance_html(s)
    parts.append("</main></body></html>\n")
    return "".join(parts)


def provenance_html(result):
    """The provenance section: kinecal version, command line or config file, date, data and robot files with
    their sha256 (result.json "provenance"); a note when the result has none (written by an older kinecal)."""
    import shlex

    parts = ['<h2 id="provenance">Provenance</h2>']
    prov = result.get("provenance")
    if not isinstance(prov, dict):
        return parts + ['<p class="note" id="no-provenance">No provenance: this result.json was written by a kinecal '
                        "older than 0.2.0 (no version, command, date or file checksums recorded).</p>"]

    def file_cell(rec, builtin=None):
        if isinstance(rec, dict) and rec.get("path"):
            return f"{rec['path']} (sha256 {rec.get('sha256') or '-'})"
        return builtin or "-"

    command = prov.get("command")
    config = prov.get("config")
    options = prov.get("options") or {}
    rows = [["kinecal version", prov.get("kinecal_version") or result.get("kinecal_version") or "-"],
            ["command", shlex.join(str(a) for a in command) if command else "-"],
            ["config file", file_cell(config)],
            ["date (UTC)", prov.get("date") or "-"],
            ["data", file_cell((prov.get("files") or {}).get("data"),
                               "simulated (no data file)" if not options.get("data") else None)],
            ["robot", file_cell((prov.get("files") or {}).get("robot"),
                                f"'{options['robot']}' (a named robot, no file)" if options.get("robot") else None)]]
    return parts + [_table(["", "value"], rows, "provenance-table", left=2)]


def write_report(result_dir, out_html=None):
    """Write the report of `result_dir` to out_html (default result_dir/report.html) atomically; returns its path."""
    result, res, cov = load_result_dir(result_dir)
    out_html = out_html or os.path.join(result_dir, "report.html")
    if os.path.isdir(out_html):
        raise ReportError(f"--out {out_html}: is a directory, expected the HTML file to write")
    page = render_html(result_dir, result, res, cov, load_cv_rows(result_dir, result), out_html)
    folder = os.path.dirname(os.path.abspath(out_html))
    if not os.path.isdir(folder):
        raise ReportError(f"--out {out_html}: the folder {folder} "
                          + ("is a file, not a folder" if os.path.exists(folder) else "does not exist"))
    atomic_write(out_html, lambda f: f.write(page))  # mode 0644: a report is for reading
    return out_html


# ------------------------------------------------------------------------------------------------ CLI
def add_arguments(parser):
    parser.add_argument("dir", help="result directory written by `kinecal calibrate --out DIR`")
    parser.add_argument("--out", default=None, help="HTML file to write [DIR/report.html]")


def run(args) -> int:
    try:
        path = write_report(args.dir, args.out)
    except ReportError as e:
        from .cli import error

        error(e)
        return 2
    print(f"report in {path}")
    return 0


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="kinecal report", description="HTML report of a calibration result")
    add_arguments(ap)
    sys.exit(run(ap.parse_args()))
