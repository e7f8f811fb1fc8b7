"""sensor_check: has a joint sensor moved since a reference calibration? (002 section 1.4.4)

The model. The reference calibration's chain, its structure's parameters s held at the reference estimates s_ref,
with the linear joint model of models.joint_models on every joint (003 eq 1):

    theta_j = scale_j q_j + offset_j          (q_j: the sensor's reading; nominal scale 1, offset 0)

so that the reference model is scale = 1, offset = 0. Estimated from the new rows (residuals, weights w = 1/sd from
the reference's noise levels: exactly as open_chain_ls): the frames (base.*, tool*.*: the tracker or the marker may
have been moved since) and the tested changes d = offset_j [rad or m] and scale_j - 1 [1] of the joints asked,
starting from the reference (frames registered in closed form on the new rows, at the reference's structure).

The test of one model (``model_tests`` for any estimate x: a solve, or one Gauss-Newton step from the reference,
``linearised_fit``; ``problem.answer(solution)`` at a solution). Linearised at x, with J_c the weighted
Jacobian of the estimated parameters (m measured components, rank p) and J_s that of the reference's estimated
structural parameters, whose covariance Sigma_s is the reference's (its covariance.csv):

    H = J_c' J_c,   A = H^-1 J_c' J_s,   V = H^-1 + A Sigma_s A'       Cov(c_hat) = k^2 V

The first term is the new rows' noise, the second the reference's own estimation error, which the new rows see as
a systematic residual (the linearised equivalent of the prior s ~ N(s_ref, Sigma_s), whose dense covariance a
diagonal prior cannot hold). k^2 is the new session's noise variance relative to the reference's levels; it is
estimated from the check's own residuals r, with the part of the reference's error that the check cannot absorb
taken out of its expectation:

    s^2 = |r|^2 / (nu + tr((I - P_c) J_s Sigma_s J_s')),   nu = m - p,   P_c the projection on J_c's columns
    t_j = d_j / (s sqrt(V_jj))   ~ Student t with nu dof when the sensor has not moved (exact for a linear model
                                   with Gaussian noise and Sigma_s = 0; with few rows the t law, not the normal one,
                                   is what keeps the false-alarm rate at its nominal value)

Why the check's own residuals and not the reference's noise estimate alone: the new session may be noisier (another
day, another set-up) and the reference's estimate is itself a median-based, capped number; the t law pays for the
few degrees of freedom honestly. The reference's levels still set the relative weights of position and rotation.

Which changes (``isolate``): all changes at once cannot be told apart with a few rows (the offsets of parallel
joints turn the tool alike: on the UR10's 8 rows each one's sd is 0.2 deg together, 0.07 deg alone), so the
check selects the changes that explain the rows, forward, with Holm's thresholds over the family of F testable
changes (joints x {offset, scale}): step k tests every remaining change added to the frames and the k - 1 already
selected (two-sided p of its t), selects the one of smallest p if p <= alpha / (F - k + 1), else stops. The
probability of naming any joint when none moved is at most alpha (Bonferroni at step 1). A change that the new
rows cannot tell from a frame (the first joint's offset against base.rz, the last one's against the tool frame)
is reported as not testable and left out of the family. Intervals, from the final model (frames + the selected
changes): d_j -+ t_{nu, (1 + level) / 2} s sqrt(V_jj), per change.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import casadi as ca
import numpy as np

from kinecal.models.common import BoundedCache, frozen_array
from .measurements import DataError, Rows
from .open_chain_ls import OpenChainOptions, open_chain_ls
from .problem import LeastSquaresProblem
from .registry import register, register_example

KINDS = ("offset", "scale")
MIN_DOF = 3  # residual degrees of freedom below which the noise scale (and so every test) is meaningless


@dataclass(frozen=True)
class SensorCheckData:
    """The new rows and what the check takes from the reference calibration.

    reference: {parameter name: estimate} of the reference chain (every parameter; frames included);
    covariance_names / covariance: the reference's covariance of its estimated parameters (None: taken as exact);
    sigma_pos_m, sigma_rot_rad: the reference's noise levels (they set the weights; rotation one per axis or one);
    joint_noise_rad: the reference's joint-reading sds [rad] per joint when it was calibrated with errors in variables
    (the check's fits are then EIV too: problems.errors_in_variables), None for exact joints."""

    rows: Rows
    reference: dict
    sigma_pos_m: float
    sigma_rot_rad: float | tuple = 1.0
    covariance_names: tuple = ()
    covariance: np.ndarray | None = None
    joint_noise_rad: tuple | None = None


@dataclass(frozen=True)
class SensorCheckOptions:
    """joints: the joints to test (None: every joint); test: which changes ('offset', 'scale'); alpha: family-wise
    false-alarm rate of the Holm procedure; level: of the per-change intervals; frames: 'refit' (the tracker or the
    marker may have moved: the first and last joints' offsets are then not testable) or 'reference' (same set-up:
    held at the reference's estimates, their uncertainty propagated like the structure's; every change testable)."""

    joints: tuple | None = None
    test: tuple = KINDS
    alpha: float = 0.01
    level: float = 0.95
    frames: str = "refit"  # 'refit': base and tool frames estimated again; 'reference': held at the reference's


@dataclass(frozen=True)
class ChangeTest:
    """One tested change: parameter '<joint>.offset' [rad or m] or '<joint>.scale' (change = scale - 1)."""

    parameter: str
    joint: str
    kind: str
    unit: str
    change: float
    std: float
    t: float
    p: float
    p_holm: float  # selected changes: Holm-adjusted (monotone over the steps); screen: Bonferroni F p
    moved: bool
    interval: tuple


@dataclass(frozen=True)
class CheckAnswer:
    """tests: ChangeTest of each selected change in the final model (frames + the selected changes); screen: the
    step-1 test of every testable change alone; steps: the selection's steps ({parameter, p, threshold,
    selected}); untestable: {parameter: the frames it is confounded with}; moved: the joints with a change found;
    nu, scale: the final model's residual dof and s (noise relative to the reference's levels); its estimate x."""

    tests: tuple
    screen: tuple
    steps: tuple
    untestable: dict
    nu: int
    scale: float
    alpha: float
    level: float
    x: np.ndarray = field(repr=False)

    @property
    def moved(self) -> list[str]:
        out = []
        for t in self.tests:
            if t.moved and t.joint not in out:
                out.append(t.joint)
        return out

    def test(self, parameter: str) -> ChangeTest:
        """The final model's test of a selected change, else its step-1 test alone."""
        for t in self.tests + self.screen:
            if t.parameter == parameter:
                return t
        raise KeyError(f"no tested change named '{parameter}'")


@dataclass(frozen=True, kw_only=True)
class SensorCheckProblem(LeastSquaresProblem):
    """open_chain_ls of the check model (module docstring) with what the test needs: the tested parameters, the
    reference's structural covariance over ``s_names``, alpha and the interval level."""

    tested: tuple = ()
    s_names: tuple = ()
    s_cov: np.ndarray | None = None
    alpha: float = 0.01
    level: float = 0.95
    joint_of: tuple = ()  # the joint of each tested parameter
    # 't' (default, module docstring); the naive tests that the study fault_isolation compares it with: 'z' (the
    # reference's noise levels taken as exact, s = 1, normal law), 'z-residual' (s from the residuals as for t, but
    # the normal law: blind to the few dof)
    statistic: str = "t"

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "s_cov", frozen_array(self.s_cov))
        object.__setattr__(self, "tested", tuple(self.tested))
        object.__setattr__(self, "s_names", tuple(self.s_names))
        if self.s_cov is not None and len(self.s_names):  # L with L L' = Sigma_s, once (eigh: Sigma_s may be singular)
            ev, Q = np.linalg.eigh(self.s_cov)
            object.__setattr__(self, "_s_sqrt", Q * np.sqrt(np.clip(ev, 0, None)))

    def answer(self, solution):
        """The final model's tests at a solution of this problem with the free set of that model (every selected
        change free; studies.check runs the selection with ``isolate`` and a solve per candidate)."""
        r, J = weighted_residual_and_jacobian(self, solution.x)
        tests, nu, s = model_tests(self, solution.x, r, J, solution.free)
        return tests, nu, s


_JAC_CACHE = BoundedCache(16)


def weighted_residual_and_jacobian(problem: LeastSquaresProblem, x):
    """(r (m_all,), J (m_all x n)) of the problem's weighted residual at x, stacked over rows (numeric)."""
    key = (problem.fingerprint, problem.n_rows)
    F = _JAC_CACHE.get(key)
    if F is None:
        f = problem.residual
        xs = ca.SX.sym("x", f.size1_in(0))
        qs, ys, ws = (ca.SX.sym(nm, f.size1_in(k)) for k, nm in ((1, "q"), (2, "y"), (3, "w")))
        r = f(xs, qs, ys, ws)
        F = _JAC_CACHE.put(key, ca.Function("rj", [xs, qs, ys, ws], [r, ca.jacobian(r, xs)]).map(problem.n_rows))
    N, nr = problem.w.shape
    R, Jm = F(np.asarray(x, float), problem.q.T, problem.y.T, problem.w.T)
    R = np.asarray(R).T.reshape(-1)  # row-major: row i's components together
    Jm = np.asarray(Jm)  # nr x (N n): the rows' Jacobians side by side
    n = len(problem.x0)
    J = Jm.reshape(nr, N, n).transpose(1, 0, 2).reshape(N * nr, n)
    return R, J


def holm(p, alpha):
    """(reject mask, Holm-adjusted p-values) of the step-down procedure: sort p, reject p_(i) <= alpha / (F - i + 1)
    until the first that is not."""
    p = np.asarray(p, float)
    F = len(p)
    order = np.argsort(p, kind="stable")
    adj = np.empty(F)
    running = 0.0
    for i, k in enumerate(order):
        running = max(running, min(1.0, (F - i) * p[k]))
        adj[k] = running
    return adj <= alpha, adj


def model_tests(problem: SensorCheckProblem, x, r, J, free):
    """({tested parameter in `free`: (change, sd, t, p)}, nu, s) of the model whose estimated parameters are `free`,
    at estimate x with weighted residual r and Jacobian J (every parameter's column) there (module docstring).
    Pure linear algebra: the solve and one Gauss-Newton step from the reference get the same statistics."""
    from scipy import special  # (scipy.stats costs seconds to import; the two laws are one call each here)

    free = np.asarray(free, bool)
    names = problem.x_names
    mask = np.asarray(problem.w, float).reshape(-1) != 0
    r, J = np.asarray(r, float)[mask], np.asarray(J, float)[mask]
    Jc = J[:, free]
    U, S, Vt = np.linalg.svd(Jc, full_matrices=False)
    p = int(np.sum(S > S[0] * 1e-10)) if len(S) else 0
    U, S, Vt = U[:, :p], S[:p], Vt[:p]
    Hinv = (Vt.T / S ** 2) @ Vt
    nu = int(len(r) - p)
    if nu < 1:
        raise DataError(f"no residual degrees of freedom left ({len(r)} measured components, {p} estimated "
                        f"parameters): measure more rows or test fewer changes")
    V, extra = Hinv, 0.0
    if problem.s_cov is not None and len(problem.s_names):
        Js = J[:, [names.index(n) for n in problem.s_names]]
        A = Hinv @ (Jc.T @ Js)
        V = Hinv + A @ problem.s_cov @ A.T
        B = Js @ problem._s_sqrt  # Js L with L L' = Sigma_s
        extra = float(np.sum((B - U @ (U.T @ B)) ** 2))
    s = 1.0 if problem.statistic == "z" else float(np.sqrt(np.sum(r ** 2) / (nu + extra)))
    def tail2(t):  # two-sided tail probability of |t| under the test's law
        return 2 * (special.stdtr(nu, -abs(t)) if problem.statistic == "t" else special.ndtr(-abs(t)))

    free_idx = list(np.flatnonzero(free))
    out = {}
    for name in problem.tested:
        k = names.index(name)
        if not free[k]:
            continue
        j = free_idx.index(k)
        change = float(x[k] - (1.0 if name.endswith(".scale") else 0.0))
        sd = s * float(np.sqrt(max(V[j, j], 0.0)))
        t = change / sd if sd > 0 else np.inf
        out[name] = (change, sd, float(t), float(tail2(t)))
    return out, nu, s


def untestable_changes(problem: SensorCheckProblem, J, tol: float = 1e-8) -> dict:
    """{tested parameter: the frame parameters it is confounded with} for the changes that the rows cannot tell
    from a frame (rank of [J_frames, J_c] below its column count, relative tolerance `tol` on the scaled columns)."""
    names = problem.x_names
    mask = np.asarray(problem.w, float).reshape(-1) != 0
    J = np.asarray(J, float)[mask]
    fr = [k for k, n in enumerate(names) if problem.free[k] and n not in problem.tested]
    out = {}
    for name in problem.tested:
        k = names.index(name)
        M = J[:, fr + [k]]
        M = M / np.maximum(np.linalg.norm(M, axis=0), 1e-300)
        Sv = np.linalg.svd(M, compute_uv=False)
        if Sv[-1] <= tol * Sv[0]:
            Ff = M[:, :-1]
            coef, *_ = np.linalg.lstsq(Ff, M[:, -1], rcond=None)
            top = np.argsort(-np.abs(coef))[:3]
            out[name] = tuple(names[fr[i]] for i in top if abs(coef[i]) > 1e-6)
    return out


def isolate(problem: SensorCheckProblem, fit, J0) -> CheckAnswer:
    """Which changes explain the rows: forward selection with Holm's thresholds (module docstring).

    fit(free mask) -> (x, r, J): the estimate of the model with those parameters free, its weighted residual and
    Jacobian (a solve, or a Gauss-Newton step); J0: the Jacobian at the start, for the rank test. Step k (k = 1, 2, ..)
    fits, for every candidate change c not yet selected, the frames + the selected changes + c, and tests c (t
    with that model's residual dof); the candidate with the smallest p is selected when p <= alpha / (F - k + 1),
    F the number of testable changes, else the selection stops. With no sensor moved, the chance of selecting
    any is at most alpha (Bonferroni at step 1). The answer's tests are those of the final model (frames + the
    selected changes: estimates, sd, intervals); ``screen`` the step-1 test of every candidate alone."""
    from scipy import special

    untestable = untestable_changes(problem, J0)
    cand = [n for n in problem.tested if n not in untestable]
    base = np.asarray(problem.free, bool) & ~np.isin(problem.x_names, problem.tested)
    F = len(cand)
    chosen, steps, screen = [], [], {}
    final = None
    while len(chosen) < F:
        best = None
        for c in cand:
            if c in chosen:
                continue
            free = base | np.isin(problem.x_names, chosen + [c])
            x, r, J = fit(free)
            tests, nu, s = model_tests(problem, x, r, J, free)
            p = tests[c][3]
            if not chosen:
                screen[c] = (*tests[c], nu, s)
            if best is None or p < best[1]:
                best = (c, p, (x, r, J, free))
        threshold = problem.alpha / (F - len(chosen))
        steps.append({"parameter": best[0], "p": best[1], "threshold": threshold, "selected": best[1] <= threshold})
        if best[1] > threshold:
            break
        chosen.append(best[0])
        final = best[2]
    if final is None:
        free = base
        x, r, J = fit(free)
    else:
        x, r, J, free = final
    tests, nu, s = model_tests(problem, x, r, J, free)
    tq = float(special.stdtrit(nu, 0.5 + problem.level / 2))
    joint_of = dict(zip(problem.tested, problem.joint_of))
    unit = dict(zip(problem.x_names, problem.units))

    def record(n, change, sd, t, p, moved):
        return ChangeTest(parameter=n, joint=joint_of[n], kind=n.rsplit(".", 1)[1], unit=unit[n], change=change,
                          std=sd, t=t, p=p, p_holm=holm_selected[chosen.index(n)],
                          moved=moved, interval=(change - tq * sd, change + tq * sd))

    # Holm-adjusted p of the k-th selected change: the running maximum of (F - i + 1) p_i over the steps up to k
    holm_selected = np.minimum(1.0, np.maximum.accumulate(
        [steps[i]["p"] * (F - i) for i in range(len(chosen))])) if chosen else []
    final_tests = tuple(record(n, *tests[n], True) for n in chosen)
    tq1 = {c: float(special.stdtrit(v[4], 0.5 + problem.level / 2)) for c, v in screen.items()}
    screen_tests = tuple(ChangeTest(parameter=c, joint=joint_of[c], kind=c.rsplit(".", 1)[1], unit=unit[c],
                                    change=v[0], std=v[1], t=v[2], p=v[3], p_holm=min(1.0, F * v[3]),
                                    moved=c in chosen, interval=(v[0] - tq1[c] * v[1], v[0] + tq1[c] * v[1]))
                         for c, v in screen.items())
    return CheckAnswer(tests=final_tests, screen=screen_tests, steps=tuple(steps), untestable=untestable, nu=nu,
                       scale=s, alpha=problem.alpha, level=problem.level, x=np.asarray(x, float).copy())


def linearised_fit(problem: SensorCheckProblem, x0=None):
    """fit(free) for ``isolate``: one Gauss-Newton step from x0 (default the problem's start, i.e. the reference
    with the frames registered) with the residual r0 and Jacobian J0 there; exact for a model linear in the
    estimated parameters, and the changes of a sensor slip are (theta = scale q + offset), the frames nearly so.
    Returns (fit, J0)."""
    x0 = np.asarray(problem.x0 if x0 is None else x0, float)
    r0, J0 = weighted_residual_and_jacobian(problem, x0)

    def fit(free):
        Jc = J0[:, free]
        step, *_ = np.linalg.lstsq(Jc, -r0, rcond=None)
        x = x0.copy()
        x[free] += step
        return x, r0 + Jc @ step, J0

    return fit, J0


_CHAIN_CACHE = BoundedCache(8)


def check_chain(chain):
    """The reference chain with the linear joint model on every joint (offset and scale per joint); built once
    per chain structure and frames' nominal values (a Monte Carlo states thousands of checks of one chain)."""
    if chain.joint_models:
        raise DataError("the reference chain already has joint models; the check adds its own on every joint")
    key = (chain.fingerprint, tuple(chain.params.nominal))
    hit = _CHAIN_CACHE.get(key)
    if hit is not None:
        return hit
    return _CHAIN_CACHE.put(key, chain.with_joint_models({j: "linear" for j in chain.joint_names}))


def frame_names(chain) -> list[str]:
    return [n for n in chain.params.names if n.split(".")[0] == "base" or n.startswith("tool")]


@register("sensor_check")
def sensor_check(chain, data: SensorCheckData, options: SensorCheckOptions | None = None) -> SensorCheckProblem:
    """Has a joint sensor moved since a reference calibration? Offsets and scales + frames on new rows (see module)."""
    from .frames import register_frames

    opts = options or SensorCheckOptions()
    bad = [t for t in opts.test if t not in KINDS]
    if bad or not opts.test:
        raise DataError(f"test: '{','.join(bad) or '(nothing)'}' is not a list of {', '.join(KINDS)}")
    if opts.frames not in ("refit", "reference"):
        raise DataError(f"frames: '{opts.frames}' is not one of refit, reference")
    if not 0 < opts.alpha < 1 or not 0 < opts.level < 1:
        raise DataError(f"alpha ({opts.alpha}) and level ({opts.level}) must lie strictly between 0 and 1")
    # a joint named twice is tested once (F counts distinct changes: a repeat would tighten every threshold)
    joints = chain.joint_names if opts.joints is None else tuple(dict.fromkeys(opts.joints))
    unknown = [j for j in joints if j not in chain.joint_names]
    if unknown or not joints:
        raise DataError(f"joints: {', '.join(unknown) or '(none)'} not a joint of the reference chain "
                        f"({', '.join(chain.joint_names)})")
    cc = check_chain(chain)
    ref = dict(data.reference)
    missing = [n for n in chain.params.names if n not in ref]
    if missing:
        raise DataError(f"the reference has no value for {len(missing)} parameter(s) of the chain, e.g. "
                        f"{', '.join(missing[:5])}")
    x_ref = cc.params.vector(ref)  # joint-model parameters at nominal: the reference model
    frames = frame_names(cc)
    x0 = dict(zip(cc.params.names, x_ref))
    refit = opts.frames == "refit"
    if refit:
        x0.update(register_frames(cc, data.rows, p=x_ref))  # the tracker or the marker may have moved
    tested = tuple(f"{j}.{k}" for j in joints for k in KINDS if k in opts.test)
    free = (tuple(frames) if refit else ()) + tested
    base = open_chain_ls(cc, data.rows, OpenChainOptions(free=free, sigma_pos_m=data.sigma_pos_m,
                                                         sigma_rot_rad=data.sigma_rot_rad, x0=x0,
                                                         joint_noise_rad=data.joint_noise_rad))
    n_free = int(np.count_nonzero(base.free))
    m = int(np.count_nonzero(base.w))
    if m - n_free < MIN_DOF:
        per_row = max(1, m // max(1, base.n_rows))
        need = int(np.ceil((n_free + MIN_DOF) / per_row))
        raise DataError(f"{base.n_rows} rows give {m} measured components for {n_free} parameters "
                        f"({n_free - len(tested)} "
                        f"of the frames, {len(tested)} tested changes) and {MIN_DOF} residual degrees of freedom: "
                        f"at least {need} rows are needed, or test fewer changes (joints, offsets only)")
    s_names, s_cov = (), None
    if data.covariance is not None and len(data.covariance_names):
        free_names = set(np.asarray(base.x_names)[base.free])
        keep = [k for k, n in enumerate(data.covariance_names) if n in cc.params.names and n not in free_names]
        s_names = tuple(data.covariance_names[k] for k in keep)
        C = np.asarray(data.covariance, float)
        s_cov = C[np.ix_(keep, keep)]
    kw = {f.name: getattr(base, f.name) for f in fields(base) if f.init}
    kw.update(name="sensor_check", info={**dict(base.info), "frames": frames, "frames_mode": opts.frames})
    return SensorCheckProblem(**kw, tested=tested, s_names=s_names, s_cov=s_cov, alpha=opts.alpha,
                              level=opts.level, joint_of=tuple(n.rsplit(".", 1)[0] for n in tested))


@register_example("sensor_check")
def _example():
    """UR5 (placement model), reference = nominal with a small covariance, 12 simulated 6D rows whose elbow sensor
    reads 0.05 deg more than the joint's position (noise 0.02 mm / 0.002 deg)."""
    from kinecal.models import load_robot

    from . import simulate

    chain = load_robot("ur5", model="placement")
    rng = np.random.default_rng(0)
    Q = simulate.random_configurations(chain, 12, rng)
    truth = chain.params.nominal
    Qtrue = Q.copy()
    Qtrue[:, chain.joint_names.index("elbow_joint")] -= np.radians(0.05)  # reading = position + 0.05 deg
    rows = simulate.measure(chain, Qtrue, truth, "pose", 2e-5, np.radians(0.002), rng)
    rows = Rows(Q, rows.y, rows.kind, rows.mask, rows.index)
    ref = dict(zip(chain.params.names, truth))
    return sensor_check(chain, SensorCheckData(rows, ref, 2e-5, np.radians(0.002)))
