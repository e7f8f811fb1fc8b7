"""Tests written for the mutants of solvers/ that survived tests/mutation/run.py or sat on lines no test executed
(issue 24; tests/MUTANTS.md names each mutant). Each checks a documented behaviour against a reference computed here
(a closed form, the message the code promises), not the code's own arithmetic."""
import casadi as ca
import numpy as np
import pytest

from kinecal.problems import NlpProblem
from kinecal.solvers import Ipopt, solve


def _quadratic(name="q", n=2):
    """min 0.5 |x - p|^2: the minimum is x = p."""
    x, p = ca.MX.sym("x", n), ca.MX.sym("p", n)
    f = ca.Function("f", [x, p], [0.5 * ca.sumsqr(x - p)])
    return NlpProblem(name=name, x_names=tuple(f"x{i}" for i in range(n)), units=("m",) * n, x0=np.zeros(n),
                      free=np.ones(n, bool), f=f, p=np.arange(1.0, n + 1))


def test_an_nlp_without_an_objective_is_refused_by_name():
    # solvers/nlp.py: the refusal of a problem with no f(x, p) (its line was executed by no test)
    problem = NlpProblem(name="no_objective", x_names=("a",), units=("m",), x0=np.zeros(1), free=np.ones(1, bool),
                         f=None)
    with pytest.raises(ValueError) as e:
        solve(problem, Ipopt())
    assert str(e.value) == "no_objective: the problem has no objective function f(x, p)"


# -- solvers/observability.py: column_scale and the refusals (no test called them) --------------------------------
def test_column_scale_is_the_rms_of_each_column_per_row_and_refuses_unseen_columns():
    from kinecal.solvers.observability import ObservabilityError, column_scale, criteria

    J = np.array([[3.0, 1.0, 0.0], [4.0, -1.0, 2.0]])
    assert np.array_equal(column_scale(J), np.sqrt([12.5, 1.0, 2.0]))  # sqrt((9 + 16) / 2), ...
    # per pose (poses x rows x parameters): the poses stacked
    assert np.array_equal(column_scale(J.reshape(2, 1, 3)), column_scale(J))
    # a design scaled by the fixed scale of itself is the design scaled by its own column RMS
    R = np.random.default_rng(1).normal(size=(12, 4)) * [1.0, 10.0, 0.1, 3.0]
    assert criteria(R, scale=column_scale(R)) == criteria(R)
    with pytest.raises(ObservabilityError) as e:
        column_scale(np.array([[1.0, 0.0, 2.0], [3.0, 0.0, 1.0]]))
    assert str(e.value) == ("columns [1] of the reference Jacobian are zero: those parameters are not seen by the "
                            "reference poses")
    with pytest.raises(ObservabilityError) as e:
        column_scale(np.ones(3))
    assert str(e.value) == ("J_reference must be (rows x parameters) or (poses x rows x parameters) with at least "
                            "one parameter, got shape (3,)")


def test_observability_refusals_name_what_is_wrong():
    from kinecal.solvers.observability import (ObservabilityError, criteria, criteria_from_singular_values,
                                               parameter_covariance, position_crb)

    cases = [
        (lambda: criteria_from_singular_values([], 3), "no singular values: there is no parameter to identify"),
        (lambda: criteria_from_singular_values([2.0, 1.0], 0), "n_poses must be >= 1, got 0"),
        (lambda: criteria(np.eye(3), scale=[1.0, 1.0]), "scale has 2 entries for 3 parameters"),
        (lambda: parameter_covariance(np.eye(3), 0.0), "sigma_m must be > 0, got 0.0"),
        (lambda: position_crb(np.zeros((4, 3, 2)), np.eye(3)), "G_test must be (poses x 3 x 3), got (4, 3, 2)"),
    ]
    for call, message in cases:
        with pytest.raises(ObservabilityError) as e:
            call()
        assert str(e.value) == message
    # one pose is enough (the boundary of the n_poses rule): O1 = (s1 s2)^(1/2) / sqrt(1)
    assert criteria_from_singular_values([4.0, 1.0], 1).O1 == pytest.approx(2.0, rel=1e-15)


# -- solvers/solution.py: lookups by name and the table ---------------------------------------------------------
def test_solution_lookups_by_name_and_the_table():
    res = solve(_quadratic("quad", 2), Ipopt())
    with pytest.raises(KeyError) as e:
        res.value("nope")
    assert e.value.args[0] == "quad: no parameter named 'nope'"
    with pytest.raises(KeyError) as e:
        res.multiplier("loop")
    assert e.value.args[0] == "quad: no constraint named 'loop'"
    t = res.table()
    assert list(t.columns) == ["name", "unit", "initial", "estimate", "std", "free"]
    assert list(t["name"]) == ["x0", "x1"] and list(t["unit"]) == ["m", "m"]
    assert np.array_equal(t["initial"], [0.0, 0.0]) and np.allclose(t["estimate"], [1.0, 2.0], atol=1e-9)
    assert t["std"].isna().all() and t["free"].all()  # a general NLP computes no standard errors
    # a least-squares fit's table carries its standard errors (NaN where a parameter is fixed)
    from kinecal.problems import example
    from kinecal.solvers import GaussNewton

    ls = solve(example("open_chain_ls"), GaussNewton(compile=False))
    t = ls.table()
    assert np.array_equal(t["std"].to_numpy(), ls.std_errors, equal_nan=True)
    assert not t["free"].all() and t["std"][~t["free"]].isna().all() and t["std"][t["free"]].gt(0).all()
    assert np.array_equal(t["estimate"], ls.x) and list(t["name"]) == list(ls.names)


# -- solvers/methods.py: the methods refuse the problems they do not solve ----------------------------------------
def test_methods_refuse_the_other_kind_of_problem_by_name():
    from kinecal.problems import example
    from kinecal.problems.loss import Loss
    from kinecal.solvers import GaussNewton, MethodError

    with pytest.raises(MethodError) as e:
        solve(_quadratic("general"), GaussNewton())
    assert str(e.value) == "GaussNewton solves least-squares problems; 'general' is a general NLP (use Ipopt())"
    ls = example("open_chain_ls")
    robust = ls.with_loss(Loss("huber"))
    with pytest.raises(MethodError) as e:
        solve(robust, Ipopt())
    assert str(e.value) == (f"Ipopt() with the exact Hessian solves the l2 loss; '{robust.name}' has loss "
                            f"{robust.loss}: use IpoptGaussNewton()")


# -- solvers/profile.py: the refusals and a factor stopped at its upper bound ------------------------------------
def test_noise_scale_searches_refuse_zero_joint_noise_and_say_when_a_bound_decided():
    from dataclasses import replace

    from kinecal.models import load_robot
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
    from kinecal.problems.errors_in_variables import JointNoiseError
    from kinecal.solvers import GaussNewton
    from kinecal.solvers.profile import estimate_joint_noise_scale, estimate_noise_scales

    ur5 = load_robot("ur5", model="placement")
    rng = np.random.default_rng(5)
    Q = simulate.random_configurations(ur5, 60, rng)
    truth = simulate.perturbed_parameters(ur5, 1e-3, np.radians(0.1), rng)
    rows = simulate.measure(ur5, Q, truth, "position", 2e-5, 0, rng)
    rows = replace(rows, q=rows.q + rng.normal(size=rows.q.shape) * np.radians(0.03))  # 0.03 deg on every joint
    none = open_chain_ls(ur5, rows, OpenChainOptions(sigma_pos_m=2e-5, joint_noise_rad=0.0))
    for search in (estimate_joint_noise_scale, estimate_noise_scales):
        with pytest.raises(JointNoiseError) as e:
            search(none)
        assert str(e.value) == "estimating the joint noise needs a positive starting sd on some joint"
    p = open_chain_ls(ur5, rows, OpenChainOptions(sigma_pos_m=2e-5, joint_noise_rad=np.radians(0.01)))
    p = p.with_free(solve(p, GaussNewton(compile=False, stats=False)).free)
    # the joint factor capped at 1 (0.01 deg, a third of the simulated 0.03): it ends at the cap, and the sensor
    # factor, which must then carry the joints' share (~0.03 deg x 0.5 m ~ 13 x the 2e-5 m sensor sd), at its cap 2
    r = estimate_noise_scales(p, GaussNewton(check=False, stats=False, compile=False), c_bounds=(1e-3, 1.0))
    assert r.at_bound == {"sensor": "upper", "joints": "upper"}
    assert r.c == pytest.approx(1.0, rel=0.03) and r.a == pytest.approx(2.0, rel=0.03)
    # the one-factor search capped at 2 (log10 2 > 0: the upper test is on the distance below it, not a sum)
    capped = estimate_joint_noise_scale(p, GaussNewton(check=False, stats=False, compile=False), bounds=(1e-3, 2.0))
    assert capped.at_bound == "upper" and capped.c == pytest.approx(2.0, rel=0.03)


# -- solvers/evaluator.py: without threadpoolctl the one-thread scope is a no-op ----------------------------------
def test_one_blas_thread_without_threadpoolctl_is_a_plain_context(monkeypatch):
    import contextlib
    import sys

    from kinecal.solvers import evaluator

    monkeypatch.setitem(sys.modules, "threadpoolctl", None)  # `import threadpoolctl` raises ImportError
    monkeypatch.setattr(evaluator, "_BLAS", None)
    scope = evaluator.one_blas_thread()
    assert isinstance(scope, contextlib.nullcontext) and evaluator._BLAS is False
    with scope:
        assert float(np.ones(3) @ np.ones(3)) == 3.0
    assert isinstance(evaluator.one_blas_thread(), contextlib.nullcontext)  # and stays so (no second import)


# -- solvers/pose_search.py: the tour of one pose and bad joint speeds --------------------------------------------
def test_a_tour_of_one_pose_and_joint_speeds_that_are_not_positive():
    from kinecal.solvers import MethodError
    from kinecal.solvers.pose_search import joint_tour, move_times

    t = joint_tour(np.array([[0.1, -0.2, 0.3]]), 1.0)
    assert t.order.tolist() == [0] and t.move_s.shape == (0,) and t.time_s == 0.0
    assert t.travel.tolist() == [0.0, 0.0, 0.0]
    Q = np.array([[0.0, 0.0], [0.3, -0.1]])
    assert move_times(Q, [1.0, 0.05]).tolist() == [[0.0, 2.0], [2.0, 0.0]]  # max(0.3 / 1, 0.1 / 0.05)
    for speed in (0.0, [1.0, -1.0], [1.0, np.inf]):
        with pytest.raises(MethodError) as e:
            move_times(Q, speed)
        got = np.broadcast_to(np.asarray(speed, float), (2,)).tolist()
        assert str(e.value) == f"joint speeds must be positive and finite, got {got}"


# -- solvers/nlp.py: the Hessian option reaches Ipopt -------------------------------------------------------------
def test_ipopt_takes_the_newton_step_with_the_exact_hessian_and_not_with_limited_memory():
    """min 0.5 sum d_i (x_i - p_i)^2 with d = 1, 1e2, 1e4: Newton's step (the exact Hessian diag(d)) lands on x = p
    in one iteration; a quasi-Newton (L-BFGS) start from a scaled identity cannot, on so badly scaled a quadratic."""
    x, p = ca.MX.sym("x", 3), ca.MX.sym("p", 3)
    d = np.array([1.0, 1e2, 1e4])
    f = ca.Function("f", [x, p], [0.5 * ca.sum1(d * (x - p) ** 2)])
    problem = NlpProblem(name="scaled", x_names=("a", "b", "c"), units=("m",) * 3, x0=np.zeros(3),
                         free=np.ones(3, bool), f=f, p=np.array([1.0, -2.0, 3.0]))
    exact, lbfgs = solve(problem, Ipopt(hessian="exact")), solve(problem, Ipopt(hessian="limited-memory"))
    assert exact.success and lbfgs.success
    assert exact.iterations == 1 and lbfgs.iterations > 3
    assert np.abs(exact.x - [1.0, -2.0, 3.0]).max() < 1e-9 and np.abs(lbfgs.x - [1.0, -2.0, 3.0]).max() < 1e-6


def test_multistart_skips_starts_that_end_outside_the_workspace_box_and_says_when_none_is_left():
    # solvers/pose_search.py MultiStart: a start whose NLP answer leaves the box is passed over (the next start may
    # still win); with no start left, a failure that says why. Ipopt held to 0 iterations: each answer is its start.
    from kinecal.problems.pose_design import PoseDesign, PoseDesignOptions
    from kinecal.solvers.pose_search import MultiStart
    from kinecal.studies import pose_design as study

    chain = study.chain_for("ur5", "dh")
    box = PoseDesign(chain, PoseDesignOptions(n_reference=200, workspace_lo_m=(-1, -1, 0.2),
                                              workspace_hi_m=(1, 1, 0.6)))
    C = PoseDesign(chain, PoseDesignOptions(n_reference=200)).random(400, np.random.default_rng(3))
    Q0 = C[box.positions(C)[:, 2] < 0.0][:10]  # a start below the box (random starts are drawn inside it)
    assert len(Q0) == 10
    problem = box.problem(Q0)
    hold = {"ipopt.max_iter": 0}
    one = solve(problem, MultiStart(starts=1, rng=1, ipopt_options=hold))
    assert not one.success and one.method == "multistart" and one.objective == np.inf
    assert np.array_equal(one.x, problem.x0) and np.array_equal(one.x0, problem.x0)
    assert one.status == ("no start of the pose-design NLP (N = 10) ended inside the workspace box with a finite "
                          "criterion: statuses ['Maximum_Iterations_Exceeded']")
    two = solve(problem, MultiStart(starts=2, rng=1, ipopt_options=hold))
    first, second = two.extra["solutions"]
    assert first.constraint_violation > 0.1 and second.constraint_violation < 1e-9
    assert two.success and two.objective == two.extra["criterion_values"][1]
    assert np.allclose(problem.answer(two), problem.configurations(second.x), atol=1e-12)


def test_an_nlp_without_data_and_with_fixed_parameters():
    """min 0.5 |x - a|^2 s.t. sum x = 6 with no data p (f and g take a 0 x 1 p) and x2, x3 held at 0.5 and -1 (two
    different values: a fixed-value vector of the wrong length would be broadcast from one): the free ones share the
    constraint's excess, x_i = a_i + mu with mu = (6 - 0.5 + 1 - a0 - a1) / 2 = 1.75."""
    x, p = ca.MX.sym("x", 4), ca.MX.sym("p", 0)
    a = np.array([1.0, 2.0, 4.0, 0.0])
    f = ca.Function("f", [x, p], [0.5 * ca.sumsqr(x - a)])
    g = ca.Function("g", [x, p], [ca.sum1(x) - 6.0])
    problem = NlpProblem(name="nodata", x_names=("a", "b", "c", "d"), units=("m",) * 4,
                         x0=np.array([0.0, 0.0, 0.5, -1.0]), free=np.array([True, True, False, False]), f=f, g=g,
                         lbg=np.zeros(1), ubg=np.zeros(1))
    assert problem.p is None
    res = solve(problem, Ipopt())
    assert res.success and np.abs(res.x - [2.75, 3.75, 0.5, -1.0]).max() < 1e-9
    assert res.x[2] == 0.5 and res.x[3] == -1.0
    assert res.constraint_violation < 1e-9 and list(res.multipliers) == ["g[0]"]  # unnamed: g[i]


def test_joint_noise_scale_below_the_start_its_default_method_and_the_lower_bound():
    """A joint noise of 0.01 deg started at 0.03 deg: the factor is about 1/3 (below 1, inside the default bounds
    1e-3..1e3; 180 position components give its sd ~ 5 %), the default method is the documented Gauss-Newton without
    check or statistics (the same numbers), and bounds that exclude 1/3 end at the lower one and say so."""
    from dataclasses import replace

    from kinecal.models import load_robot
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
    from kinecal.solvers import GaussNewton
    from kinecal.solvers.profile import estimate_joint_noise_scale

    ur5 = load_robot("ur5", model="placement")
    rng = np.random.default_rng(5)
    Q = simulate.random_configurations(ur5, 60, rng)
    truth = simulate.perturbed_parameters(ur5, 1e-3, np.radians(0.1), rng)
    rows = simulate.measure(ur5, Q, truth, "position", 2e-5, 0, rng)
    rows = replace(rows, q=rows.q + rng.normal(size=rows.q.shape) * np.radians(0.01))
    p = open_chain_ls(ur5, rows, OpenChainOptions(sigma_pos_m=2e-5, joint_noise_rad=np.radians(0.03)))
    p = p.with_free(solve(p, GaussNewton(compile=False, stats=False)).free)
    est = estimate_joint_noise_scale(p)
    assert est.c == pytest.approx(1 / 3, rel=0.15) and est.at_bound is None
    assert est.c == estimate_joint_noise_scale(p, GaussNewton(check=False, stats=False)).c
    low = estimate_joint_noise_scale(p, bounds=(0.5, 1e3))
    assert low.at_bound == "lower" and low.c == pytest.approx(0.5, rel=0.03)


def test_nlp_build_and_solve_times_are_within_the_wall_clock_of_the_call():
    import time

    from kinecal.solvers import clear_caches

    clear_caches()  # the back end is built in this call
    t0 = time.perf_counter()
    res = solve(_quadratic("timed", 3), Ipopt())
    wall = time.perf_counter() - t0
    assert 0.0 < res.build_s <= wall and 0.0 < res.solve_s <= wall and res.build_s + res.solve_s <= wall


def test_nlp_solution_failure_violation_and_objective_history():
    """The badly scaled quadratic of the Hessian test: Ipopt's objective history starts at f(x0) and ends at the
    reported objective (one entry per iteration and the start); held to 2 L-BFGS iterations the solve fails and says
    so; an unconstrained problem has no violation and no multipliers."""
    x, p = ca.MX.sym("x", 3), ca.MX.sym("p", 3)
    d, target = np.array([1.0, 1e2, 1e4]), np.array([1.0, -2.0, 3.0])
    f = ca.Function("f", [x, p], [0.5 * ca.sum1(d * (x - p) ** 2)])
    problem = NlpProblem(name="scaled", x_names=("a", "b", "c"), units=("m",) * 3, x0=np.zeros(3),
                         free=np.ones(3, bool), f=f, p=target)
    f0 = 0.5 * np.sum(d * target ** 2)
    ok = solve(problem, Ipopt(hessian="exact"))
    h = ok.extra["objective_history"]
    assert len(h) == ok.iterations + 1 == 2 and h[0] == pytest.approx(f0, rel=1e-12) and h[-1] == ok.objective
    assert ok.objective < 1e-12 and ok.constraint_violation == 0.0 and dict(ok.multipliers) == {}
    held = solve(problem, Ipopt(hessian="limited-memory", ipopt_options={"ipopt.max_iter": 2}))
    assert not held.success and held.status == "Maximum_Iterations_Exceeded" and held.iterations == 2
    assert np.all(np.isfinite(held.x)) and held.objective > 1e-6


# -- solvers/root_solve.py: the refusals' whole messages ---------------------------------------------------------
def test_four_touch_root_refusals_in_full():
    from kinecal.problems import registry
    from kinecal.problems import single_point as sp
    from kinecal.solvers import MethodError
    from kinecal.solvers.root_solve import FourTouchRoot
    from kinecal.studies import single_point as study

    ls = registry.example("open_chain_ls")
    with pytest.raises(MethodError) as e:
        solve(ls, FourTouchRoot())
    assert str(e.value) == (f"FourTouchRoot solves a single_point_fixture problem (its touches wT_s, point_index, "
                            f"points); '{ls.name}' is a {type(ls).__name__}")
    T, S = study.report_touches(10.0), study.fixture_points(10.0)
    five = sp.single_point_fixture(None, sp.FixtureData(np.concatenate([T, T[:1]]), np.array([0, 1, 2, 3, 0]), S))
    with pytest.raises(sp.FixtureError) as e:
        solve(five, FourTouchRoot())
    assert str(e.value) == ("the four-touch solve needs exactly four touches of four different fixture points, got 5 "
                            "touch(es) of point(s) S0, S1, S2, S3, S0")


def test_four_touch_root_objective_is_in_units_of_sigma_and_its_time_is_measured():
    """The objective 0.5 sum |touch error / sigma|^2: the same touches with sigma doubled give a quarter of it; the
    solve time lies within the call's wall clock."""
    import time

    from kinecal.problems import single_point as sp
    from kinecal.solvers.root_solve import FourTouchRoot
    from kinecal.studies import single_point as study

    rng = np.random.default_rng(4)
    T = study.report_touches(10.0).copy()
    T[:, :3, 3] += rng.normal(scale=0.05, size=(4, 3))  # touches off by 0.05 in: a nonzero touch residual
    data = sp.FixtureData(T, np.arange(4), study.fixture_points(10.0))
    t0 = time.perf_counter()
    one = solve(sp.single_point_fixture(None, data), FourTouchRoot())
    wall = time.perf_counter() - t0
    two = solve(sp.single_point_fixture(None, data, sp.FixtureOptions(sigma=2.0)), FourTouchRoot())
    assert one.objective > 1e-6 and two.objective == pytest.approx(one.objective / 4, rel=1e-12)
    # and its value: the touch errors wT_s,i sT_o S_k(i) - X from the estimate's X and sT_o (sigma 1)
    X, sT_o, S = one.x[:3], one.extra["sT_o"], study.fixture_points(10.0)
    err = [(Ti @ sT_o @ np.r_[S[k], 1.0])[:3] - X for Ti, k in zip(T, range(4))]
    assert one.objective == pytest.approx(0.5 * np.sum(np.square(err)), rel=1e-9)
    assert 0.0 < one.solve_s <= wall


# -- solvers/observability.py, the covered lines (second runner pass) ---------------------------------------------
def test_criteria_against_the_eigenvalues_of_the_information_matrix():
    # an independent route: the eigenvalues of M = J_s'J_s (not the SVD of J_s), det and inverse from numpy.linalg
    from kinecal.solvers.observability import criteria

    rng = np.random.default_rng(7)
    J = rng.normal(size=(5, 3, 4)) * [1.0, 30.0, 0.01, 2.0]  # 5 poses x 3 rows x 4 parameters, disparate columns
    Js = J.reshape(15, 4) / np.sqrt((J.reshape(15, 4) ** 2).mean(axis=0))
    M = Js.T @ Js
    lam = np.linalg.eigvalsh(M)  # ascending
    c = criteria(J)
    assert c.n_poses == 5 and c.n_params == 4  # n_poses: the first dimension of a 3-D J
    assert c.log_det == pytest.approx(np.linalg.slogdet(M)[1], rel=1e-12)
    assert c.trace_inverse == pytest.approx(np.trace(np.linalg.inv(M)), rel=1e-10)
    assert c.min_singular == pytest.approx(np.sqrt(lam[0]), rel=1e-10) == c.O3
    assert c.condition_number == pytest.approx(np.sqrt(lam[-1] / lam[0]), rel=1e-10)
    assert c.O1 == pytest.approx(np.linalg.det(M) ** (1 / 8) / np.sqrt(5), rel=1e-10)
    assert c.O2 == pytest.approx(np.sqrt(lam[0] / lam[-1]), rel=1e-10)
    assert c.O4 == pytest.approx(lam[0] / np.sqrt(lam[-1]), rel=1e-10)
    assert c.O5 == pytest.approx(1 / np.sum(lam ** -0.5), rel=1e-10)
    assert c.singular_values == pytest.approx(np.sqrt(lam[::-1]), rel=1e-10)
    # a 2-D J: n_poses defaults to its number of rows
    assert criteria(J.reshape(15, 4)).n_poses == 15


def test_criteria_of_known_singular_values_one_parameter_and_a_rank_deficient_design():
    from kinecal.solvers.observability import criteria, criteria_from_singular_values

    # s = 4, 2, 1 (any order), 4 poses: every criterion in closed form
    c = criteria_from_singular_values([1.0, 4.0, 2.0], n_poses=4)
    assert c.singular_values == (4.0, 2.0, 1.0)
    assert c.log_det == pytest.approx(2 * np.log(8.0), rel=1e-15) and c.min_singular == 1.0 == c.O3
    assert c.trace_inverse == pytest.approx(1 + 1 / 4 + 1 / 16, rel=1e-15) and c.condition_number == 4.0
    assert c.O1 == pytest.approx(1.0, rel=1e-15) and c.O2 == 0.25 and c.O4 == 0.25
    assert c.O5 == pytest.approx(4 / 7, rel=1e-15)
    # one parameter, one pose: J = (3, 4)' scaled by its RMS has the single singular value sqrt(2)
    c = criteria(np.array([[[3.0], [4.0]]]))
    assert (c.n_poses, c.n_params) == (1, 1) and c.min_singular == pytest.approx(np.sqrt(2), rel=1e-15)
    assert c.condition_number == pytest.approx(1.0, rel=1e-15) and c.O1 == pytest.approx(np.sqrt(2), rel=1e-15)
    # a column that is zero (own scale): not divided by 0, the design is rank deficient, the criteria degenerate
    J = np.array([[1.0, 0.0, 2.0], [0.0, 0.0, 1.0], [3.0, 0.0, -1.0]])
    c = criteria(J)
    assert c.min_singular == 0.0 and c.log_det == -np.inf and c.trace_inverse == np.inf
    assert c.condition_number == np.inf and (c.O1, c.O2, c.O4, c.O5) == (0.0, 0.0, 0.0, 0.0)
    assert c.singular_values[0] > 1


def test_observability_refusals_of_a_malformed_design_in_full():
    from kinecal.solvers.observability import ObservabilityError, criteria

    cases = [
        (np.ones(3), "J must be (rows x parameters) or (poses x rows x parameters) with at least one parameter, "
                     "got shape (3,)"),
        (np.zeros((4, 0)), "J must be (rows x parameters) or (poses x rows x parameters) with at least one "
                           "parameter, got shape (4, 0)"),
        (np.array([[1.0, 2.0, 3.0], [4.0, 5.0, np.inf]]), "J has a non-finite entry at row 1, column 2"),
    ]
    for J, message in cases:
        with pytest.raises(ObservabilityError) as e:
            criteria(J, n_poses=2)
        assert str(e.value) == message
    # test-pose Jacobians given as one 3 x m matrix, not poses x 3 x m
    from kinecal.solvers.observability import position_crb

    with pytest.raises(ObservabilityError) as e:
        position_crb(np.ones((3, 3)), np.eye(3))
    assert str(e.value) == "G_test must be (poses x 3 x 3), got (3, 3)"


def test_cramer_rao_bound_against_the_inverse_and_the_singular_designs_rank():
    from kinecal.solvers.observability import ObservabilityError, parameter_covariance

    # a well-conditioned design of small scale (1e-7 m per unit): sigma^2 (J'J)^-1 by numpy's inverse
    J = np.random.default_rng(3).normal(size=(6, 3)) * 1e-7
    C = parameter_covariance(J, 2e-5)
    assert np.allclose(C, 4e-10 * np.linalg.inv(J.T @ J), rtol=1e-9, atol=0)
    # singular values 1e3, 1e-3, 1e-10: s_min / s_max = 1e-13 is below the relative 1e-12, rank 2 of 3
    with pytest.raises(ObservabilityError) as e:
        parameter_covariance(np.diag([1e3, 1e-3, 1e-10]), 1.0)
    assert str(e.value) == "the information matrix is singular (rank 2 of 3): no Cramer-Rao bound"
    # fewer rows than parameters
    with pytest.raises(ObservabilityError) as e:
        parameter_covariance(np.ones((1, 2)), 1.0)
    assert str(e.value) == "the information matrix is singular (rank 1 of 2): no Cramer-Rao bound"


def test_a_rotation_rms_is_refused_for_a_design_without_pose_data_in_full():
    from types import SimpleNamespace

    from kinecal.solvers.observability import ObservabilityError, design_predicted_rotation_rms

    # the refusal comes before any Jacobian is asked for: a stand-in design of position data, or one that does not
    # say (position data is the default)
    for design in (SimpleNamespace(measure="position"), SimpleNamespace()):
        with pytest.raises(ObservabilityError) as e:
            design_predicted_rotation_rms(design, None, None, 1e-5)
        assert str(e.value) == "a rotation RMS needs a design for pose data (measure='pose')"


# -- solvers/solution.py: the notices' text ------------------------------------------------------------------------
def test_parameter_notes_read_as_their_docstring_says():
    from kinecal.solvers.solution import Notice, ParameterNote

    assert str(ParameterNote("tool.rx", "unobserved")) == "tool.rx (not seen by the data)"
    assert str(ParameterNote("j2.a@t", "its_parameter", ("j2.a",))) == "j2.a@t (its parameter j2.a is not identifiable)"
    assert str(ParameterNote("j2.d", "confounded", ("j3.d", "tool.z"))) == "j2.d (with j3.d, tool.z)"
    assert str(ParameterNote("j2.d", "confounded")) == "j2.d"
    assert str(Notice("prior_only", "set by the prior alone: j2.d")) == "set by the prior alone: j2.d"


def test_a_solution_is_immutable_and_a_least_squares_fit_has_no_constraint_violation():
    import dataclasses

    from kinecal.problems import example
    from kinecal.solvers import GaussNewton
    from kinecal.solvers.solution import Notice, ParameterNote

    sol = solve(example("open_chain_ls"), GaussNewton(compile=False))
    # no constraints: nothing violated (the least-squares back ends leave the field at its default)
    assert sol.success and sol.constraint_violation == 0.0
    # "the immutable outcome of one solve", its notices included
    note = Notice("prior_only", "set by the prior alone: a")
    assert note.parameters == ()
    for obj, field_name in ((sol, "success"), (note, "message"), (ParameterNote("a", "unobserved"), "reason")):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(obj, field_name, None)


def test_a_general_nlp_solution_carries_no_least_squares_statistics():
    # nlp.py leaves every least-squares field at its default: the defaults must say "not computed"
    sol = solve(_quadratic("nlp_stats", 2), Ipopt())
    assert sol.success and np.isnan(sol.sigma2) and np.isnan(sol.std("x1"))
    assert sol.std_errors is None and sol.covariance is None and sol.row_weights is None
    assert sol.rank == 0 and sol.identifiability is None
    assert sol.unidentifiable == () and sol.fixed_by_diagnostic == () and sol.notices == () and sol.warnings == ()
    assert dict(sol.residual_rms) == {} and dict(sol.multipliers) == {}
    assert sol.n_rows == 0 and sol.free_names == ["x0", "x1"]
    assert sol.estimates == pytest.approx({"x0": 1.0, "x1": 2.0}, abs=1e-9)


def test_a_solution_built_from_mutable_inputs_holds_its_own_read_only_copies():
    from kinecal.solvers.solution import Notice, Solution

    x, free, names = np.array([1.0, 2.0]), np.array([True, False]), ["a", "b"]
    notices = [Notice("prior_only", "set by the prior alone: a")]
    sol = Solution(problem="p", method="m", names=names, units=("m", "m"), x=x, x0=np.zeros(2), free=free,
                   success=True, status="ok", iterations=1, build_s=0.0, solve_s=0.0, objective=0.0,
                   notices=notices, extra={"w": np.ones(2)})
    x[0], free[1], names[0] = 9.0, True, "z"
    notices.clear()
    assert sol.value("a") == 1.0 and sol.free_names == ["a"] and sol.names == ("a", "b")
    assert sol.warnings == ("set by the prior alone: a",)
    assert sol.free.dtype == bool
    for arr in (sol.x, sol.x0, sol.free, sol.extra["w"]):
        with pytest.raises(ValueError):
            arr[0] = arr[1]
    with pytest.raises(TypeError):
        sol.extra["new"] = 1


def test_raise_on_failure_says_what_did_not_converge():
    import dataclasses

    from kinecal.solvers.solution import SolveError, Solution

    ok = Solution(problem="p", method="gn", names=("a",), units=("m",), x=[1.0], x0=[0.0], free=[True],
                  success=True, status="converged", iterations=3, build_s=0.0, solve_s=0.0, objective=0.125)
    assert ok.raise_on_failure() is ok
    bad = dataclasses.replace(ok, success=False, status="Maximum_Iterations_Exceeded", objective=1234567.0)
    with pytest.raises(SolveError) as e:
        bad.raise_on_failure()
    assert str(e.value) == ("p: the gn solve did not converge (Maximum_Iterations_Exceeded, 3 iterations, "
                            "objective 1.23457e+06)")


# -- solvers/methods.py: the back-end cache is keyed by the options too -------------------------------------------
def test_least_squares_backend_cache_reuses_a_build_only_for_the_same_options():
    from kinecal.problems import example
    from kinecal.solvers.methods import clear_caches, least_squares_backend

    clear_caches()
    p = example("open_chain_ls")
    a = least_squares_backend(p, chunk=512, compile=False)
    assert least_squares_backend(p, chunk=512, compile=False) is a  # same structure and options: reused
    b = least_squares_backend(p, chunk=7, compile=False)
    assert b is not a and b.evaluator.chunk == 7 and not b.evaluator.info["compiled"]
    assert least_squares_backend(p, chunk=512, compile=False) is a  # the first is still cached
    clear_caches()


def test_a_replaced_residual_under_the_same_fingerprint_never_reuses_the_old_build():
    import dataclasses

    from kinecal.problems import example
    from kinecal.solvers.methods import clear_caches, least_squares_backend

    clear_caches()
    p = example("open_chain_ls")
    r = p.residual
    a = least_squares_backend(p, compile=False)
    # an equal Function (another object, the same serialised form): the build is reused
    same = dataclasses.replace(p, residual=ca.Function.deserialize(r.serialize()))
    assert same.fingerprint == p.fingerprint and least_squares_backend(same, compile=False) is a
    # another residual carried over with the old fingerprint: built again, for it
    ins = [ca.MX.sym(f"i{k}", r.size1_in(k)) for k in range(4)]
    other = dataclasses.replace(p, residual=ca.Function("r2", ins, [2 * r(*ins)]))
    assert other.fingerprint == p.fingerprint
    b = least_squares_backend(other, compile=False)
    assert b is not a and b.evaluator.residual is other.residual
    clear_caches()


def test_methods_are_frozen_dataclasses_of_their_options():
    import dataclasses

    from kinecal.solvers import GaussNewton, IpoptGaussNewton, ScipyLM

    # "Each is a frozen dataclass of its options": equal options, equal (and hashable) methods; no option changes
    for cls, field_name in ((IpoptGaussNewton, "chunk"), (ScipyLM, "rank_tol"), (GaussNewton, "check"),
                            (Ipopt, "hessian")):
        m = cls()
        assert m == cls() and hash(m) == hash(cls())
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(m, field_name, None)


def test_ipopt_reuses_its_build_for_new_data_and_names_the_limited_memory_method():
    import dataclasses

    # "a solve of new data of the same shape reuses them": the same built solver (its build time, once), new data
    first = solve(_quadratic("reuse", 3), Ipopt(hessian="limited-memory"))
    moved = dataclasses.replace(_quadratic("reuse", 3), p=np.array([-1.0, 0.5, 4.0]))
    second = solve(moved, Ipopt(hessian="limited-memory"))
    assert second.build_s == first.build_s
    assert np.allclose(second.x, [-1.0, 0.5, 4.0], atol=1e-6) and np.allclose(first.x, [1.0, 2.0, 3.0], atol=1e-6)
    assert first.method == "ipopt-lbfgs" and solve(_quadratic("reuse", 3), Ipopt(hessian="exact")).method == "ipopt"


def test_ipopt_on_a_least_squares_problem_agrees_with_gauss_newton_and_counts_its_rows():
    from kinecal.problems import example
    from kinecal.solvers import GaussNewton

    p = example("open_chain_ls")
    gn = solve(p, GaussNewton(compile=False, check=False))
    nlp = solve(p, Ipopt())  # 0.5 sum |r|^2 + prior with the exact Hessian: the same minimum, another route
    assert nlp.success and nlp.method == "ipopt" and nlp.n_rows == p.n_rows == gn.n_rows
    # the example has unidentifiable directions (the minimisers differ along them): the minimum value is unique
    assert nlp.objective == pytest.approx(gn.objective, rel=1e-6)


def test_ipopt_on_a_least_squares_problem_with_a_prior_agrees_with_gauss_newton():
    from kinecal.problems import example
    from kinecal.solvers import GaussNewton

    p = example("open_chain_ls")
    # a prior on every parameter, its mean away from x0 (and from 0): the minimum is unique, both routes must find it
    mean = np.asarray(p.x0, float) + np.linspace(-2e-3, 2e-3, len(p.x0)) + 1e-2
    p = p.with_prior(mean, np.full(len(p.x0), 1e-3))
    gn = solve(p, GaussNewton(compile=False, check=False))
    nlp = solve(p, Ipopt())
    assert gn.success and nlp.success
    assert np.allclose(nlp.x, gn.x, rtol=0, atol=1e-8) and nlp.objective == pytest.approx(gn.objective, rel=1e-8)
