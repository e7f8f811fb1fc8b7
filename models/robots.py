"""Robot descriptions: example-robot-data names, URDF files, DH tables (CSV), and the arms of the source documents.

``load_robot(spec, base_frame, tool_frame, model)`` returns a Chain from
  - an example-robot-data name (``ur5``, ``panda``, ``tiago``, ...), with default frames per robot,
  - a path to a URDF file, or a xacro file (expanded with the xacro package: xacro_input),
  - a path to a DH table CSV (one row per joint; columns ``joint, type (R|P), theta_deg|theta, d, a,
    alpha_deg|alpha`` and optionally ``lower, upper`` in rad/m; lengths in metres),
  - a built-in DH arm: ``puma7`` (the 7-joint arm of 002 section 2.2), ``stanford`` (000).
"""
from __future__ import annotations

import os

import numpy as np

from .chain import Chain
from .skeleton import ChainError, skeleton_from_dh, skeleton_from_pinocchio

# default (base frame, tool frame) of example-robot-data robots
DEFAULT_FRAMES = {
    "ur3": ("universe", "tool0"), "ur5": ("universe", "tool0"), "ur10": ("universe", "tool0"),
    "panda": ("universe", "panda_hand"), "kinova": ("universe", "j2s6s200_end_effector"),
    "tiago": ("universe", "wrist_ft_tool_link"),
}

D2R = np.pi / 180

# 002 section 2.2: "a PUMA-like arm with an added telescopic link". Our reading (the report's matrices are
# lost): the PUMA 560 (standard DH, metres) with a prismatic joint 4 along the forearm, between the elbow and the
# wrist roll; its length is 0.2 m + q4, q4 in [-0.2, 0.5] m (the joint-4 column of the report's 12 joint sets).
PUMA7_DH = [  # name, type, theta [deg], d [m], a [m], alpha [deg]
    ("joint1", "R", 0.0, 0.0, 0.0, 90.0),
    ("joint2", "R", 0.0, 0.0, 0.4318, 0.0),
    ("joint3", "R", 0.0, 0.15005, 0.0203, -90.0),
    ("joint4", "P", 0.0, 0.2, 0.0, 0.0),
    ("joint5", "R", 0.0, 0.0, 0.0, 90.0),
    ("joint6", "R", 0.0, 0.0, 0.0, -90.0),
    ("joint7", "R", 0.0, 0.0563, 0.0, 0.0),
]

# 000: the Stanford arm (Paul's DH; link 1 alpha = -90 deg, a = d = 0; joint 3 prismatic).
STANFORD_DH = [
    ("joint1", "R", 0.0, 0.0, 0.0, -90.0),
    ("joint2", "R", 0.0, 0.154, 0.0, 90.0),
    ("joint3", "P", -90.0, 0.0, 0.0, 0.0),
    ("joint4", "R", 0.0, 0.0, 0.0, -90.0),
    ("joint5", "R", 0.0, 0.0, 0.0, 90.0),
    ("joint6", "R", 0.0, 0.263, 0.0, 0.0),
]

# 002 figs 10-12: "a three revolute joint manipulator" (its dimensions are not legible): a generic 3R arm
# with no parallel or intersecting consecutive axes, so that no special case of sec 2.4 applies.
ARM3R_DH = [
    ("joint1", "R", 0.0, 0.4, 0.1, 90.0),
    ("joint2", "R", 0.0, 0.05, 0.35, 45.0),
    ("joint3", "R", 0.0, 0.03, 0.3, 0.0),
]

BUILTIN_DH = {"puma7": PUMA7_DH, "stanford": STANFORD_DH, "arm3r": ARM3R_DH}


def _dh_chain(table, name, model, markers, limits=None):
    rows = [(t * D2R, d, a, al * D2R) for _, _, t, d, a, al in table]
    names = [r[0] for r in table]
    kinds = [r[1] for r in table]
    limited = limits is not None
    if limits is None:
        limits = [(-np.pi, np.pi) if k == "R" else (-0.5, 1.0) for k in kinds]
    sk = skeleton_from_dh(rows, names, kinds, limits, source=name, limited=limited)
    return Chain(sk, model, markers, name=name)


def read_dh_csv(path):
    """A DH table from CSV; errors name the missing column or bad row."""
    import pandas as pd

    with open(path, "rb") as f:
        if b"\x00" in f.read(4096):
            raise ChainError(f"{path}: not a text CSV file (binary content); a DH table is a CSV of joint rows")
    try:
        df = pd.read_csv(path, comment="#")
    except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError) as e:
        raise ChainError(f"{path}: not a readable DH table ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
                         ) from None
    cols = set(df.columns)

    def col(*names):
        for n in names:
            if n in cols:
                return n
        raise ChainError(f"{path}: DH table needs a column {' or '.join(names)} (has {', '.join(df.columns)})")

    extra = [c for c in ("beta", "beta_deg", "g", "g_m", "gamma", "gamma_deg") if c in cols]
    if extra:
        raise ChainError(f"{path}: column(s) {', '.join(extra)}: a DH table robot is read as plain DH (theta, d, a, "
                         f"alpha); an MDH / extended-DH table cannot be loaded as a robot description (yet)")
    jc, tc = col("joint"), col("type")
    th, d, a, al = col("theta_deg", "theta"), col("d", "d_m"), col("a", "a_m"), col("alpha_deg", "alpha")
    table, limits = [], []
    for i, r in df.iterrows():
        kind = str(r[tc]).strip().upper()
        if kind not in ("R", "P"):
            raise ChainError(f"{path}: row {i + 1} ({r[jc]}): type must be R or P, got '{r[tc]}'")
        vals = [r[th], r[d], r[a], r[al]]
        if not np.all(np.isfinite(np.asarray(vals, float))):
            raise ChainError(f"{path}: row {i + 1} ({r[jc]}): non-finite DH value")
        t = float(r[th]) if th.endswith("_deg") else float(r[th]) / D2R
        alp = float(r[al]) if al.endswith("_deg") else float(r[al]) / D2R
        table.append((str(r[jc]), kind, t, float(r[d]), float(r[a]), alp))
        if "lower" in cols and "upper" in cols:
            limits.append((float(r["lower"]), float(r["upper"])))
    return table, (limits or None)


def _check_urdf_xml(path):
    """ChainError unless `path` is an XML file whose root element is <robot>."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ChainError(f"{path} is not a URDF: not XML ({e})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ChainError(f"cannot read URDF {path}: {e}") from None
    if root.tag != "robot":
        raise ChainError(f"{path} is not a URDF: its root element is <{root.tag}>, not <robot>")


# example-robot-data robots whose model, read from the URDF alone (_model_only), equals (pinocchio's ==) the one
# erd.load builds: erd.load also reads every visual and collision mesh, about a second of a calibration that needs the
# kinematics only. tests/test_whole_process.py (test_model_only_loading_gives_example_robot_datas_model) compares
# the two for each name listed; other names take erd.load.
MODEL_ONLY_ROBOTS = ("ur3", "ur5", "ur10", "tiago", "tiago_no_hand", "panda")


def _model_only(name):
    """pinocchio Model of an example-robot-data robot of MODEL_ONLY_ROBOTS as its loader makes it (the URDF, the
    loader's free-flyer root, the SRDF's reference postures and rotor parameters) without the geometry; None for
    other names or when the loader does not have that plain shape."""
    if name not in MODEL_ONLY_ROBOTS:
        return None
    import pinocchio as pin
    from example_robot_data import utils as erd_utils
    from example_robot_data.robots_loader import ROBOTS

    L = ROBOTS.get(name)
    if (L is None or L.__init__ is not erd_utils.RobotLoader.__init__ or not L.urdf_filename or L.sdf_filename
            or L.free_flyer):
        return None
    rel = os.path.join(L.path, L.urdf_subpath, L.urdf_filename)
    root = L.model_path or erd_utils.getModelPath(rel)
    model = pin.buildModelFromUrdf(os.path.join(root, rel))
    if L.srdf_filename:
        erd_utils.readParamsFromSrdf(model, os.path.join(root, L.path, L.srdf_subpath, L.srdf_filename), False,
                                     L.has_rotor_parameters, L.ref_posture)
    return model


def load_pinocchio_model(spec):
    """pinocchio Model from a URDF path or an example-robot-data name."""
    import pinocchio as pin

    if str(spec).endswith(".urdf"):
        if not os.path.exists(spec):
            raise ChainError(f"URDF file not found: {spec}")
        _check_urdf_xml(spec)  # before pinocchio: urdfdom prints its own parse errors on the process's stderr
        try:
            return pin.buildModelFromUrdf(str(spec))
        except (RuntimeError, ValueError) as e:  # pinocchio's parse errors
            raise ChainError(f"cannot load URDF {spec}: {e}") from None
    fast = _model_only(spec)
    if fast is not None:
        return fast
    import example_robot_data as erd

    try:
        return erd.load(spec).model
    except ValueError:  # example-robot-data's "not a robot name"; anything else (a broken install) keeps its trace
        known = sorted(set(DEFAULT_FRAMES) | set(BUILTIN_DH))
        raise ChainError(f"unknown robot '{spec}': not a URDF file, a DH .csv, a built-in arm or an "
                         f"example-robot-data name (for example: {', '.join(known)})") from None


def load_robot(spec: str = "ur5", base_frame: str | None = None, tool_frame: str | None = None,
               model: str = "placement", markers=(1,), compliance=(), warn=None, xacro_args=None,
               package_dirs=None) -> Chain:
    """A Chain for `spec` (see the module docstring). Frames are found by name (skeleton.find_frame): of several
    frames of one name at one placement the link's is taken, with a one-line note to `warn` (if given; the notes
    are also in chain.skeleton.notes); at different placements, a ChainError listing them. A ``.xacro`` spec is
    expanded first (xacro_input.urdf_from_xacro, with `xacro_args` and `package_dirs` for ``$(find PKG)``)."""
    spec = str(spec)
    if spec.endswith(".xacro"):
        from .xacro_input import urdf_from_xacro

        spec = urdf_from_xacro(spec, xacro_args, package_dirs)
    if compliance and (spec in BUILTIN_DH or spec.endswith(".csv")):
        raise ChainError("joint compliance needs a URDF or robot model with inertias, not a DH table")
    if spec in BUILTIN_DH:
        return _dh_chain(BUILTIN_DH[spec], spec, model, markers)
    if spec.endswith(".csv"):
        if not os.path.exists(spec):
            raise ChainError(f"DH table not found: {spec}")
        table, limits = read_dh_csv(spec)
        return _dh_chain(table, os.path.basename(spec), model, markers, limits)
    pm = load_pinocchio_model(spec)
    name = os.path.basename(spec) if spec.endswith(".urdf") else spec
    db, dt = DEFAULT_FRAMES.get(spec, ("universe", None))
    base_frame = base_frame or db
    if tool_frame is None:
        tool_frame = dt or pm.frames[len(pm.frames) - 1].name
    sk = skeleton_from_pinocchio(pm, base_frame, tool_frame, source=name, warn=warn)
    return Chain(sk, model, markers, name=name, pin_model=pm, compliance=tuple(compliance))


def pinocchio_configuration(pm, chain: Chain, q):
    """Full pinocchio configuration vector with the chain's joints at q (others neutral)."""
    import pinocchio as pin

    qf = pin.neutral(pm)
    for j, qi in zip(chain.skeleton.joints, q):
        jm = pm.joints[j.pin_index]
        if jm.nq == 2:
            qf[jm.idx_q], qf[jm.idx_q + 1] = np.cos(qi), np.sin(qi)
        else:
            qf[jm.idx_q] = qi
    return qf
