"""Pose-set design: observability criteria, Cramer-Rao predictions, NLP and discrete designs, rank checks, studies."""
import argparse
import json
import os

import numpy as np
import pytest

from kinecal.problems import NlpProblem
from kinecal.problems.pose_design import (PoseDesign, PoseDesignError, PoseDesignOptions, PoseDesignProblem,
                                          RankDeficientDesignError, design_context, pose_design)
from kinecal.solvers import MethodError, solve
from kinecal.solvers.observability import (ObservabilityError, criteria, design_criteria, design_predicted_rms,
                                           parameter_covariance, position_crb, predicted_rms)
from kinecal.solvers.pose_search import ExchangeSelection, GreedySelection, MultiStart
from kinecal.studies import pose_design as study


@pytest.fixture(scope="module")
def ur5():
    return PoseDesign(study.chain_for("ur5", "dh"), PoseDesignOptions(n_reference=200))


# -- criteria: invariances and independent twins -------------------------------------------------------------------
def _J(rng, poses=15, m=8):
    return rng.normal(size=(poses, 3, m)) * rng.uniform(0.1, 10, size=m)  # columns of different scales


def test_criteria_match_independent_matrix_formulas(rng):
    J = _J(rng)
    c = np.sqrt(np.mean(J.reshape(-1, J.shape[2]) ** 2, axis=0))
    M = (J.reshape(-1, J.shape[2]) / c).T @ (J.reshape(-1, J.shape[2]) / c)
    cr = criteria(J)
    lam = np.linalg.eigvalsh(M)  # eigenvalues of M = squared singular values
    assert cr.log_det == pytest.approx(np.linalg.slogdet(M)[1], rel=1e-10)
    assert cr.trace_inverse == pytest.approx(np.trace(np.linalg.inv(M)), rel=1e-9)
    assert cr.min_singular == pytest.approx(np.sqrt(lam[0]), rel=1e-9)
    assert cr.O1 == pytest.approx(np.linalg.det(M) ** (1 / (2 * len(c))) / np.sqrt(15), rel=1e-9)


def test_O2_is_scale_invariant_and_O3_O4_O5_E_scale_linearly(rng):
    J = _J(rng)
    s = np.ones(J.shape[2])  # a fixed scale: multiplying J by k multiplies every singular value by k
    a, b = criteria(J, scale=s), criteria(3.0 * J, scale=s)
    assert b.O2 == pytest.approx(a.O2, rel=1e-12) and b.condition_number == pytest.approx(a.condition_number)
    for name in ("O3", "O4", "O5", "min_singular", "O1"):
        assert getattr(b, name) == pytest.approx(3.0 * getattr(a, name), rel=1e-10), name
    assert b.log_det == pytest.approx(a.log_det + 2 * J.shape[2] * np.log(3.0))


def test_O1_is_invariant_to_repeating_the_pose_set_and_own_scaling_to_units(rng):
    J = _J(rng)
    s = np.ones(J.shape[2])
    twice = np.concatenate([J, J])
    assert criteria(twice, scale=s).O1 == pytest.approx(criteria(J, scale=s).O1, rel=1e-12)
    D = np.diag(rng.uniform(1e-3, 1e3, J.shape[2]))  # parameter units (mm vs m, rad vs deg)
    a, b = criteria(J), criteria(J @ D)  # scale=None: each design scaled by its own column RMS
    assert b.as_dict() == pytest.approx(a.as_dict(), rel=1e-8)


def test_adding_a_pose_never_loses_information(rng):
    J = _J(rng)
    s = np.ones(J.shape[2])
    for _ in range(5):
        a = criteria(J, scale=s)
        J = np.concatenate([J, rng.normal(size=(1, 3, J.shape[2]))])
        b = criteria(J, scale=s)
        assert b.log_det > a.log_det and b.trace_inverse < a.trace_inverse and b.min_singular >= a.min_singular


def test_rank_deficient_criteria_and_bad_inputs(rng):
    J = _J(rng)
    J[:, :, 3] = 2.0 * J[:, :, 1]
    cr = criteria(J, scale=np.ones(J.shape[2]))
    assert cr.log_det == -np.inf and cr.O2 == 0.0 and cr.condition_number == np.inf
    with pytest.raises(ObservabilityError, match="singular"):
        parameter_covariance(J.reshape(-1, J.shape[2]), 1e-5)
    J[2, 1, 0] = np.nan
    with pytest.raises(ObservabilityError, match="row 7, column 0"):
        criteria(J)


def test_cramer_rao_bound_matches_a_linear_monte_carlo(rng):
    J = rng.normal(size=(40, 5))
    G = rng.normal(size=(30, 3, 5))
    sigma, x = 0.01, rng.normal(size=5)
    est = np.array([np.linalg.lstsq(J, J @ x + sigma * rng.normal(size=40), rcond=None)[0] for _ in range(4000)])
    emp = np.cov((est - x).T)
    C = parameter_covariance(J, sigma)
    assert np.allclose(np.diag(emp), np.diag(C), rtol=0.08)
    err2 = np.mean([np.mean(np.sum(np.einsum("tij,j->ti", G, e) ** 2, axis=1)) for e in est - x])
    assert np.sqrt(err2) == pytest.approx(predicted_rms(J, G, sigma), rel=0.04)
    assert np.mean(position_crb(G, C)) == pytest.approx(np.sum(C * np.einsum("tij,tik->jk", G, G)) / 30, rel=1e-10)


def test_predicted_heldout_rms_matches_monte_carlo_calibrations(ur5):
    """README: predicted (Cramer-Rao) vs Monte Carlo held-out accuracy within 2-4 %. 800 nonlinear calibrations
    (Monte Carlo error of the RMS about 0.9 %, estimated from the draws): within 4 % plus 3 of those errors."""
    Q = ur5.random(12, np.random.default_rng(3))
    Q_test = ur5.random(60, np.random.default_rng(4))
    mc = study.MonteCarlo(ur5, Q_test, compile=True)
    rng = np.random.default_rng(5)
    mse = np.array([mc.draw(Q, rng) for _ in range(800)])
    assert mc.failed == 0
    se = 0.5 * np.std(mse) / np.mean(mse) / np.sqrt(len(mse))  # relative error of sqrt(mean): half that of the mean
    ratio = np.sqrt(np.mean(mse)) / design_predicted_rms(ur5, Q, Q_test, study.NOISE_M)
    assert se < 0.015 and abs(ratio - 1) < 0.04 + 3 * se, (ratio, se)


# -- the statement ---------------------------------------------------------------------------------------------------
def test_the_problem_is_an_immutable_statement_that_answers_poses(ur5):
    Q0 = ur5.random(10, np.random.default_rng(11))
    keep = Q0.copy()
    problem = pose_design(ur5.chain, Q0, ur5.options, context=ur5)
    assert isinstance(problem, PoseDesignProblem) and isinstance(problem, NlpProblem) and not hasattr(problem, "meta")
    assert problem.n_poses == 10 and problem.criterion == "D" and problem.identifiable == ur5.names
    assert problem.hessian == "limited-memory" and not problem.expand and len(problem.x_names) == 60
    for a in (problem.x0, problem.lbx, problem.ubx, problem.p, problem.free, problem.scale):
        assert not a.flags.writeable
    with pytest.raises(ValueError):
        problem.x0[0] = 1.0
    Q0[:] = 0.0  # the caller's array is not the problem's
    assert np.array_equal(problem.configurations(problem.x0), np.clip(keep, ur5.lower, ur5.upper))
    assert problem.fingerprint == ur5.problem(keep).fingerprint != ur5.problem(keep[:9]).fingerprint
    assert ur5.problem(keep, criterion="A").fingerprint != problem.fingerprint
    # one Ipopt run from the start: the answer is the N x n poses, within the limits
    sol = solve(problem)
    Q = problem.answer(sol)
    assert Q.shape == (10, 6) and np.all(Q >= ur5.lower - 1e-7) and np.all(Q <= ur5.upper + 1e-7)
    assert ur5.log_det(Q) > ur5.log_det(keep)


def test_the_context_is_cached_by_value_not_by_object():
    a = design_context(study.chain_for("ur5", "dh"), PoseDesignOptions(n_reference=60))
    b = design_context(study.chain_for("ur5", "dh"), PoseDesignOptions(n_reference=60))  # another, equal chain
    assert a is b
    assert design_context(study.chain_for("ur5", "dh"), PoseDesignOptions(n_reference=61)) is not a
    other_tool = study.chain_for("ur5", "dh", [0.05, 0.03, 0.2, 0.0, 0.0, 0.0])  # same structure, other nominal
    c = design_context(other_tool, PoseDesignOptions(n_reference=60))
    assert c is not a and not np.array_equal(c.x_nominal, a.x_nominal)
    with pytest.raises(PoseDesignError, match="another structure"):
        pose_design(study.chain_for("puma7", "dh"), np.zeros((12, 7)), context=a)


# -- designs --------------------------------------------------------------------------------------------------------
def test_nlp_improves_log_det_over_its_start_and_respects_the_limits(ur5):
    Q0 = ur5.random(10, np.random.default_rng(11))
    problem = ur5.problem(Q0)
    sol = solve(problem, MultiStart(starts=1))
    Q = problem.answer(sol)
    assert sol.success and sol.method == "multistart"
    assert sol.extra["solutions"][0].success, sol.extra["solutions"][0].status
    assert ur5.log_det(Q) > ur5.log_det(Q0) + 1.0
    assert sol.objective == pytest.approx(-ur5.log_det(Q), rel=1e-12)
    assert np.all(Q >= ur5.lower - 1e-9) and np.all(Q <= ur5.upper + 1e-9)


def test_multistart_keeps_the_best_start_and_a_seed_repeats_it(ur5):
    problem = ur5.problem(ur5.random(10, np.random.default_rng(12)))
    a = solve(problem, MultiStart(starts=2, rng=5))
    b = solve(problem, MultiStart(starts=2, rng=5))
    assert np.array_equal(a.x, b.x)
    assert len(a.extra["solutions"]) == 2 and a.objective == pytest.approx(min(a.extra["criterion_values"]))
    # a Generator is consumed: the next run draws other starts
    rng = np.random.default_rng(5)
    c, d = solve(problem, MultiStart(starts=2, rng=rng)), solve(problem, MultiStart(starts=2, rng=rng))
    assert np.array_equal(c.x, a.x) and not np.array_equal(d.extra["solutions"][1].x0, c.extra["solutions"][1].x0)


def test_nlp_keeps_the_tool_inside_a_workspace_box():
    ctx = PoseDesign(study.chain_for("ur5", "dh"), PoseDesignOptions(n_reference=200, workspace_lo_m=(-1, -1, 0.2),
                                                                     workspace_hi_m=(1, 1, 0.6)))
    Q0 = ctx.random(10, np.random.default_rng(2))
    assert np.all(ctx.positions(Q0)[:, 2] >= 0.2)  # random starts are drawn inside the box
    problem = ctx.problem(Q0)
    assert problem.g_names[:3] == ("workspace0[x]", "workspace0[y]", "workspace0[z]")
    Q = problem.answer(solve(problem, MultiStart(starts=1)))
    P = ctx.positions(Q)
    assert np.all(P[:, 2] >= 0.2 - 1e-6) and np.all(P[:, 2] <= 0.6 + 1e-6)
    assert ctx.log_det(Q) > ctx.log_det(Q0)


def test_greedy_and_exchange_are_never_worse_than_their_start(ur5):
    rng = np.random.default_rng(8)
    C = ur5.random(300, rng)
    problem = ur5.problem(C[:12])
    sg = solve(problem, GreedySelection(C))
    g = sg.extra["indices"]
    assert len(set(g)) == 12 and np.array_equal(problem.answer(sg), C[g]) and sg.method == "greedy"
    random_sets = [rng.choice(300, 12, replace=False) for _ in range(20)]
    assert ur5.log_det(C[g]) > max(ur5.log_det(C[s]) for s in random_sets)
    for start in [g, random_sets[0]]:
        e = solve(problem, ExchangeSelection(C, start=start)).extra["indices"]
        assert len(set(e)) == 12 and ur5.log_det(C[e]) >= ur5.log_det(C[start]) - 1e-9
    e = solve(problem, ExchangeSelection(C, start=random_sets[0]))
    assert ur5.log_det(problem.answer(e)) > ur5.log_det(C[random_sets[0]]) + 1.0
    # default start: the greedy design
    assert ur5.log_det(problem.answer(solve(problem, ExchangeSelection(C)))) >= ur5.log_det(C[g]) - 1e-9
    with pytest.raises(MethodError, match="12 distinct indices"):
        solve(problem, ExchangeSelection(C, start=g[:11]))
    plain = NlpProblem(name="plain", x_names=problem.x_names, units=problem.units, x0=problem.x0,
                       free=problem.free, f=problem.f, p=problem.p)  # the same NLP without its design context
    with pytest.raises(MethodError, match="'plain' is not a pose_design problem"):
        solve(plain, GreedySelection(C))


def test_rank_deficient_designs_are_named_before_optimising(ur5):
    Q = ur5.random(20, np.random.default_rng(1))
    Q[:, 2] = 0.4  # the elbow never moves: the link parameters just before it merge with the next
    with pytest.raises(RankDeficientDesignError, match="elbow_joint") as err:
        pose_design(ur5.chain, Q, ur5.options, context=ur5)
    assert err.value.unidentifiable and "joints never moved: elbow_joint" in str(err.value)
    with pytest.raises(RankDeficientDesignError, match=f"at least {ur5.min_poses} poses"):
        ur5.check(Q[:3])
    with pytest.raises(RankDeficientDesignError, match="shoulder_pan_joint.theta"):
        PoseDesign(ur5.chain, PoseDesignOptions(free=("base.*", "shoulder_pan_joint.theta"), n_reference=50))
    with pytest.raises(PoseDesignError, match="configurations must be N x 6"):
        design_criteria(ur5, np.zeros((4, 5)))
    with pytest.raises(PoseDesignError, match="unknown design method 'sobol'"):
        study.design(ur5, "sobol", 12, np.random.default_rng(0))
    # a random start of MultiStart is checked as well
    good = ur5.random(20, np.random.default_rng(2))
    with pytest.raises(RankDeficientDesignError, match="start design"):
        solve(ur5.problem(good), MultiStart(starts=2, rng=_FrozenElbow(np.random.default_rng(3))))


class _FrozenElbow(np.random.Generator):
    """A Generator whose draws keep the elbow (joint 3) at one value: rank-deficient random starts."""

    def __init__(self, rng):
        super().__init__(rng.bit_generator)

    def random(self, size=None, *args, **kwargs):
        u = super().random(size, *args, **kwargs)
        u[..., 2] = 0.5
        return u


# -- studies and CLI ------------------------------------------------------------------------------------------------
def test_design_command_writes_poses_and_prediction(tmp_path, capsys):
    p = study.add_arguments(argparse.ArgumentParser())
    args = p.parse_args(["--robot", "ur5", "--model", "dh", "--poses", "12", "--method", "exchange",
                         "--out", str(tmp_path), "--tool-mm", "50,30,100", "--test-poses", "50"])
    assert study.run(args) == 0
    import pandas as pd

    df = pd.read_csv(tmp_path / "poses.csv")
    info = json.loads((tmp_path / "design.json").read_text())
    assert list(df.columns[1:]) == ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
                                    "wrist_2_joint", "wrist_3_joint"] and len(df) == 12
    assert 0 < info["predicted_rms_mm"] < 1 and "predicted held-out position RMS" in capsys.readouterr().out


def test_quick_pose_design_study(tmp_path, same_on_processes):
    s = study.main(str(tmp_path), quick=True)
    same_on_processes(study.main, tmp_path, tmp_path / "processes")
    for robot in ("ur5", "puma7"):
        for method in ("random", "greedy", "exchange", "nlp"):
            r = s["results"][robot][method]["20"]
            assert set(r) >= {"predicted_rms_mm", "monte_carlo_rms_mm", "design_s"}
            assert 0.7 < r["monte_carlo_rms_mm"] / r["predicted_rms_mm"] < 1.4  # 15 draws
        assert s["results"][robot]["nlp"]["20"]["predicted_rms_mm"] < s["results"][robot]["random"]["20"]["predicted_rms_mm"]
    pose = s["pose_data"]  # the 6D case: every method at N = 20, position and rotation
    assert [r["method"] for r in pose["rows"]] == list(study.METHODS) and pose["N"] == 20
    for r in pose["rows"]:
        assert 0.7 < r["ratio_mc_pred"] < 1.4 and 0.7 < r["ratio_rot_mc_pred"] < 1.4  # 15 draws
    assert pose["gain_random_over_nlp_position"] > 1 and pose["gain_random_over_nlp_rotation"] > 1
    assert os.path.exists(tmp_path / "heldout_rms.png") and os.path.exists(tmp_path / "observability.pdf")
    for m, b in s["accuracy_bound"].items():  # the tiny bound table: no design of the pool beats it
        assert [r["N"] for r in b["rows"]][:2] == [10, 20]
        assert all(r["gain_bound"] >= r["gain_exchange"] for r in b["rows"])
    assert os.path.exists(tmp_path / "pose_design_bound.csv")


def test_quick_conditioning_study(tmp_path):
    from kinecal.studies import conditioning

    s = conditioning.main(str(tmp_path), quick=True)
    shrink = [r for r in s["rows"] if r["family"] == "shrink"]
    assert shrink[-1]["condition_number"] > 100 * shrink[0]["condition_number"]  # 1 mrad spread vs 1 rad
    assert os.path.exists(tmp_path / "conditioning.png")


def test_options_given_with_a_context_must_be_the_contexts(ur5):
    """Only the criterion may differ: any other option given with a context would be ignored, so it is refused."""
    Q = ur5.random(12, np.random.default_rng(0))
    assert pose_design(ur5.chain, Q, PoseDesignOptions(n_reference=200, criterion="A"), context=ur5).criterion == "A"
    with pytest.raises(PoseDesignError, match="differ from the context's"):
        pose_design(ur5.chain, Q, PoseDesignOptions(n_reference=200, margin=0.2), context=ur5)


def test_a_cell_counts_only_its_own_failed_calibrations(ur5, monkeypatch):
    """run_cell's failed_calibrations: the MonteCarlo comes from worker_cached, shared by a worker's threads; another
    thread's failures land in its total meanwhile (made deterministic here: 5 foreign failures per draw) and must not
    be counted, while this cell's own failure (the second draw) must."""
    from kinecal.studies import executor

    real = study.MonteCarlo(ur5, ur5.random(5, np.random.default_rng(1)), compile=False)
    seen = []

    class Shared:
        failed = 0

        def draw_counted(self, Q, rng):
            Shared.failed += 5  # other threads' failed calibrations during this one
            mse, ok = real.draw_counted(Q, rng)
            seen.append(ok)
            return mse, ok and len(seen) != 2

        def draw(self, Q, rng):  # the old reading of the shared total went through here
            return self.draw_counted(Q, rng)[0]

    monkeypatch.setattr(executor, "worker_cached", lambda key, build: (ur5, real.Q_test, Shared()))
    cell = study.Cell(study.Setting("ur5", "dh", 5, 0, False), "UR5", ur5.min_poses + 2, "random", 3, 1)
    row = study.run_cell(cell)
    assert all(seen) and len(seen) == 3
    assert row["failed_calibrations"] == 1


# -- 6D (pose) data designs -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ur5_pose():
    return PoseDesign(study.chain_for("ur5", "dh"),
                      PoseDesignOptions(n_reference=200, measure="pose", sigma_pos_m=study.NOISE_M,
                                        sigma_rot_rad=study.NOISE_RAD))


def test_pose_design_jacobian_is_the_finite_difference_of_the_pose_error(ur5_pose):
    """The 6 rows per pose: position and rotation vector log(R_nominal' R(x)) of the tool frame (models'
    pose_error on numeric forward kinematics, an independent path), the rotation rows times sigma_pos / sigma_rot."""
    from kinecal.models import transforms as tf

    ch, ctx = ur5_pose.chain, ur5_pose
    assert ctx.rows_per_pose == 6 and ctx.min_poses == int(np.ceil(ctx.m / 6))
    assert ctx.rotation_weight == pytest.approx(study.NOISE_M / study.NOISE_RAD, rel=1e-14)
    assert "tool.rz" in ctx.names  # seen by rotation data only: position designs leave it out
    Q = ctx.random(3, np.random.default_rng(1))
    x0, h = np.array(ctx.x_nominal), 1e-6
    T0 = ch.fk_many(Q, x0)
    J = ctx.jacobians(Q)
    for col, k in enumerate(ctx.index):
        xp, xm = x0.copy(), x0.copy()
        xp[k] += h
        xm[k] -= h
        Tp, Tm = ch.fk_many(Q, xp), ch.fk_many(Q, xm)
        fd = np.array([tf.pose_error(T0[i], Tp[i]) - tf.pose_error(T0[i], Tm[i]) for i in range(3)]) / (2 * h)
        fd[:, 3:] *= ctx.rotation_weight
        assert np.abs(J[:, :, col] - fd).max() < 1e-7 * max(1.0, np.abs(fd).max()), ctx.names[col]  # O(h^2)


def test_pose_data_cramer_rao_matches_monte_carlo_calibrations(ur5_pose):
    """Position and rotation held-out RMS predicted for 6D data at a designed (greedy) 20-pose set against
    calibrations from simulated 6D data (models/simulate: noise R exp([v]x), the residual's convention): ratio
    within 0.9-1.15 (issue 21), the tolerance widened by 3 Monte Carlo errors estimated from the draws."""
    from kinecal.solvers.observability import design_predicted_rotation_rms

    rng = np.random.default_rng(11)
    Q, _ = study.design(ur5_pose, "greedy", 20, rng)
    Q_test = ur5_pose.random(60, np.random.default_rng(4))
    mc = study.MonteCarlo(ur5_pose, Q_test, compile=False)
    assert mc.kind == "pose" and mc.noise_rad == pytest.approx(study.NOISE_RAD, rel=1e-14)
    d = np.array([mc.draw_pose(Q, rng)[:2] for _ in range(120)])
    assert mc.failed == 0
    se = 0.5 * np.std(d, axis=0) / np.mean(d, axis=0) / np.sqrt(len(d))
    ratio = np.sqrt(np.mean(d, axis=0)) / [design_predicted_rms(ur5_pose, Q, Q_test, study.NOISE_M),
                                           design_predicted_rotation_rms(ur5_pose, Q, Q_test, study.NOISE_M)]
    assert np.all(se < 0.04) and np.all((ratio > 0.9 - 3 * se) & (ratio < 1.15 + 3 * se)), (ratio, se)
    assert np.all(np.abs(ratio - 1) < 0.05 + 3 * se), (ratio, se)  # the CRB of a near-linear problem: ~1


def test_pose_designs_beat_random_and_bad_pose_options_are_named(ur5_pose):
    """Every method designs for 6D data (more information than random sets of N); the rotation rms needs a pose
    design; bad pose options name the option."""
    from kinecal.solvers.observability import design_predicted_rotation_rms

    rng = np.random.default_rng(2)
    ld_random = np.mean([ur5_pose.log_det(ur5_pose.random(12, rng)) for _ in range(5)])
    for method in ("greedy", "exchange", "nlp"):
        Q, _ = study.design(ur5_pose, method, 12, np.random.default_rng(3), starts=1)
        assert Q.shape == (12, 6) and ur5_pose.log_det(Q) > ld_random + 1, method
    with pytest.raises(ObservabilityError, match="measure='pose'"):
        design_predicted_rotation_rms(PoseDesign(study.chain_for("ur5", "dh"), PoseDesignOptions(n_reference=100)),
                                      Q, Q, 1e-5)
    with pytest.raises(PoseDesignError, match="sigma_rot_rad 0.0"):
        PoseDesign(study.chain_for("ur5", "dh"), PoseDesignOptions(measure="pose", sigma_rot_rad=0.0))
    with pytest.raises(PoseDesignError, match="unknown measure 'xyz'"):
        PoseDesign(study.chain_for("ur5", "dh"), PoseDesignOptions(measure="xyz"))


def test_design_command_for_pose_data(tmp_path, capsys):
    p = study.add_arguments(argparse.ArgumentParser())
    args = p.parse_args(["--robot", "ur5", "--model", "dh", "--poses", "12", "--method", "exchange", "--measure",
                         "pose", "--noise-deg", "0.002", "--out", str(tmp_path), "--test-poses", "50"])
    assert study.run(args) == 0
    info = json.loads((tmp_path / "design.json").read_text())
    assert info["measure"] == "pose" and info["noise_deg"] == 0.002 and "tool.rz" in info["identifiable"]
    assert info["predicted_rot_rms_deg"] < info["random_predicted_rot_rms_deg"]
    assert "predicted held-out rotation RMS" in capsys.readouterr().out
    bad = p.parse_args(["--poses", "12", "--measure", "pose", "--noise-deg", "-1", "--out", str(tmp_path / "b")])
    with pytest.raises(PoseDesignError, match="--noise-deg -1.0"):
        study.run(bad)
