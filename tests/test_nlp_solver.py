"""The general NLP back end: a constrained problem whose solution and multipliers are known in closed form."""
import casadi as ca
import numpy as np

from kinecal.problems import NlpSpec
from kinecal.solvers import NlpSolver


def test_equality_constrained_least_squares_and_multipliers():
    # min 0.5 |x - a|^2  s.t.  x0 + x1 + x2 = c: x = a - mu 1 with mu = (sum a - c)/3, multiplier lambda = mu
    x = ca.MX.sym("x", 3)
    p = ca.MX.sym("p", 4)
    f = ca.Function("f", [x, p], [0.5 * ca.sumsqr(x - p[:3])])
    g = ca.Function("g", [x, p], [ca.sum1(x) - p[3]])
    a, c = np.array([1.0, 2.0, 4.0]), 3.0
    spec = NlpSpec(problem="test", x_names=("a", "b", "c"), units=("m",) * 3, x0=np.zeros(3),
                   free=np.ones(3, bool), f=f, g=g, p=np.r_[a, c], lbg=np.zeros(1), ubg=np.zeros(1),
                   g_names=("sum",))
    res = NlpSolver(spec).solve(spec)
    mu = (a.sum() - c) / 3
    assert res.success and np.abs(res.x - (a - mu)).max() < 1e-9
    # Ipopt's sign convention: grad f + lam' grad g = 0, so lam = -mu... checked numerically from stationarity
    lam = res.multipliers["sum"]
    assert np.abs((res.x - a) + lam * np.ones(3)).max() < 1e-9
    # a fixed parameter stays where it is, the others re-solve
    res2 = NlpSolver(spec).solve(spec.with_free([True, True, False]))
    assert res2.x[2] == 0.0 and abs(res2.x[:2].sum() - c) < 1e-9
