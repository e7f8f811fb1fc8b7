"""Calibrated URDF and DH-table export: pinocchio on the written file against kinecal's calibrated FK.

The reference is always kinecal's own chain.fk(q, x) (CasADi expression of the structure), the tested output a
file read back by an independent reader (pinocchio's URDF parser, kinecal's DH loader)."""
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

from kinecal.models import Param, Structure, load_robot, model_names, register_model
from kinecal.models import transforms as tf
from kinecal.models.structures import DHTable, JointOffset, dh_frames
from kinecal.models.urdf_export import (ExportError, configuration_by_name, dh_table_fk, export_dh_table,
                                        export_urdf, read_dh_export, urdf_path_of, urdf_rpy, world_twists)
from kinecal.problems.simulate import perturbed_parameters, random_configurations
from conftest import HERE, REAL


@register_model("test_craig_dh")
class CraigDH(Structure):
    """A user's structure, plugged in here: Craig's modified (proximal) DH, A_i = Rx(alpha_i) Tx(a_i)
    Rz(theta_i + q_i) Tz(d_i) (d_i + q_i for a prismatic joint), where (alpha_i, a_i) place joint i's axis from
    the previous one. Nominal values from kinecal's Paul DH frames: Paul's (a, alpha) of link i-1 are Craig's of
    link i (Tx and Rx commute), the first is 0 and the last Paul row's (zero in those frames) stays in `post`."""

    description = "test plugin: Craig's modified DH (alpha, a, theta, d per joint)"
    columns = (("alpha", "rad"), ("a", "m"), ("theta", "rad"), ("d", "m"))

    def __init__(self, skeleton):
        super().__init__(skeleton)
        self.pre, rows, post, _ = dh_frames(skeleton)
        alpha_prev = a_prev = 0.0
        for j, (theta, d, a, alpha) in zip(skeleton.joints, rows):
            nominal = {"alpha": alpha_prev, "a": a_prev, "theta": theta, "d": d}
            self.params += [Param(f"{j.name}.{c}", float(nominal[c]), u) for c, u in self.columns]
            alpha_prev, a_prev = alpha, a
        self.post = tf.mul(tf.tx(a_prev), tf.rx(alpha_prev), post)

    @classmethod
    def dh_link(cls, kind, qi, value, components):
        theta, d = value("theta"), value("d")
        theta, d = (theta + qi, d) if kind == "R" else (theta, d + qi)
        return tf.mul(tf.rx(value("alpha")), tf.tx(value("a")), tf.rz(theta), tf.tz(d))

    def fk(self, q, P):
        T = self.pre
        for i, j in enumerate(self.skeleton.joints):
            T = tf.mul(T, self.dh_link(j.kind, q[i], lambda c, j=j: P(f"{j.name}.{c}"), None))
        return tf.mul(T, self.post)

    def joint_offsets(self, P):
        nominal = {p.name: p.nominal for p in self.params}
        keys = {j.name: f"{j.name}.{'theta' if j.kind == 'R' else 'd'}" for j in self.skeleton.joints}
        return {j: JointOffset(P(k) - nominal[k], f"change of {k} (Craig DH)") for j, k in keys.items()}

    def dh_table(self, P):
        rows = [{c: P(f"{j.name}.{c}") for c, _ in self.columns} for j in self.skeleton.joints]
        return DHTable(formula="A = Rx(alpha) Tx(a) Rz(theta) Tz(d)", columns=self.columns, rows=rows,
                       pre=self.pre, post=self.post, plain=False)

TIAGO_URDF = f"{REAL}/tiago/tiago_48_schunk.urdf"
ROBOTS = {"ur5": ("ur5", None, None), "panda": ("panda", None, None),
          "tiago": (TIAGO_URDF, "universe", "wrist_ft_tool_link")}
MODELS = ["placement", "dh", "mdh", "xdh", "poe", "complete", "complete_shifted"]
_CHAINS = {}


def chain_of(robot, model="placement"):
    """Chains are cached per (robot, model): example-robot-data loads cost ~0.7 s each."""
    if robot not in _CHAINS:
        spec, b, t = ROBOTS[robot]
        _CHAINS[robot] = load_robot(spec, b, t)
    key = (robot, model)
    if key not in _CHAINS:
        _CHAINS[key] = _CHAINS[robot].with_structure(model)
    return _CHAINS[key]


def pose_errors(chain, x, urdf, Q, frame="kinecal_tool", marker=None):
    pm = pin.buildModelFromUrdf(urdf)
    d = pm.createData()
    fid = pm.getFrameId(frame)
    assert fid < len(pm.frames), f"{frame} missing"
    ep = er = 0.0
    for q in Q:
        pin.framesForwardKinematics(pm, d, configuration_by_name(pm, chain.joint_names, q))
        T = np.asarray(d.oMf[fid].homogeneous)
        Tk = chain.fk(q, x) if marker is None else np.asarray(chain.symbolic_fk(q, x, marker), float)
        ep = max(ep, np.linalg.norm(T[:3, 3] - Tk[:3, 3]))
        er = max(er, tf.rotation_angle(Tk[:3, :3].T @ T[:3, :3]))
    return ep, er


def test_all_registered_structures_are_covered():
    # a new built-in structure must be added to MODELS (the plugin of tests/plugin_model.py may be registered too)
    assert set(MODELS) <= set(model_names())


@pytest.mark.parametrize("robot", list(ROBOTS))
def test_exported_urdf_reproduces_calibrated_fk_for_every_model(robot, tmp_path):
    rng = np.random.default_rng(7)
    worst = {}
    for model in MODELS:
        chain = chain_of(robot, model)
        x = perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
        out = str(tmp_path / f"{robot}_{model}.urdf")
        rep = export_urdf(chain, x, urdf_path_of(ROBOTS[robot][0]), out, verify=0)
        assert os.path.exists(out) and os.path.exists(rep["sidecar"])
        Q = np.vstack([np.zeros(chain.n_joints), random_configurations(chain, 25, rng)])
        ep, er = pose_errors(chain, x, out, Q)
        worst[model] = (ep, er)
        assert ep < 1e-9 and er < 1e-9, (model, ep, er)
        # the perturbation is real: the nominal URDF is millimetres away from the calibrated pose
        nominal_ep, _ = pose_errors(chain, x, urdf_path_of(ROBOTS[robot][0]), Q[:3], ROBOTS[robot][2] or
                                    chain.skeleton.tool_frame)
        assert nominal_ep > 1e-4
    print(robot, {m: f"{e[0]:.1e} m {e[1]:.1e} rad" for m, e in worst.items()})


def _by_name(root, tag):
    return {e.get("name"): e for e in root.findall(tag)}


def _xml(e):
    """The element as text, without the whitespace that follows it (the tail is its parent's layout)."""
    tail, e.tail = e.tail, None
    try:
        return ET.tostring(e)
    finally:
        e.tail = tail


@pytest.mark.parametrize("robot", list(ROBOTS))
def test_everything_but_the_chain_joint_origins_is_kept(robot, tmp_path):
    chain = chain_of(robot, "dh")
    x = perturbed_parameters(chain, 1e-3, np.radians(0.1), np.random.default_rng(3))
    src = urdf_path_of(ROBOTS[robot][0])
    out = str(tmp_path / "out.urdf")
    export_urdf(chain, x, src, out, sidecar=False)
    a, b = (ET.parse(f, parser=ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))).getroot()
            for f in (src, out))
    la, lb = _by_name(a, "link"), _by_name(b, "link")
    assert set(lb) == set(la) | {"kinecal_world", "kinecal_tool"}
    for name, e in la.items():  # links untouched: inertias, meshes, materials
        assert _xml(e) == _xml(lb[name]), name
    ja, jb = _by_name(a, "joint"), _by_name(b, "joint")
    assert set(jb) == set(ja) | {"kinecal_world_joint", "kinecal_tool_joint"}
    moved, changed = set(chain.joint_names), []
    for name, e in ja.items():
        if name not in moved:
            assert _xml(e) == _xml(jb[name]), name
            continue
        assert e.attrib == jb[name].attrib
        keep = [_xml(c) for c in e if c.tag != "origin"]
        assert keep == [_xml(c) for c in jb[name] if c.tag != "origin"], name
        changed.append(e.find("origin").attrib != jb[name].find("origin").attrib)
    # (in DH the first axis is the base frame's z: with the base error in kinecal_world_joint its origin may stay)
    assert sum(changed) >= len(moved) - 1
    others = [_xml(c) for c in a if c.tag not in ("link", "joint")]  # materials, transmissions, gazebo, comments
    assert others == [_xml(c) for c in b if c.tag not in ("link", "joint")][1:]  # [0]: kinecal's comment
    assert b[0].tag is ET.Comment and "kinecal" in b[0].text
    # spot checks, named: a mass, a mesh file, a joint limit
    link = next(n for n, e in la.items() if e.find("inertial/mass") is not None)
    assert la[link].find("inertial/mass").get("value") == lb[link].find("inertial/mass").get("value")
    mesh = next(e for e in a.iter("mesh"))
    assert mesh.get("filename") in {m.get("filename") for m in b.iter("mesh")}
    j = chain.joint_names[1]
    assert ja[j].find("limit").attrib == jb[j].find("limit").attrib
    with open(src) as f, open(out) as g:  # the prolog (declaration, licence comments) is kept verbatim
        head = f.read().split("<robot")[0]
        assert g.read().startswith(head)


def test_world_twists_give_the_exact_product_of_exponentials():
    """T(q) = prod exp([xi_i] q_i) T(0) at configurations far from the delta used to find xi."""
    rng = np.random.default_rng(11)
    for model in ("dh", "xdh", "complete_shifted"):
        chain = chain_of("tiago", model)
        x = perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
        xi = world_twists(chain, x)
        T0 = chain.fk(np.zeros(chain.n_joints), x)
        for q in random_configurations(chain, 5, rng):
            T = np.eye(4)
            for (v, w), qi in zip([(s[:3], s[3:]) for s in xi], q):
                T = T @ np.asarray(pin.exp6(pin.Motion(v * qi, w * qi)).homogeneous)
            assert np.abs(T @ T0 - chain.fk(q, x)).max() < 1e-12


def test_urdf_rpy_round_trip_near_gimbal_lock():
    """Frames composed in floating point (rounding ~1e-16 in every entry) at and near pitch = +-pi/2, where the
    plain atan2 formulas (tf.rpy_from_matrix) lose up to the whole yaw/roll split."""
    rng = np.random.default_rng(5)
    for pitch in (np.pi / 2, np.pi / 2 - 1e-9, -np.pi / 2 + 3e-12, 0.3):
        for _ in range(20):
            A = tf.rpy(*rng.uniform(-3, 3, 3))[:3, :3]
            R = A.T @ (A @ tf.rpy(rng.uniform(-3, 3), pitch, rng.uniform(-3, 3))[:3, :3])
            assert np.abs(tf.rpy(*urdf_rpy(R))[:3, :3] - R).max() < 1e-14


def test_joint_offset_is_listed_and_folded_into_the_origins(tmp_path):
    """A pure offset of elbow_joint (rotation error about its axis) moves the tool like q_elbow + offset."""
    chain = chain_of("ur5", "placement")
    elbow = next(j for j in chain.skeleton.joints if j.name == "elbow_joint")
    comp = "xyz"[int(np.argmax(np.abs(elbow.axis)))]
    offset = 0.01 * np.sign(max(elbow.axis, key=abs))
    x = chain.params.vector({f"elbow_joint.r{comp}": offset})
    rep = export_urdf(chain, x, urdf_path_of("ur5"), str(tmp_path / "o.urdf"))
    assert rep["joint_offsets"]["elbow_joint"]["offset"] == pytest.approx(0.01, abs=1e-15)
    assert rep["joint_offsets"]["shoulder_pan_joint"]["offset"] == 0.0
    # the nominal robot at q + offset e_elbow is the exported robot at q
    pm_nom = pin.buildModelFromUrdf(urdf_path_of("ur5"))
    pm_out = pin.buildModelFromUrdf(str(tmp_path / "o.urdf"))
    k = chain.joint_names.index("elbow_joint")
    for q in random_configurations(chain, 5, np.random.default_rng(2)):
        dn, do = pm_nom.createData(), pm_out.createData()
        qn = q.copy()
        qn[k] += 0.01
        pin.framesForwardKinematics(pm_nom, dn, configuration_by_name(pm_nom, chain.joint_names, qn))
        pin.framesForwardKinematics(pm_out, do, configuration_by_name(pm_out, chain.joint_names, q))
        assert np.abs(dn.oMf[pm_nom.getFrameId("tool0")].homogeneous
                      - do.oMf[pm_out.getFrameId("kinecal_tool")].homogeneous).max() < 1e-12
    # DH: the offset is the change of theta; POE has none
    dh = chain_of("ur5", "dh")
    xd = perturbed_parameters(dh, 1e-3, np.radians(0.1), np.random.default_rng(4))
    rep = export_urdf(dh, xd, urdf_path_of("ur5"), str(tmp_path / "d.urdf"), sidecar=False)
    k = dh.params.index("wrist_2_joint.theta")
    assert rep["joint_offsets"]["wrist_2_joint"]["offset"] == pytest.approx(xd[k] - dh.params.nominal[k], abs=1e-15)
    poe = chain_of("ur5", "poe")
    rep = export_urdf(poe, poe.params.nominal, urdf_path_of("ur5"), str(tmp_path / "p.urdf"), sidecar=False)
    assert all(v is None for v in rep["joint_offsets"].values())


def test_extra_markers_become_links(tmp_path):
    spec = urdf_path_of("ur5")
    chain = load_robot(spec, "universe", "tool0", "mdh", markers=(1, 2))
    x = perturbed_parameters(chain, 1e-3, np.radians(0.1), np.random.default_rng(8))
    x[chain.params.index("tool2.x")] += 0.05
    out = str(tmp_path / "m.urdf")
    export_urdf(chain, x, spec, out, sidecar=False)
    Q = random_configurations(chain, 5, np.random.default_rng(9))
    assert max(pose_errors(chain, x, out, Q, "kinecal_tool2", marker=2)) < 1e-9


# -- DH tables ------------------------------------------------------------------------------------

@pytest.mark.parametrize("robot", list(ROBOTS))
def test_dh_table_round_trip_through_kinecals_dh_loader(robot, tmp_path):
    chain = chain_of(robot, "dh")
    x = perturbed_parameters(chain, 1e-3, np.radians(0.1), np.random.default_rng(21))
    path = str(tmp_path / "dh.csv")
    export_dh_table(chain, x, path)
    back = load_robot(path, model="dh")  # models/robots.py read_dh_csv
    _, _, base_T, tool_T = read_dh_export(path)
    assert back.joint_names == chain.joint_names
    assert [j.kind for j in back.skeleton.joints] == [j.kind for j in chain.skeleton.joints]
    assert np.allclose(back.skeleton.limits, chain.skeleton.limits)
    for q in random_configurations(chain, 10, np.random.default_rng(22)):
        T = base_T @ back.fk(q) @ tool_T
        assert np.abs(T - chain.fk(q, x)).max() < 1e-12


@pytest.mark.parametrize("model", ["mdh", "xdh"])
def test_modified_and_extended_dh_tables_read_back(model, tmp_path):
    chain = chain_of("panda", model)
    x = perturbed_parameters(chain, 1e-3, np.radians(0.1), np.random.default_rng(23))
    path = str(tmp_path / f"{model}.csv")
    export_dh_table(chain, x, path)
    m, df, _, _ = read_dh_export(path)
    assert m == model and ({"beta_deg"} if model == "mdh" else {"g", "gamma_deg"}) <= set(df.columns)
    for q in random_configurations(chain, 10, np.random.default_rng(24)):
        assert np.abs(dh_table_fk(path, q) - chain.fk(q, x)).max() < 1e-12


# -- plugged-in structures -------------------------------------------------------------------------

def test_a_plugged_in_structure_exports_its_joint_offsets_and_dh_rows(tmp_path):
    """The structure registered above says what its offsets and DH rows are; urdf_export asks it, by no name."""
    chain = chain_of("panda", "test_craig_dh")
    Q = random_configurations(chain, 10, np.random.default_rng(41))
    nominal_fk = chain_of("panda", "placement").fk_many(Q)
    assert np.abs(chain.fk_many(Q) - nominal_fk).max() < 1e-12  # a valid structure: the robot at nominal
    x = perturbed_parameters(chain, 1e-3, np.radians(0.1), np.random.default_rng(42))
    nominal = dict(zip(chain.params.names, chain.params.nominal))
    value = dict(zip(chain.params.names, x))

    out = str(tmp_path / "craig.urdf")
    rep = export_urdf(chain, x, urdf_path_of("panda"), out)  # checked by pinocchio before the rename
    assert rep["verified_max_position_error_m"] < 1e-9 and rep["verified_max_rotation_error_rad"] < 1e-9
    with open(rep["sidecar"]) as f:
        side = json.load(f)
    for j in chain.joint_names:
        k = f"{j}.theta"
        offset = rep["joint_offsets"][j]
        assert offset["offset"] == pytest.approx(value[k] - nominal[k], abs=1e-15) and offset["unit"] == "rad"
        assert offset["offset_deg"] == pytest.approx(np.degrees(value[k] - nominal[k]), abs=1e-12)
        assert offset["from"] == f"change of {k} (Craig DH)" and side["joint_offsets"][j] == offset
    assert side["model"] == "test_craig_dh"

    path = str(tmp_path / "craig.csv")
    res = export_dh_table(chain, x, path)
    model, df, base_T, tool_T = read_dh_export(path)
    assert model == "test_craig_dh" and res["model"] == model
    assert list(df.columns) == ["joint", "type", "alpha_deg", "a", "theta_deg", "d", "lower", "upper"]
    assert np.allclose(df["theta_deg"], np.degrees([value[f"{j}.theta"] for j in chain.joint_names]), atol=1e-13)
    assert np.allclose(df["a"], [value[f"{j}.a"] for j in chain.joint_names], atol=1e-16)
    with open(path) as f:
        header = f.read().split("joint,")[0]
    assert "# link transform A = Rx(alpha) Tx(a) Rz(theta) Tz(d);" in header
    assert "# NOTE: the link transform is not plain DH; read with" in header
    for q in Q:  # read back with the plug-in's own link transform
        assert np.abs(dh_table_fk(path, q) - chain.fk(q, x)).max() < 1e-12


def test_structures_without_dh_rows_say_so_by_name(tmp_path):
    for model in ("poe", "complete"):
        chain = chain_of("ur5", model)
        with pytest.raises(ExportError, match=f"'{model}' model structure has no DH rows.*test_craig_dh"):
            export_dh_table(chain, chain.params.nominal, str(tmp_path / "no.csv"))
    assert os.listdir(tmp_path) == []


def test_the_plugin_files_structure_lists_its_joint_offsets(tmp_path):
    """tests/plugin_model.py (what `--plugin FILE.py` loads) gives its offsets through the same export. In a
    fresh interpreter: loading the file here would register its structure a second time in test_cli."""
    script = (
        "import json, runpy, sys\n"
        "runpy.run_path(sys.argv[1])\n"
        "from kinecal.models import load_robot\n"
        "from kinecal.models.urdf_export import export_urdf, urdf_path_of\n"
        "chain = load_robot('ur5', model='test_offsets')\n"
        "x = chain.params.vector({'elbow_joint.offset': 0.01, 'shoulder_pan_joint.dz': 0.002})\n"
        "rep = export_urdf(chain, x, urdf_path_of('ur5'), sys.argv[2])\n"
        "print(json.dumps(rep['joint_offsets']))\n")
    run = subprocess.run([sys.executable, "-c", script, os.path.join(HERE, "plugin_model.py"),
                          str(tmp_path / "plugin.urdf")], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    offsets = json.loads(run.stdout.strip().splitlines()[-1])
    assert offsets["elbow_joint"] == {"offset": 0.01, "unit": "rad", "from": "elbow_joint.offset",
                                      "offset_deg": pytest.approx(0.5729577951308232, rel=1e-15)}
    assert all(offsets[j]["offset"] == 0.0 for j in offsets if j != "elbow_joint")
    assert os.path.exists(tmp_path / "plugin.calibration.json")


# -- bad input ------------------------------------------------------------------------------------

def test_bad_inputs_name_the_culprit_and_write_nothing(tmp_path):
    ur5 = urdf_path_of("ur5")
    out = str(tmp_path / "bad.urdf")
    up = load_robot(ur5, "wrist_3_link", "base_link")  # the path goes up the tree
    with pytest.raises(ExportError, match="wrist_3_joint.*up the tree"):
        export_urdf(up, up.params.nominal, ur5, out)
    comp = load_robot(ur5, "universe", "tool0", compliance=["elbow_joint"])
    with pytest.raises(ExportError, match="elbow_joint.*compliance"):
        export_urdf(comp, comp.params.nominal, ur5, out)
    chain = chain_of("ur5", "placement")
    jm = chain.with_joint_models(["wrist_1_joint"])
    with pytest.raises(ExportError, match="wrist_1_joint.*joint-level"):
        export_urdf(jm, jm.params.nominal, ur5, out)
    with pytest.raises(ExportError, match="wrist_1_joint.*joint-level"):
        export_dh_table(jm, jm.params.nominal, str(tmp_path / "bad.csv"))
    with pytest.raises(ExportError, match="'shoulder_pan_joint' of the chain is not in the URDF"):
        export_urdf(chain, chain.params.nominal, urdf_path_of("panda"), out)
    # same joint names, other geometry
    text = open(ur5).read().replace('xyz="0.0 -0.1197 0.425"', 'xyz="0.0 -0.1197 0.5"')
    other = tmp_path / "other.urdf"
    other.write_text(text)
    with pytest.raises(ExportError, match="does not describe the chain's robot"):
        export_urdf(chain, chain.params.nominal, str(other), out)
    # exporting an exported file again
    good = str(tmp_path / "good.urdf")
    export_urdf(chain, chain.params.nominal, ur5, good, sidecar=False)
    with pytest.raises(ExportError, match="kinecal_world"):
        export_urdf(chain, chain.params.nominal, good, out)
    with pytest.raises(ExportError, match="parameter vector has 3 values"):
        export_urdf(chain, np.zeros(3), ur5, out)
    with pytest.raises(ExportError, match="'placement' model"):
        export_dh_table(chain, chain.params.nominal, str(tmp_path / "bad.csv"))
    with pytest.raises(ExportError, match="not found"):
        export_urdf(chain, chain.params.nominal, str(tmp_path / "missing.urdf"), out)
    (tmp_path / "broken.urdf").write_text("<robot name='x'><link name='a'>")
    with pytest.raises(ExportError, match="cannot read URDF"):
        export_urdf(chain, chain.params.nominal, str(tmp_path / "broken.urdf"), out)
    assert not os.path.exists(out) and not os.path.exists(tmp_path / "bad.csv")
    assert sorted(os.listdir(tmp_path)) == ["broken.urdf", "good.urdf", "other.urdf"]  # no temporary files left


def test_failed_verification_leaves_no_file(tmp_path, monkeypatch):
    """A write that pinocchio would not reproduce is refused before the rename."""
    import kinecal.models.urdf_export as ue

    chain = chain_of("ur5", "placement")
    monkeypatch.setattr(ue, "_fmt", lambda v: " ".join(f"{float(c):.4f}" for c in v))  # a lossy writer
    x = perturbed_parameters(chain, 1e-3, np.radians(0.1), np.random.default_rng(1))
    out = str(tmp_path / "lossy.urdf")
    with pytest.raises(ExportError, match="does not reproduce"):
        export_urdf(chain, x, urdf_path_of("ur5"), out)
    assert os.listdir(tmp_path) == []


def test_cli_helpers(tmp_path):
    import argparse

    from kinecal.models.urdf_export import add_export_arguments, export_results

    p = argparse.ArgumentParser()
    add_export_arguments(p)
    a = p.parse_args(["--export-urdf", str(tmp_path / "c.urdf"), "--export-dh", str(tmp_path / "c.csv")])
    chain = chain_of("ur5", "dh")
    x = perturbed_parameters(chain, 1e-3, np.radians(0.1), np.random.default_rng(30))
    out = export_results(chain, x, "ur5", a.export_urdf, a.export_dh, log=lambda s: None)
    assert out["urdf"]["verified_max_position_error_m"] < 1e-9
    assert sorted(os.listdir(tmp_path)) == ["c.calibration.json", "c.csv", "c.urdf"]
    with pytest.raises(ExportError, match="puma7"):
        export_results(load_robot("puma7"), load_robot("puma7").params.nominal, "puma7", str(tmp_path / "p.urdf"))
