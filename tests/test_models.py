"""Symbolic chains against pinocchio's numeric forward kinematics, and the structures against each other."""
import numpy as np
import pinocchio as pin
import pytest

from kinecal.models import ChainError, load_pinocchio_model, load_robot, pinocchio_configuration
from kinecal.models import transforms as tf
from conftest import REAL

TIAGO_URDF = f"{REAL}/tiago/tiago_48_schunk.urdf"
ROBOTS = [("ur5", None, None), ("ur10", None, None), ("panda", None, None), ("kinova", None, None),
          (TIAGO_URDF, "universe", "wrist_ft_tool_link"),
          ("tiago", "xtion_rgb_optical_frame", "wrist_ft_tool_link")]  # up the head, down the arm


def _pin_fk(pm, chain, q):
    d = pm.createData()
    pin.framesForwardKinematics(pm, d, pinocchio_configuration(pm, chain, q))
    Tb = d.oMf[pm.getFrameId(chain.skeleton.base_frame)].homogeneous
    Tt = d.oMf[pm.getFrameId(chain.skeleton.tool_frame)].homogeneous
    return np.linalg.inv(Tb) @ Tt


@pytest.mark.parametrize("robot,base,tool", ROBOTS)
def test_placement_chain_matches_pinocchio_at_nominal_and_random_parameters(robot, base, tool, rng):
    chain = load_robot(robot, base, tool, "placement")
    pm = load_pinocchio_model(robot)
    lo, hi = chain.skeleton.limits
    for _ in range(5):
        q = rng.uniform(np.maximum(lo, -3), np.minimum(hi, 3))
        assert np.abs(chain.fk(q) - _pin_fk(pm, chain, q)).max() < 1e-12
    # random placement errors: the same errors written into pinocchio's joint placements
    p = chain.params.nominal + rng.normal(size=len(chain.params)) * 0.01
    pm2 = pin.Model(pm)
    for j in chain.skeleton.joints:
        k = [chain.params.index(f"{j.name}.{c}") for c in ("x", "y", "z", "rx", "ry", "rz")]
        dT = pin.SE3(tf.mul(tf.trans(*p[k[:3]]), tf.rpy(*p[k[3:]])))
        if not j.reversed:
            pm2.jointPlacements[j.pin_index] = pm2.jointPlacements[j.pin_index] * dT
            continue
        # traversed backwards, the chain meets E before the inverse motion: ... E M(q)^-1 C^-1 ... In pinocchio's
        # forward direction that is C M(q) E^-1, an error on the child side of the joint: everything the joint
        # carries (its child joints and frames) moves by E^-1
        for c in range(1, pm2.njoints):
            if pm2.parents[c] == j.pin_index:
                pm2.jointPlacements[c] = dT.inverse() * pm2.jointPlacements[c]
        for f in pm2.frames:
            if f.parentJoint == j.pin_index and f.type != pin.FrameType.JOINT:
                f.placement = dT.inverse() * f.placement
    B = tf.mul(tf.trans(*p[0:3]), tf.rpy(*p[3:6]))
    ti = chain.params.index("tool.x")
    Tt = tf.mul(tf.trans(*p[ti:ti + 3]), tf.rpy(*p[ti + 3:ti + 6]))
    for _ in range(5):
        q = rng.uniform(np.maximum(lo, -3), np.minimum(hi, 3))
        assert np.abs(chain.fk(q, p) - B @ _pin_fk(pm2, chain, q) @ Tt).max() < 1e-12


@pytest.mark.parametrize("model", ["dh", "mdh", "xdh", "poe"])
@pytest.mark.parametrize("robot,base,tool", ROBOTS)
def test_every_structure_matches_pinocchio_at_nominal(robot, base, tool, model, rng):
    chain = load_robot(robot, base, tool, model)
    pm = load_pinocchio_model(robot)
    lo, hi = chain.skeleton.limits
    for _ in range(4):
        q = rng.uniform(np.maximum(lo, -3), np.minimum(hi, 3))
        assert np.abs(chain.fk(q) - _pin_fk(pm, chain, q)).max() < 1e-12


def test_dh_parameters_of_a_dh_table_are_recovered_and_fk_is_paul_product(rng):
    """A chain from the Stanford DH table: kinecal's DH model at random DH values equals the plain numpy product
    of Paul's matrices written out here (000 eq 2.1)."""
    chain = load_robot("stanford", model="dh")

    def A(t, d, a, al):
        ct, st, ca_, sa = np.cos(t), np.sin(t), np.cos(al), np.sin(al)
        return np.array([[ct, -st * ca_, st * sa, a * ct], [st, ct * ca_, -ct * sa, a * st], [0, sa, ca_, d], [0, 0, 0, 1]])

    p = chain.params.nominal + rng.normal(size=len(chain.params)) * 0.01
    st = chain.structure
    for _ in range(3):
        q = rng.uniform(-1, 1, chain.n_joints)
        T = st.pre.copy()
        for i, j in enumerate(chain.skeleton.joints):
            t, d, a, al = (p[chain.params.index(f"{j.name}.{c}")] for c in ("theta", "d", "a", "alpha"))
            T = T @ (A(t + q[i], d, a, al) if j.kind == "R" else A(t, d + q[i], a, al))
        T = T @ st.post
        B = tf.mul(tf.trans(*p[0:3]), tf.rpy(*p[3:6]))
        ti = chain.params.index("tool.x")
        assert np.abs(chain.fk(q, p) - B @ T @ tf.mul(tf.trans(*p[ti:ti + 3]), tf.rpy(*p[ti + 3:ti + 6]))).max() < 1e-12


def test_tree_reduction_keeps_only_the_path():
    chain = load_robot(TIAGO_URDF, "universe", "wrist_ft_tool_link")
    assert chain.joint_names == ["torso_lift_joint"] + [f"arm_{i}_joint" for i in range(1, 8)]
    assert [j.kind for j in chain.skeleton.joints] == ["P"] + ["R"] * 7
    head = load_robot("tiago", "xtion_rgb_optical_frame", "wrist_ft_tool_link")
    assert head.joint_names[:2] == ["head_2_joint", "head_1_joint"] and head.skeleton.joints[0].reversed


def test_unknown_frames_and_robots_name_the_culprit():
    with pytest.raises(ChainError, match="unknown tool frame 'tool9'"):
        load_robot("ur5", tool_frame="tool9")
    with pytest.raises(ChainError, match="unknown robot 'nosuchbot'"):
        load_robot("nosuchbot")


def test_transforms_agree_numeric_and_symbolic(rng):
    import casadi as ca

    a = rng.normal(size=3)
    x = ca.SX.sym("x", 3)
    f = ca.Function("f", [x], [tf.rpy(x[0], x[1], x[2])])
    assert np.abs(np.asarray(f(a)) - tf.rpy(*a)).max() < 1e-15
    assert np.abs(tf.rpy(*a)[:3, :3] - pin.rpy.rpyToMatrix(*a)).max() < 1e-14
    R = tf.rpy(*a)[:3, :3]
    assert np.abs(tf.rotation_log(R) - pin.log3(R)).max() < 1e-12
    g = ca.Function("g", [x], [tf.rotation_log(tf.rpy(x[0], x[1], x[2])[:3, :3])])
    assert np.abs(np.asarray(g(a)).ravel() - pin.log3(R)).max() < 1e-12
    small = np.array([1e-9, -2e-9, 3e-9])
    assert np.abs(np.asarray(g(small)).ravel() - pin.log3(tf.rpy(*small)[:3, :3])).max() < 1e-15


def test_rpy_from_matrix_is_exact_near_gimbal_lock(rng):
    for pitch in (np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-9, 0.3):
        for _ in range(5):
            r, y = rng.uniform(-3, 3, 2)
            R = tf.rx(0.1)[:3, :3] @ tf.rx(-0.1)[:3, :3] @ tf.rpy(r, pitch, y)[:3, :3]
            assert np.abs(tf.rpy(*tf.rpy_from_matrix(R))[:3, :3] - R).max() < 1e-14


def test_chain_fingerprint_is_a_value_of_the_structure():
    """Caches of functions built from a chain are keyed by its fingerprint: equal for two loads of the same chain,
    different for another structure, robot or tool point."""
    a, b = load_robot("ur5", model="dh"), load_robot("ur5", model="dh")
    assert a is not b and a.fingerprint == b.fingerprint
    others = [load_robot("ur5", model="mdh"), load_robot("ur10", model="dh"), load_robot("ur5", model="placement")]
    assert len({a.fingerprint, *(c.fingerprint for c in others)}) == 4


@pytest.mark.parametrize("many", ["fk_many", "points_many"])
def test_wrong_sized_rows_or_parameters_are_an_error_never_numbers(many):
    """A Q with an extra column or a p of the wrong length once went straight into CasADi's buffers: wrong poses
    (wide Q, long p) or a raw CasADi error (short p). Each must be a ChainError naming expected and given sizes."""
    chain = load_robot("ur5")
    f = getattr(chain, many)
    rng = np.random.default_rng(0)
    Q = rng.uniform(-1, 1, (5, chain.n_joints))
    p = np.asarray(chain.params.nominal, float)
    f(Q, p)  # the right sizes work
    with pytest.raises(ChainError, match=rf"expected 5 x {chain.n_joints} .*got 5 x {chain.n_joints + 1}"):
        f(np.hstack([Q, Q[:, :1]]), p)
    with pytest.raises(ChainError, match=rf"expected {p.size} values, got {p.size + 1}"):
        f(Q, np.append(p, 0.1))
    with pytest.raises(ChainError, match=rf"expected {p.size} values, got {p.size - 1}"):
        f(Q, p[:-1])
    with pytest.raises(ChainError, match=rf"got 5 x {chain.n_joints - 1}"):
        f(Q[:, :-1], p)
