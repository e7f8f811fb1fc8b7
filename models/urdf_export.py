"""Calibrated robot descriptions out: a URDF whose joint origins carry the identified kinematics, and a DH table.

URDF export (``export_urdf``), for any model structure. Every kinecal structure is a chain of screw motions
(a pure rotation about, or translation along, a line that the parameters place), so the calibrated forward
kinematics of the measured frame is a product of exponentials in the (kinecal) world frame W,

    T(q) = exp([xi_1] q_1) ... exp([xi_n] q_n) T(0),          T = chain.fk(q, x)  (base, structure, tool),

and the world twists at q = 0 follow from kinecal's own FK: xi_i = log(T(delta e_i) T(0)^-1) / delta, exact for
any delta (here 0.5 rad or 0.1 m). For each chain joint a calibrated joint frame F_i (in W, at q = 0) is chosen
close to the nominal one: rotation = the nominal joint-frame rotation turned by the smallest rotation that maps
its URDF ``<axis>`` onto the calibrated axis direction; origin = the nominal joint origin projected onto the
calibrated axis line (revolute) or kept (prismatic). Then F_i M_i(q) F_i^-1 = exp([xi_i] q) and the URDF joint
origin is O_i = (pose of its parent link at q = 0)^-1 F_i, the parent link's pose being F_{i-1} (or the root's)
times the unchanged fixed-joint origins in between. By induction the URDF then gives link i at
prod_{k<=i} exp([xi_k] q_k) F_i, so a fixed link ``kinecal_tool`` with origin (pose of the tool link at 0)^-1 T(0)
reproduces T(q) for every q. The estimated base frame becomes a fixed joint from a new root link
``kinecal_world`` to the URDF's root link, origin Base(base.*) * (pose of the chain's base frame in the root)^-1.

Joint offsets (a constant added to q) have no field in a URDF; they are folded into the origins (the calibrated
F_i keep the nominal frame's rotation about the axis, the rest goes into the next origin) and listed separately
in the returned dict / JSON sidecar where the structure has one. The structure says what they are
(``Structure.joint_offsets``): for placement the component along the joint axis of the origin's rotation error
(rad, or the translation error along the axis in m for a prismatic joint); for dh, mdh, xdh the change of theta
(revolute) or d (prismatic); a plugged-in structure gives its own.

Everything else in the URDF (inertias, meshes, limits, transmissions, gazebo tags, comments) is kept as it was:
only the ``<origin>`` of the chain's joints changes, and two links and two fixed joints are added. Written
atomically (temporary file, checked by loading it with pinocchio, then renamed).

DH export (``export_dh_table``): the result of a structure with DH rows (``Structure.dh_table``: dh, mdh, xdh
or a plugged-in one) as a calibrated DH table (CSV, lengths in m, angles in deg, one row per joint at q = 0)
with the world -> DH frame 0 and DH frame n -> measured frame transforms in ``#`` header lines:
T_world_tool(q) = base_T A_1(q_1) ... A_n(q_n) tool_T, A_i the structure's own link transform
(``Structure.dh_link``). A plain-DH table is what ``models.robots.read_dh_csv`` (``load_robot(path.csv)``) reads;
``read_dh_export`` reads any of them back.
"""
from __future__ import annotations

import json
import os
import re
import xml.etree.ElementTree as ET

import numpy as np

from . import transforms as tf
from .common import atomic_write, number_text
from .structures import ExportError, get_model, placement_transform  # ExportError: defined with the structures

WORLD_LINK = "kinecal_world"
TOOL_LINK = "kinecal_tool"
MOVABLE = ("revolute", "continuous", "prismatic")
PLAIN_DH = ("theta", "d", "a", "alpha")  # the components of a Paul DH row


# ---------------------------------------------------------------------------------------------------------
# helpers

def urdf_path_of(spec: str) -> str:
    """The URDF file of a robot spec: a ``.urdf`` path as is, an example-robot-data name resolved to its file
    (without loading the robot)."""
    spec = str(spec)
    if spec.endswith(".urdf"):
        if not os.path.exists(spec):
            raise ExportError(f"URDF file not found: {spec}")
        return spec
    from os.path import join

    from example_robot_data.robots_loader import ROBOTS, getModelPath

    if spec not in ROBOTS:
        raise ExportError(f"'{spec}' is neither a .urdf file nor an example-robot-data robot "
                          f"(known: {', '.join(sorted(ROBOTS))})")
    cls = ROBOTS[spec]
    if not getattr(cls, "urdf_filename", ""):
        raise ExportError(f"example-robot-data robot '{spec}' has no URDF (it is described by an SDF file)")
    rel = join(cls.path, cls.urdf_subpath, cls.urdf_filename)
    path = os.path.normpath(join(cls.model_path or getModelPath(rel), rel))
    if not os.path.exists(path):
        raise ExportError(f"URDF of '{spec}' not found at {path}")
    return path


def _floats(text, n, default, where):
    if text is None:
        return np.array(default, float)
    try:
        v = np.array([float(s) for s in text.split()], float)
    except ValueError:
        raise ExportError(f"{where}: cannot read numbers from '{text}'") from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ExportError(f"{where}: expected {n} finite numbers, got '{text}'")
    return v


urdf_rpy = tf.rpy_from_matrix  # (roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll), exact near pitch +-pi/2


def _fmt(v) -> str:
    # the shortest text that reads back to the same double, |v| < 1e-12 as 0.0 (common.number_text)
    return " ".join(number_text(c) for c in v)


def _se3_log(T) -> np.ndarray:
    """SE(3) log (v [m], w [rad]) of a 4x4 transform (pinocchio.log6)."""
    import pinocchio as pin

    return np.asarray(pin.log6(pin.SE3(np.asarray(T[:3, :3]), np.asarray(T[:3, 3]))).vector, float)


def _minimal_rotation(a, b) -> np.ndarray:
    """The smallest rotation (3x3) taking the unit vector a to the unit vector b (b not opposite to a)."""
    c = float(a @ b)
    w = np.cross(a, b)
    s = np.linalg.norm(w)
    if s < 1e-15:
        return np.eye(3)
    return tf.axis_angle(w / s, np.arctan2(s, c))[:3, :3]


def _check_exportable(chain):
    rev = [j.name for j in chain.skeleton.joints if j.reversed]
    if rev:
        raise ExportError(f"joint '{rev[0]}' is traversed against its URDF direction (the chain "
                          f"{chain.skeleton.base_frame} -> {chain.skeleton.tool_frame} goes up the tree); a URDF "
                          "export needs a chain from a base frame down to the tool")
    if chain.compliant:
        j = chain.skeleton.joints[chain.compliant[0]].name
        raise ExportError(f"joint '{j}' has a compliance parameter ('{j}.k'); joint compliance cannot be "
                          "represented in a URDF or DH table")
    if chain.joint_models:
        j = chain.joint_models[0].joint
        raise ExportError(f"joint '{j}' has a joint-level model (scale/offset/eccentricity); it cannot be "
                          "represented in a URDF or DH table")


def _x_vector(chain, x):
    x = np.asarray(chain._p(x), float).ravel()
    if x.shape != (len(chain.params),):
        raise ExportError(f"parameter vector has {x.size} values, the chain has {len(chain.params)} "
                          f"({chain.params.names[0]} ... {chain.params.names[-1]})")
    if not np.all(np.isfinite(x)):
        bad = [n for n, v in zip(chain.params.names, x) if not np.isfinite(v)]
        raise ExportError(f"non-finite parameter value: {', '.join(bad[:5])}")
    return x


def _marker_pose(chain, q, x, m):
    return np.asarray(chain.symbolic_fk(np.asarray(q, float), x, m), float)


def _value_of(chain, x):
    """P(name): the value [m, rad] of a named parameter in the (checked) vector x."""
    return dict(zip(chain.params.names, x)).__getitem__


# ---------------------------------------------------------------------------------------------------------
# URDF tree

class _Urdf:
    """The parsed URDF: comments kept, namespaces re-registered, joints and links by name."""

    def __init__(self, path):
        self.path = path
        ns = []
        try:
            for _, (prefix, uri) in ET.iterparse(path, events=("start-ns",)):
                ns.append((prefix, uri))
            self.tree = ET.parse(path, parser=ET.XMLParser(target=ET.TreeBuilder(insert_comments=True)))
        except (ET.ParseError, OSError) as e:
            raise ExportError(f"cannot read URDF {path}: {e}") from None
        self.namespaces = ns
        for prefix, uri in ns:
            ET.register_namespace(prefix, uri)
        self.root = self.tree.getroot()
        if self.root.tag != "robot":
            raise ExportError(f"{path}: root element is <{self.root.tag}>, not <robot>")
        self.links = {e.get("name"): e for e in self.root.findall("link")}
        self.joints = {e.get("name"): e for e in self.root.findall("joint")}
        self.parent_joint = {}  # child link -> joint element
        for name, j in self.joints.items():
            p, c = j.find("parent"), j.find("child")
            if p is None or c is None:
                raise ExportError(f"{path}: joint '{name}' lacks <parent> or <child>")
            self.parent_joint[c.get("link")] = j
        roots = [n for n in self.links if n not in self.parent_joint]
        if len(roots) != 1:
            raise ExportError(f"{path}: a URDF tree has one root link, found {len(roots)} ({', '.join(roots[:5])})")
        self.root_link = roots[0]

    def joint(self, name):
        if name not in self.joints:
            raise ExportError(f"joint '{name}' of the chain is not in the URDF {self.path}")
        return self.joints[name]

    @staticmethod
    def type_of(j):
        return j.get("type", "")

    @staticmethod
    def parent_of(j):
        return j.find("parent").get("link")

    @staticmethod
    def child_of(j):
        return j.find("child").get("link")

    def origin(self, j):
        o = j.find("origin")
        where = f"{self.path}: joint '{j.get('name')}' <origin>"
        xyz = _floats(None if o is None else o.get("xyz"), 3, (0, 0, 0), where)
        r = _floats(None if o is None else o.get("rpy"), 3, (0, 0, 0), where)
        return tf.mul(tf.trans(*xyz), tf.rpy(*r))

    def axis(self, j):
        a = j.find("axis")
        v = _floats(None if a is None else a.get("xyz"), 3, (1, 0, 0), f"{self.path}: joint '{j.get('name')}' <axis>")
        n = np.linalg.norm(v)
        if n < 1e-12:
            raise ExportError(f"{self.path}: joint '{j.get('name')}' has a zero <axis>")
        return v / n

    def path_joints(self, ancestor, link):
        """Joints from `ancestor` down to `link` (raises when `ancestor` is not above `link`)."""
        out = []
        while link != ancestor:
            j = self.parent_joint.get(link)
            if j is None:
                raise ExportError(f"{self.path}: link '{ancestor}' is not an ancestor of link '{link}'")
            out.append(j)
            link = self.parent_of(j)
        return out[::-1]

    def fixed_path(self, ancestor, link, why):
        """Transform ancestor -> link through fixed joints only (a movable joint there is an error)."""
        T = np.eye(4)
        for j in self.path_joints(ancestor, link):
            if self.type_of(j) != "fixed":
                raise ExportError(f"joint '{j.get('name')}' ({self.type_of(j)}) lies {why} but is not a joint of "
                                  "the chain; its calibrated pose would depend on it")
            T = T @ self.origin(j)
        return T

    def nominal_path(self, ancestor, link):
        """Transform ancestor -> link at q = 0 (every joint at its origin)."""
        T = np.eye(4)
        for j in self.path_joints(ancestor, link):
            T = T @ self.origin(j)
        return T

    def link_of_frame(self, frame, role):
        """URDF link carrying a pinocchio frame name (a link, a joint's child link, 'universe' the root)."""
        if frame == "universe":
            return self.root_link
        if frame in self.links:
            return frame
        if frame in self.joints:
            return self.child_of(self.joints[frame])
        raise ExportError(f"{role} frame '{frame}' of the chain is neither a link nor a joint of the URDF {self.path}")

    def set_origin(self, j, T):
        o = j.find("origin")
        if o is None:
            o = ET.Element("origin")
            o.tail = j.text if j.text and not j.text.strip() else "\n    "
            j.insert(0, o)
        o.set("xyz", _fmt(T[:3, 3]))
        o.set("rpy", _fmt(urdf_rpy(T[:3, :3])))

    def add_fixed(self, name, parent, child, T, before=None):
        indent = "\n  "
        elems = []
        for new in (parent, child):
            if new not in self.links:
                self.links[new] = ET.Element("link", {"name": new})
                elems.append(self.links[new])
        joint = ET.Element("joint", {"name": name, "type": "fixed"})
        joint.text = indent + "  "
        for tag, attrs in (("parent", {"link": parent}), ("child", {"link": child})):
            e = ET.SubElement(joint, tag, attrs)
            e.tail = indent + "  "
        o = ET.SubElement(joint, "origin", {"xyz": _fmt(T[:3, 3]), "rpy": _fmt(urdf_rpy(T[:3, :3]))})
        o.tail = indent
        elems.append(joint)
        for e in elems:
            e.tail = indent
        kids = list(self.root)
        pos = len(kids) if before is None else before
        if kids and pos == len(kids):
            kids[-1].tail = indent
        for k, e in enumerate(elems):
            self.root.insert(pos + k, e)
        if pos + len(elems) == len(list(self.root)):
            elems[-1].tail = "\n"

    def write(self, f):
        """The edited tree, with the file's own prolog (XML declaration, comments before <robot>) and epilogue."""
        with open(self.path, encoding="utf-8") as g:
            raw = g.read()
        # namespace declarations no element uses would be dropped by ElementTree: keep them as written
        used = set()
        for e in self.root.iter():
            if isinstance(e.tag, str) and e.tag.startswith("{"):
                used.add(e.tag[1:].split("}")[0])
            used |= {k[1:].split("}")[0] for k in e.attrib if k.startswith("{")}
        for prefix, uri in self.namespaces:
            if uri not in used:
                self.root.set(f"xmlns:{prefix}" if prefix else "xmlns", uri)
        body = ET.tostring(self.root, encoding="unicode")
        if raw.count(" />") < raw.count("/>") / 2:  # the file writes <x/>, ElementTree writes <x />
            # outside comments '>' is escaped in text and attribute values, so ' />' only ends an element
            parts = re.split(r"(<!--.*?-->)", body, flags=re.S)
            body = "".join(p if p.startswith("<!--") else p.replace(" />", "/>") for p in parts)
        end = raw.rfind("</robot>")
        f.write(_prolog(raw) + body + (raw[end + len("</robot>"):] if end >= 0 else "\n"))


def _prolog(raw: str) -> str:
    """The text before the root element: declaration, comments, doctype, whitespace."""
    i = 0
    while True:
        while i < len(raw) and raw[i].isspace():
            i += 1
        for start, stop in (("<?", "?>"), ("<!--", "-->"), ("<!", ">")):
            if raw.startswith(start, i):
                k = raw.find(stop, i)
                i = len(raw) if k < 0 else k + len(stop)
                break
        else:
            return raw[:i]


# ---------------------------------------------------------------------------------------------------------
# URDF export

def world_twists(chain, x):
    """Calibrated world-frame twists at q = 0, xi_i = log(T(delta e_i) T(0)^-1) / delta: array n x 6 (v [m], w)."""
    n = chain.n_joints
    m = chain.markers[0]
    T0 = _marker_pose(chain, np.zeros(n), x, m)
    T0inv = tf.inv(T0)
    out = np.zeros((n, 6))
    for i, j in enumerate(chain.skeleton.joints):
        delta = 0.5 if j.kind == "R" else 0.1
        q = np.zeros(n)
        q[i] = delta
        out[i] = _se3_log(_marker_pose(chain, q, x, m) @ T0inv) / delta
    return out


def _joint_offsets(chain, x):
    """{joint: {"offset", "unit", "from", "offset_deg" | "offset_mm"}} where the chain's structure has a joint
    offset (Structure.joint_offsets), None for the other joints."""
    offsets = chain.structure.joint_offsets(_value_of(chain, x))
    unknown = set(offsets) - set(chain.joint_names)
    if unknown:
        raise ExportError(f"model structure '{chain.model}' gives joint offsets of '{sorted(unknown)[0]}', not a "
                          f"joint of the chain ({', '.join(chain.joint_names)})")
    out = {}
    for j in chain.skeleton.joints:
        entry = None
        if j.name in offsets:
            offset, source = offsets[j.name]
            entry = {"offset": float(offset), "unit": "rad" if j.kind == "R" else "m", "from": source}
            entry["offset_deg" if j.kind == "R" else "offset_mm"] = entry["offset"] * (
                180 / np.pi if j.kind == "R" else 1e3)
        out[j.name] = entry
    return out


def _pose_dict(T):
    return {"xyz_m": [float(v) for v in T[:3, 3]], "rpy_rad": [float(v) for v in urdf_rpy(T[:3, :3])]}


def export_urdf(chain, x, urdf_in, urdf_out, world_link: str = WORLD_LINK, tool_link: str = TOOL_LINK,
                sidecar: str | bool | None = True, verify: int = 20, tol_m: float = 1e-9,
                tol_rad: float = 1e-9) -> dict:
    """Write `urdf_out`: the URDF `urdf_in` with the calibrated kinematics of `chain` at parameters `x` (see the
    module docstring). Returns a dict with the calibrated joint origins, the joint offsets (folded into the
    origins and listed here), the base and tool transforms and the verification errors.

    `sidecar`: True writes that dict as JSON next to the URDF (``OUT.calibration.json``), a string names the
    file, False/None writes none. `verify` (> 0): the temporary file is loaded with pinocchio and the pose of
    `tool_link` compared with chain.fk(q, x) at q = 0 and `verify` seeded random configurations within the
    limits; an error above `tol_m` [m] / `tol_rad` [rad] raises ExportError and nothing is written.
    Raises ExportError for chains going up the tree, compliant or joint-modelled chains, a URDF without the
    chain's joints or frames, or a URDF that does not match the chain's nominal kinematics.
    """
    _check_exportable(chain)
    x = _x_vector(chain, x)
    urdf_in = urdf_path_of(urdf_in)
    u = _Urdf(urdf_in)
    sk = chain.skeleton
    for name in (world_link, *([tool_link] + [f"{tool_link}{m}" for m in chain.markers[1:]])):
        if name in u.links or name in u.joints or f"{name}_joint" in u.joints:
            raise ExportError(f"{urdf_in} already has a link or joint named '{name}' (an exported URDF?); "
                              "export from the original URDF or choose other names")

    # the URDF must be the chain's: joints, axes and the nominal tool pose
    for js in sk.joints:
        j = u.joint(js.name)
        t = u.type_of(j)
        if t not in MOVABLE:
            raise ExportError(f"joint '{js.name}' is '{t}' in {urdf_in}, a chain joint must be revolute, "
                              "continuous or prismatic")
        if (t == "prismatic") != (js.kind == "P"):
            raise ExportError(f"joint '{js.name}' is '{t}' in {urdf_in} but {js.kind} in the chain")
        if np.linalg.norm(u.axis(j) - np.asarray(js.axis)) > 1e-9:
            raise ExportError(f"joint '{js.name}': <axis> {u.axis(j)} in {urdf_in} differs from the chain's "
                              f"{js.axis}")
    base_link = u.link_of_frame(sk.base_frame, "base")
    tool_link_in = u.link_of_frame(sk.tool_frame, "tool")
    T_root_base = u.fixed_path(u.root_link, base_link, f"between the URDF root '{u.root_link}' and the chain's "
                                                        f"base frame '{sk.base_frame}'")
    nominal_base_tool = tf.inv(T_root_base) @ u.nominal_path(u.root_link, tool_link_in)
    if np.abs(nominal_base_tool - np.asarray(sk.fk(np.zeros(sk.n)), float)).max() > 1e-8:
        raise ExportError(f"{urdf_in} does not describe the chain's robot: its nominal pose of "
                          f"'{sk.tool_frame}' in '{sk.base_frame}' differs from the chain's")

    base_T = np.asarray(placement_transform(_value_of(chain, x), "base"), float)
    T_world_root = base_T @ tf.inv(T_root_base)
    xi = world_twists(chain, x)

    joints_out = {}
    prev_link, prev_pose = u.root_link, T_world_root
    for i, js in enumerate(sk.joints):
        j = u.joint(js.name)
        parent, child = u.parent_of(j), u.child_of(j)
        v, w = xi[i, :3], xi[i, 3:]
        F_nom = T_world_root @ u.nominal_path(u.root_link, child)
        axis = u.axis(j)
        a_nom = F_nom[:3, :3] @ axis
        if js.kind == "R":
            if abs(np.linalg.norm(w) - 1) > 1e-9 or abs(w @ v) > 1e-9:
                raise ExportError(f"joint '{js.name}': the calibrated motion is not a unit rotation about a line "
                                  f"(|w| = {np.linalg.norm(w):.12g}, pitch {w @ v:.3g} m); not a URDF joint")
            direction = w / np.linalg.norm(w)
            point = np.cross(w, v) / (w @ w)  # point of the axis closest to the world origin
            o = F_nom[:3, 3]
            origin = point + direction * (direction @ (o - point))
        else:
            if np.linalg.norm(w) > 1e-9 or abs(np.linalg.norm(v) - 1) > 1e-9:
                raise ExportError(f"joint '{js.name}': the calibrated motion is not a unit translation "
                                  f"(|w| = {np.linalg.norm(w):.3g}, |v| = {np.linalg.norm(v):.12g})")
            direction = v / np.linalg.norm(v)
            origin = F_nom[:3, 3]
        if a_nom @ direction < 0:
            raise ExportError(f"joint '{js.name}': calibrated axis opposite to the nominal one")
        F = np.eye(4)
        F[:3, :3] = _minimal_rotation(a_nom, direction) @ F_nom[:3, :3]
        F[:3, 3] = origin
        parent_pose = prev_pose @ u.fixed_path(prev_link, parent, f"between the chain joints before '{js.name}'")
        O = tf.inv(parent_pose) @ F
        O_nom = u.origin(j)
        u.set_origin(j, O)
        joints_out[js.name] = {
            "origin": _pose_dict(O), "nominal_origin": _pose_dict(O_nom),
            "axis_tilt_rad": float(np.arctan2(np.linalg.norm(np.cross(a_nom, direction)), a_nom @ direction)),
            "axis_shift_m": float(np.linalg.norm(origin - F_nom[:3, 3])),
        }
        prev_link, prev_pose = child, F

    tool_pose = prev_pose @ u.fixed_path(prev_link, tool_link_in, f"between the last chain joint and the tool "
                                                                 f"frame '{sk.tool_frame}'")
    u.add_fixed(f"{world_link}_joint", world_link, u.root_link, T_world_root, before=0)
    tools = {}
    for m in chain.markers:
        name = tool_link if m == chain.markers[0] else f"{tool_link}{m}"
        T_tool = tf.inv(tool_pose) @ _marker_pose(chain, np.zeros(sk.n), x, m)
        u.add_fixed(f"{name}_joint", tool_link_in, name, T_tool)
        tools[name] = _pose_dict(T_tool)
    marker_comment = ET.Comment(f" kinecal: calibrated kinematics ({chain.model} model, {len(x)} parameters) of "
                                f"{sk.base_frame} -> {sk.tool_frame}; joint origins of "
                                f"{', '.join(sk.joint_names)} rewritten; links {world_link} and "
                                f"{', '.join(tools)} added ")
    marker_comment.tail = "\n  "
    u.root.insert(0, marker_comment)
    if u.root.text is None or not u.root.text.strip():
        u.root.text = "\n  "

    report = {
        "urdf_in": os.path.abspath(urdf_in), "urdf_out": os.path.abspath(urdf_out), "model": chain.model,
        "chain": f"{sk.base_frame} -> {sk.tool_frame}", "world_link": world_link, "root_link": u.root_link,
        "base": _pose_dict(T_world_root), "tools": tools, "joints": joints_out,
        "joint_offsets": _joint_offsets(chain, x),
        "joint_offsets_note": "folded into the URDF joint origins; listed for controllers with an offset field",
        "parameters": {n: float(v) for n, v in zip(chain.params.names, x)},
    }

    def check(tmp):
        if verify:
            err = verify_urdf(chain, x, tmp, tool_link, n=verify)
            report["verified_configurations"] = int(verify) + 1
            report["verified_max_position_error_m"], report["verified_max_rotation_error_rad"] = err
            if err[0] > tol_m or err[1] > tol_rad:
                raise ExportError(f"exported URDF does not reproduce the calibrated kinematics: max error "
                                  f"{err[0]:.3g} m, {err[1]:.3g} rad (tolerance {tol_m:g} m, {tol_rad:g} rad)")

    atomic_write(urdf_out, u.write, check=check)
    if sidecar:
        side = sidecar if isinstance(sidecar, str) else os.path.splitext(urdf_out)[0] + ".calibration.json"
        atomic_write(side, lambda f: json.dump(report, f, indent=2))
        report["sidecar"] = os.path.abspath(side)
    return report


def verify_urdf(chain, x, urdf, tool_link: str = TOOL_LINK, n: int = 20, seed: int = 0):
    """(max position error [m], max rotation error [rad]) between pinocchio's pose of `tool_link` in the URDF
    and chain.fk(q, x), at q = 0 and `n` random configurations (seeded) within the chain's limits."""
    import pinocchio as pin

    pm = pin.buildModelFromUrdf(str(urdf))
    data = pm.createData()
    from .skeleton import ChainError, find_frame

    try:
        fid, _ = find_frame(pm, tool_link, "exported tool")  # the one lookup by name (shared names resolved)
    except ChainError as e:
        raise ExportError(f"{urdf}: {e}") from None
    lo, hi = chain.skeleton.limits
    lo, hi = np.maximum(lo, -np.pi), np.minimum(hi, np.pi)  # (models must not import problems.simulate)
    Q = np.vstack([np.zeros(chain.n_joints), np.random.default_rng(seed).uniform(lo, hi, (n, chain.n_joints))])
    x = np.asarray(chain._p(x), float)
    ep = er = 0.0
    for q in Q:
        qf = configuration_by_name(pm, chain.joint_names, q)
        pin.framesForwardKinematics(pm, data, qf)
        T = np.asarray(data.oMf[fid].homogeneous)
        Tk = chain.fk(q, x)
        ep = max(ep, float(np.linalg.norm(T[:3, 3] - Tk[:3, 3])))
        er = max(er, float(tf.rotation_angle(Tk[:3, :3].T @ T[:3, :3])))
    return ep, er


def configuration_by_name(pm, joint_names, q):
    """pinocchio configuration of model `pm` with the named joints at q (others neutral)."""
    import pinocchio as pin

    qf = pin.neutral(pm)
    for name, qi in zip(joint_names, q):
        if not pm.existJointName(name):
            raise ExportError(f"joint '{name}' is not in the pinocchio model")
        jm = pm.joints[pm.getJointId(name)]
        if jm.nq == 2:
            qf[jm.idx_q], qf[jm.idx_q + 1] = np.cos(qi), np.sin(qi)
        else:
            qf[jm.idx_q] = qi
    return qf


# ---------------------------------------------------------------------------------------------------------
# DH table export

def _dh_column(component, unit):
    """CSV column of a DH component: angles in degrees (``theta_deg``), lengths in m (``d``)."""
    return f"{component}_deg" if unit == "rad" else component


def export_dh_table(chain, x, path) -> dict:
    """Write the calibrated DH table of a result to `path` (CSV; lengths m, angles deg), for a structure with DH
    rows (``Structure.dh_table``: dh, mdh, xdh or a plugged-in one; any other raises ExportError naming it).

    Rows: ``joint, type``, the structure's columns (dh: ``theta_deg, d, a, alpha_deg``; mdh + ``beta_deg``;
    xdh + ``g, gamma_deg``), ``lower, upper`` (joint limits, rad or m); the joint variable enters as the
    structure's link transform says (dh family: added to theta (R) or d (P)). Header comment lines give the link
    transform, ``base_T`` (world -> DH frame 0 = Base(base.*) * pre) and ``tool_T`` (DH frame n -> measured
    frame = post * Tool(tool.*)) as 16 numbers row-major, and as xyz [m] + rpy [deg]. Returns
    {"rows", "base_T", "tool_T", "model"}."""
    import pandas as pd

    _check_exportable(chain)
    x = _x_vector(chain, x)
    P = _value_of(chain, x)
    table = chain.structure.dh_table(P)
    if len(table.rows) != chain.n_joints:
        raise ExportError(f"model structure '{chain.model}' gives {len(table.rows)} DH rows for a chain of "
                          f"{chain.n_joints} joints")

    from .chain import marker_block

    base_T = np.asarray(placement_transform(P, "base"), float) @ np.asarray(table.pre, float)
    tool_T = np.asarray(table.post, float) @ np.asarray(placement_transform(P, marker_block(chain.markers[0])),
                                                        float)
    rows = []
    for j, values in zip(chain.skeleton.joints, table.rows):
        r = {"joint": j.name, "type": j.kind}
        for comp, unit in table.columns:
            r[_dh_column(comp, unit)] = np.degrees(values[comp]) if unit == "rad" else values[comp]
        r["lower"], r["upper"] = j.lower, j.upper
        rows.append(r)
    df = pd.DataFrame(rows)
    extra = [_dh_column(c, u) for c, u in table.columns if c not in PLAIN_DH]

    def write(f):
        f.write(f"# kinecal calibrated DH table: model {chain.model}, chain {chain.name} "
                f"({chain.skeleton.base_frame} -> {chain.skeleton.tool_frame}); lengths m, angles deg\n")
        f.write(f"# link transform {table.formula}; joint variable added to theta (R) or d (P)\n")
        f.write("# T_world_tool(q) = base_T * A_1(q_1) * ... * A_n(q_n) * tool_T\n")
        if not table.plain:
            what = f"columns {', '.join(extra)} are" if extra else "the link transform is"
            f.write(f"# NOTE: {what} not plain DH; read with kinecal.models.urdf_export.read_dh_export\n")
        for name, T in (("base", base_T), ("tool", tool_T)):
            f.write(f"# {name}_T = {_fmt(T.ravel())}\n")
            f.write(f"# {name}_xyz_m = {_fmt(T[:3, 3])}\n")
            f.write(f"# {name}_rpy_deg = {_fmt(np.degrees(urdf_rpy(T[:3, :3])))}\n")
        df.to_csv(f, index=False, float_format="%.17g", lineterminator="\n")

    atomic_write(path, write)
    return {"rows": rows, "base_T": base_T, "tool_T": tool_T, "model": chain.model}


_HEADER = re.compile(r"^#\s*(base|tool)_T\s*=\s*(.*)$")


def read_dh_export(path):
    """(model, DataFrame of rows, base_T, tool_T) of a table written by export_dh_table."""
    import pandas as pd

    mats, model = {}, None
    with open(path, encoding="utf-8") as f:
        for line in f:
            if not line.startswith("#"):
                break
            m = _HEADER.match(line.strip())
            if m:
                mats[m.group(1)] = _floats(m.group(2), 16, None, f"{path}: {m.group(1)}_T").reshape(4, 4)
            mm = re.search(r"model (\w+)", line)
            if mm and model is None:
                model = mm.group(1)
    for k in ("base", "tool"):
        if k not in mats:
            raise ExportError(f"{path}: no '# {k}_T = ...' header line (not written by export_dh_table?)")
    return model, pd.read_csv(path, comment="#"), mats["base"], mats["tool"]


def dh_table_fk(path, q):
    """T_world_tool(q) [4x4] from an exported DH table file, with the link transform of the structure named in
    its header (``Structure.dh_link``; a plugged-in structure must be registered)."""
    model, df, base_T, tool_T = read_dh_export(path)
    structure = get_model(model)
    columns = [c for c in df.columns if c not in ("joint", "type", "lower", "upper")]
    components = tuple(c[:-len("_deg")] if c.endswith("_deg") else c for c in columns)
    T = base_T
    for (_, r), qi in zip(df.iterrows(), q):
        row = {comp: (np.radians(r[col]) if col.endswith("_deg") else float(r[col]))
               for comp, col in zip(components, columns)}
        kind = "R" if str(r["type"]).upper() == "R" else "P"
        T = T @ np.asarray(structure.dh_link(kind, qi, row.__getitem__, components), float)
    return T @ tool_T


# ---------------------------------------------------------------------------------------------------------
# for the CLI (``kinecal calibrate ... --export-urdf OUT.urdf [--export-dh OUT.csv]``)

def add_export_arguments(parser):
    """Add ``--export-urdf OUT.urdf`` and ``--export-dh OUT.csv`` to an argparse parser."""
    parser.add_argument("--export-urdf", metavar="OUT.urdf",
                        help="write the calibrated URDF (joint origins, base and tool frames as fixed joints "
                             "kinecal_world/kinecal_tool; offsets in OUT.calibration.json); any model, URDF robots")
    parser.add_argument("--export-dh", metavar="OUT.csv",
                        help="write the calibrated DH table (dh, mdh, xdh models)")


def export_results(chain, x, robot_spec, urdf_out=None, dh_out=None, log=print, ur_out=None, ros_dir=None) -> dict:
    """Run the requested exports of a successful calibration: {"urdf": report, "dh": path, "ur_kinematics": ...,
    "ros_frames": ...} (JSON); ExportError on bad input (nothing written then). ``ur_out``: ur_description's
    kinematics file, ``ros_dir``: the ROS frame files (models.ros_export)."""
    out = {}
    if ur_out:  # checked before any file is written: a UR file that cannot be made stops them all
        from .ros_export import calibrated_origins, ur_kinematics

        ur_kinematics(calibrated_origins(chain, x, robot_spec))
    if urdf_out:
        out["urdf"] = export_urdf(chain, x, urdf_path_of(robot_spec), urdf_out)
        log(f"calibrated URDF: {urdf_out} (max check error {out['urdf']['verified_max_position_error_m']:.1e} m), "
            f"offsets: {out['urdf']['sidecar']}")
    if dh_out:
        export_dh_table(chain, x, dh_out)
        out["dh"] = os.path.abspath(dh_out)
        log(f"calibrated DH table: {dh_out}")
    if ur_out:
        from .ros_export import export_ur_kinematics, frame_json

        r = export_ur_kinematics(chain, x, robot_spec, ur_out)
        out["ur_kinematics"] = {"path": r["path"], "hash": r["hash"], "entries": r["entries"],
                                "base": frame_json(r["base"]), "tools": [frame_json(t) for t in r["tools"]],
                                "max_error_m": r["max_error_m"], "max_error_rad": r["max_error_rad"]}
        log(f"UR kinematics (ur_description's kinematics_params_file): {ur_out} (hash {r['hash']}; max check error "
            f"{r['max_error_m']:.1e} m); base and tool frames in its header")
    if ros_dir:
        from .ros_export import export_ros_frames, frame_json

        r = export_ros_frames(chain, x, robot_spec, ros_dir)
        out["ros_frames"] = {"files": r["files"], "base": frame_json(r["base"]),
                             "tools": [frame_json(t) for t in r["tools"]], "method": r["origins"].method,
                             "max_error_m": r["max_error_m"], "max_error_rad": r["max_error_rad"]}
        names = ", ".join(os.path.basename(p) for p in r["files"].values())
        log(f"ROS frames: {os.path.join(ros_dir, '')} ({names}; max check error {r['max_error_m']:.1e} m)")
    return out
