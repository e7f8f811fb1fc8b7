"""`kinecal check --reference RESULT_DIR --data NEW.csv`: has a joint sensor moved since a reference calibration?

A quick calibration for a technician (002 section 1.4.4): the new rows are fitted with the reference calibration
as start and prior, estimating only the frames and each joint's offset and scale change (problems.sensor_check
states the model and the test: t with the check's residual dof, the reference's covariance propagated, the
changes that explain the rows selected forward with Holm's thresholds over joints x {offset, scale}). The
robot, frames, measurement kind, markers and compliance default to the reference's
(its result.json); the weights to its noise estimate.

Exit status: 0 nothing moved, 4 a sensor moved (named, with its change and interval), 2 bad input (reference folder
missing or not a kinecal calibrate result, joints of the table not those of the reference, too few rows for the
changes asked), 3 the solve failed. Writes OUT/check.json (default kinecal-out/check).

Sign: theta = scale q + offset, theta the joint's true position and q the sensor's reading, so a sensor that now
reads 0.5 deg more than before shows as offset -0.5 deg.
"""
from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np

DEFAULT_OUT = os.path.join("kinecal-out", "check")
EXIT_MOVED = 4


def _schema():
    from .report import ANY, NUM, Opt, Req, STR

    return {"robot": Req(STR), "model": Req(STR), "measure": Req(STR), "base_frame": Opt(STR),
            "tool_frame": Opt(STR), "problem": Opt(STR),
            "noise_estimate": Req({"pos_mm": Req(NUM), "rot_deg_per_axis": Opt([NUM])}),
            "parameters": Req([{"name": Req(STR), "estimate": Req(NUM)}]),
            "provenance": Opt({"options": Opt({"*": ANY})}), "skeleton_sha256": Opt(STR)}


def load_reference(result_dir) -> dict:
    """What the check reads of a `kinecal calibrate` result folder: robot, model, frames, measure, markers and
    compliance, the estimates, the noise levels [m, rad] and the covariance (covariance.csv; None without it).
    ReportError / DataError naming the folder or file otherwise."""
    from kinecal.problems import DataError

    from .report import _read_csv, read_result_json

    res = read_result_json(result_dir, _schema(), flag="--reference")
    path = os.path.join(result_dir, "result.json")
    if res.get("problem", "open_chain_ls") != "open_chain_ls":
        raise DataError(f"--reference {result_dir}: a result of '{res['problem']}', not of a serial-chain "
                        f"`kinecal calibrate`: the check needs a serial chain's calibration")
    opts = (res.get("provenance") or {}).get("options") or {}
    ne = res["noise_estimate"]
    rot = ne.get("rot_deg_per_axis")
    cov_path = os.path.join(result_dir, "covariance.csv")
    names, cov = (), None
    if os.path.isfile(cov_path):
        df = _read_csv(cov_path, index_col=0)
        names = tuple(str(c) for c in df.columns)
        cov = df.to_numpy(float)
        if cov.shape != (len(names), len(names)) or tuple(map(str, df.index)) != names or not np.all(np.isfinite(cov)):
            raise DataError(f"{cov_path}: not a square covariance table over named parameters with finite values")
    markers = opts.get("markers") or [1]
    return {"robot": res["robot"], "model": res["model"], "measure": res["measure"],
            "base_frame": res.get("base_frame"), "tool_frame": res.get("tool_frame"),
            "markers": tuple(int(m) for m in markers), "compliance": tuple(opts.get("compliance") or ()),
            "estimates": {p["name"]: float(p["estimate"]) for p in res["parameters"]},
            "sigma_pos_m": float(ne["pos_mm"]) * 1e-3,
            "sigma_rot_rad": tuple(float(np.radians(v)) for v in rot) if rot else 1.0,
            "covariance_names": names, "covariance": cov, "path": path, "skeleton_sha256": res.get("skeleton_sha256"),
            "xacro": ((res.get("provenance") or {}).get("files") or {}).get("xacro"),
            "drift": tuple(res.get("drift") or ()),  # a --drift reference: its terms with their c_ref
            # an errors-in-variables reference (--joint-noise): {joint: sd [deg]}, None for exact joints
            "joint_noise_deg": dict((res.get("joint_noise") or {}).get("deg") or {}) or None}


def _final_free(problem, ans):
    return np.asarray(problem.free, bool) & ~np.isin(problem.x_names, [n for n in problem.tested if n not in
                                                                       {t.parameter for t in ans.tests}])


def _record(t) -> dict:
    return {"parameter": t.parameter, "joint": t.joint, "kind": t.kind, "unit": t.unit, "change": t.change,
            "std": t.std, "interval": list(t.interval), "t": t.t, "p": t.p, "p_holm": t.p_holm, "moved": t.moved,
            "display": dict(zip(("change", "low", "high", "unit"), _display(t)))}


def _display(t):
    """(change, interval low, high, unit) for people: offsets in deg (mm for a prismatic joint), scales in ppm."""
    if t.kind == "scale":
        f, u = 1e6, "ppm"
    elif t.unit == "m":
        f, u = 1e3, "mm"
    else:
        f, u = 180 / np.pi, "deg"
    return t.change * f, t.interval[0] * f, t.interval[1] * f, u


def check(reference, data, robot=None, base_frame=None, tool_frame=None, measure=None, markers=None, joints=None,
          test=("offset", "scale"), alpha=0.01, level=0.95, frames="refit", log=None, xacro_args=(),
          package_dirs=()):
    """Run the check; returns (CheckAnswer, check.json document, Solution). Options left None are the
    reference's. Raises SolveFailed (studies.calibration) when the solve does not converge."""
    from kinecal.models import load_robot
    from kinecal.problems import DataError, read_table, to_arrays
    from kinecal.problems.measurements import check_plausibility
    from kinecal.problems.sensor_check import SensorCheckData, SensorCheckOptions, sensor_check
    from kinecal.solvers import solve

    from .calibration import SolveFailed, kinecal_version, sha256_file
    from .cli import naming_file
    from .datasets import resolve

    log = log or (lambda *a, **k: None)
    ref = load_reference(reference)
    robot_given = robot is not None
    robot = resolve(robot, "robot") if robot else ref["robot"]
    xacro = ref.get("xacro") or {}
    if not robot_given and xacro.get("path") and not os.path.exists(robot):
        # the reference was calibrated from a xacro whose expanded URDF (in the cache) is gone: expand it again
        robot = xacro["path"]
        xacro_args = tuple(xacro_args) or tuple(xacro.get("xacro_args") or ())
        package_dirs = tuple(package_dirs) or tuple(xacro.get("package_dirs") or ())
    data = resolve(data, "data")
    if not robot_given and robot.lower().endswith((".urdf", ".xacro", ".csv")) and not os.path.exists(robot):
        raise DataError(f"--reference {reference}: its robot {robot} is not there any more (moved, or an expanded "
                        f"xacro in a cleared cache): give it with --robot")
    if (xacro_args or package_dirs) and not str(robot).endswith(".xacro"):
        raise DataError(f"--xacro-arg and --package-dir apply to a .xacro robot, not {robot}")
    chain = load_robot(robot, base_frame or ref["base_frame"], tool_frame or ref["tool_frame"], ref["model"],
                       markers or ref["markers"], ref["compliance"], warn=log, xacro_args=tuple(xacro_args),
                       package_dirs=tuple(package_dirs))
    if ref["drift"]:  # the reference's drift model, at its own reference values; the new table has the columns
        from kinecal.models.drift import DriftChain, DriftTerm

        chain = DriftChain(chain, [DriftTerm(str(t["column"]), str(t["glob"]), int(t["degree"]), float(t["ref"]))
                                   for t in ref["drift"]])
    unknown = [n for n in chain.params.names if n not in ref["estimates"]]
    if unknown:
        raise DataError(f"--reference {reference}: the chain of {os.path.basename(robot)} "
                        f"({chain.skeleton.base_frame} -> "
                        f"{chain.skeleton.tool_frame}, {ref['model']}) has {len(unknown)} parameter(s) the reference "
                        f"does not, e.g. {', '.join(unknown[:4])}: not the reference's robot or frames")
    # the changes are read against the reference's nominal model: another robot with the same joint and frame names
    # (a UR5 description against a UR10 reference) would put the reference's corrections on other link lengths
    from .calibration import skeleton_digest

    if ref["skeleton_sha256"] and skeleton_digest(chain) != ref["skeleton_sha256"]:
        raise DataError(f"--robot {os.path.basename(robot)}: its nominal geometry ({chain.skeleton.base_frame} -> "
                        f"{chain.skeleton.tool_frame}) is not the one the reference was calibrated from "
                        f"({os.path.basename(ref['robot'])}): the check reads changes against the reference's model")
    if ref["covariance"] is None:
        log("notice: the reference has no covariance.csv: its estimates are taken as exact, so the tests are "
            "somewhat too eager (false alarms above alpha)")
    measure = measure or ref["measure"]
    df = read_table(data, warn=log)
    rows = naming_file(data, to_arrays, df, chain, measure, markers or ref["markers"], warn=log)
    for w in check_plausibility(chain, rows):
        log(w)
    if joints is not None:
        joints = tuple(joints)
    jn = ref["joint_noise_deg"]
    if jn is not None:  # the reference's noise model: its sensor levels are the sensor's alone, the joints add theirs
        unknown = [j for j in jn if j not in chain.joint_names]
        if unknown:
            raise DataError(f"--reference {reference}: joint noise on {', '.join(unknown)}, not a joint of the chain")
        jn = tuple(float(np.radians(jn.get(j, 0.0))) for j in chain.joint_names)
        log(f"the reference was calibrated with noisy joint readings (errors in variables, up to "
            f"{np.degrees(max(jn)):.3g} deg): the check's fits use its joint noise too")
    problem = sensor_check(chain, SensorCheckData(rows, ref["estimates"], ref["sigma_pos_m"], ref["sigma_rot_rad"],
                                                  ref["covariance_names"], ref["covariance"], jn),
                           SensorCheckOptions(joints=joints, test=tuple(test), alpha=alpha, level=level,
                                              frames=frames))
    from kinecal.problems.sensor_check import isolate, weighted_residual_and_jacobian

    from kinecal.solvers import GaussNewton

    # the candidates' fits: the Gauss-Newton loop on the same compiled functions (the model is nearly linear in the
    # changes and frames: a few iterations), statistics computed by model_tests, not by the solver
    method = GaussNewton(stats=False)

    def fit(free):  # the solve of one candidate model (same residual Function: the built solver is reused)
        sol = solve(problem.with_free(free), method)
        if not sol.success:
            raise SolveFailed(f"the check's solve did not converge ({sol.status}); nothing written")
        return (sol.x, *weighted_residual_and_jacobian(problem, sol.x))

    _, J0 = weighted_residual_and_jacobian(problem, problem.x0)
    ans = isolate(problem, fit, J0)
    sol = solve(problem.with_free(_final_free(problem, ans)))
    if not sol.success:
        raise SolveFailed(f"the check's solve did not converge ({sol.status}); nothing written")
    nf = len(problem.info["frames"])
    doc = {
        "reference": os.path.abspath(reference), "data": {"path": data, "sha256": sha256_file(data)},
        "robot": robot, "base_frame": chain.skeleton.base_frame, "tool_frame": chain.skeleton.tool_frame,
        "model": ref["model"], "measure": measure, "n_rows": len(rows), "rows": [int(i) for i in rows.index],
        "n_observations": int(np.count_nonzero(problem.w)), "n_estimated": int(sol.free.sum()),
        "frames": frames, "frames_estimated": nf if frames == "refit" else 0, "alpha": alpha, "level": level,
        "selection": "forward, Holm's thresholds alpha / (F - k + 1)", "statistic": "t",
        "dof": ans.nu, "noise_scale": ans.scale,
        "noise_reference": {"pos_mm": ref["sigma_pos_m"] * 1e3,
                            "rot_deg_per_axis": None if rows.kind != "pose" else
                            np.degrees(np.broadcast_to(ref["sigma_rot_rad"], 3)).tolist(),
                            "joint_deg": ref["joint_noise_deg"]},
        "reference_covariance": bool(problem.s_names),
        "reference_covariance_note": None if ref["covariance"] is not None else
        "no covariance.csv in the reference: its estimates taken as exact", "moved": ans.moved,
        "changes": [_record(t) for t in ans.tests], "screen": [_record(t) for t in ans.screen],
        "detectable": detectable_changes(ans),
        "steps": list(ans.steps),
        "untestable": [{"parameter": n, "confounded_with": list(c)} for n, c in ans.untestable.items()],
        "frame_estimates": {n: float(sol.value(n)) for n in problem.info["frames"]},
        "notices": [{"kind": n.kind, "message": n.message} for n in sol.notices],
        "status": EXIT_MOVED if ans.moved else 0, "kinecal_version": kinecal_version(),
    }
    return ans, doc, sol


def detectable_changes(ans, power=0.95) -> dict:
    """{tested parameter: the change that step 1 names with probability `power` (rad, m or unitless)}:
    (t* + t_power) sd, t* the two-sided Bonferroni t quantile at alpha / F and t_power the `power` quantile, both
    with the step-1 models' residual dof (frames + that change alone: the final model's dof + its selected changes
    - 1). A change of t* sd itself is named only half the time. A check that names nothing says how large a slip
    it would have caught."""
    from scipy import special

    F = max(1, len(ans.screen))
    nu = max(1, ans.nu + len(ans.tests) - 1)
    t_star = float(special.stdtrit(nu, 1 - ans.alpha / (2 * F))) + float(special.stdtrit(nu, power))
    return {t.parameter: t_star * t.std for t in ans.screen}


def print_answer(ans, doc, log=print):
    head = (f"kinecal check: {os.path.basename(doc['robot'])} {doc['base_frame']} -> {doc['tool_frame']}; "
            f"{doc['n_rows']} {doc['measure']} rows against the reference; {len(ans.screen)} changes tested ")
    log(head + (f"({doc['frames_estimated']} frame parameters refitted)" if doc["frames"] == "refit" else
                "(frames held at the reference's)"))
    if ans.untestable:
        log("not testable (the new rows cannot tell them from a frame): " + ", ".join(
            f"{n} (with {', '.join(c) or 'the frames'})" for n, c in ans.untestable.items()))
    log(f"t tests (residual dof), forward selection with Holm's thresholds over {len(ans.screen)} changes at alpha "
        f"{ans.alpha:g}; each change alone, added to the frames:")
    log(f"  {'change':30s}{'estimate':>13s}  {int(100 * ans.level)} % interval{'':>12s}{'t':>7s} {'p x F':>9s}")
    for t in ans.screen:
        c, lo, hi, u = _display(t)
        log(f"  {t.parameter:30s}{c:>9.4g} {u:3s}  [{lo:>9.4g}, {hi:>9.4g}] {u:3s}{t.t:>7.2f} {t.p_holm:>9.2g}")
    if ans.moved:
        log(f"sensor moved (final model: frames + {len(ans.tests)} change(s), noise {ans.scale:.3g} x the "
            f"reference's levels, {ans.nu} dof):")
        for t in ans.tests:
            c, lo, hi, u = _display(t)
            log(f"  {t.joint} {t.kind} {c:+.4g} {u} ({100 * ans.level:g} % interval {lo:.4g} to {hi:.4g} {u}; "
                f"p x (F - k + 1) = {t.p_holm:.2g})")
    else:
        log(f"nothing moved (no change significant at family-wise alpha {ans.alpha:g}; noise {ans.scale:.3g} x the "
            f"reference's levels, {ans.nu} dof)")
        offsets = [(_display(replace(t, change=doc["detectable"][t.parameter]))[0], t) for t in ans.screen
                   if t.kind == "offset"]
        if offsets:
            (lo, tlo), (hi, thi) = min(offsets, key=lambda o: o[0]), max(offsets, key=lambda o: o[0])
            unit = _display(tlo)[3]
            hint = ("; holding the frames at the reference's (--frames reference, when the measuring set-up has not "
                    "moved) sees smaller ones" if doc["frames"] == "refit" else "")
            log(f"offset changes these rows name with 95 % probability: from {lo:.3g} {unit} ({tlo.joint}) to "
                f"{hi:.3g} {unit} ({thi.joint}){hint}")


def add_arguments(parser):
    parser.add_argument("--reference", required=True, metavar="RESULT_DIR",
                        help="the --out folder of a `kinecal calibrate` of this robot (result.json, covariance.csv)")
    parser.add_argument("--data", required=True, metavar="NEW.csv",
                        help="the new measurement table (CSV or Parquet; kinecal-data:NAME), as for calibrate")
    parser.add_argument("--robot", help="robot (as for calibrate; a .xacro too) [the reference's]")
    parser.add_argument("--xacro-arg", action="append", default=[], metavar="NAME:=VALUE",
                        help="argument of a .xacro --robot (repeatable) [the reference's, for its own xacro]")
    parser.add_argument("--package-dir", action="append", default=[], metavar="PKG=DIR",
                        help="folder of a ROS package for $(find PKG) in a .xacro --robot (repeatable) "
                             "[the reference's]")
    parser.add_argument("--base-frame", help="[the reference's]")
    parser.add_argument("--tool-frame", help="[the reference's]")
    parser.add_argument("--measure", help="pose | position | x,y,z,rz ... [the reference's]")
    parser.add_argument("--markers", metavar="LIST", help="markers used together, e.g. 1,2,3 [the reference's]")
    parser.add_argument("--joints", metavar="JOINTS", help="joints to test, comma separated [every joint]")
    parser.add_argument("--test", default="offset,scale", help="changes to test: offset, scale or both "
                                                               "[offset,scale]")
    parser.add_argument("--alpha", type=float, default=0.01,
                        help="family-wise false-alarm rate (Holm over joints x changes) [0.01]")
    parser.add_argument("--level", type=float, default=0.95, help="level of the intervals [0.95]")
    parser.add_argument("--frames", default="refit", choices=("refit", "reference"),
                        help="refit: the base and tool frames estimated again (the tracker or marker may have moved; "
                             "the first and last joints' offsets are then not testable); reference: held at the "
                             "reference's (same set-up: more power, every offset testable) [refit]")
    parser.add_argument("--out", help=f"output folder for check.json [{DEFAULT_OUT}]")


def run(args) -> int:
    from kinecal.models.common import atomic_write

    from .calibration import SolveFailed, _int_tuple, _name_tuple
    from .cli import check_output_dir, error

    out = args.out or DEFAULT_OUT
    check_output_dir(out)
    markers = _int_tuple(args.markers) if args.markers else None
    joints = _name_tuple(args.joints) if args.joints else None
    try:
        ans, doc, _ = check(args.reference, args.data, robot=args.robot, base_frame=args.base_frame,
                            tool_frame=args.tool_frame, measure=args.measure, markers=markers, joints=joints,
                            test=_name_tuple(args.test), alpha=args.alpha, level=args.level,
                            frames=args.frames, log=print, xacro_args=tuple(args.xacro_arg),
                            package_dirs=tuple(args.package_dir))
    except SolveFailed as e:
        error(e)
        return 3
    os.makedirs(out, exist_ok=True)
    atomic_write(os.path.join(out, "check.json"), lambda f: json.dump(doc, f, indent=1))
    print_answer(ans, doc)
    print(f"check.json in {out}/")
    return doc["status"]
