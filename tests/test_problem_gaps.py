"""Gaps in problems/ (and the rest of solvers/) found by the sampled mutation run (issue 24, tests/MUTANTS.md):
each test fails on a mutant that survived, or on one whose line no test executed, against an independent reference
(the documented mask of a partial measurement, the exact error text naming the column, joint or parameter)."""
import re

import numpy as np
import pytest

from kinecal.problems import DataError
from kinecal.problems import measurements as ms


# ------------------------------------------------------------------------------------------------ measurements
@pytest.mark.parametrize("measure, markers, mask", [
    # the mask is the measured components of one row's residual: pose rows x y z rx ry rz, position 3 a marker
    ("x,y,z,ry", (1,), [1, 1, 1, 0, 1, 0]),
    ("rx", (1,), [0, 0, 0, 1, 0, 0]),
    ("rz, x", (1,), [1, 0, 0, 0, 0, 1]),
    ("x,z", (1, 2), [1, 0, 1, 1, 0, 1]),
    ("z", (1,), [0, 0, 1]),
])
def test_partial_measurements_give_the_documented_mask(measure, markers, mask):
    kind, m = ms.parse_measure(measure, markers)
    assert kind == ("pose" if any(c.strip().startswith("r") for c in measure.split(",")) else "position")
    assert m.dtype == bool and m.tolist() == [bool(v) for v in mask]


def test_unknown_measured_components_are_named_in_full():
    msg = "unknown measured component(s) {}: use pose, position or a list of x, y, z, rx, ry, rz"
    with pytest.raises(DataError, match="^" + re.escape(msg.format("rq, w")) + "$"):
        ms.parse_measure("x,rq,w")
    with pytest.raises(DataError, match="^" + re.escape(msg.format("(none)")) + "$"):
        ms.parse_measure(" , ")


def test_an_unreadable_parquet_file_is_named(tmp_path, monkeypatch):
    """pyarrow's own errors that are not ValueError/OSError (e.g. ArrowNotImplementedError for a codec it lacks)."""
    import pandas as pd
    import pyarrow

    path = str(tmp_path / "d.parquet")
    open(path, "wb").write(b"PAR1")

    def refuse(*a, **k):
        raise pyarrow.lib.ArrowNotImplementedError("codec")

    monkeypatch.setattr(pd, "read_parquet", refuse)
    with pytest.raises(DataError, match="^" + re.escape(f"{path}: not a readable Parquet file "
                                                        "(ArrowNotImplementedError)") + "$"):
        ms.read_table(path)


# ----------------------------------------------------------------------------------------------------- problem
def _quadratic_problem(prior_sd):
    import casadi as ca

    from kinecal.problems import LeastSquaresProblem

    n = len(prior_sd)
    x, q, y, w = (ca.SX.sym(s, k) for s, k in (("x", n), ("q", 1), ("y", 1), ("w", 1)))
    r = ca.Function("r", [x, q, y, w], [w * (ca.sum1(x) * q - y)])
    return LeastSquaresProblem(name="gap", x_names=tuple(f"p{i}" for i in range(n)), units=("m",) * n,
                               x0=np.zeros(n), free=np.ones(n, bool), residual=r, q=np.ones((3, 1)),
                               y=np.ones((3, 1)), w=np.ones((3, 1)), prior_sd=np.asarray(prior_sd, float))


def test_a_prior_sd_that_is_not_positive_names_the_first_five():
    from kinecal.problems.problem import ProblemError

    p = _quadratic_problem([0.0, -1.0, np.nan, 1.0, 0.0, 0.0, 0.0, np.inf])
    with pytest.raises(ProblemError, match="^" + re.escape("prior sd must be positive (inf for no prior): "
                                                           "p0, p1, p2, p4, p5") + "$"):
        p.prior_precision()
    prec, mean = _quadratic_problem([2.0, np.inf]).prior_precision()
    assert prec.tolist() == [0.25, 0.0] and mean.tolist() == [0.0, 0.0]


# ------------------------------------------------------------------------------------------------ single point
def test_touch_poses_of_the_wrong_shape_are_refused_with_the_shape():
    from kinecal.problems import single_point as sp

    S = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0.0]])
    with pytest.raises(sp.FixtureError, match="^" + re.escape("wT_s must be an N x 4 x 4 array of sensor poses, "
                                                              "got shape (4, 3, 4)") + "$"):
        sp.validate_touches(np.zeros((4, 3, 4)), np.arange(4), S)


@pytest.fixture(scope="module")
def combined_case():
    from kinecal.studies import single_point as study

    return study.simulate_combined(seed=0, n_rows=10, touches_per_point=1)


def test_combined_problem_refuses_touch_joints_and_a_non_rigid_start_by_name(combined_case):
    from dataclasses import replace

    from kinecal.problems import single_point as sp

    chain, data = combined_case["chain"], combined_case["data"]
    wide = replace(data, touch_q=np.hstack([data.touch_q, np.zeros((len(data.touch_q), 1))]))
    with pytest.raises(sp.FixtureError, match="^" + re.escape(f"touch_q has {chain.n_joints + 1} columns; the chain "
                                                              f"has {chain.n_joints} joints") + "$"):
        sp.combined_fixture(chain, wide)
    sT = np.array(combined_case["sT_o"], float)
    sT[:3, :3] *= 1.01
    with pytest.raises(sp.FixtureError, match=r"^initial guess sT_o0 is not a rigid transform: \|R'R - I\| = "):
        sp.combined_fixture(chain, data, sp.CombinedOptions(X0=tuple(combined_case["X"]), sT_o0=sT))


URDF_2R = """<?xml version="1.0"?>
<robot name="two_r">
  <link name="base_link"/><link name="l1"/><link name="l2"/>
  <joint name="j1" type="continuous"><parent link="base_link"/><child link="l1"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.4 0 0"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
</robot>
"""


def _two_r(tmp_path, seed=None, n=0):
    """The 2R arm of URDF_2R (base_link -> l2) and, with a seed, n random configurations of it."""
    from kinecal.models import load_robot

    path = tmp_path / "two_r.urdf"
    path.write_text(URDF_2R)
    chain = load_robot(str(path), "base_link", "l2")
    if seed is None:
        return chain
    rng = np.random.default_rng(seed)
    return chain, np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-1.5, 1.5, n)])



def test_a_joint_past_the_default_range_is_named_with_its_rows_and_excess(tmp_path):
    """j1 is continuous (no limits known: +-2 pi is its range), j2 limited to [-1, 2.5] here. Six of 13 rows of j1
    past 2 pi (fewer than half: not a unit, a value past its range), the worst by 1.5 rad: the message names the
    column, the range, the excess and the first five 1-based rows; j2 past its upper limit by 0.9 in rows 1, 5 (an
    asymmetric range: the excess is v - upper, not v + lower)."""
    from kinecal.models import load_robot

    path = tmp_path / "two_r.urdf"
    path.write_text(URDF_2R.replace('lower="-2" upper="2"', 'lower="-1" upper="2.5"'))
    chain = load_robot(str(path), "base_link", "l2")
    assert [j.limited for j in chain.skeleton.joints] == [False, True]
    rng = np.random.default_rng(0)
    Q = np.column_stack([rng.uniform(-3, 3, 13), rng.uniform(-0.9, 2.4, 13)])
    past = [1, 2, 5, 7, 8, 11]
    Q[past, 0] = 2 * np.pi + np.array([1.0, 0.9, 1.5, 1.2, 0.8, 1.1])
    Q[[0, 4], 1] = 2.5 + np.array([0.7, 0.9])
    T = chain.fk_many(Q, chain.params.nominal)
    rows = ms.rows_from_arrays(Q, T, "pose")
    tp = 2 * np.pi
    msg1 = (f"joint 'j1' is past its limits [{-tp:.4g}, {tp:.4g}] rad (no limits known) by 1.5 (more than 5% of its "
            f"range) in row(s) 2, 3, 6, 8, 9 ...")
    msg2 = "joint 'j2' is past its limits [-1, 2.5] rad by 0.9 (more than 5% of its range) in row(s) 1, 5"
    with pytest.raises(DataError) as e:
        ms.check_plausibility(chain, rows)
    assert msg1 in str(e.value) and msg2 in str(e.value)


def test_a_prismatic_joint_in_mm_names_the_length_header():
    """The header-line hint for a prismatic joint in millimetres is `length=mm` (an angle's is `angle=deg`)."""
    import pandas as pd

    from conftest import REAL
    from kinecal.models import load_robot

    tiago = load_robot(f"{REAL}/tiago/tiago_48_schunk.urdf", "universe", "wrist_ft_tool_link")
    t = ms.read_table(f"{REAL}/tiago/tiago_qualisys_34.csv")
    t["torso_lift_joint"] = t["torso_lift_joint"] * 1e3
    rows = ms.to_arrays(pd.DataFrame(t), tiago, "position", warn=lambda *a: None)
    with pytest.raises(DataError) as e:
        ms.check_plausibility(tiago, rows)
    assert ("name them torso_lift_joint_mm or add the header line `# units: length=mm` (it applies to every length "
            "column without a suffix)") in str(e.value)


def test_every_marker_of_position_rows_from_arrays_is_checked(tmp_path):
    """Rows from arrays (no table: generic names x1..z3) of three markers; only the third in millimetres."""
    chain, Q = _two_r(tmp_path, seed=1, n=20)
    p = chain.fk_many(Q, chain.params.nominal)[:, :3, 3]
    P = np.stack([p, p + [0.0, 0.05, 0.0], (p + [0.05, 0.0, 0.0]) * 1e3], axis=1)
    rows = ms.rows_from_arrays(Q, P, "position")
    with pytest.raises(DataError) as e:
        ms.check_plausibility(chain, rows)
    msg = str(e.value)
    assert "columns x3, y3, z3 look like millimetres" in msg and "x1" not in msg and "x2" not in msg
    assert ms.check_plausibility(chain, ms.rows_from_arrays(Q, P[:, :2], "position")) == []


def test_a_still_robot_measured_in_cm_is_named_from_half_its_reach(tmp_path):
    """All rows at one configuration: the tool does not move, so the reference spread is half the chain's reach
    (0.4 m here: the constant transforms from the first joint on). Points spread by half the reach in centimetres
    are named centimetres (inches would be nearest to a reference of 0.55 m); no prismatic joint: no hint for one."""
    from kinecal.problems.measurements import NO_PLAUSIBILITY

    chain = _two_r(tmp_path)
    reach = ms.chain_reach(chain)
    assert reach == pytest.approx(0.4, abs=1e-12)
    s = 100 * reach / 2  # [cm]
    P = np.vstack([np.eye(3), -np.eye(3)]) * s + [3.0, 4.0, 5.0]  # median (3, 4, 5), every point s from it
    rows = ms.rows_from_arrays(np.tile([0.3, 0.2], (6, 1)), P[:, None, :], "position")
    with pytest.raises(DataError) as e:
        ms.check_plausibility(chain, rows)
    assert str(e.value) == (
        f"implausible measurement data: columns x1, y1, z1 look like centimetres: the measured points spread "
        f"{s:.4g} m around their median, more than 10x the reach of the chain (0.4 m + 0.5 m for the tool); name "
        f"them x1_cm, y1_cm, z1_cm or add the header line `# units: length=cm`; "
        f"if the values are right, run with {NO_PLAUSIBILITY}")


# ------------------------------------------------------------------------------------- sensor check, constraints
def test_sensor_check_refusals_in_full():
    from kinecal.models import load_robot
    from kinecal.problems.sensor_check import SensorCheckOptions, check_chain, sensor_check

    with pytest.raises(DataError, match="^" + re.escape("frames: 'tracker' is not one of refit, reference") + "$"):
        sensor_check(None, None, SensorCheckOptions(frames="tracker"))
    chain = load_robot("ur5", model="dh").with_joint_models({"elbow_joint": "linear"})
    with pytest.raises(DataError, match="^" + re.escape("the reference chain already has joint models; the check "
                                                        "adds its own on every joint") + "$"):
        check_chain(chain)


def test_collision_check_refuses_a_negative_clearance_in_mm():
    pytest.importorskip("coal")
    from kinecal.models import load_robot
    from kinecal.problems.pose_constraints import CollisionCheck, PoseConstraintError

    chain = load_robot("ur5")
    assert chain.pin_model is not None
    for c, text in ((-0.002, "-2.0"), (float("nan"), "nan")):
        with pytest.raises(PoseConstraintError, match="^" + re.escape(f"clearance {text} mm: must be a non-negative "
                                                                      "finite number") + "$"):
            CollisionCheck(chain, None, clearance_m=c)


def test_a_point_beyond_any_reach_of_the_others_is_a_warning(tmp_path):
    """Two reaches (+ the tool margin) from the median point: no point of one arm can be that far from the others.
    Reach 0.4 m here: 1.8 m. A point 2.0 m out is warned of by its row; 1.5 m out is not."""
    chain, Q = _two_r(tmp_path, seed=2, n=21)
    P = chain.fk_many(Q, chain.params.nominal)[:, :3, 3]
    for out, warned in ((2.0, True), (1.5, False)):
        Pk = P.copy()
        M = np.median(np.delete(P, 6, axis=0), axis=0)
        Pk[6] = M + [out, 0.0, 0.0]
        d = np.linalg.norm(Pk[6] - np.median(Pk, axis=0))
        assert abs(d - out) < 0.1  # the outlier barely moves the coordinate-wise median
        w = ms.check_plausibility(chain, ms.rows_from_arrays(Q, Pk[:, None, :], "position"))
        if warned:
            assert w == [f"row(s) 7: measured point (x1, y1, z1) up to {d:.4g} m from the others, beyond the reach of "
                         f"the chain (0.4 m): a data error?"]
        else:
            assert w == []


# ------------------------------------------------------------------------------------------------- closed loop
def test_penalty_without_a_weight_is_the_same_default_in_the_api_and_the_cli():
    from kinecal.problems.closed_loop import Penalty, parse_enforce

    assert parse_enforce("penalty") == Penalty() and Penalty().label == parse_enforce("penalty").label
    assert parse_enforce("Penalty:1e2") == Penalty(100.0)


def test_the_closure_reduction_warning_points_at_the_caller():
    """stacklevel: the warning names the line that called closed_loop (here), not closed_loop's own module."""
    import warnings

    from kinecal.problems.closed_loop import ClosedLoopOptions, ClosureReductionWarning, Lagrange, closed_loop
    from kinecal.studies import five_bar as fb

    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        problem = closed_loop(fb.five_bar(planar=False), fb.table_data(), ClosedLoopOptions(enforce=Lagrange()))
    w = [r for r in rec if issubclass(r.category, ClosureReductionWarning)]
    assert len(w) == 1 and w[0].filename == __file__ and str(w[0].message) == problem.reduction


def test_branch_seeds_measured_follows_the_table_and_continuation_leaves_it():
    """The five-bar table (002, rounded to 1e-3): closed at the reading's parameters, the default strategy
    ('measured') puts every row's predicted tip on the table's; continuation from the previous row ('previous')
    jumps to the other assembly branch on rows 11, 14, 15 (tips metres away), as the study reports."""
    from kinecal.problems.closed_loop import branch_seeds
    from kinecal.studies import five_bar as fb

    mech, d = fb.five_bar(), fb.table_data()
    truth = mech.params.nominal
    _, meas, _ = mech.functions()

    def tip_error(A):
        return np.array([np.abs(np.asarray(meas(a, q, truth)).ravel() - y).max() for a, q, y in zip(A, d["q"], d["y"])])

    assert tip_error(branch_seeds(mech, truth, d["q"], d["y"], [0, 1, 2])).max() < 2e-3
    e = tip_error(branch_seeds(mech, truth, d["q"], d["y"], [0, 1, 2], strategy="previous"))
    assert [int(k) + 1 for k in np.flatnonzero(e > 1.0)] == [11, 14, 15] and np.delete(e, [10, 13, 14]).max() < 2e-3


# -------------------------------------------------------------------------------------- inverse compensation
def test_compensating_joints_as_text_and_all_of_them_named():
    """The joints as a comma list (the CLI's form) are the same mask as the tuple; naming every joint is the default
    for the square series inversion (eq 4.9: dq = -dp for joint offset errors, to second order)."""
    from kinecal.models import load_robot
    from kinecal.problems.inverse_compensation import (CompensationData, CompensationError, CompensationOptions,
                                                        compensating_mask, series_correction)
    from kinecal.studies.perturbation_orders import good_configurations

    chain = load_robot("ur5", model="dh")
    names = chain.joint_names
    assert compensating_mask(chain, " elbow_joint, wrist_1_joint,").tolist() == [n in ("elbow_joint", "wrist_1_joint")
                                                                               for n in names]
    rng = np.random.default_rng(4)
    p = chain.params.nominal.copy()
    dp = rng.normal(size=6) * 1e-4
    for k, j in enumerate(names):
        p[chain.params.index(f"{j}.theta")] += dp[k]
    data = CompensationData(p, good_configurations(chain, 3, rng))
    dq = series_correction(chain, data, CompensationOptions(order="series2"))
    assert np.abs(dq + dp).max() < 1e-9  # O(dp^3)
    every = series_correction(chain, data, CompensationOptions(order="series2", joints=",".join(names)))
    assert np.array_equal(every, dq)
    with pytest.raises(CompensationError, match="^" + re.escape("series_correction: every joint must compensate")):
        series_correction(chain, data, CompensationOptions(order="series2", joints=names[:-1]))


def test_a_fixture_problem_started_from_a_given_guess_says_so():
    """info['initial_guess'] records where the start came from (the module docstring): 'given' after
    with_initial_guess, whose x0 is (X, t, 0) in the chart re-centred on the guess's rotation."""
    from kinecal.problems import single_point as sp
    from kinecal.studies import single_point as study

    p = sp.single_point_fixture(None, sp.FixtureData(study.report_touches(10.0), np.arange(4),
                                                     study.fixture_points(10.0)))
    assert p.info["initial_guess"] != "given"
    assert p.units == (p.info["length_unit"],) * 6 + ("rad",) * 3  # X and sT_o's translation; its rotation vector
    X, sT = np.array([1.0, 2.0, 3.0]), sp.homogeneous(sp.exp_so3([0.1, 0.2, 0.3]), [4.0, 5.0, 6.0])
    g = p.with_initial_guess(X, sT)
    assert g.info["initial_guess"] == "given"
    assert g.x0.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.0, 0.0, 0.0]


def test_combined_problem_refuses_other_data_and_names_by_name(combined_case):
    from dataclasses import replace

    from kinecal.problems import single_point as sp

    chain, data = combined_case["chain"], combined_case["data"]
    r = data.rows
    two = ms.Rows(r.q, np.hstack([r.y, r.y]), "position", np.hstack([r.mask, r.mask]), r.index)
    for rows in (two, ms.Rows(r.q, np.zeros((len(r.q), 12)), "pose", np.ones((len(r.q), 6)), r.index)):
        with pytest.raises(sp.FixtureError, match="^" + re.escape("the combined problem takes position data of one "
                                                                  "sensor point (Rows of kind 'position', one "
                                                                  "marker)") + "$"):
            sp.combined_fixture(chain, replace(data, rows=rows))
    k = np.asarray(data.point_index)
    on_a_line = replace(data, point_index=np.where(k % 2 == 0, 0, 1))  # only S0 and S1: two points, no plane
    with pytest.raises(sp.FixtureError, match="^" + re.escape("the touched fixture points S0, S1 are collinear")):
        sp.combined_fixture(chain, on_a_line)
    with pytest.raises(sp.FixtureError, match="^" + re.escape("unknown chain parameter(s) nope, tool.q") + "$"):
        sp.combined_fixture(chain, data, sp.CombinedOptions(free=("tool.x", "nope", "tool.q")))


def test_an_environment_file_in_mm_and_degrees_is_read_in_metres(tmp_path):
    from kinecal.problems.pose_constraints import PoseConstraintError, read_environment

    path = tmp_path / "cell.toml"
    path.write_text('clearance_mm = 10\n[table]\nheight_mm = -2\n[[boxes]]\ncenter_mm = [600, 0, 150]\n'
                    'size_mm = [200, 300, 300]\nrpy_deg = [0, 0, 90]\n[[spheres]]\ncenter_mm = [0, -600, 400]\n'
                    'radius_mm = 100\n')
    env = read_environment(str(path))
    table, box, sphere = env.obstacles
    assert env.clearance_m == pytest.approx(0.01, rel=1e-15)
    assert (table.kind, table.center) == ("table", (0.0, 0.0, -0.002))
    assert np.array_equal(np.array(table.rotation), np.eye(3))  # a half-space: world axes
    assert box.center == pytest.approx((0.6, 0.0, 0.15), rel=1e-15) and box.size == pytest.approx((0.2, 0.3, 0.3))
    assert np.allclose(np.array(box.rotation), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)  # Rz(90 deg)
    assert (sphere.name, sphere.radius) == ("sphere0", pytest.approx(0.1, rel=1e-15))
    assert sphere.center == pytest.approx((0.0, -0.6, 0.4), rel=1e-15)
    missing = str(tmp_path / "none.toml")
    with pytest.raises(PoseConstraintError, match="^" + re.escape(f"environment file not found: {missing}") + "$"):
        read_environment(missing)
    with pytest.raises(PoseConstraintError, match="^" + re.escape(f"environment file {tmp_path} is a folder; give "
                                                                  "the TOML file") + "$"):
        read_environment(str(tmp_path))


def test_missing_meshes_that_are_plain_files_get_no_package_hint(tmp_path):
    from kinecal.models import load_robot
    from kinecal.problems.pose_constraints import PoseConstraintError, robot_collision_model

    urdf = URDF_2R.replace('<link name="l1"/>', '<link name="l1"><collision><geometry><mesh filename="meshes/l1.stl"/>'
                                                '</geometry></collision></link>')
    path = tmp_path / "two_r.urdf"
    path.write_text(urdf)
    chain = load_robot(str(path), "base_link", "l2")
    with pytest.raises(PoseConstraintError) as e:
        robot_collision_model(str(path), chain.pin_model)
    msg = str(e.value)
    assert msg.startswith(f"{path}: 1 collision mesh(es) cannot be found: ") and msg.endswith("l1.stl")


# ------------------------------------------------------------------------------------------------- pose design
def test_parameters_asked_for_that_no_pose_identifies_are_named_in_full():
    """base.* and the first joint's offset of a UR5 measured in position: the base rotation about z and the offset
    are one direction (the refusal names the parameters it cannot identify, and how it knows)."""
    from kinecal.problems.pose_design import PoseDesign, PoseDesignOptions, RankDeficientDesignError
    from kinecal.studies import pose_design as study

    chain = study.chain_for("ur5", "dh")
    with pytest.raises(RankDeficientDesignError) as e:
        PoseDesign(chain, PoseDesignOptions(free=("base.*", "shoulder_pan_joint.theta"), n_reference=50))
    u = list(e.value.unidentifiable)
    assert u and set(u) <= {"base.rz", "shoulder_pan_joint.theta"}
    assert str(e.value) == (f"{chain.name}: {len(u)} of the parameters asked for cannot be identified from position "
                            f"measurements at any of 50 random poses: {', '.join(u)}")


# ---------------------------------------------------------------------------------------------------- hand-eye
def test_a_motion_of_robust_weight_zero_is_the_problem_without_it():
    """motion_covariance's row_weights (a robust fit's omega, applied as sqrt(omega)): weight 0 on motion 5 gives the
    covariance and noise levels of the problem formed without that motion (another formulation: fewer pairs)."""
    from kinecal.problems.hand_eye import _example_setup, hand_eye_motion, motion_covariance
    from kinecal.solvers import solve

    _, _, F, C, _ = _example_setup("eye_in_hand", n=20, seed=4)
    full = hand_eye_motion(F, C)
    x = np.asarray(solve(full).x, float)
    keep = [(i, i + 1) for i in range(len(F) - 1) if i != 5]
    sub = hand_eye_motion(F, C, pairs=keep)
    omega = np.ones(len(F) - 1)
    omega[5] = 0.0
    cov_w, lev_w = motion_covariance(full, x, row_weights=omega)
    cov_s, lev_s = motion_covariance(sub, x)
    assert np.allclose(lev_w, lev_s, rtol=1e-9, atol=0)
    assert np.allclose(cov_w, cov_s, rtol=1e-8, atol=1e-12 * np.abs(cov_s).max())
    cov_1, _ = motion_covariance(full, x, row_weights=np.ones(len(F) - 1))
    assert np.allclose(cov_1, motion_covariance(full, x)[0], rtol=1e-12, atol=0)


def test_the_motion_form_weights_are_one_over_the_sds():
    """w = 1/sd per residual component (problem.py's statement), the rotation sd per axis as given."""
    from kinecal.problems.hand_eye import HandEyeOptions, _example_setup, hand_eye_motion

    _, _, F, C, _ = _example_setup("eye_in_hand", n=8, seed=1)
    p = hand_eye_motion(F, C, HandEyeOptions(setup="eye_in_hand", sigma_pos_m=(1e-3, 2e-3, 4e-3),
                                             sigma_rot_rad=(0.5, 0.25, 0.125)))
    assert p.w.shape == (7, 6) and np.array_equal(p.w, np.tile([1e3, 500.0, 250.0, 2.0, 4.0, 8.0], (7, 1)))


# ---------------------------------------------------------------------------------------------------- cell NLP
def test_the_enclosing_capsule_holds_every_point():
    """The docstring's promise, point-to-segment distances computed here: every point within r of a-b, for 2000
    random clouds of 3 to 8 points (anisotropic; a few of them reach the branch where the points fit in one sphere
    about a point of the axis)."""
    from kinecal.problems.cell_nlp import enclosing_capsule

    rng = np.random.default_rng(0)
    for _ in range(2000):
        V = rng.normal(size=(rng.integers(3, 9), 3)) * rng.uniform(0.1, 1, 3)
        a, b, r = enclosing_capsule(V)
        ab = b - a
        s = np.clip((V - a) @ ab / max(ab @ ab, 1e-300), 0.0, 1.0)
        dist = np.linalg.norm(V - (a + s[:, None] * ab), axis=1)
        assert np.isfinite(r) and dist.max() <= r


def test_a_rod_is_covered_by_small_spheres_along_its_length():
    """A 1 m rod of 1 cm square section along a tilted axis: slabs of <= 5 cm across its length (its first principal
    axis) give 20 spheres of a few cm (the half-diagonal of a 5 x 1 x 1 cm slab is 2.6 cm; each sphere is centred on
    its slab's world bounding box, a little off the slab's centre), not one of half a metre; each point is in one."""
    from kinecal.problems.cell_nlp import sphere_cover

    rng = np.random.default_rng(3)
    d = np.array([1.0, 2.0, 2.0]) / 3.0
    e1 = np.cross(d, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    s = rng.uniform(0, 1, 4000)
    P = s[:, None] * d + rng.uniform(-5e-3, 5e-3, (4000, 2)) @ np.vstack([e1, e2]) + [0.1, -0.2, 0.3]
    centres, radii = sphere_cover(P, 2e-3)
    assert len(centres) == 20
    assert radii.max() < 0.035
    inside = np.linalg.norm(P[:, None, :] - centres[None], axis=2) <= radii[None] - 2e-3 + 1e-12
    assert inside.any(axis=1).all()


def test_surface_points_of_a_triangle_far_from_the_origin():
    """A 9.9 cm triangle 1 m from the origin at 5 mm spacing: m = 20 steps an edge, (m+1)(m+2)/2 grid points plus
    the three vertices, and every point of the triangle within spacing / sqrt(3) of one (random points checked)."""
    from kinecal.problems.cell_nlp import surface_points

    V = np.array([[1.0, 0.0, 0.0], [1.099, 0.0, 0.0], [1.0495, 0.0857, 0.0]])  # edges 9.9, 9.9, 9.9 cm
    P = surface_points(V, np.array([[0, 1, 2]]), 0.005)
    assert len(P) == 3 + 21 * 22 // 2
    rng = np.random.default_rng(0)
    u = rng.dirichlet(np.ones(3), 2000) @ V
    assert np.linalg.norm(u[:, None] - P[None], axis=2).min(axis=1).max() <= 0.005 / np.sqrt(3)


def test_the_box_row_is_a_lower_bound_of_the_distance():
    """The module docstring: g = |s(u)| - sqrt(3) eps / 2 - R - c >= 0 implies the sphere is c away from the box, i.e.
    the row's distance never exceeds the exact distance from the sphere to a box (a closed form here)."""
    import casadi as ca

    from kinecal.problems.cell_nlp import _obstacle_row
    from kinecal.problems.pose_constraints import Obstacle, _rotation

    R = _rotation(np.radians([10.0, -20.0, 30.0]))
    box = Obstacle("b", "box", (0.3, -0.1, 0.2), tuple(map(tuple, R)), size=(0.2, 0.1, 0.4))
    rng = np.random.default_rng(1)
    half = np.array(box.size) / 2
    for _ in range(300):
        local = rng.uniform(-0.4, 0.4, 3)
        x = R @ local + box.center
        exact = np.linalg.norm(np.maximum(np.abs(local) - half, 0.0)) - 0.01  # a sphere of radius 1 cm
        g, d = (float(v) for v in _obstacle_row(box, ca.DM(x), 0.01, 0.002))
        assert d <= exact + 1e-12 and g == pytest.approx(d - 0.002, abs=1e-15)
        if exact > 0:
            assert d >= exact - 4e-3  # a smoothing of 1 mm: at most a few mm below


# ------------------------------------------------------------------------------------------ solvers/evaluator.py
@pytest.fixture(scope="module")
def chunked():
    """An evaluator of 300 UR5 pose rows in chunks of 64 (not compiled)."""
    from kinecal.models import load_robot
    from kinecal.solvers.evaluator import LeastSquaresEvaluator
    from kinecal.studies.bench_open_chain import _problem

    problem, _, _ = _problem(load_robot("ur5", model="placement"), 300, seed=2)
    ev = LeastSquaresEvaluator(problem.residual, chunk=64, compile=False)
    ev.set_data(problem.q, problem.y, problem.w)
    return problem, ev


def test_rows_per_chunk_follow_the_documented_rule(chunked):
    """All rows up to `chunk`, else ceil(N / chunk) chunks sharing N evenly, rounded up to a multiple of 8."""
    _, ev = chunked
    assert [ev.chunk_rows(n) for n in (1, 10, 64, 65, 129, 300)] == [8, 16, 64, 40, 48, 64]
    assert len(ev._chunks) == 5  # 300 rows: 5 chunks of 64 (60 each, padded)


def test_f_at_the_last_evaluated_point_comes_from_the_cache_and_priming_counts_one_pass(chunked):
    problem, ev = chunked
    x = np.asarray(problem.x0, float)
    f = ev.evaluate(x)[0]
    n, nf = ev.n_evals, ev.n_f_evals
    assert ev.evaluate_f(x) == f and (ev.n_evals, ev.n_f_evals) == (n, nf)  # the same bits, no pass
    x2 = x + 1e-6
    ev.jacobian_r(x2, prime=True)  # one pass: R and the primed (f, J'r, J'J) of x2
    assert ev.n_evals == n + 1
    assert ev.evaluate(x2)[0] == ev.evaluate_f(x2) and ev.n_evals == n + 1


def test_choosing_one_pose_is_allowed_and_none_is_not():
    from kinecal.problems.pose_design import PoseDesign, PoseDesignError, PoseDesignOptions
    from kinecal.studies import pose_design as study

    d = PoseDesign(study.chain_for("ur5", "dh"), PoseDesignOptions(n_reference=50))
    C = d.random(4, np.random.default_rng(0))
    J = d.candidate_jacobians(C, 1)
    assert J.shape[0] == 4 and np.array_equal(J, d.candidate_jacobians(C, 4))
    for N in (0, 5):
        with pytest.raises(PoseDesignError, match="^" + re.escape(f"cannot choose {N} poses from 4 candidates") + "$"):
            d.candidate_jacobians(C, N)


def test_sensor_check_levels_must_lie_strictly_between_0_and_1():
    from kinecal.problems.sensor_check import SensorCheckOptions, sensor_check

    for alpha, level in ((1.0, 0.95), (1.5, 0.95), (0.0, 0.95), (0.01, 1.0)):
        with pytest.raises(DataError, match="^" + re.escape(f"alpha ({alpha}) and level ({level}) must lie strictly "
                                                            "between 0 and 1") + "$"):
            sensor_check(None, None, SensorCheckOptions(alpha=alpha, level=level))


def test_pose_constraints_key_by_content_and_reasons_in_words():
    """The key (the design context's cache key, in repr) comes from the content, so equal constraints share it; the
    reasons name each cause with its count, most frequent first (the visibility test replaced by a stub: only its
    answers are read)."""
    from types import SimpleNamespace

    from kinecal.problems.pose_constraints import PoseConstraints

    a, b = PoseConstraints(), PoseConstraints()
    assert len(a.key) == 16 and a.key == b.key and repr(a) == f"PoseConstraints({a.key})"
    vis = SimpleNamespace(visible=lambda Q: np.array([False, True, False]), sensor=("cone", 30.0))
    v = PoseConstraints(visibility=vis)
    assert len(v.key) == 16 and v.key != a.key
    assert v.reasons(np.zeros((3, 6))) == "not visible (2 of 3)"
    col = SimpleNamespace(pairs=(("a", "b"),), clearance_m=0.0, tool_radius_m=0.01, tool_length_m=0.1,
                          environment=None, colliding=lambda q: [("a", "b")] if q[0] > 0 else [])
    Q = np.zeros((3, 6))
    Q[2, 0] = 1.0
    assert PoseConstraints(collision=col, visibility=vis).reasons(Q) == "not visible (2 of 3), a / b (1 of 3)"


# ----------------------------------------------------------------------------------- studies/calibration.py
def test_joint_noise_by_name_is_parsed_and_checked_when_kept_as_text():
    from kinecal.studies.calibration import OptionError, _joint_noise, parse_joint_noise

    assert parse_joint_noise(" elbow_joint=0.02, wrist_1_joint = 0.5 ") == {"elbow_joint": 0.02,
                                                                              "wrist_1_joint": 0.5}
    assert parse_joint_noise("0.1") == 0.1
    msg = "--joint-noise: '{}' is not NAME=DEG (or give one value for every joint)"
    for bad in ("=0.1", " =0.1", "elbow_joint"):
        with pytest.raises(OptionError, match="^" + re.escape(msg.format(bad.strip())) + "$"):
            parse_joint_noise(f"a=1,{bad}")
    assert _joint_noise({"a": 0.5, "b": 1}) == "a=0.5,b=1"
    with pytest.raises(OptionError, match="^" + re.escape("--joint-noise: the sd of b must be >= 0 and finite, "
                                                          "got -1") + "$"):
        _joint_noise("a=0.5, b=-1")


@pytest.mark.parametrize("rotation_noise", ["single", "per-axis"])
def test_rotation_noise_level_from_pose_residuals_leaves_out_the_joint_share(rotation_noise):
    """The pose twin of test_errors_in_variables' position test: sensor 0.02 mm and 1e-4 rad, joints 0.003 deg (a
    rotation share of about 1e-4 rad a component), 400 rows: with --joint-noise the rotation level is the sensor's
    within 20 % (the estimate's sd is about 6 %), without it above by the share (1.24e-4 here)."""
    from dataclasses import replace

    from kinecal.models import load_robot
    from kinecal.problems import simulate
    from kinecal.solvers import GaussNewton, solve
    from kinecal.studies.calibration import CalibrateOptions, Calibrator

    ur5 = load_robot("ur5", model="placement")
    rng = np.random.default_rng(12)
    Q = simulate.random_configurations(ur5, 400, rng)
    truth = simulate.perturbed_parameters(ur5, 1e-3, np.radians(0.1), rng)
    rows = simulate.measure(ur5, Q, truth, "pose", 2e-5, 1e-4, rng)
    rows = replace(rows, q=rows.q + rng.normal(size=rows.q.shape) * np.radians(0.003))
    est = {}
    for jn in (None, "0.003"):
        cal = Calibrator(ur5, "pose", CalibrateOptions(measure="pose", joint_noise=jn, loss="l2",
                                                       rotation_noise=rotation_noise), log=None)
        res = solve(cal.spec(rows, sigma_pos_m=2e-5, sigma_rot_rad=1e-4), GaussNewton(compile=False))
        est[jn] = np.atleast_1d(cal.noise_levels(res, rows)[1])
    assert np.all(np.abs(est["0.003"] - 1e-4) < 0.2 * 1e-4) and np.all(est[None] > 1.12e-4)


def test_an_option_of_the_wrong_type_is_named_as_on_the_command_line():
    from kinecal.studies.calibration import CalibrateOptions, OptionError

    with pytest.raises(OptionError, match="^" + re.escape("--noise-mm: expected float, got 'much'") + "$"):
        CalibrateOptions(noise_mm="much")
    with pytest.raises(OptionError, match="^" + re.escape("--poses: expected int, got 2.5") + "$"):
        CalibrateOptions(poses=2.5)


def test_the_record_without_cv_and_with_a_given_joint_noise():
    """The record (result.json): metrics.cv is null (JSON) without --cv, joint_noise.mode says how the level was set
    (given, auto) with the degrees per joint."""
    from kinecal.studies.calibration import calibrate

    cal = calibrate(measure="position", poses=30, holdout=0, noise_mm=0.01, joint_noise="0.01", backend="gn")
    assert cal.result["metrics"]["cv"] is None
    jn = cal.result["joint_noise"]
    assert jn["mode"] == "given" and jn["deg"] == {j: 0.01 for j in cal.chain.joint_names}
    # no cv, no held-out rows: repr reports the training fit's accuracy
    assert cal.metrics["holdout"] is None
    assert repr(cal).endswith(f"{len(cal.train)} rows, rank {cal.result['rank']}, pos "
                              f"{cal.metrics['train']['pos_rms_mm']:.4g} mm)")


def test_prior_text_in_mm_and_mrad():
    from kinecal.studies.calibration import FRAMES_ONLY, prior_text

    assert prior_text((0.002, 0.0035)) == "2 mm, 3.5 mrad" and prior_text(0.5) == "0.5 mm, 0.5 mrad"
    assert prior_text(None) == "none" and prior_text(FRAMES_ONLY) == FRAMES_ONLY


def test_the_residual_table_of_a_pose_calibration_against_the_fk():
    """residuals_table: dx, dy, dz [mm] are the calibrated position errors (their norm the pos_mm column), and
    rot_deg_frames_only the angle between the measured rotation and the frames-only fit's FK, computed here."""
    from kinecal.models import transforms as tf
    from kinecal.studies.calibration import calibrate

    cal = calibrate(measure="pose", poses=30, holdout=0, backend="gn")
    t = cal.residuals_table()
    d = t[["dx_mm", "dy_mm", "dz_mm"]].to_numpy()
    assert np.allclose(np.linalg.norm(d, axis=1), t["pos_mm_calibrated"], rtol=1e-9, atol=1e-12)
    rows = cal.train
    Rm = rows.y[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
    R0 = cal.chain.fk_many(rows.q, cal.frames_solution.x)[:, :3, :3]
    ang = np.degrees(np.linalg.norm(tf.rotation_logs(np.matmul(Rm.transpose(0, 2, 1), R0)), axis=1))
    assert np.allclose(t["rot_deg_frames_only"], ang, rtol=1e-7, atol=1e-12)


# ------------------------------------------------------ measurements: survivors of the second sample (seed 1)
def _ur5_pose_table(n=6):
    from kinecal.models import load_robot
    from kinecal.problems import simulate

    chain = load_robot("ur5", model="dh")
    rng = np.random.default_rng(5)
    rows = simulate.measure(chain, simulate.random_configurations(chain, n, rng), chain.params.nominal, "pose")
    return chain, ms.frame_from_rows(rows, chain.joint_names)


def test_to_arrays_refusals_and_ignored_columns_in_full(tmp_path):
    chain, df = _ur5_pose_table()
    with pytest.raises(DataError, match="^measurements must be a pandas DataFrame, got list$"):
        ms.to_arrays([1, 2], chain, "pose")
    q = df.drop(columns=["roll", "pitch", "yaw"]).assign(qw=1.0, qx=0.0, qy=0.0, qz=0.0)
    q.loc[2, "qw"] = 2.0
    with pytest.raises(DataError, match="^" + re.escape("row 3: quaternion (qw, qx, qy, qz) has norm 2, not a rotation "
                                                        "(norm 1)") + "$"):
        ms.to_arrays(q, chain, "pose")
    extra = df.assign(gripper_joint=0.0, x2=0.1, y2=0.2, z2=0.3, temperature=20.0)
    notes = []
    ms.to_arrays(extra, chain, "pose", warn=notes.append)
    assert notes == ["ignored columns (joints off the path, other markers): gripper_joint, x2, y2, z2",
                     "warning: unrecognised column(s) ignored: temperature"]
    one = tmp_path / "one.csv"
    one.write_text("x\n1\n2\n")
    assert list(ms.read_table(str(one)).columns) == ["x"]  # one column is a table (to_arrays says what it lacks)


def test_a_joint_declared_in_degrees_but_still_past_its_limits_says_declared(tmp_path):
    """A unit suffix is a declaration: values still past the limits once converted are not guessed to be another
    unit; the message names the column as written and its declared unit."""
    chain, df = _ur5_pose_table(8)
    df = df.assign(elbow_joint=np.degrees(df["elbow_joint"]) * 10 + 400)
    df = df.rename(columns={"elbow_joint": "elbow_joint_deg"})
    path = tmp_path / "d.csv"
    df.to_csv(path, index=False)
    rows = ms.to_arrays(ms.read_table(str(path)), chain, "pose", warn=lambda *a: None)
    with pytest.raises(DataError) as e:
        ms.check_plausibility(chain, rows)
    assert "joint 'elbow_joint_deg' (declared deg) is past its limits [-3.142, 3.142] rad by " in str(e.value)
    assert "look like" not in str(e.value)


def test_closed_loop_data_and_enforce_errors_in_full():
    from kinecal.problems.closed_loop import data_arrays, parse_enforce
    from kinecal.studies import five_bar as fb

    with pytest.raises(DataError, match="^" + re.escape("--enforce 'penalty:heavy': the penalty weight 'heavy' is not "
                                                        "a number") + "$"):
        parse_enforce("penalty:heavy")
    mech, d = fb.five_bar(), fb.table_data()
    q = np.array(d["q"], float)
    q[3, 1] = np.nan
    with pytest.raises(DataError, match="^" + re.escape("data 'q': non-finite value at row 3, column 1") + "$"):
        data_arrays(mech, {"q": q, "y": d["y"]})
    y = np.array(d["y"], float)
    y[0, 2] = np.inf
    with pytest.raises(DataError, match="^" + re.escape("data 'y': non-finite value at row 0, column 2") + "$"):
        data_arrays(mech, {"q": d["q"], "y": y})


def test_exp_so3_of_an_mx_symbol_is_the_numeric_rotation():
    """The MX form (the combined problem builds its chart with MX) against the numeric Rodrigues formula, large and
    tiny angles (the series branch)."""
    import casadi as ca

    from kinecal.problems import single_point as sp

    w = ca.MX.sym("w", 3)
    f = ca.Function("e", [w], [sp.exp_so3(w)])
    for v in ([0.3, -0.4, 1.0], [1e-7, 2e-7, -1e-7], [2.0, 0.5, -1.5]):
        assert np.allclose(np.asarray(f(v)), sp.exp_so3(np.array(v)), rtol=0, atol=1e-13)
