"""Calibrated frames out, where robots run: ROS (TF, robot_state_publisher, MoveIt) and the Universal Robots driver.

One exporter serves every frame file:
  - ``calibrated_origins``: the calibrated kinematics as URDF joint origins. The placement model maps joint by
    joint: the origin of joint i becomes O_i E_i (E_i = Trans(x, y, z) RPY(rx, ry, rz) of its placement errors),
    exactly the chain's own forward kinematics. Every other structure converts through the exported URDF
    (``urdf_export.export_urdf``: axes fitted to the calibrated screws, joint offsets folded into the origins).
    The base frame is a fixed transform from ``kinecal_world`` (the measurements' frame) to the URDF's root link,
    each marker a fixed transform from the chain's tool link to ``kinecal_tool`` (``kinecal_tool2``, ...).
  - ``export_ros_frames(DIR)``: joint_origins.yaml (xyz / rpy of every chain joint, the base and the tool frames),
    static_transforms.yaml (the base and tool frames as a tf2_msgs/msg/TFMessage for /tf_static),
    static_transform_publisher.sh (one ``ros2 run tf2_ros static_transform_publisher`` line per frame) and
    calibrated_frames.urdf (the two frames as fixed joints, to xacro:include or paste into a URDF).
    ``fixed_joints_urdf``, ``static_transform_command`` and ``tf_static_yaml`` take any FramePose: the hand-eye
    path writes its camera and target frames through them too.
  - ``export_ur_kinematics(FILE.yaml)``: ur_description's kinematics parameters file (the one ur_calibration writes
    from the controller's factory calibration): ``kinematics:`` with shoulder, upper_arm, forearm, wrist_1,
    wrist_2, wrist_3, each x, y, z, roll, pitch, yaw, and a ``hash``. ur_description's ur_macro.xacro sets each of
    the six joints' ``<origin xyz="x y z" rpy="roll pitch yaw"/>`` from its entry, every joint turning about its
    z axis, between the fixed joints base_link -> base_link_inertia (rpy 0 0 pi) and wrist_3_link -> flange ->
    tool0 (rpy 0 -pi/2 -pi/2, then pi/2 0 pi/2). Entry i = R_{i-1}^-1 S_i O_i R_i, where S_i is the fixed path
    from the previous joint's child link to joint i's parent link and R_i the smallest rotation taking z onto
    joint i's URDF axis (identity for ur_description's own URDFs, whose axes are z); base_link_inertia is joint
    1's parent link. The base (kinecal_world -> base_link) and the tool (tool0 -> kinecal_tool) have no field
    there: they are written in the file's header as static transforms and as the ur_robot macro's origin.

Conventions of every file: lengths in m, angles in rad; rpy is the URDF ``<origin rpy>`` and tf2's ``setRPY``,
fixed axes X, Y, Z: R = Rz(yaw) Ry(pitch) Rx(roll) (accurate to rounding at pitch = +-pi/2, transforms.
rpy_from_matrix); quaternions (x, y, z, w) with w >= 0. Numbers: the shortest text that reads back to the same
double, |v| < 1e-12 as 0.0 (common.number_text). Every file is checked before it is renamed into place: the
numbers as written, composed again, reproduce chain.fk(q, x) to 1e-9 m / 1e-9 rad at q = 0 and 20 random
configurations; else ExportError and nothing is written.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass

import numpy as np

from . import transforms as tf
from .common import atomic_write, number_text
from .structures import ExportError, placement_transform
from .urdf_export import (MOVABLE, TOOL_LINK, WORLD_LINK, _check_exportable, _marker_pose, _Urdf, _value_of,
                          _x_vector, export_urdf, urdf_path_of, urdf_rpy)

TOL_M = 1e-9
TOL_RAD = 1e-9

# ur_description (urdf/ur_macro.xacro): the YAML entry of each joint, and the fixed joints around them
UR_ENTRIES = (("shoulder", "shoulder_pan_joint"), ("upper_arm", "shoulder_lift_joint"), ("forearm", "elbow_joint"),
              ("wrist_1", "wrist_1_joint"), ("wrist_2", "wrist_2_joint"), ("wrist_3", "wrist_3_joint"))
UR_BASE_TO_INERTIA = tf.rz(np.pi)  # base_link -> base_link_inertia: REP-103 base_link vs the controller's base
UR_WRIST3_TO_TOOL0 = tf.rpy(0.0, -np.pi / 2, -np.pi / 2) @ tf.rpy(np.pi / 2, 0.0, np.pi / 2)  # -> flange -> tool0
UR_DRIVER_MISMATCH = ("The calibration parameters of the connected robot don't match the ones from the given "
                      "kinematics config file.")


# ---------------------------------------------------------------------------------------------------------
# frames and their text forms

def _pose_text(v) -> list[str]:
    return [number_text(c) for c in v]


def quaternion_xyzw(R) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method: the largest of the four
    squared components first, accurate for every rotation)."""
    R = np.asarray(R, float)
    t = np.trace(R)
    d = np.diag(R)
    k = int(np.argmax([t, *d]))
    if k == 0:
        w = np.sqrt(1.0 + t) / 2
        q = np.array([(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w), w])
    else:
        i = k - 1
        j, m = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(max(1.0 + 2 * d[i] - t, 0.0)) / 2  # |q_i|
        q = np.zeros(4)
        q[i] = s
        q[j] = (R[j, i] + R[i, j]) / (4 * s)
        q[m] = (R[m, i] + R[i, m]) / (4 * s)
        q[3] = (R[m, j] - R[j, m]) / (4 * s)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


@dataclass(frozen=True)
class FramePose:
    """A fixed transform T (4x4, m) of frame `child` in frame `parent`."""
    parent: str
    child: str
    T: np.ndarray

    @property
    def xyz(self) -> np.ndarray:
        return np.asarray(self.T, float)[:3, 3].copy()

    @property
    def rpy(self) -> np.ndarray:
        return urdf_rpy(np.asarray(self.T, float)[:3, :3])

    @property
    def quaternion(self) -> np.ndarray:
        return quaternion_xyzw(np.asarray(self.T, float)[:3, :3])


def pose_from_text(xyz, rpy) -> np.ndarray:
    """The transform that numbers written as text (or floats) describe: Trans(xyz) RPY(rpy)."""
    xyz, rpy = [float(v) for v in xyz], [float(v) for v in rpy]
    return tf.mul(tf.trans(*xyz), tf.rpy(*rpy))


def static_transform_command(frame: FramePose, rotation: str = "quaternion") -> str:
    """The ROS 2 command that publishes `frame` on /tf_static (tf2_ros, flags form; the positional form is
    deprecated): ``ros2 run tf2_ros static_transform_publisher --x X --y Y --z Z --qx .. --qy .. --qz .. --qw ..
    --frame-id PARENT --child-frame-id CHILD``; rotation="rpy" writes ``--roll --pitch --yaw`` instead (tf2's
    setRPY: the URDF convention)."""
    x, y, z = _pose_text(frame.xyz)
    if rotation == "quaternion":
        qx, qy, qz, qw = _pose_text(frame.quaternion)
        rot = f"--qx {qx} --qy {qy} --qz {qz} --qw {qw}"
    elif rotation == "rpy":
        r, p, yw = _pose_text(frame.rpy)
        rot = f"--roll {r} --pitch {p} --yaw {yw}"
    else:
        raise ValueError(f"rotation must be 'quaternion' or 'rpy', got {rotation!r}")
    return (f"ros2 run tf2_ros static_transform_publisher --x {x} --y {y} --z {z} {rot} "
            f"--frame-id {frame.parent} --child-frame-id {frame.child}")


def tf_static_yaml(frames) -> str:
    """The frames as a tf2_msgs/msg/TFMessage in YAML (geometry_msgs/TransformStamped per frame, stamp 0):
    ``ros2 topic pub --qos-durability transient_local /tf_static tf2_msgs/msg/TFMessage "$(cat F)"``."""
    lines = ["transforms:"]
    for f in frames:
        x, y, z = _pose_text(f.xyz)
        qx, qy, qz, qw = _pose_text(f.quaternion)
        lines += ["- header:", "    stamp: {sec: 0, nanosec: 0}", f"    frame_id: {f.parent}",
                  f"  child_frame_id: {f.child}", "  transform:",
                  f"    translation: {{x: {x}, y: {y}, z: {z}}}",
                  f"    rotation: {{x: {qx}, y: {qy}, z: {qz}, w: {qw}}}"]
    return "\n".join(lines) + "\n"


def fixed_joints_urdf(frames, robot_name: str = "kinecal_frames", comment: str = "") -> str:
    """A <robot> holding each frame as a link and a fixed joint ``PARENT -> CHILD`` (``CHILD_joint``), for
    ``<xacro:include>`` (xacro inserts its children) or to paste into the URDF that has the parent links."""
    out = ['<?xml version="1.0"?>']
    if comment:
        out.append(f"<!-- {comment.replace('--', '-')} -->")
    out.append(f'<robot name="{robot_name}">')
    for f in frames:
        xyz, rpy = " ".join(_pose_text(f.xyz)), " ".join(_pose_text(f.rpy))
        out += [f'  <link name="{f.child}"/>', f'  <joint name="{f.child}_joint" type="fixed">',
                f'    <parent link="{f.parent}"/>', f'    <child link="{f.child}"/>',
                f'    <origin xyz="{xyz}" rpy="{rpy}"/>', "  </joint>"]
    out.append("</robot>")
    return "\n".join(out) + "\n"


def _yaml_list(v) -> str:
    return "[" + ", ".join(_pose_text(v)) + "]"


# ---------------------------------------------------------------------------------------------------------
# calibrated joint origins

@dataclass(frozen=True)
class JointOrigin:
    """A chain joint of the URDF with its calibrated <origin> O (4x4, in its parent link) and its nominal one;
    `before` is the fixed path from the previous chain joint's child link (the root link for the first) to its
    parent link (fixed joints, unchanged)."""
    name: str
    type: str
    parent: str
    child: str
    axis: np.ndarray
    origin: np.ndarray
    nominal: np.ndarray
    before: np.ndarray


@dataclass(frozen=True)
class CalibratedOrigins:
    """The calibrated kinematics as URDF joint origins (see the module docstring). `base`: kinecal_world -> the
    URDF root link; `tools`: the chain's tool link -> kinecal_tool, kinecal_tool2, ... (one per marker); `after`:
    fixed path from the last chain joint's child link to the tool link. method: 'joint by joint' (placement) or
    'through the exported URDF'."""
    urdf: str
    model: str
    method: str
    root_link: str
    tool_link: str
    base: FramePose
    joints: tuple
    after: np.ndarray
    tools: tuple

    def fk(self, q, marker: int = 0) -> np.ndarray:
        """T(q) of marker `marker` (index into tools) in kinecal_world, composed from these origins (numpy)."""
        T = np.asarray(self.base.T, float)
        for jo, qi in zip(self.joints, q):
            a = np.asarray(jo.axis, float)
            M = tf.axis_angle(a, qi) if jo.type != "prismatic" else tf.trans(*(a * qi))
            T = T @ jo.before @ jo.origin @ np.asarray(M, float)
        return T @ self.after @ np.asarray(self.tools[marker].T, float)

    def written(self) -> "CalibratedOrigins":
        """The same origins with every number as it is written (number_text, read back)."""
        def w(T):
            f = FramePose("", "", T)
            return pose_from_text(_pose_text(f.xyz), _pose_text(f.rpy))

        return CalibratedOrigins(
            self.urdf, self.model, self.method, self.root_link, self.tool_link,
            FramePose(self.base.parent, self.base.child, w(self.base.T)),
            tuple(JointOrigin(j.name, j.type, j.parent, j.child, j.axis, w(j.origin), j.nominal, j.before)
                  for j in self.joints),
            self.after, tuple(FramePose(t.parent, t.child, w(t.T)) for t in self.tools))


def _check_chain_urdf(chain, u, urdf_in):
    """The URDF must hold the chain's joints with the chain's types and axes (as export_urdf requires)."""
    for js in chain.skeleton.joints:
        j = u.joint(js.name)
        t = u.type_of(j)
        if t not in MOVABLE:
            raise ExportError(f"joint '{js.name}' is '{t}' in {urdf_in}, a chain joint must be revolute, "
                              "continuous or prismatic")
        if np.linalg.norm(u.axis(j) - np.asarray(js.axis)) > 1e-9:
            raise ExportError(f"joint '{js.name}': <axis> {u.axis(j)} in {urdf_in} differs from the chain's "
                              f"{js.axis}")


def _tool_names(chain, tool_frame):
    return [tool_frame if k == 0 else f"{tool_frame}{m}" for k, m in enumerate(chain.markers)]


def calibrated_origins(chain, x, robot, method: str = "auto", world_frame: str = WORLD_LINK,
                       tool_frame: str = TOOL_LINK) -> CalibratedOrigins:
    """The calibrated joint origins of `chain` at parameters `x` on the URDF of `robot` (a .urdf path or an
    example-robot-data name). method: 'auto' (joint by joint for the placement model, else through the exported
    URDF), 'joint' (placement only) or 'urdf'. Checked: composed again they reproduce chain.fk(q, x)."""
    _check_exportable(chain)
    x = _x_vector(chain, x)
    urdf_in = urdf_path_of(robot)
    u = _Urdf(urdf_in)
    _check_chain_urdf(chain, u, urdf_in)
    sk = chain.skeleton
    if method == "auto":
        method = "joint" if chain.model == "placement" else "urdf"
    if method == "joint" and chain.model != "placement":
        raise ExportError(f"joint-by-joint origins need the placement model; the {chain.model} model converts "
                          "through the exported URDF (method='urdf')")
    if method not in ("joint", "urdf"):
        raise ExportError(f"method must be 'auto', 'joint' or 'urdf', got {method!r}")
    base_link = u.link_of_frame(sk.base_frame, "base")
    tool_link_in = u.link_of_frame(sk.tool_frame, "tool")
    T_root_base = u.fixed_path(u.root_link, base_link, f"between the URDF root '{u.root_link}' and the chain's "
                                                        f"base frame '{sk.base_frame}'")
    names = _tool_names(chain, tool_frame)
    if method == "joint":
        P = _value_of(chain, x)
        T_world_root = np.asarray(placement_transform(P, "base"), float) @ tf.inv(T_root_base)
        origins = {js.name: u.origin(u.joint(js.name)) @ np.asarray(placement_transform(P, js.name), float)
                   for js in sk.joints}
        tools_T = None
    else:
        with tempfile.TemporaryDirectory(prefix="kinecal-ros-") as d:
            rep = export_urdf(chain, x, urdf_in, os.path.join(d, "calibrated.urdf"), sidecar=False)
        T_world_root = pose_from_text(rep["base"]["xyz_m"], rep["base"]["rpy_rad"])
        origins = {n: pose_from_text(j["origin"]["xyz_m"], j["origin"]["rpy_rad"]) for n, j in rep["joints"].items()}
        tools_T = [pose_from_text(t["xyz_m"], t["rpy_rad"]) for t in rep["tools"].values()]
    joints, link, pose = [], u.root_link, T_world_root
    for js in sk.joints:
        j = u.joint(js.name)
        before = u.fixed_path(link, u.parent_of(j), f"between the chain joints before '{js.name}'")
        O = origins[js.name]
        joints.append(JointOrigin(js.name, u.type_of(j), u.parent_of(j), u.child_of(j), u.axis(j), O, u.origin(j),
                                  before))
        pose, link = pose @ before @ O, u.child_of(j)
    after = u.fixed_path(link, tool_link_in, f"between the last chain joint and the tool frame '{sk.tool_frame}'")
    if tools_T is None:
        tool_pose = pose @ after
        tools_T = [tf.inv(tool_pose) @ _marker_pose(chain, np.zeros(sk.n), x, m) for m in chain.markers]
    out = CalibratedOrigins(urdf_in, chain.model, "joint by joint" if method == "joint" else
                            "through the exported URDF", u.root_link, tool_link_in,
                            FramePose(world_frame, u.root_link, T_world_root), tuple(joints), after,
                            tuple(FramePose(tool_link_in, n, T) for n, T in zip(names, tools_T)))
    check_reproduces(chain, x, out.written().fk, what="calibrated joint origins")
    return out


def _configurations(chain, n=20, seed=0):
    lo, hi = chain.skeleton.limits
    lo, hi = np.maximum(lo, -np.pi), np.minimum(hi, np.pi)
    return np.vstack([np.zeros(chain.n_joints), np.random.default_rng(seed).uniform(lo, hi, (n, chain.n_joints))])


def check_reproduces(chain, x, fk, what: str, markers=None, tol_m=TOL_M, tol_rad=TOL_RAD):
    """ExportError unless fk(q, k) equals chain's marker k pose at q = 0 and 20 seeded random configurations within
    the limits, to tol_m [m] / tol_rad [rad]. Returns (max position error, max rotation error)."""
    x = np.asarray(chain._p(x), float)
    ep = er = 0.0
    for q in _configurations(chain):
        for k, m in enumerate(chain.markers if markers is None else markers):
            T, Tk = fk(q, k), _marker_pose(chain, q, x, m)
            ep = max(ep, float(np.linalg.norm(T[:3, 3] - Tk[:3, 3])))
            er = max(er, float(tf.rotation_angle(Tk[:3, :3].T @ T[:3, :3])))
    if ep > tol_m or er > tol_rad:
        raise ExportError(f"{what} do not reproduce the calibrated kinematics: max error {ep:.3g} m, {er:.3g} rad "
                          f"(tolerance {tol_m:g} m, {tol_rad:g} rad)")
    return ep, er


# ---------------------------------------------------------------------------------------------------------
# ROS frames

CONVENTION = ("lengths m, angles rad; rpy = URDF <origin rpy> = tf2 setRPY, fixed axes X, Y, Z: "
              "R = Rz(yaw) Ry(pitch) Rx(roll); quaternion (x, y, z, w)")


def _provenance_line(o: CalibratedOrigins, chain) -> str:
    return (f"kinecal calibration of {os.path.basename(o.urdf)} ({o.model} model, chain {chain.skeleton.base_frame} "
            f"-> {chain.skeleton.tool_frame}; origins {o.method})")


def joint_origins_yaml(o: CalibratedOrigins, chain) -> str:
    """joint_origins.yaml: the base frame, every chain joint's calibrated origin (and its nominal one) and the tool
    frames, each parent, child, xyz [m], rpy [rad]."""
    def frame(f, indent="  "):
        return [f"{indent}parent: {f.parent}", f"{indent}child: {f.child}", f"{indent}xyz: {_yaml_list(f.xyz)}",
                f"{indent}rpy: {_yaml_list(f.rpy)}", f"{indent}quaternion_xyzw: {_yaml_list(f.quaternion)}"]

    lines = [f"# {_provenance_line(o, chain)}",
             f"# {CONVENTION}",
             "# joints: the <origin> of each chain joint of the URDF (fixed joints between them unchanged); base: "
             f"{o.base.parent} (the measurements' frame) -> the URDF root link; tools: the tool link -> each marker",
             f"urdf: {os.path.basename(o.urdf)}", f"model: {o.model}", "base:"]
    lines += frame(o.base)
    lines.append("joints:")
    for j in o.joints:
        nom = FramePose(j.parent, j.child, j.nominal)
        lines += [f"  {j.name}:", f"    type: {j.type}", f"    parent: {j.parent}", f"    child: {j.child}",
                  f"    axis: {_yaml_list(j.axis)}", f"    xyz: {_yaml_list(j.origin[:3, 3])}",
                  f"    rpy: {_yaml_list(urdf_rpy(j.origin[:3, :3]))}",
                  f"    nominal_xyz: {_yaml_list(nom.xyz)}", f"    nominal_rpy: {_yaml_list(nom.rpy)}"]
    lines.append("tools:")
    for t in o.tools:
        lines.append(f"  {t.child}:")
        lines += frame(t, "    ")
    return "\n".join(lines) + "\n"


def _publisher_script(frames, header) -> str:
    lines = ["#!/bin/sh", *[f"# {h}" for h in header],
             "# sh THIS_FILE publishes every frame on /tf_static until interrupted (one static_transform_publisher",
             "# per frame, in the background); the rpy form of each line, commented, gives the same rotation"]
    for f in frames:
        lines += [f"# {f.parent} -> {f.child}", f"# {static_transform_command(f, 'rpy')}",
                  static_transform_command(f) + " &"]
    return "\n".join(lines + ["wait"]) + "\n"


def export_ros_frames(chain, x, robot, out_dir, world_frame: str = WORLD_LINK, tool_frame: str = TOOL_LINK,
                      method: str = "auto") -> dict:
    """Write the ROS frame files of a calibration into `out_dir` (see the module docstring); returns
    {"files": {kind: path}, "base": FramePose, "tools": [FramePose], "origins": CalibratedOrigins,
    "max_error_m", "max_error_rad"} (the errors of the numbers as written against chain.fk)."""
    o = calibrated_origins(chain, x, robot, method, world_frame, tool_frame)
    w = o.written()
    err = check_reproduces(chain, x, w.fk, what="the ROS frames as written")
    frames = [o.base, *o.tools]
    head = [_provenance_line(o, chain), CONVENTION]
    files = {
        "joint_origins": ("joint_origins.yaml", joint_origins_yaml(o, chain)),
        "tf_static": ("static_transforms.yaml", "\n".join(
            [f"# {h}" for h in head] + ["# the frames as a tf2_msgs/msg/TFMessage (what /tf_static carries); publish latched with",
             "#   ros2 topic pub --qos-durability transient_local --qos-reliability reliable /tf_static "
             "tf2_msgs/msg/TFMessage \"$(cat static_transforms.yaml)\""]) + "\n" + tf_static_yaml(frames)),
        "static_transform_publisher": ("static_transform_publisher.sh", _publisher_script(frames, head)),
        "urdf_snippet": ("calibrated_frames.urdf", fixed_joints_urdf(
            frames, comment=f"{head[0]}: the base and tool frames as fixed joints; xacro:include this file or paste "
                            f"its links and joints into the URDF (its links {o.root_link} and {o.tool_link})")),
    }
    os.makedirs(out_dir, exist_ok=True)
    paths = {}
    for kind, (name, text) in files.items():
        paths[kind] = atomic_write(os.path.join(out_dir, name), lambda f, t=text: f.write(t))
    return {"files": {k: os.path.abspath(p) for k, p in paths.items()}, "base": o.base, "tools": list(o.tools),
            "origins": o, "max_error_m": err[0], "max_error_rad": err[1]}


# ---------------------------------------------------------------------------------------------------------
# Universal Robots: ur_description's kinematics parameters file

def _z_onto(a) -> np.ndarray:
    """4x4 rotation R with R z = a (unit): the smallest one, or Rx(pi) for a = -z."""
    a = np.asarray(a, float)
    z = np.array([0.0, 0.0, 1.0])
    if a @ z < -1 + 1e-12:
        return np.asarray(tf.rx(np.pi), float)
    c, w = float(z @ a), np.cross(z, a)
    s = np.linalg.norm(w)
    R = np.eye(4)
    if s > 1e-15:
        R[:3, :3] = np.asarray(tf.axis_angle(w / s, np.arctan2(s, c)), float)[:3, :3]
    return R


@dataclass(frozen=True)
class URKinematics:
    """The six entries (name, 4x4 origin in the xacro's parent link frame) of ur_description's kinematics file,
    the base frame (world -> base_link) and the tool frames (tool0 -> kinecal_tool, ...)."""
    entries: tuple
    base: FramePose
    tools: tuple
    prefix: str

    def fk(self, q, marker: int = 0) -> np.ndarray:
        """T(q) composed as ur_description's ur_macro.xacro does from the entries (numpy)."""
        T = np.asarray(self.base.T, float) @ UR_BASE_TO_INERTIA
        for (_, E), qi in zip(self.entries, q):
            T = T @ E @ np.asarray(tf.rz(qi), float)
        return T @ UR_WRIST3_TO_TOOL0 @ np.asarray(self.tools[marker].T, float)

    def written(self) -> "URKinematics":
        w = lambda T: pose_from_text(_pose_text(T[:3, 3]), _pose_text(urdf_rpy(T[:3, :3])))  # noqa: E731
        return URKinematics(tuple((n, w(E)) for n, E in self.entries), FramePose(self.base.parent, self.base.child,
                            w(self.base.T)), tuple(FramePose(t.parent, t.child, w(t.T)) for t in self.tools),
                            self.prefix)

    def entries_text(self) -> list[str]:
        lines = []
        for name, E in self.entries:
            (x, y, z), (r, p, yw) = _pose_text(E[:3, 3]), _pose_text(urdf_rpy(E[:3, :3]))
            lines += [f"  {name}:", f"    x: {x}", f"    y: {y}", f"    z: {z}", f"    roll: {r}", f"    pitch: {p}",
                      f"    yaw: {yw}"]
        return lines

    @property
    def hash(self) -> str:
        """'kinecal_' + the first 20 hex digits of the sha256 of the six entries as written: a checksum of these
        values, never equal to the controller's own ('calib_' + a hash of its DH parameters)."""
        return "kinecal_" + hashlib.sha256("\n".join(self.entries_text()).encode()).hexdigest()[:20]


def check_ur_joints(joints) -> str:
    """The joint-name prefix of the six revolute joints of a UR arm, shoulder_pan_joint ... wrist_3_joint in this
    order (one common prefix allowed, as ur_description's tf_prefix); `joints`: (name, revolute) pairs in chain
    order. ExportError naming the joint otherwise. Cheap: the calibrate job asks it before the fit."""
    joints = list(joints)
    if len(joints) != 6:
        raise ExportError(f"the UR kinematics file holds the six joints of a UR arm; this chain has {len(joints)} "
                          f"({', '.join(n for n, _ in joints)})")
    first = joints[0][0]
    prefix = first[:-len(UR_ENTRIES[0][1])] if first.endswith(UR_ENTRIES[0][1]) else None
    for k, ((name, revolute), (_, ur_name)) in enumerate(zip(joints, UR_ENTRIES)):
        if prefix is None or name != prefix + ur_name:
            raise ExportError(f"chain joint {k + 1} is '{name}', not '{(prefix or '')}{ur_name}': the UR kinematics "
                              f"file holds the joints {', '.join(n for _, n in UR_ENTRIES)} of a UR arm, in this "
                              "order (export the URDF or the ROS frames for another robot)")
        if not revolute:
            raise ExportError(f"joint '{name}' is prismatic; a UR arm's joints are revolute")
    return prefix


def ur_kinematics(o: CalibratedOrigins, world_frame: str = WORLD_LINK) -> URKinematics:
    """The UR kinematics of calibrated origins (module docstring); the chain must be a UR arm's (check_ur_joints)."""
    prefix = check_ur_joints((j.name, j.type != "prismatic") for j in o.joints)
    entries, R_prev = [], np.eye(4)
    for k, (jo, (entry, _)) in enumerate(zip(o.joints, UR_ENTRIES)):
        R = _z_onto(jo.axis)
        S = np.eye(4) if k == 0 else jo.before  # joint 1's parent link is the xacro's base_link_inertia
        entries.append((entry, tf.inv(R_prev) @ S @ jo.origin @ R))
        R_prev = R
    inertia = np.asarray(o.base.T, float) @ o.joints[0].before  # world pose of joint 1's parent link
    base = FramePose(world_frame, f"{prefix}base_link", inertia @ tf.inv(UR_BASE_TO_INERTIA))
    to_tool = tf.inv(R_prev @ UR_WRIST3_TO_TOOL0) @ o.after
    tools = tuple(FramePose(f"{prefix}tool0", t.child, to_tool @ np.asarray(t.T, float)) for t in o.tools)
    return URKinematics(tuple(entries), base, tools, prefix)


def _comment_block(text: str, width: int = 116) -> list[str]:
    import textwrap

    # a paragraph that starts with two spaces is a command: one line, never wrapped (to copy and paste)
    return ["# " + line for para in text.split("\n")
            for line in ([para] if para.startswith("  ") else textwrap.wrap(para, width) or [""])]


def ur_kinematics_text(chain, o: CalibratedOrigins, k: URKinematics, version: str = "") -> str:
    """The file's text: a header (what it is, what it changes, what the hash is, the base and tool frames) and the
    ``kinematics:`` mapping in ur_calibration's layout."""
    base_origin = f'<origin xyz="{" ".join(_pose_text(k.base.xyz))}" rpy="{" ".join(_pose_text(k.base.rpy))}"/>'
    header = "\n".join([
        f"Calibrated kinematics of a Universal Robots arm, written by kinecal{' ' + version if version else ''}: "
        f"{_provenance_line(o, chain)}.",
        "Format: ur_description's kinematics parameters file (config/<ur_type>/default_kinematics.yaml, the file "
        "ur_calibration writes from the controller's factory calibration). Use it with ros2 launch ur_robot_driver "
        "ur_control.launch.py ur_type:=<ur_type> robot_ip:=<ip> kinematics_params_file:=<this file> (or the "
        "kinematics_parameters_file argument of ur_description's ur.urdf.xacro).",
        "Each entry is the <origin xyz=\"x y z\" rpy=\"roll pitch yaw\"/> that ur_description's ur_macro.xacro gives "
        "a joint: shoulder = shoulder_pan_joint, upper_arm = shoulder_lift_joint, forearm = elbow_joint, wrist_1, "
        f"wrist_2, wrist_3 = wrist_1_joint ... wrist_3_joint. {CONVENTION}.",
        "What it changes: the ROS side only, the URDF that robot_state_publisher, TF, MoveIt and planners use. The "
        "robot controller keeps its own factory calibration: its Cartesian moves (movel, the pendant's TCP, "
        "servoing in Cartesian space) are unchanged. For those, send joint commands computed by kinecal compensate "
        "from this calibration.",
        f"hash: {k.hash} is a checksum of the six entries as written (sha256), not the controller's checksum "
        "(calib_ and a hash of its factory DH parameters). The driver compares the two at start-up and logs this "
        "error:",
        f"  {UR_DRIVER_MISMATCH}",
        "That error is expected with this file: it deliberately replaces the factory kinematics on the ROS side.",
        f"Base and tool frames (ur_description has no field for them). {k.base.parent} (the measurements' frame) -> "
        f"{k.base.child}: the origin block of the ur_robot macro (parent {k.base.parent}) {base_origin}, or",
        f"  {static_transform_command(k.base)}",
        *[f"{t.parent} -> {t.child} (the measured frame):\n  {static_transform_command(t)}" for t in k.tools],
    ])
    lines = _comment_block(header) + ["kinematics:"] + k.entries_text() + [f"  hash: {k.hash}"]
    return "\n".join(lines) + "\n"


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("kinecal")
    except PackageNotFoundError:
        return ""


def frame_json(f: FramePose) -> dict:
    """A FramePose as JSON: parent, child, xyz [m], rpy [rad], quaternion (x, y, z, w)."""
    return {"parent": f.parent, "child": f.child, "xyz_m": [float(v) for v in f.xyz],
            "rpy_rad": [float(v) for v in f.rpy], "quaternion_xyzw": [float(v) for v in f.quaternion]}


def export_ur_kinematics(chain, x, robot, path, world_frame: str = WORLD_LINK, tool_frame: str = TOOL_LINK,
                         method: str = "auto", version: str | None = None) -> dict:
    """Write ur_description's kinematics parameters file of a calibrated UR arm to `path` (module docstring).
    Returns {"path", "hash", "entries": {name: {x, y, z, roll, pitch, yaw}}, "base": FramePose, "tools",
    "max_error_m", "max_error_rad"}: the errors of the file's numbers, composed as ur_macro.xacro does, against
    chain.fk (above 1e-9 m / rad: ExportError, nothing written)."""
    o = calibrated_origins(chain, x, robot, method, world_frame, tool_frame)
    k = ur_kinematics(o, world_frame)
    err = check_reproduces(chain, x, k.written().fk, what="the UR kinematics as written")
    text = ur_kinematics_text(chain, o, k, _version() if version is None else version)
    atomic_write(path, lambda f: f.write(text))
    entries = {n: dict(zip(("x", "y", "z", "roll", "pitch", "yaw"),
                           [float(v) for v in (*_pose_text(E[:3, 3]), *_pose_text(urdf_rpy(E[:3, :3])))]))
               for n, E in k.entries}
    return {"path": os.path.abspath(path), "hash": k.hash, "entries": entries, "base": k.base, "tools": list(k.tools),
            "max_error_m": err[0], "max_error_rad": err[1]}
