"""The ``kinecal`` command: a thin layer that parses arguments and calls the library.

    kinecal calibrate [options]       calibrate a robot (default: simulated UR5, see --help)
    kinecal problems                  list the registered problems and model structures
    kinecal solve NAME [--data CSV]   build a registered problem (a plugin's too) and solve it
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
    sv = sub.add_parser("solve", help="build a registered problem (a plugin's too) and solve it",
                        description="Build the registered problem NAME from --data (the table, units converted to "
                                    "m and rad, goes to the problem's builder with the chain of --robot) or, "
                                    "without --data, take its example instance; solve it and print the "
                                    "estimates. The calibration of measured pose/position tables with frames, "
                                    "noise levels, priors and cross-validation is `kinecal calibrate`.")
    sv.add_argument("name", help="registered problem (see `kinecal problems`)")
    sv.add_argument("--plugin", action="append", default=[], help="Python file registering models/problems")
    sv.add_argument("--data", help="measurement table (CSV or Parquet) for the problem's builder [its example]")
    sv.add_argument("--robot", default="ur5", help="robot for the chain (as for calibrate) [ur5]")
    sv.add_argument("--base-frame")
    sv.add_argument("--tool-frame")
    sv.add_argument("--model", default="placement", help="model structure [placement]")
    sv.add_argument("--method", choices=["ipopt", "ipopt-gn", "ipopt-exact", "scipy", "gn"],
                    help="solver method [the default of the problem's shape]")
    sv.add_argument("--out", help="write DIR/solution.json (every parameter, status, notices)")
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

            rows = [("problems:", None)] + describe() + [("model structures:", None)] + [
                (n, get_model(n).description) for n in model_names()]
            width = max(len(n) for n, d in rows if d is not None) + 2
            for n, d in rows:
                print(n if d is None else f"  {n:{width}s}{d}")
            return 0
        if args.cmd == "solve":
            return _solve_command(args)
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


def _solve_command(args) -> int:
    """kinecal solve NAME: build (from --data) or take the example of a registered problem, solve, print."""
    import json
    import os

    import numpy as np

    from kinecal.problems import build, example, get_problem, read_table
    from kinecal.solvers import solve

    from .calibrate import load_plugin

    for f in args.plugin:
        load_plugin(f)
    get_problem(args.name)  # an unknown name lists the registered ones
    if args.data:
        from kinecal.models import load_robot

        chain = load_robot(args.robot, args.base_frame, args.tool_frame, args.model)
        problem = build(args.name, chain, read_table(args.data))
    else:
        problem = example(args.name)
    sol = solve(problem, args.method)
    print(f"{args.name}: {sol.method} {sol.status} after {sol.iterations} iterations, objective {sol.objective:.6g}, "
          f"{int(sol.free.sum())} of {len(sol.x)} parameters estimated, {sol.solve_s:.3f} s")
    for n in sol.notices:
        print(f"warning: {n.kind}: {len(n.parameters) or ''} {n.message[:160]}".replace("  ", " "))
    for i in np.flatnonzero(sol.free)[:60]:
        sd = sol.std_errors[i] if sol.std_errors is not None else float("nan")
        print(f"  {sol.names[i]:32s} {sol.x[i]: .9g} {sol.units[i]:10s} sd {sd:.3g}")
    if args.out:
        from kinecal.models.common import atomic_write

        os.makedirs(args.out, exist_ok=True)
        doc = {"problem": sol.problem, "method": sol.method, "success": sol.success, "status": sol.status,
               "iterations": sol.iterations, "objective": sol.objective,
               "parameters": [{"name": n, "unit": u, "initial": float(a), "estimate": float(v), "free": bool(f),
                               "std": None if sol.std_errors is None or not np.isfinite(sol.std_errors[k])
                               else float(sol.std_errors[k])}
                              for k, (n, u, a, v, f) in enumerate(zip(sol.names, sol.units, sol.x0, sol.x, sol.free))],
               "notices": [{"kind": n.kind, "message": n.message,
                            "parameters": [{"name": p.name, "reason": p.reason,
                                            "confounded_with": list(p.confounded_with)} for p in n.parameters]}
                           for n in sol.notices]}
        if sol.success:
            atomic_write(os.path.join(args.out, "solution.json"), lambda f: json.dump(doc, f, indent=1))
    if not sol.success:
        print(f"kinecal: error: the solve of {args.name} did not converge ({sol.status}); nothing written",
              file=sys.stderr)
        return 3
    return 0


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
