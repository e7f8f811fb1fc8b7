"""Closed-loop calibration (issue 4): the mechanism model, the three enforcements, the five-bar of 002 section 2.3."""

import json
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from kinecal.models.closed import LoopClosureError, Mechanism, MechanismError
from kinecal.problems.closed_loop import (ClosedLoopAnswer, ClosedLoopOptions, ClosedLoopProblem,
                                          ClosureReductionWarning, Eliminate, Lagrange, Penalty, branch_seeds,
                                          branch_signs, closed_loop, parse_enforce, planar_five_bar,
                                          planar_five_bar_rows)
from kinecal.problems.problem import ProblemError
from kinecal.problems.registry import example
from kinecal.solvers import solve
from kinecal.studies import five_bar as fb


def _solve(mech, data, enforce, theta0, **kw):
    """(problem, solution, answer) of one closed-loop calibration of the free set fb.FREE."""
    problem = closed_loop(mech, data, ClosedLoopOptions(enforce=enforce, free=fb.FREE, theta0=theta0, **kw))
    sol = solve(problem)
    return problem, sol, problem.answer(sol)


@pytest.fixture(scope="module")
def mech():
    return fb.five_bar()


def _closed_tips(mech, d):
    """Passive angles closing each row's loop at the reading (seeded on its own branch) and the tips they give."""
    truth = mech.params.nominal
    A = branch_seeds(mech, truth, d["q"], d["y"], [0, 1, 2])
    _, meas, _ = mech.functions()
    return A, np.array([np.asarray(meas(a, q, truth)).ravel() for a, q in zip(A, d["q"])])


@pytest.fixture(scope="module")
def noise_free(mech):
    """The table's joint values, tips computed by closing the loop at the reading (no rounding): consistent data."""
    d = fb.table_data()
    return {"q": d["q"], "y": _closed_tips(mech, d)[1]}


@pytest.fixture(scope="module")
def table_lagrange(mech):
    return _solve(mech, fb.table_data(), Lagrange(), fb.perturbed_start(mech))


def test_five_bar_reading_reproduces_the_table(mech):
    d = fb.table_data()
    truth = mech.params.nominal
    A, pred = _closed_tips(mech, d)
    assert np.max(np.abs(pred - d["y"])) < 1e-3  # the table is rounded to 3-4 decimals
    # the closed loops really are closed, checked on the numeric twin of the closure
    assert max(np.max(np.abs(mech.closure(q, a, truth))) for q, a in zip(d["q"], A)) < 1e-10
    br = branch_signs(mech, truth, d["q"], A, [0, 1, 2])
    assert sorted(np.flatnonzero(br != br[0]) + 1) == list(fb.OTHER_BRANCH_ROWS)


def test_five_bar_calibration_from_the_perturbed_start(mech, table_lagrange):
    problem, sol, s = table_lagrange
    assert sol.success
    assert s.rms_residual < 3.4e-4  # at least as good as the reading itself (3.38e-4)
    assert s.closure_violation < 1e-10
    assert s.rows_on_other_branch == ()
    truth = mech.params.nominal
    # the start is within 1e-2 of the truth for some parameters (q1, q5 offsets: 0.2, 0.1 deg), so closeness to the
    # truth alone cannot tell a converged estimate from one that stayed put: the same fit from the truth itself
    # lands on the same estimate (the minimum of the rounded table's residual, whatever the start)
    _, sol_t, s_t = _solve(mech, fb.table_data(), Lagrange(), truth)
    assert sol_t.success
    for n in mech.params.match(fb.FREE):
        assert abs(s.theta[n] - truth[mech.params.index(n)]) < 1e-2, n  # rounding of the table, not the start
        assert abs(s.theta[n] - s_t.theta[n]) < 1e-7, n
        assert s.theta[n] == sol.value(n)  # the answer reads the Solution by name
    assert len(sol.multipliers) == 45 and "five_bar[10].rz" in sol.multipliers
    assert sol.multiplier("five_bar[10].rz") == sol.multipliers["five_bar[10].rz"]


def test_noise_free_three_formulations_agree_with_zero_multipliers(mech, noise_free):
    theta0 = fb.perturbed_start(mech)
    truth = mech.params.nominal
    free = mech.params.match(fb.FREE)
    est = {}
    for enf in (Lagrange(), Penalty(1e4), Eliminate()):
        problem, sol, s = _solve(mech, noise_free, enf, theta0)
        assert sol.success, (enf, sol.status)
        assert problem.expand == (not isinstance(enf, Eliminate))  # the solve hint travels in the problem
        est[enf.label] = np.array([s.theta[n] for n in free])
        if isinstance(enf, Lagrange):
            assert s.max_abs_multiplier < 1e-8
    t = np.array([truth[mech.params.index(n)] for n in free])
    for k, v in est.items():
        assert np.max(np.abs(v - t)) < 1e-8, k
    assert np.max(np.abs(est["lagrange"] - est["eliminate"])) < 1e-8


def test_penalty_approaches_lagrange_as_the_weight_grows(mech, table_lagrange):
    _, _, s_l = table_lagrange
    free = mech.params.match(fb.FREE)
    lag = np.array([s_l.theta[n] for n in free])
    theta0 = np.array([s_l.theta[n] for n in mech.params.names])  # warm start: the trend, not the valley
    dist, viol = [], []
    for w in (1e0, 1e2, 1e4):
        _, sol, s = _solve(mech, fb.table_data(), Penalty(w), theta0)
        assert sol.success, (w, sol.status)
        dist.append(np.max(np.abs(np.array([s.theta[n] for n in free]) - lag)))
        viol.append(s.closure_violation)
    assert dist[0] > dist[1] > dist[2] and dist[2] < 0.1 * dist[0]
    assert viol[0] > viol[1] > viol[2]


def test_lagrange_multipliers_satisfy_stationarity(table_lagrange):
    problem, sol, s = table_lagrange
    lam = np.array([sol.multiplier(n) for n in problem.g_names])
    assert np.max(np.abs(lam)) > 1e-4  # rounded data: nonzero multipliers, so the check means something
    free = np.flatnonzero(problem.free)
    x = sol.x.copy()

    def f(v):
        return float(problem.f(v, problem.p))

    def g(v):
        return np.asarray(problem.g(v, problem.p)).ravel()

    # central differences: an independent twin of the AD derivatives Ipopt used
    grad_L = np.zeros(len(free))
    for i, j in enumerate(free):
        h = 1e-6 * max(1.0, abs(x[j]))
        e = np.zeros_like(x)
        e[j] = h
        grad_L[i] = (f(x + e) - f(x - e)) / (2 * h) + lam @ (g(x + e) - g(x - e)) / (2 * h)
    assert np.max(np.abs(grad_L)) < 1e-6
    assert np.max(np.abs(g(x))) < 1e-10


def test_redundant_closure_equations_are_reduced(mech, table_lagrange):
    with pytest.warns(ClosureReductionWarning, match="z, rx, ry"):
        problem6, sol6, s6 = _solve(fb.five_bar(planar=False), fb.table_data(), Lagrange(),
                                    fb.perturbed_start(mech))
    assert sol6.success and len(problem6.g_names) == 45
    assert "z, rx, ry" in problem6.reduction and len(problem6.keep) == 3
    assert all(c.split(".")[1] in ("x", "y", "rz") for c in problem6.closure_components)
    th = table_lagrange[2].theta
    assert max(abs(s6.theta[n] - th[n]) for n in th) < 1e-8


def test_loop_that_cannot_close_names_the_loop(mech):
    short = mech.with_nominal({"link2.length": 0.5, "link3.length": 0.5})  # the two circles never meet
    with pytest.raises(LoopClosureError, match="loop 'five_bar' cannot close"):
        closed_loop(short, fb.table_data(), ClosedLoopOptions(enforce=Lagrange(), free=fb.FREE, n_starts=4))


def test_bad_descriptions_name_the_culprit(mech):
    d = mech.to_dict()
    d["joint"][3]["parent"] = "link9"
    with pytest.raises(MechanismError, match="joint 'a1': unknown parent body 'link9'"):
        Mechanism.from_dict(d)
    d = mech.to_dict()
    d["loop"][0]["b"] = "nowhere"
    with pytest.raises(MechanismError, match="loop 'five_bar': unknown frame 'nowhere'"):
        Mechanism.from_dict(d)
    d = mech.to_dict()
    d["joint"][2]["origin"] = [["rz", "q1.offst"]]
    with pytest.raises(MechanismError, match="unknown parameter 'q1.offst'"):
        Mechanism.from_dict(d)
    with pytest.raises(MechanismError, match="unknown joint 'q7'"):
        mech.joint("q7")
    with pytest.raises(ValueError, match="penalty weight 'x'"):
        parse_enforce("penalty:x")


def test_toml_round_trip(mech, tmp_path, rng):
    path = tmp_path / "five_bar.toml"
    mech.to_toml(str(path))
    back = Mechanism.from_toml(str(path))
    assert back.params.names == mech.params.names
    assert np.array_equal(back.params.nominal, mech.params.nominal)
    assert back.measured_names == mech.measured_names and back.passive_names == mech.passive_names
    for _ in range(3):
        qm, qa = rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3)
        P = mech.params.nominal + rng.normal(0, 0.05, len(mech.params))
        np.testing.assert_allclose(back.closure(qm, qa, P), mech.closure(qm, qa, P), atol=1e-14)
        np.testing.assert_allclose(back.measure(qm, qa, P), mech.measure(qm, qa, P), atol=1e-14)
    # an independent twin: the reading's matrices of SEED-NOTES, written out by hand
    from kinecal.models import transforms as tf
    qm, qa = np.array([0.3, 1.2, 3.6]), np.array([-0.9, -1.5, 0.7])
    T_o = tf.mul(tf.tz(1), tf.rz(qm[0] + np.pi), tf.rx(-np.pi / 2), tf.tx(4.5), tf.rz(np.pi), tf.rz(qm[1]), tf.tx(4),
                 tf.rz(qa[0]), tf.tx(3), tf.tx(6))
    np.testing.assert_allclose(back.measure(qm, qa, back.params.nominal), T_o[:3, 3], atol=1e-12)


def test_problem_is_immutable_and_owns_its_data(mech):
    d = fb.table_data()
    problem = closed_loop(mech, d, ClosedLoopOptions(enforce=Lagrange(), free=fb.FREE))
    assert isinstance(problem, ClosedLoopProblem) and problem.name == "closed_loop"
    assert not hasattr(problem, "meta")
    for a in (problem.Qm, problem.Y, problem.A0, problem.seed_branch, problem.x0, problem.free, problem.p):
        assert not a.flags.writeable
        with pytest.raises(ValueError):
            a[0] = 0
    Y_before = problem.Y.copy()
    d["y"][:] = 0.0  # the caller's array changes; the problem's copy does not
    d["q"][:] = 0.0
    assert np.array_equal(problem.Y, Y_before) and np.any(problem.Qm != 0)
    with pytest.raises(AttributeError):
        problem.sd = 2.0
    assert problem.n_theta == len(mech.params) and problem.passive_names == tuple(mech.passive_names)
    with pytest.raises(ProblemError, match="do not hold the rows"):
        problem.with_p(np.zeros_like(problem.p))  # data that disagree with Qm, Y: refused, not mis-answered


def test_answer_is_a_frozen_record_with_the_summary_keys(table_lagrange):
    problem, sol, s = table_lagrange
    assert isinstance(s, ClosedLoopAnswer)
    d = s.to_dict()
    assert list(d) == ["enforce", "success", "status", "iterations", "objective", "rms_residual",
                       "max_abs_residual", "closure_violation", "max_abs_multiplier", "theta", "passive", "branch",
                       "rows_on_other_branch", "solve_s", "build_s"]
    assert d["passive"].shape == (15, 3) and np.array_equal(d["passive"], problem.passive_solution(sol.x))
    json.dumps({k: v for k, v in d.items() if k != "passive"})  # plain values
    with pytest.raises(TypeError):
        s.theta["base.h"] = 0.0
    assert not s.passive.flags.writeable


def test_registered_example_solves_and_answers():
    problem = example("closed_loop")
    assert isinstance(problem, ClosedLoopProblem)
    sol = solve(problem)
    ans = problem.answer(sol)
    assert sol.success and ans.closure_violation < 1e-10 and ans.rms_residual < 1e-9
    truth = problem.mechanism.params.nominal
    assert max(abs(ans.theta[n] - truth[i]) for i, n in enumerate(problem.theta_names)) < 1e-9  # exact rows
    assert ans.rows_on_other_branch == ()


def test_planar_five_bar_rows_close_on_the_upper_branch():
    mech = planar_five_bar()
    d = planar_five_bar_rows(mech, 6, np.random.default_rng(3))
    truth = mech.params.nominal
    A = branch_seeds(mech, truth, d["q"], d["y"], [0, 1, 2])
    _, meas, _ = mech.functions()
    assert max(np.max(np.abs(mech.closure(q, a, truth))) for q, a in zip(d["q"], A)) < 1e-10
    pred = np.array([np.asarray(meas(a, q, truth)).ravel() for a, q in zip(A, d["q"])])
    np.testing.assert_allclose(pred, d["y"], atol=1e-10)


def test_cli_run_calibrates_a_mechanism_file(mech, tmp_path, capsys):
    """``kinecal calibrate --mechanism FILE --data CSV`` calls five_bar.run with these fields."""
    path = tmp_path / "five_bar.toml"
    free = set(mech.params.match(fb.FREE))
    d = mech.to_dict()
    for p in d["param"]:
        p["free"] = p["name"] in free
    Mechanism.from_dict(d).to_toml(str(path))
    table = pd.DataFrame(fb.TABLE, columns=["q0_deg", "q1_deg", "q5_deg", "P.x", "P.y", "P.z"])
    table.to_csv(tmp_path / "rows.csv", index=False)
    out = tmp_path / "out"
    args = SimpleNamespace(mechanism=str(path), data=str(tmp_path / "rows.csv"), enforce="lagrange", free=None,
                           fix=None, out=str(out))
    assert fb.run(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    _, _, ref = _solve(mech, fb.table_data(), Lagrange(), None)
    assert summary["enforce"] == "lagrange" and summary["success"] and "passive" not in summary
    assert abs(summary["rms_residual"] - ref.rms_residual) < 1e-12
    est = pd.read_csv(out / "parameters.csv").set_index("name").estimate
    assert max(abs(est[n] - ref.theta[n]) for n in free) < 1e-9
    assert "lagrange Solve_Succeeded" in capsys.readouterr().out
    # issue 14: run is a wrapper over calibrate_closed; result.json (written last) adds version and provenance
    result = json.loads((out / "result.json").read_text())
    assert {k: result[k] for k in summary} == summary
    assert result["kinecal_version"] == result["provenance"]["kinecal_version"]
    assert result["provenance"]["files"]["robot"]["path"] == str(path)
    assert result["provenance"]["files"]["data"]["path"] == str(tmp_path / "rows.csv")
    assert sorted(p.name for p in out.iterdir()) == ["parameters.csv", "result.json", "summary.json"]
