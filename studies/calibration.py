"""The calibration of a serial robot from simulated or measured data, as a Python object.

    cal = calibrate(robot="ur10.urdf", data="ur10.csv", base_frame="universe", tool_frame="wrist_3_link", cv=5)
    cal.metrics, cal.parameters, cal.rows, cal.cv_rows      # dicts and pandas DataFrames
    cal.save("out/"); cal.report("out/report.html"); cal.export_urdf("calibrated.urdf"); cal.plot()

The keyword arguments are the options of ``kinecal calibrate`` with underscores; every option is declared once in
``CalibrateOptions`` (name, type, default, help), from which the command line (studies/cli.py) and ``--config
FILE.toml`` are built. Nothing is printed and nothing written unless asked (``log=print``, ``save``).

Method (the default is what did best on the real data sets, see README):
  1. frames: closed-form registration of the unknown base and tool frames, then a least-squares fit of the frames
     alone ("frames only");
  2. noise levels of position and rotation estimated from the residuals of the full model fitted by plain least
     squares on the training rows (simulation: the given noise);
  3. the calibrated model: every parameter free with a Gaussian prior (MAP) whose widths, one on lengths and one on
     angles, are chosen by nested cross-validation inside the training rows among 0.001-1000 mm and mrad and "frames
     only" (``prior='auto'``), or given widths, or plain least squares with the unidentifiable parameters fixed
     (``prior=None``).
Metrics: pos_rms_mm = sqrt(mean_rows |p_est - p_meas|^2) [mm]; rot_rms_deg the same of the angle of R_meas' R_est.
"""
from __future__ import annotations

import datetime
import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field, fields, replace
from functools import cached_property, partial
from typing import NamedTuple

import numpy as np

from .plugins import load_plugin

D2R = np.pi / 180
# prior widths [mm on lengths, mrad on angles]: the nested choice starts on PRIOR_GRID (one width for both) and moves
# along PRIOR_LADDER, which it never leaves (0.001-1000: joint offsets of several degrees are ~100 mrad)
PRIOR_LADDER = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0)
PRIOR_GRID = (0.01, 0.1, 1.0, 10.0, 100.0)  # the first, coarse scan: a decade apart
MOVE_GAIN = 0.01  # the coordinate search moves from one width pair to the next only for a 1 % lower CV score
# prior_score='linearised': the search re-linearised at its choice at most this many times (2.3-2.5 passes per
# choice on average on the real files). Its first linearisation point is the folds' frames-only fits (the exact inner
# fits at the search's first candidate instead, on 12 simulated default_method cases: the same CV error in 9, within
# 0.4 % in the other 3, 5 exact fits more a choice; not kept)
LINEARISED_PASSES = 4
FRAMES_ONLY = "frames only"  # the candidate "no joint calibration": the frames-only model is the answer
DEFAULT_OUT = os.path.join("kinecal-out", "calibrate")


class OptionError(ValueError):
    """An unknown option, or an option value of the wrong type (names the option)."""


def _int_tuple(text):
    if isinstance(text, (list, tuple)):
        return tuple(int(v) for v in text)
    try:
        return tuple(int(v) for v in str(text).split(",") if v.strip())
    except ValueError:
        raise OptionError(f"must be a comma list of whole numbers, got '{text}'") from None


def _str_tuple(text):
    """Repeatable texts kept whole (a value may hold commas): a list as it is, one text as one item."""
    if isinstance(text, (list, tuple)):
        return tuple(str(v) for v in text)
    return (str(text),)


def _name_tuple(text):
    if isinstance(text, (list, tuple)):
        return tuple(str(v) for v in text)
    return tuple(v.strip() for v in str(text).split(",") if v.strip())


def parse_joint_noise(text):
    """--joint-noise text -> None (exact joints), 'auto', one sd [deg] (float) or {joint name: sd [deg]}; an
    OptionError for a value that is not a number >= 0 (joint names are checked against the robot when loaded)."""
    if text is None:
        return None
    if isinstance(text, dict):
        text = ",".join(f"{k}={v}" for k, v in text.items())
    t = str(text).strip()
    if t.lower() == "auto":
        return "auto"
    items = [v.strip() for v in t.split(",") if v.strip()]
    if not items:
        raise OptionError("--joint-noise: expected DEG, NAME=DEG,... or auto, got an empty value")

    def number(v, what):
        try:
            x = float(v)
        except ValueError:
            raise OptionError(f"--joint-noise: {what} must be a number of degrees, got '{v}'") from None
        if not (np.isfinite(x) and x >= 0):
            raise OptionError(f"--joint-noise: {what} must be >= 0 and finite, got {v}")
        return x

    if len(items) == 1 and "=" not in items[0]:
        return number(items[0], "the sd")
    out = {}
    for it in items:
        name, eq, v = it.partition("=")
        if not eq or not name.strip():
            raise OptionError(f"--joint-noise: '{it}' is not NAME=DEG (or give one value for every joint)")
        out[name.strip()] = number(v.strip(), f"the sd of {name.strip()}")
    return out


def _joint_noise(text):
    parse_joint_noise(text)  # validated; kept as text (config files and provenance show it as given)
    return ",".join(f"{k}={v}" for k, v in text.items()) if isinstance(text, dict) else str(text).strip()


def parse_jobs(text):
    """--jobs N (N >= 1) or auto (None: the available cores); also the check of studies.parallel.resolve_jobs."""
    if isinstance(text, str) and text.strip().lower() == "auto":
        return None
    try:
        n = float(text)
    except (TypeError, ValueError):
        n = None
    if isinstance(text, bool) or n is None or not np.isfinite(n) or n != int(n) or n < 1:
        raise OptionError(f"must be a whole number >= 1 or auto, got {text!r}")
    return int(n)


def opt(default, help, kind=None, choices=None, metavar=None, parse=None, action=None, cli=True):
    """An option: its default, help text, type (``kind``; from the default unless None), allowed values, a parser
    of its command-line text (``parse``), an argparse action ('store_true', 'append') and whether the command line
    shows it (``cli``; every option is accepted in a config file)."""
    return field(default=default, metadata={"help": help, "kind": kind or type(default), "choices": choices,
                                            "metavar": metavar, "parse": parse, "action": action, "cli": cli})


@dataclass(frozen=True)
class CalibrateOptions:
    """Every option of the calibrate job, declared once (the command line and config files are built from it)."""

    robot: str = opt("ur5", "example-robot-data name, URDF file, xacro file (.xacro: '.[xacro]'), DH table .csv, "
                            "a built-in arm (puma7, stanford), or an installed data set's URDF, kinecal-data:NAME "
                            "(kinecal data) [ur5]")
    xacro_arg: tuple = opt((), "argument of a .xacro --robot, NAME:=VALUE (repeatable)", parse=_str_tuple,
                           action="append", metavar="NAME:=VALUE")
    package_dir: tuple = opt((), "folder of a ROS package, PKG=DIR, for $(find PKG) in a .xacro --robot "
                                 "(repeatable; xacro's own lookup needs ROS)", parse=_str_tuple, action="append",
                             metavar="PKG=DIR")
    base_frame: str | None = opt(None, "frame the chain starts at [robot default, usually universe]", kind=str)
    tool_frame: str | None = opt(None, "frame the measured marker is attached to [robot default]", kind=str)
    model: str = opt("placement", "model structure: placement|dh|mdh|xdh|poe|complete|complete_shifted or a "
                                  "plugin's [placement]")
    measure: str = opt("pose", "pose | position | a list of components like x,y,z,rz [pose]")
    data: str | None = opt(None, "measurement table (CSV or Parquet; kinecal-data:NAME for an installed data set); "
                                 "without it, data are simulated", kind=str)
    markers: tuple = opt((1,), "markers used together, e.g. 1,2,3 (position data) [1]", parse=_int_tuple,
                         metavar="LIST")
    poses: int = opt(60, "simulated training poses [60]")
    holdout: int = opt(30, "simulated held-out poses [30] (measured data: none, use --cv)")
    error_mm: float = opt(1.0, "sd of the simulated parameter errors, lengths [1]")
    error_deg: float = opt(0.1, "... and angles [0.1]")
    noise_mm: float = opt(0.02, "simulated measurement noise sd, position [0.02]")
    noise_deg: float = opt(0.002, "... and rotation [0.002]")
    seed: int = opt(0, "random seed [0]")
    cv: int = opt(0, "K-fold cross-validation, row i in fold i mod K [off]")
    cv_seed: int | None = opt(None, "assign the CV folds at random with this seed (same fold sizes) instead of row "
                                    "i in fold i mod K", kind=int, metavar="SEED")
    free: str | None = opt(None, "parameters to estimate (names or globs, comma separated) [all]", kind=str)
    fix: str | None = opt(None, "parameters to hold at nominal, e.g. 'base.*,*.rz'", kind=str)
    prior: str = opt("default", "Gaussian prior on the model parameters: auto = widths on lengths and angles by "
                                "nested CV, 0.001-1000 mm and mrad, or frames only (default for measured data), "
                                "none = plain least squares (default for simulated data)",
                     choices=("default", "auto", "none"))
    prior_mm: float | None = opt(None, "prior sd on lengths [mm] (sets the width, no CV)", kind=float)
    prior_deg: float | None = opt(None, "prior sd on angles [deg]", kind=float)
    prior_score: str = opt("exact", "--prior auto: score each candidate width pair by exact refits in the inner "
                                    "folds (exact) or by one Gauss-Newton step from each inner fold's fit, "
                                    "re-linearised at the chosen pair until the choice repeats (linearised: a small "
                                    "linear solve per candidate) [exact]",
                           choices=("exact", "linearised"))
    compliance: tuple = opt((), "joints that bend under gravity: adds <joint>.k [rad/(N m)], with gravity torques "
                                "from the URDF inertias (e.g. shoulder_lift_joint,elbow_joint)", parse=_name_tuple,
                            metavar="JOINTS")
    drift: tuple = opt((), "parameters that vary with a covariate column of --data (temperature_C, time_s, load_kg) "
                           "or a joint: p = p0 + sum_d a_d (c - mean c)^d, adds <param>@<column>^<d> [m/K, rad/K, "
                           "m/rad^2 ...], e.g. 'temperature_C:*.z' or 'shoulder_lift_joint:elbow_joint.*:2' "
                           "(repeatable; DEGREE default 1; :REF after it sets c_ref)", parse=_str_tuple,
                       action="append", metavar="COLUMN:GLOB[:DEGREE]")
    rotation_noise: str = opt("per-axis", "pose data: one rotation noise level per axis of the measured frame "
                                          "(estimated from the residuals) or a single one [per-axis]",
                              choices=("per-axis", "single"))
    loss: str = opt("default", "l2 | huber[:C] | cauchy[:C] | trim:K - robust losses, C in noise sd, K rows (or a "
                               "fraction) trimmed; the outliers are reported [cauchy for measured data, l2 for "
                               "simulated]")
    verbose: bool = opt(False, "print long warnings in full (every unidentifiable parameter) and Ipopt's own "
                                "log", action="store_true")
    joint_noise: str | None = opt(None, "errors in variables: the joint readings are noisy with this sd [deg], one "
                                        "value for every joint, NAME=DEG,... (joints not named: exact) or auto (one "
                                        "common sd by maximum likelihood); each row's joint corrections are "
                                        "eliminated and the standard errors are the model's [off: exact joints]",
                                  kind=str, parse=_joint_noise, metavar="DEG|NAME=DEG,...|auto")
    joint_noise_sim_deg: float | None = opt(None, "simulated data: sd of the noise on the simulated joint readings "
                                                  "[deg] (default: the --joint-noise value; 0 with auto)", kind=float)
    backend: str = opt("ipopt", "solver back end [ipopt]", choices=("ipopt", "scipy", "gn"))
    plugin: tuple = opt((), "Python file registering models/problems (repeatable)", parse=_name_tuple,
                        action="append", metavar="FILE.py")
    mechanism: str | None = opt(None, "closed-loop mechanism (TOML, see kinecal.models.closed): calibrate it from "
                                      "--data with the loop enforced by --enforce", kind=str)
    enforce: str = opt("lagrange", "closed loops: lagrange | penalty:WEIGHT | eliminate [lagrange]")
    export_urdf: str | None = opt(None, "write the calibrated URDF (joint origins, base and tool frames as fixed "
                                        "joints kinecal_world/kinecal_tool; offsets in OUT.calibration.json); any "
                                        "model, URDF robots", kind=str, metavar="OUT.urdf")
    export_dh: str | None = opt(None, "write the calibrated DH table (dh, mdh, xdh models)", kind=str,
                                metavar="OUT.csv")
    export_ur_kinematics: str | None = opt(None, "write the calibrated kinematics as ur_description's kinematics "
                                                 "parameters file (the driver's kinematics_params_file; UR arms, any "
                                                 "model; base and tool frames in its header)", kind=str,
                                           metavar="FILE.yaml")
    export_ros_frames: str | None = opt(None, "write the calibrated joint origins, base and tool frames for ROS: "
                                              "joint_origins.yaml, static_transforms.yaml (tf2), "
                                              "static_transform_publisher.sh, calibrated_frames.urdf", kind=str,
                                        metavar="DIR")
    out: str | None = opt(None, f"output directory [{DEFAULT_OUT}]", kind=str)
    pdf: bool = opt(False, "write the residual figure as PDF too (PNG only by default: the PDF takes longer to "
                           "draw than the calibration of a small data set)", action="store_true")
    jobs: int | None = opt(None, "processes for the --cv folds and the main fit, run side by side (forked; "
                                 "Linux and other systems with a safe fork, else one): a number, or auto = the "
                                 "cores this process may use; changes no number [auto]", kind=int, parse=parse_jobs,
                           metavar="N|auto")
    no_plausibility: bool = opt(False, "skip the plausibility checks of units and frames before and after the "
                                       "frames-only fit (joint values against the limits, positions against the "
                                       "reach, the frames-only residual against the reach): for the rare real case "
                                       "they reject", action="store_true")

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            kind, parse = f.metadata["kind"], f.metadata["parse"]
            try:
                if v is None:
                    continue
                if parse is not None:
                    v = parse(v)
                elif kind is bool:
                    if not isinstance(v, bool):
                        raise ValueError
                elif kind is int:
                    if isinstance(v, bool) or float(v) != int(float(v)):
                        raise ValueError
                    v = int(v)
                elif kind is float:
                    if isinstance(v, bool):
                        raise ValueError
                    v = float(v)
                elif kind is str:
                    if not isinstance(v, str):
                        raise ValueError
            except OptionError as e:
                raise OptionError(f"--{f.name.replace('_', '-')} {e}") from None
            except (TypeError, ValueError, OverflowError):
                raise OptionError(f"--{f.name.replace('_', '-')}: expected {getattr(kind, '__name__', kind)}, got "
                                  f"{v!r}") from None
            if f.metadata["choices"] and v not in f.metadata["choices"]:
                raise OptionError(f"--{f.name.replace('_', '-')}: '{v}' is not one of "
                                  f"{', '.join(f.metadata['choices'])}")
            object.__setattr__(self, f.name, v)
        if not self.markers or min(self.markers) < 1:
            raise OptionError(f"--markers must be positive marker numbers, got {self.markers}")
        for name, low, strict in (("poses", 1, False), ("holdout", 0, False), ("cv", 0, False), ("error_mm", 0, False),
                                  ("error_deg", 0, False), ("noise_mm", 0, False), ("noise_deg", 0, False),
                                  ("prior_mm", 0, True), ("prior_deg", 0, True), ("cv_seed", 0, False),
                                  ("joint_noise_sim_deg", 0, False)):
            v = getattr(self, name)
            if v is not None and (not np.isfinite(v) or v < low or (strict and v <= low)):
                raise OptionError(f"--{name.replace('_', '-')} must be {'>' if strict else '>='} {low} and finite, "
                                  f"got {v}")
        if self.cv == 1:
            raise OptionError("--cv 1 is not a cross-validation: use 0 (off) or K >= 2 folds")
        if self.cv_seed is not None and not self.cv:
            raise OptionError("--cv-seed assigns the folds of --cv K: give --cv too")
        if self.drift:
            from kinecal.models.drift import parse_drift

            for t in self.drift:
                parse_drift(t)  # the form COLUMN:GLOB[:DEGREE[:REF]] and the degree, before any work

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    @classmethod
    def from_mapping(cls, values: dict, where: str = "options", base: "CalibrateOptions | None" = None):
        """Options from a mapping (keys with '-' or '_'), over `base` (default: the defaults); an unknown key is an
        OptionError naming it and `where`."""
        known = set(cls.names())
        out = {}
        for k, v in values.items():
            name = str(k).replace("-", "_")
            if name not in known:
                raise OptionError(f"{where}: unknown option '{k}'; options: {', '.join(sorted(known))}")
            out[name] = tuple(v) if isinstance(v, list) else v
        return replace(base or cls(), **out)

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def read_config(path: str) -> dict:
    """The options of a TOML file (top-level keys, or a [calibrate] table); relative paths of files (robot, data,
    plugin, mechanism) are taken relative to the file's folder when they exist there."""
    import tomllib

    if not os.path.exists(path):
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise OptionError(f"{path}: not valid TOML ({e})") from None
    except OSError as e:
        raise OptionError(f"cannot read config file {path}: {e.strerror}") from None
    doc = doc.get("calibrate", doc)
    if not isinstance(doc, dict):
        raise OptionError(f"{path}: 'calibrate' must be a table of options ([calibrate]), got {doc!r}")
    here = os.path.dirname(os.path.abspath(path))

    def rel(v):
        if isinstance(v, str) and not os.path.isabs(v) and os.path.exists(os.path.join(here, v)):
            return os.path.join(here, v)
        return v

    for k in ("robot", "data", "mechanism"):
        if k in doc:
            doc[k] = rel(doc[k])
    if "plugin" in doc:
        doc["plugin"] = [rel(v) for v in (doc["plugin"] if isinstance(doc["plugin"], list) else [doc["plugin"]])]
    for key in ("package_dir", "package-dir"):  # PKG=DIR: DIR from the file's folder
        if key in doc:
            items = doc[key] if isinstance(doc[key], list) else [doc[key]]
            doc[key] = [f"{v.partition('=')[0]}={rel(v.partition('=')[2])}" if isinstance(v, str) and "=" in v
                        else v for v in items]
    return doc


def add_option_arguments(parser):
    """argparse flags of every CalibrateOptions field shown on the command line (defaults left out, so that a
    config file's values are overridden only by flags actually given)."""
    import argparse

    for f in fields(CalibrateOptions):
        md = f.metadata
        if not md["cli"]:
            continue
        flag = "--" + f.name.replace("_", "-")
        kw = {"help": md["help"], "default": argparse.SUPPRESS}
        if md["action"] == "store_true":
            kw["action"] = "store_true"
        else:
            if md["action"] == "append":
                kw["action"] = "append"
            kw["type"] = str if md["parse"] is not None else md["kind"]
            if md["choices"]:
                kw["choices"] = md["choices"]
            if md["metavar"]:
                kw["metavar"] = md["metavar"]
        parser.add_argument(flag, **kw)


def options_from_args(args, config=None) -> CalibrateOptions:
    """Defaults, then the config file's values, then the flags given."""
    base = CalibrateOptions.from_mapping(read_config(config), where=config) if config else CalibrateOptions()
    given = {k: v for k, v in vars(args).items() if k in set(CalibrateOptions.names())}
    if "plugin" in given:  # repeated --plugin flags add to the config's
        given["plugin"] = tuple(base.plugin) + tuple(given["plugin"])
    return CalibrateOptions.from_mapping(given, where="command line", base=base)


# -------------------------------------------------------------------------------------------------------------
def errors(chain, x, rows):
    """Per-row position error [m] and rotation angle [rad] (problems.metrics.row_errors)."""
    from kinecal.problems.metrics import row_errors

    return row_errors(chain, x, rows)


def kinematics_and_errors(chain, x, rows) -> tuple:
    """(pos, rot, fk): errors(chain, x, rows) and the kinematics they came from (chain.fk_many's poses for pose
    data, chain.points_many's points otherwise), so that the residuals table reuses them (Calibration)."""
    from kinecal.problems.metrics import row_errors

    fk = chain.fk_many(rows.q, x) if rows.kind == "pose" else chain.points_many(rows.q, x)
    return (*row_errors(chain, x, rows, fk=fk), fk)


def rms_metrics(pos, rot):
    from kinecal.problems.metrics import rms_metrics as rms

    return rms(pos, rot)


class Frames(NamedTuple):
    """The frames-only fit of a training set, its noise levels, and where the calibrated fit starts (the full
    model's plain least-squares estimates when the noise levels came from them, else None: the frames-only ones)."""

    solution: object
    noise: tuple
    start: dict | None


def joint_noise_rad(chain, value):
    """The joint sds [rad] per joint (n_joints) of a parsed --joint-noise (parse_joint_noise): None for exact joints
    or 'auto'; a joint name the chain does not have is an OptionError that lists the joints."""
    from kinecal.problems.errors_in_variables import JointNoiseError, noise_vector

    if value is None or value == "auto":
        return None
    v = {k: d * D2R for k, d in value.items()} if isinstance(value, dict) else value * D2R
    try:
        return noise_vector(chain, v)[: chain.n_joints]
    except JointNoiseError as e:
        raise OptionError(f"--joint-noise: {e}") from None


AUTO_JOINT_NOISE_DEG = 0.01  # --joint-noise auto: the profile search runs over 1e-3..1e3 times this common sd
# --joint-noise auto on measured data: the sensor levels searched from 1 % to 2x those of the exact-joint residuals
# (they hold the joints' share, so are an upper bound but for the dof; below 1 % the rows cannot resolve them)
SENSOR_FACTOR_BOUNDS = (1e-2, 2.0)


class Calibrator:
    """Fits for one chain and measurement kind, sharing one built solver across folds, priors and data sets."""

    def __init__(self, chain, kind, cfg: CalibrateOptions, log=print):
        from kinecal.problems import OpenChainOptions

        self.chain, self.kind, self.cfg, self.log = chain, kind, cfg, log
        self.frame_names = [n for n in chain.params.names if (n.split(".")[0] == "base" or n.startswith("tool"))
                            and "@" not in n]  # (a frame's drift coefficients are not part of the frames)
        from kinecal.problems import parse_loss

        jn = joint_noise_rad(chain, parse_joint_noise(cfg.joint_noise))
        self.base_opts = OpenChainOptions(free=cfg.free, fix=cfg.fix,
                                          joint_noise_rad=None if jn is None else tuple(jn))
        self.loss = parse_loss(("cauchy" if cfg.data else "l2") if cfg.loss == "default" else cfg.loss)
        self.row_weights = None  # of the last robust fit
        self.noise_floor = []  # of the last noise_levels: the components its floor decided
        self.prior_gain = None  # of the last choose_prior: the chosen widths' paired gain over frames only

    def method(self, backend=None, **options):
        """The solver method of a back-end name ('ipopt', 'scipy', 'gn'), with Ipopt's log under --verbose."""
        from kinecal.solvers import GaussNewton, IpoptGaussNewton, ScipyLM

        cls = {"ipopt": IpoptGaussNewton, "scipy": ScipyLM, "gn": GaussNewton}[backend or self.cfg.backend]
        return cls(ipopt_options={"ipopt.print_level": 5} if self.cfg.verbose else None, **options)

    def _solve(self, problem, backend=None, check=True, omega0=None, tol=1e-3, stats=True):
        from kinecal.solvers import solve

        # fix_unprior: a frame parameter that neither the data nor the prior determine (a short chain) is fixed at its
        # registered value with a notice, as plain least squares does, never a refusal
        sol = solve(problem.with_loss(self.loss), self.method(backend, check=check, stats=stats, omega0=omega0,
                                                               robust_tol=tol, fix_unprior=True))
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

        n_fit = min(int(res.free.sum()), int(res.rank)) if res.rank else int(res.free.sum())  # parameters fitted
        dof = max(1.0 - n_fit / max(1, rows.mask.sum()), 0.2)
        pos, _ = errors(self.chain, res.x, rows)
        n_pos = max(1.0, float(np.mean(np.count_nonzero(rows.mask[:, :3], axis=1))))  # measured position axes
        robust = self.loss.kind != "l2"
        # robust losses: scale from medians (outliers must not inflate it); |e| of 3-D normal noise has median
        # 1.538 sd, one normal component 0.6745 sd
        med = {1: 0.6745, 2: 1.1774, 3: 1.5382}.get(int(round(n_pos)), 1.5382)  # median of a chi with n dof
        sm = float(np.median(pos) / med / np.sqrt(dof)) if robust else float(np.sqrt(np.mean(pos ** 2) / n_pos / dof))
        share = self.joint_noise_share(res, rows)
        self.noise_floor = []  # the components whose level the floor below decided (calibrate() says so)
        if share is not None:  # errors in variables: the joint noise's part of the residuals is not the sensor's
            K = max(1, len(self.chain.markers)) if rows.kind != "pose" else 1
            pos_share = float(np.mean(np.sum(share[:, : 3 * K], axis=1))) / K / n_pos
            # floor: 10 % of the residual level (1 % of its variance), below what a difference of two variance
            # estimates resolves; when it binds the joints explain the residuals and the level is an upper bound
            if sm ** 2 - pos_share < (0.1 * sm) ** 2:
                self.noise_floor.append("position")
            sm = float(np.sqrt(max(sm ** 2 - pos_share, (0.1 * sm) ** 2)))
        sm = max(sm, 1e-6)
        if rows.kind != "pose":
            return sm, 1.0
        T = self.chain.fk_many(rows.q, res.x)
        Rm = rows.y[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
        rv = tf.rotation_logs(np.matmul(Rm.transpose(0, 2, 1), T[:, :3, :3]))
        if not rows.mask[:, 3:].any():
            return sm, 1.0
        rot_share = None if share is None else np.mean(share[:, 3:6], axis=0)
        if self.cfg.rotation_noise == "single":  # one level for the three axes (pooled)
            sr = float(np.median(np.abs(rv)) / 0.6745 / np.sqrt(dof)) if robust else float(np.sqrt(np.mean(rv ** 2) / dof))
            if rot_share is not None:
                if sr ** 2 - float(np.mean(rot_share)) < (0.1 * sr) ** 2:
                    self.noise_floor.append("rotation")
                sr = float(np.sqrt(max(sr ** 2 - float(np.mean(rot_share)), (0.1 * sr) ** 2)))
            return sm, max(sr, 1e-7)
        sr = (np.median(np.abs(rv), axis=0) / 0.6745 / np.sqrt(dof)) if robust else np.sqrt(np.mean(rv ** 2, axis=0) / dof)
        if rot_share is not None:
            if np.any(sr ** 2 - rot_share < (0.1 * sr) ** 2):
                self.noise_floor.append("rotation")
            sr = np.sqrt(np.maximum(sr ** 2 - rot_share, (0.1 * sr) ** 2))
        sr = np.maximum(sr, 1e-7)
        return sm, tuple(float(v) for v in sr)

    def joint_noise_share(self, res, rows):
        """With --joint-noise given: per row and residual component, the variance the joint noise contributes
        (problems.errors_in_variables.joint_share, at the fit's parameters), else None."""
        jn = self.base_opts.joint_noise_rad
        if jn is None or not np.any(np.asarray(jn) > 0):
            return None
        from kinecal.problems.errors_in_variables import joint_share

        return joint_share(self.chain, rows.kind, res.x, rows.q, np.asarray(jn)) * (np.asarray(rows.mask) != 0)

    def frames_and_noise(self, rows, sig=None, backend=None):
        """Frames-only fit and the noise levels (estimated when `sig` is None: model_noise_levels)."""
        if sig is None:
            fr = self.fit_frames(rows, 1e-3, 1e-3, backend)
            sig, start = self.model_noise_levels(rows, fr, self.noise_levels(fr, rows), backend)
            return Frames(self.fit_frames(rows, *sig, backend), sig, start)
        return Frames(self.fit_frames(rows, *sig, backend), sig, None)

    def model_noise_levels(self, rows, frames, sig_frames, backend=None):
        """(noise levels, the full model's estimates or None). Noise levels from the residuals of the full model fitted by plain least squares (weights from the
        frames-only levels, unidentifiable parameters fixed), dof-corrected by its rank; per component at most the
        frames-only levels. The frames-only residuals hold the joint errors too: with joint errors of degrees they
        overstate the noise a thousandfold, and a prior width is only meaningful against the true noise (the MAP
        trades |r|^2 / sig^2 against |theta|^2 / w^2). Fewer measured components than free parameters: a base set
        of the identifiable ones is fitted; fewer than rank + 3: the frames-only levels stay (an upper bound)."""
        from kinecal.problems import parse_loss
        from kinecal.solvers import solve
        from kinecal.solvers.diagnostics import IdentifiabilityError

        kw = dict(x0=frames.estimates, sigma_pos_m=sig_frames[0], sigma_rot_rad=sig_frames[1])
        method = self.method(backend, fix_unprior=True, stats=False)
        try:
            res = solve(self.spec(rows, **kw).with_loss(parse_loss("l2")), method)
        except IdentifiabilityError:  # fewer measured components than free parameters: fit a base set of them
            from kinecal.solvers import check_identifiability

            try:  # (a parameter no prior covers, e.g. a compliance, may itself be unidentifiable: keep the bound)
                _, ident, _ = check_identifiability(self.spec(rows, prior_sd_m=1.0, prior_sd_rad=1.0, **kw))
                if rows.mask.sum() - ident.rank < 3:
                    return sig_frames, None
                res = solve(self.spec(rows, free=list(ident.identifiable), **kw).with_loss(parse_loss("l2")), method)
            except IdentifiabilityError:
                return sig_frames, None
        if not res.success or rows.mask.sum() - min(int(res.free.sum()), int(res.rank)) < 3:
            return sig_frames, None  # no redundancy left to measure the noise with
        sm, sr = self.noise_levels(res, rows)  # same rows and options: sr has the frames-only levels' shape
        sr = np.minimum(sr, sig_frames[1])
        sr = tuple(float(v) for v in sr) if isinstance(sig_frames[1], tuple) else float(sr)
        return (min(sm, sig_frames[0]), sr), res.estimates

    def fit(self, rows, prior_scale=None, sig=None, frames=None, backend=None, check=True, omega0=None, tol=1e-3,
            stats=True, start=None):
        """Frames, then the calibrated model. prior_scale: None (plain LS), s (prior sd s mm and s mrad), a
        tuple (sd [m], sd [rad]) or FRAMES_ONLY (the frames-only fit is the model: no joint calibration).
        `frames`: the Frames of `rows` when already computed; `start`: {name: value} to start the calibrated fit from
        (default: frames.start, else the frames-only estimates)."""
        frames = frames if frames is not None else self.frames_and_noise(rows, sig, backend)
        fr, (sig_m, sig_r) = frames.solution, frames.noise
        if start is None:
            start = frames.start  # the plain least-squares fit of the noise levels: near the MAP when errors are large
        if prior_scale == FRAMES_ONLY:
            self.row_weights = None
            return fr, fr, (sig_m, sig_r)
        x0 = fr.estimates if start is None else start
        kw = dict(x0=x0, sigma_pos_m=sig_m, sigma_rot_rad=sig_r)
        if prior_scale is not None:
            sm, sr = prior_scale if isinstance(prior_scale, tuple) else (prior_scale * 1e-3, prior_scale * 1e-3)
            kw.update(prior_sd_m=sm, prior_sd_rad=sr)
        spec = self.spec(rows, **kw)
        res = self._solve(spec, backend, check, omega0, tol, stats)
        return fr, res, (sig_m, sig_r)

    def estimate_joint_noise(self, rows, sim_sig=None, backend=None, frames=None):
        """(Frames, sd per joint [rad], record) of --joint-noise auto on `rows`: one common sd for every joint by
        maximum likelihood, and the sensor noise levels with it. Sets the joint noise of every later fit.

        Measured data (sim_sig None): the sensor levels from the exact-joint residuals (frames_and_noise) hold the
        joints' share; taking them as known biases the joint sd low (0.022 deg for a true 0.04 on 150 rows). So the
        two are estimated together (solvers.estimate_noise_scales: a common factor a on the sensor levels, their
        ratios kept, and c on the joint sd, maximising the profile likelihood of the errors-in-variables model, log
        det of the row covariance included), each point a plain least-squares Gauss-Newton fit of the identifiable
        parameters without prior (the prior is chosen after, with these noise levels). Simulated data: the sensor
        levels are known, c alone (solvers.estimate_joint_noise_scale). record: {'mode': 'auto', 'profile_nll'
        {text: -2 log L}, 'sensor_factor' a, 'notices' [text]} (a notice when a search bound decided).
        frames: those of `rows` with exact joints when already computed."""
        s0 = np.full(self.chain.n_joints, AUTO_JOINT_NOISE_DEG * D2R)
        self.base_opts = replace(self.base_opts, joint_noise_rad=None)
        if frames is None:  # exact joints: the joints' share is in these levels
            frames = self.frames_and_noise(rows, sim_sig, backend)
        spec = self._joint_noise_spec(rows, frames, s0)
        notices = []
        if sim_sig is None:
            from kinecal.solvers import GaussNewton, estimate_noise_scales

            est = estimate_noise_scales(spec, GaussNewton(check=False, stats=False), a_bounds=SENSOR_FACTOR_BOUNDS)
            a, c = est.a, est.c
            table = {f"sensor x {k[0]:.4g}, joints {k[1] * AUTO_JOINT_NOISE_DEG:.4g} deg": v
                     for k, v in est.table.items()}
            bounds = est.at_bound
        else:
            from kinecal.solvers import GaussNewton, estimate_joint_noise_scale

            est = estimate_joint_noise_scale(spec, GaussNewton(check=False, stats=False))
            a, c = 1.0, est.c
            table = {f"joints {k * AUTO_JOINT_NOISE_DEG:.4g} deg": v for k, v in est.table.items()}
            bounds = {} if est.at_bound is None else {"joints": est.at_bound}
        if "joints" in bounds:
            notices.append(f"joint noise: the likelihood search stopped at its {bounds['joints']} bound "
                           f"({AUTO_JOINT_NOISE_DEG * c:.3g} deg): the bound decided, not the data"
                           + (" (the joints look exact: drop --joint-noise)" if bounds["joints"] == "lower" else ""))
        sig_m, sig_r = frames.noise
        if a != 1.0:
            sig_m, sig_r = max(sig_m * a, 1e-9), (tuple(float(v) * a for v in sig_r) if isinstance(sig_r, tuple)
                                                   else float(sig_r) * a)
        if "sensor" in bounds:
            notices.append(
                f"sensor noise: the likelihood search stopped at its {bounds['sensor']} bound ({a:.3g} x the "
                f"exact-joint residual level, {sig_m * 1e3:.3g} mm): " +
                ("the joint noise explains nearly all of the residuals, these rows do not resolve the sensor noise "
                 "(it is at most this level)" if bounds["sensor"] == "lower" else "the bound decided, not the data"))
        self.base_opts = replace(self.base_opts, joint_noise_rad=tuple(s0 * c))
        start = dict(zip(spec.x_names, (float(v) for v in est.x)))
        new = Frames(self.fit_frames(rows, sig_m, sig_r, backend), (sig_m, sig_r), start)
        record = {"mode": "auto", "profile_nll": table, "sensor_factor": float(a), "notices": notices}
        return new, s0 * c, record

    def _joint_noise_spec(self, rows, frames, s0):
        """The problem estimate_joint_noise searches on: EIV at joint sds s0 and the noise levels of `frames`, no
        prior, l2, the identifiable parameters free (a base set of them when the rows are too few for all)."""
        from kinecal.problems import parse_loss
        from kinecal.solvers import GaussNewton, solve
        from kinecal.solvers.diagnostics import IdentifiabilityError

        fr, (sig_m, sig_r) = frames.solution, frames.noise
        kw = dict(x0=frames.start if frames.start is not None else fr.estimates, sigma_pos_m=sig_m,
                  sigma_rot_rad=sig_r, joint_noise_rad=tuple(s0))
        spec = self.spec(rows, **kw).with_loss(parse_loss("l2"))
        try:
            first = solve(spec, GaussNewton(fix_unprior=True, stats=False))  # the identifiable set, once
            return spec.with_free(first.free)
        except IdentifiabilityError:  # fewer measured components than free parameters: a base set of them
            from kinecal.solvers import check_identifiability

            _, ident, _ = check_identifiability(self.spec(rows, prior_sd_m=1.0, prior_sd_rad=1.0, **kw))
            return self.spec(rows, free=list(ident.identifiable), **kw).with_loss(parse_loss("l2"))

    def fold_frames(self, rows, sim_sig=None):
        """Frames and noise levels of a cross-validation training set; with --joint-noise auto the joint noise
        estimated again first, from these rows only (estimate_joint_noise: it sets the fold's fits' joint noise)."""
        if parse_joint_noise(self.cfg.joint_noise) == "auto":
            return self.estimate_joint_noise(rows, sim_sig)[0]
        return self.frames_and_noise(rows, sim_sig)

    def inner_fit(self, fold, sd_m, sd_rad):
        """(x, success, parameter names) of ``fit(fold["train"], (sd_m, sd_rad), frames=fold["frames"],
        backend="gn", check=False, omega0=fold["omega"], tol=1e-2, stats=False, start=fold["x"])``: the same
        problem and the same Gauss-Newton rounds without the Solution and its diagnostics
        (solvers.robust.robust_gn_estimate); the nested prior choice makes ~10^3 such solves of a few dozen rows,
        bounded by per-solve overhead. Sets row_weights. sd_m [m] on lengths, sd_rad [rad] on angles."""
        from kinecal.solvers.methods import GaussNewton, least_squares_backend
        from kinecal.solvers.robust import robust_gn_estimate

        frames, start = fold["frames"], fold["x"]
        fr, (sig_m, sig_r) = frames.solution, frames.noise
        if start is None:
            start = frames.start
        x0 = fr.estimates if start is None else start
        problem = self.spec(fold["train"], x0=x0, sigma_pos_m=sig_m, sigma_rot_rad=sig_r, prior_sd_m=sd_m,
                            prior_sd_rad=sd_rad).with_loss(self.loss)
        gn = GaussNewton()  # its back-end settings (chunk, compiled) and reweighting rounds, as fit() uses
        x, ok, self.row_weights = robust_gn_estimate(least_squares_backend(problem, gn.chunk, gn.compile), problem,
                                                     gn.robust_rounds, 1e-2, fold["omega"])
        return x, ok, problem.x_names

    def linear_fold(self, fold, sig):
        """The LinearFold of an inner fold (choose_prior's dict) at x_f = its last exact inner fit fold["x_fit"], or
        its frames-only fit when x_fit is None.

        Training rows: the inner fit's problem (same rows, noise weights, free set, prior mean mu), residual r_i and
        Jacobian J_i of row i at x_f, and the robust loss's row weights w_i = w(|r_i|) there (l2: 1; trim: the fit's
        0 or 1), frozen: g = sum w_i J_i' r_i, H = sum w_i J_i' J_i, as the next reweighted Gauss-Newton round from
        x_f would use them. (The loss's curvature along each residual, rho'' = w + s w' clipped at 0, in H instead:
        measured on 7 seed-0 default_method cases: 1.07x to 3400x the exact CV error in 5, equal in 2; not kept.)
        Held-out rows: scaled by sig (positions 1 / sig_pos, rotations 1 / sqrt(mean(sig_rot^2)), exact joints), so
        that a row's squared residual norm is its loss in choose_prior."""
        from kinecal.problems.open_chain_ls import prior_sd_vector
        from kinecal.solvers.methods import GaussNewton, least_squares_backend
        from kinecal.solvers.robust import reweighted, row_norms

        if "linear" not in fold:  # the same problems at every linearisation point
            gn = GaussNewton()
            sig_m, sig_r = fold["frames"].noise  # the inner fit's weights (inner_fit)
            problem = self.spec(fold["train"], sigma_pos_m=sig_m, sigma_rot_rad=sig_r, prior_sd_m=1.0,
                                prior_sd_rad=1.0).with_loss(self.loss)
            val = self.spec(fold["val"], sigma_pos_m=sig[0], joint_noise_rad=None,
                            sigma_rot_rad=float(np.sqrt(np.mean(np.square(sig[1])))))
            unit = replace(self.base_opts, prior_sd_m=1.0, prior_sd_rad=None)
            masks = (np.isfinite(prior_sd_vector(self.chain, unit)),
                     np.isfinite(prior_sd_vector(self.chain, replace(unit, prior_sd_m=None, prior_sd_rad=1.0))))
            fold["linear"] = (problem, least_squares_backend(problem, gn.chunk, gn.compile), val,
                              least_squares_backend(val, gn.chunk, gn.compile), masks)
        problem, be, val, be_v, (is_len, is_ang) = fold["linear"]
        x = np.array(fold["frames"].solution.x if fold["x_fit"] is None else fold["x_fit"], float)
        free = np.asarray(problem.free, bool)
        w0 = problem.w
        r, J = be.jacobian(problem, x)  # N x nr, (N nr) x nx
        J = J[:, free]
        N, nr = r.shape
        loss = self.loss
        if loss.kind == "l2":
            w_row = np.ones(N)
        elif loss.kind == "trim" and fold["x_fit"] is not None:
            w_row = np.asarray(fold["omega"], float)  # the fit's trimmed set
        else:
            w_row = reweighted(loss, row_norms(r, w0), w0)
        wr = np.repeat(w_row, nr)
        g, H = J.T @ (wr * r.ravel()), (J * wr[:, None]).T @ J
        r_v, J_v = be_v.jacobian(val, x)
        d = x - np.asarray(problem.prior_mean, float)
        return LinearFold(g, H, d[free], is_len[free].astype(float), is_ang[free].astype(float), r_v, J_v[:, free], x,
                          free, problem.x_names, None if loss.kind == "l2" else w_row)

    def choose_prior(self, rows, sig, k=None):
        """The prior widths by K-fold cross-validation inside `rows`; returns (choice, scores).

        Score of a candidate = sum over the inner held-out rows of |p_err|^2 / sig_pos^2 + |r_err|^2 / mean(sig_rot^2)
        (pose data), the noise levels `sig` those of `rows`. Candidates: a width pair (L mm on lengths, A mrad on
        angles) and FRAMES_ONLY (the joint parameters at nominal). Search: the diagonal L = A on PRIOR_GRID (a decade
        apart), extended by decades while the best is at an end (within PRIOR_LADDER, 0.001-1000); then a
        coordinate search from the best diagonal pair, one PRIOR_LADDER step (half a decade) at a time in L, then in
        A, while the score drops by at least MOVE_GAIN, until neither moves. The choice is
        (sd [m], sd [rad]), or FRAMES_ONLY when the frames alone score at least as well as every width tried.
        scores: {"L mm, A mrad": score, ..., "frames only": score} in the order tried. k: the inner folds, by
        default 5, or leave-one-out when 5-fold inner training sets (80 % of the rows) would hold fewer measured
        components than free parameters: below that count the width that predicts best for the inner sets is not
        the one for all the rows (measured on a dozen rows: default_method study).

        cfg.prior_score: 'exact' scores each candidate by exact inner refits (inner_fit, warm-started along the
        search). 'linearised': each inner fold is linearised at x_f (linear_fold), first its frames-only fit, and a
        candidate with prior precision P = diag(1 / sd^2) costs one linear solve per fold: the one-step estimate
        dx = -(J'WJ + P)^-1 (J'W r + P (x_f - mu)) (W the robust row weights at x_f, frozen) and the predicted held-out
        residuals r_v + J_v dx, scored as above (_linear_score). The same search runs on these scores; at its choice
        the folds are refitted exactly (started at the one-step estimates) and the search re-run on the new
        linearisation, until it returns its own linearisation point (or a pair already visited: then the visited
        pair with the lowest exact score; at most LINEARISED_PASSES passes). (An exact coordinate search from that
        pair after it, measured on 17 of the default_method cases and both real files: CV and model errors within
        0.01 % of these, the same real-file choices, 3-3.6x the exact fits; not kept.) The table: the last
        linearisation's scores, exact at the linearisation points."""
        n = len(rows)
        if k is None:
            n_free = int(np.count_nonzero(self.spec(rows).free))
            k = n if 0.8 * np.count_nonzero(rows.mask) < n_free else 5
        if n < max(k, 5):  # never shrink the folds silently: a width chosen on 1-row folds is noise
            from kinecal.problems import DataError

            raise DataError(f"--prior auto chooses the prior width by cross-validation inside the {n} training "
                            f"rows: at least {max(k, 5)} rows are needed; give the width (--prior-mm/--prior-deg) or "
                            f"use --prior none")
        idx = np.arange(n)
        folds = []
        for f in range(k):
            tr, va = rows.subset(idx[idx % k != f]), rows.subset(idx[idx % k == f])
            folds.append({"train": tr, "val": va, "frames": self.frames_and_noise(tr, sig, backend="gn"),
                          "omega": None, "x": None, "x_fit": None})

        def losses(x, va):
            """(per held-out row: |p_err|^2 / sig_pos^2 (+ |r_err|^2 / mean(sig_rot^2)), summed over its markers;
            the score: the same summed as it always was, so that the choice's numbers stay bit-identical)."""
            pos, rot = errors(self.chain, x, va)  # one kinematics pass for both
            per_row = np.sum(np.reshape(pos ** 2, (len(va), -1)), axis=1) / sig[0] ** 2
            if rows.kind == "pose":
                per_row = per_row + np.nan_to_num(np.asarray(rot, float) ** 2) / np.mean(np.square(sig[1]))
            total = float(np.sum(pos ** 2) / sig[0] ** 2 + (np.nansum(rot ** 2) / np.mean(np.square(sig[1]))
                                                             if rows.kind == "pose" else 0.0))
            return per_row, total

        scores = {}  # (i, j) ladder indices -> score
        row_scores = {}  # (i, j) -> the per-row inner held-out losses whose sum is the score (rows in fold order)

        def exact(i, j):
            """(score, per-row losses) of the pair by exact inner refits; leaves each fold's fit in fd["x"] (the next
            fit's start) and fd["x_fit"] (a linearisation point)."""
            total, per_row = 0.0, []
            for fd in folds:  # inner fits: the plain GN loop on the same NLP (same optimum, less overhead)
                # robust losses: each fit starts from the fold's previous row weights and estimates
                x, ok, names = self.inner_fit(fd, PRIOR_LADDER[i] * 1e-3, PRIOR_LADDER[j] * 1e-3)
                # the next candidate starts where this one ended (neighbouring widths: a few iterations)
                fd["omega"], fd["x"] = self.row_weights, ({n: float(v) for n, v in zip(names, x)} if ok else None)
                fd["x_fit"] = x
                r, t = losses(x, fd["val"])
                per_row.append(r)
                total += t
            return (total if np.isfinite(total) else np.inf), np.concatenate(per_row)  # a diverged fit: never chosen

        def score(i, j):
            if (i, j) not in scores:
                scores[(i, j)], row_scores[(i, j)] = exact(i, j)
            return scores[(i, j)]

        mode = self.cfg.prior_score
        if mode == "exact":
            cur = _prior_search(score)
        else:  # linearised: one linear solve per candidate, re-linearised at the choice until it repeats
            done = []  # the linearisation points after the first, in order; each has its exact score
            for fd in folds:  # the first: the folds' frames-only fits (the joints at nominal)
                fd["x_fit"], fd["omega"] = None, None
            for _ in range(LINEARISED_PASSES):
                models = [self.linear_fold(fd, sig) for fd in folds]
                lin = {}

                def lin_score(i, j):
                    if (i, j) not in lin:
                        lin[(i, j)], _ = _linear_score(models, PRIOR_LADDER[i] * 1e-3, PRIOR_LADDER[j] * 1e-3)
                    return lin[(i, j)]

                cur = _prior_search(lin_score)
                if done and cur == done[-1]:  # a fixed point: the search from its own fits returns it
                    break
                if cur in done:  # a cycle: the best of its points by their exact scores
                    cur = min(done, key=lambda c: scores[c])
                    break
                for fd, m in zip(folds, models):  # start the exact fits at the one-step estimates (a few rounds)
                    dx = _linear_step(m, PRIOR_LADDER[cur[0]] * 1e-3, PRIOR_LADDER[cur[1]] * 1e-3)
                    if dx is not None and np.all(np.isfinite(dx)):
                        x1 = m.x.copy()
                        x1[m.free] += dx
                        fd["x"], fd["omega"] = dict(zip(m.names, (float(v) for v in x1))), m.w_row
                score(*cur)  # exact inner fits at the new point: the next linearisation point
                done.append(cur)
            else:  # the passes ran out
                cur = min(done, key=lambda c: scores[c])
            exact_scores = dict(scores)
            scores.clear()
            scores.update(lin)
            scores.update(exact_scores)  # the linearisation points' scores are exact
        frames_losses = [losses(fd["frames"][0].x, fd["val"]) for fd in folds]
        frames_rows = np.concatenate([r for r, _ in frames_losses])
        frames_score = sum(t for _, t in frames_losses)
        # the best width pair against frames only, paired on the same inner held-out rows: mean per-row score gain
        # (> 0: the joints help) and its standard error; result.json records it (the default_method study's
        # variant (a), a parsimony test toward frames only, was measured on it and not adopted)
        gain = frames_rows - row_scores[cur]
        self.prior_gain = {"mean": float(np.mean(gain)), "se": float(np.std(gain, ddof=1) / np.sqrt(len(gain))),
                           "rows": int(len(gain))} if np.all(np.isfinite(gain)) and len(gain) > 1 else None
        frames_score = frames_score if np.isfinite(frames_score) else np.inf
        # result.json is strict JSON: a diverged candidate's score is written as null
        table = {f"{PRIOR_LADDER[i]:g} mm, {PRIOR_LADDER[j]:g} mrad": (v if np.isfinite(v) else None)
                 for (i, j), v in scores.items()}
        table[FRAMES_ONLY] = frames_score if np.isfinite(frames_score) else None
        if frames_score <= scores[cur]:
            return FRAMES_ONLY, table
        return (PRIOR_LADDER[cur[0]] * 1e-3, PRIOR_LADDER[cur[1]] * 1e-3), table


def _prior_search(score) -> tuple:
    """The search of Calibrator.choose_prior over PRIOR_LADDER index pairs (i on lengths, j on angles), for a score
    function (i, j) -> float that caches its values: the diagonal i = j on PRIOR_GRID, extended by two ladder steps
    (a decade) while its best is at an end, then a coordinate search from the best diagonal pair, one ladder step at a
    time in lengths then in angles, each move only for a score MOVE_GAIN lower, until neither moves. The pair."""
    # the diagonal, a decade apart (the score need not be unimodal: widths that half-fit large joint errors can
    # predict worse than both ends), extended by decades while its best is at an end
    diag = [PRIOR_LADDER.index(v) for v in PRIOR_GRID]
    for i in diag:
        score(i, i)
    while True:
        b = min(diag, key=lambda i: score(i, i))
        if b == diag[-1] and b + 2 < len(PRIOR_LADDER):
            diag.append(b + 2)
            score(b + 2, b + 2)
        elif b == diag[0] and b - 2 >= 0:
            diag.insert(0, b - 2)
            score(b - 2, b - 2)
        else:
            break
    cur = (b, b)
    moved = True
    while moved:  # coordinate search: lengths, then angles, one ladder step at a time
        moved = False
        for axis in (0, 1):
            for step in (1, -1):
                while True:
                    nxt = list(cur)
                    nxt[axis] += step
                    # a move must gain 1 %: on flat stretches a smaller gain is the inner folds' noise, and
                    # following it walks one width to the ladder's end
                    if not 0 <= nxt[axis] < len(PRIOR_LADDER) or score(*nxt) >= (1 - MOVE_GAIN) * score(*cur):
                        break
                    cur, moved = tuple(nxt), True
    return cur


class LinearFold(NamedTuple):
    """One inner fold linearised at x_f (Calibrator.linear_fold): over the free parameters, the training rows'
    Gauss-Newton terms g = J' W r and H = J' W J (W the robust row weights at x_f), the prior's offset d = x_f - mu and
    which parameters are lengths / angles; the held-out rows' scaled residuals r_v (N_v x nr) and Jacobian J_v
    (N_v nr x n_free) at x_f."""

    g: np.ndarray
    H: np.ndarray
    d: np.ndarray
    is_len: np.ndarray
    is_ang: np.ndarray
    r_v: np.ndarray
    J_v: np.ndarray
    x: np.ndarray  # x_f, every parameter
    free: np.ndarray  # the free mask (g, H, d, J_v's columns)
    names: tuple  # of x
    w_row: np.ndarray  # the training rows' robust weights at x_f (None: l2)


def _linear_step(m, sd_m, sd_rad):
    """The one-step estimate's dx over m's free parameters for the width pair (module: _linear_score), or None when
    H + P is singular."""
    P = m.is_len / sd_m ** 2 + m.is_ang / sd_rad ** 2
    try:
        return -np.linalg.solve(m.H + np.diag(P), m.g + P * m.d)
    except np.linalg.LinAlgError:
        return None


def _linear_score(models, sd_m, sd_rad):
    """(score, per-row losses) of the width pair (sd_m [m] on lengths, sd_rad [rad] on angles) from the inner folds'
    LinearFolds. With P = diag(is_len / sd_m^2 + is_ang / sd_rad^2), the one-step estimate of the fold's MAP fit is
    dx = -(H + P)^-1 (g + P d) and the held-out rows' predicted scaled residuals r_v + J_v dx; a row's loss is its
    squared norm, |p_err|^2 / sig_pos^2 + |r_err|^2 / mean(sig_rot^2), as choose_prior's exact losses."""
    total, per_row = 0.0, []
    for m in models:
        dx = _linear_step(m, sd_m, sd_rad)
        if dx is None:  # singular: no estimate, never chosen
            return np.inf, np.full(sum(len(k.r_v) for k in models), np.inf)
        pred = m.r_v + (m.J_v @ dx).reshape(m.r_v.shape)
        r = np.sum(pred ** 2, axis=1)
        per_row.append(r)
        total += float(np.sum(r))
    return (total if np.isfinite(total) else np.inf), np.concatenate(per_row)


# -------------------------------------------------------------------------------------------------------------
def load_data(cfg: CalibrateOptions, chain, log=print, covariates=()):
    """(train rows, held-out rows or None, truth or None, simulation info). covariates: table columns read after
    the joints (a drift model's, models.drift)."""
    from kinecal.problems import simulate, to_arrays
    from kinecal.problems.measurements import parse_measure

    kind, _ = parse_measure(cfg.measure, chain.markers)
    if cfg.data:
        from kinecal.problems.measurements import read_table

        table = read_table(cfg.data, plain=True)  # (a plain-number CSV without pandas)
        rows = to_arrays(table, chain, cfg.measure, cfg.markers, warn=log, covariates=covariates)
        return rows, None, None
    if covariates:
        raise OptionError(f"--drift {', '.join(covariates)}: simulated data have joint columns only; give --data with "
                          f"the column(s), or drift with a joint")
    rng = np.random.default_rng(cfg.seed)
    Q = simulate.random_configurations(chain, cfg.poses + cfg.holdout, rng)
    truth = simulate.perturbed_parameters(chain, cfg.error_mm * 1e-3, cfg.error_deg * D2R, rng)
    rows = simulate.measure(chain, Q, truth, kind, cfg.noise_mm * 1e-3, cfg.noise_deg * D2R, rng)
    sq = simulated_joint_noise_rad(cfg, chain)
    if sq is not None:  # the readings the job sees are the true joints plus noise (a stream of its own: the other
        # numbers of a seed stay those of exact joints)
        jr = np.random.default_rng([cfg.seed, 18])
        rows = replace(rows, q=rows.q + jr.normal(size=rows.q.shape) * sq)
    if cfg.measure not in ("pose", "position"):
        _, mask = parse_measure(cfg.measure, chain.markers)
        rows = replace(rows, mask=np.tile(mask.astype(float), (len(rows), 1)))
    idx = np.arange(len(rows))
    return rows.subset(idx[: cfg.poses]), (rows.subset(idx[cfg.poses:]) if cfg.holdout else None), truth


def simulated_joint_noise_rad(cfg, chain):
    """sd per joint [rad] of the simulated joint readings' noise (--joint-noise-sim-deg, else the --joint-noise
    value; None: exact readings)."""
    if cfg.joint_noise_sim_deg is not None:
        return np.full(chain.n_joints, cfg.joint_noise_sim_deg * D2R) if cfg.joint_noise_sim_deg > 0 else None
    s = joint_noise_rad(chain, parse_joint_noise(cfg.joint_noise))
    return s if s is not None and np.any(s > 0) else None


def _prior_mode(cfg):
    if cfg.prior_mm is not None or cfg.prior_deg is not None:
        return "given"
    if cfg.prior == "default":
        return "auto" if cfg.data else "none"
    return cfg.prior


def calibrate(options: CalibrateOptions | None = None, *, log=None, command=None, config=None, on_fitted=None,
              **kwargs):
    """Calibrate a serial robot; returns a Calibration. ``kwargs`` are the options (CalibrateOptions field names,
    the CLI flags with underscores); ``options`` a CalibrateOptions to start from. ``log``: a callable for progress
    messages (None: silent). ``command`` / ``config``: the command line and config file, recorded as provenance.
    ``on_fitted(columns, title)``: called once the main fit is done, before the cross-validation, with the
    residuals table's columns and the residual figure's title (the Calibration's own; kinecal calibrate hands
    them to its figure worker there, which draws while the folds run).
    Raises SolveFailed (with ``.calibration``) when the solve does not converge; input errors name the culprit.
    ``jobs`` (an option): the --cv folds run beside the main fit on forked processes (studies.parallel), with the
    numbers of the serial run."""
    from .parallel import FoldUnits

    with FoldUnits() as units:  # (its workers are stopped however this returns)
        return _calibrate(units, options, log=log, command=command, config=config, on_fitted=on_fitted, **kwargs)


def _calibrate(units, options, *, log, command, config, on_fitted=None, **kwargs):
    if kwargs:
        try:
            options = CalibrateOptions.from_mapping(kwargs, where="calibrate()", base=options)
        except TypeError as e:
            raise OptionError(str(e)) from None
    cfg = options or CalibrateOptions()
    from .datasets import resolve  # kinecal-data:NAME -> the installed file

    cfg = replace(cfg, robot=resolve(cfg.robot, "robot"), data=resolve(cfg.data, "data"))
    xacro_source = None
    if str(cfg.robot).endswith(".xacro"):  # expanded once; the URDF it gives serves the fit and the exports
        from kinecal.models.xacro_input import urdf_from_xacro

        xacro_source = {"path": cfg.robot, "sha256": sha256_file(cfg.robot) if os.path.isfile(cfg.robot) else None,
                        "xacro_args": list(cfg.xacro_arg), "package_dirs": list(cfg.package_dir)}
        cfg = replace(cfg, robot=urdf_from_xacro(cfg.robot, cfg.xacro_arg, cfg.package_dir))
    elif cfg.xacro_arg or cfg.package_dir:
        raise OptionError(f"--xacro-arg and --package-dir apply to a .xacro --robot, not {cfg.robot}")
    if cfg.mechanism:
        raise OptionError("calibrate() is for serial chains; a closed-loop mechanism is calibrated by "
                          "kinecal.studies.closed_calibration.calibrate_closed")
    log = log or (lambda *a, **k: None)
    from kinecal.models import load_robot

    t_start = time.perf_counter()
    for plug in cfg.plugin:
        load_plugin(plug)
    chain = load_robot(cfg.robot, cfg.base_frame, cfg.tool_frame, cfg.model, cfg.markers, cfg.compliance,
                       warn=log)
    if cfg.export_ur_kinematics:  # a robot that is not a UR arm: said before the fit, not after
        from kinecal.models.ros_export import check_ur_joints

        check_ur_joints((j.name, j.kind == "R") for j in chain.skeleton.joints)
    if cfg.drift:
        from kinecal.models.drift import covariate_columns, parse_drift, with_drift

        if cfg.export_urdf or cfg.export_dh or cfg.export_ur_kinematics or cfg.export_ros_frames:
            raise OptionError("--drift: the calibrated parameters vary with a covariate, the exports hold constants; "
                              "calibrate without --drift to export")
        terms = [parse_drift(t) for t in cfg.drift]
        train, hold, truth = load_data(cfg, chain, log, covariates=covariate_columns(chain, terms))
        base = chain
        chain = with_drift(chain, terms, train.q)  # c_ref: the training rows' mean of each covariate
        if truth is not None:  # simulated with a constant robot: its coefficients are zero
            truth = np.concatenate([truth, np.zeros(len(chain.params) - len(base.params))])
    else:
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

    held = f" + {len(hold)} held-out" if hold is not None else ""
    log(f"kinecal calibrate: {chain.name} {chain.skeleton.base_frame} -> {chain.skeleton.tool_frame}, {chain.model} "
        f"({len(chain.params)} parameters); {len(train)} training{held} {kind} rows; prior {mode}")
    if cfg.data and not cfg.no_plausibility:  # units, before any fit
        from kinecal.problems.measurements import check_plausibility

        for w in check_plausibility(chain, train):
            log(w)
    # the frames-only fit and the noise levels, once: the plausibility check, the prior choice and the fit share them
    frames = cal.frames_and_noise(train, sim_sig)
    if cfg.data and not cfg.no_plausibility:
        check_frames_residual(chain, frames[0], train)
    if 2 <= cfg.cv <= len(train):  # the folds start now, beside the main fit: each reads only the state of here
        units.start(partial(cv_fold, cal, cal.chain, train, fold_of_rows(len(train), cfg.cv, cfg.cv_seed), sim_sig,
                            prior_for), cfg.cv, cfg.jobs)
    # errors in variables, in this order: the joint noise (with the sensor levels it implies), the prior, the fit
    joint_noise = None
    jn_mode = parse_joint_noise(cfg.joint_noise)
    if jn_mode == "auto":
        frames, s_hat, joint_noise = cal.estimate_joint_noise(train, sim_sig, frames=frames)
        log(f"joint noise by maximum likelihood: {np.degrees(s_hat[0]):.4g} deg on every joint (with the sensor "
            f"noise {frames.noise[0] * 1e3:.3g} mm)")
    elif jn_mode is not None:
        joint_noise = {"mode": "given", "notices": []}
    if joint_noise is not None and sim_sig is None and cal.noise_floor:
        joint_noise["notices"].append(
            f"sensor noise: the {' and '.join(cal.noise_floor)} level is at its floor (10 % of the residual level): "
            f"the joint noise explains nearly all of the residuals, these rows do not resolve the sensor noise (the "
            f"level {frames.noise[0] * 1e3:.3g} mm is an upper bound)")
    for n in (joint_noise or {}).get("notices", ()):
        log(f"notice: {n}")
    cal.prior_gain = None
    prior_s, prior_scores = prior_for(train, frames[1])
    prior_gain = cal.prior_gain  # (the cross-validation's choices overwrite it)
    if prior_scores is not None:
        log(f"prior chosen by nested cross-validation over {len(prior_scores)} candidates: {prior_text(prior_s)}"
            + (" (the data do not support the joint parameters: the frames-only model is the answer)"
               if prior_s == FRAMES_ONLY else ""))
    fr, res, sig = cal.fit(train, prior_s, frames=frames)
    if joint_noise is not None:
        joint_noise["deg"] = {j.name: float(np.degrees(v)) for j, v in
                              zip(chain.skeleton.joints, cal.base_opts.joint_noise_rad)}
    row_weights = cal.row_weights
    outliers = [] if row_weights is None else [
        {"row": int(train.index[i]), "weight": float(w)} for i, w in enumerate(row_weights) if w < 0.5]
    from .terminal import notice_line, outliers_line  # long lists summarised in one line unless --verbose

    if outliers:
        log(outliers_line(outliers, cal.loss, cfg.verbose))
    for n in res.notices:
        log(notice_line(n, cfg.verbose))
    # each set's errors and kinematics once: the metrics here, the residuals table of save() (row_kinematics)
    kin = {(name, which): (np.array(x, float), *kinematics_and_errors(chain, x, rows))
           for name, rows in (("train", train), ("holdout", hold)) if rows is not None
           for which, x in (("calibrated", res.x), ("frames_only", fr.x))}
    for key in [k for k in kin if k[1] == "frames_only"]:  # (the table reads the calibrated kinematics only)
        kin[key] = (*kin[key][:3], None)
    metrics = {"train": rms_metrics(*kin["train", "calibrated"][1:3]),
               "train_frames_only": rms_metrics(*kin["train", "frames_only"][1:3])}
    if hold is not None:
        metrics["nominal"] = rms_metrics(*kin["holdout", "frames_only"][1:3])
        metrics["holdout"] = rms_metrics(*kin["holdout", "calibrated"][1:3])
    else:
        metrics["nominal"], metrics["holdout"] = None, None
    if on_fitted is not None:
        on_fitted(residual_columns(chain, res.x, fr.x, train, hold, kin),
                  residual_title(cfg.robot, cfg.model, cfg.measure, len(train)))
    cv = None
    if cfg.cv:
        cv = cross_validate(cal, train, cfg.cv, mode, sim_sig, prior_for, log, seed=cfg.cv_seed, units=units)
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
                  "score": cfg.prior_score if mode == "auto" else None,  # how the nested choice scored its widths
                  "cv_scores": None if prior_scores is None else {str(k): v for k, v in prior_scores.items()},
                  "gain_over_frames_only": prior_gain},
        "noise_estimate": {"pos_mm": sig[0] * 1e3,
                           "rot_deg_per_axis": np.degrees(np.broadcast_to(sig[1], 3)).tolist() if kind == "pose" else None},
        "metrics": metrics, "warnings": list(res.warnings), "loss": str(cal.loss), "outliers": outliers,
        "notices": [{"kind": n.kind, "message": n.message} for n in res.notices],  # the warnings with their kind
        "parameters": [{"name": n, "unit": u, "nominal": float(nom), "estimate": float(e),
                        "std": None if not np.isfinite(s) else float(s),
                        **({"truth": float(truth[k])} if truth is not None else {})}
                       for k, (n, u, nom, e, s) in enumerate(zip(res.names, res.units, chain.params.nominal, res.x,
                                                                  res.std_errors))],
        "cv_folds": None if cv is None else cv["folds"],
    }
    # structured facts (additions to the keys above, which keep their values)
    summary["prior"]["per_fold"] = None if cv is None else [{"fold": f["fold"], **f["prior"]} for f in cv["folds"]]
    summary.update({
        "kinecal_version": kinecal_version(),
        "skeleton_sha256": skeleton_digest(chain),
        "provenance": provenance(cfg, command, config),
        "identifiability": identifiability_record(res),
        "n_observations": int(np.count_nonzero(train.mask)),
        "robust": {"loss": str(cal.loss), "row_weights": None if row_weights is None else [
            {"row": int(train.index[i]), "weight": float(w)} for i, w in enumerate(row_weights)]},
        "cv_rows": None if cv is None else _records(cv["rows"]),
        "joint_noise": joint_noise,  # errors in variables: None (exact joints), or the sd per joint [deg]
    })
    if cfg.drift:  # the terms with their reference values (the coefficients are among the parameters)
        summary["drift"] = chain.record()
    if xacro_source is not None:  # the robot file above is the expanded URDF; what it was expanded from
        summary["provenance"]["files"]["xacro"] = xacro_source
    calibration = Calibration(options=cfg, chain=chain, solution=res, frames_solution=fr, train=train, holdout=hold,
                              truth=truth, noise=sig, result=summary, cv_rows=None if cv is None else cv["rows"],
                              cv_parameters=None if cv is None else cv["estimates"], row_kinematics=kin)
    if not summary["success"]:
        raise SolveFailed(f"the solve did not converge ({res.status}); nothing written as a result", summary,
                          calibration)
    if cfg.export_urdf or cfg.export_dh or cfg.export_ur_kinematics or cfg.export_ros_frames:
        from kinecal.models.urdf_export import export_results

        summary["exports"] = export_results(chain, res.x, cfg.robot, cfg.export_urdf, cfg.export_dh, log=log,
                                            ur_out=cfg.export_ur_kinematics, ros_dir=cfg.export_ros_frames)
    return calibration


FRAMES_RESIDUAL_FRACTION = 0.25  # of the reach: no robot's nominal model is that far from its measurements


def reach_m(chain) -> float:
    """The sum of the joint-to-joint distances of the chain's skeleton [m] (a bound on how far the tool can be
    from the first joint)."""
    return float(sum(np.linalg.norm(np.asarray(T, float)[:3, 3]) for T in chain.skeleton.constants))


def check_frames_residual(chain, frames_solution, rows):
    """After the base and tool frames are fitted, a residual that is a large fraction of the robot's reach means
    data that are not of this robot and these frames, or in other units: a DataError, not a calibration."""
    from kinecal.problems import DataError

    pos, _ = errors(chain, frames_solution.x, rows)
    rms, reach = float(np.sqrt(np.mean(pos ** 2))), reach_m(chain)
    if reach > 0 and rms > FRAMES_RESIDUAL_FRACTION * reach:
        raise DataError(f"after fitting the base and tool frames the position residual is {rms * 1e3:.0f} mm RMS, "
                        f"{100 * rms / reach:.0f} % of the reach of {chain.skeleton.base_frame} -> "
                        f"{chain.skeleton.tool_frame} ({reach * 1e3:.0f} mm): the data do not fit this chain (wrong "
                        f"frames, or units: declare them with column suffixes such as x_mm, elbow_joint_deg or a "
                        f"'# units: length=mm angle=deg' header); --no-plausibility skips this check")


def _records(columns: dict) -> list:
    """Columns (name -> numpy array) as JSON records, NaN as null (result.json stays strict JSON); numpy values as
    Python's int and float (DataFrame.to_dict(orient="records") gives the same)."""
    lists = {k: np.asarray(v).tolist() for k, v in columns.items()}
    n = len(next(iter(lists.values()))) if lists else 0
    return [{k: (None if isinstance(v[i], float) and not np.isfinite(v[i]) else v[i]) for k, v in lists.items()}
            for i in range(n)]


def kinecal_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("kinecal")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown"


def sha256_file(path) -> str:
    """sha256 of a file's bytes, read in 1 MiB blocks (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_record(path) -> dict | None:
    """{'path', 'sha256'} of a file that exists, else None."""
    return {"path": os.fspath(path), "sha256": sha256_file(path)} if path and os.path.isfile(path) else None


def provenance_record(options: dict, files: dict, command=None, config=None) -> dict:
    """The provenance every job writes into result.json: version, command line (argv list) or config file
    ({'path', 'sha256'}), date (UTC, seconds), the input files' records and the options as JSON-ready data."""
    return {"kinecal_version": kinecal_version(), "command": None if command is None else [str(a) for a in command],
            "config": file_record(config),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "files": files, "options": options}


def provenance(cfg: CalibrateOptions, command=None, config=None) -> dict:
    """What produced a calibration: provenance_record with the data and robot files' hashes and cfg's options."""
    options = {k: v for k, v in cfg.to_json().items() if k != "jobs"}  # how many processes ran it changes nothing
    return provenance_record(options, {"data": file_record(cfg.data), "robot": file_record(cfg.robot)},
                             command, config)


def skeleton_digest(chain) -> str:
    """sha256 of the chain's nominal geometry (joint names, kinds and axes, the constant transforms between them,
    rounded to 1e-12): what a later `kinecal check` compares so that corrections are never read against another
    robot's nominal model (a UR5 description and a UR10 one share every joint and frame name)."""
    import hashlib

    h = hashlib.sha256()
    for j in chain.skeleton.joints:
        h.update(repr((j.name, j.kind, tuple(np.round(np.asarray(j.axis, float), 12).tolist()))).encode())
    for T in chain.skeleton.constants:
        h.update((np.round(np.asarray(T, float), 12) + 0.0).tobytes())  # + 0.0: -0.0 and 0.0 hash alike
    return h.hexdigest()


def identifiability_record(res) -> dict:
    """The unidentifiable parameters as data: each with why (unobserved, confounded), what absorbs it, and how it
    was handled (fixed at its start value, or set by the prior)."""
    out, seen = [], set()
    for n in res.notices:
        if n.kind not in ("fixed_unidentifiable", "prior_only"):
            continue
        for p in n.parameters:
            seen.add(p.name)
            out.append({"name": p.name, "reason": p.reason, "confounded_with": list(p.confounded_with),
                        "handled": "fixed" if n.kind == "fixed_unidentifiable" else "prior"})
    for name in res.unidentifiable:
        if name not in seen:
            out.append({"name": name, "reason": "confounded", "confounded_with": [],
                        "handled": "fixed" if name in res.fixed_by_diagnostic else "prior"})
    return {"rank": int(res.rank), "n_free": int(res.free.sum()), "unidentifiable": out}


def prior_text(s) -> str:
    """A prior choice for people: 'none', 'frames only' or 'L mm, A mrad' (sd on lengths and on angles)."""
    if s is None or s == FRAMES_ONLY:
        return "none" if s is None else FRAMES_ONLY
    sm, sr = s if isinstance(s, tuple) else (s * 1e-3, s * 1e-3)
    return f"{sm * 1e3:.3g} mm, {sr * 1e3:.3g} mrad"


def _prior_json(s):
    if s is None:
        return {"sd_mm": None, "sd_deg": None}
    if s == FRAMES_ONLY:  # a prior of width zero on the joint parameters
        return {"sd_mm": 0.0, "sd_deg": 0.0, "frames_only": True}
    sm, sr = s if isinstance(s, tuple) else (s * 1e-3, s * 1e-3)
    return {"sd_mm": sm * 1e3, "sd_deg": float(np.degrees(sr))}


class SolveFailed(RuntimeError):
    """The solve did not converge: nothing is a result. ``summary`` / ``calibration``: what was computed."""

    def __init__(self, msg, summary=None, calibration=None):
        super().__init__(msg)
        self.summary, self.calibration = summary, calibration


def fold_of_rows(n, k, seed=None) -> np.ndarray:
    """The fold of each of n rows: row i in fold i mod K, or (seed given) a seeded random assignment with the same
    fold sizes."""
    folds = np.arange(n) % k
    return folds if seed is None else np.random.default_rng(seed).permutation(folds)


def cv_fold(cal, chain, rows, fold, sim_sig, prior_for, f) -> dict:
    """Cross-validation fold f of `rows` (fold: each row's fold, fold_of_rows): its frames and noise levels, prior
    choice and fit from its training rows only, and the errors of both fits on its held-out rows, as plain data
    (a forked worker sends it back: studies.parallel). `chain`: the job's chain (a drift model's references are
    set again from the training rows); the Calibrator's state is restored after, so the fold reads only what the
    job's start left there (the fold's joint noise, with --joint-noise auto, is estimated again first)."""
    idx = np.arange(len(rows))
    tr, va = rows.subset(idx[fold != f]), rows.subset(idx[fold == f])
    opts0 = cal.base_opts
    try:
        if hasattr(chain, "with_references"):  # a drift model: each c_ref the mean of the fold's training rows
            cal.chain = chain.with_references(tr.q)
        frames = cal.fold_frames(tr, sim_sig)  # once per fold, shared by the prior choice and the fit
        cal.prior_gain = None
        s, _ = prior_for(tr, frames[1])
        fr, res, _ = cal.fit(tr, s, frames=frames)
        p1, r1 = errors(cal.chain, fr.x, va)
        p2, r2 = errors(cal.chain, res.x, va)
        return {"prior": s, "x": np.array(res.x, float), "frames_only": (p1, r1), "calibrated": (p2, r2),
                "success": bool(res.success and fr.success), "joint_noise_rad": cal.base_opts.joint_noise_rad,
                "prior_gain": cal.prior_gain, "drift": cal.chain.record() if hasattr(chain, "with_references")
                else None}
    finally:
        cal.base_opts, cal.chain = opts0, chain


def cross_validate(cal, rows, k, mode, sim_sig, prior_for, log, seed=None, units=None):
    """K-fold CV (fold_of_rows); every fold's choices (prior width included, a drift model's references c_ref)
    from its training rows only (cv_fold). units: a started studies.parallel.FoldUnits whose results are these
    folds' (forked workers), else the folds run here, one after the other."""
    n = len(rows)
    if k < 2 or k > n:
        from kinecal.problems import DataError

        raise DataError(f"--cv {k}: need 2 <= K <= {n} (the number of rows)")
    fold = fold_of_rows(n, k, seed)
    if units is None or units.work is None:
        from .parallel import FoldUnits

        units = FoldUnits().start(partial(cv_fold, cal, cal.chain, rows, fold, sim_sig, prior_for), k, jobs=1)
    estimates = []
    pos_f, rot_f, pos_c, rot_c, folds, per_row = [], [], [], [], [], []
    chain = cal.chain
    for f, out in enumerate(units.results()):
        va = rows.subset(np.arange(n)[fold == f])
        s = out["prior"]
        estimates.append(out["x"])
        (p1, r1), (p2, r2) = out["frames_only"], out["calibrated"]
        pos_f.append(p1), rot_f.append(r1), pos_c.append(p2), rot_c.append(r2)
        K = len(p1) // len(va)  # position data: one error per marker
        m = len(p1)
        per_row.append({
            "row": np.repeat(va.index, K).astype(int), "marker": np.tile(np.asarray(chain.markers, np.int64), len(va))
            if K > 1 else np.full(m, chain.markers[0], np.int64), "fold": np.full(m, f, np.int64),
            "pos_mm_frames_only": p1 * 1e3, "pos_mm_calibrated": p2 * 1e3,
            "rot_deg_frames_only": np.degrees(r1) if K == 1 else np.full(m, np.nan),
            "rot_deg_calibrated": np.degrees(r2) if K == 1 else np.full(m, np.nan)})
        jn = out["joint_noise_rad"]
        folds.append({"fold": f, "rows": [int(i) for i in rows.index[fold == f]], "prior": _prior_json(s),
                      "frames_only": rms_metrics(p1, r1), "calibrated": rms_metrics(p2, r2),
                      "success": out["success"],
                      "joint_noise_deg": None if jn is None else [float(np.degrees(v)) for v in jn][: chain.n_joints]})
        if out["prior_gain"] is not None:  # --prior auto: the nested choice's per-row gain over frames only
            folds[-1]["prior_gain_over_frames_only"] = out["prior_gain"]
        if out["drift"] is not None:
            folds[-1]["drift"] = out["drift"]  # the fold's references
        log(f"  cv fold {f + 1}/{k}: frames only {folds[-1]['frames_only']['pos_rms_mm']:.3f} mm, "
            f"calibrated {folds[-1]['calibrated']['pos_rms_mm']:.3f} mm (prior {prior_text(s)})")
    cat = np.concatenate
    columns = {c: cat([t[c] for t in per_row]) for c in per_row[0]}
    order = np.lexsort((columns["marker"], columns["row"]))  # by row, then marker (each pair once: no ties)
    return {"frames_only": rms_metrics(cat(pos_f), cat(rot_f)), "calibrated": rms_metrics(cat(pos_c), cat(rot_c)),
            "folds": folds, "estimates": np.array(estimates, float), "per_row_pos_mm": (cat(pos_c) * 1e3).tolist(),
            "rows": {c: v[order] for c, v in columns.items()}}


def _atomic(path, write):
    """write(tmp_path) then rename: a reader never sees a half-written file (models.common.atomic_write)."""
    from kinecal.models.common import atomic_write

    atomic_write(path, write, binary_path=True)


def residual_title(robot, model, measure, n_train) -> str:
    """The residual figure's title."""
    return (f"{os.path.basename(robot)} ({model} model, {measure} data, {n_train} training rows): per-row error, "
            f"frames only vs calibrated")


def residual_columns(chain, x, x_frames, train, holdout, known=None) -> dict:
    """The columns of the residuals table (residuals.csv, the residual figure) as numpy arrays, training rows then
    held-out: per row and marker the position error [mm] and rotation error [deg] of the frames-only fit (x_frames)
    and of the calibration (x), the measured point [mm] and the calibrated error vector [mm]. known: {(set, which):
    (x, pos, rot, fk)} of kinematics_and_errors already computed (used when computed at that very x)."""
    known = known or {}
    sets = [("train", train)] + ([("holdout", holdout)] if holdout is not None else [])
    tabs = []

    def kin(name, which, x, rows):  # (pos, rot, fk), from calibrate() when computed at this very x
        hit = known.get((name, which))
        if hit is not None and np.array_equal(hit[0], np.asarray(x, float)):
            return hit[1:]
        return kinematics_and_errors(chain, x, rows)

    for name, rows in sets:
        p0, r0, _ = kin(name, "frames_only", x_frames, rows)
        p1, r1, fk = kin(name, "calibrated", x, rows)
        K = len(p0) // len(rows)
        if rows.kind == "pose":
            meas = rows.y[:, None, :3]
            est = fk[:, None, :3, 3]
        else:
            meas = rows.y.reshape(len(rows), K, 3)
            est = fk
        d = (est - meas).reshape(-1, 3) * 1e3
        m = meas.reshape(-1, 3) * 1e3
        n = len(p0)
        tabs.append({"set": np.full(n, name, dtype=object), "row": np.repeat(rows.index, K),
                     "marker": np.tile(chain.markers, len(rows)) if K > 1 else np.full(n, chain.markers[0]),
                     "pos_mm_frames_only": p0 * 1e3, "pos_mm_calibrated": p1 * 1e3,
                     "rot_deg_frames_only": np.degrees(r0) if K == 1 else np.full(n, np.nan),
                     "rot_deg_calibrated": np.degrees(r1) if K == 1 else np.full(n, np.nan),
                     "x_mm": m[:, 0], "y_mm": m[:, 1], "z_mm": m[:, 2],
                     "dx_mm": d[:, 0], "dy_mm": d[:, 1], "dz_mm": d[:, 2]})
    return {c: np.concatenate([t[c] for t in tabs]) for c in tabs[0]}


class Calibration:
    """One calibration: the chain, the options it ran with, the Solution of the calibrated model (and of the
    frames-only fit), the data, and its tables.

    result:      the dict written as result.json (metrics, parameters, identifiability, provenance, ...)
    metrics:     {'nominal', 'train', 'train_frames_only', 'holdout', 'cv'}: {pos_rms_mm, rot_rms_deg} or None
    parameters:  DataFrame, one row per parameter: name, unit, nominal, estimate, std, [truth], identifiable,
                 confounded_with (the identifiable parameters that absorb an unidentifiable one)
    rows:        DataFrame, one row per data row and marker (training, then held-out): set, row, marker, errors
                 frames only and calibrated [mm, deg], measured point and calibrated error vector [mm], robust_weight
    cv_rows:     DataFrame (None without cross-validation), one row per data row and marker: its fold and held-out
                 errors [mm, deg], frames only and calibrated; a paired comparison with another model or tool
                 on the same folds is a merge on 'row'
    cv_parameters: DataFrame (None without cross-validation), one row per fold: the parameter estimates that
                 predicted that fold's held-out rows (fitted on the other folds only)
    The two cv tables are built when first read (the job itself writes them without pandas).
    """

    def __init__(self, options, chain, solution, frames_solution, train, holdout, truth, noise, result, cv_rows,
                 cv_parameters=None, row_kinematics=None):
        """cv_rows: the per-row held-out columns (name -> array, cross_validate's "rows"); cv_parameters: the folds'
        estimates (folds x parameters, in chain.params order); both None without cross-validation."""
        self.options, self.chain, self.solution, self.frames_solution = options, chain, solution, frames_solution
        self.train, self.holdout, self.truth, self.noise, self.result = train, holdout, truth, noise, result
        self._cv_columns, self._cv_estimates = cv_rows, cv_parameters
        # {(set, 'calibrated' | 'frames_only'): (x, pos, rot, fk)} from calibrate(): used while x is still the
        # solution's (the residuals table then evaluates nothing twice)
        self._kin = row_kinematics or {}
        self.saved_to = None

    # -- tables ------------------------------------------------------------------------------------------------
    @property
    def has_cv(self) -> bool:
        """Whether the job cross-validated (cv_rows and cv_parameters are tables, not None)."""
        return self._cv_columns is not None

    @cached_property
    def cv_rows(self):
        if self._cv_columns is None:
            return None
        import pandas as pd

        return pd.DataFrame(self._cv_columns)

    @cached_property
    def cv_parameters(self):
        if self._cv_estimates is None:
            return None
        import pandas as pd

        return pd.DataFrame(self._cv_estimates, columns=list(self.chain.params.names)).rename_axis("fold")

    @property
    def metrics(self) -> dict:
        return self.result["metrics"]

    @property
    def parameters(self):
        import pandas as pd

        df = pd.DataFrame(self.result["parameters"])
        ident = self.result["identifiability"]
        unid = {u["name"]: u for u in ident["unidentifiable"]}
        free = dict(zip(self.solution.names, self.solution.free))
        df["identifiable"] = [bool(free[n]) and n not in unid for n in df["name"]]
        df["confounded_with"] = [tuple(unid[n]["confounded_with"]) if n in unid else () for n in df["name"]]
        return df

    def residuals_table(self):
        """residuals.csv: per row and marker the error sizes, the measured point and the calibrated error vector."""
        import pandas as pd

        return pd.DataFrame(self._residual_columns())

    def _residual_columns(self) -> dict:
        """The columns of residuals_table as numpy arrays (training rows, then held-out), without pandas."""
        return residual_columns(self.chain, self.solution.x, self.frames_solution.x, self.train, self.holdout,
                                self._kin)

    @property
    def rows(self):
        df = self.residuals_table()
        w = self.solution.row_weights
        weight = {} if w is None else dict(zip(self.train.index.tolist(), np.asarray(w, float).tolist()))
        df["robust_weight"] = [weight.get(r, 1.0) if s == "train" else np.nan for s, r in zip(df["set"], df["row"])]
        return df

    # -- outputs -----------------------------------------------------------------------------------------------
    def _title(self):
        return residual_title(self.result["robot"], self.result["model"], self.result["measure"], len(self.train))

    def save(self, out_dir: str, pdf: bool | None = None, figure_worker=None) -> str:
        """Write result.json (last: its presence means success), parameters.csv, covariance.csv, residuals.csv,
        residuals_cv.csv (with cross-validation) and the residual figure (PNG; PDF too with `pdf`, by default the
        option ``pdf``) to out_dir, atomically. The tables are written without pandas (csv_table: the same bytes as
        DataFrame.to_csv), so a run on simulated data never imports it. figure_worker: a started
        figure_worker.FigureWorker draws the figure (the same bytes) while the tables are written here; without one
        it is drawn in this process. A figure that cannot be drawn or written is a style.FigureError (no
        result.json)."""
        from .csv_table import write_csv
        from .style import render_residual_figure

        res = self.solution
        os.makedirs(out_dir, exist_ok=True)
        remove_stale_results(out_dir)  # nothing of a previous run may sit beside these results
        df = self._residual_columns()
        pdf = self.options.pdf if pdf is None else pdf
        stem, title = os.path.join(out_dir, "residuals"), self._title()
        # the figure worker asked first (unless the job asked already, with these columns, through on_fitted before
        # the cross-validation): it draws while the tables below are written
        if figure_worker is not None and not figure_worker.asked(df, title, stem, bool(pdf)):
            figure_worker.residual_figure(df, title, stem, pdf=bool(pdf))
        params = self.result["parameters"]
        keys = list(dict.fromkeys(k for p in params for k in p))  # the columns DataFrame(records) would make
        _atomic(os.path.join(out_dir, "parameters.csv"),
                lambda t: write_csv(t, {k: [p.get(k) for p in params] for k in keys}))
        if res.covariance is not None:
            names = [n for n, f in zip(res.names, res.free) if f]
            cov = np.asarray(res.covariance)
            _atomic(os.path.join(out_dir, "covariance.csv"),
                    lambda t: write_csv(t, {n: cov[:, k] for k, n in enumerate(names)}, index=names))
        _atomic(os.path.join(out_dir, "residuals.csv"), lambda t: write_csv(t, df))
        if self.has_cv:
            _atomic(os.path.join(out_dir, "residuals_cv.csv"), lambda t: write_csv(t, self._cv_columns))
        if figure_worker is None:
            render_residual_figure(df, title, stem, pdf=bool(pdf))
        else:
            figure_worker.wait()

        def dump(t):
            with open(t, "w") as f:
                json.dump(self.result, f, indent=1)

        if self.result["success"]:  # its presence means success
            from .interrupts import check

            check()  # (a Ctrl-C that CasADi swallowed on the way: not a result)
            _atomic(os.path.join(out_dir, "result.json"), dump)
        self.saved_to = out_dir
        return out_dir

    def export_urdf(self, path: str) -> dict:
        """The calibrated URDF (any model structure; URDF robots), checked by loading it with pinocchio."""
        from kinecal.models.urdf_export import export_results

        return export_results(self.chain, self.solution.x, self.options.robot, path, None, log=lambda *a: None)

    def export_dh(self, path: str) -> dict:
        """The calibrated DH table (dh, mdh, xdh and plugged-in structures that describe DH rows)."""
        from kinecal.models.urdf_export import export_results

        return export_results(self.chain, self.solution.x, self.options.robot, None, path, log=lambda *a: None)

    def export_ur_kinematics(self, path: str, **kw) -> dict:
        """ur_description's kinematics parameters file of a calibrated UR arm (models.ros_export), checked: its
        numbers, composed as ur_description's xacro does, reproduce the calibrated FK to 1e-9 m."""
        from kinecal.models.ros_export import export_ur_kinematics

        return export_ur_kinematics(self.chain, self.solution.x, self.options.robot, path, **kw)

    def export_ros_frames(self, out_dir: str, **kw) -> dict:
        """The ROS frame files (joint origins, static transforms of the base and tool frames, URDF snippet) in
        out_dir (models.ros_export)."""
        from kinecal.models.ros_export import export_ros_frames

        return export_ros_frames(self.chain, self.solution.x, self.options.robot, out_dir, **kw)

    def report(self, path: str) -> str:
        """A self-contained HTML report (the result is saved next to it first when it was not saved yet)."""
        from .report import write_report

        if self.saved_to is None:
            self.save(os.path.join(os.path.dirname(os.path.abspath(path)), "calibration"))
        return write_report(self.saved_to, path)

    def plot(self):
        """Matplotlib figures (returned, not saved): per-row errors before/after, and with cross-validation the
        per-row held-out errors by fold."""
        from .style import plt, residual_plot

        figs = {"residuals": residual_plot(self.residuals_table(), self._title())}
        if self.has_cv:
            p = plt()
            d = self.cv_rows
            has_rot = d["rot_deg_calibrated"].notna().any()
            fig, axes = p.subplots(1, 2 if has_rot else 1, figsize=(9 if has_rot else 5.5, 3.4), squeeze=False)
            for ax, (q, unit) in zip(axes[0], [("pos", "mm"), ("rot", "deg")][: 2 if has_rot else 1]):
                x = np.arange(len(d))
                ax.plot(x, d[f"{q}_{unit}_frames_only"], "o", ms=3.5, color="#999999", label="frames only")
                ax.scatter(x, d[f"{q}_{unit}_calibrated"], s=14, marker="s", c=d["fold"], cmap="tab10",
                           label="calibrated (colour: fold)")
                ax.set_xlabel("measurement row")
                ax.set_ylabel(f"held-out {'position' if q == 'pos' else 'rotation'} error [{unit}]")
                ax.set_ylim(bottom=0)
                ax.legend()
            fig.suptitle(f"{os.path.basename(self.result['robot'])}: per-row held-out error, "
                         f"{self.options.cv}-fold cross-validation")
            figs["cv_rows"] = fig
        return figs

    def summary_table(self):
        """A small DataFrame: RMS errors [mm, deg] of each metric that was computed."""
        import pandas as pd

        rows = []
        for label, key in (("nominal (held-out)", "nominal"), ("frames only (train)", "train_frames_only"),
                           ("calibrated (train)", "train"), ("calibrated (held-out)", "holdout")):
            if self.metrics.get(key):
                rows.append({"metric": label, **self.metrics[key]})
        if self.metrics.get("cv"):
            rows += [{"metric": "cv frames only", **self.metrics["cv"]["frames_only"]},
                     {"metric": "cv calibrated", **self.metrics["cv"]["calibrated"]}]
        return pd.DataFrame(rows)

    def __repr__(self):
        m = self.metrics
        best = (m.get("cv") or {}).get("calibrated") or m.get("holdout") or m.get("train")
        return (f"Calibration({self.result['robot']!r}, model={self.result['model']}, {self.result['measure']} data, "
                f"{len(self.train)} rows, rank {self.result['rank']}, pos {best['pos_rms_mm']:.4g} mm)")

    def _repr_html_(self):
        import html

        r = self.result
        head = (f"<p><b>kinecal calibration</b>: {html.escape(os.path.basename(r['robot']))}, {r['model']} model, "
                f"{r['measure']} data, {r['n_poses_train']} training rows, rank {r['rank']} of "
                f"{r['n_params_free']} free, loss {html.escape(r['loss'])}, prior {r['prior']['mode']}</p>")
        return head + self.summary_table().to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep="-")


def remove_stale_results(out_dir):
    """A failed or different rerun must not leave a previous result behind."""
    for stale in ("result.json", "covariance.csv", "residuals_cv.csv", "residuals.png", "residuals.pdf"):
        if os.path.isfile(os.path.join(out_dir, stale)):  # (a folder of that name is the save's error to report)
            os.remove(os.path.join(out_dir, stale))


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
