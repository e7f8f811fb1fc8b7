"""The main job: calibrate a serial robot from simulated or measured data, with held-out and cross-validated errors.

Method (the default is what did best on the real data sets, see README):
  1. frames: closed-form registration of the unknown base and tool frames, then a least-squares fit of the frames
     alone ("frames only");
  2. noise levels of position and rotation estimated from the training residuals (simulation: the given noise);
  3. the calibrated model: every parameter free with a Gaussian prior (MAP) whose width is chosen by nested
     cross-validation inside the training rows (``prior='auto'``), or a given width, or plain least squares with the
     unidentifiable parameters fixed (``prior=None``).
Metrics: pos_rms_mm = sqrt(mean_rows |p_est - p_meas|^2) [mm]; rot_rms_deg the same of the angle of R_meas' R_est.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, replace

import numpy as np

D2R = np.pi / 180
PRIOR_GRID = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0)  # prior sd: s mm on lengths and s mrad on angles


@dataclass(frozen=True)
class CalibrateConfig:
    robot: str = "ur5"
    base_frame: str | None = None
    tool_frame: str | None = None
    model: str = "placement"
    measure: str = "pose"
    data: str | None = None
    markers: tuple = (1,)
    poses: int = 60
    holdout: int = 30
    error_mm: float = 1.0
    error_deg: float = 0.1
    noise_mm: float = 0.02
    noise_deg: float = 0.002
    seed: int = 0
    cv: int = 0
    free: str | None = None
    fix: str | None = None
    prior: str = "default"  # "default" (auto for measured data, none for simulated), "auto", "none", "given"
    prior_mm: float | None = None
    prior_deg: float | None = None
    backend: str = "ipopt"
    out: str = os.path.join("kinecal-out", "calibrate")
    plugin: tuple = ()
    compliance: tuple = ()  # joints with a gravity compliance parameter <joint>.k
    loss: str = "default"  # l2 | huber[:C] | cauchy[:C] | trim:K (C in noise sd); default: cauchy for measured data
    export_urdf: str | None = None  # calibrated URDF out
    export_dh: str | None = None  # calibrated DH table out
    verbose: bool = False  # Ipopt's own log


# -------------------------------------------------------------------------------------------------------------
def errors(chain, x, rows):
    """Per-row position error [m] and rotation angle [rad] (problems.metrics.row_errors)."""
    from kinecal.problems.metrics import row_errors

    return row_errors(chain, x, rows)


def rms_metrics(pos, rot):
    from kinecal.problems.metrics import rms_metrics as rms

    return rms(pos, rot)


class Calibrator:
    """Fits for one chain and measurement kind, sharing one built solver across folds, priors and data sets."""

    def __init__(self, chain, kind, cfg: CalibrateConfig, log=print):
        from kinecal.problems import OpenChainOptions

        self.chain, self.kind, self.cfg, self.log = chain, kind, cfg, log
        self.frame_names = [n for n in chain.params.names if n.split(".")[0] == "base" or n.startswith("tool")]
        from kinecal.problems import parse_loss

        self.base_opts = OpenChainOptions(free=cfg.free, fix=cfg.fix)
        self.loss = parse_loss(("cauchy" if cfg.data else "l2") if cfg.loss == "default" else cfg.loss)
        self.row_weights = None  # of the last robust fit

    def method(self, backend=None, **options):
        """The solver method of a back-end name ('ipopt', 'scipy', 'gn'), with Ipopt's log under --verbose."""
        from kinecal.solvers import GaussNewton, IpoptGaussNewton, ScipyLM

        cls = {"ipopt": IpoptGaussNewton, "scipy": ScipyLM, "gn": GaussNewton}[backend or self.cfg.backend]
        return cls(ipopt_options={"ipopt.print_level": 5} if self.cfg.verbose else None, **options)

    def _solve(self, problem, backend=None, check=True, omega0=None, tol=1e-3, stats=True):
        from kinecal.solvers import solve

        sol = solve(problem.with_loss(self.loss), self.method(backend, check=check, stats=stats, omega0=omega0,
                                                               robust_tol=tol))
        self.row_weights = sol.row_weights
        return sol

    def spec(self, rows, **kw):
        from kinecal.problems import open_chain_ls

        return open_chain_ls(self.chain, rows, replace(self.base_opts, **kw))

    def fit_frames(self, rows, sig_m, sig_r, backend=None):
        from kinecal.problems import register_frames

        x0 = register_frames(self.chain, rows)
        fixed = set(self.chain.params.match(self.cfg.fix)) if self.cfg.fix else set()
        x0 = {k: v for k, v in x0.items() if k not in fixed}  # a frame parameter the user fixed keeps its nominal
        spec = self.spec(rows, free=self.frame_names, fix=self.cfg.fix, x0=x0, sigma_pos_m=sig_m,
                         sigma_rot_rad=sig_r)
        # plain least squares even with a robust loss: it is the reference and the start of the calibrated fit
        # (which frees the frames again); the noise levels taken from it are median-based for robust losses
        from kinecal.solvers import solve

        return solve(spec, self.method(backend))

    def noise_levels(self, res, rows):
        """Noise sd from a fit's residuals (dof-corrected): one for the position components [m] and, for pose
        data, one per rotation axis of the measured frame [rad] (a camera sees rotation about its optical axis
        better than about the other two: weighting each axis by its own noise level helped on the UR10 data)."""
        from kinecal.models import transforms as tf

        dof = max(1.0 - res.free.sum() / max(1, rows.mask.sum()), 0.2)
        pos, _ = errors(self.chain, res.x, rows)
        n_pos = max(1.0, float(np.mean(np.count_nonzero(rows.mask[:, :3], axis=1))))  # measured position axes
        robust = self.loss.kind != "l2"
        # robust losses: scale from medians (outliers must not inflate it); |e| of 3-D normal noise has median
        # 1.538 sd, one normal component 0.6745 sd
        med = {1: 0.6745, 2: 1.1774, 3: 1.5382}.get(int(round(n_pos)), 1.5382)  # median of a chi with n dof
        sm = float(np.median(pos) / med / np.sqrt(dof)) if robust else float(np.sqrt(np.mean(pos ** 2) / n_pos / dof))
        sm = max(sm, 1e-6)
        if rows.kind != "pose":
            return sm, 1.0
        T = self.chain.fk_many(rows.q, res.x)
        Rm = rows.y[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
        rv = np.array([tf.rotation_log(Rm[i].T @ T[i, :3, :3]) for i in range(len(T))])
        if not rows.mask[:, 3:].any():
            return sm, 1.0
        sr = (np.median(np.abs(rv), axis=0) / 0.6745 / np.sqrt(dof)) if robust else np.sqrt(np.mean(rv ** 2, axis=0) / dof)
        sr = np.maximum(sr, 1e-7)
        return sm, tuple(float(v) for v in sr)

    def frames_and_noise(self, rows, sig=None, backend=None):
        """Frames-only fit and the noise levels (estimated from its residuals when `sig` is None)."""
        if sig is None:
            fr = self.fit_frames(rows, 1e-3, 1e-3, backend)
            sig = self.noise_levels(fr, rows)
        return self.fit_frames(rows, *sig, backend), sig

    def fit(self, rows, prior_scale=None, sig=None, frames=None, backend=None, check=True, omega0=None, tol=1e-3,
            stats=True):
        """Frames, then the calibrated model. prior_scale: None (plain LS), s (prior sd s mm and s mrad) or a
        tuple (sd [m], sd [rad]). `frames` = (frames-only Solution, noise levels) when already computed."""
        fr, (sig_m, sig_r) = frames if frames is not None else self.frames_and_noise(rows, sig, backend)
        x0 = fr.estimates
        kw = dict(x0=x0, sigma_pos_m=sig_m, sigma_rot_rad=sig_r)
        if prior_scale is not None:
            sm, sr = prior_scale if isinstance(prior_scale, tuple) else (prior_scale * 1e-3, prior_scale * 1e-3)
            kw.update(prior_sd_m=sm, prior_sd_rad=sr)
        spec = self.spec(rows, **kw)
        res = self._solve(spec, backend, check, omega0, tol, stats)
        return fr, res, (sig_m, sig_r)

    def choose_prior(self, rows, sig, k=5):
        """Prior width by K-fold cross-validation inside `rows` (held-out position + rotation error, each
        normalised by its noise level)."""
        n = len(rows)
        k = min(k, n)
        idx = np.arange(n)
        scores = {}
        scores = {s: 0.0 for s in PRIOR_GRID}
        for f in range(k):
            tr, va = rows.subset(idx[idx % k != f]), rows.subset(idx[idx % k == f])
            frames = self.frames_and_noise(tr, sig, backend="gn")
            omega = None
            for s in PRIOR_GRID:  # inner fits: the plain GN loop on the same NLP (same optimum, less overhead)
                # robust losses: each width starts from the previous width's row weights
                _, res, _ = self.fit(tr, s, frames=frames, backend="gn", check=False, omega0=omega, tol=1e-2,
                                     stats=False)
                omega = self.row_weights
                pos, rot = errors(self.chain, res.x, va)
                scores[s] += np.sum(pos ** 2) / sig[0] ** 2 + (np.nansum(rot ** 2) / np.mean(np.square(sig[1]))
                                                               if rows.kind == "pose" else 0)
        best = min(scores, key=scores.get)
        return best, scores


# -------------------------------------------------------------------------------------------------------------
def load_data(cfg: CalibrateConfig, chain, log=print):
    """(train rows, held-out rows or None, truth or None, simulation info)."""
    from kinecal.problems import simulate, to_arrays
    from kinecal.problems.measurements import parse_measure

    kind, _ = parse_measure(cfg.measure, chain.markers)
    if cfg.data:
        from kinecal.problems.measurements import read_table

        rows = to_arrays(read_table(cfg.data), chain, cfg.measure, cfg.markers, warn=log)
        return rows, None, None
    rng = np.random.default_rng(cfg.seed)
    Q = simulate.random_configurations(chain, cfg.poses + cfg.holdout, rng)
    truth = simulate.perturbed_parameters(chain, cfg.error_mm * 1e-3, cfg.error_deg * D2R, rng)
    rows = simulate.measure(chain, Q, truth, kind, cfg.noise_mm * 1e-3, cfg.noise_deg * D2R, rng)
    if cfg.measure not in ("pose", "position"):
        _, mask = parse_measure(cfg.measure, chain.markers)
        rows = replace(rows, mask=np.tile(mask.astype(float), (len(rows), 1)))
    idx = np.arange(len(rows))
    return rows.subset(idx[: cfg.poses]), (rows.subset(idx[cfg.poses:]) if cfg.holdout else None), truth


def _prior_mode(cfg):
    if cfg.prior_mm is not None or cfg.prior_deg is not None:
        return "given"
    if cfg.prior == "default":
        return "auto" if cfg.data else "none"
    return cfg.prior


def run(cfg: CalibrateConfig, log=print) -> dict:
    """Run one calibration job; writes result.json, parameters.csv, residuals.csv and a figure to cfg.out."""
    from kinecal.models import load_robot

    t_start = time.perf_counter()
    for stale in ("result.json", "covariance.csv"):  # a failed or different rerun must not leave them behind
        if os.path.exists(os.path.join(cfg.out, stale)):
            os.remove(os.path.join(cfg.out, stale))
    for plug in cfg.plugin:
        load_plugin(plug)
    chain = load_robot(cfg.robot, cfg.base_frame, cfg.tool_frame, cfg.model, cfg.markers, cfg.compliance)
    train, hold, truth = load_data(cfg, chain, log)
    kind = train.kind
    cal = Calibrator(chain, kind, cfg, log)
    sim_sig = None if cfg.data else (max(cfg.noise_mm * 1e-3, 1e-6), max(cfg.noise_deg * D2R, 1e-7))
    mode = _prior_mode(cfg)

    def prior_for(rows, sig):
        if mode == "given":
            # sd on lengths [m] and angles [rad]; one flag alone sets both (1 mm <-> 1 mrad)
            sm = cfg.prior_mm * 1e-3 if cfg.prior_mm is not None else np.radians(cfg.prior_deg)
            sr = np.radians(cfg.prior_deg) if cfg.prior_deg is not None else cfg.prior_mm * 1e-3
            return (float(sm), float(sr)), None
        if mode == "auto":
            if sig is None:
                sig = cal.frames_and_noise(rows)[1]
            s, scores = cal.choose_prior(rows, sig)
            return s, scores
        return None, None

    log(f"kinecal calibrate: {chain!r}, {len(train)} training rows"
        + (f", {len(hold)} held-out" if hold is not None else "") + f", {kind} data, prior: {mode}")
    prior_s, prior_scores = prior_for(train, sim_sig)
    fr, res, sig = cal.fit(train, prior_s, sim_sig)
    outliers = [] if cal.row_weights is None else [
        {"row": int(train.index[i]), "weight": float(w)} for i, w in enumerate(cal.row_weights) if w < 0.5]
    if outliers:
        log(f"{len(outliers)} row(s) down-weighted by the {cal.loss} loss: "
            + ", ".join(f"{o['row']} ({o['weight']:.2g})" for o in outliers))
    for w in res.warnings:
        log("warning: " + w)
    metrics = {"train": rms_metrics(*errors(chain, res.x, train)),
               "train_frames_only": rms_metrics(*errors(chain, fr.x, train))}
    if hold is not None:
        metrics["nominal"] = rms_metrics(*errors(chain, fr.x, hold))
        metrics["holdout"] = rms_metrics(*errors(chain, res.x, hold))
    else:
        metrics["nominal"], metrics["holdout"] = None, None
    cv = None
    if cfg.cv:
        cv = cross_validate(cal, train, cfg.cv, mode, sim_sig, prior_for, log)
        metrics["cv"] = {"frames_only": cv["frames_only"], "calibrated": cv["calibrated"]}
    else:
        metrics["cv"] = None
    total_s = time.perf_counter() - t_start
    summary = {
        "problem": "open_chain_ls", "robot": cfg.robot, "model": cfg.model, "measure": cfg.measure,
        "base_frame": chain.skeleton.base_frame, "tool_frame": chain.skeleton.tool_frame,
        "success": bool(res.success and fr.success), "status": res.status, "iterations": res.iterations,
        "build_s": res.build_s, "solve_s": res.solve_s, "total_s": total_s,
        "n_poses_train": len(train), "n_poses_holdout": 0 if hold is None else len(hold),
        "n_params": len(res.names), "n_params_free": int(res.free.sum()), "rank": res.rank,
        "unidentifiable": list(res.unidentifiable), "fixed_by_diagnostic": list(res.fixed_by_diagnostic),
        "prior": {"mode": mode, **_prior_json(prior_s),
                  "cv_scores": None if prior_scores is None else {str(k): v for k, v in prior_scores.items()}},
        "noise_estimate": {"pos_mm": sig[0] * 1e3,
                           "rot_deg_per_axis": np.degrees(np.broadcast_to(sig[1], 3)).tolist() if kind == "pose" else None},
        "metrics": metrics, "warnings": list(res.warnings), "loss": str(cal.loss), "outliers": outliers,
        "parameters": [{"name": n, "unit": u, "nominal": float(nom), "estimate": float(e),
                        "std": None if not np.isfinite(s) else float(s),
                        **({"truth": float(truth[k])} if truth is not None else {})}
                       for k, (n, u, nom, e, s) in enumerate(zip(res.names, res.units, chain.params.nominal, res.x,
                                                                  res.std_errors))],
        "cv_folds": None if cv is None else cv["folds"],
    }
    if not summary["success"]:
        raise SolveFailed(f"the solve did not converge ({res.status}); nothing written as a result", summary)
    if cfg.export_urdf or cfg.export_dh:
        from kinecal.models.urdf_export import export_results

        summary["exports"] = export_results(chain, res.x, cfg.robot, cfg.export_urdf, cfg.export_dh, log=log)
    write_outputs(cfg, chain, summary, res, fr, train, hold, cv)
    print_table(summary, log)
    return summary


def _prior_json(s):
    if s is None:
        return {"sd_mm": None, "sd_deg": None}
    sm, sr = s if isinstance(s, tuple) else (s * 1e-3, s * 1e-3)
    return {"sd_mm": sm * 1e3, "sd_deg": float(np.degrees(sr))}


class SolveFailed(RuntimeError):
    def __init__(self, msg, summary=None):
        super().__init__(msg)
        self.summary = summary


def cross_validate(cal, rows, k, mode, sim_sig, prior_for, log):
    """K-fold CV, row i in fold i mod K; every fold's choices (prior width included) from its training rows."""
    n = len(rows)
    if k < 2 or k > n:
        from kinecal.problems import DataError

        raise DataError(f"--cv {k}: need 2 <= K <= {n} (the number of rows)")
    idx = np.arange(n)
    pos_f, rot_f, pos_c, rot_c, folds = [], [], [], [], []
    for f in range(k):
        tr, va = rows.subset(idx[idx % k != f]), rows.subset(idx[idx % k == f])
        s, _ = prior_for(tr, sim_sig)
        fr, res, _ = cal.fit(tr, s, sim_sig)
        p1, r1 = errors(cal.chain, fr.x, va)
        p2, r2 = errors(cal.chain, res.x, va)
        pos_f.append(p1), rot_f.append(r1), pos_c.append(p2), rot_c.append(r2)
        folds.append({"fold": f, "rows": [int(i) for i in idx[idx % k == f]], "prior": _prior_json(s),
                      "frames_only": rms_metrics(p1, r1), "calibrated": rms_metrics(p2, r2),
                      "success": bool(res.success and fr.success)})
        log(f"  cv fold {f + 1}/{k}: frames only {folds[-1]['frames_only']['pos_rms_mm']:.3f} mm, "
            f"calibrated {folds[-1]['calibrated']['pos_rms_mm']:.3f} mm (prior {s})")
    cat = np.concatenate
    return {"frames_only": rms_metrics(cat(pos_f), cat(rot_f)), "calibrated": rms_metrics(cat(pos_c), cat(rot_c)),
            "folds": folds, "per_row_pos_mm": (cat(pos_c) * 1e3).tolist()}


def load_plugin(path):
    """Import a user's Python file (it registers models or problems as a side effect)."""
    import importlib.util

    if not os.path.exists(path):
        raise FileNotFoundError(f"plugin file not found: {path}")
    name = "kinecal_plugin_" + os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _atomic(path, write):
    """write(tmp_path) then rename: a reader never sees a half-written file (models.common.atomic_write)."""
    from kinecal.models.common import atomic_write

    atomic_write(path, write, binary_path=True)


def write_outputs(cfg, chain, summary, res, fr, train, hold, cv):
    """result.json (written last, so its presence means success), parameters.csv, covariance.csv,
    residuals.csv (per row and marker: error sizes, the measured point and the calibrated error vector) and the
    residual figure; every file written atomically."""
    import pandas as pd

    os.makedirs(cfg.out, exist_ok=True)
    _atomic(os.path.join(cfg.out, "parameters.csv"),
            lambda t: pd.DataFrame(summary["parameters"]).to_csv(t, index=False))
    if res.covariance is not None:
        names = [n for n, f in zip(res.names, res.free) if f]
        _atomic(os.path.join(cfg.out, "covariance.csv"),
                lambda t: pd.DataFrame(res.covariance, index=names, columns=names).to_csv(t))
    sets = [("train", train)] + ([("holdout", hold)] if hold is not None else [])
    tabs = []
    for name, rows in sets:
        p0, r0 = errors(chain, fr.x, rows)
        p1, r1 = errors(chain, res.x, rows)
        K = len(p0) // len(rows)
        if rows.kind == "pose":
            meas = rows.y[:, None, :3]
            est = chain.fk_many(rows.q, res.x)[:, None, :3, 3]
        else:
            meas = rows.y.reshape(len(rows), K, 3)
            est = chain.points_many(rows.q, res.x)
        d = (est - meas).reshape(-1, 3) * 1e3
        m = meas.reshape(-1, 3) * 1e3
        tabs.append(pd.DataFrame({"set": name, "row": np.repeat(rows.index, K),
                                  "marker": np.tile(chain.markers, len(rows)) if K > 1 else chain.markers[0],
                                  "pos_mm_frames_only": p0 * 1e3, "pos_mm_calibrated": p1 * 1e3,
                                  "rot_deg_frames_only": np.degrees(r0) if K == 1 else np.nan,
                                  "rot_deg_calibrated": np.degrees(r1) if K == 1 else np.nan,
                                  "x_mm": m[:, 0], "y_mm": m[:, 1], "z_mm": m[:, 2],
                                  "dx_mm": d[:, 0], "dy_mm": d[:, 1], "dz_mm": d[:, 2]}))
    df = pd.concat(tabs, ignore_index=True)
    _atomic(os.path.join(cfg.out, "residuals.csv"), lambda t: df.to_csv(t, index=False))
    from .style import residual_figure

    residual_figure(df, os.path.join(cfg.out, "residuals"),
                    f"{os.path.basename(summary['robot'])} ({summary['model']} model, {summary['measure']} data, "
                    f"{len(train)} training rows): per-row error, frames only vs calibrated")

    def dump(t):
        with open(t, "w") as f:
            json.dump(summary, f, indent=1)

    _atomic(os.path.join(cfg.out, "result.json"), dump)


def print_table(s, log=print):
    m = s["metrics"]
    rot = s["measure"] == "pose"
    log(f"{'':24s}{'pos RMS [mm]':>14s}" + (f"{'rot RMS [deg]':>15s}" if rot else ""))

    def line(label, d):
        if d is None:
            return
        log(f"{label:24s}{d['pos_rms_mm']:14.4f}" + (f"{d['rot_rms_deg']:15.5f}" if rot and d['rot_rms_deg'] is not None else ""))

    line("nominal (held-out)", m["nominal"])
    line("frames only (train)", m["train_frames_only"])
    line("calibrated (train)", m["train"])
    line("calibrated (held-out)", m["holdout"])
    if m["cv"]:
        line("cv frames only", m["cv"]["frames_only"])
        line("cv calibrated", m["cv"]["calibrated"])
    log(f"parameters: {s['n_params']} ({s['n_params_free']} free, rank {s['rank']}); "
        f"build {s['build_s']:.2f} s, solve {s['solve_s']:.3f} s, total {s['total_s']:.2f} s")
