"""The general NLP method, Ipopt(): a constrained problem whose solution and multipliers are known in closed form,
and Ipopt with the exact Hessian on a least-squares problem against the Gauss-Newton default."""
import casadi as ca
import numpy as np

from kinecal.problems import NlpProblem, example
from kinecal.solvers import Ipopt, IpoptGaussNewton, check_identifiability, solve


def test_equality_constrained_least_squares_and_multipliers():
    # min 0.5 |x - a|^2  s.t.  x0 + x1 + x2 = c: x = a - mu 1 with mu = (sum a - c)/3, multiplier lambda = mu
    x = ca.MX.sym("x", 3)
    p = ca.MX.sym("p", 4)
    f = ca.Function("f", [x, p], [0.5 * ca.sumsqr(x - p[:3])])
    g = ca.Function("g", [x, p], [ca.sum1(x) - p[3]])
    a, c = np.array([1.0, 2.0, 4.0]), 3.0
    problem = NlpProblem(name="test", x_names=("a", "b", "c"), units=("m",) * 3, x0=np.zeros(3),
                         free=np.ones(3, bool), f=f, g=g, p=np.r_[a, c], lbg=np.zeros(1), ubg=np.zeros(1),
                         g_names=("sum",))
    res = solve(problem, Ipopt())
    mu = (a.sum() - c) / 3
    assert res.success and np.abs(res.x - (a - mu)).max() < 1e-9
    assert res.method == "ipopt" and res.constraint_violation < 1e-9
    assert abs(res.value("c") - (a[2] - mu)) < 1e-9
    # Ipopt's sign convention: grad f + lam' grad g = 0, so lam = -mu... checked numerically from stationarity
    lam = res.multiplier("sum")
    assert np.abs((res.x - a) + lam * np.ones(3)).max() < 1e-9
    # a fixed parameter stays where it is, the others re-solve
    res2 = solve(problem.with_free([True, True, False]), Ipopt())
    assert res2.x[2] == 0.0 and abs(res2.x[:2].sum() - c) < 1e-9
    # new data p through the same built solver: the new closed-form answer
    a3 = np.array([-1.0, 0.5, 2.0])
    res3 = solve(problem.with_p(np.r_[a3, c]))  # Ipopt() is the default of an NlpProblem
    assert res3.success and np.abs(res3.x - (a3 - (a3.sum() - c) / 3)).max() < 1e-9


def test_exact_hessian_ipopt_on_a_least_squares_problem_agrees_with_gauss_newton():
    """The small UR5 example (30 noisy 6D poses, placement model) on its identifiable parameters: Ipopt on
    0.5 sum |r|^2 with the exact Hessian (solvers.methods.as_nlp) lands on the estimate of the default Ipopt with
    the Gauss-Newton Hessian J'J."""
    problem = example("open_chain_ls")
    free, ident, _ = check_identifiability(problem)
    problem = problem.with_free(free)
    gn = solve(problem, IpoptGaussNewton(), check=False)
    exact = solve(problem, Ipopt())
    assert gn.success and exact.success, (gn.status, exact.status)
    assert exact.method == "ipopt" and gn.method == "ipopt-gn"
    assert np.array_equal(exact.free, gn.free) and int(free.sum()) == ident.rank
    # the same stationary point to rounding (the standard errors are ~5e-6 m or rad; measured gap ~5e-15)
    assert np.abs(exact.x - gn.x).max() < 1e-11
    assert abs(exact.objective - gn.objective) <= 1e-10 * gn.objective
