"""Model structures: parameterisations that turn a Skeleton into named parameters and a forward kinematics.

Each structure is a class registered by name (``@register_model("dh")``); a user adds one in a file of their own:

    from kinecal.models import register_model, Structure
    @register_model("my_cpc")
    class MyCpc(Structure): ...

A structure's ``fk(q, P)`` returns T_base_flange (4x4) where ``P(name)`` gives a parameter's value
(a float or a CasADi symbol). All structures reproduce the skeleton exactly at their nominal parameters.
Parameter names are ``<joint>.<component>``, units ``m`` or ``rad``.

A structure also describes its own export (models.urdf_export asks it, never its name): ``joint_offsets(P)``
gives the constant its parameters add to each joint variable (a URDF has no field for it), ``dh_table(P)`` its
calibrated DH rows and ``dh_link(kind, q, value, components)`` the link transform those rows stand for (used to
read a table back). The defaults: no joint offsets, and no DH table (an ExportError naming the structure).
"""
from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import NamedTuple

import numpy as np

from . import transforms as tf
from .common import frozen_array
from .params import Param
from .registry import Registry, UnknownNameError
from .skeleton import ChainError, Skeleton, dh_matrix


class UnknownModelError(UnknownNameError):
    pass


class ExportError(ChainError):
    """A chain, result or URDF that cannot be exported as asked (the message names the structure, joint, link or
    file)."""


class JointOffset(NamedTuple):
    """The constant a structure's parameters add to one joint variable: ``offset`` [rad for a revolute joint, m
    for a prismatic one], and ``source``, the parameters it comes from (in words, for the export's sidecar)."""

    offset: float
    source: str


@dataclass(frozen=True)
class DHTable:
    """A structure's calibrated DH table at q = 0: T_base_flange(q) = pre * A_1(q_1) * ... * A_n(q_n) * post.

    formula: the link transform A_i as text, e.g. "A = Rz(theta) Tz(d) Tx(a) Rx(alpha)";
    columns: (component, unit) in table order, unit "rad" or "m";
    rows: one mapping {component: value [rad, m]} per joint, every component of `columns` present (0.0 where
    the joint has no such parameter);
    pre, post: the constant 4x4 transforms base -> DH frame 0 and DH frame n -> flange;
    plain: the table is Paul DH (theta, d, a, alpha in that link order), which plain DH readers understand.
    A_i is ``dh_link(kind_i, q_i, row_i.__getitem__, components)`` of the structure that wrote it; as in any DH
    table the joint variable adds to theta (revolute) or d (prismatic)."""

    formula: str
    columns: tuple
    rows: tuple
    pre: np.ndarray
    post: np.ndarray
    plain: bool = False

    def __post_init__(self):
        columns = tuple((str(c), str(u)) for c, u in self.columns)
        for c, u in columns:
            if u not in ("rad", "m"):
                raise ExportError(f"DH table column '{c}' has unit '{u}'; a DH table holds 'rad' or 'm'")
        names = [c for c, _ in columns]
        rows = []
        for k, row in enumerate(self.rows):
            missing = [c for c in names if c not in row]
            if missing:
                raise ExportError(f"DH table row {k + 1} has no value for column '{missing[0]}'")
            rows.append(MappingProxyType({c: float(row[c]) for c in names}))
        object.__setattr__(self, "columns", columns)
        object.__setattr__(self, "rows", tuple(rows))
        object.__setattr__(self, "pre", frozen_array(self.pre))
        object.__setattr__(self, "post", frozen_array(self.post))


_MODELS = Registry("model structure", UnknownModelError, attribute="model_name")


def register_model(name: str):
    """Class decorator: register a model structure under `name` (a duplicate name is an error)."""
    return _MODELS.register(name)


def get_model(name: str) -> type:
    return _MODELS.get(name)


def model_names() -> list[str]:
    return _MODELS.names()


class Structure:
    """Base class. Subclasses set ``self.params`` (list of Param) in ``__init__`` and implement ``fk``; they may
    describe their export with ``joint_offsets``, ``dh_table`` and ``dh_link``."""

    model_name = "?"
    description = ""

    def __init__(self, skeleton: Skeleton):
        self.skeleton = skeleton
        self.params: list[Param] = []

    def fk(self, q, P):  # pragma: no cover - interface
        raise NotImplementedError

    def joint_offsets(self, P) -> dict[str, JointOffset]:
        """{joint name: JointOffset} at the parameter values ``P(name)`` (floats), for the joints where the
        structure has a joint offset: a constant its parameters add to q_i, which a URDF cannot hold as such.
        Default: none (a joint missing here has no offset of its own, e.g. when later parameters absorb it)."""
        return {}

    def dh_table(self, P) -> DHTable:
        """The calibrated DH table at the parameter values ``P(name)`` (floats). Default: this structure has no
        DH form (ExportError naming it and the structures that have one)."""
        raise ExportError(f"the '{self.model_name}' model structure has no DH rows; a DH table needs one that "
                          f"has ({', '.join(dh_model_names())}); use export_urdf for any structure")

    @classmethod
    def dh_link(cls, kind: str, qi, value, components):
        """The link transform A(q_i) (4x4) of one row of this structure's DH table: ``kind`` "R" or "P", q_i
        [rad, m], ``value(component)`` the row's values [rad, m], ``components`` the components the row has."""
        raise ExportError(f"the '{cls.model_name}' model structure has no DH rows, so no DH link transform")


def dh_model_names() -> list[str]:
    """The registered structures that give a DH table (those overriding Structure.dh_table)."""
    return [n for n in model_names() if get_model(n).dh_table is not Structure.dh_table]


def placement_transform(P, prefix):
    """Small placement error: Trans(x, y, z) RPY(rx, ry, rz) [m, rad]."""
    return tf.mul(tf.trans(P(prefix + ".x"), P(prefix + ".y"), P(prefix + ".z")),
                  tf.rpy(P(prefix + ".rx"), P(prefix + ".ry"), P(prefix + ".rz")))


def placement_params(prefix, nominal=(0, 0, 0, 0, 0, 0)):
    return [Param(f"{prefix}.{c}", float(v), "m" if c in "xyz" else "rad")
            for c, v in zip(("x", "y", "z", "rx", "ry", "rz"), nominal)]


@register_model("placement")
class Placement(Structure):
    """URDF placement errors: each joint origin C_{i-1} becomes C_{i-1} Trans(x,y,z) RPY(rx,ry,rz) in the joint
    frame, just before the joint motion (for a joint traversed backwards, the same error in the frame where its
    motion acts). Six parameters per joint, nominal 0."""

    description = "xyz + rpy error on every joint origin (URDF)"

    def __init__(self, skeleton):
        super().__init__(skeleton)
        for j in skeleton.joints:
            self.params += placement_params(j.name)

    def fk(self, q, P):
        sk = self.skeleton
        T = sk.constants[0]
        for i, j in enumerate(sk.joints):
            T = tf.mul(T, placement_transform(P, j.name), j.motion(q[i]), sk.constants[i + 1])
        return T

    def joint_offsets(self, P):
        """The component along the joint axis a of the origin error: for a revolute joint a . log(RPY(rx, ry,
        rz)) [rad] (the rotation about the axis), for a prismatic one a . (x, y, z) [m]."""
        out = {}
        for j in self.skeleton.joints:
            a = np.asarray(j.axis, float)
            if j.kind == "R":
                R = tf.rpy(P(f"{j.name}.rx"), P(f"{j.name}.ry"), P(f"{j.name}.rz"))[:3, :3]
                out[j.name] = JointOffset(float(tf.rotation_log(R) @ a),
                                          "placement rotation error along the joint axis")
            else:
                t = np.array([P(f"{j.name}.{c}") for c in "xyz"])
                out[j.name] = JointOffset(float(t @ a), "placement translation error along the joint axis")
        return out


# ---------------------------------------------------------------------------------------------------------
# DH family: geometric conversion of the skeleton's axes into DH frames.

def _unit(v):
    return v / np.linalg.norm(v)


def dh_frames(skeleton: Skeleton, eps=1e-9):
    """Paul DH parameters of a skeleton, found from its joint axes at q = 0.

    Returns (pre, rows, post, parallel): T_base_flange(q) = pre * prod_i A_i * post with
    A_i = Rz(theta_i [+ q_i]) Tz(d_i [+ q_i]) Tx(a_i) Rx(alpha_i); ``parallel[i]`` says axis i+1 is parallel to
    axis i (where a modified-DH beta is needed). Parallel axes take the common normal through the previous origin
    (d_i = 0); the last frame keeps the last axis with a = alpha = theta = 0.
    """
    axes = skeleton.axes_at_zero()
    n = len(axes)
    T0 = skeleton.fk(np.zeros(n))
    p1, z1 = axes[0]
    # frame 0: origin on axis 1, x from the base x axis projected on the plane normal to axis 1
    x0 = np.array([1.0, 0, 0]) - z1 * z1[0]
    if np.linalg.norm(x0) < 1e-6:
        x0 = np.array([0, 1.0, 0]) - z1 * z1[1]
    x0 = _unit(x0)
    D = [np.eye(4)]
    D[0][:3, :3] = np.column_stack([x0, np.cross(z1, x0), z1])
    D[0][:3, 3] = p1
    rows, parallel = [], []
    for i in range(n):
        o_prev, x_prev, z_i = D[i][:3, 3], D[i][:3, 0], D[i][:3, 2]
        if i < n - 1:
            p_next, z_next = axes[i + 1]
            c = np.cross(z_i, z_next)
            if np.linalg.norm(c) > eps:
                # feet of the common normal: minimise |o_prev + s z_i - p_next - t z_next|
                A = np.column_stack([z_i, -z_next])
                s, t = np.linalg.lstsq(A, p_next - o_prev, rcond=None)[0]
                f_i, f_next = o_prev + s * z_i, p_next + t * z_next
                dv = f_next - f_i
                x_i = _unit(dv) if np.linalg.norm(dv) > eps else _unit(c)
                parallel.append(False)
            else:
                f_i = o_prev
                f_next = p_next + z_next * (z_next @ (o_prev - p_next))
                dv = f_next - f_i
                x_i = _unit(dv) if np.linalg.norm(dv) > eps else x_prev
                parallel.append(True)
            z_new = z_next
        else:
            f_i = o_prev + z_i * (z_i @ (T0[:3, 3] - o_prev))
            f_next, x_i, z_new = f_i, x_prev, z_i
            parallel.append(False)
        theta = np.arctan2(np.cross(x_prev, x_i) @ z_i, x_prev @ x_i)
        d = (f_i - o_prev) @ z_i
        a = (f_next - f_i) @ x_i
        alpha = np.arctan2(np.cross(z_i, z_new) @ x_i, z_i @ z_new)
        rows.append((theta, d, a, alpha))
        Dn = np.eye(4)
        Dn[:3, :3] = np.column_stack([x_i, np.cross(z_new, x_i), z_new])
        Dn[:3, 3] = f_next
        D.append(Dn)
    post = tf.inv(D[n]) @ T0
    return D[0], rows, post, parallel


class _DHFamily(Structure):
    """Shared machinery: A_i from the link parameters, joint variable added to theta (R) or d (P).

    Subclasses give ``components`` (parameters per joint, in parameter order), ``dh_formula`` (the link
    transform as text), ``dh_columns`` ((component, unit) in table order) and ``dh_link``."""

    components: tuple = ()
    dh_formula = ""
    dh_columns: tuple = (("theta", "rad"), ("d", "m"), ("a", "m"), ("alpha", "rad"))
    dh_plain = False

    def __init__(self, skeleton):
        super().__init__(skeleton)
        self.pre, rows, self.post, self.parallel = dh_frames(skeleton)
        self.rows = rows
        for j, (theta, d, a, alpha), par in zip(skeleton.joints, rows, self.parallel):
            nominal = {"theta": theta, "d": d, "a": a, "alpha": alpha, "beta": 0.0, "g": 0.0, "gamma": 0.0}
            for c in self.components_for(par):
                self.params.append(Param(f"{j.name}.{c}", float(nominal[c]), "rad" if c in
                                         ("theta", "alpha", "beta", "gamma") else "m"))

    def components_for(self, parallel):
        return self.components

    def fk(self, q, P):
        T = self.pre
        for i, j in enumerate(self.skeleton.joints):
            A = self.dh_link(j.kind, q[i], _joint_values(P, j.name), self.components_for(self.parallel[i]))
            T = tf.mul(T, A)
        return tf.mul(T, self.post)

    @staticmethod
    def _joint_vars(kind, qi, value):
        theta, d = value("theta"), value("d")
        return (theta + qi, d) if kind == "R" else (theta, d + qi)

    def joint_offsets(self, P):
        """The change of theta (revolute joint) [rad] or d (prismatic) [m] from its nominal value."""
        nominal = {p.name: p.nominal for p in self.params}
        out = {}
        for j in self.skeleton.joints:
            k = f"{j.name}.{'theta' if j.kind == 'R' else 'd'}"
            out[j.name] = JointOffset(float(P(k) - nominal[k]), f"change of {k}")
        return out

    def dh_table(self, P):
        """The rows are the parameters themselves; a component a joint does not have (mdh's beta where the next
        axis is not parallel) is 0."""
        have = {p.name for p in self.params}
        rows = tuple({c: (P(f"{j.name}.{c}") if f"{j.name}.{c}" in have else 0.0) for c, _ in self.dh_columns}
                     for j in self.skeleton.joints)
        return DHTable(formula=self.dh_formula, columns=self.dh_columns, rows=rows, pre=self.pre, post=self.post,
                       plain=self.dh_plain)


def _joint_values(P, joint):
    """value(component) = P("<joint>.<component>")."""
    return lambda component: P(f"{joint}.{component}")


@register_model("dh")
class DH(_DHFamily):
    """Paul DH (000 eq 2.1): A = Rz(theta) Tz(d) Tx(a) Rx(alpha); four parameters per joint."""

    description = "Denavit-Hartenberg (Paul): theta, d, a, alpha per joint"
    components = ("theta", "d", "a", "alpha")
    dh_formula = "A = Rz(theta) Tz(d) Tx(a) Rx(alpha)"
    dh_plain = True

    @classmethod
    def dh_link(cls, kind, qi, value, components):
        theta, d = cls._joint_vars(kind, qi, value)
        return dh_matrix(theta, d, value("a"), value("alpha"))


@register_model("mdh")
class MDH(_DHFamily):
    """Modified DH / Hayati: A = Rz(theta) Tz(d) Tx(a) Rx(alpha) Ry(beta), with beta on links whose next axis is
    (nominally) parallel, where plain DH is ill-conditioned."""

    description = "modified DH (Hayati): DH plus beta about y for parallel consecutive axes"
    dh_formula = "A = Rz(theta) Tz(d) Tx(a) Rx(alpha) Ry(beta)"
    dh_columns = _DHFamily.dh_columns + (("beta", "rad"),)

    def components_for(self, parallel):
        return ("theta", "d", "a", "alpha", "beta") if parallel else ("theta", "d", "a", "alpha")

    @classmethod
    def dh_link(cls, kind, qi, value, components):
        theta, d = cls._joint_vars(kind, qi, value)
        A = dh_matrix(theta, d, value("a"), value("alpha"))
        return tf.mul(A, tf.ry(value("beta"))) if "beta" in components else A


@register_model("xdh")
class ExtendedDH(_DHFamily):
    """Extended DH of 003 eq 6: B = Tz(d) Rz(theta) Ty(g) Tx(a) Rx(alpha) Ry(gamma); six parameters per joint."""

    description = "extended DH (003 eq 6): d, theta, g, a, alpha, gamma per joint"
    components = ("theta", "d", "g", "a", "alpha", "gamma")
    dh_formula = "A = Tz(d) Rz(theta) Ty(g) Tx(a) Rx(alpha) Ry(gamma)"
    dh_columns = _DHFamily.dh_columns + (("g", "m"), ("gamma", "rad"))

    @classmethod
    def dh_link(cls, kind, qi, value, components):
        theta, d = cls._joint_vars(kind, qi, value)
        return tf.mul(tf.tz(d), tf.rz(theta), tf.ty(value("g")), tf.tx(value("a")), tf.rx(value("alpha")),
                      tf.ry(value("gamma")))


def _perpendicular_basis(w):
    """Two unit vectors completing the unit vector w to an orthonormal basis."""
    w = np.asarray(w, float)
    e = np.eye(3)[int(np.argmin(np.abs(w)))]
    u = np.cross(w, e)
    u /= np.linalg.norm(u)
    return u, np.cross(w, u)


@register_model("poe")
class ProductOfExponentials(Structure):
    """Product of exponentials in the base frame, minimal form: T = prod_i exp([xi_i] q_i) M.

    Revolute joint i: axis w_i = unit(w0 + wu u + wv v) (u, v perpendicular to the nominal axis w0; wu, wv [rad]
    tilts) through the point p0 + pu u + pv v [m]; xi = (w, -w x p). Prismatic: direction unit(w0 + vu u + vv v).
    Four parameters per revolute and two per prismatic joint, none redundant among themselves (joint offsets are
    absorbed by the later twists and M); M = T_base_flange(0) is constant, its errors are the tool block's."""

    description = "product of exponentials: a twist per joint (2 tilts + 2 shifts of its axis)"

    def __init__(self, skeleton):
        super().__init__(skeleton)
        self.M = skeleton.fk(np.zeros(skeleton.n))
        self.axes = []
        for j, (p, w) in zip(skeleton.joints, skeleton.axes_at_zero()):
            u, v = _perpendicular_basis(w)
            self.axes.append((w, p - w * (w @ p), u, v))
            comps = ("wu", "wv", "pu", "pv") if j.kind == "R" else ("vu", "vv")
            self.params += [Param(f"{j.name}.{c}", 0.0, "m" if c.startswith("p") else "rad") for c in comps]

    def fk(self, q, P):
        T = None
        for i, j in enumerate(self.skeleton.joints):
            w0, p0, u, v = self.axes[i]
            pre = "w" if j.kind == "R" else "v"
            a, b = P(f"{j.name}.{pre}u"), P(f"{j.name}.{pre}v")
            w = [w0[k] + a * u[k] + b * v[k] for k in range(3)]
            nrm = (w[0] ** 2 + w[1] ** 2 + w[2] ** 2) ** 0.5
            w = [c / nrm for c in w]
            if j.kind == "R":
                c1, c2 = P(f"{j.name}.pu"), P(f"{j.name}.pv")
                p = [p0[k] + c1 * u[k] + c2 * v[k] for k in range(3)]
                vv = [-(w[1] * p[2] - w[2] * p[1]), -(w[2] * p[0] - w[0] * p[2]), -(w[0] * p[1] - w[1] * p[0])]
                E = tf.exp6(w, vv, q[i])
            else:
                E = tf.trans(w[0] * q[i], w[1] * q[i], w[2] * q[i])
            T = E if T is None else tf.mul(T, E)
        return tf.mul(T, self.M)
