"""Joint-level models (003 eq 1-2): what the joint really does for the value the controller reports.

The chain's input q_i is the controller's joint value (encoder counts n_i already converted with the nominal
scale k1_nom and zero k2_nom: q_i = k1_nom n_i + k2_nom). A joint model maps it to the joint's true position:

    linear   (003 eq 1):  theta_i = scale_i q_i + offset_i
    harmonic (003 eq 2):  theta_i = scale_i q_i + offset_i + ecc_sin_i sin(f_i q_i) + ecc_cos_i cos(f_i q_i)

Parameters ``<joint>.scale`` [1] (nominal 1), ``<joint>.offset`` [rad, or m for a prismatic joint] (nominal 0),
``<joint>.ecc_sin``, ``<joint>.ecc_cos`` [rad or m] (nominal 0) and ``<joint>.ecc_freq`` [1: cycles of the
harmonic per radian (metre) of q] (fixed by default: the gear ratio, known from the drive; free it by name).

Against 003's counts form: k1 = scale k1_nom, k2 = scale k2_nom + offset, k4 = f k1_nom, and the harmonic
k3 sin(k4 n + k5) = k3 cos(k5') sin(f q) + k3 sin(k5') cos(f q) with k5' = k5 - k4 k2_nom / k1_nom, i.e.
k3 = hypot(ecc_sin, ecc_cos), k5' = atan2(ecc_cos, ecc_sin) (``amplitude_phase``). The sin/cos pair is used
instead of 003's (k3, k5) because it is linear in the unknowns and identifiable at zero amplitude, where the
phase k5 has no gradient at all.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .params import Param
from .skeleton import ChainError

KINDS = ("linear", "harmonic")


@dataclass(frozen=True)
class JointModel:
    """One joint's model: ``kind`` 'linear' (eq 1) or 'harmonic' (eq 2, ``ecc_freq`` the harmonic's nominal
    frequency in cycles per rad of q); ``free_freq`` frees ``<joint>.ecc_freq`` by default."""

    joint: str
    kind: str = "linear"
    ecc_freq: float = 1.0
    free_freq: bool = False

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ChainError(f"joint model of '{self.joint}': kind '{self.kind}' is not one of {', '.join(KINDS)}")
        if not np.isfinite(self.ecc_freq) or self.ecc_freq <= 0:
            raise ChainError(f"joint model of '{self.joint}': ecc_freq must be a positive frequency "
                             f"(cycles per rad of q), got {self.ecc_freq}")

    def params(self, joint_kind: str) -> list[Param]:
        u = "rad" if joint_kind == "R" else "m"
        out = [Param(f"{self.joint}.scale", 1.0, "1"), Param(f"{self.joint}.offset", 0.0, u)]
        if self.kind == "harmonic":
            out += [Param(f"{self.joint}.ecc_sin", 0.0, u), Param(f"{self.joint}.ecc_cos", 0.0, u),
                    Param(f"{self.joint}.ecc_freq", float(self.ecc_freq), "1", free=self.free_freq)]
        return out

    def apply(self, q, P):
        """theta(q) with P(name) the parameter values (floats or CasADi symbols)."""
        j = self.joint
        theta = P(j + ".scale") * q + P(j + ".offset")
        if self.kind == "harmonic":
            f = P(j + ".ecc_freq") * q
            sin, cos = (ca.sin, ca.cos) if isinstance(f, (ca.SX, ca.MX, ca.DM)) else (np.sin, np.cos)
            theta = theta + P(j + ".ecc_sin") * sin(f) + P(j + ".ecc_cos") * cos(f)
        return theta


def amplitude_phase(ecc_sin: float, ecc_cos: float) -> tuple[float, float]:
    """003 eq 2's amplitude k3 and phase k5 (relative to q) of ecc_sin sin(f q) + ecc_cos cos(f q)."""
    return float(np.hypot(ecc_sin, ecc_cos)), float(np.arctan2(ecc_cos, ecc_sin))


def parse_joint_models(spec, joint_names) -> tuple:
    """Joint models from a dict {joint: 'linear' | 'harmonic' | ('harmonic', freq) | JointModel} or a sequence
    of JointModel / joint names (linear). Unknown joints and duplicates are errors naming the joint."""
    if not spec:
        return ()
    items = []
    if isinstance(spec, dict):
        for j, v in spec.items():
            if isinstance(v, JointModel):
                items.append(v if v.joint == j else JointModel(j, v.kind, v.ecc_freq, v.free_freq))
            elif isinstance(v, str):
                items.append(JointModel(j, v))
            elif isinstance(v, (tuple, list)) and len(v) == 2:
                items.append(JointModel(j, v[0], float(v[1])))
            else:
                raise ChainError(f"joint model of '{j}': expected 'linear', 'harmonic', ('harmonic', freq) or a "
                                 f"JointModel, got {v!r}")
    else:
        for v in spec:
            items.append(v if isinstance(v, JointModel) else JointModel(str(v)))
    seen = set()
    for m in items:
        if m.joint not in joint_names:
            raise ChainError(f"joint model: '{m.joint}' is not a joint of the chain ({', '.join(joint_names)})")
        if m.joint in seen:
            raise ChainError(f"joint model: joint '{m.joint}' is given twice")
        seen.add(m.joint)
    order = {n: i for i, n in enumerate(joint_names)}
    return tuple(sorted(items, key=lambda m: order[m.joint]))
