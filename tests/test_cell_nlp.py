"""The cell's constraints inside the design NLP (problems/cell_nlp.py): sphere covers of the links whose distances
are lower bounds of coal's exact ones, visibility rows whose sign is the exact test's, and the UR5 with a table
designed with them. References: pinocchio's own kinematics and coal's computeDistances on the collision model,
closed-form geometry, Visibility.visible."""
import math

import numpy as np
import pytest

from kinecal.models.robots import pinocchio_configuration
from kinecal.problems.cell_nlp import CellConstraints, placements, sphere_cover, surface_points
from kinecal.problems.pose_constraints import PoseConstraints, cell_constraints
from kinecal.problems.pose_design import PoseDesign, PoseDesignOptions
from kinecal.solvers import solve
from kinecal.solvers.pose_search import MultiStart
from kinecal.studies import pose_design as study

CELL = """clearance_mm = 10
[table]
height_mm = -5
[[boxes]]
center_mm = [450, 0, 100]
size_mm = [200, 300, 200]
rpy_deg = [0, 0, 30]
[[spheres]]
center_mm = [0, -500, 400]
radius_mm = 100
"""


def _write(path, text):
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def ur5():
    return study.chain_for("ur5", "dh")


def _random(chain, n, seed):
    lo, hi = chain.skeleton.limits
    lo, hi = np.maximum(lo, -np.pi), np.minimum(hi, np.pi)
    return lo + np.random.default_rng(seed).random((n, chain.n_joints)) * (hi - lo)


def test_the_symbolic_placements_are_pinocchios(ur5):
    import casadi as ca
    import pinocchio as pin

    q = ca.SX.sym("q", ur5.n_joints)
    F = ca.Function("f", [q], placements(ur5, q))
    pm = ur5.pin_model
    data = pm.createData()
    for qq in _random(ur5, 5, 1):
        pin.forwardKinematics(pm, data, pinocchio_configuration(pm, ur5, qq))
        for i, T in enumerate(F(qq)):
            np.testing.assert_allclose(np.asarray(T), data.oMi[i].homogeneous, atol=1e-12)


def test_surface_points_cover_every_triangle_to_the_stated_spacing():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    V = rng.normal(size=(30, 3)) * 0.1
    T = np.array([rng.choice(30, 3, replace=False) for _ in range(20)])
    s = 0.01
    P = surface_points(V, T, s)
    w = rng.dirichlet(np.ones(3), size=(20, 200))  # 200 random points on each triangle
    X = np.einsum("tgk,tkd->tgd", w, V[T]).reshape(-1, 3)
    d = cKDTree(P).query(X)[0]
    assert d.max() <= s / math.sqrt(3) + 1e-12
    assert d.max() > 0.5 * s / math.sqrt(3)  # and the bound is not loose by much
    C, R = sphere_cover(P, 0.0, slab_m=0.05)  # the spheres hold every point
    assert (np.sqrt(((P[:, None, :] - C[None]) ** 2).sum(axis=2)) - R[None] <= 1e-12).any(axis=1).all()


def test_sphere_distances_are_lower_bounds_of_coals_for_every_checked_pair(ur5, tmp_path):
    """On 150 random configurations (colliding ones included) and every pair the exact checker keeps: the sphere
    covers' distance <= coal's distance (computeDistances) to rounding, and <= 0 wherever coal's is <= 0."""
    import pinocchio as pin

    c = cell_constraints(ur5, "ur5", collision=True, environment=_write(tmp_path / "cell.toml", CELL))
    col = c.collision
    cell = CellConstraints(ur5, PoseConstraints(col))
    assert {p for p, _ in cell._pair_rows} == set(col.pairs)
    pm, gm = col.model, col.geometry
    data, gd = pm.createData(), pin.GeometryData(gm)
    n_close = 0
    for q in _random(ur5, 150, 2):
        pin.computeDistances(pm, data, gm, gd, pinocchio_configuration(pm, ur5, q))
        lower = cell.capsule_distances(q)
        for k, pair in enumerate(col.pairs):
            exact = gd.distanceResults[k].min_distance
            assert lower[pair] <= max(exact, 0.0) + 1e-9, (pair, q, lower[pair], exact)
            n_close += exact < 0.05
    assert n_close > 100  # the bound was tested where it matters: near contact


def test_the_nlp_rows_are_conservative_before_loosening(ur5, tmp_path):
    """A pair's NLP row >= 0 (not loosened: the soft minimum over its sphere pairs) implies coal's distance of the
    pair >= the clearance, on random configurations; and rows < 0 do occur near contact."""
    import pinocchio as pin

    c = cell_constraints(ur5, "ur5", collision=True, environment=_write(tmp_path / "cell.toml", CELL))
    col = c.collision
    cell = CellConstraints(ur5, c)
    Q = _random(ur5, 80, 3)
    G = cell.values(Q, ur5.params.nominal)
    order = [col.pairs.index(p) for p, _ in cell._pair_rows]
    pm, gm = col.model, col.geometry
    data, gd = pm.createData(), pin.GeometryData(gm)
    allowed = 0
    for q, g in zip(Q, G):
        pin.computeDistances(pm, data, gm, gd, pinocchio_configuration(pm, ur5, q))
        exact = np.array([gd.distanceResults[k].min_distance for k in order])
        assert np.all(exact[g >= 0] >= col.clearance_m - 1e-9)
        allowed += (g >= 0).sum()
    assert 0.5 * G.size < allowed < G.size


def _margins(vis, Q):
    """The exact test's margins: distance [m] from the window, angle [rad] from the cone and the viewing limit."""
    s = vis.sensor
    Tm = vis._world_base @ vis.chain.fk_many(Q)
    S = vis.sensor_poses(Q)
    v = Tm[:, :3, 3] - S[:, :3, 3]
    d = np.linalg.norm(v, axis=1)
    cone = np.arccos(np.clip(np.einsum("ni,ni->n", v, S[:, :3, 2]) / d, -1, 1))
    n = Tm[:, :3, :3] @ np.asarray(s.marker_normal)
    view = np.arccos(np.clip(-np.einsum("ni,ni->n", n, v) / d, -1, 1))
    return np.column_stack([d - s.d_min, s.d_max - d, s.half_angle - cone, s.max_view_angle - view])


@pytest.mark.parametrize("frame,position,rpy", [("world", [1200, 0, 500], [0, -90, 0]),
                                               ("shoulder_link", [600, 0, 300], [0, -90, 0])])
def test_visibility_rows_agree_with_the_exact_test_away_from_the_boundary(ur5, tmp_path, frame, position, rpy):
    sensor = _write(tmp_path / "s.toml", f"""frame = "{frame}"
position_mm = {position}
rpy_deg = {rpy}
half_angle_deg = 40
distance_mm = [400, 1300]
[marker]
normal = [0, 0, 1]
max_angle_deg = 75
""")
    c = cell_constraints(ur5, "ur5", sensor=sensor)
    cell = CellConstraints(ur5, c)
    Q = _random(ur5, 3000, 4)
    m = _margins(c.visibility, Q)
    away = np.abs(m).min(axis=1) > 2e-3  # 2 mm, 2 mrad
    rows_ok = (cell.values(Q, ur5.params.nominal) >= 0).all(axis=1)
    exact = c.visibility.visible(Q)
    assert exact[away].sum() >= 30 and (~exact[away]).sum() >= 30
    np.testing.assert_array_equal(rows_ok[away], exact[away])


CAMERA = """position_mm = [1500, 0, 600]
rpy_deg = [0, -90, 0]
half_angle_deg = 35
distance_mm = [300, 3000]
[marker]
normal = [0, 0, 1]
max_angle_deg = 80
"""


@pytest.mark.parametrize("sensor", [False, True], ids=["table", "table+camera"])
def test_the_nlp_with_the_cell_needs_fewer_repairs_on_a_ur5_with_a_table(ur5, tmp_path, sensor):
    """The issue's case: the UR5 over a table, 10 mm clearance (and a camera whose viewing-angle limit the
    optimum presses against). With the cell's rows in the NLP, every designed pose passes the independent check
    (coal's distances on the exact model; Visibility's exact test) and fewer poses of the NLP's answers are
    refused by the exact check than without them (table, N = 12 and 2 starts: 0 of 24 against 12 of 24; at N = 20
    and 4 starts, 2 of 80 against 44 of 80)."""
    import pinocchio as pin

    env = _write(tmp_path / "table.toml", "clearance_mm = 10\n[table]\nheight_mm = -5\n")
    cam = _write(tmp_path / "camera.toml", CAMERA) if sensor else None
    c = cell_constraints(ur5, "ur5", collision=True, environment=env, sensor=cam)
    refused, designs = {}, {}
    for on in (False, True):
        ctx = PoseDesign(ur5, PoseDesignOptions(n_reference=150, constraints=c, nlp_constraints=on))
        rng = np.random.default_rng(0)
        p = ctx.problem(ctx.random(12, rng))
        sol = solve(p, MultiStart(starts=2, rng=rng))
        assert sol.success
        refused[on] = sum(sol.extra["repaired"])
        designs[on] = p.answer(sol)
    assert refused[False] >= 4 and refused[True] <= refused[False] // 4, refused
    col = c.collision
    data, gd = col.model.createData(), pin.GeometryData(col.geometry)
    for q in designs[True]:
        pin.computeDistances(col.model, data, col.geometry, gd, pinocchio_configuration(col.model, ur5, q))
        assert min(r.min_distance for r in gd.distanceResults) >= 0.010 - 1e-6
    if sensor:
        assert c.visibility.visible(designs[True]).all()
