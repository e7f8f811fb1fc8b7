"""perturbation_evaluation: 000 section 3, the error parameters from six Cartesian errors at a few poses.

At each calibration configuration q^(k) the measured pose T_m gives six Cartesian errors against the ideal robot,
dx^(k) = pose_error(T(q^(k), p0), T_m) = [t_m - t_0 [m]; log(R_0' R_m) [rad]], and (000 eq 3.4, with the
Taylor factor 1/2; models/expansion.py)

    dx^(k) = Kc(q^(k)) dp + 1/2 dp' Lc(q^(k)) dp + O(|dp|^3),       dp = p - p0 on the m error parameters.

Four configurations stack 24 equations for the 24 DH errors of a 6-joint arm (more configurations: the
overdetermined version, solved in the least-squares sense). One problem, three residual models:

    expansion 1:       the residual r = w (Kc dp - dx)                      (linear)
    expansion 2:       r = w (Kc dp + 1/2 dp' Lc dp - dx)                   (quadratic; Newton / Gauss-Newton)
    expansion 'exact': open_chain_ls's exact pose residual on the same free parameters

``perturbation_evaluation`` states it as a least-squares problem (solved by kinecal.solvers.solve; its
``answer(solution)`` is dp on the error parameters). ``closed_form_estimates`` evaluates 000's closed forms
without a solver: the linear inversion and the series inversion of the quadratic equations (eq 3.7, with the 1/2)
    dp1 = K^+ dx,   dp2 = K^+ (dx - 1/2 dp1' L dp1),
with K^+ the inverse (4 poses, square and regular) or pseudo-inverse (more poses) on the identifiable columns.

The 24 DH errors are not all identifiable from pose data on every arm: a prismatic joint's line position and
parallel axes' offsets cannot be told apart (measured: rank 21 of 24 on the Stanford arm, 22 on a UR5). The
evaluation then solves for a base set (problems.identifiability) and keeps the rest at nominal; the rank and the
condition number of the stacked K are reported.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import casadi as ca
import numpy as np

from kinecal.models import transforms as tf
from kinecal.models.common import BoundedCache, fingerprint, frozen_array
from kinecal.models.expansion import Expansion, structure_parameter_names
from .identifiability import identifiability
from .measurements import DataError, Rows
from .open_chain_ls import OpenChainOptions, open_chain_ls, residual_names, weights
from .problem import LeastSquaresProblem
from .registry import register, register_example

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


def _chain_key(chain) -> tuple:
    """A chain by value: its structure and its nominal parameters (the expansion point p0)."""
    return chain.fingerprint, np.asarray(chain.params.nominal, float).tobytes()


_EXPANSIONS = BoundedCache(16)
_RESIDUALS = BoundedCache(32)


def expansion_of(chain, names) -> Expansion:
    """The Expansion of `chain` in the parameters `names` (cached by the chain's structure and nominal values:
    it evaluates K and L at the chain's nominal parameters)."""
    return _EXPANSIONS.get_or_build((*_chain_key(chain), tuple(names)), lambda: Expansion(chain, names))


def truncated_residual(chain, names, order: int) -> ca.Function:
    """Per-row (x, q, y, w) -> w (Kc dp [+ 1/2 dp' Lc dp] - dx), dp = x - p0 on `names` (p0 the chain's nominal,
    built in), dx the Cartesian error of the measured pose y (12: position, R by columns) against T(q, p0)."""
    return _RESIDUALS.get_or_build((*_chain_key(chain), tuple(names), order),
                                   lambda: _truncated_residual(chain, names, order))


def _truncated_residual(chain, names, order):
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
    return ca.Function("residual", [x, q, y, w], [(model - dx) * w], ["x", "q", "y", "w"], ["r"])


@dataclass(frozen=True, kw_only=True)
class PerturbationProblem(LeastSquaresProblem):
    """The error parameters from the six Cartesian errors at each pose (module docstring). expansion: 1, 2 or
    'exact' (the residual model); error_names: the parameters estimated; nominal: the ideal robot p0 the errors are
    measured from (every parameter, the expansion point of the truncated models)."""

    expansion: object
    error_names: tuple
    nominal: np.ndarray

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "error_names", tuple(self.error_names))
        object.__setattr__(self, "nominal", frozen_array(self.nominal))

    def answer(self, solution) -> np.ndarray:
        """dp = p - p0 on error_names [m or rad] (0 for those the solve kept fixed)."""
        idx = [self.index(n) for n in self.error_names]
        return np.asarray(solution.x, float)[idx] - self.nominal[idx]


@register("perturbation_evaluation")
def perturbation_evaluation(chain, rows: Rows, options: PerturbationOptions | None = None) -> PerturbationProblem:
    """000 section 3: the error parameters from six Cartesian errors per pose (linear, quadratic or exact model).

    rows: pose measurements; options: the error parameters (default the structure's), the expansion order and
    the weights. The problem's ``answer(solution)`` is dp = p - p0 on the error parameters (module docstring)."""
    opts = options or PerturbationOptions()
    order = _expansion(opts.expansion)
    if rows.kind != "pose":
        raise DataError(f"perturbation_evaluation needs pose measurements (six Cartesian errors), got '{rows.kind}'")
    names = error_names(chain, opts.errors)
    base = open_chain_ls(chain, rows, OpenChainOptions(free=tuple(names), sigma_pos_m=opts.sigma_pos_m,
                                                       sigma_rot_rad=opts.sigma_rot_rad))
    stated = {f.name: getattr(base, f.name) for f in fields(base)}
    stated.update(name="perturbation_evaluation", info={**base.info, "expansion": order})
    if order != "exact":
        # p0 and the error columns are built into the truncated residual: they are part of its structure
        stated.update(residual=truncated_residual(chain, names, order),
                      residual_names=residual_names("pose", chain.markers),
                      fingerprint=f"perturbation_evaluation:{fingerprint(*_chain_key(chain), tuple(names))}:{order}")
    return PerturbationProblem(**stated, expansion=order, error_names=tuple(names), nominal=chain.params.nominal)


@register_example("perturbation_evaluation")
def _example():
    """UR5, DH model, 8 noise-free poses of a robot with 0.1 mm / 0.1 mrad DH errors: the linear model (the
    quadratic one's residual takes half a minute to compile)."""
    from kinecal.models import load_robot

    from . import simulate

    chain = load_robot("ur5", model="dh")
    rng = np.random.default_rng(0)
    Q = simulate.random_configurations(chain, 8, rng)
    truth = simulate.perturbed_parameters(chain, 1e-4, 1e-4, rng, structure_parameter_names(chain))
    return perturbation_evaluation(chain, simulate.measure(chain, Q, truth, "pose"), PerturbationOptions(expansion=1))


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


CLOSED_FORMS = ("linear", "series")


def closed_form_estimates(chain, rows: Rows, options: PerturbationOptions | None = None, methods=CLOSED_FORMS,
                          identifiable=None) -> dict:
    """000's closed-form error estimates: {'names', 'identifiable', 'conditioning', 'conditioning_all',
    method: dp (m,) ...} with linear: dp = K^+ dx and series (eq 3.7): dp = K^+ (dx - 1/2 dp1' L dp1), on the
    weighted stacked K, L, dx. Only the identifiable columns (a base set, or ``identifiable``) are estimated; the
    others stay 0. The iterative estimates (Gauss-Newton on the quadratic or the exact residual) solve
    ``perturbation_evaluation`` problems."""
    opts = options or PerturbationOptions()
    for m in methods:
        if m not in CLOSED_FORMS:
            raise PerturbationError(f"closed_form_estimates: method '{m}', expected one of {', '.join(CLOSED_FORMS)}")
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
    """The base set of error parameters the estimates determine at configurations Q (N x n), same weighting."""
    opts = options or PerturbationOptions()
    names = error_names(chain, opts.errors)
    K, _ = expansion_of(chain, names).stacked(Q)
    w = np.tile(np.concatenate([np.full(3, 1 / opts.sigma_pos_m), np.full(3, 1 / opts.sigma_rot_rad)]), len(K) // 6)
    return identifiability(K * w[:, None], names).identifiable


def replace_sigmas(opts: PerturbationOptions) -> OpenChainOptions:
    return OpenChainOptions(sigma_pos_m=opts.sigma_pos_m, sigma_rot_rad=opts.sigma_rot_rad)
