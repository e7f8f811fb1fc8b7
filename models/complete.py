"""The complete models of 002 section 2.4, built for any chain from its joint axes.

Essential parameters (002 sec 2.4): before each revolute joint a two-dimensional rotation and a two-dimensional
translation perpendicular to its axis; before each prismatic joint a two-dimensional rotation perpendicular to
its axis; three rotations and three translations after the last joint (here: the ``tool.*`` block). Hence
N = 4R + 2P + 6. With (u, v) two unit vectors perpendicular to the joint axis a (in the joint frame; the joint
frame's own coordinate axes when a is one of them, so the names read as in fig. 10):

    complete (fig. 10):        E_i = Trans(tu u + tv v) Rot(u, ru) Rot(v, rv)          [m, rad]
    complete_shifted (fig. 11, parameter shifting): the rotation about v moved past the joint motion,
                               T = ... Trans(tu u + tv v) Rot(u, ru) M_i(q_i) Rot(v, rv) C_i ...

placed just before the joint motion: T = C_0 E_1 M_1 C_1 E_2 M_2 ... M_n C_n. A prismatic joint has only ru, rv.
Whether a variant is complete is checked by the rank test (model_study), not assumed: putting the joint offset in
place of one perpendicular rotation, for example, is not (rank 26 of 30 on a UR5).
The ``base.*`` block is redundant with the first joint's parameters in these models (fix it, or let the
diagnostic do so).
"""
from __future__ import annotations

import numpy as np

from . import transforms as tf
from .params import Param
from .structures import Structure, register_model

_AXES = {0: "x", 1: "y", 2: "z"}


def perpendicular_pair(a):
    """(u, v, (name_u, name_v)): unit vectors completing the unit axis a; coordinate axes when a is one."""
    a = np.asarray(a, float)
    k = int(np.argmax(np.abs(a)))
    if abs(abs(a[k]) - 1) < 1e-12:
        i, j = [m for m in range(3) if m != k]
        return np.eye(3)[i], np.eye(3)[j], (_AXES[i], _AXES[j])
    e = np.eye(3)[int(np.argmin(np.abs(a)))]
    u = np.cross(a, e)
    u /= np.linalg.norm(u)
    return u, np.cross(a, u), ("u", "v")


class _Complete(Structure):
    rotation_components = ("ru", "rv")

    def __init__(self, skeleton):
        super().__init__(skeleton)
        self.frames = []
        for j in skeleton.joints:
            u, v, (nu, nv) = perpendicular_pair(j.axis)
            self.frames.append((u, v, np.asarray(j.axis, float)))
            if j.kind == "R":
                self.params += [Param(f"{j.name}.t{nu}", 0.0, "m"), Param(f"{j.name}.t{nv}", 0.0, "m")]
            comps = self.components(j, nu, nv)
            self.params += [Param(f"{j.name}.{c}", 0.0, "rad") for c in comps]
        self._names = [(self.components(j, *perpendicular_pair(j.axis)[2]), perpendicular_pair(j.axis)[2])
                       for j in skeleton.joints]

    def components(self, joint, nu, nv):
        return (f"r{nu}", f"r{nv}")

    def error(self, i, j, P):
        comps, _ = self._names[i]
        return tf.mul(self._translation(i, j, P), *[self._rot(i, c, P(f"{j.name}.{c}")) for c in comps])

    def _rot(self, i, comp, angle):
        u, v, a = self.frames[i]
        comps, (nu, nv) = self._names[i]
        axis = {f"r{nu}": u, f"r{nv}": v}[comp]
        k = int(np.argmax(np.abs(axis)))
        if abs(axis[k] - 1) < 1e-12:
            return (tf.rx, tf.ry, tf.rz)[k](angle)
        return tf.axis_angle(tuple(axis), angle)

    shifted = False

    def fk(self, q, P):
        sk = self.skeleton
        T = sk.constants[0]
        for i, j in enumerate(sk.joints):
            comps, _ = self._names[i]
            if self.shifted:  # the second rotation after the motion (fig. 11)
                E = self._translation(i, j, P)
                T = tf.mul(T, E, self._rot(i, comps[0], P(f"{j.name}.{comps[0]}")), j.motion(q[i]),
                           self._rot(i, comps[1], P(f"{j.name}.{comps[1]}")), sk.constants[i + 1])
            else:
                T = tf.mul(T, self.error(i, j, P), j.motion(q[i]), sk.constants[i + 1])
        return T

    def _translation(self, i, j, P):
        u, v, a = self.frames[i]
        if j.kind != "R":
            return tf.eye4()
        _, (nu, nv) = self._names[i]
        tu, tv = P(f"{j.name}.t{nu}"), P(f"{j.name}.t{nv}")
        return tf.trans(tu * u[0] + tv * v[0], tu * u[1] + tv * v[1], tu * u[2] + tv * v[2])


@register_model("complete")
class Complete(_Complete):
    """002 fig. 10: two translations and two rotations perpendicular to each revolute axis, two rotations
    perpendicular to each prismatic axis, before the joint; 4R + 2P (+ 6 in the tool block)."""

    description = "complete model of 002 fig. 10: 2 rotations + 2 translations perpendicular to each axis"


@register_model("complete_shifted")
class CompleteShifted(_Complete):
    """002 fig. 11 (parameter shifting): as fig. 10 with the rotation about v moved past the joint motion."""

    description = "complete model of 002 fig. 11: one perpendicular rotation shifted past the joint"
    shifted = True
