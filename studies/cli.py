"""The ``kinecal`` command: a thin layer that parses arguments and calls the library.

    kinecal calibrate [options]       calibrate a robot (default: simulated UR5, see --help)
    kinecal problems                  list the registered problems and model structures
    kinecal study NAME [--quick]      run a study (kinecal study --list)

Errors in the input are one line naming the culprit, exit status 2; a failed solve exits with status 3.
"""
from __future__ import annotations

import argparse
import sys

STUDIES = {
    "five_bar": "the five-bar arm of 002 fig 3: its 15 measured rows, Lagrange / penalty / eliminate",
    "closed_loop_formulations": "Lagrange vs penalty weights vs elimination on a planar and a spatial loop",
    "single_point": "single-point sensor + orientation fixture (002 sec 2.5): tables 1-3, least squares, design",
    "conjoint_rotation": "003: axes 5-6 non-perpendicularity and 4-6 non-coaxiality compensated by other joints",
    "compensation_maps": "polynomial joint compensation maps on a UR5 with extended-DH errors",
    "pose_design": "pose-set design: random / greedy / exchange / NLP, predicted vs Monte Carlo accuracy",
    "conditioning": "pose sets shrinking around one configuration and approaching a singularity",
    "perturbation_orders": "000: first/second-order expansions, series inversion, compensation orders (slopes 2, 3)",
    "mc_open_chain": "Monte Carlo of UR5 open-chain calibration, pose vs position; serial / processes / dask benchmark",
    "robustness": "outliers: L2 vs Huber vs Cauchy vs trimming, simulated and the real TIAGo file",
    "redundant_7dof": "the 7-joint arm of 002 section 2.2: noise-free calibration and N = 4R + 2P + 6",
    "model_study": "model structures x robots x measurements: rank against N = 4R + 2P + 6 (002 section 2.4)",
    "bench_open_chain": "build and solve times against scipy least_squares at 100, 1000, 10000 poses",
}


def _parser():
    p = argparse.ArgumentParser(prog="kinecal", description="Robot kinematic calibration on CasADi and Ipopt.")
    sub = p.add_subparsers(dest="cmd")
    c = sub.add_parser("calibrate", help="calibrate a robot from simulated or measured data",
                       description="Calibrate a serial robot. With no arguments: UR5 (example-robot-data), 60 "
                                   "training + 30 held-out simulated 6D poses, true errors ~1 mm / 0.1 deg on every "
                                   "placement parameter, noise 0.02 mm / 0.002 deg, seed 0.")
    c.add_argument("--robot", default="ur5", help="example-robot-data name, URDF file, DH table .csv, or a "
                                                  "built-in arm (puma7, stanford) [ur5]")
    c.add_argument("--base-frame", help="frame the chain starts at [robot default, usually universe]")
    c.add_argument("--tool-frame", help="frame the measured marker is attached to [robot default]")
    c.add_argument("--model", default="placement", help="model structure: placement|dh|mdh|xdh|poe or a plugin's")
    c.add_argument("--measure", default="pose", help="pose | position | a list of components like x,y,z,rz")
    c.add_argument("--data", help="measurement table (CSV or Parquet); without it, data are simulated")
    c.add_argument("--markers", default="1", help="markers used together, e.g. 1,2,3 (position data) [1]")
    c.add_argument("--poses", type=int, default=60, help="simulated training poses [60]")
    c.add_argument("--holdout", type=int, default=30, help="simulated held-out poses [30]")
    c.add_argument("--error-mm", type=float, default=1.0, help="sd of the simulated parameter errors, lengths [1]")
    c.add_argument("--error-deg", type=float, default=0.1, help="... and angles [0.1]")
    c.add_argument("--noise-mm", type=float, default=0.02, help="simulated measurement noise sd, position [0.02]")
    c.add_argument("--noise-deg", type=float, default=0.002, help="... and rotation [0.002]")
    c.add_argument("--seed", type=int, default=0, help="random seed [0]")
    c.add_argument("--cv", type=int, default=0, help="K-fold cross-validation, row i in fold i mod K [off]")
    c.add_argument("--free", help="parameters to estimate (names or globs, comma separated) [all]")
    c.add_argument("--fix", help="parameters to hold at nominal, e.g. 'base.*,*.rz'")
    c.add_argument("--prior", default="default", choices=["default", "auto", "none"],
                   help="Gaussian prior on the model parameters: auto = width by nested CV (default for measured "
                        "data), none = plain least squares (default for simulated data)")
    c.add_argument("--prior-mm", type=float, help="prior sd on lengths [mm] (sets the width, no CV)")
    c.add_argument("--prior-deg", type=float, help="prior sd on angles [deg]")
    c.add_argument("--compliance", default="", help="joints that bend under gravity: adds <joint>.k [rad/(N m)], "
                                                    "with gravity torques from the URDF inertias (e.g. "
                                                    "shoulder_lift_joint,elbow_joint)")
    c.add_argument("--loss", default="default", help="l2 | huber[:C] | cauchy[:C] | trim:K - robust losses, C in noise "
                                                     "sd, K rows (or a fraction) trimmed; the outliers are reported "
                                                     "[cauchy for measured data, l2 for simulated]")
    c.add_argument("--verbose", action="store_true", help="show Ipopt's own log")
    c.add_argument("--backend", default="ipopt", choices=["ipopt", "scipy", "gn"], help="solver back end [ipopt]")
    c.add_argument("--plugin", action="append", default=[], help="Python file registering models/problems")
    c.add_argument("--mechanism", help="closed-loop mechanism (TOML, see kinecal.models.closed): calibrate it "
                                       "from --data with the loop enforced by --enforce")
    c.add_argument("--enforce", default="lagrange", help="closed loops: lagrange | penalty:WEIGHT | eliminate")
    from kinecal.models.urdf_export import add_export_arguments

    add_export_arguments(c)
    c.add_argument("--out", default=None, help="output directory [kinecal-out/calibrate]")
    i = sub.add_parser("identify", help="identifiability table of one chain: rank, N = 4R + 2P + 6, redundant "
                                        "parameters and what absorbs them")
    i.add_argument("--robot", default="ur5")
    i.add_argument("--base-frame")
    i.add_argument("--tool-frame")
    i.add_argument("--model", default="placement")
    i.add_argument("--measure", default="pose", choices=["pose", "position"])
    i.add_argument("--poses", type=int, default=60, help="random joint sets within the limits [60]")
    i.add_argument("--data", help="take the joint sets from a measurement table instead")
    i.add_argument("--seed", type=int, default=0)
    i.add_argument("--plugin", action="append", default=[])
    cv = sub.add_parser("convert", help="convert a measurement table between CSV and Parquet (units to m, rad)")
    cv.add_argument("input", help="CSV or Parquet file")
    cv.add_argument("output", help="CSV or Parquet file (by extension)")
    from . import compensation_maps, pose_design, report

    compensation_maps.add_arguments(sub.add_parser(
        "compensate", help="joint commands that make the calibrated robot reach the nominal poses"))
    pose_design.add_arguments(sub.add_parser(
        "design", help="choose the poses to measure (NLP, greedy, exchange) and predict the accuracy"))
    report.add_arguments(sub.add_parser("report", help="self-contained HTML report of a calibration result"))
    pr = sub.add_parser("problems", help="list registered problems and model structures")
    pr.add_argument("--plugin", action="append", default=[])
    s = sub.add_parser("study", help="run a study and write DIR/summary.json")
    s.add_argument("name", nargs="?", help="study name (see --list)")
    s.add_argument("--list", action="store_true", help="list the studies")
    s.add_argument("--quick", action="store_true", help="seconds-long version (used by the tests)")
    s.add_argument("--out", default=None, help="output directory [kinecal-out/NAME]")
    from .executor import add_executor_argument

    add_executor_argument(s)
    return p


def _is_input_error(e) -> bool:
    """kinecal's own input errors (every one a ValueError or KeyError subclass defined in kinecal, with a message
    that names the culprit) and missing files become one line; anything else is a bug and keeps its traceback."""
    if isinstance(e, FileNotFoundError):
        return True
    return isinstance(e, (ValueError, KeyError)) and type(e).__module__.startswith("kinecal.")


def main(argv=None) -> int:
    import os

    p = _parser()
    args = p.parse_args(argv)
    if args.cmd is None:
        p.print_help()
        return 0
    try:
        if args.cmd == "calibrate" and args.mechanism:
            from types import SimpleNamespace

            from .five_bar import run as closed_run

            if not args.data:
                raise _UsageError("--mechanism needs --data (the measured joints and tip of every row)")
            return closed_run(SimpleNamespace(mechanism=args.mechanism, data=args.data, enforce=args.enforce,
                                              free=args.free, fix=args.fix,
                                              out=args.out or os.path.join("kinecal-out", "calibrate_closed")))
        if args.cmd in ("compensate", "design", "report"):
            import importlib

            mod = {"compensate": "compensation_maps", "design": "pose_design", "report": "report"}[args.cmd]
            return importlib.import_module(f"kinecal.studies.{mod}").run(args)
        if args.cmd == "calibrate":
            from .calibrate import CalibrateConfig, SolveFailed, run

            cfg = CalibrateConfig(
                robot=args.robot, base_frame=args.base_frame, tool_frame=args.tool_frame, model=args.model,
                measure=args.measure, data=args.data, markers=_markers(args.markers), poses=args.poses,
                holdout=0 if args.data else args.holdout, error_mm=args.error_mm, error_deg=args.error_deg,
                noise_mm=args.noise_mm, noise_deg=args.noise_deg, seed=args.seed, cv=args.cv, free=args.free,
                fix=args.fix, prior=args.prior, prior_mm=args.prior_mm, prior_deg=args.prior_deg,
                backend=args.backend, out=args.out or os.path.join("kinecal-out", "calibrate"),
                plugin=tuple(args.plugin), export_urdf=args.export_urdf, export_dh=args.export_dh, loss=args.loss, verbose=args.verbose, compliance=tuple(j for j in args.compliance.split(",") if j))
            try:
                run(cfg)
            except SolveFailed as e:
                print(f"kinecal: error: {e}", file=sys.stderr)
                return 3
            print(f"results in {cfg.out}/ (result.json, parameters.csv, residuals.csv, residuals.png)")
            return 0
        if args.cmd == "identify":
            from .calibrate import load_plugin
            from .model_study import identify_report

            for f in args.plugin:
                load_plugin(f)
            identify_report(args.robot, args.base_frame, args.tool_frame, args.model, args.measure, args.poses,
                            args.seed, args.data)
            return 0
        if args.cmd == "convert":
            from kinecal.problems import read_table, write_table

            df = read_table(args.input)
            write_table(df, args.output)
            print(f"{args.input} -> {args.output}: {len(df)} rows, {df.shape[1]} columns (metres, radians)")
            return 0
        if args.cmd == "problems":
            from .calibrate import load_plugin

            for f in args.plugin:
                load_plugin(f)
            from kinecal.models import get_model, model_names
            from kinecal.problems import describe

            print("problems:")
            for n, d in describe():
                print(f"  {n:24s} {d}")
            print("model structures:")
            for n in model_names():
                print(f"  {n:24s} {get_model(n).description}")
            return 0
        if args.cmd == "study":
            if args.list or not args.name:
                for n, d in STUDIES.items():
                    print(f"  {n:20s} {d}")
                return 0
            if args.name not in STUDIES:
                raise _UsageError(f"unknown study '{args.name}'; studies: {', '.join(STUDIES)}")
            import importlib

            import inspect

            mod = importlib.import_module(f"kinecal.studies.{args.name}")
            out = args.out or os.path.join("kinecal-out", args.name)
            kw = {"executor": args.executor} if "executor" in inspect.signature(mod.main).parameters else {}
            mod.main(out, quick=args.quick, **kw)
            print(f"summary in {out}/summary.json")
            return 0
    except BrokenPipeError:  # output piped into head & co.
        return 0
    except _UsageError as e:
        print(f"kinecal: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # only the library's own input errors become one line; anything else is a bug
        if _is_input_error(e):
            msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
            print(f"kinecal: error: {msg}", file=sys.stderr)
            return 2
        raise
    return 0


class _UsageError(ValueError):
    pass


def _markers(s):
    try:
        m = tuple(int(v) for v in str(s).split(",") if v.strip())
    except ValueError:
        raise _UsageError(f"--markers must be a comma list of marker numbers, got '{s}'") from None
    if not m or min(m) < 1:
        raise _UsageError(f"--markers must be positive marker numbers, got '{s}'")
    return m


if __name__ == "__main__":
    sys.exit(main())
