"""README claims that had no test (issue 24), each checked against a reference outside the code it tests: the source
report's tables (SEED-NOTES), Taylor-remainder orders, the truth that generated simulated data, another back end,
pinocchio on an exported file, the file system's own record of write times."""
import json
import os

import numpy as np
import pandas as pd
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from kinecal.models import load_robot
from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
from kinecal.studies.cli import main


# ---------------------------------------------------------------------------------------------- studies
def test_study_five_bar_quick_reproduces_the_report_table(tmp_path):
    """`kinecal study five_bar --quick`: the reading of 002 eq 41-47 reproduces the printed table (SEED-NOTES: RMS
    3.4e-4 over the 45 coordinates, max 9.8e-4, 41 of 45 entries equal when rounded, rows 11 and 13 on the other
    branch); the calibrated fit leaves the table's rounding (entries to 3 decimals: sd 1e-3/sqrt(12) = 2.9e-4 per
    coordinate, times sqrt(32/45) for the 13 fitted parameters: 2.4e-4); Lagrange and elimination are two
    formulations of one problem (same objective), the penalty converges to it as 1/weight and takes more iterations."""
    out = tmp_path / "fb"
    assert main(["study", "five_bar", "--quick", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    rec = s["reconstruction_at_reading"]
    assert abs(rec["rms"] - 3.4e-4) < 0.05e-4 and abs(rec["max_abs"] - 9.8e-4) < 0.05e-4
    assert rec["entries_equal_when_rounded"] == 41 and rec["rows_on_other_branch"] == [11, 13]
    m = s["methods"]
    assert m["lagrange"]["success"] and m["eliminate"]["success"]
    assert 0.6 * 2.4e-4 < m["lagrange"]["rms_residual"] < 1.3 * 2.4e-4 < rec["rms"]
    lag = m["lagrange"]["objective"]
    assert abs(m["eliminate"]["objective"] - lag) < 1e-9 * lag
    pen = next(v for k, v in m.items() if k.startswith("penalty"))
    assert abs(pen["objective"] - lag) < 1e-3 * lag and pen["closure_violation"] < 1e-6
    assert pen["iterations"] > m["lagrange"]["iterations"]
    assert m["lagrange"]["closure_violation"] < 1e-10
    # the branch of every row follows the table (rows 11 and 13: index 10, 12)
    branch = np.array(m["lagrange"]["branch"])
    assert set(np.flatnonzero(branch != branch[0])) == {10, 12}


def test_closed_loop_formulations_agree_and_the_penalty_violation_falls_as_one_over_the_weight():
    """The closed_loop_formulations study's claims on its smallest case (its --quick run takes about a minute on 2
    cores, too long for the suite): on the planar five-bar and the spatial RSUR loop, Lagrange and elimination give
    the same estimate with the loop closed to rounding; on the five-bar, once the weight dominates (>= 1e3 here:
    the objective is in units of the noise variance), the penalty's closure violation scales as 1/weight."""
    from kinecal.problems.closed_loop import Eliminate, Lagrange, Penalty
    from kinecal.studies import closed_loop_formulations as clf

    for make in (clf.five_bar_data, clf.rsur_data):
        mech, free, data, A = make(15, np.random.default_rng(0))
        theta0 = clf.perturbed(mech, free, np.random.default_rng(1))
        lag, _ = clf.run_one(mech, free, data, A, Lagrange(), theta0, want_cond=False)
        eli, _ = clf.run_one(mech, free, data, A, Eliminate(), theta0, want_cond=False)
        assert lag["success"] and eli["success"]
        assert lag["closure_violation"] < 1e-10 and eli["closure_violation"] < 1e-10
        assert abs(lag["max_abs_param_error"] - eli["max_abs_param_error"]) < 1e-8
        assert abs(lag["rms_residual"] - eli["rms_residual"]) < 1e-9 * lag["rms_residual"]
        if make is clf.five_bar_data:  # on the RSUR loop the large weights do not converge (the study's finding)
            p3, _ = clf.run_one(mech, free, data, A, Penalty(1e3), theta0, want_cond=False)
            p4, _ = clf.run_one(mech, free, data, A, Penalty(1e4), theta0, want_cond=False)
            ratio = p3["closure_violation"] / p4["closure_violation"]
            assert 5 < ratio < 20, ratio
            # a relaxed loop fits a little better, and tends to the closed one as the weight grows
            assert p3["rms_residual"] < p4["rms_residual"] <= lag["rms_residual"] < 1.02 * p4["rms_residual"]


def test_study_perturbation_orders_quick_has_the_taylor_orders(tmp_path):
    """`kinecal study perturbation_orders --quick`: the remainder of a first / second order expansion falls with
    slope 2 / 3 in the error size (Taylor), compensation of order 1 / 2 leaves residuals of order 2 / 3, none leaves
    order 1; at 1 mm / 0.1 deg errors on a UR5 the README's numbers: order 1 under 0.1 mm, order 2 under 1e-3 mm,
    exact under 1e-11 mm."""
    out = tmp_path / "po"
    assert main(["study", "perturbation_orders", "--quick", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    for arm in ("stanford", "ur5"):
        f, c = s["forward_slopes"][arm], s["compensation_slopes"][arm]
        assert abs(f["first_order"] - 2) < 0.02 and abs(f["second_order"] - 3) < 0.02
        assert abs(c["uncompensated"] - 1) < 0.02 and abs(c["order1"] - 2) < 0.02 and abs(c["order2"] - 3) < 0.02
        assert abs(c["eq4_9"] - 3) < 0.02 and abs(s["evaluation_slopes"][arm]["series"] - 3) < 0.02
    r = s["realistic_1mm_0.1deg"]["ur5"]
    assert r["exact"]["max_mm"] < 1e-11 < r["order2"]["max_mm"] < 1e-3 < r["order1"]["max_mm"] < 0.1
    assert r["uncompensated"]["max_mm"] > 1.0


def test_study_conjoint_rotation_quick_fits_the_closed_forms_of_003(tmp_path):
    """`kinecal study conjoint_rotation --quick` against SEED-NOTES' independent fits of 003 sec 2 (|theta5| <= 90
    deg): eq 8-9 with the sign rule fits to 5.06e-12, -1.208e-6, 0.09125 (within 0.02 deg of the printed eq 16);
    eq 7 as printed to 2.9e-12, -1.05e-6, 0.0882. The non-coaxiality 0.3263 mm is compensated exactly."""
    out = tmp_path / "cr"
    assert main(["study", "conjoint_rotation", "--quick", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    n = s["non_perpendicularity_56"]
    # (value, half a unit of the last printed digit)
    for got, want in ((n["poly5_coefficients_eq8"], ((5.06e-12, 0.005e-12), (-1.208e-6, 0.0005e-6), (0.09125, 5e-6))),
                      (n["poly5_coefficients_eq7"], ((2.9e-12, 0.05e-12), (-1.05e-6, 0.005e-6), (0.0882, 5e-5)))):
        for g, (w, tol) in zip(got, want):
            assert abs(g - w) <= tol, (got, want)
    assert n["eq16_max_deviation_from_eq8_deg"] < 0.02
    assert s["coaxiality_before_mm"] == pytest.approx(0.3263) and s["coaxiality_after_mm"] < 1e-6


# ---------------------------------------------------------------------------------------------- solver reuse
def test_new_data_of_the_same_shape_reuses_the_built_solver_and_gives_a_fresh_solve():
    """README: `solve(problem.with_rows(y=...))` reuses the built solver: the same back end object serves the new
    data, and its answer equals the answer of a solver built afresh for that data (caches cleared)."""
    from kinecal.solvers import clear_caches, solve
    from kinecal.solvers.methods import least_squares_backend

    rng = np.random.default_rng(11)
    chain = load_robot("ur5")
    Q = simulate.random_configurations(chain, 30, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, 1e-3, rng)
    opts = OpenChainOptions(sigma_pos_m=2e-5, sigma_rot_rad=2e-5)
    a = open_chain_ls(chain, simulate.measure(chain, Q, truth, "pose", 2e-5, 2e-5, rng), opts)
    sa = solve(a)
    b = a.with_rows(y=simulate.measure(chain, Q, truth, "pose", 2e-5, 2e-5, rng).y)
    backend = least_squares_backend(a)
    sb = solve(b)
    assert least_squares_backend(b) is backend
    clear_caches()
    fresh = solve(b)
    assert least_squares_backend(b) is not backend  # rebuilt
    assert np.abs(sb.x - fresh.x).max() < 1e-12
    assert np.nanmax(np.abs(sb.std_errors - fresh.std_errors)) < 1e-9 * np.nanmax(fresh.std_errors)
    assert np.abs(sb.x - sa.x).max() > 1e-7  # the new data were used


# ---------------------------------------------------------------------------------------------- convert
def test_convert_with_units_writes_metres_and_radians(tmp_path):
    """`kinecal convert` of a table in millimetres and degrees (column suffixes and a header comment): the written
    Parquet file holds metres and radians under the plain names (reference: the values divided by 1000 and
    converted by numpy), and reads back to the same calibration rows as the original."""
    from kinecal.problems import read_table, to_arrays

    chain = load_robot("ur5")
    rng = np.random.default_rng(2)
    Q = simulate.random_configurations(chain, 6, rng)
    T = chain.fk_many(Q)
    rpy = Rotation.from_matrix(T[:, :3, :3]).as_euler("xyz")  # extrinsic x-y-z: R = Rz(yaw) Ry(pitch) Rx(roll)
    cols = {f"{j}_deg": np.degrees(Q[:, k]) for k, j in enumerate(chain.joint_names)}
    cols.update({"x_mm": 1e3 * T[:, 0, 3], "y": 1e3 * T[:, 1, 3], "z_cm": 1e2 * T[:, 2, 3],
                 "roll": np.degrees(rpy[:, 0]), "pitch_rad": rpy[:, 1], "yaw": np.degrees(rpy[:, 2])})
    src = tmp_path / "mm_deg.csv"
    with open(src, "w") as fh:
        fh.write("# units: length=mm angle=deg\n")
        pd.DataFrame(cols).to_csv(fh, index=False)
    dst = tmp_path / "si.parquet"
    assert main(["convert", str(src), str(dst)]) == 0
    df = pd.read_parquet(dst)
    for k, j in enumerate(chain.joint_names):
        assert np.abs(df[j].to_numpy() - Q[:, k]).max() < 1e-12
    assert np.abs(df[["x", "y", "z"]].to_numpy() - T[:, :3, 3]).max() < 1e-12
    assert np.abs(df[["roll", "pitch", "yaw"]].to_numpy() - rpy).max() < 1e-12
    a, b = to_arrays(read_table(str(src)), chain, "pose"), to_arrays(read_table(str(dst)), chain, "pose")
    assert np.abs(a.q - b.q).max() < 1e-12 and np.abs(a.y - b.y).max() < 1e-12


def test_convert_refuses_header_units_it_cannot_apply(tmp_path, capsys):
    """A header unit applies to unsuffixed joint columns, which convert cannot tell from other columns (nor revolute
    from prismatic) without a robot: a one-line error naming them, exit 2, nothing written (they were written in
    degrees under a name that reads as radians)."""
    src = tmp_path / "deg.csv"
    src.write_text("# units: angle=deg\nshoulder_pan_joint,x,y,z\n10,0.1,0.2,0.3\n")
    dst = tmp_path / "out.csv"
    assert main(["convert", str(src), str(dst)]) == 2
    err = capsys.readouterr().err
    assert "shoulder_pan_joint" in err and "_deg" in err and err.count("\n") == 1
    assert not dst.exists()


# ---------------------------------------------------------------------------------------------- calibrate options
def _cli_calibrate(tmp_path, name, *extra):
    out = tmp_path / name
    assert main(["calibrate", "--poses", "30", "--holdout", "0", "--seed", "5", "--out", str(out), *extra]) == 0
    return out, json.loads((out / "result.json").read_text())


def _truth(result):
    return np.array([p["truth"] for p in result["parameters"]]), np.array([p["estimate"] for p in result["parameters"]])


def test_export_urdf_backend_and_result_written_last_through_the_cli(tmp_path):
    """`kinecal calibrate --export-urdf F`: pinocchio's FK of F (world link to tool frame) is the simulated truth to
    the calibration's accuracy (0.02 mm noise: well under 0.2 mm; the nominal is millimetres off); `--backend scipy`
    and `--backend gn` land on the same estimate as Ipopt; result.json is the last file written (its mtime)."""
    urdf = tmp_path / "cal.urdf"
    out, r = _cli_calibrate(tmp_path, "ipopt", "--export-urdf", str(urdf))
    truth, est = _truth(r)
    chain = load_robot("ur5")
    model = pin.buildModelFromUrdf(str(urdf))
    data = model.createData()
    fid = model.getFrameId("kinecal_tool")
    assert fid < model.nframes
    Q = simulate.random_configurations(chain, 20, np.random.default_rng(9))
    P = []
    for q in Q:
        v = pin.neutral(model)
        for k, j in enumerate(chain.joint_names):
            v[model.joints[model.getJointId(j)].idx_q] = q[k]
        pin.framesForwardKinematics(model, data, v)
        P.append(data.oMf[fid].translation.copy())
    err = np.abs(np.array(P) - chain.fk_many(Q, truth)[:, :3, 3]).max()
    nominal_err = np.abs(chain.fk_many(Q)[:, :3, 3] - chain.fk_many(Q, truth)[:, :3, 3]).max()
    assert err < 2e-4 < 1e-3 < nominal_err, (err, nominal_err)
    assert np.abs(np.array(P) - chain.fk_many(Q, est)[:, :3, 3]).max() < 1e-9  # the file is the estimate
    # result.json last (atomic renames: each file's mtime is when it was complete)
    times = {f: os.stat(out / f).st_mtime_ns for f in os.listdir(out)}
    assert max(times, key=times.get) == "result.json" and len(times) >= 4, times
    # the other back ends: the same minimum. Compared by what the data determine, the predicted poses: which member
    # of an exactly confounded pair is fixed (wrist_2_joint.z or wrist_3_joint.z) is decided at rounding level by
    # the frames-only fit that each back end also solves
    for backend in ("scipy", "gn"):
        _, rb = _cli_calibrate(tmp_path, backend, "--backend", backend)
        _, eb = _truth(rb)
        assert rb["rank"] == r["rank"]
        assert np.abs(chain.fk_many(Q, eb)[:, :3, 3] - chain.fk_many(Q, est)[:, :3, 3]).max() < 1e-9, backend


def _measured_csv(path, chain, Q, T):
    rpy = Rotation.from_matrix(T[:, :3, :3]).as_euler("xyz")
    cols = {j: Q[:, k] for k, j in enumerate(chain.joint_names)}
    cols.update({"x": T[:, 0, 3], "y": T[:, 1, 3], "z": T[:, 2, 3], "roll": rpy[:, 0], "pitch": rpy[:, 1],
                 "yaw": rpy[:, 2]})
    pd.DataFrame(cols).to_csv(path, index=False)


def test_loss_through_the_cli_down_weights_gross_errors(tmp_path):
    """`kinecal calibrate --data F --loss cauchy` on 40 poses of which two are 5 cm off: the two rows get weights
    near zero, the clean ones near one, and the estimate predicts the true robot far better than `--loss l2`. (The
    noise level is estimated from the frames-only residuals, which hold the 1 mm model errors: 5 cm is tens of
    those sd, not thousands.)"""
    chain = load_robot("ur5")
    rng = np.random.default_rng(21)
    Q = simulate.random_configurations(chain, 40, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, 1e-3, rng)
    rows = simulate.measure(chain, Q, truth, "pose", 5e-5, 5e-5, rng)
    T = np.repeat(np.eye(4)[None], len(Q), axis=0)
    T[:, :3, 3], T[:, :3, :3] = rows.y[:, 0:3], rows.y[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
    bad = [3, 17]
    T[bad, 0, 3] += 0.05
    csv = tmp_path / "meas.csv"
    _measured_csv(csv, chain, Q, T)
    est = {}
    for loss in ("cauchy", "l2"):
        out = tmp_path / loss
        assert main(["calibrate", "--robot", "ur5", "--data", str(csv), "--prior", "none", "--loss", loss,
                     "--no-plausibility", "--out", str(out)]) == 0
        r = json.loads((out / "result.json").read_text())
        est[loss] = np.array([p["estimate"] for p in r["parameters"]])
        if loss == "cauchy":
            w = {d["row"]: d["weight"] for d in r["robust"]["row_weights"]}
            assert all(w[i] < 0.1 for i in bad), w
            assert min(v for i, v in w.items() if i not in bad) > 0.5, w
    Qn = simulate.random_configurations(chain, 30, np.random.default_rng(8))
    ref = chain.fk_many(Qn, truth)[:, :3, 3]
    e = {k: np.abs(chain.fk_many(Qn, x)[:, :3, 3] - ref).max() for k, x in est.items()}
    assert e["cauchy"] < 0.5e-3 and e["cauchy"] < e["l2"] / 5, e


# ---------------------------------------------------------------------------------------------- robust losses
def test_cauchy_with_gross_outliers_does_as_well_as_the_oracle_that_drops_them():
    """README (robustness study): with 10 % gross outliers L2 is ruined and Cauchy stays at the outlier-free error.
    The study compares means over seeds whose spread (about 20 % per seed) is far above 1 %; paired, the claim is
    sharp: on the same rows, Cauchy on all of them against L2 on the clean rows only (the oracle that knows the
    outliers). Measured here: the paired ratio varies by about 2.5 % from seed to seed (Cauchy also down-weights
    clean rows with large noise); each seed within 8 % (3.5 of those), their mean within 3.5 standard errors of 1;
    L2 on all rows is at least 50 times worse."""
    from dataclasses import replace

    from kinecal.models import Chain
    from kinecal.problems import parse_loss
    from kinecal.solvers import check_identifiability, solve
    from kinecal.studies import robustness as rb

    chain = Chain(load_robot("ur5").skeleton, "placement", (1,), None, rb.TOOL_POINT, "ur5")
    ratios = []
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        Q = simulate.random_configurations(chain, 60, rng)
        Qt = simulate.random_configurations(chain, 200, rng)
        truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
        rows = simulate.measure(chain, Q, truth, "position", rb.NOISE_M, 0, rng)
        free_mask, _, _ = check_identifiability(open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=rb.NOISE_M)))
        opts = OpenChainOptions(free=[n for n, f in zip(chain.params.names, free_mask) if f], sigma_pos_m=rb.NOISE_M)
        bad = rng.choice(len(Q), 6, replace=False)
        y = rows.y.copy()
        for i in bad:
            d = rng.normal(size=3)
            y[i] += d / np.linalg.norm(d) * rng.uniform(5e-3, 50e-3)
        dirty = replace(rows, y=y)
        clean = dirty.subset(np.setdiff1d(np.arange(len(Q)), bad))
        P = chain.points_many(Qt, truth)

        def held_out(r, loss):
            x = solve(open_chain_ls(chain, r, opts).with_loss(parse_loss(loss))).x
            return np.sqrt(np.mean(np.sum((chain.points_many(Qt, x) - P) ** 2, axis=-1)))

        oracle, cauchy, l2 = held_out(clean, "l2"), held_out(dirty, "cauchy"), held_out(dirty, "l2")
        ratios.append(cauchy / oracle)
        assert abs(cauchy / oracle - 1) < 0.08, (seed, cauchy, oracle)
        assert l2 > 50 * oracle, (seed, l2, oracle)
    se = np.std(ratios, ddof=1) / np.sqrt(len(ratios))
    assert abs(np.mean(ratios) - 1) < 3.5 * max(se, 0.005), ratios


# ---------------------------------------------------------------------------------------------- closed chains
@pytest.mark.parametrize("enforce", ["lagrange", "eliminate"])
def test_calibrate_mechanism_through_the_cli_recovers_the_truth_from_a_perturbed_file(tmp_path, enforce):
    """`kinecal calibrate --mechanism F --data D`: the five-bar's tips computed by closing its loop at the true
    parameters (no rounding), the mechanism file holding the perturbed start of 002 eq 48-54: the estimates are the
    truth (to the solver's tolerance), whatever the file said."""
    from kinecal.models.closed import Mechanism
    from kinecal.problems.closed_loop import branch_seeds
    from kinecal.studies import five_bar as fb

    mech = fb.five_bar()
    truth = mech.params.nominal
    d = fb.table_data()
    A = branch_seeds(mech, truth, d["q"], d["y"], [0, 1, 2])
    _, meas, _ = mech.functions()
    tips = np.array([np.asarray(meas(a, q, truth)).ravel() for a, q in zip(A, d["q"])])
    rows = tmp_path / "rows.csv"
    pd.DataFrame(np.column_stack([np.degrees(d["q"]), tips]),
                 columns=["q0_deg", "q1_deg", "q5_deg", "P.x", "P.y", "P.z"]).to_csv(rows, index=False)
    free = set(mech.params.match(fb.FREE))
    start = fb.perturbed_start(mech)
    doc = mech.to_dict()
    for p in doc["param"]:
        p["free"] = p["name"] in free
        p["value"] = float(start[mech.params.index(p["name"])])
    path = tmp_path / "perturbed.toml"
    Mechanism.from_dict(doc).to_toml(str(path))
    out = tmp_path / "out"
    assert main(["calibrate", "--mechanism", str(path), "--data", str(rows), "--enforce", enforce,
                 "--out", str(out)]) == 0
    est = pd.read_csv(out / "parameters.csv").set_index("name")["estimate"]
    moved = [n for n in free if abs(start[mech.params.index(n)] - truth[mech.params.index(n)]) > 1e-3]
    assert len(moved) >= 9
    for n in free:
        assert abs(est[n] - truth[mech.params.index(n)]) < 1e-8, (n, est[n])
