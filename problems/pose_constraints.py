"""Which poses a real cell allows: collision-free (self and environment) and visible to the sensor.

A pose-design constraint is a filter on joint configurations: ``PoseConstraints.feasible(Q)`` -> one bool per row
of Q (N x n, the chain's joints, rad). It combines

- ``CollisionCheck``: the robot's collision geometry from its URDF (pinocchio GeometryModel, distances by coal),
  the pairs of every two geometries except those on one joint or on a joint and its parent (adjacent links), those
  that never move relative to each other (both on the fixed base), and those an SRDF disables
  (``<disable_collisions>``); plus obstacles (``Environment``: boxes, spheres, a table plane, in the URDF's world
  frame) against every geometry the chain moves. Pairs whose relative placement the chain's joints do not change
  (the same chain joints above both: a gripper's fingers and its palm, a mobile base and the table; joints outside
  the chain stay at their neutral values) are skipped and listed (``skipped``). The tool is a body of its own on the
  flange's link: a capsule of radius ``tool_radius_m`` from the flange to the measured point (a sphere when the two
  coincide), checked against the obstacles and the non-adjacent links. Not checked: a tool of another shape than
  that capsule, cables and hoses, joints outside the chain away from neutral. A configuration is feasible when
  every pair is at least ``clearance_m`` apart: coal's collision test with that security margin (a pair closer
  than the margin is a collision), exact on the meshes (the robot's links are not approximated by capsules).
- ``Visibility``: a camera or tracker (``Sensor``) at a pose in the world or on a robot link sees the marker (the
  chain's measured point p) when, with c the sensor's origin and a its optical axis (the sensor frame's z),
      d_min <= |p - c| <= d_max,   angle(p - c, a) <= half_angle,   angle(n, c - p) <= max_view_angle,
  n the marker's normal (given in the tool frame) in the world. Without a marker normal the last test is skipped.

Both are read from small TOML files (``read_environment``, ``read_sensor``; lengths in mm, angles in degrees at
this edge, metres and radians inside), with errors that name the file and the key. The searches of
solvers/pose_search.py use ``feasible`` as a filter (candidates, random starts) and repair the NLP's infeasible poses.
"""
from __future__ import annotations

import hashlib
import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from .pose_design import PoseDesignError


class PoseConstraintError(PoseDesignError):
    """A cell description that cannot be used: bad TOML (names the key), unknown link, missing meshes, ..."""


# -- the files -----------------------------------------------------------------------------------------------------
def _read_toml(path, what):
    import tomllib

    if os.path.isdir(path):
        raise PoseConstraintError(f"{what} file {path} is a folder; give the TOML file")
    if not os.path.isfile(path):
        raise PoseConstraintError(f"{what} file not found: {path}")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except UnicodeDecodeError as e:  # tomllib decodes the bytes as UTF-8 before parsing
        raise PoseConstraintError(f"{path}: not UTF-8 text (byte {e.start}: {e.reason}), so not TOML") from None
    except tomllib.TOMLDecodeError as e:
        raise PoseConstraintError(f"{path}: not valid TOML ({e})") from None


def _keys(d, where, required, optional=()):
    if not isinstance(d, dict):
        raise PoseConstraintError(f"{where}: expected a table of keys, got {type(d).__name__}")
    unknown = [k for k in d if k not in required and k not in optional]
    if unknown:
        raise PoseConstraintError(f"{where}: unknown key '{unknown[0]}' (allowed: {', '.join(required + optional)})")
    missing = [k for k in required if k not in d]
    if missing:
        raise PoseConstraintError(f"{where}: missing key '{missing[0]}'")


def _number(d, key, where, positive=False, nonnegative=False):
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise PoseConstraintError(f"{where}: '{key}' must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise PoseConstraintError(f"{where}: '{key}' must be positive, got {v}")
    if nonnegative and v < 0:
        raise PoseConstraintError(f"{where}: '{key}' must not be negative, got {v}")
    return float(v)


def _vector(d, key, where, n=3, positive=False):
    v = d[key]
    if (not isinstance(v, list) or len(v) != n
            or any(isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) for t in v)):
        raise PoseConstraintError(f"{where}: '{key}' must be a list of {n} finite numbers, got {v!r}")
    if positive and min(v) <= 0:
        raise PoseConstraintError(f"{where}: '{key}' must be positive, got {v}")
    return np.array(v, float)


def _rotation(rpy):
    """R = Rz(yaw) Ry(pitch) Rx(roll) (URDF's rpy convention)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


@dataclass(frozen=True)
class Obstacle:
    """kind 'box' (size: full side lengths [m]), 'sphere' (radius [m]) or 'table' (the half-space z <= height)
    at center [m] with rotation R (world frame)."""
    name: str
    kind: str
    center: tuple
    rotation: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    size: tuple = ()
    radius: float = 0.0


@dataclass(frozen=True)
class Environment:
    obstacles: tuple = ()
    clearance_m: float | None = None  # the file's minimum clearance, if it gives one


def read_environment(path) -> Environment:
    """The obstacles of a cell file (TOML, world frame of the URDF, mm and degrees)::

        clearance_mm = 10                  # optional: minimum distance between any two checked bodies
        [table]                            # optional: the half-space below z = height_mm
        height_mm = -2
        [[boxes]]
        name = "fixture"                   # optional
        center_mm = [600, 0, 150]
        size_mm = [200, 300, 300]          # full side lengths
        rpy_deg = [0, 0, 30]               # optional
        [[spheres]]
        center_mm = [0, -600, 400]
        radius_mm = 100
    """
    d = _read_toml(path, "environment")
    _keys(d, path, (), ("clearance_mm", "table", "boxes", "spheres"))
    obs = []
    if "table" in d:
        where = f"{path}: [table]"
        _keys(d["table"], where, ("height_mm",), ("name",))
        obs.append(Obstacle(str(d["table"].get("name", "table")), "table",
                            (0.0, 0.0, _number(d["table"], "height_mm", where) / 1e3)))
    for kind, key in (("box", "boxes"), ("sphere", "spheres")):
        items = d.get(key, [])
        if not isinstance(items, list):
            raise PoseConstraintError(f"{path}: '{key}' must be an array of tables ([[{key}]])")
        for i, it in enumerate(items):
            where = f"{path}: {key}[{i}]"
            req = ("center_mm", "size_mm") if kind == "box" else ("center_mm", "radius_mm")
            _keys(it, where, req, ("name", "rpy_deg"))
            rpy = np.deg2rad(_vector(it, "rpy_deg", where)) if "rpy_deg" in it else np.zeros(3)
            obs.append(Obstacle(
                str(it.get("name", f"{kind}{i}")), kind, tuple(_vector(it, "center_mm", where) / 1e3),
                tuple(map(tuple, _rotation(rpy))),
                size=tuple(_vector(it, "size_mm", where, positive=True) / 1e3) if kind == "box" else (),
                radius=_number(it, "radius_mm", where, positive=True) / 1e3 if kind == "sphere" else 0.0))
    names = [o.name for o in obs]
    dup = [n for n in names if names.count(n) > 1]
    if dup:
        raise PoseConstraintError(f"{path}: two obstacles are named '{dup[0]}'")
    clearance = _number(d, "clearance_mm", path, nonnegative=True) / 1e3 if "clearance_mm" in d else None
    return Environment(tuple(obs), clearance)


@dataclass(frozen=True)
class Sensor:
    """A camera or tracker: its frame (origin, optical axis = z) is `placement` (4x4) in `frame` ('world' or a
    link of the URDF); it sees points at distances [d_min, d_max] [m] within `half_angle` [rad] of its axis;
    `marker_normal` (tool frame, unit) and `max_view_angle` [rad] limit the viewing angle (None: not checked)."""
    kind: str
    frame: str
    placement: tuple
    half_angle: float
    d_min: float
    d_max: float
    marker_normal: tuple | None = None
    max_view_angle: float | None = None


SENSOR_KINDS = ("camera", "tracker")


def read_sensor(path) -> Sensor:
    """A sensor file (TOML, mm and degrees)::

        type = "camera"                    # or "tracker"
        frame = "world"                    # or a link of the URDF the sensor is mounted on
        position_mm = [1500, 0, 1000]      # the sensor's origin in that frame
        rpy_deg = [0, -120, 0]             # its orientation; the optical axis is the rotated z axis
        half_angle_deg = 35                # field of view: the half-angle of the cone around the axis
        distance_mm = [400, 3000]          # the distance window
        [marker]                           # optional
        normal = [0, 0, 1]                 # the marker's normal in the tool frame
        max_angle_deg = 70                 # the largest angle between it and the direction to the sensor
    """
    d = _read_toml(path, "sensor")
    _keys(d, path, ("position_mm", "half_angle_deg", "distance_mm"), ("type", "frame", "rpy_deg", "marker"))
    kind = d.get("type", "camera")
    if kind not in SENSOR_KINDS:
        raise PoseConstraintError(f"{path}: 'type' must be one of {', '.join(SENSOR_KINDS)}, got {kind!r}")
    frame = d.get("frame", "world")
    if not isinstance(frame, str) or not frame:
        raise PoseConstraintError(f"{path}: 'frame' must be 'world' or a link name, got {frame!r}")
    T = np.eye(4)
    T[:3, 3] = _vector(d, "position_mm", path) / 1e3
    if "rpy_deg" in d:
        T[:3, :3] = _rotation(np.deg2rad(_vector(d, "rpy_deg", path)))
    half = _number(d, "half_angle_deg", path, positive=True)
    if half > 180:
        raise PoseConstraintError(f"{path}: 'half_angle_deg' must be at most 180, got {half}")
    dist = _vector(d, "distance_mm", path, n=2)
    if dist[0] < 0 or dist[0] >= dist[1]:
        raise PoseConstraintError(f"{path}: 'distance_mm' must be [near, far] with 0 <= near < far, got "
                                  f"{dist.tolist()}")
    normal = max_angle = None
    if "marker" in d:
        where = f"{path}: [marker]"
        _keys(d["marker"], where, ("normal", "max_angle_deg"))
        n = _vector(d["marker"], "normal", where)
        if np.linalg.norm(n) == 0:
            raise PoseConstraintError(f"{where}: 'normal' must not be zero")
        normal = tuple(n / np.linalg.norm(n))
        max_deg = _number(d["marker"], "max_angle_deg", where, positive=True)
        if max_deg > 180:  # an angle between two directions is at most 180 degrees: 350 would act as 10
            raise PoseConstraintError(f"{where}: 'max_angle_deg' must be at most 180, got {max_deg}")
        max_angle = math.radians(max_deg)
    return Sensor(kind, frame, tuple(map(tuple, T.tolist())), math.radians(half), float(dist[0]) / 1e3,
                  float(dist[1]) / 1e3, None if normal is None else tuple(float(v) for v in normal), max_angle)


TOOL_RADIUS_MM = 10.0  # default radius of the tool's capsule (flange to measured point) in the collision check

# -- the robot's collision geometry ------------------------------------------------------------------------------
def parse_package_dirs(items) -> dict:
    """{package: folder} of ``PKG=DIR`` texts (the calibrate job's --package-dir parsing)."""
    from kinecal.models.xacro_input import XacroError, parse_package_dirs as parse

    try:
        return parse(items)
    except XacroError as e:
        raise PoseConstraintError(str(e)) from None


def resolve_meshes(urdf_path: str, package_dirs: dict) -> tuple[str, list]:
    """(the URDF's text with every collision mesh's file name made absolute, [the collision mesh references that
    cannot be found]).
    ``package://PKG/rest`` is DIR/rest for PKG=DIR of `package_dirs`; a relative name is relative to the URDF's
    folder."""
    tree = ET.parse(urdf_path)
    root_dir = os.path.dirname(os.path.abspath(urdf_path))
    missing = []
    meshes = [m for c in tree.getroot().iter("collision") for m in c.iter("mesh")]  # visual meshes: not needed
    for mesh in meshes:
        ref = mesh.get("filename", "")
        path = None
        m = re.match(r"package://([^/]+)/(.*)", ref)
        if m:
            if m.group(1) in package_dirs:
                path = os.path.join(package_dirs[m.group(1)], m.group(2))
        elif ref.startswith("file://"):
            path = ref[len("file://"):]
        else:
            path = os.path.join(root_dir, ref)
        if path is None or not os.path.isfile(path):
            if ref not in missing:
                missing.append(ref)
        else:
            mesh.set("filename", os.path.abspath(path))
    return ET.tostring(tree.getroot(), encoding="unicode"), missing


def robot_collision_model(robot: str, pin_model, package_dirs=None):
    """(pinocchio GeometryModel of the collision geometry, the SRDF that comes with the robot or None) of an
    example-robot-data name or a URDF path; PoseConstraintError naming the meshes that cannot be found."""
    import pinocchio as pin

    robot = str(robot)
    dirs = package_dirs if isinstance(package_dirs, dict) else parse_package_dirs(package_dirs)
    if robot.endswith(".urdf"):
        text, missing = resolve_meshes(robot, dirs)
        if missing:
            pk = sorted({m.split("/")[2] for m in missing if m.startswith("package://")})
            hint = f"; say where with --package-dir {pk[0]}=DIR" if pk else ""
            raise PoseConstraintError(f"{robot}: {len(missing)} collision mesh(es) cannot be found: "
                                      f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}{hint}")
        try:
            gm = pin.buildGeomFromUrdfString(pin_model, text, pin.COLLISION)
        except (RuntimeError, ValueError) as e:
            raise PoseConstraintError(f"{robot}: cannot read the collision geometry ({e})") from None
        if not len(gm.geometryObjects):
            raise PoseConstraintError(f"{robot}: no <collision> geometry in the URDF, nothing to check")
        return gm, None
    import example_robot_data as erd

    try:
        loaded, _, _, srdf = erd.robots_loader.load_full(robot)
    except ValueError:
        raise PoseConstraintError(f"--collision needs a URDF with collision geometry or an example-robot-data "
                                  f"name; '{robot}' has none (a DH table or a built-in arm)") from None
    if not len(loaded.collision_model.geometryObjects):
        raise PoseConstraintError(f"{robot}: its description has no collision geometry")
    return loaded.collision_model, (srdf if srdf and os.path.isfile(srdf) else None)


class CollisionCheck:
    """Self- and environment-collision test of a chain's configurations (module docstring).

    ``pairs``: the checked (name, name) pairs; ``colliding(q)``: the pairs closer than the clearance at one
    configuration; ``free(Q)``: one bool per configuration."""

    def __init__(self, chain, geometry, srdf=None, environment: Environment | None = None, clearance_m=0.0,
                 tool_radius_m=0.01):
        import coal
        import pinocchio as pin

        if chain.pin_model is None:
            raise PoseConstraintError(f"{chain.name}: collision checks need a robot from a URDF (no pinocchio model)")
        if not (math.isfinite(clearance_m) and clearance_m >= 0):
            raise PoseConstraintError(f"clearance {clearance_m * 1e3} mm: must be a non-negative finite number")
        if not (math.isfinite(tool_radius_m) and tool_radius_m >= 0):
            raise PoseConstraintError(f"tool radius {tool_radius_m * 1e3} mm: must be a non-negative finite number")
        self.chain, self.model, self.clearance_m = chain, chain.pin_model, float(clearance_m)
        self.tool_radius_m = float(tool_radius_m)
        self.srdf = srdf
        gm = geometry.copy()
        gm.removeAllCollisionPairs()
        parents = self.model.parents
        moved = self._moved_by(chain)
        # the tool: the segment from the flange to the measured point, a capsule of tool_radius_m on the last link
        j_tool, M_tool, shape_tool, self.tool_length_m = self._tool_body(chain, coal, pin)
        tool = pin.GeometryObject("tool", j_tool, M_tool, shape_tool)
        tool.parentJoint, tool.parentFrame = j_tool, self.model.getFrameId(chain.skeleton.tool_frame)
        k_tool = gm.addGeometryObject(tool)
        n_robot = len(gm.geometryObjects)  # the robot's geometries and the tool
        self.skipped = []  # (name, name) pairs whose relative placement the chain's joints do not change
        objs = gm.geometryObjects
        for i in range(n_robot):
            for k in range(i + 1, n_robot):
                a, b = objs[i].parentJoint, objs[k].parentJoint
                if a == b or parents[a] == b or parents[b] == a:
                    continue  # adjacent links
                if moved[a] == moved[b]:  # no chain joint between them: they never move apart
                    self.skipped.append((objs[i].name, objs[k].name))
                    continue
                gm.addCollisionPair(pin.CollisionPair(i, k))
        if srdf is not None:
            if not os.path.isfile(srdf):
                raise PoseConstraintError(f"SRDF file not found: {srdf}")
            try:
                pin.removeCollisionPairs(self.model, gm, str(srdf), False)
            except (RuntimeError, ValueError) as e:
                raise PoseConstraintError(f"{srdf}: cannot apply the SRDF's disabled pairs ({e})") from None
        self.environment = environment or Environment()
        for o in self.environment.obstacles:
            if o.kind == "table":
                shape, M = coal.Halfspace(np.array([0.0, 0.0, 1.0]), o.center[2]), pin.SE3.Identity()
            else:
                shape = coal.Box(*o.size) if o.kind == "box" else coal.Sphere(o.radius)
                M = pin.SE3(np.array(o.rotation), np.array(o.center))
            k = gm.addGeometryObject(pin.GeometryObject(f"obstacle:{o.name}", 0, 0, M, shape))
            for i in range(n_robot):
                if moved[gm.geometryObjects[i].parentJoint]:  # geometry the chain does not move stays where it is
                    gm.addCollisionPair(pin.CollisionPair(i, k))
                else:
                    self.skipped.append((gm.geometryObjects[i].name, f"obstacle:{o.name}"))
        assert k_tool < n_robot
        self.geometry = gm
        self.pairs = tuple((gm.geometryObjects[cp.first].name, gm.geometryObjects[cp.second].name)
                           for cp in gm.collisionPairs)
        self._data = self.model.createData()
        self._gdata = pin.GeometryData(gm)
        for req in self._gdata.collisionRequests:
            req.security_margin = self.clearance_m  # closer than the clearance counts as a collision

    @staticmethod
    def _moved_by(chain) -> list:
        """Per pinocchio joint: the frozenset of the chain's joints on its path from the root (the joints that move
        it). Two bodies with the same set never move relative to each other (the other joints stay neutral)."""
        pm = chain.pin_model
        ours = {j.pin_index for j in chain.skeleton.joints}
        out = [frozenset()] * pm.njoints
        for i in range(1, pm.njoints):
            out[i] = out[pm.parents[i]] | ({i} if i in ours else set())
        return out

    def _tool_body(self, chain, coal, pin):
        """(parent joint, placement in it, coal shape, length [m]) of the tool: a capsule of radius tool_radius_m
        from the flange (the chain's tool frame) to the measured point (the chain's kinematics), or a sphere at the
        point when the two coincide. The point's placement in the joint frame is taken from the chain at the middle
        of the limits and checked at a second configuration (the chain and the URDF must agree)."""
        from kinecal.models.robots import pinocchio_configuration

        pm, sk = chain.pin_model, chain.skeleton
        if not pm.existFrame(sk.tool_frame) or not pm.existFrame(sk.base_frame):
            raise PoseConstraintError(f"{chain.name}: frames '{sk.base_frame}' / '{sk.tool_frame}' are not in the "
                                      f"URDF: cannot place the tool for the collision check")
        f_tool, f_base = pm.getFrameId(sk.tool_frame), pm.getFrameId(sk.base_frame)
        j = pm.frames[f_tool].parentJoint
        data = pm.createData()
        lo, hi = (np.asarray(v, float) for v in sk.limits)
        lo, hi = np.where(np.isfinite(lo), lo, -np.pi), np.where(np.isfinite(hi), hi, np.pi)
        pts = []
        for t in (0.5, 0.3):
            q = lo + t * (hi - lo)
            pin.framesForwardKinematics(pm, data, pinocchio_configuration(pm, chain, q))
            T = data.oMf[f_base].homogeneous @ chain.fk_many(q[None])[0]  # the measured point in the world
            pts.append(np.linalg.solve(data.oMi[j].homogeneous, T)[:3, 3])
        if np.max(np.abs(pts[0] - pts[1])) > 1e-6:
            raise PoseConstraintError(f"{chain.name}: the chain's measured point does not stay fixed on the link of "
                                      f"'{sk.tool_frame}' (its kinematics differ from the URDF's): cannot place the "
                                      f"tool for the collision check")
        a, b = pm.frames[f_tool].placement.translation, pts[0]
        d = b - a
        length = float(np.linalg.norm(d))
        if length < 1e-9:
            return j, pin.SE3(np.eye(3), b), coal.Sphere(max(self.tool_radius_m, 1e-9)), 0.0
        z = d / length  # coal's capsule lies along its z axis, centred on its origin
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        return j, pin.SE3(R, 0.5 * (a + b)), coal.Capsule(self.tool_radius_m, length), length

    def _full(self, q):
        from kinecal.models.robots import pinocchio_configuration

        return pinocchio_configuration(self.model, self.chain, q)

    def colliding(self, q) -> list:
        """The (name, name) pairs closer than the clearance at configuration q (the chain's joints)."""
        import pinocchio as pin

        pin.computeCollisions(self.model, self._data, self.geometry, self._gdata, self._full(q), False)
        return [self.pairs[k] for k, r in enumerate(self._gdata.collisionResults) if r.isCollision()]

    def free(self, Q) -> np.ndarray:
        import pinocchio as pin

        Q = np.atleast_2d(np.asarray(Q, float))
        out = np.empty(len(Q), bool)
        for i, q in enumerate(Q):
            out[i] = not pin.computeCollisions(self.model, self._data, self.geometry, self._gdata, self._full(q),
                                               True)
        return out

    def path_free(self, qa, qb, step_rad: float = np.deg2rad(2.0)) -> bool:
        """Is the straight joint-space move from qa to qb free at samples no more than `step_rad` apart in every
        joint (both ends included)? A sampled check: between samples a link moves up to its distance from the
        joint axis times the step."""
        qa, qb = np.asarray(qa, float), np.asarray(qb, float)
        k = max(1, int(np.ceil(np.max(np.abs(qb - qa)) / step_rad)))
        return bool(self.free(qa + np.linspace(0.0, 1.0, k + 1)[:, None] * (qb - qa)).all())

    def describe(self) -> dict:
        return {"pairs_checked": [list(p) for p in self.pairs], "clearance_mm": self.clearance_m * 1e3,
                "tool": {"radius_mm": self.tool_radius_m * 1e3, "length_mm": self.tool_length_m * 1e3,
                         "shape": "capsule from the flange to the measured point" if self.tool_length_m else
                         "sphere at the measured point"},
                "pairs_skipped_not_moved_by_chain": [list(p) for p in self.skipped],
                "srdf": None if self.srdf is None else os.path.basename(str(self.srdf)),
                "obstacles": [o.name for o in self.environment.obstacles]}


class Visibility:
    """Is the chain's measured point seen by `sensor` at a configuration (module docstring)."""

    def __init__(self, chain, sensor: Sensor):
        import pinocchio as pin

        self.chain, self.sensor = chain, sensor
        pm = chain.pin_model
        self._link = None
        if sensor.frame != "world":
            if pm is None or not pm.existFrame(sensor.frame):
                links = [] if pm is None else [f.name for f in pm.frames if f.type == pin.FrameType.BODY]
                raise PoseConstraintError(f"sensor frame '{sensor.frame}': no such link in {chain.name} (links: "
                                          f"{', '.join(links) if links else 'none, a DH table: use frame = world'})")
            self._link = pm.getFrameId(sensor.frame)
        # the chain's kinematics are in its base frame: place that frame in the URDF's world
        self._world_base = np.eye(4)
        if pm is not None and chain.skeleton.base_frame in [f.name for f in pm.frames]:
            d = pm.createData()
            pin.framesForwardKinematics(pm, d, pin.neutral(pm))
            self._world_base = d.oMf[pm.getFrameId(chain.skeleton.base_frame)].homogeneous
        self._pm = pm
        self._data = None if pm is None else pm.createData()

    def sensor_poses(self, Q) -> np.ndarray:
        """N x 4 x 4 sensor frames in the world."""
        import pinocchio as pin

        T = np.array(self.sensor.placement)
        if self._link is None:
            return np.broadcast_to(T, (len(Q), 4, 4))
        from kinecal.models.robots import pinocchio_configuration

        out = np.empty((len(Q), 4, 4))
        for i, q in enumerate(Q):
            pin.framesForwardKinematics(self._pm, self._data, pinocchio_configuration(self._pm, self.chain, q))
            out[i] = self._data.oMf[self._link].homogeneous @ T
        return out

    def visible(self, Q) -> np.ndarray:
        Q = np.atleast_2d(np.asarray(Q, float))
        Tm = self._world_base @ self.chain.fk_many(Q)  # the measured point's frame in the world
        S = self.sensor_poses(Q)
        v = Tm[:, :3, 3] - S[:, :3, 3]
        dist = np.linalg.norm(v, axis=1)
        s = self.sensor
        ok = (dist >= s.d_min) & (dist <= s.d_max)
        cos_axis = np.einsum("ni,ni->n", v, S[:, :3, 2]) / np.maximum(dist, 1e-300)
        ok &= cos_axis >= math.cos(s.half_angle) - 1e-12
        if s.marker_normal is not None:
            n = Tm[:, :3, :3] @ np.asarray(s.marker_normal)
            ok &= -np.einsum("ni,ni->n", n, v) / np.maximum(dist, 1e-300) >= math.cos(s.max_view_angle) - 1e-12
        return ok

    def describe(self) -> dict:
        s = self.sensor
        return {"type": s.kind, "frame": s.frame, "half_angle_deg": math.degrees(s.half_angle),
                "distance_mm": [s.d_min * 1e3, s.d_max * 1e3],
                "max_view_angle_deg": None if s.max_view_angle is None else math.degrees(s.max_view_angle)}


@dataclass(frozen=True)
class PoseConstraints:
    """The filter of a design: ``feasible(Q)`` (collision-free and visible; each part optional)."""
    collision: CollisionCheck | None = None
    visibility: Visibility | None = None
    key: str = field(default="", compare=True)

    def __post_init__(self):
        if not self.key:  # what the design context's cache key sees (repr): the content, never id()
            h = hashlib.sha256(repr((None if self.collision is None else (self.collision.pairs,
                                                                           self.collision.clearance_m,
                                                                           self.collision.tool_radius_m,
                                                                           self.collision.tool_length_m,
                                                                           self.collision.environment),
                                     None if self.visibility is None else self.visibility.sensor)).encode())
            object.__setattr__(self, "key", h.hexdigest()[:16])

    def __repr__(self):
        return f"PoseConstraints({self.key})"

    def feasible(self, Q) -> np.ndarray:
        Q = np.atleast_2d(np.asarray(Q, float))
        ok = np.ones(len(Q), bool)
        if self.visibility is not None:
            ok &= self.visibility.visible(Q)  # cheap: before the collision test
        if self.collision is not None:
            idx = np.flatnonzero(ok)
            ok[idx] = self.collision.free(Q[idx])
        return ok

    def reasons(self, Q, top: int = 3) -> str:
        """Why configurations Q fail, most frequent first ('not visible (n)', 'a / b closer than the clearance
        (n)'), for an error message."""
        Q = np.atleast_2d(np.asarray(Q, float))
        counts = {}
        if self.visibility is not None:
            counts["not visible"] = int((~self.visibility.visible(Q)).sum())
        if self.collision is not None:
            for q in Q:
                for a, b in self.collision.colliding(q):
                    counts[f"{a} / {b}"] = counts.get(f"{a} / {b}", 0) + 1
        items = sorted(((n, k) for k, n in counts.items() if n), reverse=True)[:top]
        return ", ".join(f"{k} ({n} of {len(Q)})" for n, k in items)

    def describe(self) -> dict:
        return {"collision": None if self.collision is None else self.collision.describe(),
                "visibility": None if self.visibility is None else self.visibility.describe()}


def cell_constraints(chain, robot, collision=False, environment=None, sensor=None, clearance_mm=None, srdf=None,
                     package_dirs=None, tool_radius_mm=None) -> PoseConstraints | None:
    """The PoseConstraints of `kinecal design`'s options (None when none is asked): `environment` and `sensor`
    are TOML paths, `clearance_mm` overrides the environment file's (default 0), `tool_radius_mm` is the radius of
    the tool's capsule from the flange to the measured point (default TOOL_RADIUS_MM)."""
    if tool_radius_mm is not None and not (math.isfinite(tool_radius_mm) and tool_radius_mm >= 0):
        raise PoseConstraintError(f"--tool-radius {tool_radius_mm}: the tool's radius must be a non-negative number "
                                  f"of mm")
    if not collision and tool_radius_mm is not None:
        raise PoseConstraintError("--tool-radius applies with --collision")
    if clearance_mm is not None and not (math.isfinite(clearance_mm) and clearance_mm >= 0):
        raise PoseConstraintError(f"--clearance {clearance_mm}: the minimum clearance must be a non-negative "
                                  f"number of mm")
    if not collision and (environment is not None or srdf is not None or clearance_mm is not None):
        raise PoseConstraintError("--environment, --srdf and --clearance apply with --collision")
    env = read_environment(environment) if environment is not None else None
    col = vis = None
    if collision:
        geometry, robot_srdf = robot_collision_model(robot, chain.pin_model, package_dirs)
        clearance = clearance_mm / 1e3 if clearance_mm is not None else (
            env.clearance_m if env is not None and env.clearance_m is not None else 0.0)
        radius = (TOOL_RADIUS_MM if tool_radius_mm is None else tool_radius_mm) / 1e3
        col = CollisionCheck(chain, geometry, srdf if srdf is not None else robot_srdf, env, clearance, radius)
    if sensor is not None:
        vis = Visibility(chain, read_sensor(sensor))
    if col is None and vis is None:
        return None
    return PoseConstraints(col, vis)
