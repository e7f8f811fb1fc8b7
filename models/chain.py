"""Chain: a skeleton, a model structure and the base and tool frame blocks, with a named parameter vector.

    T_world_marker(q, p) = Base(base.*) * F(q, structure params) * Tool(tool.*)

where Base and Tool are placement transforms Trans(x, y, z) RPY(rx, ry, rz) (unknown world-to-base and
flange-to-measured-frame transforms, estimated with the kinematics) and F is the structure's forward kinematics
from the chain's base frame to its tool (flange) frame. Further measured points of the same rigid body (markers
2, 3, ...) have blocks ``tool2.*``, ``tool3.*``. The symbolic forward kinematics is a CasADi Function built once.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from . import transforms as tf
from .params import ParamVector
from .skeleton import Skeleton
from .structures import get_model, placement_params, placement_transform


def marker_block(m: int) -> str:
    return "tool" if m == 1 else f"tool{m}"


class Chain:
    """A serial chain ready to calibrate. ``params`` is the full named vector; ``fk(q, p)`` evaluates it."""

    def __init__(self, skeleton: Skeleton, model: str = "placement", markers=(1,), base_nominal=None,
                 tool_nominal=None, name: str = ""):
        self.skeleton = skeleton
        self.model = model
        self.name = name or skeleton.source
        self.markers = tuple(int(m) for m in markers)
        if not self.markers or len(set(self.markers)) != len(self.markers) or min(self.markers) < 1:
            raise ValueError(f"markers must be distinct positive integers, got {markers}")
        self.structure = get_model(model)(skeleton)
        params = placement_params("base", base_nominal if base_nominal is not None else np.zeros(6))
        params += list(self.structure.params)
        for k, m in enumerate(self.markers):
            nom = tool_nominal if (k == 0 and tool_nominal is not None) else np.zeros(6)
            params += placement_params(marker_block(m), nom)
        self.params = ParamVector(params)
        self._build()

    # -- symbolic ----------------------------------------------------------------------------------
    def symbolic_fk(self, q, p, marker: int | None = None):
        """T_world_marker as an expression of the symbols (or values) q (n) and p (len(params))."""
        idx = {n: i for i, n in enumerate(self.params.names)}

        def P(name):
            return p[idx[name]]

        m = self.markers[0] if marker is None else marker
        T = tf.mul(placement_transform(P, "base"), self.structure.fk(q, P), placement_transform(P, marker_block(m)))
        return T

    def _build(self):
        q = ca.SX.sym("q", self.n_joints)
        p = ca.SX.sym("p", len(self.params))
        self._fk = ca.Function("fk", [q, p], [self.symbolic_fk(q, p)], ["q", "p"], ["T"])
        pts = [self.symbolic_fk(q, p, m)[:3, 3] for m in self.markers]
        self._points = ca.Function("points", [q, p], [ca.horzcat(*pts)], ["q", "p"], ["P"])

    # -- numeric -----------------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return self.skeleton.n

    @property
    def joint_names(self) -> list[str]:
        return self.skeleton.joint_names

    def _p(self, p):
        if p is None:
            return self.params.nominal
        if isinstance(p, dict):
            return self.params.vector(p)
        return p

    def fk(self, q, p=None):
        """T_world_marker1 (4x4 numpy array for numeric input, CasADi expression for symbolic)."""
        p = self._p(p)
        if tf.is_symbolic(q, p):
            return self._fk(q, p)
        return np.asarray(self._fk(np.asarray(q, float), np.asarray(p, float)))

    def fk_many(self, Q, p=None) -> np.ndarray:
        """Poses for each row of Q (N x n): array N x 4 x 4."""
        Q = np.atleast_2d(np.asarray(Q, float))
        p = np.asarray(self._p(p), float)
        out = np.asarray(self._fk.map(len(Q))(Q.T, np.tile(p[:, None], (1, len(Q)))))
        return out.reshape(4, len(Q), 4).transpose(1, 0, 2)

    def points_many(self, Q, p=None) -> np.ndarray:
        """Marker positions for each row of Q: array N x K x 3 (K markers)."""
        Q = np.atleast_2d(np.asarray(Q, float))
        p = np.asarray(self._p(p), float)
        K = len(self.markers)
        out = np.asarray(self._points.map(len(Q))(Q.T, np.tile(p[:, None], (1, len(Q)))))
        return out.reshape(3, len(Q), K).transpose(1, 2, 0)

    def with_structure(self, model: str) -> "Chain":
        """The same robot with another model structure (frames and markers kept)."""
        b = [self.params[f"base.{c}"].nominal for c in ("x", "y", "z", "rx", "ry", "rz")]
        t = [self.params[f"{marker_block(self.markers[0])}.{c}"].nominal for c in ("x", "y", "z", "rx", "ry", "rz")]
        return Chain(self.skeleton, model, self.markers, b, t, self.name)

    def __repr__(self):
        return (f"Chain({self.name!r}, {self.skeleton.base_frame} -> {self.skeleton.tool_frame}, "
                f"{self.n_joints} joints, model={self.model}, {len(self.params)} parameters)")

