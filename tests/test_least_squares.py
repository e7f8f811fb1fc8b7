"""solvers/least_squares.py's Solution fields against formulas computed here from the measurement model by finite
differences (not the solver's Jacobian): objective, stationarity, noise variance, covariance, per-component RMS;
the three back ends on one problem; the facts a Solution states (method, status, times). Written for the mutants
mutmut left alive with a narrow runner (tests/MUTANTS.md)."""
import numpy as np
import pytest

from kinecal.models import load_robot
from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
from kinecal.solvers import GaussNewton, IpoptGaussNewton, ScipyLM, solve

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


def test_the_prior_is_centred_on_its_mean_with_nonzero_nominal_values():
    """A DH model's nominal lengths are not zero (placement errors are): the MAP estimate is stationary for
    J'r + P (x - mu) with mu the nominal values, and its objective holds 0.5 (x - mu)' P (x - mu)."""
    rng = np.random.default_rng(32)
    chain = load_robot("ur5", model="dh")
    Q = simulate.random_configurations(chain, 25, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, 1e-3, rng)
    rows = simulate.measure(chain, Q, truth, "position", SIG, 0, rng)
    problem = open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=SIG, prior_sd_m=2e-3, prior_sd_rad=2e-3,
                                                          prior_frames=True))
    sol = solve(problem)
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
