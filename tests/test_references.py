"""Tests that catch wrong code: each compares a result with a reference that does not share its code path (closed
forms, a Monte Carlo of the estimator, optimality conditions from finite differences, the source report's tables).
Each one fails on one of the hand-written mutants of tests/test_mutants.py (issue 24)."""
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from kinecal.models import load_robot
from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
from kinecal.problems.inverse_compensation import CompensationData, CompensationOptions, inverse_compensation
from kinecal.solvers import GaussNewton, IpoptGaussNewton, solve
from kinecal.solvers.compensation import TargetwiseCompensation

HERE = os.path.dirname(os.path.abspath(__file__))


# ---------------------------------------------------------------------------------------------- posterior covariance
def test_map_covariance_matches_a_monte_carlo_of_map_estimates():
    """Truth drawn from the prior, data with the stated noise: the error of the MAP estimate x - truth is then
    distributed as the posterior N(0, (J'WJ + P)^-1) (exact for a linear model, to O(error^2) here: errors of
    1 mm / 1 mrad). Checked by the whitened squared error e' C^-1 e, a chi-square with n degrees of freedom per draw
    (mean n, sd sqrt(2n / draws) of the mean), and per parameter by the sd ratio."""
    rng = np.random.default_rng(24)
    chain = load_robot("ur5")
    Q = simulate.random_configurations(chain, 30, rng)
    sig_m, sig_r, prior = 1e-4, 1e-4, 1e-3
    opts = OpenChainOptions(prior_sd_m=prior, prior_sd_rad=prior, prior_frames=True, sigma_pos_m=sig_m,
                            sigma_rot_rad=sig_r)
    sd = open_chain_ls(chain, simulate.measure(chain, Q, chain.params.nominal, "pose"), opts).prior_sd
    assert np.all(np.isfinite(sd))  # every parameter under the prior: the truth is a draw from it
    draws, n = 200, len(sd)
    chi2, errs, stds = [], [], []
    for _ in range(draws):
        truth = chain.params.nominal + sd * rng.normal(size=n)
        rows = simulate.measure(chain, Q, truth, "pose", sig_m, sig_r, rng)
        res = solve(open_chain_ls(chain, rows, opts), GaussNewton(check=False))
        assert res.success and res.free.all()
        e = res.x - truth
        chi2.append(e @ np.linalg.solve(res.covariance, e))
        errs.append(e)
        stds.append(res.std_errors)
    mean_chi2 = np.mean(chi2)
    assert abs(mean_chi2 - n) < 4 * np.sqrt(2 * n / draws), mean_chi2
    ratio = np.std(errs, axis=0) / np.sqrt(np.mean(np.square(stds), axis=0))
    # the sd of a sample sd over 200 draws is 5 %: 4.5 sigma over 48 parameters
    assert np.all(np.abs(ratio - 1) < 0.23), ratio
    # the prior mattered (else this would only repeat the plain least-squares test): a redundant pair shares it
    # (sd = prior / sqrt 2), while the data determine others far below it
    assert np.max(np.mean(stds, axis=0) / sd) > 0.6 and np.min(np.mean(stds, axis=0) / sd) < 0.05


def test_map_covariance_is_the_inverse_of_the_gauss_newton_hessian_from_finite_differences():
    """cov = (J'WJ + P)^-1 with J by central differences of the measurement model (not the solver's Jacobian) and
    W = 1/sigma^2, P = 1/prior_sd^2; agreement to the finite-difference error (1e-6 relative)."""
    rng = np.random.default_rng(3)
    chain = load_robot("ur5")
    Q = simulate.random_configurations(chain, 12, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, 1e-3, rng)
    rows = simulate.measure(chain, Q, truth, "position", 1e-4, 0, rng)
    sig, prior = 1e-4, 2e-3
    res = solve(open_chain_ls(chain, rows, OpenChainOptions(prior_sd_m=prior, prior_sd_rad=prior, prior_frames=True,
                                                            sigma_pos_m=sig)))
    fr = res.free
    assert res.success and fr.sum() == len(fr) - 3  # the tool's rotation is not seen by position data: fixed

    def points(x):
        return chain.points_many(Q, x).reshape(-1)

    h = 1e-6
    J = np.column_stack([(points(res.x + h * ek) - points(res.x - h * ek)) / (2 * h) for ek in np.eye(len(res.x))])
    assert np.abs(J[:, ~fr]).max() < 1e-9
    post = np.linalg.inv(J[:, fr].T @ J[:, fr] / sig ** 2 + np.eye(fr.sum()) / prior ** 2)
    d = np.sqrt(np.diag(post))
    assert np.abs((res.covariance - post) / np.outer(d, d)).max() < 1e-6
    assert np.abs(res.std_errors[fr] / d - 1).max() < 1e-6


# ---------------------------------------------------------------------------------------------- failed solve
def test_a_solve_that_does_not_converge_exits_3_and_writes_no_result(tmp_path):
    """README: 'a solve that does not converge exits with status 3 and writes no result'. Ipopt held to one
    iteration by a plugin (the same Python file any user passes); a result.json of an earlier run is removed."""
    plugin = tmp_path / "one_iteration.py"
    plugin.write_text("import kinecal.solvers.least_squares as ls\nls.DEFAULT_IPOPT['ipopt.max_iter'] = 1\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.json").write_text("{}")  # a previous run's
    p = subprocess.run([sys.executable, "-m", "kinecal.studies.cli", "calibrate", "--plugin", str(plugin),
                        "--poses", "20", "--holdout", "5", "--out", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 3, (p.returncode, p.stderr[-2000:])
    assert "did not converge" in p.stderr and "Traceback" not in p.stderr
    assert not (out / "result.json").exists()


# ---------------------------------------------------------------------------------------------- compensation
def _null_space(J):
    _, s, Vt = np.linalg.svd(J)
    return Vt[np.count_nonzero(s > 1e-9 * s[0]):].T


def test_trajectory_compensation_with_freedom_satisfies_its_optimality_conditions():
    """A position-only target on a 6-joint arm leaves 3 joint directions free, so the smoothness term decides the
    solution. At the solution of  min |q - q_cmd|^2/2 + w |q - q_prev|^2/2  s.t. p(q) = p_t  the gradient lies in
    the row space of dp/dq: its projection on the null space N of dp/dq (finite differences) vanishes,
    N'((q - q_cmd) + w (q - q_prev)) = 0, whereas N'(q - q_cmd) does not (the smoothness term mattered)."""
    rng = np.random.default_rng(5)
    chain = load_robot("ur5")
    p_real = simulate.perturbed_parameters(chain, 1e-3, 1e-3, rng)
    s = np.linspace(0, 1, 8)[:, None]
    Q = np.array([0.3, -1.2, 1.4, -1.0, 1.2, 0.4]) + s * np.array([0.8, 0.3, -0.4, 0.5, 0.3, -0.6])
    w = 1.0
    problem = inverse_compensation(chain, CompensationData(p_real, Q), CompensationOptions(target="position"))
    r = problem.answer(solve(problem, TargetwiseCompensation(trajectory=True, smooth=w)))
    assert r.reachable.all() and r.pos_err_m.max() < 1e-9
    T_goal = chain.fk_many(Q)[:, :3, 3]
    assert np.abs(chain.fk_many(r.q, p_real)[:, :3, 3] - T_goal).max() < 1e-9  # independent: the real robot there
    h = 1e-6
    kkt, without = [], []
    for i in range(1, len(Q)):
        q = r.q[i]
        J = np.column_stack([(chain.fk_many((q + h * e)[None], p_real)[0, :3, 3]
                              - chain.fk_many((q - h * e)[None], p_real)[0, :3, 3]) / (2 * h) for e in np.eye(6)])
        N = _null_space(J)
        assert N.shape == (6, 3)
        g_move, g_smooth = q - Q[i], w * (q - r.q[i - 1])
        scale = np.linalg.norm(g_move) + np.linalg.norm(g_smooth)
        kkt.append(np.linalg.norm(N.T @ (g_move + g_smooth)) / scale)
        without.append(np.linalg.norm(N.T @ g_move) / scale)
    assert max(kkt) < 1e-6, kkt
    assert min(without) > 0.1, without


# ---------------------------------------------------------------------------------------------- report prediction
def test_report_predicted_held_out_accuracy_matches_achieved_on_many_new_poses():
    """report.predicted_accuracy against 1000 simulated held-out poses (true noise, correct model): the achieved
    held-out RMS has a Monte Carlo error of about 1.5 % (3000 components, plus the shared estimate's error);
    agreement within 6 % (4 sigma); a 1.3x prediction is far outside."""
    from kinecal.studies import calibrate, report

    cal = calibrate(poses=60, holdout=1000, seed=4)
    r = cal.result
    res = pd.DataFrame({"set": ["train"], "marker": [0]})  # one marker: what predicted_accuracy reads of residuals
    pred = report.predicted_accuracy(r, res)
    assert r["noise_estimate"]["pos_mm"] == pytest.approx(0.02)  # simulated data: the true noise
    held = r["metrics"]["holdout"]
    assert abs(held["pos_rms_mm"] / pred["pos_new_mm"] - 1) < 0.06, (held, pred)
    assert abs(held["rot_rms_deg"] / pred["rot_new_deg"] - 1) < 0.06, (held, pred)
    # and the closed form itself: sqrt(3) sigma sqrt(1 + r/m) (a new pose adds the estimate's error, r/m on average)
    assert pred["pos_new_mm"] == pytest.approx(np.sqrt(3) * 0.02 * np.sqrt(1 + pred["r"] / pred["m"]), rel=1e-12)


# ---------------------------------------------------------------------------------------------- single point study
def test_single_point_monte_carlo_reproduces_the_report_tables():
    """002 sec 2.5 tables 2 (n = 1000, spacing 10 in) and 3 (n = 100, spacing 5 in) against their printed means and
    sds (SEED-NOTES): the difference of two Monte Carlo means has sd sqrt(sd1^2/n1 + sd2^2/n2); within 4 of them.
    Input error: 4 touches per run. The sd of an sd is taken as 1.5 sd / sqrt(2 n) (heavier tail than normal)."""
    from kinecal.studies import single_point as study

    for key, n_ours in (("table2", 1000), ("table3", 200)):
        n_rep, spacing = study.TABLES[key]
        s = study.table_summary(study.monte_carlo(spacing, n_ours, seed=0, ls_sizes=()), ls_sizes=())
        in_mean, in_sd, res_mean, res_sd = study.REPORTED[key]
        assert s["root_not_converged"] == 0
        se_in = in_sd * np.sqrt(1 / (4 * n_rep) + 1 / (4 * n_ours))
        se_res = res_sd * np.sqrt(1 / n_rep + 1 / n_ours)
        assert abs(s["input_mean"] - in_mean) < 4 * se_in, (key, s["input_mean"])
        assert abs(s["result_mean"] - res_mean) < 4 * se_res, (key, s["result_mean"])
        assert abs(s["input_sd"] - in_sd) < 4 * 1.5 * in_sd * np.sqrt(1 / (8 * n_rep) + 1 / (8 * n_ours))
        assert abs(s["result_sd"] - res_sd) < 4 * 1.5 * res_sd * np.sqrt(1 / (2 * n_rep) + 1 / (2 * n_ours))


# ---------------------------------------------------------------------------------------------- Ipopt's Hessian
def test_ipopt_with_the_gauss_newton_hessian_takes_the_gauss_newton_steps():
    """bench_open_chain's claim (3 iterations): Ipopt with the exact Gauss-Newton Hessian of a small-residual problem
    converges in as many iterations as the plain damped Gauss-Newton loop (the reference), and both reach the same
    estimate; a mis-scaled Hessian would take short steps (a 3x Hessian: 41 iterations)."""
    rng = np.random.default_rng(100)
    chain = load_robot("ur5")
    Q = simulate.random_configurations(chain, 100, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    rows = simulate.measure(chain, Q, truth, "pose", 2e-5, np.radians(0.002), rng)
    problem = open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=2e-5, sigma_rot_rad=np.radians(0.002)))
    k = solve(problem, IpoptGaussNewton())
    g = solve(problem, GaussNewton())
    assert k.success and g.success
    assert k.iterations <= g.iterations + 1 and k.iterations <= 4, (k.iterations, g.iterations)
    assert np.abs(k.x - g.x).max() < 1e-9
