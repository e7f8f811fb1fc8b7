"""Study: does the default method for measured data hold on data nobody tuned it on?

The default of ``kinecal calibrate --data`` (per-axis rotation noise levels, the Cauchy loss, prior widths on
lengths and angles chosen by nested cross-validation, "frames only" among the candidates) was adopted after looking
at the two bundled real data sets. Here it meets simulated data it has never seen: a UR5 (example-robot-data),
placement model, every parameter perturbed by normal errors, small (sd 0.1 mm on lengths, 0.01 deg on angles) or
large (20 mm, 7 deg), 12 or 60 rows, position or pose data, measurement noise sd 0.02 mm per position component and
0.002 deg per rotation axis, seeds 0..S-1.

Each case is written as a measurement table and calibrated through ``calibrate(data=...)`` exactly as the CLI does,
with 5-fold CV (row i in fold i mod 5). Compared on the same folds:
  - frames only (the CV column of the default run: the joints at nominal);
  - plain least squares (``prior='none', loss='l2'``);
  - every fixed width s on PRIOR_LADDER (s mm on lengths and s mrad on angles, the default's loss): the best one is
    the "best fixed width in hindsight", chosen on the outer held-out rows (which no real user can do).
CV error of a method = sqrt(mean over held-out rows of |p_err|^2 / (3 sig_p^2)) for position data and
sqrt(mean(|p_err|^2 / (3 sig_p^2) + |r_err|^2 / (3 sig_r^2)) / 2) for pose data (1 = the noise level; sig_* the
simulation's noise). The claim: the default's CV error is within 5 % of the best of the three in every case.
Also reported: position [mm] and rotation [deg] CV RMS, the prior chosen by each outer fold, the run time.

On a dozen rows the CV error is a noisy yardstick: each outer fold holds two or three rows, and the best fixed width
"in hindsight" is the minimum of 13 such noisy scores, chosen on the very rows it is scored on (biased low). The data
are simulated, so each method is also measured against the truth that generated them: the model error of a method =
sqrt(mean over the K fold models and PROBE_POSES fresh random poses of |p_model - p_true|^2 / (3 sig_p^2)) (pose data:
with the rotation term, as above); noise-free, so 0 = the true robot (the CV error's square is about this one's
square plus 1, the held-out rows' own noise). Each method's value uses the very fold models its CV error scored:
the hindsight width is still the one chosen by CV error; "truth_oracle_width" is the width best by model error.

How far the 5 % bar is within reach on a dozen rows (issue 16; summary.json "yardstick", one line per row count):
  - ratio_sd, ratio_lo/hi: sd and 95 % interval of the default / best-alternative CV-error ratio over BOOTSTRAP
    paired resamples of the held-out rows (the same rows for both methods);
  - oracle_width_ratio: the CV-error ratio of the fixed width best against the truth (an oracle no rule has);
  - fresh (full run, 12 rows): the widths the default's nested CV chooses on FRESH_SETS fresh, independent 12-row
    sets of the same robot (same truth, new poses and noise), scored on this case's folds: does a width chosen on
    a dozen rows carry over to other rows of the same robot?
Two variants of the nested choice, measured and not adopted (per case in cases.json):
  (a) parsimony toward frames only: keep the joint calibration of an outer fold only if the nested choice's mean
      per-row gain over frames only on the inner held-out rows exceeds c = 1 or 2 standard errors of that paired
      mean (result.json: prior.gain_over_frames_only), else frames only ("parsimony_1se", "parsimony_2se");
  (b) full run, 12 rows: the two widths by type-II maximum likelihood (log_evidence: Laplace evidence of the
      Gaussian fit, the common noise scale profiled out) in every outer fold ("evidence").

    python -m kinecal.studies.default_method [OUT_DIR]        kinecal study default_method [--quick]
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time

import numpy as np

NOISE_MM, NOISE_DEG = 0.02, 0.002
ERRORS = {"small": (0.1, 0.01), "large": (20.0, 7.0)}  # sd of the placement errors: mm on lengths, deg on angles
ROW_COUNTS = (12, 60)
KINDS = ("position", "pose")
QUICK_CASES = ((12, "pose"),)
BAR = 1.05  # the default's CV error within 5 % of the best alternative
K = 5
PROBE_POSES = 400  # fresh random poses at which the fold models are compared with the truth
BOOTSTRAP = 2000  # paired resamples of the held-out rows for the spread of a CV-error ratio
PARSIMONY_SE = (1.0, 2.0)  # variant (a): the paired gain over frames only must exceed c standard errors
FRESH_SETS = 2  # full run, 12-row cases: fresh 12-row sets of the same robot whose nested choice is tried


def cv_error(cv_rows, kind, column) -> float:
    """Normalised pooled CV error of one method (see the module docstring)."""
    p2 = np.mean(np.square(cv_rows[f"pos_mm_{column}"].to_numpy())) / (3 * NOISE_MM ** 2)
    if kind == "position":
        return float(np.sqrt(p2))
    r2 = np.mean(np.square(cv_rows[f"rot_deg_{column}"].to_numpy())) / (3 * NOISE_DEG ** 2)
    return float(np.sqrt((p2 + r2) / 2))


def row_errors(cv_rows, kind, column) -> np.ndarray:
    """Per held-out row, the normalised squared error whose mean is cv_error's square."""
    p2 = np.square(cv_rows[f"pos_mm_{column}"].to_numpy()) / (3 * NOISE_MM ** 2)
    if kind == "position":
        return p2
    return (p2 + np.square(cv_rows[f"rot_deg_{column}"].to_numpy()) / (3 * NOISE_DEG ** 2)) / 2


def ratio_spread(a, b, seed) -> tuple:
    """(sd, 2.5 %, 97.5 %) of sqrt(mean a / mean b) over BOOTSTRAP paired resamples of the held-out rows: how much
    the CV-error ratio of two methods (per-row squared errors a, b on the same rows) moves with the rows drawn."""
    i = np.random.default_rng(seed).integers(0, len(a), size=(BOOTSTRAP, len(a)))
    r = np.sqrt(a[i].mean(axis=1) / b[i].mean(axis=1))
    return float(r.std()), float(np.percentile(r, 2.5)), float(np.percentile(r, 97.5))


def fresh_set_widths(chain, truth, kind, seed, work, j=0):
    """The prior the default's nested CV chooses on a fresh, independent set of 12 rows of the same robot (same
    truth, new poses and noise: seed [20000 + seed, j]): prior JSON (sd_mm, sd_deg or frames_only)."""
    from kinecal.problems import simulate
    from kinecal.problems.measurements import frame_from_rows, write_table

    from .calibration import calibrate

    rng = np.random.default_rng([20_000 + seed, j])
    Q = simulate.random_configurations(chain, 12, rng)
    rows = simulate.measure(chain, Q, truth, kind, NOISE_MM * 1e-3, np.radians(NOISE_DEG), rng)
    path = os.path.join(work, f"fresh_{kind}_{seed}_{j}.csv")
    write_table(frame_from_rows(rows, chain.skeleton.joint_names), path)
    return calibrate(robot="ur5", data=path, measure=kind, log=lambda *a, **kw: None).result["prior"]


def log_evidence(cal, rows, frames, sd_m, sd_rad, start=None):
    """(log marginal likelihood up to a width-independent constant, MAP x as {name: value}) of the prior widths
    (sd_m [m] on lengths, sd_rad [rad] on angles; None: the frames-only model, joints at nominal) on `rows`, for
    variant (b). Laplace approximation at the MAP x of the Gaussian (l2) fit, r the whitened residuals (noise
    levels frames.noise), J their Jacobian over the free parameters, P = diag(p_j) the prior precisions (frames
    flat: their constant is common to every candidate), Q = |r|^2 + sum p_j (x_j - m_j)^2:
        log Z(a) = -Q / (2 a^2) - log det(J'J + P) / 2 + sum log p_j / 2 - (N - n_flat) log a,
    for noise levels a * sig and widths a * sd (the same MAP); a is profiled out in closed form,
    a^2 = Q / (N - n_flat) (N measured components, n_flat free parameters without prior):
        log Z = -log det(J'J + P) / 2 + sum log p_j / 2 - (N - n_flat) (1 + log(Q / (N - n_flat))) / 2.
    The noise levels of a dozen rows are only an upper bound (fewer components than parameters): profiling the
    common scale lets the evidence weigh noise against joint errors instead of taking that bound."""
    from kinecal.problems import parse_loss
    from kinecal.solvers.methods import GaussNewton, least_squares_backend
    from kinecal.solvers.robust import robust_gn_estimate

    fr, (sig_m, sig_r) = frames.solution, frames.noise
    kw = dict(sigma_pos_m=sig_m, sigma_rot_rad=sig_r)
    if sd_m is None:
        problem = cal.spec(rows, free=cal.frame_names, fix=cal.cfg.fix, x0=fr.estimates, **kw)
    else:
        x0 = start if start is not None else (frames.start if frames.start is not None else fr.estimates)
        problem = cal.spec(rows, x0=x0, prior_sd_m=sd_m, prior_sd_rad=sd_rad, **kw)
    problem = problem.with_loss(parse_loss("l2"))
    gn = GaussNewton()
    be = least_squares_backend(problem, gn.chunk, gn.compile)
    x, ok, _ = robust_gn_estimate(be, problem, gn.robust_rounds, 1e-2)
    if not ok:
        return -np.inf, None
    r, J = be.jacobian(problem, x)
    free = np.asarray(problem.free, bool)
    prec, mean = problem.prior_precision()
    prec, dx = prec[free], (x - mean)[free]
    sign, logdet = np.linalg.slogdet(J[:, free].T @ J[:, free] + np.diag(prec))
    if sign <= 0:
        return -np.inf, None
    pri = prec > 0
    Q = float(np.sum(r ** 2)) + float(np.sum(prec * dx ** 2))
    dof = max(np.count_nonzero(problem.w) - int(np.count_nonzero(~pri)), 1)
    lz = -0.5 * logdet + 0.5 * float(np.sum(np.log(prec[pri]))) - 0.5 * dof * (1 + np.log(Q / dof))
    return lz, {n: float(v) for n, v in zip(problem.x_names, x)}


def evidence_choice(cal, rows, frames):
    """Variant (b): the widths (L mm, A mrad) on PRIOR_LADDER x PRIOR_LADDER of largest log_evidence, or
    FRAMES_ONLY when the frames-only model's is at least as large."""
    from .calibration import FRAMES_ONLY, PRIOR_LADDER

    best, best_lz = None, -np.inf
    for L in PRIOR_LADDER:
        start = None  # along A, each fit starts where its neighbour ended
        for A in PRIOR_LADDER:
            lz, x = log_evidence(cal, rows, frames, L * 1e-3, A * 1e-3, start)
            start = x if x is not None else start
            if lz > best_lz:
                best, best_lz = (L * 1e-3, A * 1e-3), lz
    return FRAMES_ONLY if log_evidence(cal, rows, frames, None, None)[0] >= best_lz else best


def evidence_cv(calibration, k):
    """The outer K-fold CV of variant (b) (row i in fold i mod k, as the default's): per fold the evidence's
    widths on its training rows, the default's fit with them. (per-row errors table as cv_rows, fold models)."""
    import pandas as pd

    from .calibration import Calibrator, errors

    rows = calibration.train
    cal = Calibrator(calibration.chain, rows.kind, calibration.options, log=lambda *a, **kw: None)
    idx = np.arange(len(rows))
    out, models = [], []
    for f in range(k):
        tr, va = rows.subset(idx[idx % k != f]), rows.subset(idx[idx % k == f])
        frames = cal.fold_frames(tr)
        _, res, _ = cal.fit(tr, evidence_choice(cal, tr, frames), frames=frames)
        p, r = errors(cal.chain, res.x, va)
        out.append(pd.DataFrame({"pos_mm_calibrated": p * 1e3, "rot_deg_calibrated": np.degrees(r)
                                 if rows.kind == "pose" else np.nan}))
        models.append(np.array(res.x, float))
    return pd.concat(out, ignore_index=True), models


def _rms(cv_rows, column, what):
    v = cv_rows[f"{what}_{column}"].to_numpy()
    return float(np.sqrt(np.nanmean(np.square(v)))) if np.isfinite(v).any() else None


def model_error(chain, fold_x, truth, kind, seed) -> float:
    """Model error of a method's fold models against the truth (module docstring), at PROBE_POSES fresh poses."""
    from kinecal.models import transforms as tf
    from kinecal.problems import simulate

    Q = simulate.random_configurations(chain, PROBE_POSES, np.random.default_rng(10_000 + seed))
    T0 = chain.fk_many(Q, truth)
    p2, r2 = [], []
    for x in fold_x:
        T = chain.fk_many(Q, np.asarray(x, float))
        p2.append(np.mean(np.sum((T[:, :3, 3] - T0[:, :3, 3]) ** 2, axis=1)) / (3 * (NOISE_MM * 1e-3) ** 2))
        if kind == "pose":  # angle of R_true^T R_model, every pose
            r2.append(np.mean([np.sum(tf.rotation_log(T0[i, :3, :3].T @ T[i, :3, :3]) ** 2) for i in range(len(Q))])
                      / (3 * np.radians(NOISE_DEG) ** 2))
    p2 = float(np.mean(p2))
    return float(np.sqrt(p2)) if kind == "position" else float(np.sqrt((p2 + float(np.mean(r2))) / 2))


def frames_only_fold_models(calibration, k) -> list:
    """The frames-only fit of each outer fold's training rows (row i in fold i mod k, as the CV), every parameter."""
    from .calibration import Calibrator

    rows, cal = calibration.train, Calibrator(calibration.chain, calibration.train.kind, calibration.options,
                                              log=lambda *a, **kw: None)
    idx = np.arange(len(rows))
    return [np.array(cal.frames_and_noise(rows.subset(idx[idx % k != f])).solution.x, float) for f in range(k)]


def simulate_table(errors, n_rows, kind, seed, path):
    """The measurement table of one case (UR5 joint columns, x y z [roll pitch yaw] or x1 y1 z1), written to path."""
    from kinecal.models import load_robot
    from kinecal.problems import simulate
    from kinecal.problems.measurements import frame_from_rows, write_table

    chain = load_robot("ur5")
    rng = np.random.default_rng(seed)
    Q = simulate.random_configurations(chain, n_rows, rng)
    truth = simulate.perturbed_parameters(chain, errors[0] * 1e-3, np.radians(errors[1]), rng)
    rows = simulate.measure(chain, Q, truth, kind, NOISE_MM * 1e-3, np.radians(NOISE_DEG), rng)
    write_table(frame_from_rows(rows, chain.skeleton.joint_names), path)
    return truth


def run_case(size, n_rows, kind, seed, work, widths, fresh=0, evidence=False):
    """Every method on one case; returns a record. fresh: how many fresh 12-row sets of the same robot to choose a
    width on (fresh_set_widths), each choice then scored on this case's folds; evidence: variant (b) too."""
    from .calibration import SolveFailed, calibrate, prior_text

    path = os.path.join(work, f"{size}_{n_rows}_{kind}_{seed}.csv")
    truth = simulate_table(ERRORS[size], n_rows, kind, seed, path)
    common = dict(robot="ur5", data=path, measure=kind, cv=K)
    t0 = time.perf_counter()
    default = calibrate(**common)
    t_default = time.perf_counter() - t0
    cvr = default.cv_rows
    rec = {"errors": size, "rows": n_rows, "kind": kind, "seed": seed,
           "default": cv_error(cvr, kind, "calibrated"), "frames_only": cv_error(cvr, kind, "frames_only"),
           "default_pos_mm": _rms(cvr, "calibrated", "pos_mm"), "default_rot_deg": _rms(cvr, "calibrated", "rot_deg"),
           "frames_only_pos_mm": _rms(cvr, "frames_only", "pos_mm"),
           "default_priors": [prior_text(_choice(f["prior"])) for f in default.result["cv_folds"]],
           "default_s": t_default}
    chain = default.chain

    def truth_error(calibration):
        return model_error(chain, calibration.cv_parameters.to_numpy(), truth, kind, seed)

    frames_models = frames_only_fold_models(default, K)
    truth_of = {"default": truth_error(default), "frames only": model_error(chain, frames_models, truth, kind, seed)}
    from kinecal.problems import DataError
    from kinecal.solvers.diagnostics import IdentifiabilityError

    try:
        plain_cal = calibrate(**common, prior="none", loss="l2")
        plain = plain_cal.cv_rows
        rows_of = {"plain least squares": row_errors(plain, kind, "calibrated")}
        rec["plain_ls"] = cv_error(plain, kind, "calibrated")
        rec["plain_ls_pos_mm"] = _rms(plain, "calibrated", "pos_mm")
        truth_of["plain least squares"] = truth_error(plain_cal)
    except (DataError, IdentifiabilityError, SolveFailed) as e:  # refused (fewer measured components than
        # parameters) or not converged: plain least squares has no answer
        rec["plain_ls"], rec["plain_ls_pos_mm"], rec["plain_ls_refused"] = None, None, str(e)
        rows_of = {}
    rows_of["frames only"] = row_errors(cvr, kind, "frames_only")
    fixed, fixed_truth, failed, fixed_rows = {}, {}, [], {}
    for s in widths:
        try:
            c = calibrate(**common, prior_mm=s, prior_deg=float(np.degrees(s * 1e-3)))
            fixed[s], fixed_truth[s] = cv_error(c.cv_rows, kind, "calibrated"), truth_error(c)
            fixed_rows[s] = row_errors(c.cv_rows, kind, "calibrated")
        except SolveFailed:  # a width whose fit does not converge is no alternative a user would keep
            failed.append(s)
    rec["fixed_failed"] = failed
    best_s = min(fixed, key=fixed.get)
    rec.update({"best_fixed": fixed[best_s], "best_fixed_width": best_s,
                "fixed": {f"{s:g}": v for s, v in fixed.items()}})
    alternatives = {"frames only": rec["frames_only"], "plain least squares": rec["plain_ls"],
                    f"fixed {best_s:g} mm|mrad (hindsight)": rec["best_fixed"]}
    alternatives = {k: v for k, v in alternatives.items() if v is not None}
    rec["best_alternative"] = min(alternatives, key=alternatives.get)
    rec["ratio"] = rec["default"] / alternatives[rec["best_alternative"]]
    rec["within_bar"] = bool(rec["ratio"] <= BAR)
    # how noisy the yardstick is: the ratio's spread over resamples of the held-out rows (paired)
    rows_of[f"fixed {best_s:g} mm|mrad (hindsight)"] = fixed_rows[best_s]
    rec["ratio_sd"], rec["ratio_lo"], rec["ratio_hi"] = ratio_spread(
        row_errors(cvr, kind, "calibrated"), rows_of[rec["best_alternative"]], [seed, n_rows, 16])
    # against the truth: the same methods' fold models (the hindsight width as chosen by CV error)
    truth_of[f"fixed {best_s:g} mm|mrad (hindsight)"] = fixed_truth[best_s]
    rec["truth"] = truth_of
    rec["truth_oracle_width"] = min(fixed_truth, key=fixed_truth.get)
    rec["truth_oracle"] = fixed_truth[rec["truth_oracle_width"]]
    rec["fixed_truth"] = {f"{s:g}": v for s, v in fixed_truth.items()}
    rec["default_truth"] = truth_of["default"]
    others = {k: v for k, v in truth_of.items() if k != "default"}
    rec["truth_best_alternative"] = min(others, key=others.get)
    rec["truth_ratio"] = truth_of["default"] / others[rec["truth_best_alternative"]]
    rec["truth_within_bar"] = bool(rec["truth_ratio"] <= BAR)
    # the width best against the truth (an oracle no rule has), scored by CV error: the bar's reach on these rows
    rec["oracle_width_ratio"] = fixed[rec["truth_oracle_width"]] / alternatives[rec["best_alternative"]]
    # variant (a): frames only unless the nested choice's per-row gain over it exceeds c standard errors
    folds = default.result["cv_folds"]
    rec["paired_t"] = [None if f.get("prior_gain_over_frames_only") is None else
                       f["prior_gain_over_frames_only"]["mean"] / f["prior_gain_over_frames_only"]["se"]
                       for f in folds]
    best_cv, best_truth = alternatives[rec["best_alternative"]], others[rec["truth_best_alternative"]]
    for c in PARSIMONY_SE:
        switch = [i for i, (f, t) in enumerate(zip(folds, rec["paired_t"]))
                  if not f["prior"].get("frames_only") and t is not None and t <= c]
        v = cvr.copy()
        m = v.fold.isin(switch)
        v.loc[m, "pos_mm_calibrated"], v.loc[m, "rot_deg_calibrated"] = (v.loc[m, "pos_mm_frames_only"],
                                                                          v.loc[m, "rot_deg_frames_only"])
        models = [frames_models[i] if i in switch else x for i, x in enumerate(default.cv_parameters.to_numpy())]
        rec[f"parsimony_{c:g}se"] = {"folds_switched": len(switch), "ratio": cv_error(v, kind, "calibrated") / best_cv,
                                     "truth_ratio": model_error(chain, models, truth, kind, seed) / best_truth}
    if evidence:  # variant (b): the widths by type-II maximum likelihood in every outer fold
        ev_rows, ev_models = evidence_cv(default, K)
        rec["evidence"] = {"ratio": cv_error(ev_rows, kind, "calibrated") / best_cv,
                           "truth_ratio": model_error(chain, ev_models, truth, kind, seed) / best_truth}
    rec["fresh"] = []
    for j in range(fresh):  # a rule that saw a fresh, independent 12-row set of the same robot, never these rows
        p = fresh_set_widths(chain, truth, kind, seed, work, j)
        if p.get("frames_only"):
            cv, te, text = rec["frames_only"], truth_of["frames only"], "frames only"
        else:
            text = f"{p['sd_mm']:.3g} mm, {np.radians(p['sd_deg']) * 1e3:.3g} mrad"
            try:
                c = calibrate(**common, prior_mm=p["sd_mm"], prior_deg=p["sd_deg"])
            except SolveFailed:
                rec["fresh"].append({"width": text, "ratio": None, "truth_ratio": None})
                continue
            cv, te = cv_error(c.cv_rows, kind, "calibrated"), truth_error(c)
        rec["fresh"].append({"width": text, "ratio": cv / alternatives[rec["best_alternative"]],
                             "truth_ratio": te / others[rec["truth_best_alternative"]]})
    return rec


def _choice(prior_json):
    from .calibration import FRAMES_ONLY

    if prior_json.get("frames_only"):
        return FRAMES_ONLY
    if prior_json.get("sd_mm") is None:
        return None
    return prior_json["sd_mm"] * 1e-3, np.radians(prior_json["sd_deg"])


def plot(records, out_dir, n_seeds) -> list:
    """The figure: every method's CV error per case (top); the default's ratio to the best alternative by CV error
    and by model error against the truth, with the 5 % bar (bottom)."""
    from .style import plt, save

    p = plt()
    fig, (ax, ax2) = p.subplots(2, 1, figsize=(7.5, 6.4), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    labels = [f"{r['errors']}\n{r['rows']} {r['kind'][:3]}\ns{r['seed']}" for r in records]
    x = np.arange(len(records))
    for name, key, mk in (("default", "default", "o"), ("frames only", "frames_only", "s"),
                          ("plain least squares", "plain_ls", "^"), ("best fixed width (hindsight)", "best_fixed", "x")):
        ax.semilogy(x, [np.nan if r[key] is None else r[key] for r in records], mk, label=name, ms=5)
    ax.set_ylabel("CV error / noise level")
    ax.set_title(f"UR5 placement, simulated: default vs alternatives ({n_seeds} seed(s))")
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.01), frameon=False)
    ax2.plot(x, [r["ratio"] for r in records], "o", label="by CV error", ms=5)
    ax2.plot(x, [r["truth_ratio"] for r in records], "D", mfc="none", label="by model error vs truth", ms=5)
    ax2.axhline(BAR, color="0.4", ls="--", lw=1)
    ax2.axhline(1.0, color="0.7", lw=0.8)
    ax2.set_ylabel("default / best alternative")
    ax2.set_xticks(x, labels, fontsize=6)
    ax2.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return save(fig, os.path.join(out_dir, "default_method"))


def main(out_dir, quick=False, log=None):
    log = log or (lambda m: print(m, flush=True))
    import pandas as pd

    from .calibration import PRIOR_LADDER
    from .progress import Progress

    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    seeds = range(1) if quick else range(3)
    widths = PRIOR_LADDER[::2] if quick else PRIOR_LADDER  # quick: every other width (0.001, 0.01, ..., 1000)
    cases = [(e, n, k, s) for s in seeds for e in ERRORS for n in ROW_COUNTS for k in KINDS]
    if quick:  # two of the eight: both error sizes on 12 pose rows (the full run takes minutes per case)
        cases = [c for c in cases if (c[1], c[2]) in QUICK_CASES]
    records = []
    with tempfile.TemporaryDirectory() as work, Progress(len(cases), "default_method: cases") as bar:
        for case in cases:
            small = not quick and case[1] == 12  # the variants' and the yardstick's extra fits: 12 rows, full run
            records.append(run_case(*case, work, widths, fresh=FRESH_SETS if small else 0, evidence=small))
            r = records[-1]
            bar.step(note=f"{r['errors']} {r['rows']} {r['kind']}: {r['ratio']:.3f}")
            if not bar.enabled:  # a log file or CI: one line per case instead of the counter
                log(f"  {r['errors']:5s} errors, {r['rows']:2d} {r['kind']:8s} rows, seed {r['seed']}: default "
                    f"{r['default']:.4g}, best alternative {r['best_alternative']} -> ratio {r['ratio']:.3f}")
    df = pd.DataFrame([{k: v for k, v in r.items() if k not in ("fixed", "default_priors", "truth", "fixed_truth",
                                                                 "fresh", "paired_t", "evidence") and
                        not k.startswith("parsimony")} for r in records])
    df.to_csv(os.path.join(out_dir, "default_method.csv"), index=False)
    with open(os.path.join(out_dir, "cases.json"), "w") as f:
        json.dump(records, f, indent=1)
    figs = plot(records, out_dir, len(seeds))
    worst = max(records, key=lambda r: r["ratio"])
    summary = {"cases": len(records), "within_bar": int(sum(r["within_bar"] for r in records)), "bar": BAR,
               "all_within_bar": all(r["within_bar"] for r in records), "worst_ratio": worst["ratio"],
               "worst_case": {k: worst[k] for k in ("errors", "rows", "kind", "seed", "best_alternative")},
               "median_ratio": float(np.median([r["ratio"] for r in records])),
               "truth_within_bar": int(sum(r["truth_within_bar"] for r in records)),
               "worst_truth_ratio": max(r["truth_ratio"] for r in records),
               "probe_poses": PROBE_POSES, "yardstick": yardstick(records),
               "noise": {"pos_mm": NOISE_MM, "rot_deg": NOISE_DEG}, "errors": ERRORS,
               "fixed_widths": list(widths), "table": df.to_dict(orient="records"), "figures": figs, "quick": quick,
               "runtime_s": time.perf_counter() - t0}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    cols = ["errors", "rows", "kind", "seed", "default", "frames_only", "plain_ls", "best_fixed", "best_fixed_width",
            "ratio", "within_bar", "default_truth", "truth_ratio", "truth_within_bar"]
    print(df[cols].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print(f"default within {100 * (BAR - 1):.0f} % of the best alternative in {summary['within_bar']}/{len(records)} "
          f"cases; worst ratio {worst['ratio']:.3f} ({worst['errors']}, {worst['rows']} {worst['kind']} rows, seed "
          f"{worst['seed']}, best: {worst['best_alternative']})")
    print(f"against the truth (fold models at {PROBE_POSES} fresh poses): default within {100 * (BAR - 1):.0f} % of the "
          f"best alternative in {summary['truth_within_bar']}/{len(records)} cases; worst ratio "
          f"{summary['worst_truth_ratio']:.3f}")
    y = summary["yardstick"]
    for n, v in y.items():
        line = (f"{n} rows: the default/best-alternative CV ratio moves by sd {v['median_ratio_sd']:.3f} (median over "
                f"cases) when the held-out rows are resampled; the width best against the truth meets the bar by CV "
                f"error in {v['oracle_width_within_bar']}/{v['cases']} cases")
        for c in PARSIMONY_SE:
            pv = v[f"parsimony_{c:g}se"]
            line += (f"; variant (a) at {c:g} SE: {pv['folds_switched']} folds switched to frames only, within the bar "
                     f"{pv['within_bar']}/{v['cases']} (CV) and {pv['truth_within_bar']}/{v['cases']} (truth), today "
                     f"{v['default_within_bar']} and {v['default_truth_within_bar']}")
        if "evidence" in v:
            line += (f"; variant (b), widths by evidence: {v['evidence']['within_bar']}/{v['evidence']['cases']} (CV), "
                     f"{v['evidence']['truth_within_bar']}/{v['evidence']['cases']} (truth)")
        if v.get("fresh_sets"):
            line += (f"; widths chosen on a fresh {n}-row set of the same robot: within the bar in "
                     f"{v['fresh_within_bar']}/{v['fresh_sets']} (CV) and {v['fresh_truth_within_bar']}/{v['fresh_sets']}"
                     f" (truth), worst {v['fresh_worst_ratio']:.3f}")
        print(line)
    return summary


def yardstick(records) -> dict:
    """Per row count: how noisy the CV-error ratio is (its bootstrap sd), how often the width best against the truth
    meets the bar by CV error, and how the widths chosen on fresh sets of the same robot do (12 rows, full run)."""
    out = {}
    for n in sorted({r["rows"] for r in records}):
        rs = [r for r in records if r["rows"] == n]
        fr = [f for r in rs for f in r.get("fresh", []) if f["ratio"] is not None]
        out[str(n)] = {"cases": len(rs), "median_ratio_sd": float(np.median([r["ratio_sd"] for r in rs])),
                       "max_ratio_sd": float(np.max([r["ratio_sd"] for r in rs])),
                       "oracle_width_within_bar": int(sum(r["oracle_width_ratio"] <= BAR for r in rs)),
                       "fresh_sets": len(fr)}
        for c in PARSIMONY_SE:
            key = f"parsimony_{c:g}se"
            out[str(n)][key] = {"within_bar": int(sum(r[key]["ratio"] <= BAR for r in rs)),
                                "truth_within_bar": int(sum(r[key]["truth_ratio"] <= BAR for r in rs)),
                                "folds_switched": int(sum(r[key]["folds_switched"] for r in rs))}
        ev = [r["evidence"] for r in rs if "evidence" in r]
        if ev:
            out[str(n)]["evidence"] = {"cases": len(ev), "within_bar": int(sum(e["ratio"] <= BAR for e in ev)),
                                       "truth_within_bar": int(sum(e["truth_ratio"] <= BAR for e in ev))}
        out[str(n)].update({"default_within_bar": int(sum(r["within_bar"] for r in rs)),
                            "default_truth_within_bar": int(sum(r["truth_within_bar"] for r in rs)),
                            "min_paired_t": float(min(t for r in rs for t in r["paired_t"] if t is not None))})
        if fr:
            out[str(n)].update({"fresh_within_bar": int(sum(f["ratio"] <= BAR for f in fr)),
                                "fresh_truth_within_bar": int(sum(f["truth_ratio"] <= BAR for f in fr)),
                                "fresh_worst_ratio": float(max(f["ratio"] for f in fr))})
    return out


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join("kinecal-out", "default_method"))
