"""The drift model (models.drift, --drift): parameters as polynomials of a per-row covariate."""
import json
import re
import numpy as np
import pandas as pd
import pinocchio as pin
import pytest

from kinecal.models import load_pinocchio_model, load_robot, pinocchio_configuration
from kinecal.models import transforms as tf
from kinecal.models.drift import DriftChain, DriftError, DriftTerm, parse_drift
from kinecal.problems import DataError, OpenChainOptions, open_chain_ls, simulate, to_arrays
from kinecal.problems.measurements import frame_from_rows, rows_from_arrays
from kinecal.solvers import IpoptGaussNewton, solve

IPOPT = IpoptGaussNewton(compile=False)  # tens of rows: interpreted evaluation, no compiler run per structure

NOISE_M, NOISE_RAD = 2e-5, np.radians(0.002)


@pytest.fixture(scope="module")
def ur5():
    return load_robot("ur5", model="placement")


def _table(chain, n, rng, slopes, column="temperature_C", values=None, ref=20.0):
    """Measured poses of the constant chain at p0 + sum_k slope_k (c - ref) per row (row by row, no drift model),
    normal noise; returns (table, p0)."""
    Q = simulate.random_configurations(chain, n, rng)
    c = np.linspace(20.0, 35.0, n) if values is None else values
    p0 = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    T = []
    for q, ci in zip(Q, c):
        p = p0.copy()
        for name, s in slopes.items():
            p[chain.params.index(name)] += s * (ci - ref)
        Ti = chain.fk(q, p)
        Ti[:3, 3] += rng.normal(size=3) * NOISE_M
        v = rng.normal(size=3) * NOISE_RAD
        Ti[:3, :3] = Ti[:3, :3] @ tf.axis_angle(v / np.linalg.norm(v), np.linalg.norm(v))[:3, :3]
        T.append(Ti)
    df = frame_from_rows(rows_from_arrays(Q, np.array(T), "pose"), chain.joint_names)
    df[column] = c
    return df, p0


def test_fk_with_drift_matches_pinocchio_at_each_rows_parameters(ur5, rng):
    """DriftChain.fk_many against pinocchio's FK with the placement errors p(c) = p0 + a1 (c - ref) + a2 (c - ref)^2
    evaluated here for each row and written into the model's joint placements."""
    terms = ["temperature_C:*.z", "shoulder_lift_joint:elbow_joint.r?:2"]
    n = 6
    Q = rng.uniform(-3, 3, (n, 6))
    temp = rng.uniform(15, 40, n)
    ch = DriftChain(ur5, terms, np.column_stack([Q, temp]))
    ref_t, ref_q = temp.mean(), Q[:, 1].mean()
    x = ch.params.nominal + np.r_[rng.normal(size=len(ur5.params)) * 0.01, np.zeros(len(ch.params) - 48)]
    coef = {}
    for nm in ch.params.names[48:]:
        coef[nm] = rng.normal() * (1e-4 if "temperature" in nm else 1e-2)
        x[ch.params.index(nm)] = coef[nm]
    T = ch.fk_many(np.column_stack([Q, temp]), x)
    pm = load_pinocchio_model("ur5")
    for r in range(n):
        p = x[:48].copy()
        for nm, a in coef.items():
            par, rest = nm.split("@")
            col, d = rest.split("^")
            dc = temp[r] - ref_t if col == "temperature_C" else Q[r, 1] - ref_q
            p[ur5.params.index(par)] += a * dc ** int(d)
        pm2 = pin.Model(pm)
        for j in ur5.skeleton.joints:
            k = [ur5.params.index(f"{j.name}.{c}") for c in ("x", "y", "z", "rx", "ry", "rz")]
            pm2.jointPlacements[j.pin_index] = pm2.jointPlacements[j.pin_index] * pin.SE3(
                tf.mul(tf.trans(*p[k[:3]]), tf.rpy(*p[k[3:]])))
        d = pm2.createData()
        pin.framesForwardKinematics(pm2, d, pinocchio_configuration(pm2, ur5, Q[r]))
        F = np.linalg.inv(d.oMf[pm2.getFrameId(ur5.skeleton.base_frame)].homogeneous) @ \
            d.oMf[pm2.getFrameId(ur5.skeleton.tool_frame)].homogeneous
        B = tf.mul(tf.trans(*p[0:3]), tf.rpy(*p[3:6]))
        Tt = tf.mul(tf.trans(*p[42:45]), tf.rpy(*p[45:48]))
        assert np.abs(T[r] - B @ F @ Tt).max() < 1e-12
    # names and units of the coefficients
    assert "elbow_joint.z@temperature_C^1" in ch.params
    assert ch.params["elbow_joint.z@temperature_C^1"].unit == "m/K"
    assert ch.params["elbow_joint.rx@shoulder_lift_joint^2"].unit == "rad/rad^2"


def test_slope_recovered_within_its_standard_error(ur5):
    """A 60-row session warming 15 K with elbow_joint.z growing 5 um/K: over 30 seeds the estimates' z-scores
    (estimate - truth) / reported SE have mean ~ 0 and sd ~ 1 (30 draws: sd within 0.7-1.35, mean within 0.6)."""
    true = 5e-6
    z = []
    for seed in range(30):
        rng = np.random.default_rng(seed)
        df, p0 = _table(ur5, 60, rng, {"elbow_joint.z": true})
        rows = to_arrays(df, ur5, covariates=("temperature_C",), warn=lambda *a: None)
        ch = DriftChain(ur5, ["temperature_C:elbow_joint.z"], rows.q)
        x0 = dict(zip(ur5.params.names, p0))  # start at the truth's constants: the test is of the SE, not the start
        sol = solve(open_chain_ls(ch, rows, OpenChainOptions(sigma_pos_m=NOISE_M, sigma_rot_rad=NOISE_RAD, x0=x0)),
                    IPOPT)
        assert sol.success
        name = "elbow_joint.z@temperature_C^1"
        z.append((sol.value(name) - true) / sol.std(name))
    z = np.array(z)
    assert abs(z.mean()) < 0.6 and 0.7 < z.std(ddof=1) < 1.35, z


def test_drift_with_its_coefficients_fixed_is_todays_fit(ur5, rng):
    """Coefficients fixed at zero (--fix '*@*'): the same estimates as the constant chain, to rounding."""
    df, p0 = _table(ur5, 40, rng, {"elbow_joint.z": 5e-6})
    rows0 = to_arrays(df, ur5, warn=lambda *a: None)
    rows = to_arrays(df, ur5, covariates=("temperature_C",), warn=lambda *a: None)
    ch = DriftChain(ur5, ["temperature_C:*.[xyz]"], rows.q)
    opts = OpenChainOptions(sigma_pos_m=NOISE_M, sigma_rot_rad=NOISE_RAD)
    s0 = solve(open_chain_ls(ur5, rows0, opts), IPOPT)
    s1 = solve(open_chain_ls(ch, rows, OpenChainOptions(sigma_pos_m=NOISE_M, sigma_rot_rad=NOISE_RAD, fix="*@*")),
               IPOPT)
    assert np.allclose(s1.x[:48], s0.x, rtol=0, atol=1e-10)
    assert np.all(s1.x[48:] == 0)
    assert np.allclose(s1.std_errors[:48][s0.free], s0.std_errors[s0.free], rtol=1e-7)
    # without --drift the covariate column stays an unrecognised column, warned and ignored as before
    said = []
    to_arrays(df, ur5, warn=said.append)
    assert any("temperature_C" in s and "ignored" in s for s in said)


def test_parse_and_errors(ur5):
    assert parse_drift("temperature_C:*.z") == DriftTerm("temperature_C", "*.z", 1, None)
    assert parse_drift("shoulder_lift_joint:elbow_joint.*:2:0") == DriftTerm("shoulder_lift_joint",
                                                                             "elbow_joint.*", 2, 0.0)
    for bad, msg in (("temperature_C", "COLUMN:GLOB"), ("temperature_C:*.z:0", "degree"),
                     ("temperature_C:*.z:two", "degree"), ("a:b:1:x", "reference")):
        with pytest.raises(DriftError, match=msg):
            parse_drift(bad)
    with pytest.raises(DriftError, match=r"'\*\.nope' matches no parameter.*elbow_joint|shoulder"):
        DriftChain(ur5, ["temperature_C:*.nope:1:20"])
    df = pd.DataFrame({j: [0.1, 0.2] for j in ur5.joint_names} | {"x": [0.1, 0.1], "y": [0.2, 0.2], "z": [0.3, 0.3],
                                                                  "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
                                                                  "temperature_C": [20.0, np.nan]})
    with pytest.raises(DataError, match=r"'temperature_C'.*row\(s\) 2"):
        to_arrays(df, ur5, covariates=("temperature_C",), warn=lambda *a: None)
    with pytest.raises(DataError, match="no column 'temp_C'"):
        to_arrays(df, ur5, covariates=("temp_C",), warn=lambda *a: None)


def test_cli_drift_and_its_errors(ur5, tmp_path, capsys):
    """kinecal calibrate --drift on a warming table: the slope of a growing link estimated and reported with its
    unit and the reference temperature; bad terms are one-line errors, exit status 2."""
    from kinecal.studies.cli import main

    rng = np.random.default_rng(3)
    df, _ = _table(ur5, 60, rng, {"elbow_joint.z": 5e-6})
    data = tmp_path / "warm.csv"
    df.to_csv(data, index=False)
    base = ["calibrate", "--data", str(data), "--prior", "none", "--loss", "l2"]
    assert main(base + ["--drift", "temperature_C:elbow_joint.z", "--drift", "shoulder_lift_joint:wrist_1_joint.ry",
                        "--out", str(tmp_path / "o")]) == 0
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    assert res["drift"][0]["ref"] == pytest.approx(27.5) and res["drift"][0]["covariate_unit"] == "K"
    assert res["drift"][1]["ref"] == pytest.approx(df["shoulder_lift_joint"].mean())
    assert res["drift"][1]["covariate_unit"] == "rad"
    p = {q["name"]: q for q in res["parameters"]}["elbow_joint.z@temperature_C^1"]
    assert p["unit"] == "m/K" and abs(p["estimate"] - 5e-6) < 4 * p["std"] and p["std"] < 1e-6
    # kinecal check reads a drift reference with its c_ref: the same table shows nothing moved (exit 0)
    assert main(["check", "--reference", str(tmp_path / "o"), "--data", str(data), "--out", str(tmp_path / "c")]) == 0
    capsys.readouterr()
    # compensate needs constants: a one-line error, not "unknown parameter ...@..."
    df[ur5.joint_names].head(3).to_csv(tmp_path / "targets.csv", index=False)
    assert main(["compensate", "--model", str(tmp_path / "o"), "--targets", str(tmp_path / "targets.csv")]) == 2
    err = capsys.readouterr().err
    assert "a drift result (--drift temperature_C:elbow_joint.z" in err and len(err.strip().splitlines()) == 1, err
    # the report shows each term with its reference value
    assert main(["report", str(tmp_path / "o")]) == 0
    html = (tmp_path / "o" / "report.html").read_text()
    table = html[html.index('id="drift-table"'):]
    table = table[:table.index("</table>")]
    assert "elbow_joint.z" in table and "27.5" in table and "shoulder_lift_joint" in table
    capsys.readouterr()
    for args, msg in ((["--drift", "temp_C:*.z"], "no column 'temp_C'"),
                      (["--drift", "temperature_C:*.nope"], "matches no parameter"),
                      (["--drift", "z:*.z"], "'z' is a measured column (pose of marker"),
                      (["--drift", f"{df.columns[-2]}:*.z"], f"'{df.columns[-2]}' is a measured column"),
                      (["--drift", "temperature_C:*.z:0"], "degree must be a whole number >= 1"),
                      (["--drift", "temperature_C:*.z", "--export-urdf", str(tmp_path / "c.urdf")], "exports hold")):
        assert main(base + args + ["--out", str(tmp_path / "e")]) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1, err
    assert main(["calibrate", "--drift", "temperature_C:*.z", "--out", str(tmp_path / "s")]) == 2
    assert "simulated data have joint columns only" in capsys.readouterr().err


def test_study_quick(tmp_path):
    from kinecal.studies.thermal_drift import main

    s = main(str(tmp_path), quick=True)
    h = s["holdout"]
    # the temperature model beats the constant one where the slopes are interpolated
    assert h["interleaved"]["temperature"]["pos_rms_mm"] < h["interleaved"]["constant"]["pos_rms_mm"]
    assert 0 < s["rank"]["slopes_identifiable"] < s["separability"]["n_slopes"]
    bend = {b["model"]: b for b in s["bend"]["holdout"]}
    assert bend["series q_lift^2"]["pos_rms_mm"] < 0.5 * bend["constant"]["pos_rms_mm"]
    assert (tmp_path / "thermal_drift.png").exists()


def _warmup_csv(ur5, tmp_path, n, seed=1):
    from kinecal.studies.thermal_drift import warmup_table

    df, p0, s = warmup_table(ur5, n, np.random.default_rng(seed))
    path = tmp_path / f"warm{n}.csv"
    df.drop(columns=["time_s"]).to_csv(path, index=False)
    return path, df, s


def test_cli_slopes_of_a_glob_follow_their_parameters(ur5, tmp_path, capsys):
    """--drift 'temperature_C:*.z' on a warming UR5 (every link 11.5e-6 /K): shoulder_pan_joint.z and wrist_2_joint.z
    are confounded (with base.z, wrist_3_joint.z), so their slopes are fixed with them, not left to cancel each other
    (+-8e-5 m/K with sd 1.4e-4 m/K before, or no convergence); every free slope has the sd of the others and the
    elbow's slope (its own truth, alone along its z) is recovered within 4 sd."""
    from kinecal.studies.cli import main

    path, _, s = _warmup_csv(ur5, tmp_path, 240)
    assert main(["calibrate", "--data", str(path), "--drift", "temperature_C:*.z", "--loss", "l2", "--prior", "none",
                 "--out", str(tmp_path / "o")]) == 0
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    unid = {u["name"]: u for u in res["identifiability"]["unidentifiable"]}
    slopes = {p["name"]: p for p in res["parameters"] if "@" in p["name"]}
    followed = [n for n in slopes if n.split("@")[0] in unid]
    assert "shoulder_pan_joint.z@temperature_C^1" in followed and len(followed) == 2, followed
    for n in followed:
        assert unid[n]["reason"] == "its_parameter" and unid[n]["handled"] == "fixed" and slopes[n]["std"] is None
    free = [p for n, p in slopes.items() if n not in followed]
    assert len(free) == 6 and max(p["std"] for p in free) < 1e-6, free
    e = slopes["elbow_joint.z@temperature_C^1"]
    assert abs(e["estimate"] - s[ur5.params.index("elbow_joint.z")]) < 4 * e["std"]
    assert res["rank"] == 36 and res["n_params_free"] == 36
    # a joint as the covariate: the same rule (the review saw Error_In_Step_Computation)
    assert main(["calibrate", "--data", str(path), "--drift", "elbow_joint:*.z", "--loss", "l2", "--prior", "none",
                 "--out", str(tmp_path / "j")]) == 0
    assert json.loads((tmp_path / "j" / "result.json").read_text())["rank"] == 36


def test_cross_validation_references_from_training_rows_only(ur5, tmp_path):
    """Fold 1's temperatures corrupted (+10 K): each fold's c_ref is the mean of its training rows, so the
    parameters that predict fold 1 do not change at all (before, c_ref was the mean over all rows and moved p0, the
    value at c_ref); the other folds trained on the corrupted rows, so theirs change."""
    from kinecal.studies import calibrate
    from kinecal.studies.calibration import fold_of_rows

    df, _ = _table(ur5, 45, np.random.default_rng(5), {"elbow_joint.z": 5e-6})
    df.to_csv(tmp_path / "clean.csv", index=False)
    bad = df.copy()
    hit = np.flatnonzero(fold_of_rows(len(df), 3) == 1)
    bad.loc[hit, "temperature_C"] += 10.0
    bad.to_csv(tmp_path / "bad.csv", index=False)
    kw = dict(drift=["temperature_C:elbow_joint.z"], cv=3, prior="none", loss="l2", no_plausibility=True)
    clean, dirty = calibrate(data=str(tmp_path / "clean.csv"), **kw), calibrate(data=str(tmp_path / "bad.csv"), **kw)
    np.testing.assert_array_equal(clean.cv_parameters.loc[1].to_numpy(), dirty.cv_parameters.loc[1].to_numpy())
    for f in (0, 2):
        assert np.max(np.abs(clean.cv_parameters.loc[f] - dirty.cv_parameters.loc[f])) > 1e-6
    folds = clean.result["cv_folds"]
    assert folds[1]["drift"][0]["ref"] == pytest.approx(np.delete(df["temperature_C"].to_numpy(), hit).mean())


def test_coefficient_units_are_a_unit_per_the_covariates():
    """params accepts a drift coefficient's unit only as a base unit per the covariate's unit to the name's degree
    (the plugin unit check stays strict elsewhere); every unit covariate_unit gives is one of them."""
    from kinecal.models.drift import _UNIT_SUFFIX
    from kinecal.models.params import COVARIATE_UNITS, Param, ParameterError, ParamVector

    assert set(_UNIT_SUFFIX.values()) <= set(COVARIATE_UNITS)
    for name, unit in (("a.z@temperature_C^1", "m/K"), ("a.ry@lift^2", "rad/rad^2"), ("a.k@t_s^1", "rad/(N m)/s"),
                       ("a.z@load^1", "m/(load)"), ("a.z@load x^3", "1/(load x)^3"),
                       ("a.z@load(kg)^1", "m/(load(kg))")):
        ParamVector([Param(name, 0.0, unit)])
    for name, unit in (("a.z@temperature_C^1", "m/furlong"), ("a.z@temperature_C^1", "m/K^2"),
                       ("a.z@temperature_C^2", "m/K"), ("a.z@temperature_C^1", "kg/K"), ("a.z", "m/K"),
                       ("a.z@load^1", "m/(other)"), ("a.z@temperature_C^1", "m/K/")):
        with pytest.raises(ParameterError, match=f"'{re.escape(unit)}'"):
            ParamVector([Param(name, 0.0, unit)])


def test_rank_test_leaves_out_a_coefficient_that_stands_in_for_an_absorbers(rng):
    """Columns built to the confounding of the CLI case: J_p = J_a + 0.01 J_b exactly (p unidentifiable, absorbed by
    a and a little b), slopes' columns J_k c. With a's slope present, p's slope is a's slope plus 0.01 of a slope of b
    that was not asked for: left out, its reason 'its_parameter'. Without a's slope, p's slope is a new direction
    (0.01 J_b c + J_a c) and stays; a model without drift names gives the plain base set."""
    from kinecal.problems.identifiability import identifiability

    n = 200
    a, b, c = rng.normal(size=n), rng.normal(size=n), rng.uniform(-5, 5, n)
    p = a + 0.01 * b
    with_a = identifiability(np.column_stack([a, b, p, a * c, p * c]),
                            ["base.z", "base.y", "p.z", "base.z@T^1", "p.z@T^1"])
    assert with_a.unidentifiable == ("p.z", "p.z@T^1") and with_a.follow_parameter == ("p.z@T^1",)
    assert with_a.rank == 3
    alone = identifiability(np.column_stack([a, b, p, p * c]), ["base.z", "base.y", "p.z", "p.z@T^1"])
    assert alone.unidentifiable == ("p.z",) and alone.follow_parameter == () and alone.rank == 3
    plain = identifiability(np.column_stack([a, b, p, a * c, p * c]), ["base.z", "base.y", "p.z", "base.k", "p.k"])
    assert plain.rank == 4 and plain.follow_parameter == ()
