"""Polynomial compensation maps (003 eq 3-4 generalised) and ``kinecal compensate``.

For a calibrated chain (real parameters p_real) and chosen compensating joints, the exact corrections
dq_i(q) = q_comp,i(q) - q_i come from problems.inverse_compensation at sampled commands q over the workspace;
each dq_i is fitted as a polynomial of total degree k in the input joints (default: every joint but the first,
since turning joint 1 turns the nominal and the real robot alike, so dq does not depend on q1), by linear least
squares (003 eq 13-15). The degree is chosen by K-fold cross-validation among the candidates. The maps are
exported as JSON plus a small pure-Python evaluator (written out from the template below; no kinecal, no numpy).

Study ``compensation_maps``: a UR5 with simulated extended-DH g/gamma errors (model 'xdh'); position and
orientation error of the real robot along a test trajectory for: nominal (no compensation), exact compensation,
and maps of degree 1, 3, 5.
"""
from __future__ import annotations

import itertools
import json
import os
import sys

import numpy as np

EVALUATOR_TEMPLATE = '''"""Compensation maps exported by kinecal (no dependencies). dq_i = sum_k c_ik prod_j (q_j - centre_j)^e_kj / scale_j^e_kj.
Usage: from this module import compensate; q_command = compensate(q)  (radians / metres, joint order JOINTS)."""
import json

MAPS = json.loads(r"""{maps_json}""")
JOINTS = MAPS["joints"]


def corrections(q):
    z = [(q[j] - c) / s for j, c, s in zip(MAPS["inputs"], MAPS["centre"], MAPS["scale"])]
    out = [0.0] * len(JOINTS)
    for i, coeffs in zip(MAPS["outputs"], MAPS["coefficients"]):
        acc = 0.0
        for c, e in zip(coeffs, MAPS["exponents"]):
            term = c
            for zj, ej in zip(z, e):
                if ej:
                    term *= zj ** ej
            acc += term
        out[i] = acc
    return out


def compensate(q):
    return [qi + d for qi, d in zip(q, corrections(q))]
'''


def exponents(n_inputs: int, degree: int) -> list:
    """All monomial exponent tuples of total degree <= degree (constant first)."""
    out = []
    for d in range(degree + 1):
        for combo in itertools.combinations_with_replacement(range(n_inputs), d):
            e = [0] * n_inputs
            for k in combo:
                e[k] += 1
            out.append(tuple(e))
    return out


class CompensationMaps:
    """Polynomial maps dq_i(q) for the output joints, in the scaled inputs z_j = (q_j - centre_j) / scale_j."""

    def __init__(self, joints, inputs, outputs, degree, centre, scale, coefficients):
        self.joints, self.inputs, self.outputs = list(joints), list(inputs), list(outputs)
        self.degree = int(degree)
        self.centre, self.scale = np.asarray(centre, float), np.asarray(scale, float)
        self.exponents = exponents(len(self.inputs), self.degree)
        self.coefficients = np.asarray(coefficients, float)  # n_outputs x n_monomials

    @staticmethod
    def features(Z, exps):
        return np.column_stack([np.prod(Z ** np.array(e), axis=1) for e in exps])

    def corrections(self, Q) -> np.ndarray:
        Q = np.atleast_2d(np.asarray(Q, float))
        Z = (Q[:, self.inputs] - self.centre) / self.scale
        out = np.zeros_like(Q)
        out[:, self.outputs] = self.features(Z, self.exponents) @ self.coefficients.T
        return out

    def to_json(self) -> dict:
        return {"joints": self.joints, "inputs": self.inputs, "outputs": self.outputs, "degree": self.degree,
                "centre": self.centre.tolist(), "scale": self.scale.tolist(),
                "exponents": [list(e) for e in self.exponents], "coefficients": self.coefficients.tolist()}

    def evaluator_source(self) -> str:
        return EVALUATOR_TEMPLATE.format(maps_json=json.dumps(self.to_json()))

    def export(self, out_dir, stem="compensation_maps"):
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, stem + ".json"), "w") as f:
            json.dump(self.to_json(), f, indent=1)
        with open(os.path.join(out_dir, stem + "_evaluator.py"), "w") as f:
            f.write(self.evaluator_source())
        return [os.path.join(out_dir, stem + ".json"), os.path.join(out_dir, stem + "_evaluator.py")]


def fit_maps(chain, Q, dQ, degree, inputs, outputs, ridge=1e-12):
    """Least-squares fit of the corrections dQ (N x n) at commands Q, total degree `degree`."""
    lo, hi = Q[:, inputs].min(axis=0), Q[:, inputs].max(axis=0)
    centre, scale = 0.5 * (lo + hi), np.maximum(0.5 * (hi - lo), 1e-9)
    exps = exponents(len(inputs), degree)
    F = CompensationMaps.features((Q[:, inputs] - centre) / scale, exps)
    if len(F) <= F.shape[1]:
        from kinecal.problems import DataError

        raise DataError(f"degree {degree} in {len(inputs)} joints has {F.shape[1]} coefficients per map but only "
                        f"{len(F)} samples: sample more commands or lower the degree")
    A = F.T @ F + ridge * np.eye(F.shape[1])
    C = np.linalg.solve(A, F.T @ dQ[:, outputs]).T
    return CompensationMaps(chain.joint_names, inputs, outputs, degree, centre, scale, C)


def choose_degree(chain, Q, dQ, inputs, outputs, candidates=(1, 3, 5), k=5):
    """K-fold CV (row i in fold i mod K) of the RMS joint-correction error; returns (best degree, scores)."""
    scores = {}
    idx = np.arange(len(Q))
    for d in candidates:
        if len(exponents(len(inputs), d)) * 1.2 >= len(Q) * (k - 1) / k:
            continue
        err = []
        for f in range(k):
            tr, va = idx % k != f, idx % k == f
            m = fit_maps(chain, Q[tr], dQ[tr], d, inputs, outputs)
            err.append(m.corrections(Q[va])[:, outputs] - dQ[va][:, outputs])
        scores[d] = float(np.sqrt(np.mean(np.square(np.concatenate(err)))))
    return min(scores, key=scores.get), scores


def exact_corrections(chain, p_real, Q, joints=None):
    """dq = q_comp - q at the commands Q (N x n) and the Compensation (problems.inverse_compensation)."""
    from kinecal.problems.inverse_compensation import CompensationData, CompensationOptions, inverse_compensation
    from kinecal.solvers import solve
    from kinecal.solvers.compensation import TargetwiseCompensation

    problem = inverse_compensation(chain, CompensationData(p_real, Q), CompensationOptions(joints=joints))
    r = problem.answer(solve(problem, TargetwiseCompensation()))
    return r.q - Q, r


def _sample_box(rng, n, centre, half):
    return centre + (2 * rng.random((n, len(centre))) - 1) * half


def main(out_dir="kinecal-out/compensation_maps", quick=False, seed=0) -> dict:
    import pandas as pd

    from kinecal.models import load_robot
    from kinecal.problems import pose_distance, simulate
    from kinecal.studies.style import plt, save

    rng = np.random.default_rng(seed)
    os.makedirs(out_dir, exist_ok=True)
    chain = load_robot("ur5", model="xdh")
    p_real = simulate.perturbed_parameters(chain, 1e-3, 1e-3, rng, chain.params.match("*.g,*.gamma"))
    # the workspace region of the task: a box around a well-conditioned configuration (no singularities inside)
    centre = np.array([0.0, -1.3, 1.5, -1.4, 1.4, 0.0])
    half = np.array([1.0, 0.5, 0.5, 0.6, 0.5, 1.0]) * (0.6 if quick else 1.0)
    n_train = 150 if quick else 700
    Q = _sample_box(rng, n_train, centre, half)
    dQ, r_train = exact_corrections(chain, p_real, Q)
    keep = r_train.reachable
    Q, dQ = Q[keep], dQ[keep]
    inputs, outputs = list(range(1, chain.n_joints)), list(range(chain.n_joints))
    candidates = (1, 3) if quick else (1, 3, 5)
    best, scores = choose_degree(chain, Q, dQ, inputs, outputs, candidates)
    maps = {d: fit_maps(chain, Q, dQ, d, inputs, outputs) for d in candidates}
    files = maps[best].export(out_dir)
    # test trajectory: a smooth path through the box
    s = np.linspace(0, 1, 25 if quick else 100)[:, None]
    Qt = centre + half * 0.8 * np.column_stack([np.sin(2 * np.pi * s[:, 0] + k) for k in range(chain.n_joints)])
    T_nom = chain.fk_many(Qt)
    dQt, r_ex = exact_corrections(chain, p_real, Qt)

    def errs(Qc):
        """Position [m] and rotation [rad] error of the real robot at the commands Qc against the nominal poses."""
        return pose_distance(chain.fk_many(Qc, p_real), T_nom)

    table = {"nominal": errs(Qt), "exact": errs(r_ex.q)}
    for d, m in maps.items():
        table[f"map{d}"] = errs(Qt + m.corrections(Qt))
    rows = pd.DataFrame({"step": np.arange(len(Qt)),
                         **{f"pos_mm_{k}": v[0] * 1e3 for k, v in table.items()},
                         **{f"rot_deg_{k}": np.degrees(v[1]) for k, v in table.items()}})
    rows.to_csv(os.path.join(out_dir, "trajectory_errors.csv"), index=False)
    summary = {"robot": "ur5", "model": "xdh", "errors": "g, gamma: sd 1 mm, 1 mrad", "seed": seed,
               "n_train": int(len(Q)), "inputs": [chain.joint_names[i] for i in inputs],
               "cv_rms_rad": {str(k): v for k, v in scores.items()}, "chosen_degree": best,
               "exported": [os.path.basename(f) for f in files],
               "pos_max_mm": {k: float(v[0].max() * 1e3) for k, v in table.items()},
               "pos_rms_mm": {k: float(np.sqrt(np.mean(v[0] ** 2)) * 1e3) for k, v in table.items()},
               "rot_max_deg": {k: float(np.degrees(v[1].max())) for k, v in table.items()},
               "exact_all_reachable": bool(r_ex.reachable.all()), "quick": quick}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    p = plt()
    fig, ax = p.subplots(1, 2, figsize=(9, 3.4))
    for k in table:
        ax[0].semilogy(rows["step"], np.maximum(rows[f"pos_mm_{k}"], 1e-12), label=k)
        ax[1].semilogy(rows["step"], np.maximum(rows[f"rot_deg_{k}"], 1e-12), label=k)
    ax[0].set_xlabel("trajectory step"), ax[0].set_ylabel("position error [mm]"), ax[0].legend()
    ax[1].set_xlabel("trajectory step"), ax[1].set_ylabel("orientation error [deg]")
    fig.suptitle("UR5 with simulated xdh g/gamma errors: nominal vs exact vs polynomial compensation maps")
    save(fig, os.path.join(out_dir, "trajectory_errors"))
    print(f"compensation maps -> {out_dir} (CV degree {best}, scores {scores})")
    for k in table:
        print(f"  {k:8s} pos max {summary['pos_max_mm'][k]:.3e} mm  rot max {summary['rot_max_deg'][k]:.3e} deg")
    return summary


# ------------------------------------------------------------------------------------------ kinecal compensate
def add_arguments(parser):
    parser.add_argument("--model", required=True, help="calibration result folder (result.json of kinecal calibrate)")
    parser.add_argument("--targets", required=True, help="CSV of joint targets, one column per joint (rad / m)")
    parser.add_argument("--joints", default=None, help="compensating joints, comma separated (default: all)")
    parser.add_argument("--target", default="pose", choices=("pose", "position"))
    parser.add_argument("--trajectory", action="store_true", help="warm start from the previous row, smoothness")
    parser.add_argument("--out", default=None, help="output CSV (default: <targets>_compensated.csv)")


# what compensate reads from result.json (studies/report.py's schema notation)
def _result_schema():
    from .report import Opt, Req, NUM, STR

    return {"robot": Req(STR), "model": Req(STR), "base_frame": Opt(STR), "tool_frame": Opt(STR),
            "parameters": Req([{"name": Req(STR), "estimate": Req(NUM)}])}


def chain_from_result(result_dir):
    """The chain and the calibrated parameter vector of a kinecal calibrate result folder; a missing folder, an
    unreadable result.json, a key missing or of the wrong type, a robot or frame that no longer loads: one error
    naming the folder or the file."""
    from kinecal.models import load_robot
    from kinecal.problems import DataError

    from .report import read_result_json

    res = read_result_json(result_dir, _result_schema(), flag="--model")
    path = os.path.join(result_dir, "result.json")
    if res.get("drift"):
        terms = ", ".join(f"{d.get('column')}:{d.get('glob')}" for d in res["drift"] if isinstance(d, dict))
        raise DataError(f"{path}: a drift result (--drift {terms}): its parameters vary with a covariate and "
                        f"compensation needs constant ones; calibrate without --drift for the map")
    try:
        chain = load_robot(res["robot"], res.get("base_frame"), res.get("tool_frame"), res["model"])
    except (ValueError, KeyError) as e:
        if not type(e).__module__.startswith("kinecal."):
            raise
        raise DataError(f"{path}: its robot does not load: {e.args[0] if isinstance(e, KeyError) else e}") from None
    est = {p["name"]: p["estimate"] for p in res["parameters"]}
    missing = [n for n in chain.params.names if n not in est]
    if missing:
        raise DataError(f"{path}: {len(missing)} parameter(s) of the chain are not in the result, e.g. "
                        f"{', '.join(missing[:5])}")
    return chain, chain.params.vector(est)


def _read_targets(path, chain):
    """The N x n joint targets [rad, m] of a table (CSV or Parquet, read as measurement tables are: _deg / _mm
    suffixes and a '# units:' header converted), every joint of the chain a column of finite numbers; DataError
    naming the file, column and row otherwise."""
    import re

    import pandas as pd

    from kinecal.problems import DataError, read_table

    df = read_table(path)
    missing = [j for j in chain.joint_names if j not in df.columns]
    if missing:
        raise DataError(f"{path}: missing joint column(s) {', '.join(missing)} (columns: "
                        f"{', '.join(map(str, df.columns))})")
    ju = df.attrs.get("joint_units") or {}
    suffixed = {re.sub(r"_(mm|m|cm|deg|rad)$", "", c) for c in ju.get("suffixed", ())}
    Q = np.empty((len(df), chain.n_joints))
    for k, jt in enumerate(chain.skeleton.joints):
        col = df[jt.name]
        v = pd.to_numeric(col, errors="coerce").to_numpy(float)
        bad = np.flatnonzero(~np.isfinite(v))
        if len(bad):
            cell = col.iloc[bad[0]]
            what = "is empty" if pd.isna(cell) else f"{cell!r} is not a finite number"
            raise DataError(f"{path}: column '{jt.name}' row {bad[0] + 1} {what}")
        if jt.name not in suffixed:  # header units on a joint column without a suffix
            v = v * (ju.get("angle", 1.0) if jt.kind == "R" else ju.get("length", 1.0))
        Q[:, k] = v
    return Q


def run(args) -> int:
    import pandas as pd

    from kinecal.problems import DataError
    from kinecal.problems.inverse_compensation import CompensationData, CompensationOptions, inverse_compensation
    from kinecal.solvers import solve
    from kinecal.solvers.compensation import TargetwiseCompensation

    from .cli import check_output_file

    path = args.out or os.path.splitext(args.targets)[0] + "_compensated.csv"
    check_output_file(path, "--out")
    chain, p_real = chain_from_result(args.model)
    joints = args.joints
    if joints is not None:
        joints = tuple(s.strip() for s in joints.split(",") if s.strip())
        if not joints:
            raise DataError(f"--joints '{args.joints}': name at least one compensating joint "
                            f"({', '.join(chain.joint_names)})")
    Q = _read_targets(args.targets, chain)
    problem = inverse_compensation(chain, CompensationData(p_real, Q),
                                   CompensationOptions(target=args.target, joints=joints))
    method = TargetwiseCompensation(trajectory=args.trajectory, smooth=1.0 if args.trajectory else 0.0)
    r = problem.answer(solve(problem, method))
    out = pd.DataFrame(r.q, columns=chain.joint_names)
    out["reachable"] = r.reachable
    out["pos_residual_mm"] = r.pos_err_m * 1e3
    out["rot_residual_deg"] = np.degrees(r.rot_err_rad)
    out["pos_uncompensated_mm"] = r.uncompensated_pos_err_m * 1e3
    from kinecal.models.common import atomic_write

    atomic_write(path, lambda f: out.to_csv(f, index=False))
    print(f"kinecal compensate: {len(out)} rows -> {path}; unreachable {int((~r.reachable).sum())}; "
          f"max residual {out['pos_residual_mm'].max():.3g} mm (uncompensated {out['pos_uncompensated_mm'].max():.3g} mm)")
    return 0 if r.reachable.all() else 1


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "kinecal-out/compensation_maps")
