"""Pose design on a real cell: collision-free and visible poses, in a short order (problems/pose_constraints.py,
solvers/pose_search.py, kinecal design). The checks here are independent of the design's own filter: pinocchio's
computeDistances on a geometry model built in the test (its table a box, not the design's half-space), and the
marker's placement from pinocchio's frames, not from the chain's kinematics."""
import json
import shutil
import warnings

import numpy as np
import pandas as pd
import pytest

from kinecal.problems.pose_constraints import (PoseConstraintError, cell_constraints, read_environment,
                                               read_sensor)
from kinecal.problems.pose_design import PoseDesign, PoseDesignOptions
from kinecal.solvers import MethodError, solve
from kinecal.solvers.pose_search import (ExchangeSelection, GreedySelection, joint_tour, move_times,
                                         nearest_neighbour, path_time, two_opt)
from kinecal.studies import pose_design as study
from kinecal.studies.cli import main as cli

UR5_JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
              "wrist_3_joint"]
TABLE_Z = -0.005
CLEARANCE = 0.010
CELL = f"""clearance_mm = {CLEARANCE * 1e3}
[table]
height_mm = {TABLE_Z * 1e3}
[[boxes]]
name = "fixture"
center_mm = [450, 0, 100]
size_mm = [200, 300, 200]
"""


def _write(path, text):
    path.write_text(text)
    return str(path)


class IndependentCheck:
    """The UR5's collision model from example-robot-data with every pair, minus the pairs on one joint or on a
    joint and its parent, minus the SRDF's; the table a 20 m x 20 m x 1 m box whose top is at TABLE_Z, the fixture
    a box; distances by pinocchio.computeDistances."""

    def __init__(self, with_cell=True, tool=tuple(study.TOOL_POINT[:3]), tool_radius=0.010):
        import coal
        import example_robot_data as erd
        import pinocchio as pin

        r = erd.load("ur5")
        self.model, gm = r.model, r.collision_model.copy()
        gm.removeAllCollisionPairs()  # example-robot-data may have added some already
        # the tool: a capsule from tool0 to tool0 + `tool` (tool0's axes), placed from tool0's frame in the URDF
        f = self.model.frames[self.model.getFrameId("tool0")]
        t = np.asarray(tool, float)
        if np.linalg.norm(t) > 0:
            R = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), t / np.linalg.norm(t)).matrix()
            shape, M = coal.Capsule(tool_radius, float(np.linalg.norm(t))), pin.SE3(R, t / 2)
        else:
            shape, M = coal.Sphere(tool_radius), pin.SE3.Identity()
        g = pin.GeometryObject("tool", f.parentJoint, f.placement * M, shape)
        g.parentJoint, g.parentFrame = f.parentJoint, self.model.getFrameId("tool0")
        gm.addGeometryObject(g)
        n = len(gm.geometryObjects)
        if with_cell:
            for name, size, center in (("table", (20.0, 20.0, 1.0), (0, 0, TABLE_Z - 0.5)),
                                       ("fixture", (0.2, 0.3, 0.2), (0.45, 0, 0.1))):
                gm.addGeometryObject(pin.GeometryObject(name, 0, 0, pin.SE3(np.eye(3), np.array(center, float)),
                                                        coal.Box(*size)))
        srdf = erd.robots_loader.UR5Loader().srdf_path
        disabled = set()
        import xml.etree.ElementTree as ET

        for e in ET.parse(srdf).getroot().iter("disable_collisions"):
            disabled.add(frozenset((e.get("link1"), e.get("link2"))))
        link = {g.name: self.model.frames[g.parentFrame].name for g in gm.geometryObjects}
        par = self.model.parents
        for i in range(len(gm.geometryObjects)):
            for k in range(i + 1, len(gm.geometryObjects)):
                a, b = gm.geometryObjects[i], gm.geometryObjects[k]
                ja, jb = a.parentJoint, b.parentJoint
                if ja == jb or par[ja] == jb or par[jb] == ja:
                    continue
                if i < n and k < n and frozenset((link[a.name], link[b.name])) in disabled:
                    continue
                gm.addCollisionPair(pin.CollisionPair(i, k))
        self.gm, self.gd, self.data = gm, pin.GeometryData(gm), self.model.createData()
        self.pin = pin

    def min_distance(self, q) -> float:
        self.pin.computeDistances(self.model, self.data, self.gm, self.gd, np.asarray(q, float))
        return min(r.min_distance for r in self.gd.distanceResults)


@pytest.fixture(scope="module")
def check():
    return IndependentCheck()


@pytest.fixture(scope="module")
def check0():
    """The check of a design whose measured point is tool0 itself (no --tool-mm)."""
    return IndependentCheck(tool=(0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def cell_ctx(tmp_path_factory):
    d = tmp_path_factory.mktemp("cell")
    chain = study.chain_for("ur5", "dh")
    c = cell_constraints(chain, "ur5", collision=True, environment=_write(d / "cell.toml", CELL))
    return PoseDesign(chain, PoseDesignOptions(n_reference=150, constraints=c))


# -- collision ---------------------------------------------------------------------------------------------------
def test_design_command_on_a_ur5_with_a_table_writes_collision_free_poses_in_a_short_order(tmp_path, check0, capsys,
                                                                                          recwarn):
    """The NLP (whose optimum ignores the cell: its colliding poses are repaired) and the exported CSV:
    every pose at least the clearance from everything, by the independent check; and that check does fail on
    the unconstrained design."""
    out = tmp_path / "out"
    camera = _sensor(tmp_path, "camera.toml", "world", [1500, 0, 600], [0, -90, 0], 35, [300, 3000], ([0, 0, 1], 80))
    argv = ["design", "--robot", "ur5", "--model", "dh", "--measure", "position", "--poses", "14", "--starts", "1",
            "--collision", "--environment", _write(tmp_path / "cell.toml", CELL), "--sensor", camera,
            "--test-poses", "40", "--joint-speed", "30", "--dwell", "3", "--out", str(out)]
    assert cli(argv) == 0
    df = pd.read_csv(out / "poses.csv")
    info = json.loads((out / "design.json").read_text())
    assert list(df.columns) == ["pose"] + UR5_JOINTS and len(df) == 14
    Q = df[UR5_JOINTS].to_numpy()
    dmin = np.array([check0.min_distance(q) for q in Q])
    assert dmin.min() >= CLEARANCE - 1e-6, dmin
    # visible: the camera at (1.5, 0, 0.6) m looks along -x (Ry(-90 deg) z); the point (tool0 itself: no --tool-mm)
    # from pinocchio's frames
    T = _marker_frames(Q, tool=(0.0, 0.0, 0.0))
    v = T[:, :3, 3] - [1.5, 0, 0.6]
    dist = np.linalg.norm(v, axis=1)
    assert np.all((dist >= 0.3) & (dist <= 3.0)) and np.all(-v[:, 0] / dist >= np.cos(np.deg2rad(35)) - 1e-9)
    assert np.all(-np.einsum("ni,ni->n", T[:, :3, 2], v) / dist >= np.cos(np.deg2rad(80)) - 1e-9)
    assert info["constraints"]["collision"]["clearance_mm"] == pytest.approx(10.0)
    assert "fixture" in info["constraints"]["collision"]["obstacles"]
    # the order: the CSV is the tour, its move time is what design.json says, and no longer than the design's order
    o = info["order"]
    speed = np.deg2rad(30.0)
    moves = np.max(np.abs(np.diff(Q, axis=0)), axis=1) / speed
    assert o["move_time_s"] == pytest.approx(moves.sum(), rel=1e-6)
    assert o["move_time_s"] <= o["move_time_design_order_s"] + 1e-9
    assert o["measuring_time_s"] == pytest.approx(moves.sum() + 3 * 14, rel=1e-6)
    assert o["total_joint_travel"] == pytest.approx(np.abs(np.diff(Q, axis=0)).sum(), rel=1e-6)
    assert 0 < info["predicted_rms_mm"] < info["random_predicted_rms_mm"]
    assert "every pose collision-free and visible (exact check)" in capsys.readouterr().out
    # the moves: those not reported are free at (every sixth of) the design's own samples, 2 deg apart per joint
    assert o["moves_checked"] and o["move_check_step_deg"] == 2.0
    blocked = {tuple(m) for m in o["moves_in_collision"]}
    said = [str(w.message) for w in recwarn if isinstance(w.message, study.DesignWarning)]
    assert len(said) == (1 if blocked else 0) and all(f"{a}->{b}" in said[0] for a, b in blocked)
    for i in range(len(Q) - 1):
        if (i, i + 1) not in blocked:
            k = max(1, int(np.ceil(np.max(np.abs(Q[i + 1] - Q[i])) / np.deg2rad(2.0))))
            for t in np.linspace(0, 1, k + 1)[::6]:
                assert check0.min_distance(Q[i] + t * (Q[i + 1] - Q[i])) >= CLEARANCE - 1e-6, (i, t)
    # a design without the cell: the independent check finds poses in collision
    free = tmp_path / "free"
    assert cli(argv[:argv.index("--starts")] + ["--method", "greedy", "--candidates", "100", "--test-poses", "40",
                                                "--out", str(free)]) == 0  # no --collision, no --sensor
    Qf = pd.read_csv(free / "poses.csv")[UR5_JOINTS].to_numpy()
    assert min(check0.min_distance(q) for q in Qf) < CLEARANCE


def test_selectors_never_offer_a_colliding_candidate_and_random_designs_are_rejection_sampled(cell_ctx, check):
    rng = np.random.default_rng(7)
    C = cell_ctx.lower + rng.random((150, 6)) * (cell_ctx.upper - cell_ctx.lower)  # many collide
    bad = np.array([check.min_distance(q) < CLEARANCE for q in C])
    assert 0.2 < bad.mean() < 0.9
    problem = cell_ctx.problem(C[:12], check=False)
    for search in (GreedySelection(C), ExchangeSelection(C)):
        idx = solve(problem, search).extra["indices"]
        assert not bad[idx].any() and len(set(idx.tolist())) == 12
    with pytest.raises(MethodError, match="not allowed by the design's constraints"):
        solve(problem, ExchangeSelection(C, start=np.r_[np.flatnonzero(bad)[:1], np.flatnonzero(~bad)[:11]]))
    Qr = cell_ctx.random(40, rng)
    assert min(check.min_distance(q) for q in Qr) >= CLEARANCE - 1e-6


def test_repair_replaces_exactly_the_colliding_poses_by_allowed_ones(cell_ctx, check):
    """Each replaced pose is on the segment from its start pose to it, or one of the pool's (used once); the
    others stay; all end at least the clearance from everything (independent check)."""
    from kinecal.solvers.pose_search import repair

    rng = np.random.default_rng(11)
    Q = cell_ctx.lower + rng.random((14, 6)) * (cell_ctx.upper - cell_ctx.lower)
    bad = np.array([check.min_distance(q) < CLEARANCE for q in Q])
    start, pool = cell_ctx.random(14, rng), cell_ctx.random(60, rng)
    R, k = repair(cell_ctx, Q, start, pool)
    assert k == bad.sum() > 0 and np.array_equal(R[~bad], Q[~bad])
    assert min(check.min_distance(q) for q in R) >= CLEARANCE - 1e-6
    used = []
    for i in np.flatnonzero(bad):
        d, s = Q[i] - start[i], R[i] - start[i]
        t = s @ d / (d @ d)
        on_segment = 0 <= t <= 1 and np.allclose(s, t * d, atol=1e-12)
        in_pool = np.flatnonzero(np.all(pool == R[i], axis=1))
        assert on_segment or len(in_pool) == 1
        used += in_pool.tolist()
    assert len(used) == len(set(used))


def test_the_collision_filter_agrees_with_distances_without_a_cell(tmp_path):
    """Self-collision only, clearance 0 and 30 mm: the design's filter (coal's collision test with a security
    margin) says free exactly when the independent minimum distance is at least the clearance."""
    chain = study.chain_for("ur5", "dh")
    ref = IndependentCheck(with_cell=False)
    Q = np.random.default_rng(3).uniform(-np.pi, np.pi, (80, 6))
    d = np.array([ref.min_distance(q) for q in Q])
    for mm in (0.0, 30.0):
        c = cell_constraints(chain, "ur5", collision=True, clearance_mm=mm)
        free = c.feasible(Q)
        margin = np.abs(d - mm / 1e3) > 1e-6  # leave out configurations at the clearance itself
        assert np.array_equal(free[margin], d[margin] >= mm / 1e3)
        assert 0 < free.sum() < len(Q)


def test_missing_meshes_are_named_and_package_dir_finds_them(tmp_path, capsys):
    import example_robot_data as erd

    urdf = erd.robots_loader.UR5Loader().df_path
    copy = tmp_path / "ur5_robot.urdf"
    shutil.copy(urdf, copy)  # its package://example-robot-data/... meshes are no longer next to it
    base = ["design", "--robot", str(copy), "--model", "dh", "--poses", "12", "--method", "greedy", "--candidates",
            "60", "--test-poses", "20", "--collision", "--out", str(tmp_path / "o")]
    assert cli(base) != 0
    err = capsys.readouterr().err
    assert "collision mesh(es) cannot be found" in err and "package://example-robot-data/robots/ur_description/" \
        "meshes/ur5/collision/base.stl" in err and "--package-dir example-robot-data=DIR" in err
    assert "Traceback" not in err
    share = urdf[:urdf.index("/robots/ur_description")]  # the example-robot-data package's own folder
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", study.DesignWarning)  # a blocked move of the order: not what this checks
        assert cli(base + ["--package-dir", f"example-robot-data={share}"]) == 0
        assert len(pd.read_csv(tmp_path / "o" / "poses.csv")) == 12
        # a xacro that includes it through $(find ...): one --package-dir serves the include and the meshes
        pytest.importorskip("xacro")
        xacro = _write(tmp_path / "cell.urdf.xacro", '<robot name="ur5" xmlns:xacro="http://www.ros.org/wiki/xacro">'
                       '<xacro:include filename="$(find example-robot-data)/robots/ur_description/urdf/'
                       'ur5_robot.urdf"/></robot>')
        x = base.copy()
        x[x.index(str(copy))], x[x.index(str(tmp_path / "o"))] = xacro, str(tmp_path / "x")
        assert cli(x + ["--package-dir", f"example-robot-data={share}"]) == 0
    assert pd.read_csv(tmp_path / "x" / "poses.csv").shape == (12, 7)


# -- visibility ------------------------------------------------------------------------------------------------
def _marker_frames(Q, tool=tuple(study.TOOL_POINT[:3])):
    """The measured point's frame (tool0 then `tool` [m], by default the study's offset) from pinocchio's frame
    placements."""
    import example_robot_data as erd
    import pinocchio as pin

    m = erd.load("ur5").model
    d, fid = m.createData(), m.getFrameId("tool0")
    off = np.eye(4)
    off[:3, 3] = tool
    out = []
    for q in Q:
        pin.framesForwardKinematics(m, d, q)
        out.append(d.oMf[fid].homogeneous @ off)
    return np.array(out)


def _sensor(tmp_path, name, frame, pos_mm, rpy_deg, half, dist, marker=None):
    text = f'type = "tracker"\nframe = "{frame}"\nposition_mm = {pos_mm}\nrpy_deg = {rpy_deg}\n' \
           f"half_angle_deg = {half}\ndistance_mm = {dist}\n"
    if marker:
        text += f"[marker]\nnormal = {marker[0]}\nmax_angle_deg = {marker[1]}\n"
    return _write(tmp_path / name, text)


def test_visibility_where_the_answer_is_known_by_construction(tmp_path):
    chain = study.chain_for("ur5", "dh")
    Q = np.random.default_rng(5).uniform(-np.pi, np.pi, (300, 6))
    T = _marker_frames(Q)
    p, h = T[:, :3, 3], 0.3

    def vis(path):
        return cell_constraints(chain, "ur5", sensor=path).feasible(Q)

    # a hemisphere looking down from (0, 0, h): sees exactly the points below it; looking up, exactly those above
    down = vis(_sensor(tmp_path, "down.toml", "world", [0, 0, h * 1e3], [180, 0, 0], 90, [0, 10000]))
    up = vis(_sensor(tmp_path, "up.toml", "world", [0, 0, h * 1e3], [0, 0, 0], 90, [0, 10000]))
    assert np.array_equal(down, p[:, 2] < h) and np.array_equal(up, p[:, 2] > h) and 0.2 < down.mean() < 0.8
    # the distance window of a full-sphere view: the points within 0.6 m of the base
    near = vis(_sensor(tmp_path, "near.toml", "world", [0, 0, 0], [0, 0, 0], 180, [0, 600]))
    assert np.array_equal(near, np.linalg.norm(p, axis=1) <= 0.6) and 0.1 < near.mean() < 0.9
    # the marker's normal (the tool's z axis) must face a sensor far above: visible when it points up
    far = vis(_sensor(tmp_path, "far.toml", "world", [0, 0, 1e6], [180, 0, 0], 1, [0, 2e6], ([0, 0, 1], 90)))
    clear = np.abs(T[:, 2, 2]) > 2e-3  # the point's 1 m offset from the axis tilts the direction by <= 1e-3
    assert np.array_equal(far[clear], T[clear, 2, 2] > 0) and 0.2 < far.mean() < 0.8
    # a tracker on the last link, 0.5 m along the link's y from the point and looking back at it (its z axis,
    # Rx(90 deg) z = -y): always in view inside a 0.4-0.6 m window, never inside 0.6-1.0 m
    import example_robot_data as erd

    m = erd.load("ur5").model
    X = m.frames[m.getFrameId("tool0")].placement.homogeneous  # tool0 in wrist_3_link
    c = (X @ np.r_[study.TOOL_POINT[:3], 1])[:3] + [0, 0.5, 0]  # the tracker, in wrist_3_link [m]
    on = vis(_sensor(tmp_path, "on.toml", "wrist_3_link", (c * 1e3).tolist(), [90, 0, 0], 2, [400, 600]))
    off = vis(_sensor(tmp_path, "off.toml", "wrist_3_link", (c * 1e3).tolist(), [90, 0, 0], 2, [600, 1000]))
    side = vis(_sensor(tmp_path, "side.toml", "wrist_3_link", (c * 1e3).tolist(), [0, 0, 0], 80, [400, 600]))
    assert on.all() and not off.any() and not side.any()  # looking along the link's z: the point is 90 deg off


# -- the order ----------------------------------------------------------------------------------------------------
def test_two_opt_finds_the_optimum_on_a_line_and_is_never_longer_than_its_inputs():
    rng = np.random.default_rng(2)
    v = np.array([1.0, -2.0, 0.5, 3.0, 0.0, 1.0])
    speed = np.array([0.5, 0.5, 1.0, 2.0, 1.0, 0.25])
    for _ in range(5):
        t = rng.permutation(rng.uniform(0, 1, 25))
        tour = joint_tour(t[:, None] * v, speed)
        ts = t[tour.order]
        assert np.all(np.diff(ts) > 0) or np.all(np.diff(ts) < 0)  # the points in order along the line
        assert tour.time_s == pytest.approx((t.max() - t.min()) * np.max(np.abs(v) / speed), rel=1e-12)
    for _ in range(5):
        Q = rng.uniform(-3, 3, (30, 6))
        T = move_times(Q, speed)
        brute = np.array([[max(abs(a - b) / s for a, b, s in zip(qa, qb, speed)) for qb in Q] for qa in Q])
        assert np.allclose(T, brute, rtol=0, atol=1e-14)
        tour = joint_tour(Q, speed)
        nn = min(path_time(T, nearest_neighbour(T, f)) for f in range(30))
        assert tour.time_s <= min(nn, path_time(T, np.arange(30))) + 1e-12
        assert sorted(tour.order.tolist()) == list(range(30))
        o = two_opt(T, rng.permutation(30))
        assert path_time(T, two_opt(T, o)) == pytest.approx(path_time(T, o))  # a 2-opt path stays put


def test_a_tour_avoids_refused_moves_when_it_can_and_reports_those_it_cannot():
    rng = np.random.default_rng(4)
    t = rng.permutation(np.arange(8.0))
    Q = t[:, None] * np.ones(6)  # on a line: the sorted order is the optimum, 7 s at 1 rad/s
    i3, i4 = int(np.flatnonzero(t == 3)[0]), int(np.flatnonzero(t == 4)[0])
    refused = {frozenset((i3, i4))}

    def allowed(a, b):
        ia, ib = (int(np.flatnonzero(np.all(Q == x, axis=1))[0]) for x in (a, b))
        return frozenset((ia, ib)) not in refused

    tour = joint_tour(Q, 1.0, allowed)
    edges = {frozenset(e) for e in zip(tour.order[:-1], tour.order[1:])}
    assert not edges & refused and tour.blocked == () and tour.time_s > 7.0  # the detour costs time
    assert tour.time_s == pytest.approx(path_time(move_times(Q, 1.0), tour.order))  # without the penalty
    assert joint_tour(Q, 1.0).time_s == pytest.approx(7.0)
    # every move from pose t = 0 refused: one of them must stay, and it is reported
    i0 = int(np.flatnonzero(t == 0)[0])
    refused = {frozenset((i0, k)) for k in range(8) if k != i0}
    tour = joint_tour(Q, 1.0, allowed)
    assert len(tour.blocked) >= 1 and all(i0 in b for b in tour.blocked)
    assert {frozenset(b) for b in tour.blocked} == {frozenset(e) for e in zip(tour.order[:-1], tour.order[1:])} \
        & refused


# -- bad input ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, match", [
    ("[[boxes]]\ncenter_mm = [0, 0, 0]\n", "boxes\\[0\\]: missing key 'size_mm'"),
    ("[[boxes]]\ncenter_mm = [0, 0]\nsize_mm = [1, 1, 1]\n", "'center_mm' must be a list of 3"),
    ("[[spheres]]\ncenter_mm = [0, 0, 0]\nradius_mm = -4\n", "'radius_mm' must be positive"),
    ("[tabel]\nheight_mm = 0\n", "unknown key 'tabel'"),
    ("[table]\nheight = 0\n", "\\[table\\]: unknown key 'height'"),
    ("clearance_mm = -1\n", "'clearance_mm' must not be negative"),
    ("[table\n", "not valid TOML"),
    ("# caf\xe9 in Latin-1\n", "not UTF-8 text"),
])
def test_bad_environment_files_name_the_key(tmp_path, text, match):
    path = tmp_path / "cell.toml"
    path.write_bytes(text.encode("latin-1"))  # latin-1: the non-UTF-8 case stays one byte 0xe9
    with pytest.raises(PoseConstraintError, match=match):
        read_environment(str(path))


@pytest.mark.parametrize("text, match", [
    ("position_mm = [0, 0, 0]\nhalf_angle_deg = 30\n", "missing key 'distance_mm'"),
    ("position_mm = [0, 0, 0]\nhalf_angle_deg = 30\ndistance_mm = [900, 100]\n", "near < far"),
    ("type = 'laser'\nposition_mm = [0, 0, 0]\nhalf_angle_deg = 30\ndistance_mm = [0, 1]\n", "'type' must be"),
    ("position_mm = [0, 0, 0]\nhalf_angle_deg = 30\ndistance_mm = [0, 1]\n[marker]\nnormal = [0, 0, 1]\n",
     "\\[marker\\]: missing key 'max_angle_deg'"),
    ("position_mm = [0, 0, 0]\nhalf_angle_deg = 30\ndistance_mm = [0, 1]\n[marker]\nnormal = [0, 0, 1]\n"
     "max_angle_deg = 350\n", "'max_angle_deg' must be at most 180, got 350"),
])
def test_bad_sensor_files_name_the_key(tmp_path, text, match):
    with pytest.raises(PoseConstraintError, match=match):
        read_sensor(_write(tmp_path / "s.toml", text))


def test_cli_errors_are_one_line(tmp_path, capsys):
    out = str(tmp_path / "o")
    sensor = _sensor(tmp_path, "s.toml", "camera_link", [0, 0, 0], [0, 0, 0], 30, [0, 1000])
    cases = [
        (["--sensor", sensor], "sensor frame 'camera_link': no such link in ur5 (links: "),
        (["--collision", "--clearance", "-3"], "--clearance -3.0: the minimum clearance must be a non-negative"),
        (["--measure", "pose", "--noise-deg", "0"], "--noise-deg 0.0: the rotation noise sd must be positive"),
        (["--environment", _write(tmp_path / "c.toml", CELL)], "apply with --collision"),
        (["--joint-speed", "30,30"], "--joint-speed '30,30': 2 values for 6 joints"),
        (["--robot", "puma7", "--collision"], "'puma7' has none"),
        (["--collision", "--srdf", str(tmp_path / "none.srdf")], "SRDF file not found"),
        (["--sensor", str(tmp_path)], f"sensor file {tmp_path} is a folder"),
        (["--tool-radius", "5"], "--tool-radius applies with --collision"),
        (["--collision", "--tool-radius", "-1"], "--tool-radius -1.0: the tool's radius must be a non-negative"),
        (["--sensor", _sensor(tmp_path, "away.toml", "world", [0, 0, -3000], [180, 0, 0], 5, [0, 100])],
         "configurations drawn are visible to the sensor; the reference set (identifiable parameters, column "
         "scales) needs 300"),
        (["--collision", "--environment", _write(tmp_path / "high.toml", "clearance_mm = 60\n[table]\nheight_mm = 0\n")],
         "obstacle:table ("),
    ]
    for extra, match in cases:
        assert cli(["design", "--poses", "12", "--out", out] + extra) != 0
        err = capsys.readouterr().err
        assert match in err and "Traceback" not in err, (extra, err)


# -- review of issue 21 part A -----------------------------------------------------------------------------------
def test_the_tool_from_the_flange_to_the_measured_point_is_a_collision_body(tmp_path):
    """A 400 mm tool (--tool-mm 0,0,400): the filter agrees with the independent check whose tool is a capsule of
    radius 10 mm from tool0 along the offset (placed from pinocchio's tool0 frame); many of these configurations
    are free for the robot's links alone but put the tool into the table or the fixture, and every one whose
    measured point (pinocchio's frames) lies under the table plus clearance plus radius is refused."""
    chain = study.chain_for("ur5", "dh", [0.0, 0.0, 0.4, 0.0, 0.0, 0.0])
    c = cell_constraints(chain, "ur5", collision=True, environment=_write(tmp_path / "cell.toml", CELL))
    assert c.collision.describe()["tool"] == {"radius_mm": pytest.approx(10.0), "length_mm": pytest.approx(400.0),
                                              "shape": "capsule from the flange to the measured point"}
    Q = np.random.default_rng(21).uniform(-np.pi, np.pi, (120, 6))
    with_tool, links_only = IndependentCheck(tool=(0.0, 0.0, 0.4)), IndependentCheck(tool=(0.0, 0.0, 0.0),
                                                                                      tool_radius=1e-6)
    d = np.array([with_tool.min_distance(q) for q in Q])
    d_links = np.array([links_only.min_distance(q) for q in Q])
    free = c.feasible(Q)
    margin = np.abs(d - CLEARANCE) > 1e-6
    assert np.array_equal(free[margin], d[margin] >= CLEARANCE)
    only_tool = (d_links >= CLEARANCE) & (d < CLEARANCE)
    assert only_tool.sum() >= 5, only_tool.sum()  # what the check missed before the tool was a body
    z = _marker_frames(Q, tool=(0.0, 0.0, 0.4))[:, 2, 3]
    low = z < TABLE_Z + CLEARANCE + 0.010
    assert low.sum() >= 5 and not free[low].any(), low.sum()
    thin = cell_constraints(chain, "ur5", collision=True, environment=str(tmp_path / "cell.toml"), tool_radius_mm=0)
    assert thin.feasible(Q).sum() >= free.sum()  # a thinner tool is refused less often


def test_solving_the_constrained_nlp_directly_never_gives_poses_the_cell_refuses(tmp_path):
    """Ipopt alone, on an NLP that does not see the cell (nlp_constraints=False; with it, the cell's rows are only
    an approximation): answer() raises, naming the poses; solve()'s default under constraints is MultiStart
    (which repairs them)."""
    from kinecal.problems.pose_design import PoseDesignError, pose_design
    from kinecal.solvers import Ipopt
    from kinecal.solvers.pose_search import MultiStart
    from kinecal.solvers.solve import default_method

    chain = study.chain_for("ur5", "dh")
    c = cell_constraints(chain, "ur5", collision=True, environment=_write(tmp_path / "cell.toml", CELL),
                         sensor=_sensor(tmp_path, "cam.toml", "world", [1500, 0, 600], [0, -90, 0], 35, [300, 3000]))
    opts = PoseDesignOptions(n_reference=150, constraints=c, nlp_constraints=False)
    ctx = PoseDesign(chain, opts)
    p = pose_design(chain, ctx.random(12, np.random.default_rng(0)), opts, context=ctx)
    assert isinstance(default_method(p), MultiStart)
    assert isinstance(default_method(pose_design(chain, p.configurations(p.x0), PoseDesignOptions(n_reference=150))),
                      Ipopt)  # without constraints nothing changes
    sol = solve(p, Ipopt(ipopt_options={"ipopt.max_iter": 60}))
    bad = ~ctx.feasible(p.configurations(sol.x))
    assert bad.sum() >= 1  # the NLP's optimum leaves the cell's allowed set
    with pytest.raises(PoseDesignError, match=f"{int(bad.sum())} of 12 designed poses are not allowed"):
        p.answer(sol)


def test_repair_then_exchange_never_chooses_a_pose_twice(tmp_path):
    """The reviewer's case (seed 0): DETMAX over the repaired design and the whole pool chose a pool row the
    repair had already copied."""
    from kinecal.solvers.pose_search import repair_and_polish

    chain = study.chain_for("ur5", "dh")
    c = cell_constraints(chain, "ur5", collision=True,
                         environment=_write(tmp_path / "cell.toml", CELL.replace("450, 0, 100", "500, 0, 100")),
                         sensor=_sensor(tmp_path, "cam.toml", "world", [1500, 0, 600], [0, -90, 0], 35, [300, 3000],
                                        ([0, 0, 1], 80)))
    ctx = PoseDesign(chain, PoseDesignOptions(n_reference=150, constraints=c))
    rng = np.random.default_rng(0)
    Q = ctx.lower + rng.random((40, 6)) * (ctx.upper - ctx.lower)
    start, pool = ctx.random(40, rng), ctx.random(800, rng)
    R, k = repair_and_polish(ctx, Q, start, pool)
    assert k > 0 and ctx.feasible(R).all()
    gaps = np.abs(R[:, None] - R[None]).max(axis=2) + np.eye(40)
    assert gaps.min() > 1e-9


def test_bodies_the_chain_does_not_move_apart_are_not_checked_against_each_other(tmp_path):
    """TIAGo's arm chain (torso and arm joints; fingers, head and wheels outside it): a finger and the hand's
    safety box, a wheel and the floor never move relative to each other and are skipped (design.json lists
    them); every skipped pair keeps its relative placement (pinocchio's geometry placements) when the chain's
    joints change; and collision-free configurations now exist."""
    import pinocchio as pin

    from kinecal.models.robots import pinocchio_configuration

    chain = study.chain_for("tiago", "dh")
    c = cell_constraints(chain, "tiago", collision=True,
                         environment=_write(tmp_path / "floor.toml", "[table]\nname = 'floor'\nheight_mm = 0\n"))
    col = c.collision
    skipped = {frozenset(p) for p in col.describe()["pairs_skipped_not_moved_by_chain"]}
    assert frozenset(("wheel_right_link_0", "obstacle:floor")) in skipped
    assert any("hand_safety_box_0" in p and any("thumb" in n for n in p) for p in skipped)
    assert not skipped & {frozenset(p) for p in col.pairs}
    gm = col.geometry
    gd = pin.GeometryData(gm)
    idx = {g.name: i for i, g in enumerate(gm.geometryObjects)}
    lo, hi = chain.skeleton.limits
    placements = []
    for q in np.random.default_rng(4).uniform(lo, hi, (2, chain.n_joints)):
        pin.updateGeometryPlacements(col.model, col.model.createData(), gm, gd,
                                     pinocchio_configuration(col.model, chain, q))
        placements.append([gd.oMg[i].copy() for i in range(len(gm.geometryObjects))])
    for a, b in map(tuple, skipped):
        rel = [(P[idx[a]].inverse() * P[idx[b]]).homogeneous for P in placements]
        assert np.allclose(rel[0], rel[1], atol=1e-9), (a, b)
    Q = np.random.default_rng(0).uniform(lo, hi, (60, chain.n_joints))
    assert c.feasible(Q).mean() > 0.2


@pytest.mark.parametrize("method", ["exchange", "nlp"])
def test_design_command_for_pose_data_in_a_cell_writes_collision_free_poses(tmp_path, check0, method):
    """--measure pose (6D data of tool0) under the cell's collision constraints: the selectors choose allowed
    candidates, the NLP's MultiStart repairs; every pose at least the clearance from everything by the independent
    check, and the design still beats random sets under the same constraints."""
    out = tmp_path / "out"
    argv = ["design", "--robot", "ur5", "--model", "dh", "--measure", "pose", "--poses", "10", "--method", method,
            "--starts", "1", "--collision", "--environment", _write(tmp_path / "cell.toml", CELL),
            "--test-poses", "30", "--out", str(out)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", study.DesignWarning)  # a blocked move of the order: not what this checks
        assert cli(argv) == 0
    Q = pd.read_csv(out / "poses.csv")[UR5_JOINTS].to_numpy()
    info = json.loads((out / "design.json").read_text())
    assert len(Q) == 10 and info["measure"] == "pose"
    assert min(check0.min_distance(q) for q in Q) >= CLEARANCE - 1e-6
    assert info["gain_random_over_design"] > 1 and info["gain_random_over_design_rot"] > 1
