"""problems/open_chain_ls.py's statement against references computed here: each row's residual against the chain's
numeric forward kinematics and scipy's rotation vector of R_m' R (the docstring's formula), the prediction that
zeroes it, the weights 1/sd (per axis, per marker, the normalising length of 002 eq 28), the prior's widths by unit
and block, the parameters the measurements cannot see against a finite-difference Jacobian, partial rotations, the
residual names and the problem's fields. Written for the mutants mutmut left alive (tests/MUTANTS.md)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinecal.models import load_robot
from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
from kinecal.problems.loss import Loss
from kinecal.problems.measurements import Rows
from kinecal.problems.open_chain_ls import (partial_rotation, prediction_function, prior_sd_vector,
                                            residual_function, residual_names, structurally_absent, weights)


@pytest.fixture(scope="module")
def ur5():
    return load_robot("ur5")


@pytest.fixture(scope="module")
def data(ur5):
    rng = np.random.default_rng(11)
    Q = simulate.random_configurations(ur5, 6, rng)
    x = simulate.perturbed_parameters(ur5, 2e-3, 2e-3, rng)
    truth = simulate.perturbed_parameters(ur5, 2e-3, 2e-3, rng)
    return Q, x, truth


def _y_pose(T):
    """A measured pose row as the problem stores it: position, then the rotation matrix column by column."""
    return np.concatenate([T[:3, 3], T[:3, :3].reshape(-1, order="F")])


def test_pose_residual_is_the_weighted_position_and_rotation_vector_error(ur5, data):
    Q, x, truth = data
    f = residual_function(ur5, "pose")
    w = np.array([1.0, 2.0, 3.0, 40.0, 50.0, 60.0])  # distinct per component: the order is checked too
    for q, T, Tm in zip(Q, ur5.fk_many(Q, x), ur5.fk_many(Q, truth)):
        r = np.asarray(f(x, ur5.inputs(q[None])[0], _y_pose(Tm), w)).ravel()
        ref = np.concatenate([T[:3, 3] - Tm[:3, 3], Rotation.from_matrix(Tm[:3, :3].T @ T[:3, :3]).as_rotvec()])
        assert np.abs(ref).max() > 1e-4  # the two robots differ: a real error is compared
        assert np.allclose(r, w * ref, rtol=1e-9, atol=1e-13)


def test_position_residual_per_marker_and_the_prediction(data):
    Q, _, _ = data
    chain = load_robot("ur5", markers=(1, 3))
    rng = np.random.default_rng(12)
    x = simulate.perturbed_parameters(chain, 2e-3, 2e-3, rng)
    truth = simulate.perturbed_parameters(chain, 2e-3, 2e-3, rng)
    f = residual_function(chain, "position")
    assert f.size1_in(2) == f.size1_in(3) == 6
    w = np.arange(1.0, 7.0)
    P, Pm = chain.points_many(Q, x), chain.points_many(Q, truth)
    for q, p, pm in zip(Q, P, Pm):
        r = np.asarray(f(x, chain.inputs(q[None])[0], pm.reshape(-1), w)).ravel()
        assert np.allclose(r, w * (p - pm).reshape(-1), rtol=1e-9, atol=1e-13)
    assert residual_names("position", chain.markers) == ("x1", "y1", "z1", "x3", "y3", "z3")
    assert residual_names("pose", chain.markers) == ("x", "y", "z", "rx", "ry", "rz")
    # the prediction is the y of zero residual: the marker-1 pose, position then R column-major
    ur5 = load_robot("ur5")
    x = simulate.perturbed_parameters(ur5, 2e-3, 2e-3, rng)
    g = prediction_function(ur5)
    for q, T in zip(Q, ur5.fk_many(Q, x)):
        y = np.asarray(g(x, ur5.inputs(q[None])[0])).ravel()
        assert np.allclose(y, _y_pose(T), rtol=1e-12, atol=1e-14)
        r = np.asarray(residual_function(ur5, "pose")(x, ur5.inputs(q[None])[0], y, np.ones(6)))
        assert np.abs(r).max() < 1e-12


def test_functions_are_built_once_per_structure_and_kind(ur5):
    assert residual_function(ur5, "pose") is residual_function(ur5, "pose")
    assert residual_function(ur5, "position") is residual_function(ur5, "position")
    assert residual_function(ur5, "pose") is not residual_function(ur5, "position")
    assert prediction_function(ur5) is prediction_function(ur5)
    a = structurally_absent(ur5, "position")
    a.append("not a parameter")  # the caller's list is a copy: the cached answer is unchanged
    assert "not a parameter" not in structurally_absent(ur5, "position")


@pytest.mark.parametrize("kind", ["pose", "position"])
def test_structurally_absent_against_a_finite_difference_jacobian(ur5, data, kind):
    Q, x, _ = data
    h = 1e-6

    def model(p):
        return ur5.fk_many(Q, p)[:, :3, :].reshape(-1) if kind == "pose" else ur5.points_many(Q, p).reshape(-1)

    J = np.column_stack([(model(x + h * e) - model(x - h * e)) / (2 * h) for e in np.eye(len(x))])
    unseen = [n for n, c in zip(ur5.params.names, J.T) if np.abs(c).max() < 1e-9]
    absent = structurally_absent(ur5, kind)
    assert absent == unseen
    # position data cannot see the tool frame's rotation; a pose sees every parameter's effect somewhere
    assert (set(absent) >= {"tool.rx", "tool.ry", "tool.rz"}) == (kind == "position")


def _rows(kind, mask, n=3):
    ny = 12 if kind == "pose" else mask.shape[-1]
    return Rows(np.zeros((n, 6)), np.zeros((n, ny)), kind, np.broadcast_to(mask, (n, mask.shape[-1])).astype(float),
                np.arange(n))


def test_partial_rotation_is_some_but_not_all_rotation_components():
    full, pos_only, rz = (np.array(m, float) for m in ([1] * 6, [1, 1, 1, 0, 0, 0], [1, 1, 1, 0, 0, 1]))
    assert not partial_rotation(_rows("pose", full))
    assert not partial_rotation(_rows("pose", pos_only))  # no rotation measured at all: the model's null space
    assert partial_rotation(_rows("pose", rz))
    assert partial_rotation(_rows("pose", np.array([[0, 0, 0, 1, 1, 0]], float)))
    # one partial row among full ones is enough
    mixed = _rows("pose", full)
    mixed = Rows(mixed.q, mixed.y, "pose", np.vstack([full, rz, full]), mixed.index)
    assert partial_rotation(mixed)
    assert not partial_rotation(_rows("position", np.array([1, 1, 0], float)))


def test_weights_are_one_over_the_sds_per_component_and_the_normalising_length():
    full = np.ones(6)
    pose = _rows("pose", full, n=2)
    w = weights(pose, OpenChainOptions(sigma_pos_m=(1e-3, 2e-3, 4e-3), sigma_rot_rad=5e-4))
    assert np.allclose(w, [[1e3, 500, 250, 2e3, 2e3, 2e3]] * 2, rtol=1e-15)
    w = weights(pose, OpenChainOptions(sigma_pos_m=1e-3, sigma_rot_rad=(1e-3, 2e-3, 1e-2)))
    assert np.allclose(w, [[1e3, 1e3, 1e3, 1e3, 500, 100]] * 2, rtol=1e-15)
    # 002 eq 28: positions divided by l, rotations as they are (the sigmas ignored)
    w = weights(pose, OpenChainOptions(sigma_pos_m=1e-3, sigma_rot_rad=1e-3, length_m=0.5))
    assert np.allclose(w, [[2, 2, 2, 1, 1, 1]] * 2, rtol=1e-15)
    # unmeasured components weigh 0
    part = _rows("pose", np.array([1, 1, 1, 0, 0, 1], float))
    assert np.allclose(weights(part, OpenChainOptions(sigma_pos_m=1e-3, sigma_rot_rad=1e-2)),
                       [[1e3, 1e3, 1e3, 0, 0, 100]] * 3, rtol=1e-15)
    # position: one sd per axis, repeated for each marker; a length replaces it
    pos = _rows("position", np.array([1, 1, 1, 1, 0, 1], float))
    assert np.allclose(weights(pos, OpenChainOptions(sigma_pos_m=(1e-3, 2e-3, 4e-3))),
                       [[1e3, 500, 250, 1e3, 0, 250]] * 3, rtol=1e-15)
    assert np.allclose(weights(pos, OpenChainOptions(sigma_pos_m=1e-3, length_m=0.25)), [[4, 4, 4, 4, 0, 4]] * 3,
                       rtol=1e-15)


def test_prior_widths_by_unit_and_block():
    # DH, two markers (blocks tool and tool2), a linear joint model (a unitless scale)
    chain = load_robot("ur5", model="dh", markers=(1, 2)).with_joint_models({"elbow_joint": "linear"})
    names, units = chain.params.names, [p.unit for p in chain.params]
    assert {"m", "rad", "1"} <= set(units)
    assert prior_sd_vector(chain, OpenChainOptions()) is None

    def frame(n):
        return n.split(".")[0] in ("base", "tool", "tool2")

    assert any(frame(n) for n in names) and not all(frame(n) for n in names)
    for sd_m, sd_rad, frames in [(1e-3, 2e-3, False), (1e-3, 2e-3, True), (1e-3, None, False), (None, 2e-3, True)]:
        sd = prior_sd_vector(chain, OpenChainOptions(prior_sd_m=sd_m, prior_sd_rad=sd_rad, prior_frames=frames))
        for n, u, s in zip(names, units, sd):
            want = sd_m if u == "m" else sd_rad if u in ("rad", "1") else None
            if (frame(n) and not frames) or want is None:
                assert s == np.inf, n
            else:
                assert s == want, n


def test_the_statement_fields(ur5, data):
    Q, _, truth = data
    rows = simulate.measure(ur5, Q, truth, "position", 0, 0, np.random.default_rng(0))
    x0 = {"base.x": 0.25}
    opts = OpenChainOptions(fix=("shoulder_pan_joint.*",), sigma_pos_m=2e-3, x0=x0, prior_sd_m=1e-3,
                            loss=Loss("huber", 2.0))
    p = open_chain_ls(ur5, rows, opts)
    absent = structurally_absent(ur5, "position")
    assert p.x_names == tuple(ur5.params.names) and p.units == tuple(q.unit for q in ur5.params)
    for k, n in enumerate(p.x_names):  # free: not fixed by the options and seen by the data
        assert p.free[k] == (not n.startswith("shoulder_pan_joint.") and n not in absent), n
    assert p.x0[p.x_names.index("base.x")] == 0.25
    others = [k for k, n in enumerate(p.x_names) if n != "base.x"]
    assert np.array_equal(p.x0[others], ur5.params.nominal[others])
    assert np.array_equal(p.prior_mean, ur5.params.nominal) and np.array_equal(p.prior_sd, prior_sd_vector(ur5, opts))
    assert np.allclose(p.w, 500.0) and p.loss == Loss("huber", 2.0) and p.prediction is None
    assert np.array_equal(p.q, ur5.inputs(rows.q)) and np.array_equal(p.y, rows.y)
    assert p.residual is residual_function(ur5, "position") and p.residual_names == ("x1", "y1", "z1")
    assert p.fingerprint == f"open_chain_ls:{ur5.fingerprint}:position" and p.name == "open_chain_ls"
    assert dict(p.info) == {"kind": "position", "structurally_absent": tuple(sorted(absent)), "chain": ur5.name,
                      "model": ur5.model}
    plain = open_chain_ls(ur5, rows)
    assert plain.prior_sd is None and plain.prior_mean is None and plain.loss == Loss("l2")
    assert plain.free.sum() == len(plain.x_names) - len(absent)
    # a partial rotation measurement carries the model's prediction for the rank test
    pose = simulate.measure(ur5, Q, truth, "pose", 0, 0, np.random.default_rng(0))
    part = Rows(pose.q, pose.y, "pose", pose.mask * np.array([1, 1, 1, 0, 0, 1.0]), pose.index)
    assert open_chain_ls(ur5, part).prediction is prediction_function(ur5)
    assert open_chain_ls(ur5, pose).prediction is None


def test_the_registered_example_is_the_documented_one():
    from kinecal.problems import example, get_problem
    from kinecal.solvers import solve

    assert get_problem("open_chain_ls") is open_chain_ls
    p = example("open_chain_ls")
    assert len(p.y) == 30 and p.info["kind"] == "pose" and p.info["model"] == "placement" and p.info["chain"] == "ur5"
    assert np.allclose(p.w, [1 / 2e-5] * 3 + [1 / np.radians(0.002)] * 3, rtol=1e-12)
    assert p.prior_sd is None
    # the data are what the docstring says: weighted by the simulated noise, the residuals' variance is 1 within its
    # chi-square spread (m - n = 180 - 30 degrees of freedom: sd sqrt(2 / 150) = 0.12, 5 sd allowed), and the robot
    # differs from the nominal by about 1 mm / 0.1 deg (every free estimate within 20 mm / 1 deg of the nominal, one
    # at least 0.1 mm off; measured 5.3 mm and 0.24 deg: the identifiable parameters absorb the fixed ones' errors)
    sol = solve(p)
    assert sol.success
    dof = p.y.shape[0] * 6 - int(sol.free.sum())
    assert abs(sol.sigma2 - 1) < 5 * np.sqrt(2 / dof)
    d = np.abs(sol.x - p.x0)[sol.free]
    units = np.array(p.units)[sol.free]
    assert d[units == "m"].max() < 2e-2 and d[units == "rad"].max() < np.radians(1.0)
    assert d[units == "m"].max() > 1e-4


def test_the_default_options_are_the_documented_ones(ur5, data):
    import dataclasses

    Q, _, truth = data
    o = OpenChainOptions()
    assert (o.free, o.fix, o.length_m, o.prior_sd_m, o.prior_sd_rad, o.x0, o.joint_noise_rad) == (None,) * 7
    assert (o.sigma_pos_m, o.sigma_rot_rad, o.prior_frames, o.loss, o.eiv_steps) == (1e-3, 1e-3, False, Loss("l2"), 0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.sigma_pos_m = 1.0
    # the defaults' statement: every parameter the data see is free, weights 1/1 mm and 1/1 mrad, no prior
    rows = simulate.measure(ur5, Q, truth, "pose", 0, 0, np.random.default_rng(0))
    p = open_chain_ls(ur5, rows)
    assert np.array_equal(p.free, [n not in structurally_absent(ur5, "pose") for n in p.x_names])
    assert np.array_equal(p.x0, ur5.params.nominal) and np.allclose(p.w, 1e3, rtol=1e-15)
    assert p.prior_sd is None and p.loss == Loss("l2") and p.info.keys() == {"kind", "structurally_absent", "chain",
                                                                            "model"}


def test_noisy_joints_make_the_errors_in_variables_statement(ur5, data):
    """With joint noise the rows' residual is the first-order eliminated one (problems.errors_in_variables): the plain
    residual as the joint sd goes to 0, and never longer than it (its metric M = I + J_q S^2 J_q' >= I)."""
    Q, x, truth = data
    rows = simulate.measure(ur5, Q, truth, "position", 0, 0, np.random.default_rng(0))
    plain = open_chain_ls(ur5, rows)
    r0 = [np.asarray(plain.residual(x, plain.q[k], plain.y[k], plain.w[k])).ravel() for k in range(len(Q))]
    for sd, exact in [(1e-12, True), (1e-3, False)]:
        p = open_chain_ls(ur5, rows, OpenChainOptions(joint_noise_rad=sd))
        assert p.fingerprint == plain.fingerprint + ":eiv0" and p.info["eiv"] is True
        assert p.info["joint_noise_rad"] == (sd,) * 6 and p.q.shape == (len(Q), 12)
        assert np.array_equal(p.q[:, :6], plain.q) and np.allclose(p.q[:, 6:], sd)
        for k in range(len(Q)):
            r = np.asarray(p.residual(x, p.q[k], p.y[k], p.w[k])).ravel()
            if exact:
                assert np.allclose(r, r0[k], rtol=1e-9, atol=1e-12)
            else:
                assert np.linalg.norm(r) < np.linalg.norm(r0[k])
