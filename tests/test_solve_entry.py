"""solvers/solve.py, the one entry ``solve(problem, method=None, **options)``: the method names reach the back ends
they document (told by the label each back end writes into its Solution, and by a closed-form NLP), options replace
a method's fields, the refusals name what is wrong, and residuals_and_jacobian's Jacobian against central
differences of its residuals. Written for the mutants mutmut left alive with a narrow runner (tests/MUTANTS.md)."""
import casadi as ca
import numpy as np
import pytest

from kinecal.problems import NlpProblem, example
from kinecal.solvers import (GaussNewton, Ipopt, IpoptGaussNewton, MethodError, check_identifiability,
                             residuals_and_jacobian, solve)
from kinecal.solvers.solve import default_method, method_named


@pytest.fixture(scope="module")
def ls():
    """The small UR5 example (30 noisy 6D poses) on its identifiable parameters, and the full problem."""
    problem = example("open_chain_ls")
    free, _, _ = check_identifiability(problem)
    return problem.with_free(free), problem


def _nlp(cls=NlpProblem):
    """min 0.5 |x - a|^2 s.t. x0 + x1 + x2 = c: x = a - (sum a - c)/3 (closed form)."""
    x, p = ca.MX.sym("x", 3), ca.MX.sym("p", 4)
    f = ca.Function("f", [x, p], [0.5 * ca.sumsqr(x - p[:3])])
    g = ca.Function("g", [x, p], [ca.sum1(x) - p[3]])
    a, c = np.array([1.0, 2.0, 4.0]), 3.0
    return cls(name="entry", x_names=("a", "b", "c"), units=("m",) * 3, x0=np.zeros(3), free=np.ones(3, bool), f=f,
               g=g, p=np.r_[a, c], lbg=np.zeros(1), ubg=np.zeros(1), g_names=("sum",)), a - (a.sum() - c) / 3


# the label each back end writes into its Solution (not read from solve.py's table)
LABELS = {"ipopt": "ipopt-gn", "ipopt-gn": "ipopt-gn", "scipy": "scipy-lm", "scipy-lm": "scipy-lm", "gn": "gn",
          "ipopt-exact": "ipopt"}


@pytest.mark.parametrize("name", sorted(LABELS))
def test_each_method_name_reaches_its_back_end_and_the_same_estimate(ls, name):
    problem, _ = ls
    ref = solve(problem)  # the default of a least-squares problem: Ipopt with the Gauss-Newton Hessian
    assert ref.method == "ipopt-gn"
    sol = solve(problem, name)
    assert sol.success and sol.method == LABELS[name], (name, sol.method, sol.status)
    # one minimum (identifiable free set): the back ends agree far below the standard errors (~5e-6)
    assert np.abs(sol.x - ref.x).max() < 1e-9


def test_ipopt_by_name_is_the_problem_shapes_ipopt():
    nlp, x = _nlp()
    sol = solve(nlp, "ipopt")
    assert sol.method == "ipopt" and sol.success and np.abs(sol.x - x).max() < 1e-9
    assert type(method_named("ipopt", nlp)) is Ipopt
    assert type(method_named("ipopt")) is IpoptGaussNewton  # no problem given: the least-squares default


def test_an_unknown_method_name_is_refused_with_the_names_that_exist(ls):
    with pytest.raises(MethodError) as e:
        solve(ls[0], "lbfgs")
    assert str(e.value) == "unknown method 'lbfgs'; use ipopt, ipopt-gn, scipy, scipy-lm, gn, ipopt-exact"
    assert e.value.__cause__ is None and e.value.__suppress_context__  # no KeyError chained onto the message


def test_options_replace_the_methods_fields(ls):
    problem, full = ls
    lean = solve(problem, "gn", stats=False)
    assert lean.method == "gn" and lean.covariance is None  # stats off: no covariance
    assert solve(problem, "gn").covariance is not None
    # check=False on the full problem: nothing fixed (its unidentifiable columns stay free), unlike the default
    assert solve(full, GaussNewton(), check=False, stats=False).free.all()
    assert not solve(full, GaussNewton(), stats=False).free.all()


def test_an_unknown_option_is_refused_naming_it_and_the_methods_options(ls):
    with pytest.raises(MethodError) as e:
        solve(ls[0], "gn", stats=False, bogus=1, nope=2)
    msg = str(e.value)
    head, _, tail = msg.partition("; its options: ")
    assert head == "GaussNewton has no option(s) bogus, nope"  # the valid stats=False is not among them
    assert {"check", "stats", "rank_tol", "ipopt_options"} <= set(tail.split(", "))
    assert e.value.__cause__ is None and e.value.__suppress_context__


def test_default_method_refusals_and_the_problems_hint():
    with pytest.raises(MethodError) as e:
        solve("open_chain_ls")
    assert str(e.value) == "solve: str is not a problem (LeastSquaresProblem or NlpProblem)"

    class Named(NlpProblem):
        def default_method(self):
            return "annealing"

    class NoHint(NlpProblem):
        def default_method(self):
            return None

    class NotCallable(NlpProblem):
        default_method = "multistart"  # not a method: ignored

    with pytest.raises(MethodError) as e:
        default_method(_nlp(Named)[0])
    assert str(e.value) == "solve: Named names the default method 'annealing'; known: multistart"
    for cls in (NoHint, NotCallable):
        p, x = _nlp(cls)
        assert type(default_method(p)) is Ipopt
        sol = solve(p)
        assert sol.success and sol.method == "ipopt" and np.abs(sol.x - x).max() < 1e-9


def test_residuals_and_jacobian_against_central_differences(ls):
    problem, _ = ls
    r0, J0 = residuals_and_jacobian(problem)
    r, J = residuals_and_jacobian(problem, problem.x0)
    assert np.array_equal(r0, r) and np.array_equal(J0, J)  # the default point is the problem's x0
    x = problem.x0 + 1e-3 * np.sin(np.arange(problem.x0.size))  # away from the start: the Jacobian moves
    r, J = residuals_and_jacobian(problem, x)
    assert not np.allclose(r, r0)
    h = 1e-6
    res = lambda z: residuals_and_jacobian(problem, z)[0].reshape(-1)  # noqa: E731
    fd = np.column_stack([(res(x + h * e) - res(x - h * e)) / (2 * h) for e in np.eye(x.size)])
    # central differences: error O(h^2 |r'''|) and rounding |r| eps / h; 1e-6 of |J| covers both
    assert J.shape == (r.size, x.size) and np.abs(J - fd).max() < 1e-6 * np.abs(J).max()


def test_check_identifiability_passes_its_tolerance_on(ls):
    _, full = ls
    free, ident, _ = check_identifiability(full)
    loose, ident_loose, _ = check_identifiability(full, tol=0.5)  # singular values below half the largest dropped
    assert ident_loose.rank < ident.rank and loose.sum() < free.sum()
