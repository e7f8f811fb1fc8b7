"""Second-order expansion of a chain's forward kinematics in its parameter errors (000 section 2).

For a chain T(q, p) (4x4, base to flange/marker) and a selection of m parameters (default: the structure's own
parameters, the 24 DH parameters theta, d, a, alpha of a 6-joint DH chain),

    T(q, p + dp) = T(q, p) + sum_i K_i dp_i + 1/2 sum_ij dp_i L_ij dp_j + O(|dp|^3)            (000 eq 2.22)

with K_i = dT/dp_i and L_ij = d2T/dp_i dp_j (4x4 each, L_ij = L_ji: m(m+1)/2 = 300 distinct ones for m = 24).
000 eq 2.22 prints the quadratic term without the 1/2; with L_ij the second derivative, as 000 defines it, the
Taylor factor 1/2 is needed (the remainder slopes of studies/perturbation_orders show it: 3 with it, 2 without).

The same expansion of the six Cartesian errors of 000 section 3,

    c(q, p) = pose_error(T(q, p0), T(q, p)) = [t(q, p) - t(q, p0) [m];  log(R(q, p0)' R(q, p)) [rad]],

gives the 6 x m matrix Kc = dc/dp and the 6 x m x m tensor Lc = d2c/dp2 at p = p0 (c(q, p0) = 0).

Everything is CasADi automatic differentiation of the chain's symbolic forward kinematics, so it holds for any
registered model structure (dh, mdh, xdh, poe, placement) and any chain. ``dh_q_matrices`` builds 000's Q
matrices (eqs 2.13-2.16: dA/dparam = A Q for Paul's A = Rz(theta) Tz(d) Tx(a) Rx(alpha)) in closed form, an
independent twin for the AD derivatives.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from . import transforms as tf
from .skeleton import ChainError


def structure_parameter_names(chain) -> list[str]:
    """The structure's own parameters (joint-link parameters; no base, tool, joint-model or compliance ones)."""
    return [p.name for p in chain.structure.params]


def _indices(chain, names):
    idx = []
    for n in names:
        if n not in chain.params.names:
            raise ChainError(f"expansion parameter '{n}' is not a parameter of chain '{chain.name}'")
        idx.append(chain.params.index(n))
    if len(set(idx)) != len(idx):
        raise ChainError(f"expansion parameters: duplicate names in {list(names)}")
    return idx


class Expansion:
    """K and L of a chain in the parameters ``names`` (default: the structure's), as CasADi functions of (q, p).

    Units: K_i has the unit of T per unit of p_i (m/m, m/rad, 1/rad ...), L_ij per unit of p_i p_j."""

    def __init__(self, chain, names=None):
        self.chain = chain
        self.names = list(structure_parameter_names(chain) if names is None else names)
        self.index = _indices(chain, self.names)
        m, n, npar = len(self.names), chain.n_inputs, len(chain.params)
        q = ca.SX.sym("q", n)
        p = ca.SX.sym("p", npar)
        p0 = ca.SX.sym("p0", npar)
        # differentiate with respect to a local error vector dp so the graph holds only the selected columns
        dp = ca.SX.sym("dp", m)
        sel = ca.DM.zeros(npar, m)
        for k, i in enumerate(self.index):
            sel[i, k] = 1
        pp = p + ca.mtimes(sel, dp)
        T = chain.symbolic_fk(q, pp)
        vecT = ca.reshape(T, 16, 1)  # column-major
        K = ca.jacobian(vecT, dp)  # 16 x m
        L = ca.jacobian(ca.reshape(K, 16 * m, 1), dp)  # (16 m) x m, row 16 k + r = d/dp (K[r, k])
        zero = ca.DM.zeros(m)
        self._T = ca.Function("T", [q, p], [ca.substitute(T, dp, zero)])
        self._K = ca.Function("K", [q, p], [ca.substitute(K, dp, zero)])
        self._L = ca.Function("L", [q, p], [ca.substitute(L, dp, zero)])
        c = tf.pose_error(chain.symbolic_fk(q, p0), T)  # Cartesian error against the expansion point p0
        Kc = ca.jacobian(c, dp)
        Lc = ca.jacobian(ca.reshape(Kc, 6 * m, 1), dp)
        self._c = ca.Function("c", [q, p0, dp], [ca.substitute(c, p, p0)])
        self._Kc = ca.Function("Kc", [q, p0], [ca.substitute(ca.substitute(Kc, dp, zero), p, p0)])
        self._Lc = ca.Function("Lc", [q, p0], [ca.substitute(ca.substitute(Lc, dp, zero), p, p0)])
        self._sel = sel

    # -- 4x4 expansion (eq 2.22) ------------------------------------------------------------------
    def _args(self, q, p):
        q = np.asarray(q, float).ravel()
        p = self.chain.params.nominal if p is None else np.asarray(p, float)
        return self.chain.inputs(q)[0], p

    def K(self, q, p=None) -> np.ndarray:
        """K_i = dT/dp_i at (q, p): array m x 4 x 4."""
        qq, pp = self._args(q, p)
        K = np.asarray(self._K(qq, pp))  # 16 x m
        return K.T.reshape(-1, 4, 4).transpose(0, 2, 1)

    def L(self, q, p=None) -> np.ndarray:
        """L_ij = d2T/dp_i dp_j at (q, p): array m x m x 4 x 4 (symmetric in i, j)."""
        qq, pp = self._args(q, p)
        m = len(self.names)
        L = np.asarray(self._L(qq, pp)).reshape(m, 16, m)  # [k, r, j] = d2 vecT[r] / dp_k dp_j
        return L.transpose(0, 2, 1).reshape(m, m, 4, 4).transpose(0, 1, 3, 2)

    def taylor(self, q, dp, p=None, order: int = 2) -> np.ndarray:
        """T(q, p) + sum K_i dp_i (+ 1/2 sum dp_i L_ij dp_j for order 2): 4x4."""
        if order not in (0, 1, 2):
            raise ChainError(f"taylor: order={order!r}, expected 0, 1 or 2")
        qq, pp = self._args(q, p)
        dp = np.asarray(dp, float)
        T = np.asarray(self._T(qq, pp))
        if order >= 1:
            T = T + np.tensordot(dp, self.K(q, pp), 1)
        if order == 2:
            T = T + 0.5 * np.einsum("i,ijab,j->ab", dp, self.L(q, pp), dp)
        return T

    def exact(self, q, dp, p=None) -> np.ndarray:
        """T(q, p + dp) with dp on the selected parameters (the exact forward kinematics)."""
        qq, pp = self._args(q, p)
        return np.asarray(self._T(qq, pp + np.asarray(self._sel) @ np.asarray(dp, float)))

    # -- six Cartesian errors (000 section 3) --------------------------------------------------------
    def cartesian_error(self, q, dp, p0=None) -> np.ndarray:
        """c = pose_error(T(q, p0), T(q, p0 + dp)): 6 (m, rad)."""
        qq, pp = self._args(q, p0)
        return np.asarray(self._c(qq, pp, np.asarray(dp, float))).ravel()

    def Kc(self, q, p0=None) -> np.ndarray:
        """dc/dp at p0: 6 x m."""
        qq, pp = self._args(q, p0)
        return np.asarray(self._Kc(qq, pp))

    def Lc(self, q, p0=None) -> np.ndarray:
        """d2c_k/dp_i dp_j at p0: 6 x m x m."""
        qq, pp = self._args(q, p0)
        m = len(self.names)
        return np.asarray(self._Lc(qq, pp)).reshape(m, 6, m).transpose(1, 0, 2)

    def stacked(self, Q, p0=None):
        """K and L of the Cartesian errors stacked over configurations Q (N x n): (6N x m, 6N x m x m)."""
        Q = np.atleast_2d(np.asarray(Q, float))
        return (np.vstack([self.Kc(q, p0) for q in Q]), np.concatenate([self.Lc(q, p0) for q in Q]))


def distinct_second_derivatives(expansion: Expansion, q, p=None, tol: float = 1e-12) -> dict:
    """Counts on L at (q, p): the symmetric pairs i <= j (m(m+1)/2), the largest asymmetry |L_ij - L_ji|, and how
    many pairs are structurally nonzero at this configuration."""
    L = expansion.L(q, p)
    m = L.shape[0]
    iu = np.triu_indices(m)
    nonzero = int(np.sum(np.abs(L[iu]).reshape(len(iu[0]), -1).max(axis=1) > tol))
    return {"m": m, "distinct": len(iu[0]), "asymmetry": float(np.abs(L - L.transpose(1, 0, 2, 3)).max()),
            "nonzero": nonzero}


def dh_q_matrices(theta: float, d: float, a: float, alpha: float) -> dict:
    """000 eqs 2.13-2.16 in closed form: A^-1 dA/dparam for Paul's A = Rz(theta) Tz(d) Tx(a) Rx(alpha).

    Q^theta = [[0, -ca, sa, 0], [ca, 0, 0, a ca], [-sa, 0, 0, -a sa], 0]   (2.13)
    Q^alpha = [[0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], 0]               (2.14; the same for every link)
    Q^d     = [[0, 0, 0, 0], [0, 0, 0, sa], [0, 0, 0, ca], 0]               (2.15)
    Q^a     = [[0, 0, 0, 1], 0, 0, 0]                                      (2.16; the same for every link)
    (ca = cos alpha, sa = sin alpha; theta does not appear: A's derivatives are A times constant matrices.)"""
    ca_, sa = np.cos(alpha), np.sin(alpha)
    Qt = np.array([[0, -ca_, sa, 0], [ca_, 0, 0, a * ca_], [-sa, 0, 0, -a * sa], [0, 0, 0, 0]], float)
    Qal = np.array([[0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 0]], float)
    Qd = np.array([[0, 0, 0, 0], [0, 0, 0, sa], [0, 0, 0, ca_], [0, 0, 0, 0]], float)
    Qa = np.zeros((4, 4))
    Qa[0, 3] = 1.0
    return {"theta": Qt, "d": Qd, "a": Qa, "alpha": Qal}
