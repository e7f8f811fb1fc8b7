"""002 section 2.2: calibration of a redundant 7-joint arm (PUMA-like, joint 4 a prismatic telescopic forearm).

For each kinematic model (DH, MDH, placement, POE) of the built-in ``puma7`` arm and the report's 12 joint sets:
  1. the identification Jacobian of noise-free 6D pose data at the nominal parameters and its rank, against the
     expected number of independent parameters N = 4R + 2P + 6 (= 32 for six revolute and one prismatic joint);
  2. a complete, non-redundant model: the identifiable base set of that Jacobian; the "true" robot perturbs exactly
     those parameters (1 mm, 0.1 deg), the noise-free poses of the true robot are fitted (Ipopt, and damped
     Gauss-Newton as a cross-check) and the parameter error norm and the held-out pose error are reported;
  3. the alternative reading of the table with joint 4 revolute (its column in degrees): rank only (expected 34) and
     the smallest singular value of the column-scaled Jacobian (joint 4 then moves < 1 deg over the 12 sets).

Run: ``python -m kinecal.studies.redundant_7dof [out_dir]``; writes summary.json and redundant_7dof.csv.
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

D2R = np.pi / 180

# 002 section 2.2: 12 joint sets; degrees for the revolute joints, joint 4 (prismatic) in metres.
JOINT_SETS = [
    [10, 20, 30, .4, 50, 60, 70],
    [-10, -30, -40, .43, -40, -30, 90],
    [20, 50, 70, .16, -10, 20, -50],
    [-60, 15, 90, .20, 30, 45, 10],
    [-30, 45, -30, .30, 20, -10, -30],
    [45, 60, 10, .1, 70, -46, 30],
    [-45, -20, -10, .25, -50, -60, 20],
    [0, -60, -70, .3, -20, -20, 45],
    [60, 90, -90, .35, -30, 30, -45],
    [30, -50, 40, .50, -70, 90, -90],
    [10, 0, 45, -.1, 75, 35, 0],
    [-90, -90, -45, -.2, 25, -45, -20],
]
REPORT_VALUE = 2.7e-29  # the report's parameter error norm
MODELS = ("dh", "mdh", "placement", "poe")
QUICK_MODELS = ("dh", "poe")


def joint_matrix(kinds):
    """The 12 joint sets as a (12, 7) array: degrees -> radians for revolute joints, prismatic used as-is."""
    Q = np.array(JOINT_SETS, float)
    for j, k in enumerate(kinds):
        if k == "R":
            Q[:, j] *= D2R
    return Q


def expected_rank(chain):
    sk = chain.skeleton
    return 4 * sk.n_revolute + 2 * sk.n_prismatic + 6


def parallel_pairs(chain, tol=1e-9):
    """Consecutive joints with parallel axes at q = 0 (there the DH model is not complete: one parameter short)."""
    ax = chain.skeleton.axes_at_zero()
    names = chain.skeleton.joint_names
    return [f"{names[i]}|{names[i + 1]}" for i in range(len(ax) - 1)
            if abs(float(np.dot(ax[i][1], ax[i + 1][1]))) > 1 - tol]


def pose_errors(chain, Q, x_est, x_true):
    """Max position error [m] and max rotation angle [rad] of x_est against x_true at configurations Q."""
    from kinecal.problems import pose_distance

    pos, rot = pose_distance(chain.fk_many(Q, x_est), chain.fk_many(Q, x_true))
    return float(pos.max()), float(rot.max())


def study_model(model, seed=0, log=print):
    from kinecal.models.robots import load_robot
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
    from kinecal.solvers import GaussNewton, identifiability, null_space_combinations, residuals_and_jacobian, solve

    rng = np.random.default_rng(seed)
    chain = load_robot("puma7", model=model)
    kinds = [j.kind for j in chain.skeleton.joints]
    Q = joint_matrix(kinds)
    rows = simulate.measure(chain, Q, chain.params.nominal, "pose", 0, 0, rng)
    problem = open_chain_ls(chain, rows)
    _, J = residuals_and_jacobian(problem)
    ident = identifiability(J, problem.x_names)
    n_exp = expected_rank(chain)
    free = list(ident.identifiable)

    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng, names=free)
    rows_t = simulate.measure(chain, Q, truth, "pose", 0, 0, rng)
    problem_t = open_chain_ls(chain, rows_t, OpenChainOptions(free=free))
    res = solve(problem_t)  # Ipopt, Gauss-Newton Hessian
    res_gn = solve(problem_t, GaussNewton())  # the damped Gauss-Newton loop, as a cross-check
    idx = [problem_t.x_names.index(n) for n in free]
    err = float(np.linalg.norm(res.x[idx] - truth[idx]))
    err_gn = float(np.linalg.norm(res_gn.x[idx] - truth[idx]))
    Qh = simulate.random_configurations(chain, 50, rng)
    hpos, hrot = pose_errors(chain, Qh, res.x, truth)
    par = parallel_pairs(chain)
    out = {
        "model": model, "n_params": len(problem.x_names), "rank": int(ident.rank), "expected_rank": int(n_exp),
        "parallel_axis_pairs": par,
        # DH cannot describe a misalignment of consecutive parallel axes (Hayati): one independent parameter lost
        # per parallel pair; MDH, placement and POE are complete
        "expected_rank_model": int(n_exp - len(par)) if model == "dh" else int(n_exp),
        "param_error_norm": err, "param_error_norm_gn": err_gn,
        "holdout_max_pos_m": hpos, "holdout_max_rot_rad": hrot,
        "iterations": int(res.iterations), "iterations_gn": int(res_gn.iterations),
        "success": bool(res.success), "success_gn": bool(res_gn.success), "status": str(res.status),
        "status_gn": str(res_gn.status), "condition_number": float(ident.condition_number),
        "redundant": list(ident.unidentifiable),
        "null_space": null_space_combinations(J, problem.x_names),
    }
    log(f"  {model}: {len(problem.x_names)} params, rank {ident.rank} (expected {n_exp}), |x - x_true| = {err:.3g} "
        f"(gn {err_gn:.3g}), held-out max {hpos * 1e3:.3g} mm, {res.status}")
    return out


def revolute_reading(models=("dh",), seed=0):
    """Joint 4 read as revolute (its column in degrees): rank and smallest singular value of the Jacobian, DH first
    then the other models (the 7R arm has the joint-4 and joint-5 axes coincident at the nominal)."""
    out = [_revolute_one(m, seed) for m in models]
    return {**out[0], "per_model": out}


def _revolute_one(model, seed=0):
    from kinecal.models.robots import PUMA7_DH, _dh_chain
    from kinecal.problems import open_chain_ls, simulate
    from kinecal.solvers import identifiability, residuals_and_jacobian

    table = [("joint4", "R", 0.0, 0.2, 0.0, 0.0) if r[0] == "joint4" else r for r in PUMA7_DH]
    chain = _dh_chain(table, "puma7R", model, (1,))
    Q = joint_matrix(["R"] * 7)
    rows = simulate.measure(chain, Q, chain.params.nominal, "pose", 0, 0, np.random.default_rng(seed))
    problem = open_chain_ls(chain, rows)
    _, J = residuals_and_jacobian(problem)
    ident = identifiability(J, problem.x_names)
    s = np.asarray(ident.singular_values)
    return {"model": model, "rank": int(ident.rank), "expected_rank": int(expected_rank(chain)),
            "n_params": len(problem.x_names), "smallest_singular_value": float(s[ident.rank - 1]),
            "largest_singular_value": float(s[0]), "condition_number": float(ident.condition_number),
            "joint4_range_deg": float(np.ptp(np.array(JOINT_SETS)[:, 3])),
            "redundant": list(ident.unidentifiable)}


def main(out_dir, quick=False):
    import pandas as pd

    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    models = QUICK_MODELS if quick else MODELS
    print(f"redundant 7-joint arm (002 section 2.2), 12 joint sets, models: {', '.join(models)}")
    per_model = [study_model(m) for m in models]
    rev = revolute_reading(("dh",) + tuple(m for m in models if m != "dh"))
    dh = next(r for r in per_model if r["model"] == "dh")
    reading = (
        "Joint 4 is taken as prismatic (a telescopic forearm link): its column in the joint sets (-0.2 .. 0.5) is "
        "a length in metres, not an angle, so N = 4R + 2P + 6 = 4*6 + 2*1 + 6 = 32 independent parameters. The "
        "report's '34' is 4*7 + 6 for seven revolute joints; reading joint 4 as revolute (its column in degrees, "
        f"a motion of only {rev['joint4_range_deg']:.2g} deg) gives rank {rev['rank']} (expected "
        f"{rev['expected_rank']}) with smallest singular value {rev['smallest_singular_value']:.3g} of the "
        f"column-scaled Jacobian (condition number {rev['condition_number']:.3g}); "
        + ", ".join(f"{r['model']} rank {r['rank']} (smallest kept singular value {r['smallest_singular_value']:.3g})"
                    for r in rev["per_model"]) + ". "
        f"In the prismatic reading the DH model has rank {dh['rank']}: it is not complete at the two pairs of "
        f"consecutive parallel axes ({', '.join(dh['parallel_axis_pairs'])}), one parameter short at each; "
        + ", ".join(f"{r['model']} rank {r['rank']}" for r in per_model if r["model"] != "dh")
        + f" (expected {dh['expected_rank']}).")
    summary = {
        "param_error_norm": max(r["param_error_norm"] for r in per_model),
        "rank": dh["rank"], "expected_rank": dh["expected_rank"],
        "per_model": per_model, "revolute_reading": rev, "reading": reading,
        "report_value": REPORT_VALUE, "joint_sets": JOINT_SETS, "quick": bool(quick),
    }
    cols = ["model", "n_params", "rank", "expected_rank", "expected_rank_model", "param_error_norm", "param_error_norm_gn",
            "holdout_max_pos_m", "iterations", "success", "success_gn"]
    df = pd.DataFrame([{c: r[c] for c in cols} for r in per_model])
    df["redundant"] = [" ".join(r["redundant"]) for r in per_model]
    df.to_csv(os.path.join(out_dir, "redundant_7dof.csv"), index=False)
    pd.DataFrame(JOINT_SETS, columns=[f"q{j + 1}" for j in range(7)],
                 index=range(1, 13)).to_csv(os.path.join(out_dir, "joint_sets.csv"), index_label="set")
    summary["runtime_s"] = time.perf_counter() - t0
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    with pd.option_context("display.width", 160, "display.max_columns", 20):
        print(df[cols].to_string(index=False))
    for r in rev["per_model"]:
        print(f"7R reading ({r['model']}): rank {r['rank']} (expected {r['expected_rank']}), smallest kept singular "
              f"value {r['smallest_singular_value']:.3g}")
    print(f"max |x - x_true| = {summary['param_error_norm']:.3g} (report: {REPORT_VALUE:g}); "
          f"{summary['runtime_s']:.1f} s")
    return summary


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "kinecal-out/redundant_7dof")
