"""Calibration against the truth that generated the data, formulations against each other, and the reported
standard errors against a Monte Carlo of the estimates."""
import numpy as np
import pytest

from kinecal.models import load_robot
from kinecal.problems import OpenChainOptions, open_chain_ls, register_frames, simulate
from kinecal.solvers import (GaussNewton, IdentifiabilityError, Ipopt, IpoptGaussNewton, ScipyLM, identifiability,
                             residuals_and_jacobian, solve)


def _setup(robot, model, kind, n, rng, noise=(0.0, 0.0)):
    chain = load_robot(robot, model=model)
    Q = simulate.random_configurations(chain, n, rng)
    nominal_rows = simulate.measure(chain, Q, chain.params.nominal, kind, 0, 0, rng)
    spec = open_chain_ls(chain, nominal_rows)
    _, J = residuals_and_jacobian(spec)
    ident = identifiability(J[:, spec.free], [n_ for n_, f in zip(spec.x_names, spec.free) if f])
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng, names=list(ident.identifiable))
    rows = simulate.measure(chain, Q, truth, kind, noise[0], noise[1], rng)
    return chain, ident, truth, rows


@pytest.mark.parametrize("model", ["placement", "dh", "mdh", "xdh", "poe"])
def test_noise_free_calibration_reproduces_the_truth(model, rng):
    chain, ident, truth, rows = _setup("ur5", model, "pose", 40, rng)
    # N = 4R + 2P + 6; plain DH cannot tilt one of two parallel axes about y (the reason for MDH): one fewer per pair
    lost = sum(chain.structure.parallel) if model == "dh" else 0
    assert ident.rank == 4 * 6 + 6 - lost
    spec = open_chain_ls(chain, rows, OpenChainOptions(free=list(ident.identifiable), sigma_pos_m=1e-4,
                                                       sigma_rot_rad=1e-4))
    res = solve(spec)
    assert res.success, res.status
    Qh = simulate.random_configurations(chain, 30, rng)
    err = np.abs(chain.fk_many(Qh, res.x)[:, :3, 3] - chain.fk_many(Qh, truth)[:, :3, 3]).max()
    assert err < 1e-9
    assert np.abs(res.x - truth).max() < 1e-8  # truth in the identifiable set: the parameters themselves


def test_position_data_with_three_markers_and_prismatic_joint(rng):
    from conftest import REAL

    chain = load_robot(f"{REAL}/tiago/tiago_48_schunk.urdf", "universe", "wrist_ft_tool_link", "placement",
                       markers=(1, 2, 3))
    Q = simulate.random_configurations(chain, 40, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    for blk in ("tool", "tool2", "tool3"):
        truth[chain.params.index(f"{blk}.x")] += 0.05 * (1 + int(blk[-1]) if blk[-1].isdigit() else 1)
    rows = simulate.measure(chain, Q, truth, "position", 0, 0, rng)
    x0 = register_frames(chain, rows)
    spec = open_chain_ls(chain, rows, OpenChainOptions(x0=x0, sigma_pos_m=1e-4))
    res = solve(spec)
    assert res.success
    assert "tool.rx" not in res.free_names  # structurally absent from position residuals
    Qh = simulate.random_configurations(chain, 20, rng)
    assert np.abs(chain.points_many(Qh, res.x) - chain.points_many(Qh, truth)).max() < 1e-9


def test_backends_agree(rng):
    chain, ident, truth, rows = _setup("ur5", "placement", "pose", 40, rng, (1e-4, 1e-4))
    spec = open_chain_ls(chain, rows, OpenChainOptions(free=list(ident.identifiable)))
    xs = [solve(spec, m).x for m in (IpoptGaussNewton(), ScipyLM(), GaussNewton())]
    assert np.abs(xs[0] - xs[1]).max() < 1e-8 and np.abs(xs[0] - xs[2]).max() < 1e-8
    # Ipopt with the exact Hessian of 0.5 sum |r|^2 (the least squares written as a general NLP) agrees too
    exact = solve(spec.with_free(solve(spec).free), Ipopt())
    assert exact.success and np.abs(exact.x - xs[0]).max() < 1e-8


def test_reported_standard_errors_match_monte_carlo_spread():
    """Same poses, 300 noise draws: the sd of (estimate - truth) per parameter matches the reported std."""
    rng = np.random.default_rng(7)
    sig_m, sig_r = 5e-5, np.radians(0.005)
    chain, ident, truth, rows = _setup("ur5", "placement", "pose", 30, rng)
    names = list(ident.identifiable)
    errs, stds = [], []
    T = chain.fk_many(rows.q, truth)
    for _ in range(300):
        noisy = simulate.measure(chain, rows.q, truth, "pose", sig_m, sig_r, rng)
        spec = open_chain_ls(chain, noisy, OpenChainOptions(free=names, sigma_pos_m=sig_m, sigma_rot_rad=sig_r,
                                                            x0=chain.params.as_dict(truth)))
        res = solve(spec, GaussNewton(check=False))
        assert res.success
        errs.append(res.x[res.free] - truth[res.free])
        stds.append(res.std_errors[res.free])
    ratio = np.std(errs, axis=0) / np.mean(stds, axis=0)
    assert T.shape == (30, 4, 4)
    assert 0.8 < np.median(ratio) < 1.2 and ratio.min() > 0.7 and ratio.max() < 1.4, ratio


def test_too_few_poses_without_prior_is_an_error_and_a_prior_makes_it_well_posed(rng):
    chain, ident, truth, rows = _setup("ur5", "placement", "pose", 4, rng)
    spec = open_chain_ls(chain, rows)
    with pytest.raises(IdentifiabilityError, match="4 rows give 24 measured components for 48 free"):
        solve(spec)
    spec = open_chain_ls(chain, rows, OpenChainOptions(prior_sd_m=1e-3, prior_sd_rad=1e-3, prior_frames=True))
    res = solve(spec)
    assert res.success and res.free.sum() == len(chain.params)
    assert res.unidentifiable  # named, though kept free under the prior


def test_map_covariance_is_the_posterior(rng):
    """With a prior, cov = (J'WJ + P)^-1: a parameter the data do not see keeps its prior sd."""
    chain, ident, truth, rows = _setup("ur5", "placement", "pose", 30, rng, (1e-4, 1e-4))
    spec = open_chain_ls(chain, rows, OpenChainOptions(prior_sd_m=2e-3, prior_sd_rad=2e-3, prior_frames=True, sigma_pos_m=1e-4,
                                                       sigma_rot_rad=1e-4))
    res = solve(spec)
    unseen = [n for n in res.unidentifiable if n.startswith("shoulder_pan_joint")]
    assert unseen
    # a redundant pair shares information, but the posterior sd can never exceed the prior sd
    assert np.all(res.std_errors[res.free] <= 2e-3 * (1 + 1e-9))
    # and it is the posterior: (J'J + diag(1/sd^2))^-1 from the Jacobian at the solution (the GN Hessian)
    _, J = residuals_and_jacobian(spec, res.x)
    Jf = J[:, res.free]
    post = np.linalg.inv(Jf.T @ Jf + np.diag(1.0 / spec.prior_sd[res.free] ** 2))
    assert np.abs(res.covariance - post).max() < 1e-6 * np.abs(np.diag(post)).max()


def test_joint_compliance_under_gravity_is_recovered(rng):
    """A UR5 whose shoulder and elbow bend under their gravity torques: the compliance block finds k."""
    chain = load_robot("ur5", compliance=("shoulder_lift_joint", "elbow_joint"))
    assert chain.n_inputs == 8 and "elbow_joint.k" in chain.params
    Q = simulate.random_configurations(chain, 40, rng)
    tau = chain.gravity_torques(Q)
    assert np.std(tau[:, 0]) > 10  # N m: the shoulder carries the arm
    truth = chain.params.vector({"shoulder_lift_joint.k": 2e-5, "elbow_joint.k": -1e-5, "elbow_joint.z": 1e-3})
    # the compliant robot is the plain one at q + k tau: the block's numeric twin
    plain = load_robot("ur5")
    p_plain = plain.params.vector({"elbow_joint.z": 1e-3})
    Qd = Q.copy()
    Qd[:, 1] += 2e-5 * tau[:, 0]
    Qd[:, 2] += -1e-5 * tau[:, 1]
    assert np.abs(chain.fk_many(Q, truth) - plain.fk_many(Qd, p_plain)).max() < 1e-13
    rows = simulate.measure(chain, Q, truth, "pose", 0, 0, rng)
    spec = open_chain_ls(chain, rows, OpenChainOptions(free="*.k,elbow_joint.z", sigma_pos_m=1e-4,
                                                       sigma_rot_rad=1e-4))
    res = solve(spec)
    assert res.success
    assert abs(res.estimates["shoulder_lift_joint.k"] - 2e-5) < 1e-12
    assert abs(res.estimates["elbow_joint.k"] + 1e-5) < 1e-12
