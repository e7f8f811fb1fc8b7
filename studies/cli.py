"""The ``kinecal`` command: a thin layer that parses arguments and calls the library.

    kinecal calibrate [options]       calibrate a robot (default: simulated UR5, see --help)
    kinecal check --reference DIR --data NEW.csv   has a joint sensor moved? (exit 0 no, 4 yes)
    kinecal data                      the measured data sets installed with kinecal (kinecal-data:NAME)
    kinecal problems                  list the registered problems and model structures
    kinecal solve NAME [--data CSV]   build a registered problem (a plugin's too) and solve it
    kinecal study NAME [--quick]      run a study (kinecal study --list)

Errors in the input are one line naming the culprit, exit status 2 (`kinecal` without a command too: the help,
then that line); a failed solve exits with status 3. Anything else that fails is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import re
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
    "bench_end_to_end": "the whole calibrate process: UR10 --cv 5 against FIGAROH, a 400-row TIAGo head-to-hand case",
    "default_method": "the measured-data default on simulated data it was not tuned on: within 5 % of the best",
    "real_data_uncertainty": "real-data CV numbers over 20 fold assignments, bootstrap intervals, paired vs FIGAROH",
    "fault_isolation": "kinecal check on simulated sensor faults: false alarms, detection vs size, poses needed",
    "errors_in_variables": "noisy joint readings: least squares vs errors in variables vs the Cramer-Rao bound, scaling",
    "hand_eye": "hand-eye calibration: kinecal against OpenCV's solvers on the UR10 file, and under flipped detections",
    "thermal_drift": "a UR5 warming up 15 K: constant vs --drift models, cold->warm held-out; a link bending with an angle",
}


class _VersionAction(argparse.Action):
    """--version: the installed distribution's version, looked up only when asked (importlib.metadata costs ~30 ms
    of every command's start otherwise)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0,
                         help=help or "show program's version number and exit")  # (argparse's own words)

    def __call__(self, parser, namespace, values, option_string=None):
        parser._print_message(f"kinecal {_version()}\n", sys.stdout)  # (on stdout, as argparse's own action)
        parser.exit()


def _command_of(argv) -> str | None:
    """The subcommand named by argv (its first word: the top-level options are --help and --version only), or None."""
    return argv[0] if argv and not argv[0].startswith("-") else None


def _parser(command: str | None = None):
    """The CLI's parser. With `command` (the subcommand being run), only that subcommand gets its arguments; the
    others are listed with their help (their arguments come from study modules whose imports a run of another
    command need not pay); None builds every subcommand in full."""
    def full(name):
        return command is None or command == name

    p = argparse.ArgumentParser(prog="kinecal", description="Robot kinematic calibration on CasADi and Ipopt.")
    p.add_argument("--version", action=_VersionAction)
    sub = p.add_subparsers(dest="cmd")
    c = sub.add_parser("calibrate", help="calibrate a robot from simulated or measured data",
                       description="Calibrate a serial robot. With no arguments: UR5 (example-robot-data), 60 "
                                   "training + 30 held-out simulated 6D poses, true errors ~1 mm / 0.1 deg on every "
                                   "placement parameter, noise 0.02 mm / 0.002 deg, seed 0.")
    c.add_argument("--config", metavar="FILE.toml",
                   help="read the options from a TOML file (top-level keys or a [calibrate] table, named as the "
                        "flags with - or _; relative file paths from the file's folder); flags given override it")
    if full("calibrate"):
        from .calibration import add_option_arguments

        add_option_arguments(c)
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
    import importlib

    for name, module, help in (  # subcommands whose arguments their study module declares
            ("check", "check", "which joint sensor has moved? new rows against a reference calibration (exit 4: "
                               "moved)"),
            ("compensate", "compensation_maps", "joint commands that make the calibrated robot reach the nominal "
                                                "poses"),
            ("design", "pose_design", "choose the poses to measure (NLP, greedy, exchange) and predict the accuracy"),
            ("report", "report", "self-contained HTML report of a calibration result"),
            ("handeye", "hand_eye_job", "hand-eye calibration: camera and marker/board frames, eye-to-hand or "
                                        "eye-in-hand")):
        if not full(name):
            sub.add_parser(name, help=help)
            continue
        mod = importlib.import_module(f"kinecal.studies.{module}")
        extra = {"description": mod.__doc__.split("\n\n")[1]} if name == "check" else {}
        mod.add_arguments(sub.add_parser(name, help=help, **extra))
    d = sub.add_parser("data", help="the measured data sets installed with kinecal, their paths and commands",
                       description="List the data sets installed with kinecal. Each is named kinecal-data:NAME "
                                   "wherever a robot or a data file is expected (--robot kinecal-data:ur10 is its "
                                   "URDF, --data kinecal-data:ur10 its measurement table, kinecal-data:ur10/FILE "
                                   "one file of it).")
    d.add_argument("name", nargs="?", help="print only the path of this data set's folder")
    pr = sub.add_parser("problems", help="list registered problems and model structures")
    pr.add_argument("--plugin", action="append", default=[])
    sv = sub.add_parser("solve", help="build a registered problem (a plugin's too) and solve it",
                        description="Build the registered problem NAME from --data (the table, units converted to "
                                    "m and rad, goes to the problem's builder with the chain of --robot; a "
                                    "problem of measured rows such as open_chain_ls gets the rows of --measure) "
                                    "or, "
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
    sv.add_argument("--measure", default="pose",
                    help="measured components of --data for a problem of measured rows (open_chain_ls, ...): "
                         "pose | position | a list like x,y,z,rz [pose]")
    sv.add_argument("--method", choices=["ipopt", "ipopt-gn", "ipopt-exact", "scipy", "gn"],
                    help="solver method [the default of the problem's shape]")
    sv.add_argument("--out", help="write DIR/solution.json (every parameter, status, notices)")
    s = sub.add_parser("study", help="run a study and write DIR/summary.json")
    s.add_argument("name", nargs="?", help="study name (see --list)")
    s.add_argument("--list", action="store_true", help="list the studies")
    s.add_argument("--quick", action="store_true", help="seconds-long version (used by the tests)")
    s.add_argument("--out", default=None, help="output directory [kinecal-out/NAME]")
    if full("study"):
        from .executor import add_executor_argument

        add_executor_argument(s)
    p.commands = tuple(sub.choices)
    return p


def error(message):
    """'kinecal: error: MESSAGE' on stderr as one line: a message quoting a file's contents (a binary header, a
    parser's multi-line text) must not break the line nor write control characters to the terminal."""
    text = re.sub(r"\s*[\r\n]+\s*", " ", str(message).strip())
    text = "".join(c if c.isprintable() else "?" for c in text)
    print(f"kinecal: error: {text}", file=sys.stderr)


def _is_input_error(e) -> bool:
    """kinecal's own input errors (every one a ValueError or KeyError subclass defined in kinecal, with a message
    that names the culprit) and missing files become one line; anything else is a bug and keeps its traceback."""
    if isinstance(e, FileNotFoundError):
        return True
    return isinstance(e, (ValueError, KeyError)) and type(e).__module__.startswith("kinecal.")


def _one_line_warnings():
    """kinecal's own warnings (a failed compile) as one line on stderr, without Python's source-line echo."""
    import warnings

    default = warnings.formatwarning
    if getattr(default, "kinecal", False):  # installed already (main called again in one process)
        return

    def fmt(message, category, filename, lineno, line=None):
        if category.__module__.startswith("kinecal."):
            return f"kinecal: warning: {message}\n"
        return default(message, category, filename, lineno, line)

    fmt.kinecal = True
    warnings.formatwarning = fmt


def main(argv=None) -> int:
    from . import interrupts

    interrupted = False
    restore = interrupts.install()  # a Ctrl-C a library swallows (CasADi, in a callback) is still the user's
    try:
        words = sys.argv[1:] if argv is None else list(argv)
        rc = _main(words, _figure_worker(words))  # the worker first: its imports overlap the job's
        interrupts.check()
    except BaseException as e:  # Ctrl-C: one line, not a traceback; the fold workers are stopped by their context,
        # the figure worker at exit, and result.json (written last, atomically) is absent unless the job had finished
        if not (isinstance(e, KeyboardInterrupt) or interrupts.seen()):
            raise
        error("interrupted")
        rc, interrupted = 130, True  # (128 + SIGINT: what a caller passing argv gets back)
    finally:
        restore()
    if argv is None:  # the command itself (console script, python -m): a caller passing argv gets rc back
        _end_process(rc, by_signal=interrupted)
    return rc


def _end_process(rc, by_signal=False):
    """End the command's process now: the atexit handlers (the figure worker's close, multiprocessing's, logging's
    flush), stdout and stderr flushed, then os._exit(rc), or, after a Ctrl-C (by_signal), death by SIGINT as Python
    itself ends on an unhandled KeyboardInterrupt, so that a shell running kinecal in a loop or a script sees the
    interrupt and stops too (a status of 130 alone does not tell bash); skipping the interpreter's teardown of its
    modules (numpy, CasADi, pandas, pinocchio: ~0.2 s CPU after the last output, for nothing). Safe because every output
    file is written and closed (atomically) before _main returns and the fold workers are reaped there; a
    non-daemon thread still running, or a stream that cannot be flushed (a closed pipe), returns to the normal exit,
    which joins that thread or reports that stream; so does a process under a profiler or tracer (python -m cProfile
    writes its statistics after main returns)."""
    import atexit
    import os
    import threading

    if sys.getprofile() is not None or sys.gettrace() is not None:
        return
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        return
    atexit._run_exitfuncs()  # what the normal exit runs first (the handlers cannot run twice: they are cleared)
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):
        return
    if by_signal:
        import signal

        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
    os._exit(rc if isinstance(rc, int) else 0)


def _figure_worker(argv):
    """For `kinecal calibrate` of an open chain, the process that draws the residual figure (studies/figure_worker.py:
    the same bytes), started before anything else is imported and reused by later runs in this process; None for
    other commands, when matplotlib is loaded here already (drawing here is then as cheap), or when no process can
    be started."""
    if argv[:1] != ["calibrate"] or any(a in ("-h", "--help") or a.startswith("--mechanism") for a in argv):
        return None  # (a closed chain writes no residual figure; a mechanism set in a --config file: started unused)
    from . import figure_worker

    if "matplotlib.pyplot" in sys.modules and not (figure_worker._SHARED and figure_worker._SHARED.alive()):
        return None
    return figure_worker.shared_worker(log=print)


def _main(argv: list, worker) -> int:
    import os

    p = _parser(_command_of(argv))
    args = p.parse_args(argv)
    _one_line_warnings()
    if args.cmd is None:  # the commands on stdout, and a failed exit: a script that forgot the command must notice
        p.print_help()
        error(f"no command given; choose one of {', '.join(p.commands)} (kinecal COMMAND --help)")
        return 2
    try:
        from .datasets import resolve

        for role in ("robot", "data"):  # kinecal-data:NAME -> the installed file, for every command that reads one
            if isinstance(getattr(args, role, None), str):
                setattr(args, role, resolve(getattr(args, role), role))
        if args.cmd == "data":
            from .datasets import PREFIX, installed, listing

            if args.name:
                sets = installed()
                if args.name.removeprefix(PREFIX) not in sets:
                    raise _UsageError(f"no installed data set '{args.name}'; installed: {', '.join(sets) or 'none'}")
                print(sets[args.name.removeprefix(PREFIX)]["folder"])
                return 0
            print("\n".join(listing()))
            return 0
        if args.cmd in ("compensate", "design", "report", "check", "handeye"):
            import importlib

            mod = {"compensate": "compensation_maps", "design": "pose_design", "report": "report",
                   "check": "check", "handeye": "hand_eye_job"}[args.cmd]
            return importlib.import_module(f"kinecal.studies.{mod}").run(args)
        if args.cmd == "calibrate":
            return _calibrate_command(args, argv, worker)
        if args.cmd == "identify":
            from .plugins import load_plugin
            from .model_study import identify_report

            if args.poses < 1:
                raise _UsageError(f"--poses {args.poses}: need at least one random joint set")
            for f in args.plugin:
                load_plugin(f)
            identify_report(args.robot, args.base_frame, args.tool_frame, args.model, args.measure, args.poses,
                            args.seed, args.data)
            return 0
        if args.cmd == "convert":
            from kinecal.problems import read_table, write_table

            check_output_file(args.output, "output")
            if not args.output.endswith((".csv", ".parquet")):
                raise _UsageError(f"{args.output}: the output format is chosen by the extension, .csv or .parquet")
            df = read_table(args.input)
            from kinecal.problems.measurements import header_unit_columns

            unsettled = header_unit_columns(df)
            if unsettled:  # written as they are, they would read back as radians and metres
                raise _UsageError(f"{args.input}: the header's units apply to the joint column(s) "
                                  f"{', '.join(unsettled)}, which convert cannot tell revolute from prismatic without "
                                  f"a robot: give them a unit suffix ({unsettled[0]}_deg or {unsettled[0]}_mm) and "
                                  f"convert again")
            write_table(df, args.output)
            print(f"{args.input} -> {args.output}: {len(df)} rows, {df.shape[1]} columns (metres, radians)")
            return 0
        if args.cmd == "problems":
            from .plugins import load_plugin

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
            check_output_dir(out)
            takes_executor = "executor" in inspect.signature(mod.main).parameters
            if not takes_executor and not _EXECUTOR_SPEC.match(args.executor):
                # a study without tasks to distribute ignores the executor, but a misspelt one is still an error
                raise _UsageError(f"unknown executor '{args.executor}': use serial, processes[:N], dask://HOST:PORT, "
                                  f"dask-scheduler-file:PATH, dask-local[:N] or auto")
            kw = {"executor": args.executor} if takes_executor else {}
            mod.main(out, quick=args.quick, **kw)
            print(f"summary in {out}/summary.json")
            return 0
    except BrokenPipeError:  # output piped into head & co.
        return 0
    except _UsageError as e:
        error(e)
        return 2
    except Exception as e:  # only the library's own input errors become one line; anything else is a bug
        if _is_input_error(e):
            error(e.args[0] if isinstance(e, KeyError) and e.args else e)
            return 2
        raise
    return 0


class _UsageError(ValueError):
    pass


# the forms of executor.make_executor, checked without starting one (for the studies that have no tasks to give it)
_EXECUTOR_SPEC = re.compile(r"^\s*(auto|serial|processes(:\d+)?|dask://.+:\d+|dask-scheduler-file:.+"
                            r"|dask-local(:\d+)?)\s*$")


def naming_file(path, fn, *args, **kwargs):
    """fn(*args, **kwargs), with a DataError about the table's contents (a column, a row) prefixed by the file."""
    from kinecal.problems import DataError

    try:
        return fn(*args, **kwargs)
    except DataError as e:
        if str(e).startswith(str(path)):
            raise
        raise DataError(f"{path}: {e}") from None


def _existing_ancestor(path):
    import os

    d = os.path.abspath(path)
    while not os.path.exists(d):
        d = os.path.dirname(d)
    return d


def check_output_dir(path, flag="--out"):
    """An output directory is a directory or can be made one (missing folders are created): said before any
    work, not after the fit."""
    import os

    if os.path.exists(path) and not os.path.isdir(path):
        raise _UsageError(f"{flag} {path}: exists and is not a directory")
    if not os.path.isdir(_existing_ancestor(path)):
        raise _UsageError(f"{flag} {path}: {_existing_ancestor(path)} is a file, not a folder")


def check_output_file(path, flag="--out"):
    """An output file is not a directory, and its folder exists or can be made (not under a file)."""
    import os

    if os.path.isdir(path):
        raise _UsageError(f"{flag} {path}: is a directory, expected a file name")
    folder = _existing_ancestor(os.path.dirname(os.path.abspath(path)))
    if not os.path.isdir(folder):
        raise _UsageError(f"{flag} {path}: {folder} is a file, not a folder")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("kinecal")
    except PackageNotFoundError:
        return "unknown"


def _calibrate_command(args, argv, worker=None) -> int:
    """kinecal calibrate: options from --config and the flags, the Calibration object, its files (the residual
    figure drawn by `worker`, a started figure_worker.FigureWorker, when given). A figure that cannot be written is
    one line and exit status 1 (no result.json)."""
    import os

    from kinecal.models.rowvm import start_build

    start_build()  # the row interpreter's one compile on a new machine, while the job imports and reads its data
    from .calibration import DEFAULT_OUT, SolveFailed, calibrate, options_from_args, print_table, remove_stale_results
    from .parallel import WorkerDied

    opts = options_from_args(args, args.config)
    out = opts.out or (os.path.join("kinecal-out", "calibrate_closed") if opts.mechanism else DEFAULT_OUT)
    check_output_dir(out)
    for flag, path in (("--export-urdf", opts.export_urdf), ("--export-dh", opts.export_dh),
                       ("--export-ur-kinematics", opts.export_ur_kinematics)):
        if path:
            check_output_file(path, flag)
    if opts.export_ros_frames:
        check_output_dir(opts.export_ros_frames, "--export-ros-frames")
    if opts.mechanism:
        from .closed_calibration import calibrate_closed

        if not opts.data:
            raise _UsageError("--mechanism needs --data (the measured joints and tip of every row)")
        from dataclasses import fields as _fields

        from .calibration import CalibrateOptions

        closed_uses = {"mechanism", "data", "enforce", "free", "fix", "out", "plugin", "no_plausibility"}
        unused = [f.name for f in _fields(CalibrateOptions)
                  if f.name not in closed_uses and getattr(opts, f.name) != f.default]
        if unused:  # never silently dropped: a closed-chain run honours only the options above
            raise _UsageError("--mechanism calibrates a closed chain from --data with --enforce, --free and --fix; "
                              "not used with it: " + ", ".join("--" + n.replace("_", "-") for n in unused))
        for plug in opts.plugin:
            from .plugins import load_plugin

            load_plugin(plug)
        try:
            cal = calibrate_closed(mechanism=opts.mechanism, data=opts.data, enforce=opts.enforce, free=opts.free,
                                   fix=opts.fix, log=print, command=["kinecal", *argv], config=args.config)
        except SolveFailed as e:  # a closed chain's failure too
            e.calibration.save(out)  # summary.json + parameters.csv of the attempt, as before; no result.json
            error(e)
            return 3
        cal.save(out)
        return 0
    remove_stale_results(out)

    def draw_early(columns, title):  # the figure worker draws while the folds run; save() writes its bytes
        worker.residual_figure(columns, title, os.path.join(out, "residuals"), pdf=bool(opts.pdf))

    try:
        try:
            cal = calibrate(opts, log=print, command=["kinecal", *argv], config=args.config,
                            on_fitted=None if worker is None else draw_early)
        except BaseException:  # a figure asked for before the failure is dropped, its request's thread ended (a
            if worker is not None:  # thread alive would keep later calibrate() calls in this process from forking)
                worker.cancel()
            raise
    except SolveFailed as e:
        error(e)
        return 3
    except WorkerDied as e:  # a fold's process killed (out of memory, a signal): no solve failed, nothing written
        error(e)
        return 1
    from .style import FigureError

    try:
        cal.save(out, figure_worker=worker)
    except FigureError as e:  # a full disk, a folder named residuals.png: the user's to fix, not a bug
        error(e)
        return 1
    print_table(cal.result)
    print(f"results in {out}/ (result.json, parameters.csv, residuals.csv, residuals.png"
          + (", residuals.pdf" if opts.pdf else "") + (", residuals_cv.csv" if cal.has_cv else "") + ")")
    return 0


def _data_annotation(builder) -> str:
    """The declared type of a problem builder's data argument (its second one), as text; '' when undeclared."""
    import inspect

    params = list(inspect.signature(builder).parameters.values())
    if len(params) < 2 or params[1].annotation is inspect.Parameter.empty:
        return ""
    a = params[1].annotation
    return a if isinstance(a, str) else getattr(a, "__name__", str(a))


def _data_kind(builder):
    """How `kinecal solve --data` hands the table to a builder: 'rows' (measured rows, as calibrate reads them),
    'table' (the DataFrame: builders that declare none, a plugin's convention) or None (a builder of other
    objects, such as a mechanism or compensation targets, that a table cannot be)."""
    a = _data_annotation(builder)
    if not a or "DataFrame" in a:
        return "table"
    if a.split(".")[-1] == "Rows":
        return "rows"
    return None


def _solve_command(args) -> int:
    """kinecal solve NAME: build (from --data) or take the example of a registered problem, solve, print."""
    import json
    import os

    import numpy as np

    from kinecal.problems import build, example, get_problem, read_table
    from kinecal.solvers import solve

    from .plugins import load_plugin

    if args.out:
        check_output_dir(args.out)
    for f in args.plugin:
        load_plugin(f)
    builder = get_problem(args.name)  # an unknown name lists the registered ones
    if args.data:
        from kinecal.models import load_robot
        from kinecal.problems import to_arrays

        kind = _data_kind(builder)
        if kind is None:
            raise _UsageError(f"problem '{args.name}' is not built from a table ({_data_annotation(builder)}); "
                              f"run `kinecal solve {args.name}` without --data for its example, or build it "
                              f"from Python")
        chain = load_robot(args.robot, args.base_frame, args.tool_frame, args.model)
        df = read_table(args.data)
        # a builder of measured rows gets them from the table like calibrate does; any other gets the table
        data = naming_file(args.data, to_arrays, df, chain, args.measure) if kind == "rows" else df
        problem = build(args.name, chain, data)
    else:
        problem = example(args.name)
    sol = solve(problem, args.method)
    print(f"{args.name}: {sol.method} {sol.status} after {sol.iterations} iterations, objective {sol.objective:.6g}, "
          f"{int(sol.free.sum())} of {len(sol.x)} parameters estimated, {sol.solve_s:.3f} s")
    for n in sol.notices:
        print(f"warning: {n.kind}: {n.message[:160]}")  # the message counts the parameters itself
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


if __name__ == "__main__":
    sys.exit(main())
