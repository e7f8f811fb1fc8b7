"""Calibrated frames out for ROS and the Universal Robots driver (models/ros_export.py), and xacro robots in.

References, each independent of the exporter's own composition: pinocchio's URDF parser on a URDF that xacro
builds from the written YAML the way ur_description's ur_macro.xacro does (every joint origin = its entry, axis z,
base_link -> base_link_inertia rz(pi), wrist_3_link -> flange -> tool0), kinecal's calibrated FK chain.fk(q, x),
the placement model's own base/tool transforms, tf2's setRPY formula (quaternion from roll, pitch, yaw, as in
tf2/LinearMath/Quaternion.h), and PyYAML (what xacro's load_yaml and ros2 topic pub read)."""
import math
import os
import re
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest
import yaml

from kinecal.models import load_robot
from kinecal.models import transforms as tf
from kinecal.models.common import number_text
from kinecal.models.ros_export import (FramePose, calibrated_origins, export_ros_frames, export_ur_kinematics,
                                       static_transform_command, tf_static_yaml, UR_DRIVER_MISMATCH)
from kinecal.models.structures import ExportError, placement_transform
from kinecal.models.urdf_export import configuration_by_name
from kinecal.problems.simulate import perturbed_parameters, random_configurations
from conftest import REAL

xacro = pytest.importorskip("xacro")  # the xacro extra (make test installs it)

UR10_URDF = f"{REAL}/ur10/ur10_robot.urdf"
UR10 = dict(robot="kinecal-data:ur10", data="kinecal-data:ur10", base_frame="universe", tool_frame="wrist_3_link",
            measure="pose")
UR_JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
             "wrist_3_joint"]
ENTRIES = ["shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3"]


@pytest.fixture(scope="module")
def ur10_cal():
    from kinecal.studies import calibrate

    return calibrate(**UR10)  # the default method on the bundled real data (about 1.5 s)


_UR5 = {}


def ur5(model="placement"):
    if "placement" not in _UR5:
        _UR5["placement"] = load_robot("ur5")
    if model not in _UR5:
        _UR5[model] = _UR5["placement"].with_structure(model)
    return _UR5[model]


def pose_errors(urdf_text, chain, x, frame="kinecal_tool", n=25, seed=1):
    """Max position [m] and rotation [rad] error of pinocchio's `frame` in the URDF against chain.fk(q, x)."""
    pm = pin.buildModelFromXML(urdf_text)
    d = pm.createData()
    fid = pm.getFrameId(frame)
    assert fid < len(pm.frames), frame
    Q = np.vstack([np.zeros(chain.n_joints), random_configurations(chain, n, np.random.default_rng(seed))])
    ep = er = 0.0
    for q in Q:
        pin.framesForwardKinematics(pm, d, configuration_by_name(pm, chain.joint_names, q))
        T, Tk = np.asarray(d.oMf[fid].homogeneous), chain.fk(q, x)
        ep = max(ep, np.linalg.norm(T[:3, 3] - Tk[:3, 3]))
        er = max(er, tf.rotation_angle(Tk[:3, :3].T @ T[:3, :3]))
    return ep, er, pm


# ----------------------------------------------------------------------------------------------------------
# the UR kinematics file, read the way ur_description reads it

def _origin_of_command(line):
    """(parent, child, 4x4) of a `ros2 run tf2_ros static_transform_publisher --x .. --qw ..` line."""
    v = dict(re.findall(r"--([a-z-]+) (\S+)", line))
    q = pin.Quaternion(float(v["qw"]), float(v["qx"]), float(v["qy"]), float(v["qz"]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q.matrix(), [float(v[c]) for c in "xyz"]
    return v["frame-id"], v["child-frame-id"], T


def _origin_xml(T):
    rpy = pin.rpy.matrixToRpy(T[:3, :3])
    return f'<origin xyz="{" ".join(repr(float(v)) for v in T[:3, 3])}" rpy="{" ".join(repr(float(v)) for v in rpy)}"/>'


def ur_description_urdf(kin_yaml, tmp_path):
    """A URDF that xacro builds from the kinematics file as ur_description's ur_macro.xacro does (each joint's
    origin from its entry, axis z, the fixed joints around them), with the file header's base and tool static
    transforms as fixed joints beside it; its robot name is the file's hash (read as ur_common.xacro reads it)."""
    header = open(kin_yaml).read()
    base = re.search(r"ros2 run .*--child-frame-id base_link\s*$", header, re.M).group(0)
    tool = re.search(r"ros2 run .*--frame-id tool0 .*$", header, re.M).group(0)
    (bp, bc, Tb), (tp, tc, Tt) = _origin_of_command(base), _origin_of_command(tool)
    assert (bp, bc, tp, tc) == ("kinecal_world", "base_link", "tool0", "kinecal_tool")
    joints = "\n".join(
        f'<xacro:arm_joint name="{j}" parent="{p}" child="{c}" entry="{e}"/>'
        for j, p, c, e in zip(UR_JOINTS, ["base_link_inertia", "shoulder_link", "upper_arm_link", "forearm_link",
                                          "wrist_1_link", "wrist_2_link"],
                              ["shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
                               "wrist_3_link"], ENTRIES))
    links = "\n".join(f'<link name="{n}"/>' for n in [
        "kinecal_world", "base_link", "base_link_inertia", "shoulder_link", "upper_arm_link", "forearm_link",
        "wrist_1_link", "wrist_2_link", "wrist_3_link", "flange", "tool0", "kinecal_tool"])
    src = f"""<?xml version="1.0"?>
<robot xmlns:xacro="http://www.ros.org/wiki/xacro" name="ur">
  <xacro:property name="kin" value="${{xacro.load_yaml('{kin_yaml}')['kinematics']}}"/>
  <xacro:macro name="arm_joint" params="name parent child entry">
    <joint name="${{name}}" type="revolute">
      <parent link="${{parent}}"/>
      <child link="${{child}}"/>
      <!-- '+ 0.0': a value read as a string (1e-05 in YAML 1.1) fails here -->
      <origin xyz="${{kin[entry]['x'] + 0.0}} ${{kin[entry]['y'] + 0.0}} ${{kin[entry]['z'] + 0.0}}"
              rpy="${{kin[entry]['roll'] + 0.0}} ${{kin[entry]['pitch'] + 0.0}} ${{kin[entry]['yaw'] + 0.0}}"/>
      <axis xyz="0 0 1"/>
      <limit lower="-6.3" upper="6.3" effort="100" velocity="3"/>
    </joint>
  </xacro:macro>
  <hash value="${{kin['hash']}}"/>
  {links}
  <joint name="base_joint" type="fixed"><parent link="kinecal_world"/><child link="base_link"/>
    {_origin_xml(Tb)}</joint>
  <joint name="base_link-base_link_inertia" type="fixed"><parent link="base_link"/>
    <child link="base_link_inertia"/><origin xyz="0 0 0" rpy="0 0 ${{pi}}"/></joint>
  {joints}
  <joint name="wrist_3-flange" type="fixed"><parent link="wrist_3_link"/><child link="flange"/>
    <origin xyz="0 0 0" rpy="0 ${{-pi/2.0}} ${{-pi/2.0}}"/></joint>
  <joint name="flange-tool0" type="fixed"><parent link="flange"/><child link="tool0"/>
    <origin xyz="0 0 0" rpy="${{pi/2.0}} 0 ${{pi/2.0}}"/></joint>
  <joint name="tool0-kinecal_tool" type="fixed"><parent link="tool0"/><child link="kinecal_tool"/>
    {_origin_xml(Tt)}</joint>
</robot>"""
    path = tmp_path / "ur_from_yaml.urdf.xacro"
    path.write_text(src)
    doc = xacro.process_file(str(path))
    hash_value = doc.getElementsByTagName("hash")[0].getAttribute("value")
    return doc.toprettyxml(indent="  "), hash_value


CASES = {  # name: (chain, x, robot) - the real UR10 data set calibrated, simulated UR5s with large errors
    "ur5 placement 20 mm 3 deg": lambda: (ur5(), perturbed_parameters(ur5(), 0.02, np.radians(3),
                                                                      np.random.default_rng(1)), "ur5"),
    "ur5 dh": lambda: (ur5("dh"), perturbed_parameters(ur5("dh"), 0.01, np.radians(1), np.random.default_rng(2)),
                       "ur5"),
    "ur5 poe": lambda: (ur5("poe"), perturbed_parameters(ur5("poe"), 0.01, np.radians(1), np.random.default_rng(3)),
                        "ur5"),
}


def _check_ur_file(chain, x, path, tmp_path):
    doc = yaml.safe_load(open(path))
    # ur_calibration's layout: kinematics -> six entries of six numbers and a hash
    assert list(doc) == ["kinematics"]
    kin = doc["kinematics"]
    assert list(kin) == ENTRIES + ["hash"]
    for e in ENTRIES:
        assert list(kin[e]) == ["x", "y", "z", "roll", "pitch", "yaw"]
        assert all(type(v) is float for v in kin[e].values()), (e, kin[e])  # never a string, never an int
    urdf, hash_value = ur_description_urdf(path, tmp_path)
    assert hash_value == kin["hash"] and hash_value.startswith("kinecal_")
    ep, er, _ = pose_errors(urdf, chain, x)
    assert ep < 1e-9 and er < 1e-9, (ep, er)
    return kin, ep, er


@pytest.mark.parametrize("case", list(CASES))
def test_ur_kinematics_file_loaded_as_ur_description_does_reproduces_the_calibrated_fk(case, tmp_path):
    chain, x, robot = CASES[case]()
    path = str(tmp_path / "kin.yaml")
    rep = export_ur_kinematics(chain, x, robot, path)
    _, ep, er = _check_ur_file(chain, x, path, tmp_path)
    # the errors are real: the nominal kinematics is centimetres (placement) or millimetres away
    nominal, _, _ = pose_errors(ur_description_urdf(path, tmp_path)[0], chain, chain.params.nominal, n=3)
    assert nominal > 1e-3
    assert rep["max_error_m"] < 1e-9 and rep["hash"] in open(path).read()


def test_ur10_real_data_to_a_kinematics_file_the_driver_loads(ur10_cal, tmp_path):
    """The 'done when' of issue 22: measurement CSV -> calibration -> the kinematics file, read the way
    ur_description reads it, reproduces kinecal's calibrated FK to 1e-9 m."""
    path = str(tmp_path / "ur10_kinematics.yaml")
    rep = ur10_cal.export_ur_kinematics(path)
    kin, ep, er = _check_ur_file(ur10_cal.chain, ur10_cal.solution.x, path, tmp_path)
    text = open(path).read()
    assert UR_DRIVER_MISMATCH in text and "kinecal compensate" in text and "MoveIt" in text
    # the bundled URDF is ur_description's: its joint origins are the entries of the nominal file
    nominal = str(tmp_path / "nominal.yaml")
    export_ur_kinematics(ur10_cal.chain, ur10_cal.chain.params.nominal, UR10_URDF, nominal)
    nom = yaml.safe_load(open(nominal))["kinematics"]
    import xml.etree.ElementTree as ET

    joints = {j.get("name"): j.find("origin") for j in ET.parse(UR10_URDF).getroot().findall("joint")}
    for e, j in zip(ENTRIES, UR_JOINTS):
        o = joints[j]
        T = tf.mul(tf.trans(*map(float, o.get("xyz").split())), tf.rpy(*map(float, o.get("rpy").split())))
        E = tf.mul(tf.trans(nom[e]["x"], nom[e]["y"], nom[e]["z"]), tf.rpy(nom[e]["roll"], nom[e]["pitch"],
                                                                          nom[e]["yaw"]))
        assert np.abs(np.asarray(E) - np.asarray(T)).max() < 1e-12, e
    assert nom["hash"] != kin["hash"]  # a checksum of the values: other values, another hash
    assert rep["hash"] == kin["hash"]


def test_placement_joint_by_joint_and_through_the_urdf_agree():
    chain, x, robot = CASES["ur5 placement 20 mm 3 deg"]()
    a = calibrated_origins(chain, x, robot, method="joint")
    b = calibrated_origins(chain, x, robot, method="urdf")
    assert a.method != b.method
    for q in random_configurations(chain, 5, np.random.default_rng(4)):
        assert np.abs(a.fk(q) - chain.fk(q, x)).max() < 1e-12
        assert np.abs(b.fk(q) - chain.fk(q, x)).max() < 1e-12
    # joint by joint: each origin is the nominal one times the placement error E_i (placement_transform)
    P = dict(zip(chain.params.names, x)).__getitem__
    for jo in a.joints:
        assert np.abs(jo.origin - jo.nominal @ np.asarray(placement_transform(P, jo.name), float)).max() < 1e-15


def test_a_robot_that_is_not_a_ur_arm_is_refused_by_name(tmp_path):
    chain = load_robot("panda")
    with pytest.raises(ExportError, match=r"six joints of a UR arm; this chain has 7 \(panda_joint1"):
        export_ur_kinematics(chain, chain.params.nominal, "panda", str(tmp_path / "k.yaml"))
    from kinecal.models.urdf_export import urdf_path_of

    renamed = tmp_path / "arm.urdf"  # six joints, one not of a UR arm
    renamed.write_text(open(urdf_path_of("ur5")).read().replace('"elbow_joint"', '"knee_joint"'))
    chain = load_robot(str(renamed), "universe", "tool0")
    with pytest.raises(ExportError, match="chain joint 3 is 'knee_joint', not 'elbow_joint'"):
        export_ur_kinematics(chain, chain.params.nominal, str(renamed), str(tmp_path / "k.yaml"))
    assert os.listdir(tmp_path) == ["arm.urdf"]


# ----------------------------------------------------------------------------------------------------------
# ROS frames

def _tf2_setrpy(roll, pitch, yaw):
    """tf2::Quaternion::setRPY (tf2/LinearMath/Quaternion.h): (x, y, z, w)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
                     cr * cp * cy + sr * sp * sy])


def _same_rotation(q1, q2):
    return min(np.abs(q1 - q2).max(), np.abs(q1 + q2).max())


def _tf_yaml_frames(path):
    out = {}
    for t in yaml.safe_load(open(path))["transforms"]:
        tr, r = t["transform"]["translation"], t["transform"]["rotation"]
        assert all(type(v) is float for v in (*tr.values(), *r.values()))  # ROS 2 float64 fields take floats only
        T = np.eye(4)
        T[:3, :3] = pin.Quaternion(r["w"], r["x"], r["y"], r["z"]).matrix()
        T[:3, 3] = [tr["x"], tr["y"], tr["z"]]
        out[(t["header"]["frame_id"], t["child_frame_id"])] = T
    return out


def _urdf_with_frames(robot_urdf, origins_yaml, tf_frames):
    """The robot's own URDF with the chain joints' origins set from joint_origins.yaml and the static transforms
    added as fixed joints (read with ElementTree, not with kinecal's URDF code)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(robot_urdf).getroot()
    joints = yaml.safe_load(open(origins_yaml))["joints"]
    for j in root.findall("joint"):
        if j.get("name") in joints:
            o = j.find("origin")
            o.set("xyz", " ".join(repr(float(v)) for v in joints[j.get("name")]["xyz"]))
            o.set("rpy", " ".join(repr(float(v)) for v in joints[j.get("name")]["rpy"]))
    for (parent, child), T in tf_frames.items():
        if parent not in {ln.get("name") for ln in root.findall("link")}:
            ET.SubElement(root, "link", name=parent)
        if child not in {ln.get("name") for ln in root.findall("link")}:
            ET.SubElement(root, "link", name=child)
        j = ET.SubElement(root, "joint", name=f"{parent}-{child}", type="fixed")
        ET.SubElement(j, "parent", link=parent)
        ET.SubElement(j, "child", link=child)
        rpy = pin.rpy.matrixToRpy(T[:3, :3])
        ET.SubElement(j, "origin", xyz=" ".join(repr(float(v)) for v in T[:3, 3]), rpy=" ".join(repr(float(v)) for v in rpy))
    return ET.tostring(root, encoding="unicode")


def test_ros_frames_reproduce_the_calibrated_base_tool_and_fk(ur10_cal, tmp_path):
    chain, x = ur10_cal.chain, ur10_cal.solution.x
    rep = ur10_cal.export_ros_frames(str(tmp_path / "ros"))
    files = rep["files"]
    frames = _tf_yaml_frames(files["tf_static"])
    assert set(frames) == {("kinecal_world", "world"), ("wrist_3_link", "kinecal_tool")}
    # the static transforms against the placement model's own base and tool transforms: the chain's base frame
    # 'universe' is the URDF root 'world', its tool frame 'wrist_3_link' the tool link
    P = dict(zip(chain.params.names, x)).__getitem__
    for key, block in ((("kinecal_world", "world"), "base"), (("wrist_3_link", "kinecal_tool"), "tool")):
        T = np.asarray(placement_transform(P, block), float)
        assert np.linalg.norm(frames[key][:3, 3] - T[:3, 3]) < 1e-9
        assert tf.rotation_angle(T[:3, :3].T @ frames[key][:3, :3]) < 1e-9
    # the command lines say the same, and their rpy form is tf2's setRPY of the same rotation
    lines = [ln for ln in open(files["static_transform_publisher"]) if "static_transform_publisher --x" in ln]
    assert len(lines) == 4
    assert subprocess.run(["sh", "-n", files["static_transform_publisher"]]).returncode == 0  # a valid script
    for line in lines:
        v = dict(re.findall(r"--([a-z-]+) (\S+)", line))
        T = frames[(v["frame-id"], v["child-frame-id"])]
        assert np.abs(np.array([float(v[c]) for c in "xyz"]) - T[:3, 3]).max() < 1e-15
        q_true = pin.Quaternion(T[:3, :3]).coeffs()
        q = (_tf2_setrpy(*(float(v[c]) for c in ("roll", "pitch", "yaw")))
             if "roll" in v else np.array([float(v[c]) for c in ("qx", "qy", "qz", "qw")]))
        assert _same_rotation(q, q_true) < 1e-15
    # the robot's URDF with the joint origins and the two static transforms: pinocchio gives the calibrated FK
    ep, er, _ = pose_errors(_urdf_with_frames(UR10_URDF, files["joint_origins"], frames), chain, x)
    assert ep < 1e-9 and er < 1e-9, (ep, er)
    # the URDF snippet holds the same two frames as fixed joints
    snippet = open(files["urdf_snippet"]).read()
    pm = pin.buildModelFromXML(snippet.replace('<robot name="kinecal_frames">', '<robot name="s"><link name="r"/>'
                                               '<joint name="a" type="fixed"><parent link="r"/><child link='
                                               '"kinecal_world"/></joint><link name="kinecal_world"/>', 1)
                               .replace('<parent link="wrist_3_link"/>', '<parent link="kinecal_world"/>'))
    d = pm.createData()
    pin.framesForwardKinematics(pm, d, pin.neutral(pm))
    for (parent, child), T in frames.items():
        M = np.asarray(d.oMf[pm.getFrameId(child)].homogeneous)
        assert np.abs(M - T).max() < 1e-14, child


@pytest.mark.parametrize("pitch", [np.pi / 2, np.pi / 2 - 1e-9, -np.pi / 2, -np.pi / 2 + 3e-12])
def test_frames_near_gimbal_lock(pitch, tmp_path):
    """rpy as written (URDF = tf2 convention) reproduces frames at and near pitch = +-pi/2, where roll and yaw are
    one degree of freedom: in the command line (tf2's setRPY), in the tf2 YAML and through a whole chain."""
    rng = np.random.default_rng(11)
    for _ in range(10):
        T = tf.mul(tf.trans(*rng.uniform(-1, 1, 3)), tf.rpy(rng.uniform(-3, 3), pitch, rng.uniform(-3, 3)))
        f = FramePose("a", "b", np.asarray(T, float))
        v = dict(re.findall(r"--([a-z-]+) (\S+)", static_transform_command(f, "rpy")))
        q = _tf2_setrpy(*(float(v[c]) for c in ("roll", "pitch", "yaw")))
        assert _same_rotation(q, pin.Quaternion(f.T[:3, :3]).coeffs()) < 1e-14
        path = tmp_path / "t.yaml"
        path.write_text(tf_static_yaml([f]))
        assert np.abs(_tf_yaml_frames(path)[("a", "b")] - f.T).max() < 1e-14
    # a calibrated UR5 whose base and tool frames sit at the lock
    chain = ur5()
    x = np.array(perturbed_parameters(chain, 0.005, np.radians(0.5), rng), float)
    for name in ("base.ry", "tool.ry"):
        x[chain.params.names.index(name)] = pitch
    rep = export_ros_frames(chain, x, "ur5", str(tmp_path / "ros"))
    assert rep["max_error_m"] < 1e-9 and rep["max_error_rad"] < 1e-9
    frames = _tf_yaml_frames(rep["files"]["tf_static"])
    from kinecal.models.urdf_export import urdf_path_of

    ep, er, _ = pose_errors(_urdf_with_frames(urdf_path_of("ur5"), rep["files"]["joint_origins"], frames), chain, x)
    assert ep < 1e-9 and er < 1e-9, (ep, er)


def test_numbers_as_written():
    rng = np.random.default_rng(0)
    values = np.concatenate([rng.normal(0, 1, 300) * 10.0 ** rng.integers(-11, 6, 300),
                             [1e-5, -2.5e-11, 1e16, 0.1 + 0.2, np.pi / 2, 1.0, -3.0, 1e-12]])
    for v in values[np.abs(values) >= 1e-12]:
        s = number_text(v)
        assert float(s) == v  # round trip
        assert type(yaml.safe_load(f"v: {s}")["v"]) is float, s  # a YAML 1.1 float (what xacro's load_yaml reads)
        digits = len(re.sub(r"[^0-9]", "", s.split("e")[0]).strip("0")) or 1  # significant digits
        if digits > 1:  # shortest: one significant digit fewer does not read back
            assert float(f"{v:.{digits - 2}e}") != v, (v, s)
    for v in (0.0, -0.0, 1e-13, -9.99e-13, 5e-324):
        assert number_text(v) == "0.0"
    with pytest.raises(ValueError):
        number_text(float("nan"))


# ----------------------------------------------------------------------------------------------------------
# xacro robots in

def _ur10_xacro(tmp_path):
    """A small xacro of the bundled UR10: the robot in a package 'ur10_cell' found by $(find), its file name an
    argument that is not declared (so it has no default: a value must be given)."""
    src = open(UR10_URDF).read()
    body = re.sub(r"<robot[^>]*>", '<robot xmlns:xacro="http://www.ros.org/wiki/xacro">', src[src.index("<robot"):],
                  count=1)
    pkg = tmp_path / "ur10_cell"
    (pkg / "urdf").mkdir(parents=True)
    (pkg / "urdf" / "ur10_body.xacro").write_text('<?xml version="1.0"?>\n' + body)
    top = tmp_path / "ur10.urdf.xacro"
    top.write_text('<?xml version="1.0"?>\n<robot xmlns:xacro="http://www.ros.org/wiki/xacro" name="ur10">\n'
                   '  <xacro:include filename="$(find ur10_cell)/urdf/$(arg body)"/>\n</robot>\n')
    return str(top), str(pkg)


def test_a_xacro_robot_calibrates_as_its_urdf(ur10_cal, tmp_path, monkeypatch):
    from kinecal.studies import calibrate

    monkeypatch.setenv("KINECAL_CACHE", str(tmp_path / "cache"))
    top, pkg = _ur10_xacro(tmp_path)
    cal = calibrate(**{**UR10, "robot": top}, xacro_arg=("body:=ur10_body.xacro",), package_dir=(f"ur10_cell={pkg}",))
    assert np.array_equal(cal.solution.x, ur10_cal.solution.x)
    assert cal.metrics == ur10_cal.metrics
    assert cal.options.robot.startswith(str(tmp_path / "cache")) and cal.options.robot.endswith("ur10.urdf")
    assert cal.result["provenance"]["files"]["xacro"]["path"] == top
    # the exports read the expanded URDF
    a, b = str(tmp_path / "a.yaml"), str(tmp_path / "b.yaml")
    cal.export_ur_kinematics(a)
    ur10_cal.export_ur_kinematics(b)
    body = lambda p: [ln for ln in open(p) if not ln.startswith("#")]  # noqa: E731 (the header names the file)
    assert body(a) == body(b)


def _cli(capsys, *args):
    """kinecal ARGS in this process: (exit status, stdout, stderr)."""
    from kinecal.studies.cli import main

    capsys.readouterr()
    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_xacro_errors_name_the_missing_package_or_argument(tmp_path, capsys):
    top, pkg = _ur10_xacro(tmp_path)
    common = ["calibrate", "--robot", top, "--data", "kinecal-data:ur10", "--base-frame", "universe", "--tool-frame",
              "wrist_3_link", "--out", str(tmp_path / "out")]
    for extra, expected in (
            (["--xacro-arg", "body:=ur10_body.xacro"], "package 'ur10_cell' is not given; add --package-dir "
                                                       "ur10_cell=DIR"),
            (["--package-dir", f"ur10_cell={pkg}"], "xacro argument 'body' is used without a value"),
            (["--package-dir", f"ur10_cell={tmp_path / 'nowhere'}"], "is not a folder"),
            (["--xacro-arg", "body"], "--xacro-arg 'body': expected name:=value")):
        code, _, err = _cli(capsys, *common, *extra)
        assert code == 2, err
        assert len(err.strip().splitlines()) == 1 and expected in err, err
    code, _, err = _cli(capsys, "calibrate", "--robot", "ur5", "--xacro-arg", "a:=b", "--out", str(tmp_path / "o2"))
    assert code == 2 and "apply to a .xacro --robot" in err


def test_without_the_xacro_package_the_error_names_the_extra(tmp_path, monkeypatch):
    from kinecal.models.xacro_input import XacroError, expand_xacro

    top, pkg = _ur10_xacro(tmp_path)
    monkeypatch.setitem(sys.modules, "xacro", None)  # import xacro raises ImportError
    with pytest.raises(XacroError, match=r"kinecal\[xacro\]"):
        expand_xacro(top, {"body": "ur10_body.xacro"}, {"ur10_cell": pkg})


def test_cli_exports_and_help(tmp_path, capsys):
    out = tmp_path / "out"
    code, stdout, err = _cli(capsys, "calibrate", "--robot", "kinecal-data:ur10", "--data", "kinecal-data:ur10", "--base-frame", "universe",
             "--tool-frame", "wrist_3_link", "--prior", "none", "--loss", "l2", "--out", str(out),
             "--export-ur-kinematics", str(tmp_path / "ur10.yaml"), "--export-ros-frames", str(tmp_path / "ros"))
    assert code == 0, err
    assert "ur10.yaml" in stdout and "ROS frames" in stdout
    assert sorted(os.listdir(tmp_path / "ros")) == ["calibrated_frames.urdf", "joint_origins.yaml",
                                                     "static_transform_publisher.sh", "static_transforms.yaml"]
    import json

    from kinecal.studies.report import write_report

    page = open(write_report(str(out), str(out / "report.html"))).read()  # the report links the exported files
    assert "ur10.yaml" in page and "static_transforms.yaml" in page
    exports = json.load(open(out / "result.json"))["exports"]
    assert exports["ur_kinematics"]["hash"] in open(tmp_path / "ur10.yaml").read()
    assert exports["ros_frames"]["max_error_m"] < 1e-9
    # a robot that is not a UR arm: one line naming the joint, before the fit, nothing written
    code, stdout, err = _cli(capsys, "calibrate", "--robot", "panda", "--out", str(tmp_path / "p"),
                             "--export-ur-kinematics", str(tmp_path / "p.yaml"), "--export-ros-frames",
                             str(tmp_path / "pros"))
    assert code == 2 and "panda_joint1" in err and len(err.strip().splitlines()) == 1, err
    assert not os.path.exists(tmp_path / "p.yaml") and not os.path.exists(tmp_path / "pros")
    assert not os.path.exists(tmp_path / "p" / "result.json")
    with pytest.raises(SystemExit):
        _cli(capsys, "calibrate", "--help")
    h = capsys.readouterr().out
    for flag in ("--export-ur-kinematics", "--export-ros-frames", "--xacro-arg", "--package-dir"):
        assert flag in h


def test_a_config_file_names_package_folders_relative_to_itself(tmp_path):
    from kinecal.studies.calibration import CalibrateOptions, read_config

    top, pkg = _ur10_xacro(tmp_path)
    cfg = tmp_path / "cell.toml"
    cfg.write_text('robot = "ur10.urdf.xacro"\npackage_dir = ["ur10_cell=ur10_cell"]\n'
                   'xacro_arg = ["body:=ur10_body.xacro"]\n')
    opts = CalibrateOptions.from_mapping(read_config(str(cfg)))
    assert opts.robot == top and opts.package_dir == (f"ur10_cell={pkg}",)
    assert opts.xacro_arg == ("body:=ur10_body.xacro",)
