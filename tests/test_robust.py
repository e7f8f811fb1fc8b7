"""Robust losses: the reweighting converges to a stationary point of sum rho(s_i); outliers are found."""
import numpy as np
import pytest

from kinecal.models import Chain, load_robot
from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
from kinecal.problems import LossError, parse_loss
from kinecal.solvers import GaussNewton, check_identifiability, residuals_and_jacobian, solve
from kinecal.solvers.robust import row_norms


def _case(rng, n_out=6):
    c0 = load_robot("ur5")
    chain = Chain(c0.skeleton, "placement", (1,), None, [0.05, 0.03, 0.1, 0, 0, 0], "ur5")
    Q = simulate.random_configurations(chain, 60, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    rows = simulate.measure(chain, Q, truth, "position", 2e-5, 0, rng)
    bad = rng.choice(60, n_out, replace=False)
    rows.y[bad] += 0.02
    spec = open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=2e-5))
    free, _, _ = check_identifiability(spec)
    return chain, spec.with_free(free), truth, set(bad.tolist())


@pytest.mark.parametrize("name", ["huber", "cauchy:3"])
def test_reweighting_reaches_a_stationary_point_of_the_robust_objective(name, rng):
    chain, spec, truth, bad = _case(rng)
    loss = parse_loss(name)
    res = solve(spec.with_loss(loss), GaussNewton(check=False, robust_tol=1e-10, robust_rounds=200))
    w = res.row_weights
    flagged = set(np.flatnonzero(w < 0.5).tolist())
    assert res.success and bad <= flagged and len(flagged - bad) <= 2  # a clean row past C sd now and then

    def objective(z):
        x = res.x.copy()
        x[res.free] = z
        r, _ = residuals_and_jacobian(spec, x)
        s = row_norms(r, spec.w)
        c = loss.constant(3)
        if loss.kind == "huber":
            return np.sum(np.where(s <= c, 0.5 * s ** 2, c * s - 0.5 * c ** 2))
        return np.sum(0.5 * c ** 2 * np.log1p((s / c) ** 2))

    z = res.x[res.free]
    h = 1e-7
    grad = np.array([(objective(z + h * e) - objective(z - h * e)) / (2 * h) for e in np.eye(len(z))])
    r, J = residuals_and_jacobian(spec, res.x)
    scale = np.abs(J[:, res.free]).sum(axis=0) * np.abs(r).max()  # gradient size of a unit mistake
    assert np.all(np.abs(grad) < 1e-5 * scale)


def test_l2_is_ruined_by_outliers_and_robust_losses_are_not(rng):
    chain, spec, truth, bad = _case(rng)
    Qt = simulate.random_configurations(chain, 100, rng)
    P = chain.points_many(Qt, truth)
    err = {}
    for name in ("l2", "huber", "cauchy", "trim:6"):
        res = solve(spec.with_loss(parse_loss(name)), GaussNewton(check=False))
        err[name] = np.sqrt(np.mean(np.sum((chain.points_many(Qt, res.x) - P) ** 2, axis=2)))
    assert err["l2"] > 1e-3  # millimetres off
    assert max(err["huber"], err["cauchy"], err["trim:6"]) < 5e-5  # at the noise level


@pytest.mark.parametrize("text,msg", [("huber:x", "must be a number"), ("cauchy:-1", "must be positive"),
                                      ("trim", "needs a row count"), ("tukey", "unknown loss 'tukey'")])
def test_bad_loss_names(text, msg):
    with pytest.raises(LossError, match=msg):
        parse_loss(text)


def test_robustness_study_quick(tmp_path, same_on_processes):
    from kinecal.studies import robustness

    s = robustness.main(str(tmp_path / "serial"), quick=True)
    same_on_processes(robustness.main, tmp_path / "serial", tmp_path / "processes")
    assert s["claims"]["huber"]["within_20pct"] and s["claims"]["cauchy"]["within_20pct"]
    assert not s["claims"]["l2"]["within_20pct"]


@pytest.mark.parametrize("name", ["l2", "huber", "cauchy", "trim:0.1"])
def test_lean_inner_fit_equals_the_full_solve_bit_for_bit(name, rng):
    """robust_gn_estimate (the cross-validation's inner fits: no problem copies, no Solution) returns the x, the
    success flag and the row weights of solve(GaussNewton(check=False, stats=False)) exactly, with a prior, from
    given row weights and from none."""
    from kinecal.solvers.methods import least_squares_backend
    from kinecal.solvers.robust import robust_gn_estimate

    chain, spec, truth, bad = _case(rng)
    problem = open_chain_ls(chain, simulate.measure(chain, spec.q, truth, "position", 2e-5, 0, rng),
                            OpenChainOptions(sigma_pos_m=2e-5, prior_sd_m=3e-3, prior_sd_rad=3e-3))
    for p in (spec, problem):
        p = p.with_loss(parse_loss(name))
        omega = None
        for _ in range(2):  # the second from the first fit's weights, as the nested prior choice does
            ref = solve(p, GaussNewton(check=False, stats=False, robust_tol=1e-2, omega0=omega))
            x, ok, w = robust_gn_estimate(least_squares_backend(p), p, 30, 1e-2, omega)
            assert ok == ref.success and np.array_equal(x, ref.x)
            assert (w is None and ref.row_weights is None) or np.array_equal(w, ref.row_weights)
            omega = w


def test_row_norms_skip_the_unmeasured_components():
    """|r_i| over the components with w != 0 only: an unmeasured component (w = 0, its residual NaN or anything)
    adds nothing; a weight of exactly 1 is a measured component like any other."""
    r = np.array([[3.0, 4.0, np.nan], [1.0, 2.0, 2.0], [5.0, 7.0, 0.0]])
    w = np.array([[1.0, 1.0, 0.0], [1.0, 2.0, 0.5], [1.0, 0.0, 0.0]])
    assert np.array_equal(row_norms(r, w), [5.0, 3.0, 5.0])


def test_solve_robust_defaults_are_the_methods_defaults(rng):
    """solve_robust(backend, problem) with its defaults (final solve by Ipopt, 30 rounds, weight change 1e-3) is
    solve(problem): the same weights and estimate."""
    from kinecal.solvers.methods import least_squares_backend
    from kinecal.solvers.robust import solve_robust

    chain, spec, truth, bad = _case(rng)
    p = spec.with_loss(parse_loss("cauchy"))
    ref = solve(p)
    got = solve_robust(least_squares_backend(p), p)
    assert got.method == ref.method == "ipopt-gn" and got.success and got.covariance is not None
    assert np.array_equal(got.row_weights, ref.row_weights) and np.array_equal(got.x, ref.x)
    gn = solve_robust(least_squares_backend(p), p, "gn")  # with statistics unless told otherwise
    assert gn.method == "gn" and gn.covariance is not None and np.isfinite(gn.std_errors[gn.free]).all()


def test_the_final_solve_is_by_the_requested_back_end_with_its_options_and_statistics(rng):
    """The reweighting rounds run Gauss-Newton without statistics; the last solve is by the method asked for, with
    its Ipopt options, and with statistics unless stats=False."""
    chain, spec, truth, bad = _case(rng)
    p = spec.with_loss(parse_loss("huber"))
    full = solve(p)
    lean = solve(p, stats=False)
    gn = solve(p, GaussNewton())
    held = solve(p, ipopt_options={"ipopt.max_iter": 0, "ipopt.tol": 1e-30, "ipopt.acceptable_iter": 0})
    assert full.method == lean.method == held.method == "ipopt-gn" and gn.method == "gn"
    assert full.covariance is not None and gn.covariance is not None and lean.covariance is None
    assert np.abs(lean.x - full.x).max() < 1e-9 and np.array_equal(lean.row_weights, full.row_weights)
    # Ipopt held to zero iterations from the last round's estimate: it stops at once, at the minimum
    assert held.success and held.status.startswith("Maximum_Iterations_Exceeded (at the minimum")
    assert np.abs(held.x - full.x).max() < 1e-9


def test_a_failed_first_reweighted_solve_falls_back_to_least_squares_and_says_so(rng):
    """solve_robust on a back end whose Gauss-Newton solves fail (a wrapper around the real one): the result is
    the plain least-squares fit by the requested back end, with weights 1 and a 'robust_abandoned' notice that
    names the loss and the failed status; never a silent fall-back."""
    from dataclasses import replace

    from kinecal.solvers.methods import least_squares_backend
    from kinecal.solvers.robust import solve_robust

    chain, spec, truth, bad = _case(rng)
    real = least_squares_backend(spec)

    class GnFails:
        def solve(self, problem, backend="ipopt", **kw):
            sol = real.solve(problem, backend=backend, **kw)
            return replace(sol, success=False, status="made to fail") if backend == "gn" else sol

        def residuals(self, problem, x=None):
            return real.residuals(problem, x)

    p = spec.with_loss(parse_loss("huber"))
    got = solve_robust(GnFails(), p, "ipopt", check=False)
    plain = solve(spec, check=False)
    assert got.success and np.array_equal(got.x, plain.x) and np.array_equal(got.row_weights, np.ones(len(spec.q)))
    assert got.notices[-1].kind == "robust_abandoned"
    assert got.notices[-1].message == ("robust loss huber abandoned: its first reweighted solve failed (made to "
                                       "fail); this is the plain least-squares fit")


def test_trim_drops_the_largest_rows_a_fraction_or_a_count_and_refuses_to_drop_all_but_one():
    """reweighted for trim:c: the round(c N) (c < 1) or c (c >= 1) rows with the largest norms get weight 0; dropping
    N - 1 or more of N rows is refused, naming the loss and the counts."""
    from kinecal.solvers.robust import reweighted

    s = np.array([0.5, 9.0, 1.0, 7.0, 3.0])
    w0 = np.ones((5, 3))
    assert np.array_equal(reweighted(parse_loss("trim:1"), s, w0), [1, 0, 1, 1, 1])
    assert np.array_equal(reweighted(parse_loss("trim:3"), s, w0), [1, 0, 1, 0, 0])  # N - 2: allowed
    assert np.array_equal(reweighted(parse_loss("trim:0.4"), s, w0), [1, 0, 1, 0, 1])  # round(0.4 * 5) = 2
    with pytest.raises(LossError, match=r"^trim:4 would drop 4 of 5 rows$"):
        reweighted(parse_loss("trim:4"), s, w0)
    with pytest.raises(LossError, match=r"^trim:0.9 would drop 4 of 5 rows$"):
        reweighted(parse_loss("trim:0.9"), s, w0)


def test_the_robust_fit_keeps_the_first_solve_s_notices_then_adds_the_last_solve_s_new_ones(rng):
    """A back end wrapper that tags each solve's notices with the back end used: the result carries the first
    (identifiability) solve's notices once, then those of the final solve that are new."""
    from dataclasses import replace

    from kinecal.solvers.methods import least_squares_backend
    from kinecal.solvers.robust import solve_robust
    from kinecal.solvers.solution import Notice

    chain, spec, truth, bad = _case(rng)
    real = least_squares_backend(spec)

    class Tagged:
        def solve(self, problem, backend="ipopt", **kw):
            sol = real.solve(problem, backend=backend, **kw)
            return replace(sol, notices=sol.notices + (Notice(f"from_{backend}", backend),))

        def residuals(self, problem, x=None):
            return real.residuals(problem, x)

    got = solve_robust(Tagged(), spec.with_loss(parse_loss("huber")), "ipopt", check=True)
    assert [n.kind for n in got.notices] == ["from_gn", "from_ipopt"]


def test_the_lean_robust_estimate_defaults_are_the_methods_defaults(rng):
    """robust_gn_estimate(backend, problem) with its defaults (30 rounds, weight change 1e-3) is
    solve(GaussNewton(check=False, stats=False)) with the methods' defaults, bit for bit."""
    from kinecal.solvers.methods import least_squares_backend
    from kinecal.solvers.robust import robust_gn_estimate

    chain, spec, truth, bad = _case(rng)
    p = spec.with_loss(parse_loss("cauchy"))
    ref = solve(p, GaussNewton(check=False, stats=False))
    x, ok, w = robust_gn_estimate(least_squares_backend(p), p)
    assert ok and np.array_equal(x, ref.x) and np.array_equal(w, ref.row_weights)


def test_the_lean_robust_estimate_falls_back_to_least_squares_as_solve_robust_does(rng):
    """robust_gn_estimate when its first reweighted fit fails (a wrapper back end): the plain least-squares
    estimate, success as that fit's, weights 1; two fits in all."""
    from kinecal.solvers.methods import least_squares_backend
    from kinecal.solvers.robust import robust_gn_estimate

    chain, spec, truth, bad = _case(rng)
    real = least_squares_backend(spec)
    calls = []

    class FirstFails:
        def gn_estimate(self, problem, w, x0, free, prior):
            x, ok = real.gn_estimate(problem, w, x0, free, prior)
            calls.append(ok)
            return (x, False) if len(calls) == 1 else (x, ok)

        def residuals(self, problem, x=None):
            return real.residuals(problem, x)

    x, ok, w = robust_gn_estimate(FirstFails(), spec.with_loss(parse_loss("huber")))
    plain = solve(spec, GaussNewton(check=False, stats=False))
    assert ok is True and np.array_equal(x, plain.x) and np.array_equal(w, np.ones(len(spec.q)))
    assert len(calls) == 2
