"""A closed-chain calibration as a Python value: ``calibrate_closed(...) -> ClosedCalibration``.

The closed-chain sibling of ``Calibration`` (issue 14, item 6): it states the ``closed_loop`` problem
(kinecal.problems.closed_loop: measured joints q_k and measured components y_k per row, passive joints a_k closed
by the loops, the closure enforced by Lagrange constraints, a penalty or elimination), solves it and holds what a
script, a notebook, the CLI and the report need:

    cal = calibrate_closed(mechanism="five_bar.toml", data="rows.csv", enforce="lagrange")
    cal.parameters        # name, unit, nominal, estimate, std, free, identifiable, confounded_with
    cal.rows              # per measurement row: residual per component [m], closure violation, branch
    cal.metrics           # rms residual [m], closure violation, rank, ...
    cal.save("out")       # summary.json, parameters.csv (as `kinecal calibrate --mechanism` always wrote them)
                          # and result.json (written last, only after a successful solve)
    cal.report("out/report.html"); cal.plot()

Standard errors. With r_k(theta) = (y(theta, q_k, a_k(theta)) - y_k) / sd the residuals of row k in sd units and
a_k(theta) the passive joints that close the loops (c(theta, q_k, a_k) = 0 on the kept closure components), the
implicit function theorem gives da_k/dtheta = -c_a^-1 c_theta, so the identification Jacobian of the free
parameters is

    J_k = r_theta - r_a c_a^-1 c_theta              (n_y x n_free per row, stacked over the N rows: m x n_free)

evaluated at the solution (the same for every enforcement: it is the Jacobian of the eliminated problem).
With sigma^2 = |r|^2 / (m - n_free) the covariance is sigma^2 (J' J)^-1 [parameter units^2]; when J has not full
column rank (``identifiability['rank'] < n_free``) the standard errors are not defined and are reported as NaN,
and the parameters outside the base set are listed as unidentifiable with what they are confounded with
(a closed-chain calibration neither fixes them nor puts a prior on them: ``handled`` is null, their value is
whatever the solver ended at).

Nothing is printed unless a ``log`` callable is given. A solve that does not converge raises ``ClosedSolveFailed``
(the CLI's exit status 3) carrying the failed calibration; ``save`` of a failed calibration writes the files that
describe the attempt and no result.json, so the presence of result.json means success.
"""
from __future__ import annotations

import hashlib
import html
import json
import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from types import MappingProxyType

import casadi as ca
import numpy as np
import pandas as pd

from kinecal.models.closed import Mechanism, MechanismError
from kinecal.models.common import atomic_write
from kinecal.problems.closed_loop import (ClosedLoopAnswer, ClosedLoopOptions, ClosedLoopProblem, Eliminate,
                                          Lagrange, Penalty, closed_loop, parse_enforce)
from kinecal.problems.identifiability import identifiability
from kinecal.problems.measurements import DataError
from kinecal.solvers import solve
from kinecal.solvers.diagnostics import confounded_with
from kinecal.solvers.solution import Solution

from .calibration import SolveFailed, provenance_record, sha256_file

D2R = np.pi / 180
# the files `kinecal calibrate --mechanism` writes (result.json is added after a successful solve)
SUMMARY_FILE, PARAMETERS_FILE, RESULT_FILE = "summary.json", "parameters.csv", "result.json"


class ClosedSolveFailed(SolveFailed):
    """The closed-loop solve did not converge (a SolveFailed: the CLI's exit status 3); ``calibration`` is the
    failed ClosedCalibration (its ``save`` writes summary.json and parameters.csv, no result.json), ``summary`` its
    summary.json dict."""

    def __init__(self, msg, calibration=None):
        super().__init__(msg, summary=None if calibration is None else calibration.summary(),
                         calibration=calibration)


@dataclass(frozen=True)
class ClosedCalibrateOptions:
    """The options a closed-chain calibration ran with (the CLI's ``--mechanism --data --enforce --free --fix``).
    mechanism / data: the file paths, None when given as a Mechanism / a table; enforce: the enforcement's label
    ('lagrange', 'penalty:1e+06', 'eliminate'; ``parse_enforce`` reads it back); method: the solver method given,
    as text (None: the problem's default, Ipopt)."""

    mechanism: str | None
    data: str | None
    enforce: str = "lagrange"
    free: object = None
    fix: object = None
    method: str | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("free", "fix"):
            if isinstance(d[k], (list, tuple)):
                d[k] = list(d[k])
        return d


# -- inputs ---------------------------------------------------------------------------------------------------------
def _sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _load_mechanism(mechanism):
    """(Mechanism, path or None, {'path', 'sha256'}): a TOML path is read; an in-memory Mechanism is hashed by its
    TOML text (path null)."""
    if isinstance(mechanism, Mechanism):
        return mechanism, None, {"path": None, "sha256": _sha256_text(mechanism.to_toml())}
    if isinstance(mechanism, (str, os.PathLike)):
        path = os.fspath(mechanism)
        mech = Mechanism.from_toml(path)
        return mech, path, {"path": path, "sha256": sha256_file(path)}
    raise MechanismError(f"calibrate_closed: mechanism must be a TOML path or a kinecal.models.closed.Mechanism, "
                         f"got {type(mechanism).__name__}")


def _read_rows(path):
    """The rows of a CSV or Parquet file; DataError naming the file when it cannot be read as a table."""
    if not os.path.isfile(path):
        raise DataError(f"data file not found: {path}")
    try:
        if path.endswith(".parquet"):
            from kinecal.problems.measurements import require_parquet

            require_parquet(path)
            return pd.read_parquet(path)
        with open(path, "rb") as f:
            if b"\x00" in f.read(4096):
                raise DataError(f"{path}: not a text CSV file (binary content); use .parquet for Parquet files")
        return pd.read_csv(path)
    except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError, OSError, ValueError) as e:
        if isinstance(e, DataError):
            raise
        raise DataError(f"{path}: not a readable table ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
                        ) from None


def _load_data(mech: Mechanism, data):
    """(table for closed_loop, path or None, {'path', 'sha256'} or None). A CSV path or a DataFrame: one column per
    measured joint [rad] (or NAME_deg [deg], converted) and per measured component; a dict {'q', 'y'} passes as is.
    The caller's DataFrame is not modified."""
    path = None
    if isinstance(data, (str, os.PathLike)):
        path = os.fspath(data)
        df, info = _read_rows(path), {"path": path, "sha256": sha256_file(path)}
    elif isinstance(data, pd.DataFrame):
        df = data.copy()
        info = {"path": None, "sha256": _sha256_text(data.to_csv(index=False))}
    elif isinstance(data, dict) and {"q", "y"} <= set(data):
        return data, None, None
    else:
        raise DataError(f"calibrate_closed: data must be a CSV path, a DataFrame or {{'q': ..., 'y': ...}}, got "
                        f"{type(data).__name__}")
    for j in mech.measured_names:
        if j not in df.columns and f"{j}_deg" in df.columns:
            df[j] = df[f"{j}_deg"] * D2R
    return df, path, info


def _enforcement(enforce):
    if isinstance(enforce, str):
        return parse_enforce(enforce)
    if isinstance(enforce, (Lagrange, Penalty, Eliminate)):
        return enforce
    raise DataError(f"calibrate_closed: enforce={enforce!r} is not 'lagrange', 'penalty:W', 'eliminate' or one of "
                    f"Lagrange(), Penalty(weight), Eliminate()")


# -- the identification Jacobian of the eliminated problem (module docstring) ------------------------------------
def identification_jacobian(problem: ClosedLoopProblem, theta, A) -> np.ndarray | None:
    """J (N n_y x n_free) of the residuals in sd units with respect to the free parameters, the passive joints
    eliminated through the kept closure equations (J_k = r_theta - r_a c_a^-1 c_theta); rows ordered row k then
    component. None when the kept closure system is not square or singular at some row (a_k(theta) not defined)."""
    mech = problem.mechanism
    keep = list(problem.keep)
    N, na, nq, n_th = len(problem.Qm), len(problem.passive_names), problem.Qm.shape[1], problem.n_theta
    if len(keep) != na:
        return None
    clo, meas, _ = mech.functions()
    th, a, q = ca.SX.sym("theta", n_th), ca.SX.sym("a", na), ca.SX.sym("q", nq)
    c, y = clo(a, q, th)[keep], meas(a, q, th)
    jac = ca.Function("identification_blocks", [th, a, q], [ca.jacobian(y, th), ca.jacobian(y, a), ca.jacobian(c, th),
                                          ca.jacobian(c, a)]).map(N)
    out = jac(ca.repmat(ca.DM(np.asarray(theta, float)), 1, N), ca.DM(np.asarray(A, float).T),
              ca.DM(np.asarray(problem.Qm).T))
    ny = problem.Y.shape[1]

    def blocks(M, rows, cols):  # map output (rows, N cols) -> (N, rows, cols)
        return np.asarray(M).reshape(rows, N, cols).transpose(1, 0, 2)

    y_th, y_a, c_th, c_a = (blocks(out[0], ny, n_th), blocks(out[1], ny, na), blocks(out[2], na, n_th),
                            blocks(out[3], na, na))
    try:
        da = -np.linalg.solve(c_a, c_th)  # (N, na, n_th): da_k/dtheta
    except np.linalg.LinAlgError:
        return None
    J = (y_th + y_a @ da) / problem.sd
    free = np.asarray(problem.free[:n_th], bool)
    return J.reshape(N * ny, n_th)[:, free]


def _identifiability_and_std(problem, solution, answer):
    """({'rank', 'n_free', 'condition_number', 'unidentifiable': [...]} or None, std per theta (NaN when fixed or
    undefined), sigma^2 or NaN). See the module docstring."""
    n_th = problem.n_theta
    free = np.asarray(problem.free[:n_th], bool)
    names = [n for n, f in zip(problem.theta_names, free) if f]
    std = np.full(n_th, np.nan)
    theta = np.asarray(solution.x[:n_th], float)
    J = identification_jacobian(problem, theta, answer.passive)
    if J is None or not names:
        return None, std, float("nan")
    ident = identifiability(J, names)
    zero = set(ident.zero_columns)
    unid = [{"name": n, "reason": "unobserved" if n in zero else "confounded",
             "confounded_with": [] if n in zero else confounded_with(J, names, n, ident.identifiable),
             "handled": None} for n in ident.unidentifiable]
    record = {"rank": int(ident.rank), "n_free": len(names), "condition_number": float(ident.condition_number),
              "unidentifiable": unid}
    m = J.shape[0]
    R = np.asarray(problem.residuals(solution.x, problem.p), float)  # sd units
    sigma2 = float(np.sum(R ** 2) / (m - len(names))) if m > len(names) else float("nan")
    if ident.rank == len(names) and np.isfinite(sigma2):
        norms = np.linalg.norm(J, axis=0)
        Js = J / norms  # column scaling: lengths and angles in one matrix
        cov = sigma2 * np.linalg.inv(Js.T @ Js) / np.outer(norms, norms)
        std[free] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return record, std, sigma2


# -- the object -----------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ClosedCalibration:
    """One closed-chain calibration (module docstring). Fields: the mechanism, the options it ran with, the
    problem (``ClosedLoopProblem``), the Solution, the answer (``ClosedLoopAnswer``), the DataFrames ``parameters``
    (name, unit, nominal, estimate, std, free, identifiable, confounded_with) and ``rows`` (row: 0-based index in
    the data; the measured joints [rad or m]; the passive joints at the solution; per measured component C:
    C (measured), C_model, C_residual = model - measured [m, or rad for the rotation components C.rx C.ry C.rz of a
    pose measurement]; residual_norm = |position residuals of the row| [m] (and rotation_residual_norm [rad] for
    pose measurements); closure_violation = max |c_k| over
    the kept closure components [m or rad]; branch = sign det(dc/da); seed_branch; other_branch: the solution
    left its seed's branch), ``metrics``, ``identifiability`` (see the module docstring; None when the passive
    joints cannot be eliminated) and ``provenance`` (version, command, date, file hashes, options)."""

    mechanism: Mechanism
    options: ClosedCalibrateOptions
    problem: ClosedLoopProblem
    solution: Solution
    answer: ClosedLoopAnswer
    parameters: pd.DataFrame
    rows: pd.DataFrame
    metrics: MappingProxyType
    identifiability: dict | None
    provenance: dict = field(repr=False)

    @property
    def success(self) -> bool:
        return bool(self.answer.success)

    @property
    def theta(self) -> dict:
        """Every parameter's estimate by name (fixed ones at their value)."""
        return dict(self.answer.theta)

    # -- the files ------------------------------------------------------------------------------------------------
    def summary(self) -> dict:
        """summary.json as `kinecal calibrate --mechanism` has always written it: the answer without the passive
        joints."""
        return {k: v for k, v in self.answer.to_dict().items() if k != "passive"}

    def parameters_table(self) -> pd.DataFrame:
        """parameters.csv as it has always been written: name, unit, initial (the mechanism's nominal), estimate."""
        p = self.parameters
        return pd.DataFrame({"name": list(p["name"]), "unit": list(p["unit"]), "initial": p["nominal"].to_numpy(),
                             "estimate": [self.answer.theta[n] for n in p["name"]]})

    def result(self) -> dict:
        """result.json: the summary's keys and values, plus problem, mechanism, kinecal_version, provenance,
        n_rows, n_observations, identifiability, reduction, metrics, parameters and rows (plain JSON: NaN as
        null)."""
        doc = {**self.summary(), "problem": "closed_loop", "mechanism": self.mechanism.name,
               "kinecal_version": self.provenance["kinecal_version"], "provenance": self.provenance,
               "n_rows": int(self.metrics["n_rows"]), "n_observations": int(self.metrics["n_observations"]),
               "identifiability": self.identifiability, "reduction": self.problem.reduction or None,
               "metrics": dict(self.metrics), "parameters": self.parameters.to_dict("records"),
               "rows": self.rows.to_dict("records")}
        return _plain(doc)

    def save(self, out_dir) -> list[str]:
        """Write OUT/parameters.csv and OUT/summary.json (the names, columns and values `kinecal calibrate
        --mechanism` has always written) and, after a successful solve only, OUT/result.json, last: its presence
        means the calibration succeeded (a failed one removes the result.json of an earlier run). Every file is
        written atomically. Returns the paths written."""
        out_dir = os.fspath(out_dir)
        os.makedirs(out_dir, exist_ok=True)
        stale = os.path.join(out_dir, RESULT_FILE)
        if not self.success and os.path.exists(stale):
            os.remove(stale)
        paths = [os.path.join(out_dir, n) for n in (PARAMETERS_FILE, SUMMARY_FILE)]
        table = self.parameters_table()
        atomic_write(paths[0], lambda f: table.to_csv(f, index=False))
        summary = self.summary()
        atomic_write(paths[1], lambda f: json.dump(summary, f, indent=2, default=float))
        if self.success:
            result = self.result()
            paths.append(atomic_write(os.path.join(out_dir, RESULT_FILE),
                                      lambda f: json.dump(result, f, indent=2, allow_nan=False)))
        return paths

    def lines(self) -> list[str]:
        """The text `kinecal calibrate --mechanism` prints: the status line and every parameter's estimate."""
        s = self.summary()
        out = [f"{self.mechanism.name}: {s['enforce']} {s['status']} in {s['iterations']} iterations, rms residual "
               f"{s['rms_residual']:.3g} m, closure violation {s['closure_violation']:.2g}, rows on another branch: "
               f"{s['rows_on_other_branch']}"]
        out += [f"  {n:16s} {s['theta'][n]: .6f}" for n in self.mechanism.params.names]
        return out

    # -- figures and pages ----------------------------------------------------------------------------------------
    def plot(self) -> list:
        """Matplotlib figures (returned, not saved, not shown): per-row residual components [mm] and closure
        violation; the free parameters' change from nominal (lengths [mm], angles [deg]) with +-1 std bars."""
        from .style import plt

        p = plt()
        rows = self.rows
        comps = [c for c in self.mechanism.measurement_names if not _is_rotation(c)]
        rot = [c for c in self.mechanism.measurement_names if _is_rotation(c)]
        fig1, axes = p.subplots(1, 3 if rot else 2, figsize=(13.5 if rot else 9, 3.4))
        ax1, ax2 = axes[0], axes[-1]
        x = rows["row"].to_numpy()
        for c in comps:
            ax1.plot(x, rows[f"{c}_residual"] * 1e3, "o", ms=3.5, label=c)
        if rot:
            for c in rot:
                axes[1].plot(x, rows[f"{c}_residual"] / D2R, "o", ms=3.5, label=c)
            axes[1].axhline(0, color="k", lw=0.6)
            axes[1].set_xlabel("measurement row")
            axes[1].set_ylabel("model - measured [deg]")
            axes[1].legend(fontsize=7)
        ax1.plot(x, rows["residual_norm"] * 1e3, "s", ms=4, mfc="none", color="k", label="|residual|")
        other = rows["other_branch"].to_numpy(bool)
        if other.any():
            ax1.plot(x[other], rows["residual_norm"][other] * 1e3, "x", ms=8, color="#d62728",
                     label="left its seed's branch")
        ax1.axhline(0, color="k", lw=0.6)
        ax1.set_xlabel("measurement row")
        ax1.set_ylabel("model - measured [mm]")
        ax1.legend(fontsize=7)
        viol = np.maximum(rows["closure_violation"].to_numpy(float), 1e-18)  # log axis: exact zeros shown at 1e-18
        ax2.semilogy(x, viol, "o", ms=3.5, color="#1f77b4")
        ax2.set_xlabel("measurement row")
        ax2.set_ylabel("closure violation max |c_k| [m or rad]")
        fig1.suptitle(f"{self.mechanism.name} ({self.answer.enforce}): residuals per row, "
                      f"RMS {self.answer.rms_residual * 1e3:.3g} mm")
        figs = [fig1]
        par = self.parameters[self.parameters["free"]]
        groups = [(u, s, lab) for u, s, lab in (("m", 1e3, "length change [mm]"), ("rad", 1 / D2R,
                                                                                  "angle change [deg]"))
                  if (par["unit"] == u).any()]
        if groups:
            fig2, axes = p.subplots(1, len(groups), figsize=(4.5 * len(groups), 0.6 + 0.28 * len(par)),
                                    squeeze=False)
            for ax, (u, s, lab) in zip(axes[0], groups):
                g = par[par["unit"] == u]
                d = (g["estimate"] - g["nominal"]).to_numpy() * s
                err = np.nan_to_num(g["std"].to_numpy(float) * s, nan=0.0)
                ax.barh(np.arange(len(g)), d, xerr=err, color="#1f77b4", ecolor="#444444", capsize=2)
                ax.set_yticks(np.arange(len(g)), list(g["name"]))
                ax.invert_yaxis()
                ax.axvline(0, color="k", lw=0.6)
                ax.set_xlabel(lab)
            fig2.suptitle(f"{self.mechanism.name}: estimate - nominal of the free parameters (+-1 std)")
            figs.append(fig2)
        return figs

    def report(self, path) -> str:
        """A self-contained HTML page (inline CSS, the figure as a base64 PNG, no script): what was calibrated, the
        outcome, the identifiability, the parameter table and the residual table. Written atomically; returns the
        path."""
        page = _render_html(self)
        return atomic_write(os.fspath(path), lambda f: f.write(page))

    def _repr_html_(self) -> str:
        m = self.metrics
        rows = [("mechanism", self.mechanism.name), ("enforce", self.answer.enforce),
                ("outcome", f"{'success' if self.success else 'FAILED'} ({self.answer.status}, "
                            f"{self.answer.iterations} iterations)"),
                ("rows", m["n_rows"]), ("free parameters", f"{m['n_free']} of {m['n_params']}"
                                        + ("" if m["rank"] is None else f", rank {m['rank']}")),
                ("rms residual", f"{m['rms_residual'] * 1e3:.4g} mm"),
                ("closure violation", f"{m['closure_violation']:.2g}"),
                ("rows on another branch", ", ".join(map(str, m["rows_on_other_branch"])) or "none")]
        return ("<table><tbody>" + "".join(f"<tr><th style='text-align:left'>{_e(k)}</th><td>{_e(v)}</td></tr>"
                                           for k, v in rows) + "</tbody></table>")

    def __repr__(self):
        return (f"ClosedCalibration({self.mechanism.name!r}, {self.answer.enforce}, {self.answer.status}, "
                f"rms residual {self.answer.rms_residual:.3g} m, {self.metrics['n_free']} free parameters)")


def calibrate_closed(*, mechanism, data, enforce="lagrange", free=None, fix=None, log=None, method=None,
                     command=None, config=None) -> ClosedCalibration:
    """Calibrate a closed-chain mechanism from measured rows (module docstring).

    mechanism: a TOML path or a kinecal.models.closed.Mechanism; data: a CSV path or a DataFrame (columns: the
    measured joints [rad] or NAME_deg [deg], and the measured components, e.g. P.x P.y P.z [m]); enforce:
    'lagrange' | 'penalty:W' | 'eliminate' or Lagrange() / Penalty(w) / Eliminate(); free / fix: names or globs
    (comma separated or a list) overriding the file's free flags; log: a callable taking a line (e.g. print),
    given the lines `kinecal calibrate --mechanism` prints; method: a solver method for ``solve`` (default: the
    problem's, Ipopt); command (argv list) and config (a config file path) are recorded in the provenance.
    Raises MechanismError / DataError for bad inputs and ClosedSolveFailed when the solve does not converge."""
    mech, mech_path, mech_info = _load_mechanism(mechanism)
    table, data_path, data_info = _load_data(mech, data)
    enf = _enforcement(enforce)
    options = ClosedCalibrateOptions(mechanism=mech_path, data=data_path, enforce=enf.label, free=free, fix=fix,
                                     method=None if method is None else str(method))
    problem = closed_loop(mech, table, ClosedLoopOptions(enforce=enf, free=free, fix=fix))
    sol = solve(problem, method)
    ans = problem.answer(sol)
    ident, std, sigma2 = _identifiability_and_std(problem, sol, ans)
    provenance = provenance_record(options.to_dict(), {"data": data_info, "robot": mech_info}, command, config)
    cal = ClosedCalibration(mechanism=mech, options=options, problem=problem, solution=sol, answer=ans,
                            parameters=_parameters_frame(problem, ans, std, ident),
                            rows=_rows_frame(problem, sol, ans),
                            metrics=MappingProxyType(_metrics(problem, sol, ans, ident, sigma2)),
                            identifiability=ident, provenance=provenance)
    if log is not None:
        for line in cal.lines():
            log(line)
    if not cal.success:
        raise ClosedSolveFailed(f"the closed-loop solve of {mech.name} did not converge ({ans.status}); "
                                f"nothing written as a result", cal)
    return cal


def _parameters_frame(problem, ans, std, ident) -> pd.DataFrame:
    params = problem.mechanism.params
    free = np.asarray(problem.free[:problem.n_theta], bool)
    unid = {u["name"]: u for u in (ident or {}).get("unidentifiable", [])}
    return pd.DataFrame({
        "name": params.names, "unit": params.units, "nominal": np.asarray(params.nominal, float),
        "estimate": [ans.theta[n] for n in params.names], "std": std, "free": free,
        # identifiable: None when not known (the passive joints could not be eliminated); fixed ones are not asked
        "identifiable": [None if (ident is None or not f) else n not in unid for n, f in zip(params.names, free)],
        "confounded_with": [", ".join(unid[n]["confounded_with"]) if n in unid else "" for n in params.names]})


def _is_rotation(component: str) -> bool:
    """A rotation-vector component of a pose measurement ('P.rx', 'P.ry', 'P.rz' [rad])."""
    return component.rsplit(".", 1)[-1] in ("rx", "ry", "rz")


def _rows_frame(problem, sol, ans) -> pd.DataFrame:
    mech = problem.mechanism
    theta = np.asarray(sol.x[:problem.n_theta], float)
    R = (np.asarray(problem.residuals(sol.x, problem.p), float) * problem.sd).T  # (N, n_y) model - measured [m]
    keep = list(problem.keep)
    viol = np.array([np.max(np.abs(np.asarray(mech.closure(qk, ak, theta))[keep])) if keep else 0.0
                     for qk, ak in zip(problem.Qm, ans.passive)])
    cols = {"row": np.arange(len(problem.Qm))}
    cols.update({j: problem.Qm[:, i] for i, j in enumerate(mech.measured_names)})
    cols.update({j: ans.passive[:, i] for i, j in enumerate(problem.passive_names)})
    for i, c in enumerate(mech.measurement_names):
        cols[c] = problem.Y[:, i]
        cols[f"{c}_model"] = problem.Y[:, i] + R[:, i]
        cols[f"{c}_residual"] = R[:, i]
    rot = np.array([_is_rotation(c) for c in mech.measurement_names], bool)
    cols["residual_norm"] = np.linalg.norm(R[:, ~rot], axis=1)
    if rot.any():
        cols["rotation_residual_norm"] = np.linalg.norm(R[:, rot], axis=1)
    seed = np.asarray(problem.seed_branch, int)
    cols.update({"closure_violation": viol,
                 "branch": np.asarray(ans.branch, int), "seed_branch": seed,
                 "other_branch": np.isin(cols["row"], ans.rows_on_other_branch)})
    return pd.DataFrame(cols)


def _metrics(problem, sol, ans, ident, sigma2) -> dict:
    n_th = problem.n_theta
    return {"success": bool(ans.success), "status": ans.status, "iterations": int(ans.iterations),
            "objective": float(ans.objective), "rms_residual": ans.rms_residual,
            "max_abs_residual": ans.max_abs_residual, "closure_violation": ans.closure_violation,
            "max_abs_multiplier": ans.max_abs_multiplier, "n_rows": int(len(problem.Qm)),
            "n_observations": int(problem.Y.size), "n_params": int(n_th),
            "n_free": int(np.sum(problem.free[:n_th])), "rank": None if ident is None else ident["rank"],
            "condition_number": None if ident is None else ident["condition_number"],
            # residual sd estimate sqrt(|r|^2 / (m - n_free)) back in the measurement unit [m]
            "residual_sd": float(math.sqrt(sigma2) * problem.sd) if np.isfinite(sigma2) else None,
            "rows_on_other_branch": list(ans.rows_on_other_branch), "n_closure_equations": len(problem.keep),
            "build_s": ans.build_s, "solve_s": ans.solve_s}


def _plain(v):
    """JSON-ready: numpy scalars to Python, NaN and inf to None (result.json is strict JSON)."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    return v


# -- the HTML page --------------------------------------------------------------------------------------------------
CSS = """
body{font-family:DejaVu Sans,Helvetica,Arial,sans-serif;font-size:13px;color:#222;margin:0;background:#fff}
main{max-width:1150px;margin:0 auto;padding:16px 24px 40px}h1{font-size:21px;margin:8px 0 4px}
h2{font-size:16px;margin:26px 0 8px;border-bottom:2px solid #1f77b4;padding-bottom:3px}p.meta{color:#555}
table{border-collapse:collapse;margin:6px 0 10px;font-size:12px}
th,td{border:1px solid #ccc;padding:3px 7px;text-align:right;white-space:nowrap}th{background:#eef3f8}
td.l,th.l{text-align:left}tr:nth-child(even) td{background:#fafafa}tr.fixed td{color:#888}
tr.flag td{background:#fff3d6}.note{background:#fff8e1;border-left:4px solid #e0a800;padding:6px 10px}
.ok{background:#e9f6ec;border-left:4px solid #2e9e44;padding:6px 10px}
.bad{background:#fdecea;border-left:4px solid #d62728;padding:6px 10px}
figure{margin:10px 0}figure img{max-width:100%;height:auto;border:1px solid #ddd}figcaption{color:#555}
"""


def _e(v) -> str:
    return html.escape(str(v))


def _num(v, digits=5) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{float(v):.{digits}g}"


def _table(headers, rows, left=1, classes=None) -> str:
    """An HTML table, the first `left` columns left-aligned; cells escaped here."""
    out = ["<table><thead><tr>" + "".join(f"<th{' class=l' if i < left else ''}>{_e(h)}</th>"
                                          for i, h in enumerate(headers)) + "</tr></thead><tbody>"]
    for k, r in enumerate(rows):
        cls = f' class="{classes[k]}"' if classes and classes[k] else ""
        out.append(f"<tr{cls}>" + "".join(f"<td{' class=l' if i < left else ''}>{_e(c)}</td>"
                                          for i, c in enumerate(r)) + "</tr>")
    return "".join(out) + "</tbody></table>"


def _png_base64(fig) -> str:
    from .style import png_base64

    return png_base64(fig)


def _display(value, unit):
    """(value in the unit people read, that unit): m -> mm, rad -> deg."""
    scale, shown = {"m": (1e3, "mm"), "rad": (1 / D2R, "deg")}.get(unit, (1.0, unit))
    return (None if value is None or not np.isfinite(value) else value * scale), shown


def _render_html(cal: ClosedCalibration) -> str:
    a, m, prov = cal.answer, cal.metrics, cal.provenance
    title = f"kinecal closed-chain calibration: {cal.mechanism.name}, {a.enforce}"
    files = prov["files"]
    src = lambda info, what: (f"{what} {info['path']} (sha256 {info['sha256'][:12]})" if info and info["path"]
                              else f"{what} given in memory" + (f" (sha256 {info['sha256'][:12]})" if info else ""))
    parts = [f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>'
             f"<style>{CSS}</style></head><body><main><h1>{_e(title)}</h1>",
             f"<p class=meta>{_e(src(files['robot'], 'mechanism'))}; {_e(src(files['data'], 'data'))}; "
             f"{m['n_rows']} rows, {m['n_observations']} measured components; {m['n_free']} of {m['n_params']} "
             f"parameters free; {len(cal.problem.keep)} closure equations per row; kinecal "
             f"{_e(prov['kinecal_version'])}, {_e(prov['date'])}</p>"]
    ok = cal.success
    parts.append(f"<div class={'ok' if ok else 'bad'}>{'Converged' if ok else 'Did not converge'}: "
                 f"{_e(a.status)} after {a.iterations} iterations; RMS residual {_num(a.rms_residual * 1e3, 4)} mm "
                 f"(max {_num(a.max_abs_residual * 1e3, 4)} mm); closure violation {_num(a.closure_violation, 2)}; "
                 f"rows that left their seed's assembly branch: "
                 f"{_e(', '.join(map(str, a.rows_on_other_branch)) or 'none')}</div>")
    if cal.problem.reduction:
        parts.append(f"<p class=note>{_e(cal.problem.reduction)}</p>")
    ident = cal.identifiability
    if ident is None:
        parts.append("<p class=note>Identifiability and standard errors not computed: the kept closure equations "
                     "do not determine the passive joints (not square or singular at some row).</p>")
    elif ident["unidentifiable"]:
        items = "".join(f"<li>{_e(u['name'])}: {_e(u['reason'])}"
                        + (f" with {_e(', '.join(u['confounded_with']))}" if u["confounded_with"] else "") + "</li>"
                        for u in ident["unidentifiable"])
        parts.append(f"<div class=note>The identification Jacobian has rank {ident['rank']} of {ident['n_free']} "
                     f"free parameters: these are not determined by the data (their estimates are arbitrary, no "
                     f"standard errors)<ul>{items}</ul></div>")
    metrics = [("RMS residual [mm]", _num(a.rms_residual * 1e3)), ("max |residual| [mm]",
                                                                  _num(a.max_abs_residual * 1e3)),
               ("residual sd estimate [mm]", _num(None if m["residual_sd"] is None else m["residual_sd"] * 1e3)),
               ("closure violation", _num(a.closure_violation, 3)), ("objective", _num(a.objective)),
               ("max |multiplier|", _num(a.max_abs_multiplier, 3)),
               ("rank / free", "-" if m["rank"] is None else f"{m['rank']} / {m['n_free']}"),
               ("condition number", _num(m["condition_number"], 3)),
               ("build / solve [s]", f"{a.build_s:.2f} / {a.solve_s:.3f}")]
    parts += ["<h2>Outcome</h2>", _table(["metric", "value"], metrics)]
    prow, pcls = [], []
    for r in cal.parameters.itertuples(index=False):
        nom, unit = _display(r.nominal, r.unit)
        est, _ = _display(r.estimate, r.unit)
        sd, _ = _display(r.std, r.unit)
        prow.append([r.name, unit, _num(nom, 7), _num(est, 7), _num(est - nom, 4), _num(sd, 3),
                     "yes" if r.free else "fixed",
                     "-" if r.identifiable is None else ("yes" if r.identifiable else "no"), r.confounded_with])
        pcls.append("" if r.free and r.identifiable is not False else ("fixed" if not r.free else "flag"))
    parts += ["<h2>Parameters</h2>",
              _table(["name", "unit", "nominal", "estimate", "change", "std", "free", "identifiable",
                      "confounded with"], prow, left=2, classes=pcls)]
    comps = cal.mechanism.measurement_names
    has_rot = "rotation_residual_norm" in cal.rows
    rrow, rcls = [], []
    for _, r in cal.rows.iterrows():
        rrow.append([int(r["row"]), *[_num(r[f"{c}_residual"] / (D2R if _is_rotation(c) else 1e-3), 4)
                                      for c in comps],
                     _num(r["residual_norm"] * 1e3, 4),
                     *([_num(r["rotation_residual_norm"] / D2R, 4)] if has_rot else []),
                     _num(r["closure_violation"], 2), int(r["branch"]), "yes" if r["other_branch"] else ""])
        rcls.append("flag" if r["other_branch"] else "")
    parts += ["<h2>Residuals per row</h2>",
              "<p class=meta>model - measured (positions [mm], rotation-vector components [deg]); closure "
              "violation max |c_k| over the kept closure equations [m or rad]; branch sign det(dc/da)</p>",
              _table(["row", *[f"{c} [{'deg' if _is_rotation(c) else 'mm'}]" for c in comps], "|position| [mm]",
                      *(["|rotation| [deg]"] if has_rot else []), "closure violation", "branch",
                      "left seed branch"], rrow, classes=rcls)]
    for k, fig in enumerate(cal.plot()):
        caption = ("residual components and closure violation per row" if k == 0
                   else "estimate - nominal of the free parameters, +-1 std")
        parts.append(f'<figure><img alt="{_e(caption)}" src="data:image/png;base64,{_png_base64(fig)}">'
                     f"<figcaption>{_e(caption)}</figcaption></figure>")
    parts.append("</main></body></html>")
    return "".join(parts)
