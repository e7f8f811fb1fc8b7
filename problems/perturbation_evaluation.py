"""perturbation_evaluation: 000 section 3, the error parameters from six Cartesian errors at a few poses.

At each calibration configuration q^(k) the measured pose T_m gives six Cartesian errors against the ideal robot,
dx^(k) = pose_error(T(q^(k), p0), T_m) = [t_m - t_0 [m]; log(R_0' R_m) [rad]], and (000 eq 3.4, with the
Taylor factor 1/2; models/expansion.py)

    dx^(k) = Kc(q^(k)) dp + 1/2 dp' Lc(q^(k)) dp + O(|dp|^3),       dp = p - p0 on the m error parameters.

Four configurations stack 24 equations for the 24 DH errors of a 6-joint arm (more configurations: the
overdetermined version, solved in the least-squares sense). Three ways to solve, one problem:

    expansion 1:       the residual r = w (Kc dp - dx)                      (linear; ``evaluate`` solves it in closed form)
    expansion 2:       r = w (Kc dp + 1/2 dp' Lc dp - dx)                   (quadratic; Newton / Gauss-Newton)
    expansion 'exact': open_chain_ls's exact pose residual on the same free parameters

``evaluate`` adds 000's closed-form series inversion of the quadratic equations (eq 3.7, with the 1/2):
    dp1 = K^+ dx,   dp2 = K^+ (dx - 1/2 dp1' L dp1),
with K^+ the inverse (4 poses, square and regular) or pseudo-inverse (more poses) on the identifiable columns.

The 24 DH errors are not all identifiable from pose data on every arm: a prismatic joint's line position and
parallel axes' offsets cannot be told apart (measured: rank 21 of 24 on the Stanford arm, 22 on a UR5). The
evaluation then solves for a base set (solvers.diagnostics.identifiability) and keeps the rest at nominal; the
rank and the condition number of the stacked K are reported.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from kinecal.models import transforms as tf
from kinecal.models.expansion import Expansion, structure_parameter_names
from .measurements import DataError, Rows
from .open_chain_ls import OpenChainOptions, open_chain_ls, residual_names, weights
from .registry import register
from .spec import NlpSpec

EXPANSIONS = (1, 2, "exact")


class PerturbationError(ValueError):
    """A perturbation-evaluation request that does not fit (expansion order, error parameters, data kind)."""


@dataclass(frozen=True)
class PerturbationOptions:
    errors: tuple | str | None = None  # names or globs of the error parameters (default: the structure's)
    expansion: int | str = 1  # 1, 2 or 'exact' (the residual model)
    sigma_pos_m: float = 1e-3  # weights of the position and rotation errors (1/sd)
    sigma_rot_rad: float = 1e-3


def _expansion(order):
    if order in EXPANSIONS:
        return order
    if isinstance(order, str) and order.strip() in ("1", "2"):
        return int(order)
    raise PerturbationError(f"expansion={order!r}: expected one of 1, 2, 'exact'")


def error_names(chain, errors) -> list[str]:
    if errors is None:
        return structure_parameter_names(chain)
    names = chain.params.match(errors)
    if not names:
        raise PerturbationError(f"errors={errors!r} matches no parameter of chain '{chain.name}'")
    return list(names)


_CACHE: dict = {}


def expansion_of(chain, names) -> Expansion:
    key = (id(chain), tuple(names))
    hit = _CACHE.get(key)
    if hit is None or hit[0] is not chain:
        hit = (chain, Expansion(chain, names))
        _CACHE[key] = hit
    return hit[1]


def truncated_residual(chain, names, order: int) -> ca.Function:
    """Per-row (x, q, y, w) -> w (Kc dp [+ 1/2 dp' Lc dp] - dx), dp = x - p0 on `names` (p0 the chain's nominal,
    built in), dx the Cartesian error of the measured pose y (12: position, R by columns) against T(q, p0)."""
    key = (id(chain), tuple(names), order, "residual")
    hit = _CACHE.get(key)
    if hit is not None and hit[0] is chain:
        return hit[1]
    ex = expansion_of(chain, names)
    n, npar = chain.n_inputs, len(chain.params)
    x, q, y, w = ca.SX.sym("x", npar), ca.SX.sym("q", n), ca.SX.sym("y", 12), ca.SX.sym("w", 6)
    p0 = ca.DM(chain.params.nominal)
    dp = ca.vertcat(*[x[i] - p0[i] for i in ex.index])
    Kc = ex._Kc(q, p0)
    model = ca.mtimes(Kc, dp)
    if order == 2:
        Lc = ex._Lc(q, p0)  # (m 6) x m, row 6 i + k = d/dp_i of Kc[k, :]
        model = model + 0.5 * ca.vertcat(*[ca.mtimes([dp.T, Lc[k::6, :], dp]) for k in range(6)])
    Tm = ca.vertcat(ca.horzcat(ca.reshape(y[3:12], 3, 3), y[0:3]), ca.DM([[0, 0, 0, 1]]))
    dx = tf.pose_error(chain.symbolic_fk(q, p0), Tm)
    f = ca.Function("residual", [x, q, y, w], [(model - dx) * w], ["x", "q", "y", "w"], ["r"])
    _CACHE[key] = (chain, f)
    return f


@register("perturbation_evaluation")
def perturbation_evaluation(chain, rows: Rows, options: PerturbationOptions | None = None) -> NlpSpec:
    """000 section 3: the error parameters from the six Cartesian errors at each measured pose (module docstring)."""
    opts = options or PerturbationOptions()
    order = _expansion(opts.expansion)
    if rows.kind != "pose":
        raise DataError(f"perturbation_evaluation needs pose measurements (six Cartesian errors), got '{rows.kind}'")
    names = error_names(chain, opts.errors)
    base = open_chain_ls(chain, rows, OpenChainOptions(free=tuple(names), sigma_pos_m=opts.sigma_pos_m,
                                                       sigma_rot_rad=opts.sigma_rot_rad))
    meta = {**base.meta, "expansion": order, "error_names": tuple(names), "n_poses": len(rows.q)}
    if order == "exact":
        return replace(base, problem="perturbation_evaluation", meta=meta)
    return replace(base, problem="perturbation_evaluation", residual=truncated_residual(chain, names, order),
                   residual_names=residual_names("pose", chain.markers), meta=meta)


def cartesian_errors(chain, rows: Rows) -> np.ndarray:
    """dx stacked over the rows: 6N (m, rad), against the ideal (nominal) robot."""
    T0 = chain.fk_many(rows.q)
    out = []
    for k, y in enumerate(np.asarray(rows.y, float)):
        Tm = np.eye(4)
        Tm[:3, 3], Tm[:3, :3] = y[0:3], y[3:12].reshape(3, 3).T
        out.append(tf.pose_error(T0[k], Tm))
    return np.concatenate(out)


def conditioning(K: np.ndarray) -> dict:
    """Rank and condition numbers of a stacked K: raw (mixed m, rad units) and with unit-norm columns."""
    s = np.linalg.svd(K, compute_uv=False)
    rank = int(np.sum(s > 1e-10 * s[0]))
    norms = np.linalg.norm(K, axis=0)
    ss = np.linalg.svd(K / np.where(norms > 0, norms, 1.0), compute_uv=False)
    return {"rank": rank, "cond": float(s[0] / s[-1]) if s[-1] > 0 else float("inf"),
            "cond_identifiable": float(s[0] / s[rank - 1]),
            "cond_scaled": float(ss[0] / ss[-1]) if ss[-1] > 0 else float("inf")}


def evaluate(chain, rows: Rows, options: PerturbationOptions | None = None, methods=("linear", "series", "exact"),
             identifiable=None) -> dict:
    """Error estimates by each method: {'names', 'identifiable', 'conditioning', method: dp (m,) ...}.

    linear: dp = K^+ dx;  series (eq 3.7): dp = K^+ (dx - 1/2 dp1' L dp1);  newton: Gauss-Newton on the
    quadratic residual (expansion 2); exact: nonlinear least squares on the exact pose residual. Only the
    identifiable columns (a base set, or ``identifiable``) are estimated; the others stay 0."""
    from kinecal.solvers import LeastSquaresSolver, identifiability

    opts = options or PerturbationOptions()
    names = error_names(chain, opts.errors)
    ex = expansion_of(chain, names)
    K, L = ex.stacked(rows.q)
    dx = cartesian_errors(chain, rows)
    w = np.ravel(weights(rows, replace_sigmas(opts)))
    if identifiable is None:
        identifiable = identifiability(K * w[:, None], names).identifiable
    for n in identifiable:
        if n not in names:
            raise PerturbationError(f"identifiable: '{n}' is not one of the error parameters")
    cols = [names.index(n) for n in identifiable]
    Kw, Lw, dxw = K[:, cols] * w[:, None], L[:, cols][:, :, cols] * w[:, None, None], dx * w
    Kp = np.linalg.pinv(Kw)
    out = {"names": names, "identifiable": list(identifiable), "conditioning": conditioning(K[:, cols]),
           "conditioning_all": conditioning(K)}

    def full(v):
        d = np.zeros(len(names))
        d[cols] = v
        return d

    if "linear" in methods:
        out["linear"] = full(series_inversion(Kw, Lw, dxw, order=1, K_pinv=Kp))
    if "series" in methods:
        out["series"] = full(series_inversion(Kw, Lw, dxw, order=2, K_pinv=Kp))
    for method, order in (("newton", 2), ("exact", "exact")):
        if method not in methods:
            continue
        spec = perturbation_evaluation(chain, rows, replace(opts, errors=tuple(identifiable), expansion=order))
        res = LeastSquaresSolver(spec, compile=False).solve(spec, backend="gn", check=False)
        est = res.estimates
        out[method] = np.array([est[n] - chain.params.nominal[chain.params.index(n)] if n in identifiable else 0.0
                                for n in names])
        out[method + "_success"] = bool(res.success)
    return out


def series_inversion(K, L, dx, order: int = 2, K_pinv=None) -> np.ndarray:
    """000 eq 3.7 for dx = K dp + 1/2 dp' L_k dp (K: M x m, L: M x m x m, dx: M): order 1 dp1 = K^+ dx, order 2
    dp2 = K^+ (dx - 1/2 dp1' L_k dp1). Exact when the quadratic terms act only on components the linear
    inversion already gets right (a block-triangular system); otherwise its error is O(|dx|^3)."""
    if order not in (1, 2):
        raise PerturbationError(f"series_inversion: order={order!r}, expected 1 or 2")
    Kp = np.linalg.pinv(K) if K_pinv is None else K_pinv
    dp = Kp @ dx
    if order == 2:
        dp = Kp @ (dx - 0.5 * np.einsum("kij,i,j->k", L, dp, dp))
    return dp


def identifiable_errors(chain, Q, options: PerturbationOptions | None = None) -> tuple:
    """The base set of error parameters ``evaluate`` estimates at configurations Q (N x n), same weighting."""
    from kinecal.solvers import identifiability

    opts = options or PerturbationOptions()
    names = error_names(chain, opts.errors)
    K, _ = expansion_of(chain, names).stacked(Q)
    w = np.tile(np.concatenate([np.full(3, 1 / opts.sigma_pos_m), np.full(3, 1 / opts.sigma_rot_rad)]), len(K) // 6)
    return identifiability(K * w[:, None], names).identifiable


def replace_sigmas(opts: PerturbationOptions) -> OpenChainOptions:
    return OpenChainOptions(sigma_pos_m=opts.sigma_pos_m, sigma_rot_rad=opts.sigma_rot_rad)
