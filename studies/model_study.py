"""Study: calibration model structures and identifiability (002 section 2.4), N = 4R + 2P + 6.

For robots x model structures x measurement types: p (free parameters), the rank of the identification Jacobian
(pivoted QR of the column-scaled Jacobian, stacked over random joint sets), the expected count (pose:
4R + 2P + 6; position of a point off the last axis: 4R + 2P + 3), the redundant parameters and the condition number
of the identifiable set. Then two checks of the theory:
  - completeness: every model fitted to the noise-free forward kinematics of a perturbed placement model (the
    "real robot"); complete models reproduce it (residual ~1e-12), incomplete ones do not;
  - joint motion: a data set that never moves joint 3 loses exactly the parameters just before it.
Writes summary.json (rows with rank and expected), model_study.csv, spectra figure (singular values).

    python -m kinecal.studies.model_study [OUT_DIR]      kinecal study model_study [--quick]
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

TOOL_POINT = [0.05, 0.03, 0.1, 0.0, 0.0, 0.0]  # measured frame off the last axis [m]
MODELS = ["complete", "complete_shifted", "placement", "dh", "mdh", "xdh", "poe"]


def robots(quick):
    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "real")
    tiago = (os.path.join(here, "tiago", "tiago_48_schunk.urdf"), "universe", "wrist_ft_tool_link", "tiago (torso+arm)")
    full = [("arm3r", None, None, "3R arm (002 fig 10)"), ("stanford", None, None, "Stanford arm (000)"),
            ("puma7", None, None, "7-joint arm (002 sec 2.2)"), ("ur5", None, None, "ur5"),
            ("panda", None, None, "panda"), ("kinova", None, None, "kinova"), tiago]
    return full[:4] if quick else full


def _chain(spec, base, tool, model):
    from kinecal.models import Chain, load_robot

    c0 = load_robot(spec, base, tool, "placement")
    return Chain(c0.skeleton, model, (1,), None, TOOL_POINT, c0.name, c0.pin_model)


def _jacobian_r(chain, kind, Q, p=None, free=None):
    """(problem, R) of noise-free `kind` data of parameters p (default nominal) at configurations Q: R is the
    triangular factor of the stacked identification Jacobian J = Q R at the nominal (J'J = R'R: the same rank,
    column norms and base set as J, n x n whatever the number of rows)."""
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
    from kinecal.solvers import LeastSquaresEvaluator

    rows = simulate.measure(chain, Q, chain.params.nominal if p is None else p, kind, 0, 0)
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free))
    # the evaluator itself, not a solve's identifiability check: this study wants R of every column, and the rank
    # of data sets too small to calibrate from (the check refuses fewer measured components than parameters)
    ev = LeastSquaresEvaluator(problem.residual, compile=False)
    ev.set_data(problem.q, problem.y, problem.w)
    return problem, ev.jacobian_r(problem.x0)


def identify(chain, kind, Q, tol=1e-8, preference=None):
    """(row dict, identifiability, names, R) of one chain, measurement type and joint sets."""
    from kinecal.solvers import identifiability, null_space_combinations

    problem, R = _jacobian_r(chain, kind, Q)
    names = problem.free_names
    Rf = R[:, problem.free]
    ident = identifiability(Rf, names, tol=tol, **({"preference": preference} if preference else {}))
    sk = chain.skeleton
    expected = 4 * sk.n_revolute + 2 * sk.n_prismatic + (6 if kind == "pose" else 3)
    keep = [names.index(n) for n in ident.identifiable]
    Rk = Rf[:, keep]
    Rk = Rk / np.linalg.norm(Rk, axis=0)
    sv = np.linalg.svd(Rk, compute_uv=False)
    row = {"robot": chain.name, "model": chain.model, "measure": kind, "R": sk.n_revolute, "P": sk.n_prismatic,
           "p": len(names), "rank": ident.rank, "expected": expected, "complete": ident.rank == expected,
           "n_redundant": len(ident.unidentifiable), "redundant": list(ident.unidentifiable),
           "cond": float(sv[0] / sv[-1]),
           "null_space_examples": null_space_combinations(Rf, names, tol)[:3]}
    return row, ident, names, R


def fk_fit(spec_robot, model, rng, n=40):
    """Fit `model` to the noise-free poses of a perturbed placement model: (position RMS over the poses [m],
    Solution)."""
    from kinecal.problems import OpenChainOptions, open_chain_ls, register_frames, row_errors, simulate
    from kinecal.solvers import GaussNewton, solve

    real = _chain(*spec_robot[:3], "placement")
    Q = simulate.random_configurations(real, n, rng)
    truth = simulate.perturbed_parameters(real, 1e-3, np.radians(0.1), rng)
    rows = simulate.measure(real, Q, truth, "pose", 0, 0)
    chain = _chain(*spec_robot[:3], model)
    problem = open_chain_ls(chain, rows, OpenChainOptions(x0=register_frames(chain, rows), sigma_pos_m=1e-3,
                                                          sigma_rot_rad=1e-3))
    res = solve(problem, GaussNewton(compile=False))
    pos, _ = row_errors(chain, res.x, rows)
    return float(np.sqrt(np.mean(pos ** 2))), res


def main(out_dir, quick=False):
    import pandas as pd

    from kinecal.problems import simulate
    from kinecal.solvers import frozen_joints

    from .style import plt, save

    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(0)
    rows, spectra = [], {}
    n_q = 30 if quick else 60
    models = ["complete", "placement", "dh", "mdh"] if quick else MODELS
    from .progress import Progress

    bar = Progress(len(robots(quick)), "model_study: robots")
    for rb in robots(quick):
        Q = None
        for model in models:
            chain = _chain(*rb[:3], model)
            if Q is None:
                Q = simulate.random_configurations(chain, n_q, rng)
            for kind in ("pose", "position"):
                row, ident, names, R = identify(chain, kind, Q)
                row["robot"] = rb[3]
                rows.append(row)
                if rb[0] == "ur5" and kind == "pose":
                    Rs = R / np.where(np.linalg.norm(R, axis=0) > 0, np.linalg.norm(R, axis=0), 1)
                    spectra[model] = np.linalg.svd(Rs, compute_uv=False)
        bar.step(note=rb[3])
    bar.close()
    df = pd.DataFrame(rows)
    df.to_csv(os.path.join(out_dir, "model_study.csv"), index=False)

    # completeness: fit each model to a perturbed placement robot (ur5 and the 3R arm)
    fits = []
    for rb in [r for r in robots(quick) if r[0] in ("ur5", "arm3r")]:
        for model in models:
            rms, res = fk_fit(rb, model, np.random.default_rng(1))
            fits.append({"robot": rb[3], "model": model, "fit_rms_m": rms, "success": res.success})
    # joint motion: joint 3 held fixed loses the parameters just before it
    chain = _chain("ur5", None, None, "complete")
    Q = simulate.random_configurations(chain, n_q, rng)
    full, ident_full, names, _ = identify(chain, "pose", Q)
    Qf = Q.copy()
    Qf[:, 2] = 0.3
    j3, j4 = chain.joint_names[2], chain.joint_names[3]
    # the parameters of joint 3 merge with those of joint 4; preferring joint 4's shows the ones that vanish
    frozen, ident_frozen, _, _ = identify(chain, "pose", Qf, preference=("base.*", "tool*.*", j4 + ".*"))
    lost = sorted(set(ident_frozen.unidentifiable) - set(ident_full.unidentifiable))
    motion = {"joint": j3, "rank_moving": full["rank"], "rank_fixed": frozen["rank"],
              "lost": lost, "lost_are_joint3_block": all(n.startswith(j3 + ".") for n in lost),
              "frozen_report": [f"joint '{n}' never moves (range {np.degrees(r):.3g} deg)"
                                for n, r in frozen_joints(Qf, chain.joint_names)]}

    # figure: singular value spectra of the column-scaled Jacobian, ur5, pose data
    p = plt()
    fig, ax = p.subplots(figsize=(6.5, 3.6))
    for model, s in spectra.items():
        ax.semilogy(np.arange(1, len(s) + 1), np.maximum(s / s[0], 1e-17), "o-", ms=3, label=model)
    ax.axvline(30.5, color="k", lw=0.8, ls="--")
    ax.set_xlabel("singular value index (dashed: N = 4R + 2P + 6 = 30)")
    ax.set_ylabel("singular value / largest [-]")
    ax.set_title("UR5, 6D pose data: spectra of the column-scaled identification Jacobian per model structure")
    ax.legend(ncol=2)
    figs = save(fig, os.path.join(out_dir, "spectra"))
    summary = {"rows": [{k: r[k] for k in ("robot", "model", "measure", "p", "rank", "expected", "complete",
                                            "n_redundant", "redundant", "cond")} for r in rows],
               "all_complete_models_full_rank": bool(df[df.model == "complete"]["complete"].all()),
               "fk_fit": fits, "joint_motion": motion, "figures": figs, "quick": quick,
               "runtime_s": time.perf_counter() - t0,
               "notes": ["position rows: the measured point is 0.05, 0.03, 0.1 m off the last joint frame; a point on "
                         "the last axis loses two more (that joint's perpendicular rotations)",
                         "plain DH loses one parameter per pair of parallel consecutive axes; MDH (beta) restores it",
                         "complete_shifted (the second perpendicular rotation moved past the joint, fig 11 reading) "
                         "is full rank only without parallel consecutive axes"]}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    show = df[["robot", "model", "measure", "p", "rank", "expected", "cond"]]
    print(show.to_string(index=False))
    print("fit of a perturbed placement robot (RMS, m):",
          ", ".join(f"{r['robot']}/{r['model']} {r['fit_rms_m']:.1e}" for r in fits))
    print(f"joint 3 fixed: rank {motion['rank_moving']} -> {motion['rank_fixed']}, lost {', '.join(lost)}")
    return summary


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join("kinecal-out", "model_study"))


def identify_report(robot="ur5", base_frame=None, tool_frame=None, model="placement", measure="pose", poses=60,
                    seed=0, data=None, log=print):
    """The identifiability table of one chain (``kinecal identify``): from random joint sets within the limits, or
    from the joint columns of a measurement table (then frozen joints are named)."""
    from kinecal.models import load_robot
    from kinecal.problems import simulate
    from kinecal.solvers import confounded_with, frozen_joints

    chain = load_robot(robot, base_frame, tool_frame, model)
    if data:
        from kinecal.problems import read_table, to_arrays

        from .cli import naming_file

        # read as calibrate reads it: units converted, an unreadable/binary/empty file a DataError naming it
        Q = naming_file(data, to_arrays, read_table(data), chain, measure, warn=lambda *a: None).q
    else:
        if int(poses) < 1:
            from kinecal.problems import DataError

            raise DataError(f"poses={poses}: need at least one random joint set")
        Q = simulate.random_configurations(chain, poses, np.random.default_rng(seed))
    kind = "pose" if measure == "pose" else "position"
    row, ident, names, R = identify(chain, kind, Q)
    Rf = R[:, [chain.params.names.index(n) for n in names]]
    log(f"{chain.name}: {chain.n_joints} joints ({row['R']} R, {row['P']} P), model {model}, {kind} data, "
        f"{len(Q)} joint sets")
    log(f"  free parameters p = {row['p']}, rank = {row['rank']}, expected 4R + 2P + {6 if kind == 'pose' else 3}"
        f" = {row['expected']}, condition number of the identifiable set {row['cond']:.3g}")
    if row["rank"] < row["expected"]:
        log(f"  the model is not complete for these data: {row['expected'] - row['rank']} essential parameter(s) "
            f"missing")
    for n, r in frozen_joints(Q, chain.joint_names):
        log(f"  joint '{n}' never moves (range {np.degrees(r):.3g} deg): the parameters just before it vanish")
    if ident.unidentifiable:
        log(f"  redundant ({len(ident.unidentifiable)}), with what absorbs each:")
        for n in ident.unidentifiable:
            c = confounded_with(Rf, names, n, ident.identifiable)
            log(f"    {n:28s} {'with ' + ', '.join(c) if c else '(not seen by the data)'}")
    return row
