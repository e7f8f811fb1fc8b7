"""open_chain_ls: least-squares calibration of a serial chain from pose, position or partial measurements.

Per measured row (joints q, measured pose T_m or marker positions P_m), with weights w = 1/sd per component:

    pose:      r = w * [ p(q, x) - p_m ;  log(R_m' R(q, x)) ]          (metres, radians)
    position:  r = w * [ P_k(q, x) - P_k,m ]  for each marker k         (metres)

objective 0.5 sum |r|^2 + 0.5 sum ((x - x_prior) / sd_prior)^2. Weights come from standard deviations
(``sigma_pos_m``, ``sigma_rot_rad``) or from a normalising length l as in 002 eq 28 (position divided by l).
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from kinecal.models import transforms as tf
from kinecal.models.common import BoundedCache
from .loss import Loss
from .measurements import Rows
from .problem import LeastSquaresProblem
from .registry import register, register_example


@dataclass(frozen=True)
class OpenChainOptions:
    free: tuple | str | None = None  # names or globs to free (default: every parameter)
    fix: tuple | str | None = None  # names or globs to fix
    sigma_pos_m: float | tuple = 1e-3  # measurement sd of a position component [m] (or one per x, y, z)
    sigma_rot_rad: float | tuple = 1e-3  # ... of a rotation component [rad] (or one per axis of the measured frame)
    length_m: float | None = None  # normalising length l (002 eq 28): overrides the two sigmas' ratio
    prior_sd_m: float | None = None  # Gaussian prior on the structure's length parameters [m]
    prior_sd_rad: float | None = None  # and on its angle parameters [rad]
    prior_frames: bool = False  # also put the prior on base/tool blocks (default: frames free)
    x0: dict | None = None  # initial values by name (e.g. registered base and tool frames)
    loss: Loss = Loss("l2")  # robust loss on each row's residual norm (problems.loss)
    # errors in variables (problems.errors_in_variables): sd of the joint readings [rad], one value, one per joint or
    # {joint: sd}; None = exact joints (ordinary least squares). eiv_steps: 0 first-order elimination, k > 0 iterated
    joint_noise_rad: float | tuple | dict | None = None
    eiv_steps: int = 0


_RESIDUAL_CACHE = BoundedCache(32)


def residual_function(chain, kind: str) -> ca.Function:
    """The per-row residual Function (x, q, y, w) -> r, built once per chain structure and measurement kind."""
    key = (chain.fingerprint, kind)
    hit = _RESIDUAL_CACHE.get(key)
    if hit is not None:
        return hit
    n, npar, K = chain.n_inputs, len(chain.params), len(chain.markers)
    x = ca.SX.sym("x", npar)
    q = ca.SX.sym("q", n)
    if kind == "pose":
        y = ca.SX.sym("y", 12)
        w = ca.SX.sym("w", 6)
        T = chain.symbolic_fk(q, x)
        Tm = ca.vertcat(ca.horzcat(ca.reshape(y[3:12], 3, 3), y[0:3]), ca.DM([[0, 0, 0, 1]]))
        r = tf.pose_error(Tm, T) * w
    else:
        y = ca.SX.sym("y", 3 * K)
        w = ca.SX.sym("w", 3 * K)
        pts = [chain.symbolic_fk(q, x, m)[:3, 3] for m in chain.markers]
        r = (ca.vertcat(*pts) - y) * w
    f = ca.Function("residual", [x, q, y, w], [r], ["x", "q", "y", "w"], ["r"])
    return _RESIDUAL_CACHE.put(key, f)


_PREDICTION_CACHE = BoundedCache(32)


def prediction_function(chain) -> ca.Function:
    """The model's value of one pose row, (x, q) -> y = (p [m], R column-major): the y with zero residual."""
    hit = _PREDICTION_CACHE.get(chain.fingerprint)
    if hit is not None:
        return hit
    x, q = ca.SX.sym("x", len(chain.params)), ca.SX.sym("q", chain.n_inputs)
    T = chain.symbolic_fk(q, x)
    f = ca.Function("prediction", [x, q], [ca.vertcat(T[:3, 3], ca.reshape(T[:3, :3], 9, 1))], ["x", "q"], ["y"])
    return _PREDICTION_CACHE.put(chain.fingerprint, f)


def partial_rotation(rows: Rows) -> bool:
    """Some row measures some but not all components of the rotation (e.g. --measure x,y,z,rz).

    Then the rank test must not read the Jacobian at the data: d log(R_m' R) = Jr^-1(e) J_model mixes the
    unmeasured error components e into the measured ones, so a rotation the data cannot see at all (the measured
    frame turned about an unmeasured axis: noise-free data are fitted exactly along it) gets a small, noise-like
    column, passes the test, and the solver wanders along a flat curved valley. With the whole rotation (or none)
    measured, Jr^-1(e) is invertible per row and the null space at the data is the model's: nothing changes."""
    if rows.kind != "pose":
        return False
    m = np.asarray(rows.mask)[:, 3:] != 0
    return bool(np.any(m.any(axis=1) & ~m.all(axis=1)))


def residual_names(kind, markers):
    if kind == "pose":
        return ("x", "y", "z", "rx", "ry", "rz")
    return tuple(f"{c}{m}" for m in markers for c in "xyz")


_ABSENT_CACHE = BoundedCache(32)


def structurally_absent(chain, kind) -> list[str]:
    """Parameters that the residual does not depend on at all (e.g. tool rotation for position data)."""
    key = (chain.fingerprint, kind)
    hit = _ABSENT_CACHE.get(key)
    if hit is not None:
        return list(hit)
    f = residual_function(chain, kind)
    x = ca.SX.sym("x", len(chain.params))
    r = f(x, ca.SX.sym("q", chain.n_inputs), ca.SX.sym("y", f.size1_in(2)), ca.SX.sym("w", f.size1_in(3)))
    J = ca.jacobian(r, x)
    out = tuple(n for k, n in enumerate(chain.params.names) if J[:, k].nnz() == 0)
    return list(_ABSENT_CACHE.put(key, out))


def weights(rows: Rows, opts: OpenChainOptions) -> np.ndarray:
    if rows.kind == "pose":
        if opts.length_m is not None:
            base = np.array([1, 1, 1, opts.length_m, opts.length_m, opts.length_m]) / opts.length_m
        else:
            base = np.concatenate([1 / np.broadcast_to(np.asarray(opts.sigma_pos_m, float), 3),
                                   1 / np.broadcast_to(np.asarray(opts.sigma_rot_rad, float), 3)])
    else:
        sp = np.broadcast_to(np.asarray(opts.length_m or opts.sigma_pos_m, float), 3)
        base = np.tile(1 / sp, rows.mask.shape[1] // 3)
    return rows.mask * base


def prior_sd_vector(chain, opts: OpenChainOptions) -> np.ndarray | None:
    if opts.prior_sd_m is None and opts.prior_sd_rad is None:
        return None
    sd = np.full(len(chain.params), np.inf)
    frame_blocks = {"base"} | {n.split(".")[0] for n in chain.params.names if n.startswith("tool")}
    for k, p in enumerate(chain.params):
        if p.name.split(".")[0] in frame_blocks and not opts.prior_frames:
            continue
        if p.unit == "m" and opts.prior_sd_m is not None:
            sd[k] = opts.prior_sd_m
        elif p.unit in ("rad", "1") and opts.prior_sd_rad is not None:
            sd[k] = opts.prior_sd_rad
    return sd


@register("open_chain_ls")
def open_chain_ls(chain, rows: Rows, options: OpenChainOptions | None = None) -> LeastSquaresProblem:
    """Least-squares calibration of a serial chain from pose, position or partial measurements."""
    opts = options or OpenChainOptions()
    pv = chain.params.with_free(opts.free, opts.fix)
    absent = set(structurally_absent(chain, rows.kind))
    free = np.array([p.free and p.name not in absent for p in pv])
    x0 = pv.vector(opts.x0)
    sd = prior_sd_vector(chain, opts)
    residual, q, fp, info = residual_function(chain, rows.kind), chain.inputs(rows.q), "", {}
    prediction = prediction_function(chain) if partial_rotation(rows) else None
    if opts.joint_noise_rad is not None:  # the joints are measured too: each row's corrections eliminated
        from . import errors_in_variables as eiv

        residual, q, fp, prediction, info = eiv.statement_parts(chain, rows, opts, prediction)
    return LeastSquaresProblem(
        name="open_chain_ls",
        x_names=tuple(pv.names),
        units=tuple(pv.units),
        x0=x0,
        free=free,
        residual=residual,
        fingerprint=f"open_chain_ls:{chain.fingerprint}:{rows.kind}{fp}",
        q=q, y=rows.y, w=weights(rows, opts),
        residual_names=residual_names(rows.kind, chain.markers),
        prior_mean=None if sd is None else pv.nominal,
        prior_sd=sd,
        loss=opts.loss,
        prediction=prediction,
        info={"kind": rows.kind, "structurally_absent": sorted(absent), "chain": chain.name, "model": chain.model,
              **info},
    )


@register_example("open_chain_ls")
def _example():
    """UR5, placement model, 30 simulated 6D poses (errors ~1 mm / 0.1 deg, noise 0.02 mm / 0.002 deg)."""
    from kinecal.models import load_robot

    from . import simulate

    chain = load_robot("ur5", model="placement")
    rng = np.random.default_rng(0)
    Q = simulate.random_configurations(chain, 30, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    rows = simulate.measure(chain, Q, truth, "pose", 2e-5, np.radians(0.002), rng)
    return open_chain_ls(chain, rows, OpenChainOptions(sigma_pos_m=2e-5, sigma_rot_rad=np.radians(0.002)))
