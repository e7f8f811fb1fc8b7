"""002 section 2.5: single point sensor + orientation fixture (problems/single_point.py, studies/single_point.py)."""
import json
import os

import casadi as ca
import numpy as np
import pytest

from kinecal.problems import DataError, LeastSquaresProblem, registry
from kinecal.problems import single_point as sp
from kinecal.solvers import MethodError, solve
from kinecal.solvers.root_solve import FourTouchRoot
from kinecal.studies import single_point as study

# 002 eq 88, the four wT_s as printed (OCR read row by row; the first three rows of each matrix)
EQ88 = np.array([
    [[0.8743988, 0.3978313, -0.2777715, 9.205970], [-0.4313249, 0.8995190, -0.06945706, -12.54899],
     [0.2222285, 0.1805429, 0.9581329, -1.415914]],
    [[0.7803301, 0.6229137, -0.0553495, -3.125949], [-0.5496903, 0.7254126, 0.4142669, -9.234571],
     [0.2982038, -0.2928398, 0.9084709, 7.167713]],
    [[0.9662666, -0.1666693, 0.1963422, 15.57589], [0.1717805, 0.9850926, -0.009172767, -24.77669],
     [-0.1918864, 0.0425910, 0.9804925, 6.022668]],
    [[0.8437196, 0.5276574, 0.0985639, 7.552853], [-0.4740756, 0.6463597, 0.5978891, -18.11831],
     [0.2517729, -0.5511776, 0.7954959, 14.91298]]])
# eq 89: one noisy set as printed; eq 90: the report's solution from it
EQ89 = np.array([
    [[0.8744398, 0.3971986, -0.2785468, 9.366833], [-0.4311531, 0.8994911, -0.07087093, -12.54547],
     [0.2224006, 0.1820687, 0.9578043, -1.347170]],
    [[0.7807935, 0.6223629, -0.0550087, -2.964712], [-0.5499712, 0.7264028, 0.4121537, -9.225114],
     [0.2964677, -0.2915537, 0.9094523, 7.144633]],
    [[0.9665945, -0.1658109, 0.1954533, 15.52145], [0.1708459, 0.9852560, -0.0090689, -24.85198],
     [-0.1910678, 0.0421583, 0.9806711, 5.999934]],
    [[0.8436117, 0.5278046, 0.0986999, 7.633105], [-0.4738018, 0.6452208, 0.5993346, -18.10223],
     [0.2526483, -0.5523698, 0.7943906, 14.97786]]])
EQ90 = np.array([[0.7847148, -0.5669553, 0.2497151, -1.892561], [0.4280652, 0.7875659, 0.4436474, 11.01522],
                 [-0.4483111, -0.2414573, 0.8607085, 2.918883]])
EQ84 = np.array([[0.7803301, -0.5732233, 0.2500000, -2.000000], [0.4267767, 0.7803301, 0.4571068, 11.00000],
                 [-0.4571068, -0.2500000, 0.8535534, 3.000000]])


def homog(M34):
    T = np.zeros((len(M34), 4, 4))
    T[:, :3] = M34
    T[:, 3, 3] = 1
    return T


def root_solve(data, **options):
    """The report's four-touch root solve on the fixture problem of `data`: (FixtureEstimate, Solution)."""
    problem = sp.single_point_fixture(None, data)
    sol = solve(problem, FourTouchRoot(**options))
    return problem.answer(sol), sol


def fit(data, options=None):
    """The least-squares FixtureEstimate of `data` (default method: Ipopt on f(x, p))."""
    problem = sp.single_point_fixture(None, data, options)
    return problem.answer(solve(problem))


def random_touches(rng, n, spacing=10.0, spread=50.0, X=study.X_TRUE, sT=None, S=None):
    sT = study.true_sT_o() if sT is None else sT
    S = study.fixture_points(spacing) if S is None else S
    screws = study.random_screws(n, spread, rng)
    k = np.arange(n) % len(S)
    T = np.stack([study.touch_pose(X, sT, S[kk], ax, an) for kk, (ax, an) in zip(k, screws)])
    return sp.FixtureData(T, k, S), screws


def test_rebuilt_eq84_and_eq88_match_the_printed_matrices():
    assert np.abs(study.true_sT_o()[:3] - EQ84).max() < 1e-6
    T = study.report_touches(10.0)
    assert np.allclose(T[0, :3, 3], [9.205970, -12.54899, -1.415914], atol=1e-5)
    assert np.abs(T[:, :3] - EQ88).max() < 1e-5
    # and the rebuilt touches are consistent: every fixture point lands on X
    S = study.fixture_points(10.0)
    for i in range(4):
        assert np.allclose((T[i] @ study.true_sT_o() @ np.append(S[i], 1))[:3], study.X_TRUE, atol=1e-12)


def test_root_solve_on_printed_eq89_reproduces_eq90():
    rr, sol = root_solve(sp.FixtureData(homog(EQ89), np.arange(4), study.fixture_points(10.0)))
    assert sol.success and sol.extra["converged"] and sol.method == "four-touch-root"
    assert sol.extra["residual_norm"] < 1e-9 and 0 < sol.extra["nfev"] <= 1000
    err = np.abs(rr.sT_o[:3] - EQ90)
    # rotation entries agree to the printed digits; the translation column to 1.04e-5 (z): the inputs are printed
    # to 7 significant digits and their rounding alone moves the solution by ~2e-6 (median) to 5e-6 (95 %)
    assert err[:, :3].max() < 1e-6
    assert err.max() < 1.5e-5


@pytest.mark.parametrize("spacing", [10.0, 5.0])
def test_root_solve_noise_free_recovers_truth(spacing):
    # (plain Newton from X = 0 lands on a wrong root at spacing 5; hybrd must not)
    T = np.stack([study.touch_pose(study.X_TRUE, study.true_sT_o(), study.fixture_points(spacing)[i], ax, an)
                  for i, (ax, an) in enumerate(study.TOUCH_SCREWS)])
    rr, sol = root_solve(sp.FixtureData(T, np.arange(4), study.fixture_points(spacing)))
    assert np.abs(rr.X - study.X_TRUE).max() < 1e-8
    assert np.abs(rr.sT_o - study.true_sT_o()).max() < 1e-8
    assert rr.residual_rms < 1e-8  # the touches close on X
    # Solution.x is the same answer in the problem's chart (X, t, w)
    problem = sp.single_point_fixture(None, sp.FixtureData(T, np.arange(4), study.fixture_points(spacing)))
    X, sT = problem.fixture_pose(sol.x)
    assert np.abs(X - study.X_TRUE).max() < 1e-8 and np.abs(sT - study.true_sT_o()).max() < 1e-8


def test_root_solve_keeps_the_last_estimate_when_it_does_not_converge():
    T = study.report_touches(5.0)
    rr, sol = root_solve(sp.FixtureData(T, np.arange(4), study.fixture_points(5.0)), max_fev=15)
    assert not sol.success and not sol.extra["converged"] and "maxfev" in sol.status
    # the last estimate, moved from X = 0 towards the root but not on it, is kept
    assert 0 < np.linalg.norm(rr.X - study.X_TRUE) < np.linalg.norm(study.X_TRUE)
    assert np.array_equal(rr.X, sol.x[:3]) and sol.extra["residual_norm"] > 1e-3


def test_exp_so3_symbolic_matches_numeric_twin(rng):
    w = ca.SX.sym("w", 3)
    f = ca.Function("e", [w], [sp.exp_so3(w)])
    for v in [rng.normal(size=3), 1e-7 * rng.normal(size=3), np.zeros(3)]:
        th = np.linalg.norm(v)
        Rn = np.eye(3) if th == 0 else sp.tf.axis_angle(v / th, th)[:3, :3]
        assert np.abs(np.asarray(f(v)) - Rn).max() < 1e-13
    J = ca.Function("J", [w], [ca.jacobian(ca.vec(sp.exp_so3(w)), w)])
    assert np.all(np.isfinite(np.asarray(J(np.zeros(3)))))


def test_least_squares_recovers_truth_noise_free(rng):
    data, _ = random_touches(rng, 16)
    # start away from the truth (the linear closed form alone would already be exact)
    sT0 = study.true_sT_o() @ sp.homogeneous(sp.exp_so3([0.2, -0.1, 0.15]), [0.5, -0.3, 0.4])
    est = fit(data, sp.FixtureOptions(length_unit="in", X0=tuple(study.X_TRUE + [1.0, -0.5, 0.7]), sT_o0=sT0))
    assert est.solution.success and est.solution.method == "ipopt"
    assert np.abs(est.X - study.X_TRUE).max() < 1e-9
    assert np.abs(est.sT_o - study.true_sT_o()).max() < 1e-9


def test_least_squares_general_fixture_and_two_back_ends_agree(rng):
    # a non-canonical, non-planar fixture (5 points, none at the origin); each point touched twice
    S = np.array([[1.0, 2.0, 0.5], [9.0, 1.5, 0.0], [8.0, 9.0, 1.0], [2.0, 8.0, 3.0], [5.0, 5.0, 6.0]])
    sT = sp.homogeneous(sp.exp_so3([0.3, -0.4, 1.0]), [1.0, -4.0, 7.0])
    data, _ = random_touches(rng, 10, S=S, sT=sT)
    est = fit(data)
    assert np.abs(est.X - study.X_TRUE).max() < 1e-9 and np.abs(est.sT_o - sT).max() < 1e-9
    # the four-touch root solve handles the general fixture through its canonical frame
    d4 = sp.FixtureData(data.wT_s[:4], data.point_index[:4], S)
    rr, _ = root_solve(d4)
    assert np.abs(rr.sT_o - sT).max() < 1e-8
    # four touches of a non-planar fixture have no closed-form start: stated without one, started from the root
    p4 = sp.single_point_fixture(None, d4)
    assert np.isnan(p4.x0[:6]).all() and p4.info["initial_guess"].startswith("none")
    p4 = p4.with_initial_guess(rr.X, rr.sT_o)
    e4 = p4.answer(solve(p4))
    assert e4.solution.success and np.abs(e4.sT_o - sT).max() < 1e-8 and e4.residual_rms < 1e-8
    # noisy touches: Ipopt on f(x, p) and the per-touch residual with Gauss-Newton (the least-squares form) agree
    noisy = data.wT_s.copy()
    noisy[:, :3, 3] += rng.normal(size=(len(noisy), 3)) * 0.1
    dn = sp.FixtureData(noisy, data.point_index, S)
    problem = sp.single_point_fixture(None, dn, sp.FixtureOptions(sigma=0.1, length_unit="in"))
    a = problem.answer(solve(problem))
    ls = problem.as_least_squares()
    assert isinstance(ls, LeastSquaresProblem) and ls.n_rows == len(noisy)
    b = ls.answer(solve(ls, "gn", check=False, compile=False))
    assert b.solution.method == "gn" and b.solution.success
    assert np.abs(a.X - b.X).max() < 1e-7 and np.abs(a.sT_o - b.sT_o).max() < 1e-7
    assert 0 < a.residual_rms < 0.2
    # the rms is that of the touch residuals, 2 f = sum |r / sigma|^2 over the 3 N components
    assert a.residual_rms == pytest.approx(np.sqrt(2 * a.solution.objective / (3 * len(noisy))) * 0.1, rel=1e-10)


def test_problem_is_a_read_only_statement(rng):
    data, _ = random_touches(rng, 8)
    T = data.wT_s.copy()
    problem = sp.single_point_fixture(None, sp.FixtureData(T, data.point_index, data.points))
    for a in (problem.wT_s, problem.points, problem.point_index, problem.R0, problem.p, problem.x0):
        assert not a.flags.writeable
    with pytest.raises(ValueError):
        problem.wT_s[0, 0, 3] = 1.0
    before = problem.answer(solve(problem))
    T[:, :3, 3] += 5.0  # the caller's array changes; the problem does not
    assert np.abs(problem.wT_s[:, :3, 3] - data.wT_s[:, :3, 3]).max() == 0
    after = problem.answer(solve(problem))
    assert np.array_equal(before.X, after.X) and np.array_equal(before.sT_o, after.sT_o)
    ls = problem.as_least_squares()
    for a in (ls.q, ls.y, ls.w, ls.wT_s):
        assert not a.flags.writeable


def test_four_touch_root_only_solves_fixture_problems():
    with pytest.raises(MethodError, match="single_point_fixture"):
        solve(registry.example("open_chain_ls"), FourTouchRoot())


@pytest.mark.parametrize("name", ["single_point_fixture", "single_point_fixture_combined"])
def test_examples_solve_and_answer(name):
    problem = registry.example(name)
    sol = solve(problem)
    assert sol.success
    est = problem.answer(sol)
    assert est.solution is sol and np.all(np.isfinite(est.X)) and np.abs(est.sT_o[3] - [0, 0, 0, 1]).max() == 0


def test_more_touches_reduce_the_error():
    df = study.monte_carlo(10.0, 30, seed=3, ls_sizes=(4, 32))
    assert df["ls32_error"].mean() < 0.6 * df["ls4_error"].mean()
    assert df["ls4_error"].mean() < df["root_error"].mean()  # the proper SE(3) fit beats the report's frame


def test_combined_nlp_equals_truth_noise_free():
    case = study.simulate_combined(seed=0, n_rows=20, touches_per_point=2)
    est = study.solve_combined(case, sigma_pos=1e-3, sigma_touch=1e-3)
    assert est.solution.success
    assert np.abs(est.X - case["X"]).max() < 1e-8
    assert np.abs(est.sT_o - case["sT_o"]).max() < 1e-8
    from kinecal.problems import simulate

    Qh = simulate.random_configurations(case["chain"], 20, np.random.default_rng(5))
    err = study.tool_pose_errors(case["chain"], Qh, est.params, est.sT_o, case["p_true"], case["sT_o"])
    assert err["pos_rms_mm"] < 1e-8 * 1e3 and err["rot_rms_deg"] < np.degrees(1e-8)
    _, arm, e2 = study.solve_two_step(case, sigma_pos=1e-3, sigma_touch=1e-3)
    assert arm.success  # (the noise-free fixture fit ends at f ~ 1e-24 with Search_Direction_Becomes_Too_Small)
    assert np.abs(e2.X - case["X"]).max() < 1e-8 and np.abs(e2.sT_o - case["sT_o"]).max() < 1e-8


# ---------------------------------------------------------------------------------------------- bad input
def good():
    return study.report_touches(10.0), np.arange(4), study.fixture_points(10.0)


def test_bad_fixture_points():
    T, k, S = good()
    with pytest.raises(sp.FixtureError, match="collinear"):
        sp.FixtureData(T, k, np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [5, 0, 0.0]]))
    with pytest.raises(sp.FixtureError, match="S1 and S3 coincide"):
        sp.FixtureData(T, k, np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [10, 0, 0.0]]))
    with pytest.raises(sp.FixtureError, match="M x 3"):
        sp.FixtureData(T, k, np.zeros((4, 2)))
    assert issubclass(sp.FixtureError, DataError)


def test_too_few_touches_and_bad_indices():
    T, k, S = good()
    with pytest.raises(sp.FixtureError, match="3 touch\\(es\\): at least 4"):
        sp.FixtureData(T[:3], k[:3], S)
    with pytest.raises(sp.FixtureError, match="touch 2: point index 7"):
        sp.FixtureData(T, np.array([0, 1, 7, 3]), S)
    with pytest.raises(sp.FixtureError, match="S0, S1 were touched"):
        sp.FixtureData(T, np.array([0, 1, 0, 1]), S)
    with pytest.raises(sp.FixtureError, match="exactly four touches of four different"):
        root_solve(sp.FixtureData(np.concatenate([T, T[:1]]), np.array([0, 1, 2, 3, 0]), S))


def test_non_rigid_pose_names_the_touch():
    T, k, S = good()
    bad = T.copy()
    bad[2, :3, :3] *= 1.01
    with pytest.raises(sp.FixtureError, match="touch 2 .*S2.* not a rigid transform"):
        sp.FixtureData(bad, k, S)
    bad = T.copy()
    bad[1, :3, 0] *= -1  # a reflection
    with pytest.raises(sp.FixtureError, match="touch 1 .*det R"):
        sp.FixtureData(bad, k, S)
    bad = T.copy()
    bad[3, 0, 3] = np.nan
    with pytest.raises(sp.FixtureError, match="touch 3 .*NaN"):
        sp.FixtureData(bad, k, S)


def test_same_approach_orientation_everywhere_is_rejected():
    S = study.fixture_points(10.0)
    T = np.stack([study.touch_pose(study.X_TRUE, study.true_sT_o(), S[i % 4], (0.1, 0.2), 20.0) for i in range(8)])
    with pytest.raises(sp.FixtureError, match="different approach orientations"):
        sp.single_point_fixture(None, sp.FixtureData(T, np.arange(8) % 4, S))


def test_study_quick(tmp_path, same_on_processes):
    s = study.main(str(tmp_path), quick=True)
    same_on_processes(study.main, tmp_path, tmp_path / "processes")
    with open(os.path.join(tmp_path, "summary.json")) as fh:
        js = json.load(fh)
    assert "inches" in js["units"] and "unitless" in js["units"]
    for t in ("table1", "table2", "table3"):
        assert {"input_mean", "input_sd", "result_mean", "result_sd"} <= set(js[t])
        assert {"8_touches", "16_touches", "32_touches"} <= set(js[t]["least_squares"])
    assert os.path.exists(os.path.join(tmp_path, "single_point_design.png"))
    ls = s["table1"]["least_squares"]
    assert ls["32_touches"]["result_mean"] < ls["8_touches"]["result_mean"]
