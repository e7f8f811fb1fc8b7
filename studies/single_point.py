"""002 section 2.5: completing a single-point-sensor calibration with an orientation fixture.

1. Rebuild the four wT_s of eq 88 from X (eq 82), sT_o (eq 83-84) and the fixture points (eq 86), with the
   SEED-NOTES conventions: a screw axis (x, y) has z = sqrt(1 - x^2 - y^2); sT_o = [R(axis, angle) | t];
   wT_s,i = [R_i' | p_i] with R_i = R(axis_i, angle_i) of eq 85 and p_i from X = wT_s,i sT_o S_i (eq 87).
2. Monte Carlo of tables 1-3: normal noise on the x, y screw-axis components (sd 0.001), the screw angles (sd 0.1
   deg) and the translations (sd 0.1 in) of the four wT_s; input error = mean over the 4n touches of the matrix
   1-norm |wT_s,noisy - wT_s|_1 (entrywise sum of absolute values), result error = |sT_o,est - sT_o|_1. Those sums
   mix inches (the translation column) with unitless rotation entries, exactly as the report does. Methods: the
   report's four-touch root solve (hybrd, 1000 evaluations at most, non-converged runs kept), least squares on the
   same four touches, and least squares with 8, 16, 32 touches (the report's four plus N - 4 touches of the four
   points in turn, approach orientations drawn per run: axis uniform on the cap z >= 0.3, angle uniform in
   +-50 deg, the report's largest angle; the same noise model).
3. Fixture design: result error against the fixture spacing (report orientations) and against the spread of the
   approach orientations (random orientations, spacing 10 in), split into the rotation error [deg] and the fixture
   origin error [in] so the mixed 1-norm does not hide which one moves.
4. The combined problem on a UR5 (DH model, metres): point-sensor calibration of the arm from sensor-point
   positions and the fixture unknowns in one NLP, against two steps (calibrate the arm, then the fixture from the
   calibrated wT_s). Tool (fixture) pose error at held-out configurations.

The Monte Carlo runs (tables, design sweep) and the combined study's seeds are tasks of studies/executor.py: each
run's touches are drawn here, in the original order, from the table's seeded stream, and the solves run on the
executor, so every executor gives the same numbers; a progress line on a terminal.

Run: ``python -m kinecal.studies.single_point [out_dir] [executor]`` or ``kinecal study single_point --executor SPEC``; writes summary.json, single_point_tables.csv,
single_point_design.csv, single_point_combined.csv and the figure single_point_design.png/pdf.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from kinecal.problems import single_point as sp
from kinecal.problems.metrics import pose_distance, rms_metrics
from kinecal.solvers import solve
from kinecal.solvers.root_solve import FourTouchRoot

from .progress import map_tasks

D2R = np.pi / 180
# 002 eq 82-86
X_TRUE = np.array([11.0, -2.0, 3.0])  # inches
STO_SCREW = ((-0.5, 0.5), 45.0, (-2.0, 11.0, 3.0))  # axis (x, y), angle [deg], translation [in]
TOUCH_SCREWS = [((-0.25, 0.5), 30.0), ((0.5, 0.25), 45.0), ((0.1, 0.75), -15.0), ((0.75, 0.1), 50.0)]
NOISE = {"axis_sd": 0.001, "angle_sd_deg": 0.1, "translation_sd_in": 0.1}
# the report's tables: (n runs, spacing [in]) and printed (input mean, input sd, result mean, result sd)
TABLES = {"table1": (100, 10.0), "table2": (1000, 10.0), "table3": (100, 5.0)}
REPORTED = {"table1": (0.242, 0.102, 0.713, 0.378), "table2": (0.245, 0.105, 0.752, 0.391),
            "table3": (0.242, 0.102, 0.787, 0.397)}
LS_SIZES = (4, 8, 16, 32)
EXTRA_SPREAD_DEG = 50.0
UNITS_NOTE = ("errors are the report's matrix 1-norm (entrywise sum of absolute values of the 4x4 difference): the "
              "translation column is in inches, the 3x3 rotation entries are unitless, and the two are summed as "
              "the report does; *_rot_deg and *_pos_in split them (rotation angle of R_est' R_true after projecting "
              "R_est on SO(3) [deg]; |t_est - t_true| [in])")


# ---------------------------------------------------------------------------------------------- the report's case
def fixture_points(spacing: float) -> np.ndarray:
    """eq 86: S0 = (0, 0, 0), S1 = (d, 0, 0), S2 = (d, d, 0), S3 = (0, d, 0) [in]."""
    d = float(spacing)
    return np.array([[0, 0, 0], [d, 0, 0], [d, d, 0], [0, d, 0]], float)


def true_sT_o() -> np.ndarray:
    (x, y), ang, t = STO_SCREW
    return sp.homogeneous(sp.screw_rotation(x, y, ang * D2R), t)


def touch_pose(X, sT_o, S_k, axis_xy, angle_deg) -> np.ndarray:
    """wT_s = [R' | p] with R = R(axis, angle) and p such that X = wT_s sT_o S_k (eq 87)."""
    Rw = sp.screw_rotation(axis_xy[0], axis_xy[1], angle_deg * D2R).T
    return sp.homogeneous(Rw, np.asarray(X) - Rw @ (sT_o[:3, :3] @ S_k + sT_o[:3, 3]))


def report_touches(spacing: float = 10.0) -> np.ndarray:
    """The four wT_s of eq 88 (spacing 10) rebuilt from X, sT_o and the S_i."""
    S, sT = fixture_points(spacing), true_sT_o()
    return np.stack([touch_pose(X_TRUE, sT, S[i], ax, an) for i, (ax, an) in enumerate(TOUCH_SCREWS)])


def noisy_touches(screws, T_true, rng):
    """The report's noise: axis x, y + N(0, 0.001) (z re-normalised), angle + N(0, 0.1 deg), translation
    + N(0, 0.1 in). Draw order as the report lists them: 2 per axis, 1 per angle, 3 per translation."""
    n = len(screws)
    dax = rng.normal(size=(n, 2)) * NOISE["axis_sd"]
    dang = rng.normal(size=n) * NOISE["angle_sd_deg"]
    dp = rng.normal(size=(n, 3)) * NOISE["translation_sd_in"]
    out = np.empty_like(T_true)
    for i, ((ax, an), T) in enumerate(zip(screws, T_true)):
        Rw = sp.screw_rotation(ax[0] + dax[i, 0], ax[1] + dax[i, 1], (an + dang[i]) * D2R).T
        out[i] = sp.homogeneous(Rw, T[:3, 3] + dp[i])
    return out


def random_screws(n, spread_deg, rng):
    """n approach orientations: axis uniform on the cap z >= 0.3 of the unit sphere (the report's convention needs
    z > 0; the margin keeps the axis noise from crossing the horizon), angle uniform in +-spread [deg]."""
    z = rng.uniform(0.3, 1.0, n)
    phi = rng.uniform(0.0, 2 * np.pi, n)
    r = np.sqrt(1 - z * z)
    ang = rng.uniform(-spread_deg, spread_deg, n)
    return [((float(r[i] * np.cos(phi[i])), float(r[i] * np.sin(phi[i]))), float(ang[i])) for i in range(n)]


def split_error(T_est, T_true):
    """(rotation error [deg] after projecting T_est's rotation on SO(3), origin error [length])."""
    pos, rot = pose_distance(sp.homogeneous(sp.project_so3(T_est[:3, :3]), T_est[:3, 3]), T_true)
    return rot / D2R, pos


# ---------------------------------------------------------------------------------------------- Monte Carlo
def fixture_problem(data):
    """The least-squares fixture problem of the touches (sigma = the translation noise [in]). Solvers built for
    one number of touches are reused by solve() for every draw."""
    return sp.single_point_fixture(None, data, sp.FixtureOptions(sigma=NOISE["translation_sd_in"], length_unit="in"))


@dataclass(frozen=True, eq=False)
class FixtureRun:
    """One Monte Carlo run of the fixture problem (the executor's payload): the noisy touches drawn in the parent
    from the group's stream, so the run itself is deterministic and every executor returns the same row."""
    group: int  # which monte_carlo call of a batch
    run: int
    spacing: float
    ls_sizes: tuple
    T4: np.ndarray  # the four noise-free touches (the input error's reference)
    N4: np.ndarray  # the same touches with the report's noise
    Nx: np.ndarray  # touches 5.. (noisy), touching S[kx]
    kx: np.ndarray


def draw_runs(spacing, n_runs, seed=0, ls_sizes=LS_SIZES, spread_deg=EXTRA_SPREAD_DEG, first_four="report",
              group=0):
    """The runs' touches from np.random.default_rng(seed), drawn run after run in the study's original order
    (first four touches' orientations when random, their noise, the extra touches' orientations, their noise)."""
    rng = np.random.default_rng(seed)
    S, sT = fixture_points(spacing), true_sT_o()
    nmax = max(ls_sizes) if ls_sizes else 4
    runs = []
    for run in range(n_runs):
        screws4 = TOUCH_SCREWS if first_four == "report" else random_screws(4, spread_deg, rng)
        T4 = np.stack([touch_pose(X_TRUE, sT, S[i], ax, an) for i, (ax, an) in enumerate(screws4)])
        N4 = noisy_touches(screws4, T4, rng)
        extra = random_screws(nmax - 4, spread_deg, rng)
        kx = np.arange(4, nmax) % 4
        Tx = np.stack([touch_pose(X_TRUE, sT, S[k], ax, an) for k, (ax, an) in zip(kx, extra)]) \
            if nmax > 4 else np.zeros((0, 4, 4))
        Nx = noisy_touches(extra, Tx, rng) if nmax > 4 else Tx
        runs.append(FixtureRun(group, run, float(spacing), tuple(ls_sizes), T4, N4, Nx, kx))
    return runs


def run_fixture(task: FixtureRun, _rng=None) -> dict:
    """Errors of one run: the report's four-touch root solve and least squares on the first n touches."""
    S, sT = fixture_points(task.spacing), true_sT_o()
    N4, T4, Nx, kx = task.N4, task.T4, task.Nx, task.kx
    row = {"group": task.group, "run": task.run, "spacing_in": task.spacing}
    inp = [sp.matrix_error(a, b) for a, b in zip(N4, T4)]
    row.update({f"input_error_touch{i}": e for i, e in enumerate(inp)})
    p4 = fixture_problem(sp.FixtureData(N4, np.arange(4), S))
    root = solve(p4, FourTouchRoot())
    rr = p4.answer(root)
    row["root_error"] = sp.matrix_error(rr.sT_o, sT) if np.all(np.isfinite(rr.sT_o)) else np.nan
    row["root_converged"] = root.extra["converged"]
    row["root_nfev"] = root.extra["nfev"]
    row["root_rot_deg"], row["root_pos_in"] = split_error(rr.sT_o, sT) if np.isfinite(row["root_error"]) \
        else (np.nan, np.nan)
    row["root_X_error_in"] = float(np.linalg.norm(rr.X - X_TRUE))
    allT = np.concatenate([N4, Nx])
    allk = np.concatenate([np.arange(4), kx])
    for n in task.ls_sizes:
        problem = p4 if n == 4 else fixture_problem(sp.FixtureData(allT[:n], allk[:n], S))
        est = problem.answer(solve(problem))
        row[f"ls{n}_error"] = sp.matrix_error(est.sT_o, sT)
        row[f"ls{n}_rot_deg"], row[f"ls{n}_pos_in"] = split_error(est.sT_o, sT)
        row[f"ls{n}_X_error_in"] = float(np.linalg.norm(est.X - X_TRUE))
        row[f"ls{n}_success"] = bool(est.solution.success)
    return row


def monte_carlo_batch(groups, executor="serial", label="single_point: runs"):
    """Several monte_carlo calls in one executor map (load balance across them): groups = a list of keyword
    dicts of monte_carlo; returns their tables in order."""
    runs = [r for g, kw in enumerate(groups) for r in draw_runs(group=g, **kw)]
    df = map_tasks(executor, run_fixture, runs, label)
    out = []
    for g in range(len(groups)):
        part = df[df["group"] == g] if len(df) else df
        out.append(part.drop(columns="group").reset_index(drop=True))
    return out


def monte_carlo(spacing, n_runs, seed=0, ls_sizes=LS_SIZES, spread_deg=EXTRA_SPREAD_DEG, first_four="report",
                executor="serial"):
    """Per-run errors (pandas DataFrame). first_four='report' uses eq 85's orientations for the first four touches;
    'random' draws them too (fixture-design sweep). The runs go to `executor` (same table on every executor)."""
    return monte_carlo_batch([dict(spacing=spacing, n_runs=n_runs, seed=seed, ls_sizes=ls_sizes,
                                   spread_deg=spread_deg, first_four=first_four)], executor)[0]


def table_summary(df, ls_sizes=LS_SIZES):
    inp = df[[c for c in df.columns if c.startswith("input_error_touch")]].to_numpy().ravel()
    root = df["root_error"].to_numpy()
    out = {"n_runs": int(len(df)), "spacing_in": float(df["spacing_in"].iloc[0]),
           "input_mean": float(np.mean(inp)), "input_sd": float(np.std(inp, ddof=1)),
           "result_mean": float(np.nanmean(root)), "result_sd": float(np.nanstd(root, ddof=1)),
           "result_mean_standard_error": float(np.nanstd(root, ddof=1) / np.sqrt(np.isfinite(root).sum())),
           "root_not_converged": int((~df["root_converged"]).sum()),
           "root_rot_deg_mean": float(df["root_rot_deg"].mean()), "root_pos_in_mean": float(df["root_pos_in"].mean()),
           "least_squares": {}}
    for n in ls_sizes:
        e = df[f"ls{n}_error"].to_numpy()
        out["least_squares"][f"{n}_touches"] = {
            "result_mean": float(e.mean()), "result_sd": float(e.std(ddof=1)),
            "rot_deg_mean": float(df[f"ls{n}_rot_deg"].mean()), "pos_in_mean": float(df[f"ls{n}_pos_in"].mean()),
            "X_error_in_mean": float(df[f"ls{n}_X_error_in"].mean()),
            "failed_solves": int((~df[f"ls{n}_success"]).sum())}
    return out


# ---------------------------------------------------------------------------------------------- fixture design
SPACINGS = (2.5, 5.0, 10.0, 20.0, 40.0)
SPREADS = (5.0, 10.0, 20.0, 35.0, 50.0, 70.0, 90.0)


def design_sweep(n_runs, seed=1, spacings=SPACINGS, spreads=SPREADS, ls_sizes=(4, 16), executor="serial"):
    import pandas as pd

    groups = [dict(spacing=d, n_runs=n_runs, seed=seed, ls_sizes=ls_sizes, spread_deg=EXTRA_SPREAD_DEG,
                   first_four="report") for d in spacings]
    groups += [dict(spacing=10.0, n_runs=n_runs, seed=seed, ls_sizes=ls_sizes, spread_deg=s, first_four="random")
               for s in spreads]
    dfs = monte_carlo_batch(groups, executor, "single_point: design runs")
    out = [_design_row(df, "spacing", d, EXTRA_SPREAD_DEG, ls_sizes) for d, df in zip(spacings, dfs)]
    out += [_design_row(df, "spread", 10.0, s, ls_sizes) for s, df in zip(spreads, dfs[len(spacings):])]
    return pd.DataFrame(out)


def _design_row(df, sweep, spacing, spread, ls_sizes):
    row = {"sweep": sweep, "spacing_in": spacing, "spread_deg": spread, "n_runs": len(df),
           "root_error_median": float(df["root_error"].median()), "root_error_mean": float(df["root_error"].mean()),
           "root_rot_deg_median": float(df["root_rot_deg"].median()),
           "root_pos_in_median": float(df["root_pos_in"].median()),
           "root_not_converged": int((~df["root_converged"]).sum())}
    for n in ls_sizes:
        row[f"ls{n}_error_median"] = float(df[f"ls{n}_error"].median())
        row[f"ls{n}_error_mean"] = float(df[f"ls{n}_error"].mean())
        row[f"ls{n}_rot_deg_median"] = float(df[f"ls{n}_rot_deg"].median())
        row[f"ls{n}_pos_in_median"] = float(df[f"ls{n}_pos_in"].median())
    return row


def _log_axes(ax, xs):
    """Log axes labelled at the swept values only (matplotlib's minor labels collide on short decades)."""
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator

    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.xaxis.set_major_locator(FixedLocator(list(xs)))
    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xticklabels([f"{v:g}" for v in xs])
    ax.yaxis.set_minor_formatter(NullFormatter())


def design_figure(dd, out_dir, n_runs):
    from kinecal.studies.style import plt, save

    p = plt()
    fig, axes = p.subplots(1, 3, figsize=(12, 3.6))
    a = dd[dd.sweep == "spacing"]
    b = dd[dd.sweep == "spread"]
    for q, ax, xl, src, lab in [("spacing_in", axes[0], "fixture spacing [in]", a, "error"),
                                ("spread_deg", axes[1], "spread of approach angles [deg]", b, "error")]:
        ax.plot(src[q], src["root_error_median"], "o-", label="4-touch root solve (report)")
        ax.plot(src[q], src["ls4_error_median"], "s--", label="least squares, 4 touches")
        ax.plot(src[q], src["ls16_error_median"], "^-", label="least squares, 16 touches")
        _log_axes(ax, src[q])
        ax.set_xlabel(xl)
        ax.set_ylabel("median |sT_o,est - sT_o|_1 [in + unitless]")
        ax.legend()
    ax = axes[2]
    ax.plot(a["spacing_in"], a["ls16_rot_deg_median"], "^-", label="rotation error [deg], LS 16")
    ax.plot(a["spacing_in"], a["ls16_pos_in_median"], "v-", label="origin error [in], LS 16")
    ax.plot(a["spacing_in"], a["root_rot_deg_median"], "o:", label="rotation error [deg], root")
    ax.plot(a["spacing_in"], a["root_pos_in_median"], "d:", label="origin error [in], root")
    _log_axes(ax, a["spacing_in"])
    ax.set_xlabel("fixture spacing [in]")
    ax.set_ylabel("median error [deg] or [in]")
    ax.legend()
    axes[0].set_title("vs spacing (report orientations, +-50 deg extra touches)")
    axes[1].set_title("vs approach spread (spacing 10 in, random orientations)")
    axes[2].set_title("the two parts of the error vs spacing")
    fig.suptitle(f"002 sec 2.5 orientation fixture: error of sT_o, noise 0.001 / 0.1 deg / 0.1 in, "
                 f"{n_runs} Monte Carlo runs per point")
    return save(fig, os.path.join(out_dir, "single_point_design"))


# ---------------------------------------------------------------------------------------------- combined (UR5)
def ur5_sensor_chain():
    """UR5, DH model; the sensor point 5 cm beyond the flange along z (marker 1 = the sensor frame)."""
    from kinecal.models import Chain, load_robot

    c = load_robot("ur5", model="dh")
    return Chain(c.skeleton, "dh", (1,), None, (0.0, 0.0, 0.05, 0.0, 0.0, 0.0), c.name, c.pin_model)


Q_HOME = np.array([0.3, -1.3, 1.6, -1.9, -1.5, 0.2])


def ik_pose(chain, p, T_target, q0):
    """Joint configuration with chain.fk(q, p) = T_target (6D least squares from q0)."""
    from scipy.optimize import least_squares

    from kinecal.models import transforms as tf

    def r(q):
        return tf.pose_error(T_target, chain.fk(q, p))

    sol = least_squares(r, q0, xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
    if np.abs(r(sol.x)).max() > 1e-9:
        raise RuntimeError(f"ik did not reach the touch pose (residual {np.abs(r(sol.x)).max():.3g})")
    return sol.x


def simulate_combined(seed=0, n_rows=30, touches_per_point=2, spacing_m=0.1, spread_deg=25.0,
                      noise_pos_m=0.0, noise_touch_m=0.0):
    """A "true" UR5 (DH errors 1 mm / 0.1 deg on an identifiable set), sensor-point position data, fixture truth
    and touch configurations found by inverse kinematics of the true arm (the touch lands within noise_touch_m of
    X). Returns a dict with chain, truth and CombinedData."""
    from kinecal.models import transforms as tf
    from kinecal.problems import open_chain_ls, simulate
    from kinecal.solvers import identifiability
    from kinecal.solvers.methods import least_squares_backend

    rng = np.random.default_rng(seed)
    chain = ur5_sensor_chain()
    Q = simulate.random_configurations(chain, n_rows, rng)
    rows0 = simulate.measure(chain, Q, chain.params.nominal, "position", 0, 0, rng)
    problem0 = open_chain_ls(chain, rows0)
    _, J = least_squares_backend(problem0, compile=False).jacobian(problem0)
    free = [n for n in identifiability(J[:, problem0.free],
                                       list(np.array(problem0.x_names)[problem0.free])).identifiable]
    p_true = simulate.perturbed_parameters(chain, 1e-3, 0.1 * D2R, rng, names=free)
    rows = simulate.measure(chain, Q, p_true, "position", noise_pos_m, 0, rng)
    S = np.array([[0, 0, 0], [spacing_m, 0, 0], [spacing_m, spacing_m, 0], [0, spacing_m, 0]])
    sT_o = sp.homogeneous(sp.screw_rotation(-0.5, 0.5, 45 * D2R), [0.02, -0.03, 0.06])
    T_home = chain.fk(Q_HOME, p_true) @ sT_o
    X = T_home[:3, :3] @ S.mean(0) + T_home[:3, 3]
    k = np.tile(np.arange(4), touches_per_point)
    Qt = []
    for i, kk in enumerate(k):
        w = rng.normal(size=3)
        Rd = T_home[:3, :3] @ sp.exp_so3(w / np.linalg.norm(w) * rng.uniform(0.3, 1.0) * spread_deg * D2R)
        target = X + rng.normal(size=3) * noise_touch_m
        wTo = sp.homogeneous(Rd, target - Rd @ S[kk])
        Qt.append(ik_pose(chain, p_true, wTo @ sp.rigid_inverse(sT_o), Q_HOME))
    data = sp.CombinedData(rows, np.array(Qt), k, S)
    return {"chain": chain, "p_true": p_true, "free": free, "X": X, "sT_o": sT_o, "data": data, "rng": rng,
            "tf": tf}


def tool_pose_errors(chain, Q, p_est, sT_est, p_true, sT_true):
    """{'pos_rms_mm', 'rot_rms_deg'}: RMS position error of the fixture origin and RMS rotation error of the fixture
    frame in the world (the estimated rotation projected on SO(3) first) over the configurations Q."""
    Te = chain.fk_many(Q, p_est) @ sT_est
    Te[:, :3, :3] = np.stack([sp.project_so3(R) for R in Te[:, :3, :3]])
    return rms_metrics(*pose_distance(Te, chain.fk_many(Q, p_true) @ sT_true))


def solve_combined(case, sigma_pos=1e-4, sigma_touch=1e-4):
    """The combined NLP (arm and fixture in one solve): a CombinedEstimate (params, X, sT_o, solution)."""
    problem = sp.combined_fixture(case["chain"], case["data"], sp.CombinedOptions(
        free=tuple(case["free"]), sigma_pos=sigma_pos, sigma_touch=sigma_touch))
    return problem.answer(solve(problem))


def solve_two_step(case, sigma_pos=1e-4, sigma_touch=1e-4):
    """Calibrate the arm from the sensor-point positions, then the fixture from the calibrated wT_s: (chain
    parameters, the arm's Solution, the fixture's FixtureEstimate)."""
    from kinecal.problems import OpenChainOptions, open_chain_ls
    from kinecal.solvers import IpoptGaussNewton

    chain, data = case["chain"], case["data"]
    arm = open_chain_ls(chain, data.rows, OpenChainOptions(free=tuple(case["free"]), sigma_pos_m=sigma_pos))
    res = solve(arm, IpoptGaussNewton(check=False, compile=False))
    T = chain.fk_many(data.touch_q, res.x)
    fixture = sp.single_point_fixture(None, sp.FixtureData(T, data.point_index, data.points),
                                      sp.FixtureOptions(sigma=sigma_touch, length_unit="m"))
    return res.x, res, fixture.answer(solve(fixture))


@dataclass(frozen=True)
class CombinedCase:
    """One seed of the combined study (the executor's payload); its numbers come from the seed's own streams."""
    seed: int
    n_rows: int = 30
    noise_pos_m: float = 1e-4
    noise_touch_m: float = 1e-4


def run_combined(task: CombinedCase, _rng=None) -> list[dict]:
    """Combined and two-step estimates of one seed: tool pose errors at 50 held-out configurations."""
    from kinecal.problems import simulate

    seed, noise_pos_m, noise_touch_m = task.seed, task.noise_pos_m, task.noise_touch_m
    case = simulate_combined(seed, n_rows=task.n_rows, noise_pos_m=noise_pos_m, noise_touch_m=noise_touch_m)
    chain = case["chain"]
    Qh = simulate.random_configurations(chain, 50, np.random.default_rng(1000 + seed))
    t0 = time.perf_counter()
    ec = solve_combined(case, sigma_pos=max(noise_pos_m, 1e-6), sigma_touch=max(noise_touch_m, 1e-6))
    tc = time.perf_counter() - t0
    t0 = time.perf_counter()
    p2, arm, e2 = solve_two_step(case, sigma_pos=max(noise_pos_m, 1e-6), sigma_touch=max(noise_touch_m, 1e-6))
    t2 = time.perf_counter() - t0
    out = []
    for name, (p, X, sT, ok, dt) in {
            "combined": (ec.params, ec.X, ec.sT_o, ec.solution.success, tc),
            "two_step": (p2, e2.X, e2.sT_o, arm.success and e2.solution.success, t2)}.items():
        err = tool_pose_errors(chain, Qh, p, sT, case["p_true"], case["sT_o"])
        out.append({"seed": seed, "method": name, "success": bool(ok), "time_s": dt,
                    "tool_pos_rms_mm": err["pos_rms_mm"], "tool_rot_rms_deg": err["rot_rms_deg"],
                    "X_error_mm": float(np.linalg.norm(X - case["X"])) * 1e3,
                    "sTo_pos_error_mm": float(np.linalg.norm(sT[:3, 3] - case["sT_o"][:3, 3])) * 1e3,
                    "sTo_rot_error_deg": split_error(sT, case["sT_o"])[0]})
    return out


def combined_study(seeds, n_rows=30, noise_pos_m=1e-4, noise_touch_m=1e-4, log=print, executor="serial"):
    """Per seed and method (combined, two_step): tool pose errors; the seeds run on `executor`."""
    df = map_tasks(executor, run_combined, [CombinedCase(s, n_rows, noise_pos_m, noise_touch_m) for s in seeds],
                   "single_point: combined seeds", chunk_size=1)
    for seed in seeds:
        c, t = (df[(df["seed"] == seed) & (df["method"] == m)].iloc[0] for m in ("combined", "two_step"))
        log(f"  combined seed {seed}: tool pos rms combined {c['tool_pos_rms_mm']:.4f} mm, two-step "
            f"{t['tool_pos_rms_mm']:.4f} mm; rot {c['tool_rot_rms_deg']:.4f} / {t['tool_rot_rms_deg']:.4f} deg")
    return df


# ---------------------------------------------------------------------------------------------- main
def main(out_dir, quick=False, executor="serial"):
    """The study; its Monte Carlo runs and seeds go to `executor` (spec string, Executor or dask Client: the same
    numbers on every one, each run's touches drawn here from the study's seeded streams)."""
    from .executor import make_executor

    ex = make_executor(executor)  # one pool for the three batches
    try:
        return _main(out_dir, quick, ex)
    finally:
        if ex is not executor:
            ex.close()


def _main(out_dir, quick, executor):
    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    print("002 section 2.5: single point sensor + orientation fixture")
    T88 = report_touches(10.0)
    summary = {"units": UNITS_NOTE, "noise": NOISE, "quick": bool(quick),
               "eq88_rebuilt": [T.tolist() for T in T88],
               "method_notes": {
                   "four_touch": "002 eq 80-81 as SEED-NOTES reads them, scipy root hybr from X = 0, maxfev 1000, "
                                 "last estimate kept when not converged; sT_o = [n, o, n x o, p] (not re-orthonormalised)",
                   "least_squares": "single_point_fixture (NlpSolver / Ipopt), sT_o = [Exp(w) R0 | t]; touches 5.. "
                                    "touch S0..S3 in turn with orientations drawn per run (axis uniform on the cap "
                                    f"z >= 0.3 of the sphere, angle uniform in +-{EXTRA_SPREAD_DEG:g} deg), same noise",
                   "seeds": "tables 1-3 all use seed 0 (the report says tables 1 and 3 used the same random "
                            "numbers; table 2's first 100 runs are table 1's)"}}
    frames = []
    tables = monte_carlo_batch([dict(spacing=spacing, n_runs=min(n, 20) if quick else n, seed=0)
                                for n, spacing in TABLES.values()], executor, "single_point: table runs")
    for key, df in zip(TABLES, tables):
        df.insert(0, "table", key)
        frames.append(df)
        s = table_summary(df)
        s["reported"] = dict(zip(("input_mean", "input_sd", "result_mean", "result_sd"), REPORTED[key]))
        s["result_mean_z_vs_report"] = (s["result_mean"] - REPORTED[key][2]) / s["result_mean_standard_error"]
        summary[key] = s
    import pandas as pd

    pd.concat(frames).to_csv(os.path.join(out_dir, "single_point_tables.csv"), index=False)
    print(f"{'table':8s} {'n':>5s} {'in mean':>8s} {'in sd':>7s} {'res mean':>9s} {'res sd':>7s}  report "
          f"(in, res)        LS4    LS8    LS16   LS32 (mean)")
    for key in TABLES:
        s, r = summary[key], REPORTED[key]
        ls = s["least_squares"]
        print(f"{key:8s} {s['n_runs']:5d} {s['input_mean']:8.3f} {s['input_sd']:7.3f} {s['result_mean']:9.3f} "
              f"{s['result_sd']:7.3f}  {r[0]:.3f}/{r[1]:.3f} {r[2]:.3f}/{r[3]:.3f}  "
              + " ".join(f"{ls[f'{n}_touches']['result_mean']:.3f}" for n in LS_SIZES))

    n_design = 6 if quick else 200
    dd = design_sweep(n_design, spacings=(5.0, 10.0, 20.0) if quick else SPACINGS,
                      spreads=(10.0, 50.0) if quick else SPREADS, executor=executor)
    dd.to_csv(os.path.join(out_dir, "single_point_design.csv"), index=False)
    summary["design"] = dd.to_dict(orient="records")
    summary["design_figure"] = design_figure(dd, out_dir, n_design)
    summary["design_advice"] = design_advice(dd)
    print(dd[["sweep", "spacing_in", "spread_deg", "root_error_median", "ls4_error_median", "ls16_error_median",
              "ls16_rot_deg_median", "ls16_pos_in_median"]].to_string(index=False, float_format="%.4f"))
    print("advice:", summary["design_advice"])

    cdf = combined_study([0] if quick else [0, 1, 2, 3, 4], n_rows=20 if quick else 30, executor=executor)
    cdf.to_csv(os.path.join(out_dir, "single_point_combined.csv"), index=False)
    summary["combined"] = {"per_seed": cdf.to_dict(orient="records"),
                           "mean": cdf.groupby("method")[["tool_pos_rms_mm", "tool_rot_rms_deg", "X_error_mm",
                                                          "time_s"]].mean().to_dict(orient="index"),
                           "setup": "UR5 DH, sensor point 5 cm past the flange, position noise 0.1 mm per "
                                    "coordinate, touch noise 0.1 mm, 4 fixture points 0.1 m apart touched twice, "
                                    "+-25 deg approach spread; held-out: 50 random configurations"}
    summary["elapsed_s"] = time.perf_counter() - t0
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=1, default=float)
    print(f"wrote {out_dir}/summary.json ({summary['elapsed_s']:.1f} s)")
    return summary


def design_advice(dd):
    a = dd[dd.sweep == "spacing"].sort_values("spacing_in")
    b = dd[dd.sweep == "spread"].sort_values("spread_deg")
    lo, hi = a.iloc[0], a.iloc[-1]
    ratio_rot = lo["ls16_rot_deg_median"] / hi["ls16_rot_deg_median"]
    ratio_spacing = hi["spacing_in"] / lo["spacing_in"]
    blo, bhi = b.iloc[0], b.iloc[-1]
    return (f"Spacing: from {lo['spacing_in']:g} to {hi['spacing_in']:g} in the median rotation error of sT_o "
            f"(LS, 16 touches) falls {ratio_rot:.1f}x ({lo['ls16_rot_deg_median']:.3f} -> "
            f"{hi['ls16_rot_deg_median']:.3f} deg; spacing ratio {ratio_spacing:g}x), while the fixture-origin error "
            f"moves {lo['ls16_pos_in_median']:.3f} -> {hi['ls16_pos_in_median']:.3f} in; the report's 1-norm "
            f"(root solve) goes {lo['root_error_median']:.3f} -> {hi['root_error_median']:.3f}. "
            f"Approach spread: from +-{blo['spread_deg']:g} to +-{bhi['spread_deg']:g} deg the 16-touch error goes "
            f"{blo['ls16_error_median']:.3f} -> {bhi['ls16_error_median']:.3f} (origin "
            f"{blo['ls16_pos_in_median']:.3f} -> {bhi['ls16_pos_in_median']:.3f} in) and the 4-touch root solve "
            f"{blo['root_error_median']:.3f} -> {bhi['root_error_median']:.3f}. Advice: make the fixture as wide as "
            f"the workspace allows (the rotation error scales like 1/spacing), approach each point from orientations "
            f"spread over several tens of degrees (the origin error, which dominates the 1-norm, is set by the "
            f"spread, not by the spacing), and take more than four touches with least squares. The report's "
            f"four-touch root solve did not converge in {int(b['root_not_converged'].sum())} of "
            f"{int(b['n_runs'].sum())} runs with random approach orientations "
            f"({int(a['root_not_converged'].sum())} of {int(a['n_runs'].sum())} with the report's orientations): "
            f"its means there are dominated by a few divergent runs, hence medians in the figure.")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "kinecal-out/single_point",
         executor=sys.argv[2] if len(sys.argv) > 2 else "serial")
