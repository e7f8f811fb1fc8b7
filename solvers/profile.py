"""Profile-likelihood searches over a problem's noise scale (the problem states the likelihood, this module searches).

``estimate_joint_noise_scale``: the errors-in-variables problem (problems.errors_in_variables) states s = c s0 by
``with_scale`` and -2 log L(x; c) by ``profile_nll``; the search here finds the c maximising the profile
likelihood max_x L(x; c), re-fitting x at each c with a solver method (problems know nothing of solvers).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class ScaleEstimate(NamedTuple):
    """c: the factor; x: the fit at c; table: {c: -2 log L} of every point tried (sorted by c); at_bound: None, or
    'lower' / 'upper' when the search stopped within its tolerance of that bound (the bound decided, not the data)."""

    c: float
    x: np.ndarray
    table: dict
    at_bound: str | None


def estimate_joint_noise_scale(problem, method=None, bounds=(1e-3, 1e3), xatol=0.01) -> ScaleEstimate:
    """The joint-noise factor c (s = c s0, s0 the problem's joint sds [rad]; all s0 = 0 is refused) maximising the
    profile likelihood of an EIV open_chain_ls problem: a bounded Brent search on log10 c, each point re-fitted by
    ``solve(with_scale(problem, c), method)`` warm-started from the last point's x (default method: Gauss-Newton
    without the identifiability check: fix the problem's free set first). The sensor noise (the weights) is taken as
    known: a caller that estimates it too alternates this with its sensor-level estimate."""
    from scipy.optimize import minimize_scalar

    from kinecal.problems.errors_in_variables import JointNoiseError, profile_nll, with_scale

    from .methods import GaussNewton
    from .solve import solve

    method = method or GaussNewton(check=False, stats=False)
    s0 = np.asarray(problem.info["joint_noise_rad"], float)
    if not np.any(s0 > 0):
        raise JointNoiseError("estimating the joint noise needs a positive starting sd on some joint")
    table = {}
    start = [np.array(problem.x0, float)]

    def f(logc):
        c = 10.0 ** logc
        p = with_scale(problem, c).with_x0(start[0])
        x = np.asarray(solve(p, method).x, float)
        start[0] = x
        v = profile_nll(p, x)
        table[c] = (v, x)
        return v

    lo, hi = np.log10(bounds[0]), np.log10(bounds[1])
    res = minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": xatol})
    c = 10.0 ** res.x
    if c not in table:
        f(res.x)
    at_bound = "lower" if res.x - lo <= 3 * xatol else "upper" if hi - res.x <= 3 * xatol else None
    return ScaleEstimate(float(c), table[c][1], {k: v[0] for k, v in sorted(table.items())}, at_bound)


class NoiseScales(NamedTuple):
    """a: the sensor-noise factor (every sensor sd times a); c: the joint-noise factor (s = c s0); x: the fit at
    (a, c); table: {(a, c): -2 log L} of every point tried; at_bound: {'sensor' or 'joints': 'lower' / 'upper'} for
    the factors that ended within the search tolerance of a bound (the bound decided, not the data)."""

    a: float
    c: float
    x: np.ndarray
    table: dict
    at_bound: dict


def estimate_noise_scales(problem, method=None, a_bounds=(1e-3, 2.0), c_bounds=(1e-3, 1e3), xatol=0.003,
                          maxiter=200) -> NoiseScales:
    """Sensor and joint noise together: (a, c) maximising the profile likelihood max_x L(x; a, c) of an EIV
    open_chain_ls problem whose weights are the sensor levels w0 (sd 1 / w0, scaled by a) and whose joint sds are
    s0 (scaled by c). -2 log L = problems.errors_in_variables.marginal_nll (sum |r|^2 + log det M + log det Sigma_y):
    the sensor levels cannot be taken from residuals first (they hold the joints' share: the joint factor comes out
    low). A Nelder-Mead search on (log10 a, log10 c) from (0, 0), clipped to the bounds, each point re-fitted by
    ``solve(problem at (a, c), method)`` warm-started from the last point's x. The ratios between sensor levels
    (position / per rotation axis) and between joints stay those of the problem."""
    from scipy.optimize import minimize

    from kinecal.problems.errors_in_variables import JointNoiseError, marginal_nll, with_scale, with_sensor_scale

    from .methods import GaussNewton
    from .solve import solve

    method = method or GaussNewton(check=False, stats=False)
    s0 = np.asarray(problem.info["joint_noise_rad"], float)
    if not np.any(s0 > 0):
        raise JointNoiseError("estimating the joint noise needs a positive starting sd on some joint")
    lo = np.log10([a_bounds[0], c_bounds[0]])
    hi = np.log10([a_bounds[1], c_bounds[1]])
    table, fits = {}, {}
    start = [np.array(problem.x0, float)]

    def at(v):
        v = np.clip(v, lo, hi)
        key = (float(10.0 ** v[0]), float(10.0 ** v[1]))
        if key not in table:
            p = with_sensor_scale(with_scale(problem, key[1]), key[0]).with_x0(start[0])
            x = np.asarray(solve(p, method).x, float)
            start[0] = x
            table[key], fits[key] = marginal_nll(p, x), x
        return key

    def f(v):
        key = at(v)
        return table[key] + 1e3 * float(np.sum(np.maximum(lo - v, 0) + np.maximum(v - hi, 0)))  # back inside

    res = minimize(f, np.zeros(2), method="Nelder-Mead",
                   options={"xatol": xatol, "fatol": 1e-4, "maxiter": maxiter, "initial_simplex":
                            np.array([[0.0, 0.0], [-0.5, 0.0], [0.0, 0.5]])})
    key = at(res.x)
    v = np.log10(key)
    at_bound = {}
    for k, name in enumerate(("sensor", "joints")):
        if v[k] - lo[k] <= 3 * xatol:
            at_bound[name] = "lower"
        elif hi[k] - v[k] <= 3 * xatol:
            at_bound[name] = "upper"
    return NoiseScales(key[0], key[1], fits[key], dict(sorted(table.items())), at_bound)
