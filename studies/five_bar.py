"""002 section 2.3: the five-bar arm of fig. 3, rebuilt, its 15 measured rows reproduced and calibrated.

Reading of eq 41-47 (SEED-NOTES; angles in the table in degrees, lengths in the report's units, used as m here):
    A0 = Tz(1) Rz(q0 + 180) Rx(-90) Tx(4.5) Rz(180)        base to joint 1
    A1 = Rz(q1) Tx(4)   A2 = Rz(a1) Tx(3)   A3 = Rz(a2) Tx(3)   A4 = Rz(a3) Tx(4)
    A5 = Rz(q5) Tx(9) Rz(180)   A6 = Tx(6)
    open loop T_o = A0 A1 A2 A6 (the tip P is its origin); loop A3 A4 A5 A1 A2 = I, planar (x, y, rot z)
As a mechanism (kinecal.models.closed): the tree ground -q0- turret -mount(fixed)- plane -q1- link1 -a1- link2 -a2-
link3 -a3- link4 -q5- ground_copy, and the loop closes frame ``j1`` (plane) with ``j1_closure`` (ground_copy,
Tx(link5.length) Rz(180)): A1 A2 A3 A4 A5 = I, a cyclic permutation of the report's T_c = I. Each link carries a
length (Tx) and a transverse offset (Ty, nominal 0), measured joints q0, q1, q5 an offset (nominal 0).
Free parameters (13, the identifiable set: the identification Jacobian of the table has full column rank 13 with
these, condition ~190; link1.ty, link3.ty, link4.ty, base.ty, tip.ty are redundant with them and stay fixed):
``FREE``. The perturbed start follows 002 eq 48-54 on those parameters (lengths +0.2 / -0.3 / +0.3, tilt -88 deg,
joint offsets +0.2 / +0.1 deg, link2.ty 0.1, tip 6.1).

Rows 11 and 13 (1-based) are on the other assembly branch (sign of det dc/da = +1, the others -1). The passive
initial guesses are chosen per row from the measured tip (``branch_seeds``, strategy 'measured'); the study also
runs the strategies that start every row from one guess ('single') or from the previous row ('previous') and
reports the rows that end on another branch than the measured-tip choice, and what that costs in residual.

Run: ``python -m kinecal.studies.five_bar [out_dir]``; writes summary.json, five_bar.toml (the mechanism),
five_bar_methods.csv, five_bar_rows.csv, five_bar_parameters.csv.
"""
from __future__ import annotations

import json
import os
import sys
import warnings

import numpy as np
import pandas as pd

from kinecal.models.closed import FrameDef, JointDef, LoopClosureError, LoopDef, MeasurementDef, Mechanism
from kinecal.models.params import Param
from kinecal.problems.closed_loop import (ClosedLoopOptions, ClosureReductionWarning, Eliminate, Lagrange, Penalty,
                                          branch_seeds, branch_signs, closed_loop)
from kinecal.solvers import solve

PI = np.pi
D2R = PI / 180

# 002 section 2.3 (SEED-NOTES): q0, q1, q5 [deg], P [report length units]
TABLE = np.array([
    [0, 71, 211, 5.365, 0, 7.552], [10, 74, 214, 5.146, 0.907, 7.4215], [20, 77, 217, 4.809, 1.750, 7.135],
    [30, 68, 220, 4.415, 2.549, 8.633], [40, 65, 205, 4.390, 3.684, 7.463], [50, 60, 200, 3.923, 4.676, 7.106],
    [60, 57, 197, 3.171, 5.492, 6.793], [70, 50, 190, 2.357, 6.476, 5.853], [80, 45, 185, 1.257, 7.132, 5.076],
    [90, 40, 180, 0, 7.536, 4.283], [100, 89, 210, -0.524, 2.972, -0.053], [-10, 10, 130, 8.001, -1.410, -0.664],
    [-20, 83, 224, 3.682, -1.340, 0.716], [-30, 5, 126, 7.192, -4.152, -0.443], [-40, 0, 120, 6.428, -5.393, -0.393]])
OTHER_BRANCH_ROWS = (11, 13)  # 1-based, SEED-NOTES
REPORT = {"iterations": 9, "objective": 1e-14, "max_abs_multiplier": 0.0}
FREE = ("base.h,q0.offset,base.tilt,base.a,q1.offset,q5.offset,link1.length,link2.length,link3.length,"
        "link4.length,link5.length,tip.offset,link2.ty")
# 002 eq 48-54 on the free parameters
PERTURBED = {"link1.length": 4.2, "link2.length": 3.2, "link3.length": 3.2, "link4.length": 4.2,
             "link5.length": 8.7, "base.a": 4.8, "base.tilt": -88 * D2R, "q1.offset": 0.2 * D2R,
             "q5.offset": 0.1 * D2R, "link2.ty": 0.1, "tip.offset": 6.1}


def five_bar(planar: bool = True) -> Mechanism:
    """The five-bar arm (module docstring); ``planar=False`` writes the loop as spatial (6 equations, 3 redundant)."""
    P=[Param("base.h",1.0,"m"),Param("q0.offset",0.0,"rad"),Param("base.tilt",-PI/2,"rad"),Param("base.a",4.5,"m"),Param("base.ty",0.0,"m"),
       Param("q1.offset",0.0,"rad"),Param("link1.length",4.0,"m"),Param("link1.ty",0.0,"m"),Param("link2.length",3.0,"m"),Param("link2.ty",0.0,"m"),
       Param("link3.length",3.0,"m"),Param("link3.ty",0.0,"m"),Param("link4.length",4.0,"m"),Param("link4.ty",0.0,"m"),
       Param("q5.offset",0.0,"rad"),Param("link5.length",9.0,"m"),Param("link5.ty",0.0,"m"),Param("tip.offset",6.0,"m"),Param("tip.ty",0.0,"m")]
    B=["ground","turret","plane","link1","link2","link3","link4","ground_copy"]
    J=[JointDef("q0","revolute","ground","turret","z",True,(("tz","base.h"),("rz",PI),("rz","q0.offset"))),
       JointDef("mount","fixed","turret","plane","z",False,(("rx","base.tilt"),("tx","base.a"),("ty","base.ty"),("rz",PI))),
       JointDef("q1","revolute","plane","link1","z",True,(("rz","q1.offset"),)),
       JointDef("a1","revolute","link1","link2","z",False,(("tx","link1.length"),("ty","link1.ty"))),
       JointDef("a2","revolute","link2","link3","z",False,(("tx","link2.length"),("ty","link2.ty"))),
       JointDef("a3","revolute","link3","link4","z",False,(("tx","link3.length"),("ty","link3.ty"))),
       JointDef("q5","revolute","link4","ground_copy","z",True,(("tx","link4.length"),("ty","link4.ty"),("rz","q5.offset")))]
    F=[FrameDef("j1","plane"),FrameDef("j1_closure","ground_copy",(("tx","link5.length"),("ty","link5.ty"),("rz",PI))),
       FrameDef("tip","link2",(("tx","link2.length"),("tx","tip.offset"),("ty","tip.ty")))]
    L=[LoopDef("five_bar","j1","j1_closure","planar" if planar else "spatial","xy")]
    M=[MeasurementDef("P","tip","position")]
    return Mechanism(P,B,J,F,L,M,root="ground",name="five_bar")


def table_data():
    """The 15 rows as the closed_loop problem's data: q (N, 3) [rad] for q0, q1, q5 and y (N, 3) tip positions."""
    return {"q": TABLE[:, :3] * D2R, "y": TABLE[:, 3:].copy()}


def perturbed_start(mech: Mechanism) -> np.ndarray:
    return mech.params.vector(PERTURBED)


def calibrate(mech, data, enforce, theta0=None, free=FREE, seed_strategy="measured", **closed_loop_options):
    """State the closed_loop problem, solve it (Ipopt; SX-expanded unless Eliminate: the problem's hint) and map
    the Solution back; returns (problem, solution, answer as a dict: ClosedLoopAnswer.to_dict())."""
    opts = ClosedLoopOptions(enforce=enforce, free=free, theta0=theta0, seed_strategy=seed_strategy,
                             **closed_loop_options)
    problem = closed_loop(mech, data, opts)
    sol = solve(problem)
    return problem, sol, problem.answer(sol).to_dict()


def main(out_dir="kinecal-out/five_bar", quick=False) -> dict:
    os.makedirs(out_dir, exist_ok=True)
    mech = five_bar()
    mech.to_toml(os.path.join(out_dir, "five_bar.toml"))
    data = table_data()
    truth = mech.params.nominal
    theta0 = perturbed_start(mech)
    # 1. the reconstruction: closing the loop at the reading's parameters reproduces the table
    A = branch_seeds(mech, truth, data["q"], data["y"], [0, 1, 2])
    _, meas, _ = mech.functions()
    pred = np.array([np.asarray(meas(a, q, truth)).ravel() for a, q in zip(A, data["q"])])
    dev = pred - data["y"]
    branch = branch_signs(mech, truth, data["q"], A, [0, 1, 2])
    rows = pd.DataFrame({"row": np.arange(1, 16), "q0_deg": TABLE[:, 0], "q1_deg": TABLE[:, 1],
                         "q5_deg": TABLE[:, 2], "a1_deg": A[:, 0] / D2R, "a2_deg": A[:, 1] / D2R,
                         "a3_deg": A[:, 2] / D2R, "branch": branch,
                         **{f"P{c}_table": data["y"][:, i] for i, c in enumerate("xyz")},
                         **{f"P{c}_model": pred[:, i] for i, c in enumerate("xyz")}})
    rows.to_csv(os.path.join(out_dir, "five_bar_rows.csv"), index=False)
    other = [int(k) + 1 for k in np.flatnonzero(branch != np.sign(np.median(branch)))]
    recon = {"rms": float(np.sqrt(np.mean(dev ** 2))), "max_abs": float(np.max(np.abs(dev))),
             "entries_equal_when_rounded": int(np.sum(np.isclose(np.round(pred, 3), np.round(data["y"], 3)))),
             "rows_on_other_branch": other}
    # 2. calibration from the perturbed start, the three enforcements
    methods = [Lagrange(), Eliminate()] + ([Penalty(1e6)] if quick else [Penalty(1e2), Penalty(1e6), Penalty(1e10)])
    out, tab = {}, []
    for enf in methods:
        _, sol, s = calibrate(mech, data, enf, theta0)
        err = np.array([s["theta"][n] - truth[mech.params.index(n)] for n in mech.params.match(FREE)])
        s_out = {k: v for k, v in s.items() if k not in ("passive", "theta")}
        s_out["max_abs_param_error_vs_reading"] = float(np.max(np.abs(err)))
        out[enf.label] = s_out
        tab.append({"method": enf.label, **{k: s_out[k] for k in ("success", "status", "iterations", "objective",
                                                                   "rms_residual", "closure_violation",
                                                                   "max_abs_multiplier",
                                                                   "max_abs_param_error_vs_reading", "solve_s")}})
        if enf.label == "lagrange":
            mult = sol.multipliers
            params_df = pd.DataFrame({"name": mech.params.names, "reading": truth, "start": theta0,
                                      "lagrange": [s["theta"][n] for n in mech.params.names],
                                      "free": [n in mech.params.match(FREE) for n in mech.params.names]})
    # Lagrange on a loop written as spatial: 6 equations per row, 3 redundant, reduced automatically
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always", ClosureReductionWarning)
        problem6, _, s6 = calibrate(five_bar(planar=False), data, Lagrange(), theta0)
    out["lagrange_spatial_written"] = {"success": s6["success"], "iterations": s6["iterations"],
                                       "rms_residual": s6["rms_residual"], "reduction": problem6.reduction,
                                       "n_constraints": len(problem6.g_names),
                                       "max_abs_param_difference_vs_planar":
                                           float(max(abs(s6["theta"][n] - out_theta) for n, out_theta in
                                                     zip(params_df.name, params_df.lagrange)))}
    # 3. branch handling: one start for every row, or continuation from the previous row
    branch_rows = {}
    for strategy in ("single", "previous"):
        _, _, s_b = calibrate(mech, data, Lagrange(), theta0, seed_strategy=strategy)
        wrong = [int(k) + 1 for k in np.flatnonzero(np.array(s_b["branch"]) != branch)]
        branch_rows[strategy] = {"rows_on_wrong_branch": wrong, "rms_residual": s_b["rms_residual"],
                                 "iterations": s_b["iterations"], "success": s_b["success"]}
    # Eliminate with every row's Newton root solve started from row 1's passive angles
    try:
        _, _, s_n = calibrate(mech, data, Eliminate(), theta0, passive_guess=np.tile(A[0], (len(A), 1)))
        wrong = [int(k) + 1 for k in np.flatnonzero(np.array(s_n["branch"]) != branch)]
        branch_rows["eliminate_from_row1_angles"] = {"rows_on_wrong_branch": wrong,
                                                     "rms_residual": s_n["rms_residual"],
                                                     "iterations": s_n["iterations"], "success": s_n["success"]}
    except LoopClosureError as e:  # the naive guess is refused before any solve: that is the result to report
        branch_rows["eliminate_from_row1_angles"] = {"error": str(e)}
    params_df.to_csv(os.path.join(out_dir, "five_bar_parameters.csv"), index=False)
    df = pd.DataFrame(tab)
    df.to_csv(os.path.join(out_dir, "five_bar_methods.csv"), index=False)
    lag = out["lagrange"]
    summary = {"study": "five_bar", "quick": quick, "reading": __doc__.split("\n\n")[1],
               "reconstruction_at_reading": recon,
               "rms_residual": lag["rms_residual"],
               "iterations": {k: v["iterations"] for k, v in out.items()},
               "max_abs_multiplier": lag["max_abs_multiplier"],
               "multipliers_note": "nonzero because the table is rounded to 3-4 decimals: lambda = -(dc/da)^-T "
                                   "(dr/da)' r is of the order of the residuals; on noise-free data they vanish "
                                   "(tests/test_closed_loop.py)",
               "methods": out, "branch_strategies": branch_rows, "report": REPORT,
               "n_multipliers": len(mult)}
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=2, default=float)
    print(f"five-bar reading: table reproduced with RMS {recon['rms']:.2e} (max {recon['max_abs']:.2e}); "
          f"rows on the other branch: {other}")
    print(df.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print(f"spatial-written loop: {out['lagrange_spatial_written']['reduction']}")
    for k, v in branch_rows.items():
        print(f"seed strategy '{k}': " + (v["error"] if "error" in v else
                                          f"rows on the wrong branch {v['rows_on_wrong_branch']}, "
                                          f"rms {v['rms_residual']:.3g}"))
    return summary


# -- CLI: kinecal calibrate --mechanism FILE --data CSV --enforce lagrange|penalty:W|eliminate ------------------------
def add_arguments(parser):
    """Arguments of the closed-loop calibration command (the lead wires them into the CLI)."""
    parser.add_argument("--mechanism", required=True, help="mechanism description (TOML, see kinecal.models.closed)")
    parser.add_argument("--data", required=True, help="CSV: one column per measured joint [rad] (or NAME_deg [deg]) "
                                                      "and per measured component, e.g. P.x,P.y,P.z [m]")
    parser.add_argument("--enforce", default="lagrange", help="lagrange | penalty:WEIGHT | eliminate [lagrange]")
    parser.add_argument("--free", help="parameters to estimate (names or globs, comma separated) [the file's free]")
    parser.add_argument("--fix", help="parameters to hold at their nominal value")
    parser.add_argument("--out", default="kinecal-out/calibrate_closed", help="output directory")
    return parser


def run(args) -> int:
    """Calibrate (kinecal.studies.closed_calibration.calibrate_closed); prints the parameter table, writes
    OUT/summary.json and OUT/parameters.csv, and OUT/result.json after a successful solve. 0 on success, 3 when
    the solve failed (the mechanism and data errors are raised as MechanismError / DataError)."""
    from .closed_calibration import ClosedSolveFailed, calibrate_closed

    try:
        cal = calibrate_closed(mechanism=args.mechanism, data=args.data, enforce=args.enforce, free=args.free,
                               fix=args.fix, log=print)
    except ClosedSolveFailed as e:  # the attempt is still written (summary.json, parameters.csv), no result.json
        e.calibration.save(args.out)
        return 3
    cal.save(args.out)
    return 0


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "kinecal-out/five_bar")
