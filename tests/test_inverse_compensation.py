"""Joint-level models, inverse compensation, 003's conjoint rotation and the exported compensation maps."""
import numpy as np
import pytest

from kinecal.models import load_robot
from kinecal.models.joint_models import JointModel, amplitude_phase
from kinecal.models.skeleton import ChainError
from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
from kinecal.problems.inverse_compensation import (REACH_TOL, CompensationData, CompensationError,
                                                   CompensationOptions, InverseCompensationProblem,
                                                   inverse_compensation)
from kinecal.solvers import MethodError, solve
from kinecal.solvers.compensation import TargetwiseCompensation


def compensate(chain, data, options=None, **method):
    """The seam: statement, target-wise solve, answer."""
    problem = inverse_compensation(chain, data, options)
    return problem.answer(solve(problem, TargetwiseCompensation(**method)))


def test_joint_models_equal_the_plain_chain_at_the_mapped_joint_values(rng):
    plain = load_robot("ur5")
    chain = plain.with_joint_models({"elbow_joint": ("harmonic", 3.0), "wrist_1_joint": "linear"})
    Q = simulate.random_configurations(chain, 5, rng)
    assert np.abs(chain.fk_many(Q) - plain.fk_many(Q)).max() < 1e-15  # nominal joint models are the identity
    p = chain.params.vector({"elbow_joint.scale": 1.002, "elbow_joint.offset": 1e-3, "elbow_joint.ecc_sin": 2e-4,
                             "elbow_joint.ecc_cos": -1e-4, "wrist_1_joint.offset": -0.01})
    Qd = Q.copy()
    k3, k5 = amplitude_phase(2e-4, -1e-4)  # 003 eq 2 form: k1 q + k2 + k3 sin(k4 q + k5)
    Qd[:, 2] = 1.002 * Q[:, 2] + 1e-3 + k3 * np.sin(3.0 * Q[:, 2] + k5)
    Qd[:, 3] -= 0.01
    assert np.abs(chain.fk_many(Q, p) - plain.fk_many(Qd)).max() < 1e-14
    assert not chain.params["elbow_joint.ecc_freq"].free  # the gear ratio is known: fixed unless freed
    with pytest.raises(ChainError, match="nope"):
        plain.with_joint_models({"nope": "linear"})
    with pytest.raises(ChainError, match="elbow_joint"):
        JointModel("elbow_joint", "cubic")


def test_gear_eccentricity_is_recovered_by_open_chain_ls(rng):
    """003 eq 2 on the elbow of a UR5 (harmonic 3 cycles per rad), with a tool offset: estimated with the rest."""
    chain = load_robot("ur5").with_joint_models({"elbow_joint": ("harmonic", 3.0)})
    truth = chain.params.vector({"elbow_joint.scale": 1.0015, "elbow_joint.ecc_sin": 3e-4,
                                 "elbow_joint.ecc_cos": -2e-4, "tool.z": 0.05, "wrist_2_joint.y": 1e-3})
    Q = simulate.random_configurations(chain, 60, rng)
    rows = simulate.measure(chain, Q, truth, "pose", 0, 0, rng)
    assert "elbow_joint.ecc_freq" not in open_chain_ls(chain, rows).free_names  # fixed by default
    free = "elbow_joint.scale,elbow_joint.offset,elbow_joint.ecc_*,tool.z,wrist_2_joint.y"
    spec = open_chain_ls(chain, rows, OpenChainOptions(free=free, fix="elbow_joint.ecc_freq", sigma_pos_m=1e-4,
                                                       sigma_rot_rad=1e-4))
    res = solve(spec)
    assert res.success
    est = res.estimates
    for name in ("elbow_joint.scale", "elbow_joint.ecc_sin", "elbow_joint.ecc_cos", "elbow_joint.offset", "tool.z"):
        assert abs(est[name] - truth[chain.params.index(name)]) < 1e-10, name
    k3, _ = amplitude_phase(est["elbow_joint.ecc_sin"], est["elbow_joint.ecc_cos"])
    assert abs(k3 - np.hypot(3e-4, 2e-4)) < 1e-10


def _ur5_with_errors(rng):
    chain = load_robot("ur5", model="xdh")
    p_real = simulate.perturbed_parameters(chain, 1e-3, 1e-3, rng, chain.params.match("*.g,*.gamma"))
    return chain, p_real


def _well_conditioned(chain, Q, p, smin=0.05):
    import casadi as ca

    from kinecal.models import transforms as tf

    q = ca.SX.sym("q", chain.n_joints)
    T = chain.symbolic_fk(q, p)
    J = ca.Function("J", [q], [ca.jacobian(ca.vertcat(T[:3, 3], tf.rotation_log(T[:3, :3])), q)])
    return np.array([np.linalg.svd(np.array(J(x)), compute_uv=False)[-1] > smin for x in Q])


def test_compensation_brings_the_real_robot_to_the_nominal_pose(rng):
    chain, p_real = _ur5_with_errors(rng)
    Q = simulate.random_configurations(chain, 40, rng)
    Q = Q[_well_conditioned(chain, Q, p_real)][:12]
    r = compensate(chain, CompensationData(p_real, Q), CompensationOptions())
    assert r.reachable.all()
    # independent check: the real robot at the compensated commands against the nominal one at the commands
    T_nom, T_real = chain.fk_many(Q), chain.fk_many(r.q, p_real)
    assert np.abs(T_real - T_nom).max() < 1e-9
    assert np.abs(chain.fk_many(Q, p_real) - T_nom).max() > 1e-4  # there was something to compensate
    lo, hi = chain.skeleton.limits
    assert np.all(r.q >= lo) and np.all(r.q <= hi)
    # first-order compensation (000 sec. 4) does worse than exact, far better than none
    r1 = compensate(chain, CompensationData(p_real, Q), CompensationOptions(order=1))
    assert r.pos_err_m.max() < r1.pos_err_m.max() < 0.1 * r1.uncompensated_pos_err_m.max()


def test_trajectory_compensation_is_smooth_and_exact(rng):
    chain, p_real = _ur5_with_errors(rng)
    s = np.linspace(0, 1, 15)[:, None]
    Q = np.array([0.3, -1.2, 1.4, -1.0, 1.2, 0.4]) + s * np.array([0.8, 0.3, -0.4, 0.5, 0.3, -0.6])
    problem = inverse_compensation(chain, CompensationData(p_real, Q))
    sol = solve(problem, TargetwiseCompensation(trajectory=True, smooth=1.0))
    r = problem.answer(sol)
    assert r.reachable.all() and r.pos_err_m.max() < 1e-9 and r.rot_err_rad.max() < 1e-9
    dq = r.q - Q  # the corrections vary slowly along a slowly varying path
    assert np.abs(np.diff(dq, axis=0)).max() < 0.2 * np.abs(dq).max()
    # the Solution: the stacked joints by name, per-target facts in extra
    assert sol.success and sol.method == "targetwise-compensation" and sol.x.shape == (Q.size,)
    assert sol.value(f"elbow_joint[{len(Q) - 1}]") == r.q[-1, 2]
    assert sol.extra["reachable"].all() and not sol.extra["fallback"].any()
    assert sol.iterations == sum(sol.extra["iterations"]) == r.iterations.sum()
    assert sol.constraint_violation < 1e-9


def test_unreachable_targets_and_bad_requests_are_reported(rng):
    chain, p_real = _ur5_with_errors(rng)
    Q = np.array([[0.3, -1.2, 1.4, -1.0, 1.2, 0.4]] * 2)
    T = chain.fk_many(Q)
    T[1, :3, 3] += [2.0, 0, 0]  # 2 m out of a 0.85 m reach
    problem = inverse_compensation(chain, CompensationData(p_real, Q, targets=T))
    sol = solve(problem, TargetwiseCompensation())
    r = problem.answer(sol)
    assert r.reachable.tolist() == [True, False]
    assert r.pos_err_m[1] > 1.0 and r.pos_err_m[0] < 1e-9
    assert sol.extra["fallback"].tolist() == [False, True]  # the least-squares form found the closest pose
    # joint limits are respected: with joint 1 frozen in a narrow box the pose cannot be met exactly
    lo, hi = chain.skeleton.limits.copy()
    lo[0], hi[0] = Q[0, 0] - 1e-7, Q[0, 0] + 1e-7
    rl = compensate(chain, CompensationData(p_real, Q[:1]), CompensationOptions(limits=(lo, hi)))
    assert lo[0] <= rl.q[0, 0] <= hi[0] and not rl.reachable[0]
    with pytest.raises(CompensationError, match="joint9"):
        compensate(chain, CompensationData(p_real, Q), CompensationOptions(joints=("joint9",)))
    with pytest.raises(CompensationError, match="order"):
        compensate(chain, CompensationData(p_real, Q), CompensationOptions(order=3))
    # the method fits its problem, the answer its Solution
    with pytest.raises(MethodError, match="open_chain_ls"):
        solve(open_chain_ls(chain, simulate.measure(chain, Q, p_real, "pose")), TargetwiseCompensation())
    two = inverse_compensation(chain, CompensationData(p_real, Q))
    with pytest.raises(CompensationError, match="TargetwiseCompensation"):
        two.answer(solve(two))  # a plain NLP solve states the first target only


def test_problem_is_an_immutable_statement_with_value_keyed_functions(rng):
    chain, p_real = _ur5_with_errors(rng)
    Q = np.array([[0.3, -1.2, 1.4, -1.0, 1.2, 0.4], [0.5, -1.0, 1.2, -1.1, 1.3, 0.2]])
    problem = inverse_compensation(chain, CompensationData(p_real, Q), CompensationOptions(joints="elbow_joint"))
    assert isinstance(problem, InverseCompensationProblem) and problem.n_rows == 2
    for a in (problem.targets, problem.q_cmd, problem.p_real, problem.p_nominal, problem.x0, problem.p):
        assert not a.flags.writeable
    with pytest.raises(ValueError):
        problem.q_cmd[0, 0] = 1.0
    q_before, p_before = problem.q_cmd.copy(), problem.p_real.copy()
    Q[0, 0] += 1.0  # the caller's arrays are copied: changing them does not change the statement
    p_real[0] += 1.0
    assert np.array_equal(problem.q_cmd, q_before) and np.array_equal(problem.p_real, p_before)
    assert problem.free.tolist() == [n == "elbow_joint" for n in chain.joint_names]
    assert problem.residual_names == ("x", "y", "z", "rx", "ry", "rz")
    assert problem.g_names == tuple(f"target[{c}]" for c in problem.residual_names)
    # target i: its p and start, the fixed joints at their command
    row = problem.for_target(1, x0=Q[1] + 0.1)
    assert np.array_equal(row.p, problem.target_parameters(1))
    assert np.array_equal(row.x0[~row.free], q_before[1][~row.free])
    ls = problem.least_squares_form()
    assert ls.g is None and ls.options.formulation == "least_squares" and ls.fingerprint != problem.fingerprint
    # functions built from a chain are shared by value (its structure), not by the chain object
    twin = load_robot("ur5", model="xdh")
    other = inverse_compensation(twin, CompensationData(p_before, q_before), CompensationOptions(joints="elbow_joint"))
    assert twin is not chain and other.fingerprint == problem.fingerprint and other.f is problem.f
    from kinecal.problems import inverse_compensation as module
    from kinecal.models.common import BoundedCache

    assert isinstance(module._FUNCTION_CACHE, BoundedCache) and isinstance(module._SERIES_CACHE, BoundedCache)


def test_registered_example_solves_and_answers():
    from kinecal.problems.registry import example
    from kinecal.solvers.compensation import compensate as shorthand

    ex = example("inverse_compensation")
    for method in (None, TargetwiseCompensation()):  # one target: the plain NLP solve answers too
        r = ex.answer(solve(ex, method))
        assert r.reachable.all() and r.pos_err_m.max() < REACH_TOL and r.rot_err_rad.max() < REACH_TOL
        assert r.uncompensated_pos_err_m.min() > 1e-4
    data = CompensationData(ex.p_real, ex.q_cmd, p_nominal=ex.p_nominal)
    r2 = shorthand(ex.chain, data)  # the shorthand is the same seam
    assert np.array_equal(r2.q, r.q) and r2.status == r.status


def test_conjoint_rotation_56_eq7_and_the_wrist_model_decide_the_sign():
    from kinecal.studies.conjoint_rotation import eq7_residual, part56

    s, rows = part56(quick=True)
    assert s["eq7_residual_max_m"] < 1e-12  # the adopted equation holds at the returned roots
    assert s["nlp_plane_residual_max_m"] < 1e-9
    # kinecal's xdh wrist agrees with eq 7 as printed (to its O(gamma^2) approximation), not with eq 8
    assert s["adopted_equation"] == "eq7"
    assert s["nlp_vs_eq7_max_deg"] < 0.01 < 0.1 < s["nlp_vs_eq8_max_deg"]
    assert s["eq7_residual_at_eq8_roots_max_m"] > 1e-6  # eq 8's roots do not solve eq 7: the sign slip
    # eq 16 is the fit of the eq 8 branch (within 0.02 deg), not of eq 7's
    assert s["eq16_max_deviation_from_eq8_deg"] < 0.02 < s["eq16_max_deviation_deg"]
    # the order-5 fit leaves the TCP on the plane to a fraction of a micrometre
    assert s["tcp_off_plane_max_um"]["poly5"] < 1.0 < s["tcp_off_plane_max_um"]["uncompensated"]
    assert abs(eq7_residual(0.0, 0.0)) == 0.0


def test_conjoint_rotation_46_no_solution_region_and_coaxiality():
    from kinecal.studies.conjoint_rotation import DELTA, part46

    s, rows = part46(quick=True)
    # the NLP's frontier is the domain of eq 11's arccos
    assert abs(s["no_solution_limit_deg"] - s["closed_form_limit_deg"]) < 0.05
    assert not rows["reachable"][np.abs(rows["theta6_deg"]) > s["closed_form_limit_deg"] + 0.1].any()
    assert abs(s["coaxiality_before_mm"] - DELTA * 1e3) < 1e-6 and s["coaxiality_after_mm"] < 1e-6
    assert s["tcp_inplane_deviation_max_mm"]["exact"] < 1e-6
    # eq 11 measures theta6 from BL (parallel to AC), we from BC: a constant angle BCA between them
    assert abs(s["eq11_constant_offset_deg"] - s["angle_BCA_deg"]) < 1e-4


def test_exported_evaluator_equals_kinecal_maps_and_maps_beat_nominal(tmp_path):
    import importlib.util
    import json

    from kinecal.studies.compensation_maps import main

    s = main(str(tmp_path), quick=True)
    assert s["pos_max_mm"]["exact"] < 1e-6 < s["pos_max_mm"]["map3"] < s["pos_max_mm"]["map1"] < s["pos_max_mm"]["nominal"]
    spec = importlib.util.spec_from_file_location("maps_eval", tmp_path / "compensation_maps_evaluator.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # pure Python: imports json only
    from kinecal.studies.compensation_maps import CompensationMaps

    data = json.loads((tmp_path / "compensation_maps.json").read_text())
    maps = CompensationMaps(data["joints"], data["inputs"], data["outputs"], data["degree"], data["centre"],
                            data["scale"], data["coefficients"])
    Q = np.random.default_rng(3).uniform(-1.5, 1.5, (6, 6))
    ours = maps.corrections(Q)
    theirs = np.array([mod.corrections(list(q)) for q in Q])
    assert np.abs(ours).max() > 1e-5 and np.abs(ours - theirs).max() < 1e-12


def test_compensate_command_on_a_calibration_result(tmp_path, rng):
    import argparse
    import json

    import pandas as pd

    from kinecal.studies.compensation_maps import add_arguments, run

    chain, p_real = _ur5_with_errors(rng)
    res = {"robot": "ur5", "model": "xdh", "base_frame": "universe", "tool_frame": "tool0",
           "parameters": [{"name": n, "estimate": float(v)} for n, v in zip(chain.params.names, p_real)]}
    (tmp_path / "result.json").write_text(json.dumps(res))
    Q = np.array([[0.3, -1.2, 1.4, -1.0, 1.2, 0.4], [0.5, -1.0, 1.2, -1.1, 1.3, 0.2]])
    pd.DataFrame(Q, columns=chain.joint_names).to_csv(tmp_path / "targets.csv", index=False)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--model", str(tmp_path), "--targets", str(tmp_path / "targets.csv")])
    assert run(args) == 0
    out = pd.read_csv(tmp_path / "targets_compensated.csv")
    Qc = out[chain.joint_names].to_numpy()
    assert np.abs(chain.fk_many(Qc, p_real) - chain.fk_many(Q)).max() < 1e-9
    assert (out["pos_uncompensated_mm"] > 1e-2).all() and (out["pos_residual_mm"] < 1e-6).all()
