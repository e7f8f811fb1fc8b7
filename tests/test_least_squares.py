"""solvers/least_squares.py's Solution fields against formulas computed here from the measurement model by finite
differences (not the solver's Jacobian): objective, stationarity, noise variance, covariance, per-component RMS;
the three back ends on one problem; the facts a Solution states (method, status, times). Written for the mutants
mutmut left alive with a narrow runner (tests/MUTANTS.md)."""
import numpy as np
import pytest

from kinecal.models import load_robot
from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
from kinecal.solvers import GaussNewton, IdentifiabilityError, IpoptGaussNewton, ScipyLM, solve

SIG = 1e-4


@pytest.fixture(scope="module")
def case():
    """UR5 position data (25 poses, 0.1 mm noise); the parameters the data cannot see fixed, so that the prior
    (2 mm / 2 mrad on the joints, none on the frames) and the plain problem share one free set."""
    rng = np.random.default_rng(31)
    chain = load_robot("ur5")
    Q = simulate.random_configurations(chain, 25, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, 1e-3, rng)
    rows = simulate.measure(chain, Q, truth, "position", SIG, 0, rng)
    plain = solve(open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=SIG)))
    free = [n for n, f in zip(plain.names, plain.free) if f]
    return chain, Q, rows, free


def _model(chain, Q, x):
    return chain.points_many(Q, x).reshape(-1)


def _jacobian(chain, Q, x, cols, h=1e-6):
    return np.column_stack([(_model(chain, Q, x + h * e) - _model(chain, Q, x - h * e)) / (2 * h)
                            for e in np.eye(len(x))[cols]])


@pytest.mark.parametrize("prior", [None, 2e-3])
def test_objective_stationarity_noise_and_covariance_from_the_model(case, prior):
    chain, Q, rows, free = case
    opts = OpenChainOptions(free=free, sigma_pos_m=SIG, prior_sd_m=prior, prior_sd_rad=prior)
    problem = open_chain_ls(chain, rows, opts)
    sol = solve(problem)
    fr = sol.free
    r = (_model(chain, Q, sol.x) - rows.y[:, :3].reshape(-1)) / SIG  # weighted residuals
    sd = problem.prior_sd if prior else np.full(len(sol.x), np.inf)
    prec = np.where(np.isfinite(sd), 1 / sd ** 2, 0.0)
    assert prior is None or (prec[fr] > 0).sum() < fr.sum()  # frames free of the prior: two kinds of parameter
    d = sol.x - problem.x0 if prior else 0 * sol.x  # prior mean: the nominal start
    # objective: the sum of squares and the prior's quadratic form, halved
    assert sol.objective == pytest.approx(0.5 * r @ r + 0.5 * np.sum(prec * d ** 2), rel=1e-6)
    # stationarity of the MAP / least-squares estimate: J'r + P (x - mu) = 0 on the free parameters
    J = _jacobian(chain, Q, sol.x, np.flatnonzero(fr)) / SIG
    g = J.T @ r + (prec * d)[fr]
    # (to the finite-difference and solver tolerance: 1e-7 of |J| |r|, the size of either term away from the optimum)
    assert np.abs(g).max() < 1e-7 * np.linalg.norm(J, 2) * np.linalg.norm(r)
    H = J.T @ J + np.diag(prec[fr])
    m, n = r.size, int(fr.sum())
    if prior is None:  # the noise variance (in units of sigma^2) from the residuals, and sigma2 (J'J)^-1
        assert sol.sigma2 == pytest.approx(r @ r / (m - n), rel=1e-6)
        cov = sol.sigma2 * np.linalg.inv(H)
    else:  # the posterior: the stated sigma is the noise, no rescaling
        cov = np.linalg.inv(H)
    dd = np.sqrt(np.diag(cov))
    assert np.abs((sol.covariance - cov) / np.outer(dd, dd)).max() < 1e-5
    assert np.abs(sol.std_errors[fr] / dd - 1).max() < 1e-5 and np.all(np.isnan(sol.std_errors[~fr]))
    # per-component RMS of the weighted residuals
    R = r.reshape(-1, 3)
    for k, name in enumerate(problem.residual_names[:3]):
        assert sol.residual_rms[name] == pytest.approx(np.sqrt(np.mean(R[:, k] ** 2)), rel=1e-6)
    assert sol.fixed_by_diagnostic == ()  # nothing left unidentifiable in this free set


@pytest.mark.parametrize("prior", [None, 2e-3])
def test_three_back_ends_land_on_one_estimate_and_say_who_they_are(case, prior):
    chain, Q, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG, prior_sd_m=prior,
                                                          prior_sd_rad=prior))
    sols = {m.__class__.__name__: solve(problem, m) for m in (IpoptGaussNewton(), ScipyLM(), GaussNewton())}
    ref = sols["IpoptGaussNewton"]
    for name, s in sols.items():
        assert s.success, (name, s.status)
        assert np.abs(s.x - ref.x).max() < 1e-10 * (1 + np.abs(ref.x).max()), name
        assert s.objective == pytest.approx(ref.objective, rel=1e-9)
        assert 0 <= s.solve_s < 60 and 0 <= s.build_s < 600 and 1 <= s.iterations < 50, name
    assert [s.method for s in sols.values()] == ["ipopt-gn", "scipy-lm", "gn"]
    assert sols["GaussNewton"].status == "converged" and sols["IpoptGaussNewton"].status in ("Solve_Succeeded",
                                                                                  "Solved_To_Acceptable_Level")


def test_nothing_to_estimate_is_a_successful_solve_at_the_start(case):
    chain, Q, rows, free = case
    sol = solve(open_chain_ls(chain, rows, OpenChainOptions(free="", sigma_pos_m=SIG)))
    assert sol.success and sol.status == "nothing to estimate" and sol.iterations == 0
    assert not sol.free.any() and np.array_equal(sol.x, sol.x0)


def test_the_plain_gauss_newton_loop_stops_on_its_iteration_limit(case):
    """From far away (10 cm / 0.1 rad off) three iterations cannot converge: not a success, status max_iter."""
    from kinecal.solvers.least_squares import _gauss_newton, _Problem
    from kinecal.solvers.methods import least_squares_backend

    chain, Q, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG))
    backend = least_squares_backend(problem)
    backend._load(problem)
    prob = _Problem(backend.evaluator, problem, problem.free)
    z0 = np.asarray(problem.x0, float)[problem.free] + 0.1
    z, status, it, ok = _gauss_newton(prob, z0, max_iter=3)
    assert (status, it, ok) == ("max_iter", 3, False)
    z, status, it, ok = _gauss_newton(prob, z0)
    assert ok and status == "converged" and it < 100
    assert np.abs(z - solve(problem).x[problem.free]).max() < 1e-9


@pytest.mark.parametrize("method", ["ipopt", "scipy", "gn"])
def test_the_prior_is_centred_on_its_mean_with_nonzero_nominal_values(method):
    """A DH model's nominal lengths are not zero (placement errors are): the MAP estimate is stationary for
    J'r + P (x - mu) with mu the nominal values, and its objective holds 0.5 (x - mu)' P (x - mu); by each back end
    (scipy's takes the prior as extra residual rows sqrt(P) (x - mu), the others as terms of f, g and H)."""
    rng = np.random.default_rng(32)
    chain = load_robot("ur5", model="dh")
    Q = simulate.random_configurations(chain, 25, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, 1e-3, rng)
    rows = simulate.measure(chain, Q, truth, "position", SIG, 0, rng)
    problem = open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=SIG, prior_sd_m=2e-3, prior_sd_rad=2e-3,
                                                          prior_frames=True))
    sol = solve(problem, {"ipopt": IpoptGaussNewton, "scipy": ScipyLM, "gn": GaussNewton}[method]())
    assert sol.success
    fr = sol.free
    mu = chain.params.nominal
    assert np.abs(mu[fr & np.isfinite(problem.prior_sd)]).max() > 0.05  # link lengths of 0.1-0.4 m
    prec = np.where(np.isfinite(problem.prior_sd), 1 / problem.prior_sd ** 2, 0.0)
    r = (_model(chain, Q, sol.x) - rows.y[:, :3].reshape(-1)) / SIG
    d = sol.x - mu
    assert sol.objective == pytest.approx(0.5 * r @ r + 0.5 * np.sum(prec * d ** 2), rel=1e-6)
    J = _jacobian(chain, Q, sol.x, np.flatnonzero(fr)) / SIG
    g = J.T @ r + (prec * d)[fr]
    assert np.abs(g).max() < 1e-7 * np.linalg.norm(J, 2) * np.linalg.norm(r)


# -- the branches of check_identifiability and _result (tests/MUTANTS.md: survivors of the first mutmut run) ------

def _fd_rank(chain, Q, x, cols, h=1e-6, tol=1e-6):
    """Rank of the finite-difference Jacobian of the model on `cols`, columns scaled to unit norm (the rank test's
    scaling), with a tolerance far above the difference error (1e-10 relative) and far below a real direction."""
    J = _jacobian(chain, Q, x, cols, h)
    norms = np.linalg.norm(J, axis=0)
    s = np.linalg.svd(J / np.where(norms > 0, norms, 1.0), compute_uv=False)
    return int(np.sum(s > tol * s[0]))


def test_the_parameters_the_data_cannot_see_are_fixed_at_their_start_and_named(case):
    """Every parameter free, no prior: the check fixes a set whose removal leaves a Jacobian of full rank, of the
    size the finite-difference rank says, names them in fixed_by_diagnostic and in one notice, and keeps them at x0."""
    chain, Q, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=SIG))
    sol = solve(problem)
    asked = problem.free
    fixed = [n for n, a, f in zip(sol.names, asked, sol.free) if a and not f]
    assert fixed and sol.fixed_by_diagnostic == tuple(sol.unidentifiable) and set(fixed) == set(sol.unidentifiable)
    x0 = problem.x0
    rank = _fd_rank(chain, Q, x0, np.flatnonzero(asked))
    assert sol.free.sum() == rank == sol.rank < asked.sum()
    assert _fd_rank(chain, Q, x0, np.flatnonzero(sol.free)) == sol.free.sum()  # what is left is identifiable
    assert np.array_equal(sol.x[~sol.free], x0[~sol.free])
    (note,) = [n for n in sol.notices if n.kind == "fixed_unidentifiable"]
    assert tuple(p.name for p in note.parameters) == sol.unidentifiable
    for p in note.parameters:  # unobserved: a zero column; else confounded with some parameter left free
        column = _jacobian(chain, Q, x0, [problem.index(p.name)])
        if p.reason == "unobserved":
            assert np.abs(column).max() < 1e-12, p.name
        else:
            assert p.reason == "confounded" and np.abs(column).max() > 1e-3, p.name
            assert 1 <= len(p.confounded_with) <= 3 and all(sol.free[problem.index(c)] for c in p.confounded_with)
    assert {p.reason for p in note.parameters} == {"unobserved", "confounded"}
    assert note.message == (f"{len(fixed)} parameter(s) not identifiable from these data, fixed at their initial "
                            f"values: {'; '.join(map(str, note.parameters))}")


def test_a_parameter_the_data_do_not_touch_is_unobserved_and_without_check_the_hessian_is_singular(case):
    """tool.rx moves no marker of position data (a point at the tool origin): its Jacobian column is exactly zero.
    With the check it is fixed as 'unobserved'; without, J'J is singular: the fit succeeds on the rest, with a
    'singular_hessian' notice and no standard errors."""
    chain, Q, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG)).with_free(free + ["tool.rx"])
    assert not np.any(_jacobian(chain, Q, problem.x0, [problem.index("tool.rx")]))
    sol = solve(problem)
    assert sol.fixed_by_diagnostic == ("tool.rx",) and not sol.free[problem.index("tool.rx")]
    (note,) = sol.notices
    assert note.kind == "fixed_unidentifiable" and note.parameters[0].reason == "unobserved"
    assert "tool.rx (not seen by the data)" in note.message
    raw = solve(problem, GaussNewton(check=False))
    ref = solve(problem.with_free(free), GaussNewton())
    assert raw.success and raw.free[problem.index("tool.rx")]
    assert np.abs(raw.x - ref.x).max() < 1e-10  # the zero direction never moves
    assert [n.kind for n in raw.notices] == ["singular_hessian"]
    assert raw.notices[0].message == "the Hessian is singular at the solution: no standard errors"
    assert raw.covariance is None and np.all(np.isnan(raw.std_errors))
    assert raw.fixed_by_diagnostic == () and raw.rank == raw.free.sum()  # no check: no verdict
    assert raw.sigma2 == pytest.approx(ref.sigma2 * (rows.y.shape[0] * 3 - len(free)) /
                                       (rows.y.shape[0] * 3 - len(free) - 1), rel=1e-8)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the overflow is the point
@pytest.mark.parametrize("stats", [True, False])
@pytest.mark.parametrize("start", [np.nan, 1e200])
def test_a_non_finite_estimate_is_a_failure_that_says_so(case, stats, start):
    """A start with a NaN (x not finite: the loop finds no descent) or a base 1e200 m away (x finite, the objective
    overflows: inf <= inf lets the plain loop stop as 'converged'): a failure, whose status says why."""
    chain, Q, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG))
    x0 = np.array(problem.x0)
    x0[problem.index("base.x")] = start
    sol = solve(problem.with_x0(x0), GaussNewton(check=False, stats=stats))
    assert not sol.success and sol.status == ("no descent" if np.isnan(start) else "converged") + \
        " (non-finite estimate)"


def test_a_prior_on_fixed_parameters_only_is_no_prior(case):
    """The prior covers the joints, only the frames are free: the fit is the plain least squares, its covariance
    sigma^2 (J'J)^-1 scaled by the residuals (a covariance 'as posterior' would skip the scaling)."""
    chain, Q, rows, free = case
    frames = [n for n in free if n.startswith(("base.", "tool."))]
    plain = solve(open_chain_ls(chain, rows, OpenChainOptions(free=frames, sigma_pos_m=SIG)))
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=frames, sigma_pos_m=SIG, prior_sd_m=2e-3,
                                                          prior_sd_rad=2e-3))
    assert np.isfinite(problem.prior_sd).any() and not problem.has_prior
    sol = solve(problem)
    assert abs(sol.sigma2 - 1) > 0.05  # a scaling that matters
    assert np.abs(sol.x - plain.x).max() < 1e-12 and sol.sigma2 == pytest.approx(plain.sigma2, rel=1e-10)
    assert np.allclose(sol.covariance, plain.covariance, rtol=1e-8, atol=0)


def test_a_wide_prior_is_still_a_posterior(case):
    """A prior of sd 10 m / 10 rad (precision 0.01 < 1) on the joints: the covariance is (J'J + P)^-1, not
    rescaled by sigma^2, whatever the size of the precision."""
    chain, Q, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG, prior_sd_m=10.0,
                                                          prior_sd_rad=10.0))
    sol = solve(problem)
    fr = sol.free
    prec = np.where(np.isfinite(problem.prior_sd), problem.prior_sd ** -2.0, 0.0)
    assert 0 < prec[fr].max() < 1
    J = _jacobian(chain, Q, sol.x, np.flatnonzero(fr)) / SIG
    cov = np.linalg.inv(J.T @ J + np.diag(prec[fr]))
    dd = np.sqrt(np.diag(cov))
    assert abs(sol.sigma2 - 1) > 0.05
    assert np.abs((sol.covariance - cov) / np.outer(dd, dd)).max() < 1e-5


def test_with_a_prior_an_unidentifiable_parameter_without_one_is_an_error_or_fixed_on_request(case):
    """One pose (3 components), the joints under a 2 mm / 2 mrad prior and the base and tool-position
    parameters without one: the data cannot determine everything. Some frame parameter is then named in the error;
    with fix_unprior it is fixed (notice 'fixed_unidentifiable'), and the joints the data miss are 'prior_only'."""
    chain, Q, rows, free = case
    full = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG, prior_sd_m=2e-3,
                                                       prior_sd_rad=2e-3))
    few = full.with_rows(q=full.q[:1], y=full.y[:1], w=full.w[:1])
    unprior = {n for n in free if not np.isfinite(few.prior_sd[few.index(n)])}
    assert unprior and len(unprior) > 3  # more frame parameters than one pose's 3 components
    with pytest.raises(IdentifiabilityError, match="not identifiable from these data and without a prior: ") as e:
        solve(few)
    text = str(e.value)
    assert text.startswith("not identifiable from these data and without a prior: ")
    assert text.endswith("; fix them (--fix) or widen the prior to them")
    named = set(text.split(": ")[1].split(";")[0].split(", "))
    assert named and named <= unprior
    sol = solve(few, fix_unprior=True)
    kinds = {n.kind: n for n in sol.notices}
    assert set(kinds) == {"fixed_unidentifiable", "prior_only"}
    fixed = {p.name for p in kinds["fixed_unidentifiable"].parameters}
    held = {p.name for p in kinds["prior_only"].parameters}
    assert fixed == named and not (held & unprior) and held
    assert kinds["fixed_unidentifiable"].message == (
        f"{len(fixed)} parameter(s) without a prior not identifiable from these data, fixed at their initial "
        f"values: {'; '.join(map(str, kinds['fixed_unidentifiable'].parameters))}")
    assert kinds["prior_only"].message == (
        f"{len(held)} parameter(s) set by their prior alone (the data do not determine them): "
        f"{'; '.join(map(str, kinds['prior_only'].parameters))}")
    assert set(sol.fixed_by_diagnostic) == fixed and not any(sol.free[few.index(n)] for n in fixed)
    assert all(sol.free[few.index(n)] for n in held) and fixed | held == set(sol.unidentifiable)
    assert sol.success and np.array_equal(sol.x[~sol.free], few.x0[~sol.free])


def test_the_gauss_newton_decrement_decides_at_the_minimum():
    """_at_minimum: g' H^-1 g / 2 <= 1e-10 f, in closed form for H = diag(1, 4)."""
    from kinecal.solvers.least_squares import _at_minimum

    H = np.diag([1.0, 4.0])
    assert _at_minimum(1.0, np.array([1e-5, 0.0]), H)  # 5e-11
    assert not _at_minimum(1.0, np.array([2e-5, 0.0]), H)  # 2e-10
    assert _at_minimum(1.0, np.array([0.0, 2.8e-5]), H)  # 9.8e-11 (the 4 divides)
    assert not _at_minimum(1.0, np.array([0.0, 2.9e-5]), H)  # 1.05e-10
    assert _at_minimum(0.0, np.zeros(2), H) and not _at_minimum(1.0, np.array([np.nan, 0.0]), H)
    assert _at_minimum(100.0, np.array([1e-4, 0.0]), H)  # 5e-9 <= 1e-8: relative to f
    assert not _at_minimum(100.0, np.array([2e-4, 0.0]), H)  # 2e-8
    # a Hessian with a NaN: the least-squares solve fails (LinAlgError), not at a minimum
    assert not _at_minimum(1.0, np.zeros(2), np.array([[np.nan, 0.0], [0.0, 1.0]]))


def test_a_confounded_parameter_names_its_three_largest_partners():
    """_notes on a Jacobian whose first column is zero and whose last is a combination of the four between
    (coefficients 4, 3, 2, 1 on unit columns): the zero column is 'unobserved' (and the next one still gets its
    note), the redundant one is 'confounded' with the three largest contributions (limit 3), in that order."""
    from kinecal.solvers.diagnostics import identifiability
    from kinecal.solvers.least_squares import _notes

    A = np.linalg.qr(np.random.default_rng(3).normal(size=(30, 4)))[0]  # orthonormal: the coefficients are exact
    J = np.column_stack([np.zeros(30), A, A @ [4.0, 3.0, 2.0, 1.0]])
    names = ["z", "a", "b", "c", "d", "e"]
    ident = identifiability(J, names, preference=("a", "b", "c", "d"))
    assert ident.unidentifiable == ("z", "e") and ident.zero_columns == ("z",)
    notes = _notes(J, names, ident)
    assert [(n.name, n.reason, n.confounded_with) for n in notes] == [("z", "unobserved", ()),
                                                                       ("e", "confounded", ("a", "b", "c"))]


def test_an_ipopt_stop_at_the_minimum_is_a_success_and_far_from_it_a_failure(case):
    """Ipopt held to zero iterations and an unreachable tolerance stops with Maximum_Iterations_Exceeded: at the
    least-squares minimum the Gauss-Newton decrement is at rounding level (success, the status says why), from the
    nominal start (1 mm off) it is not (failure)."""
    chain, Q, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG))
    ref = solve(problem)
    held = {"ipopt.max_iter": 0, "ipopt.tol": 1e-30, "ipopt.acceptable_iter": 0}
    at = solve(problem.with_x0(ref.x), ipopt_options=held)
    assert at.success and at.iterations == 0 and np.array_equal(at.x, ref.x)
    assert at.status == ("Maximum_Iterations_Exceeded (at the minimum: Gauss-Newton decrement below 1e-10 of the "
                         "objective)")
    far = solve(problem, ipopt_options=held)
    assert not far.success and far.status == "Maximum_Iterations_Exceeded"
    assert far.objective > 10 * ref.objective  # far from the minimum: the decrement is not small


def test_the_public_identifiability_check_refuses_an_unidentifiable_parameter_without_a_prior(case):
    """kinecal.solvers.check_identifiability (no fix_unprior argument): the error, not a silent fix."""
    from kinecal.solvers import check_identifiability

    chain, Q, rows, free = case
    full = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG, prior_sd_m=2e-3,
                                                       prior_sd_rad=2e-3))
    with pytest.raises(IdentifiabilityError, match="without a prior"):
        check_identifiability(full.with_rows(q=full.q[:1], y=full.y[:1], w=full.w[:1]))


def test_as_many_measured_components_as_free_parameters_is_solvable_one_fewer_is_an_error(case):
    """No prior: one pose (3 position components) determines the 3 base translations exactly (m = n); with a fourth
    parameter free (m < n) the check refuses, saying how many of each."""
    chain, Q, rows, free = case
    one = open_chain_ls(chain, rows, OpenChainOptions(free="base.x,base.y,base.z", sigma_pos_m=SIG))
    one = one.with_rows(q=one.q[:1], y=one.y[:1], w=one.w[:1])
    sol = solve(one)
    assert sol.success and sol.free.sum() == 3 and sol.objective < 1e-20  # an exact fit
    assert sol.sigma2 == pytest.approx(2 * sol.objective, abs=1e-20)  # rss / max(m - n, 1) with m - n = 0
    two = solve(one.with_free(["base.x", "base.y"]))  # m - n = 1: sigma^2 is the one residual left, squared
    assert two.success and two.objective > 1 and two.sigma2 == pytest.approx(2 * two.objective, rel=1e-12)
    four = one.with_free(["base.x", "base.y", "base.z", "tool.z"])
    with pytest.raises(IdentifiabilityError) as e:
        solve(four)
    assert str(e.value) == ("1 rows give 3 measured components for 4 free parameters: measure more poses, free "
                            "fewer parameters (--fix) or give a prior (--prior-mm/--prior-deg)")


@pytest.mark.parametrize("stats", [True, False])
def test_build_time_is_the_back_end_s_plus_the_ipopt_instance_s(case, stats):
    """Solution.build_s = the back end's build + this solve's Ipopt build: the first solve with new options builds
    an instance (milliseconds), the next reuses it (a look-up), both on top of the back end's."""
    from kinecal.solvers.methods import least_squares_backend

    chain, Q, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG))
    be = least_squares_backend(problem)
    opts = {"ipopt.acceptable_iter": 5 + stats}  # options no other solve uses: a new instance
    first, again = (solve(problem, ipopt_options=opts, stats=stats) for _ in range(2))
    assert first.build_s > again.build_s >= be.build_s
    # the other back ends build nothing per solve
    assert solve(problem, GaussNewton(stats=stats)).build_s == solve(problem, ScipyLM(stats=stats)).build_s == \
        be.build_s


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the 1e200 start overflows on purpose
def test_the_lean_estimate_is_the_gauss_newton_solve_bit_for_bit(case):
    """LeastSquaresBackend.gn_estimate (the cross-validation's inner fits) returns the x and success of
    solve(GaussNewton(check=False, stats=False)) exactly: with and without a prior, with other row weights, with
    nothing free (the start), from a NaN start (a failure); a back end refuses another residual's problem."""
    from kinecal.solvers.least_squares import LeastSquaresBackend
    from kinecal.solvers.methods import least_squares_backend

    chain, Q, rows, free = case
    p = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG))
    fresh = LeastSquaresBackend(p)  # nothing loaded yet: the lean estimate loads its rows itself
    x, ok = fresh.gn_estimate(p, p.w, p.x0, p.free, p.prior_precision())
    assert ok is True and np.array_equal(x, solve(p, GaussNewton(check=False, stats=False)).x)
    # other rows, every array new: the estimate reads them, not the rows loaded last
    other = simulate.measure(chain, Q[::-1], chain.params.nominal, "position", SIG, 0, np.random.default_rng(1))
    p2 = open_chain_ls(chain, other, OpenChainOptions(free=free, sigma_pos_m=SIG))
    ref2 = solve(p2, GaussNewton(check=False, stats=False))
    fresh.solve(p)
    x, ok = fresh.gn_estimate(p2, p2.w, p2.x0, p2.free, p2.prior_precision())
    assert ok is True and np.array_equal(x, ref2.x)
    for prior in (None, 2e-3):
        p = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG, prior_sd_m=prior,
                                                        prior_sd_rad=prior))
        be = least_squares_backend(p)
        for w in (p.w, p.w * np.r_[np.ones(20), np.zeros(5)][:, None]):
            ref = solve(p.with_rows(w=w), GaussNewton(check=False, stats=False))
            x, ok = be.gn_estimate(p, w, p.x0, p.free, p.prior_precision())
            assert ok is True and ref.success and np.array_equal(x, ref.x)
    x, ok = be.gn_estimate(p, p.w, p.x0, np.zeros(len(p.x0), bool), p.prior_precision())
    assert ok is True and np.array_equal(x, p.x0)
    for bad in (np.nan, 1e200):  # x not finite; x finite but the objective overflows
        start = np.array(p.x0)
        start[p.index("base.x")] = bad
        with np.errstate(all="ignore"):
            x, ok = be.gn_estimate(p, p.w, start, p.free, p.prior_precision())
        assert ok is False
    pose = open_chain_ls(chain, simulate.measure(chain, Q, chain.params.nominal, "pose", SIG, SIG,
                                                 np.random.default_rng(0)))
    for call in (lambda: be.gn_estimate(pose, pose.w, pose.x0, pose.free, pose.prior_precision()),
                 lambda: be.solve(pose), lambda: be.residuals(pose)):
        with pytest.raises(ValueError, match="^this back end was built for another residual function$"):
            call()


def test_the_per_component_rms_is_over_the_measured_rows_only(case):
    """Residual RMS per component: the rows where a component is not measured (w = 0) do not count; a component
    never measured has no RMS (NaN)."""
    chain, Q, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG))
    w = np.array(problem.w)
    w[:10, 0] = 0.0  # x not measured on 10 rows
    w[:, 2] = 0.0  # z never measured
    p = problem.with_rows(w=w)
    free2 = [n for n in free if n != "base.z" and n != "tool.z"]
    sol = solve(p.with_free(free2), check=False)
    r = (_model(chain, Q, sol.x) - rows.y[:, :3].reshape(-1)).reshape(-1, 3) / SIG
    assert sol.residual_rms["x1"] == pytest.approx(np.sqrt(np.mean(r[10:, 0] ** 2)), rel=1e-6)
    assert sol.residual_rms["y1"] == pytest.approx(np.sqrt(np.mean(r[:, 1] ** 2)), rel=1e-6)
    assert np.isnan(sol.residual_rms["z1"])


def test_gauss_newton_on_a_linear_problem_counts_its_steps(case):
    """Only the base translation free: the positions are affine in it, the residual is linear, and the loop lands on
    the closed-form least-squares estimate in a few steps (the first damped by 1e-6: it leaves 1e-6 of the initial
    error); each iteration evaluates one trial step, so the iterations reported are the evaluations after the
    first."""
    from kinecal.solvers.least_squares import _gauss_newton, _Problem
    from kinecal.solvers.methods import least_squares_backend

    chain, Q, rows, _ = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=("base.x", "base.y", "base.z"), sigma_pos_m=SIG))
    backend = least_squares_backend(problem)
    backend._load(problem)
    prob = _Problem(backend.evaluator, problem, problem.free)
    calls = []

    class Counted:
        def fgh(self, z):
            calls.append(1)
            return prob.fgh(z)

    z0 = np.asarray(problem.x0, float)[problem.free] + 0.05
    z, status, it, ok = _gauss_newton(Counted(), z0)
    assert status == "converged" and ok and it == len(calls) - 1 and 2 <= it <= 4
    # the limit counts the same iterations: reached exactly at it, one short at it - 1
    assert _gauss_newton(prob, z0, max_iter=it)[1:] == ("converged", it, True)
    assert _gauss_newton(prob, z0, max_iter=it - 1)[1:] == ("max_iter", it - 1, False)
    # closed form: p = t + (the rest), so t = the mean over rows of (measured - the model without t)
    x = problem.x0.copy()
    P0 = chain.points_many(Q, x)[:, 0, :] - x[:3]
    assert np.abs(z - (rows.y[:, :3] - P0).mean(axis=0)).max() < 1e-12


def test_an_unknown_back_end_is_refused_by_name(case):
    from kinecal.solvers.methods import least_squares_backend

    chain, _, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG))
    with pytest.raises(ValueError) as e:
        least_squares_backend(problem).solve(problem, backend="newton")
    assert str(e.value) == "unknown backend 'newton'; use ipopt, scipy or gn"


class _Counted:
    """A (f, g, H) problem whose evaluations are counted: the loop evaluates once at the start and once per trial
    step, so the rejected steps are the evaluations less the iterations less one."""

    def __init__(self, fgh):
        self.calls, self._fgh = 0, fgh

    def fgh(self, z):
        self.calls += 1
        return self._fgh(np.asarray(z, float))


def _rosenbrock(z):
    """Rosenbrock's function as a residual r = (10 (z2 - z1^2), 1 - z1): f = r'r / 2, g = J'r, H = J'J (the
    Gauss-Newton Hessian), minimum f = 0 at (1, 1)."""
    r = np.array([10 * (z[1] - z[0] ** 2), 1 - z[0]])
    J = np.array([[-20 * z[0], 10.0], [-1.0, 0.0]])
    return 0.5 * r @ r, J.T @ r, J.T @ J


def test_gauss_newton_rejects_overshooting_steps_and_still_reaches_the_minimum():
    """From Rosenbrock's start (-1.2, 1) the full Gauss-Newton step lands at (1, -3.84), f 1171 against 12.1: the
    loop must reject it and raise the damping lam (H + lam D is then a shorter, more gradient-like step) until a
    step descends, and still end at the closed-form minimum (1, 1). Kills the damping's sign (H - lam D: the
    damped steps go uphill, nothing is accepted) and any early 'converged' exit taken on an ordinary rejection."""
    from kinecal.solvers.least_squares import _gauss_newton

    f0 = _rosenbrock(np.array([-1.2, 1.0]))[0]
    assert _rosenbrock(np.array([1.0, -3.84]))[0] > 90 * f0  # the undamped first step overshoots (hand-computed)
    prob = _Counted(_rosenbrock)
    z, status, it, ok = _gauss_newton(prob, [-1.2, 1.0])
    assert (status, ok) == ("converged", True) and it < 100
    assert prob.calls - 1 - it >= 1  # at least one step rejected
    assert np.abs(z - 1.0).max() < 1e-8  # f = 0 at (1, 1) only; GN converges quadratically there


def test_gauss_newton_from_far_off_on_a_ur5_rejects_steps_and_lands_on_ipopts_minimum(case):
    """UR5 positions, the identifiable parameters started 1 rad / 1 m (one normal draw) off: the first Gauss-Newton
    steps overshoot and are rejected, and the loop ends on the minimum Ipopt finds from the same start and the one
    from the nominal start (the same objective and the same modelled positions: the angles may differ by pi or
    2 pi, an equivalent parametrisation of the same rotations)."""
    from kinecal.solvers.least_squares import _gauss_newton, _Problem
    from kinecal.solvers.methods import least_squares_backend

    chain, Q, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG))
    backend = least_squares_backend(problem)
    backend._load(problem)
    inner = _Problem(backend.evaluator, problem, problem.free)
    prob = _Counted(inner.fgh)
    x0 = problem.x0.copy()
    x0[problem.free] += np.random.default_rng(1).standard_normal(problem.free.sum())
    z, status, it, ok = _gauss_newton(prob, x0[problem.free])
    assert ok and status == "converged"
    assert prob.calls - 1 - it >= 1  # at least one step rejected
    far, near = solve(problem.with_x0(x0), check=False), solve(problem, check=False)
    assert far.success and near.success
    f = inner.fgh(z)[0]
    assert f == pytest.approx(far.objective, rel=1e-9) and f == pytest.approx(near.objective, rel=1e-9)
    # the same positions: 1e-9 m, far below the 0.1 mm noise and the solver tolerance's effect
    assert np.abs(chain.points_many(Q, inner.full(z)) - chain.points_many(Q, near.x)).max() < 1e-9


def test_gauss_newton_stops_at_the_start_when_a_step_below_rounding_raises_f():
    """At the minimum of a fit the predicted decrease of the undamped step, g'H^-1 g / 2, is below rounding, and a
    trial point's f can come out higher than f by rounding: the loop must then stop at once, at the start, with
    success (raising the damping would only make steps that rounding decides). The stand-in: a linear fit
    r = A z - b with residual left at the minimum (f* about 100), started at z* + d with d chosen so that the predicted
    decrease is half the loop's threshold tol f, and every point other than the start evaluated 2 tol f too high (a
    rounding error larger than the true decrease). Then the loop returns (the start, 'converged', 1, True) after one
    trial; a threshold 3 times lower (the quadratic term's sign), relative to 1 / f, or a damping test lam < 1e-6
    instead of <= (the first trial has lam = 1e-6) send it on raising lam until it gives up with 'no descent'."""
    from kinecal.solvers.least_squares import _gauss_newton

    rng = np.random.default_rng(5)
    A = rng.standard_normal((40, 3))
    b = rng.standard_normal(40) * 2.5
    zs = np.linalg.lstsq(A, b, rcond=None)[0]
    H = A.T @ A
    fs = 0.5 * np.sum((A @ zs - b) ** 2)
    assert 50 < fs < 500
    tol = 1e-13
    d = rng.standard_normal(3)
    d *= np.sqrt(0.5 * tol * fs / (0.5 * d @ H @ d))  # predicted decrease 0.5 d'Hd = 0.5 tol f*
    z0 = zs + d

    def fgh(z):
        r = A @ z - b
        f = 0.5 * r @ r
        return (f if np.array_equal(z, z0) else f + 2 * tol * fs), A.T @ r, H

    prob = _Counted(fgh)
    z, status, it, ok = _gauss_newton(prob, z0, tol=tol)
    assert (status, it, ok) == ("converged", 1, True) and prob.calls == 2
    assert np.array_equal(z, z0)


def test_gauss_newton_gives_up_when_no_damping_descends():
    """A start that every other evaluated point lies above (a kink of f that the Gauss-Newton model, a smooth
    quadratic with g != 0, does not see; the predicted decrease above the early exit's threshold): each trial is
    rejected and the damping raised tenfold from 1e-6 until it passes 1e12, lam = 1e-6, ..., 1e13 (20 trials), then
    the loop stops at the start with 'no descent' and no success."""
    from kinecal.solvers.least_squares import _gauss_newton

    z0 = np.array([0.3, -0.2])

    def fgh(z):  # f = |z|^2 / 2 as the model says, but 1 higher anywhere but at the start
        f = 0.5 * z @ z
        return (f if np.array_equal(z, z0) else f + 1.0), z.copy(), np.eye(2)

    prob = _Counted(fgh)
    z, status, it, ok = _gauss_newton(prob, z0)
    assert (status, it, ok) == ("no descent", 1, False) and np.array_equal(z, z0)
    assert prob.calls == 1 + 20


@pytest.mark.parametrize("method", [IpoptGaussNewton, GaussNewton, ScipyLM])
def test_a_ctrl_c_inside_an_evaluation_is_an_interrupt_not_a_failed_solve(case, monkeypatch, method):
    """A KeyboardInterrupt raised in the third evaluation of (f, J'r, J'J) (where a Ctrl-C lands during a solve):
    the solve raises KeyboardInterrupt, on every back end (CasADi turns an exception in an Ipopt callback into a
    failed evaluation; the back end raises the interrupt again), and the next solve of the same structure is
    undisturbed."""
    from kinecal.solvers import evaluator, least_squares

    chain, Q, rows, free = case
    problem = open_chain_ls(chain, rows, OpenChainOptions(free=free, sigma_pos_m=SIG, x0={"base.x": 1e-3}))
    before = solve(problem, method(check=False))
    # scipy's LM reads residuals and Jacobians, the others (f, J'r, J'J)
    owner, name = ((evaluator.LeastSquaresEvaluator, "residuals_and_jacobian") if method is ScipyLM
                   else (least_squares._Problem, "fgh"))
    calls, real = [0], getattr(owner, name)

    def interrupted(self, z):
        calls[0] += 1
        if calls[0] == 3:
            raise KeyboardInterrupt
        return real(self, z)

    monkeypatch.setattr(owner, name, interrupted)
    with pytest.raises(KeyboardInterrupt):
        solve(problem, method(check=False))
    assert calls[0] == 3
    monkeypatch.setattr(owner, name, real)
    after = solve(problem, method(check=False))
    assert after.success and np.array_equal(after.x, before.x)
