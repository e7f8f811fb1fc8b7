"""The least-squares back end: Ipopt with a Gauss-Newton Hessian, plus scipy and plain Gauss-Newton references.

``LeastSquaresBackend(problem)`` builds the chunked evaluator once per residual Function (compiled and cached) and
solves any LeastSquaresProblem with the same residual and other data, free sets, priors or starts. Users call
``kinecal.solvers.solve(problem, method)``; the methods (solvers.methods) keep built back ends in a bounded cache
keyed by the residual's fingerprint.

Ipopt sees an NLP over the free parameters whose objective, gradient J'r and Hessian J'J come from one pass over the
data (CasADi Callbacks around the evaluator), so building the NLP costs milliseconds whatever the number of rows.
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np

from .diagnostics import IdentifiabilityError, identifiability
from .evaluator import LeastSquaresEvaluator, one_blas_thread
from .solution import Notice, ParameterNote, Solution

IPOPT_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
IPOPT_STALLED = ("Search_Direction_Becomes_Too_Small", "Maximum_Iterations_Exceeded")  # at the minimum when the GN
# decrement says so (_at_minimum)


class _Problem:
    """f, gradient and GN Hessian over the free parameters, with the Gaussian prior, from the evaluator."""

    def __init__(self, ev: LeastSquaresEvaluator, spec, free, x0=None, prior=None):
        """x0 and prior = (precision, mean) default to the spec's (the lean inner fits pass them, computed once)."""
        self.ev, self.free = ev, np.asarray(free, bool)
        self.x_full = np.array(spec.x0 if x0 is None else x0, float)
        self.prec, self.mu = spec.prior_precision() if prior is None else prior
        self._has_prec = self.prec > 0
        self._diag_prec = np.diag(self.prec)
        self._all_free = bool(self.free.all())
        # integer indices select the same entries as the mask, with less work per call (fgh runs ~10^4 times)
        self._idx = np.flatnonzero(self.free)
        self._ix = None if self._all_free else np.ix_(self._idx, self._idx)

    def full(self, z):
        x = self.x_full.copy()
        x[self._idx] = np.asarray(z, float).ravel()
        return x

    def _prior_f(self, x):
        """0.5 sum_i prec_i (x_i - mu_i)^2 over the parameters with a prior (np.add.reduce: np.sum's pairwise sum
        of a 1-D array, without its dispatch)."""
        d = x - self.mu
        return 0.5 * np.add.reduce(np.where(self._has_prec, self.prec * d * d, 0.0)), d

    def f(self, z):
        """The objective alone (fgh's f, the same bits; a residual-only pass when not cached)."""
        x = self.full(z)
        return self.ev.evaluate_f(x) + self._prior_f(x)[0]

    def trial_f(self, z):
        """f (fgh's bits) at a Gauss-Newton trial point: no J'r, J'J when one chunk holds the rows
        (LeastSquaresEvaluator.trial_f)."""
        x = self.full(z)
        return self.ev.trial_f(x) + self._prior_f(x)[0]

    def fgh(self, z):
        x = self.full(z)
        f, g, H = self.ev.evaluate(x)
        p, d = self._prior_f(x)
        f = f + p
        g = g + self.prec * d
        H = H + self._diag_prec
        if self._all_free:
            return f, g, H
        return f, g[self._idx], H[self._ix]


def _at_minimum(f, g, H, rel=1e-10) -> bool:
    """True when the Gauss-Newton step from here would lower the objective f = sum r^2 / 2 (+ prior) by less than
    rel * f: the decrement g' H^-1 g / 2 (the model's predicted decrease) is that small."""
    try:
        dec = 0.5 * float(g @ np.linalg.lstsq(H, g, rcond=None)[0])
    except np.linalg.LinAlgError:
        return False
    return bool(np.isfinite(dec) and dec <= rel * max(abs(f), 1e-300))


class _Current:
    """The problem a cached Ipopt instance's callbacks evaluate (set before each solve). A Ctrl-C that lands in a
    callback (most of a solve's time) is caught by CasADi as a failed evaluation and would end the solve as failed:
    it is noted here and raised again as KeyboardInterrupt once Ipopt returns."""

    prob: "_Problem | None" = None
    interrupted: bool = False

    def fgh(self, z):
        return self.prob.fgh(z)

    def f(self, z):
        return self.prob.f(z)


def _noting_interrupts(current: _Current):
    """Decorator of a Callback's eval_buffer: a KeyboardInterrupt is noted on `current` before CasADi turns it into a
    failed evaluation."""
    import functools

    def decorate(eval_):
        @functools.wraps(eval_)
        def run(self, *args):
            try:
                return eval_(self, *args)
            except KeyboardInterrupt:
                current.interrupted = True
                raise

        return run

    return decorate


def _in(buf) -> np.ndarray:
    """A Callback's input nonzeros (a memoryview CasADi owns during the call) as a float array of their own."""
    return np.frombuffer(buf, dtype=np.float64).copy()


def _out(buf, shape) -> np.ndarray:
    """A view of a Callback's output nonzeros (column-major) with `shape`, to write into."""
    return np.frombuffer(buf, dtype=np.float64).reshape(shape, order="F")


def _callbacks(prob: _Current, n: int):
    """CasADi Callbacks: f(x) whose Jacobian callback gives the gradient and whose Hessian callback gives J'J. Each
    writes into CasADi's own buffers (eval_buffer: no DM made and converted per call, ~24 calls a solve; the 100-pose
    UR5 solve 4.1 -> 2.5-2.9 ms, the same bits)."""

    class Hess(ca.Callback):
        def __init__(self, name, opts={}):
            ca.Callback.__init__(self)
            self.construct(name, opts)

        def get_n_in(self):
            return 5

        def get_n_out(self):
            return 6

        def get_sparsity_in(self, i):
            return [ca.Sparsity.dense(n, 1), ca.Sparsity(0, 1), ca.Sparsity.dense(1, 1), ca.Sparsity.dense(1, n),
                    ca.Sparsity(1, 0)][i]

        def get_sparsity_out(self, i):
            return [ca.Sparsity.dense(n, n), ca.Sparsity(n, 0), ca.Sparsity(n, 1), ca.Sparsity(0, n),
                    ca.Sparsity(0, 0), ca.Sparsity(0, 1)][i]

        def has_eval_buffer(self):
            return True

        @_noting_interrupts(prob)
        def eval_buffer(self, arg, res):
            _out(res[0], (n, n))[:] = prob.fgh(_in(arg[0]))[2]
            return 0

    class Grad(ca.Callback):
        def __init__(self, name, opts={}):
            ca.Callback.__init__(self)
            self.construct(name, opts)

        def get_n_in(self):
            return 3

        def get_n_out(self):
            return 2

        def get_sparsity_in(self, i):
            return [ca.Sparsity.dense(n, 1), ca.Sparsity(0, 1), ca.Sparsity.dense(1, 1)][i]

        def get_sparsity_out(self, i):
            return [ca.Sparsity.dense(1, n), ca.Sparsity(1, 0)][i]

        def has_eval_buffer(self):
            return True

        @_noting_interrupts(prob)
        def eval_buffer(self, arg, res):
            _out(res[0], (n,))[:] = prob.fgh(_in(arg[0]))[1]
            return 0

        def has_jacobian(self):
            return True

        def get_jacobian(self, name, inames, onames, opts):
            self._h = Hess(name, opts)
            return self._h

    class F(ca.Callback):
        def __init__(self, name, opts={}):
            ca.Callback.__init__(self)
            self.construct(name, opts)

        def get_n_in(self):
            return 2

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return [ca.Sparsity.dense(n, 1), ca.Sparsity(0, 1)][i]

        def get_sparsity_out(self, i):
            return ca.Sparsity.dense(1, 1)

        def has_eval_buffer(self):
            return True

        @_noting_interrupts(prob)
        def eval_buffer(self, arg, res):  # f alone: a line search's trial point needs no Jacobian (most are rejected)
            _out(res[0], (1,))[0] = prob.f(_in(arg[0]))
            return 0

        def has_jacobian(self):
            return True

        def get_jacobian(self, name, inames, onames, opts):
            self._g = Grad(name, opts)
            return self._g

    return F("kc_f")


DEFAULT_IPOPT = {
    "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
    "ipopt.tol": 1e-10, "ipopt.acceptable_tol": 1e-7, "ipopt.acceptable_iter": 2,
    "ipopt.max_iter": 200, "ipopt.hessian_constant": "no",
}


METHOD_NAMES = {"ipopt": "ipopt-gn", "scipy": "scipy-lm", "gn": "gn"}


def _serialised(method):
    """One call at a time per back end: its evaluator's data buffers and its Ipopt instances (whose callbacks read
    the current problem) are shared by every solve of one structure, so two threads (a Dask worker runs several)
    must not interleave; other back ends (other structures) still run in parallel."""
    import functools

    @functools.wraps(method)
    def locked(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)

    return locked


class LeastSquaresBackend:
    """Built once per residual Function; ``solve(problem, backend)`` with backend 'ipopt', 'scipy' or 'gn'.
    Thread-safe: its public methods run one at a time (``_serialised``)."""

    def __init__(self, problem, compile: bool = True, chunk: int = 512):
        t0 = time.perf_counter()
        self.evaluator = LeastSquaresEvaluator(problem.residual, chunk=chunk, compile=compile)
        from kinecal.models.common import BoundedCache

        self._ipopt = BoundedCache(16)  # built Ipopt instances by (free count, options)
        import threading

        self._lock = threading.RLock()
        self.build_s = time.perf_counter() - t0
        self.fingerprint = problem.fingerprint

    # -- identifiability -------------------------------------------------------------------------------
    @_serialised
    def jacobian(self, spec, x=None):
        self._load(spec)
        return self.evaluator.residuals_and_jacobian(spec.x0 if x is None else x)

    @_serialised
    def residuals(self, spec, x=None):
        """Residuals (N x nr) of `spec`'s rows at x (default x0)."""
        self._load(spec)
        return self.evaluator.residuals(spec.x0 if x is None else x)

    @_serialised
    def check_identifiability(self, spec, tol=1e-8, preference=None, fix_unprior=False, prime=False):
        """(free mask to use, Identifiability of the free columns, notices) at the initial guess. With a prior,
        an unidentifiable parameter that the prior does not cover is an error, or with `fix_unprior` fixed at its
        initial value (a notice says which). prime: a solve from x0 follows (LeastSquaresEvaluator.jacobian_r)."""
        from .diagnostics import DEFAULT_PREFERENCE

        self._load(spec)
        J = self._identification_r(spec, prime)  # R of J = QR: same rank and base set, n x n whatever the rows
        free = np.asarray(spec.free, bool)
        names = [n for n, f in zip(spec.x_names, free) if f]
        # at the model's own data, a parameter confounded with another up to a factor (the measured frame's
        # pitch sees rz only through sin(roll)) ties with it: keep the one the data see most, not rounding's pick
        ident = identifiability(J[:, free], names, tol=tol, preference=preference or DEFAULT_PREFERENCE,
                                prefer_stronger=spec.prediction is not None)
        has_prior = spec.has_prior
        warns = []
        m = int(np.count_nonzero(spec.w))
        if not has_prior:
            if m < len(names):
                raise IdentifiabilityError(
                    f"{spec.n_rows} rows give {m} measured components for {len(names)} free parameters: measure "
                    f"more poses, free fewer parameters (--fix) or give a prior (--prior-mm/--prior-deg)")
            if ident.unidentifiable:
                newfree = free.copy()
                for n in ident.unidentifiable:
                    newfree[spec.x_names.index(n)] = False
                notes = _notes(J[:, spec.free], names, ident)
                warns.append(Notice("fixed_unidentifiable",
                                    f"{len(ident.unidentifiable)} parameter(s) not identifiable from these data, fixed "
                                    f"at their initial values: {'; '.join(map(str, notes))}", notes))
                free = newfree
        elif ident.unidentifiable:
            unprior = [n for n in ident.unidentifiable
                       if not np.isfinite(spec.prior_sd[spec.x_names.index(n)])]
            if unprior and not fix_unprior:
                raise IdentifiabilityError(f"not identifiable from these data and without a prior: "
                                           f"{', '.join(unprior)}; fix them (--fix) or widen the prior to them")
            notes = _notes(J[:, spec.free], names, ident)
            fixed = [n for n in notes if n.name in unprior]
            if fixed:
                free = free.copy()
                for n in fixed:
                    free[spec.x_names.index(n.name)] = False
                warns.append(Notice("fixed_unidentifiable",
                                    f"{len(fixed)} parameter(s) without a prior not identifiable from these data, "
                                    f"fixed at their initial values: {'; '.join(map(str, fixed))}", tuple(fixed)))
            held = tuple(n for n in notes if n.name not in unprior)
            if held:
                warns.append(Notice("prior_only", f"{len(held)} parameter(s) set by their prior alone "
                                    f"(the data do not determine them): {'; '.join(map(str, held))}", held))
        return free, ident, warns

    def _identification_r(self, spec, prime=False):
        """R factor of the Jacobian at x0 that the rank test reads: at the measured data, or, when the problem
        states its measurement model, at y = prediction(x0, q), where the residual is zero and J is the model's
        Jacobian (masked by w) whatever the measured values of the unmeasured components."""
        from kinecal.problems.identifiability import identification_point

        x0 = identification_point(spec.x_names, spec.x0)  # drift coefficients at 0: the model's structure
        if spec.prediction is None:  # (the loaded data are the problem's: evaluate's cache may be primed)
            # primed only where the solve starts: with nonzero drift slopes in x0 the rank test reads J elsewhere
            return self.evaluator.jacobian_r(x0, prime=prime and np.array_equal(x0, spec.x0))
        y_model = np.asarray(spec.prediction.map(spec.n_rows)(x0, spec.q.T)).T
        self.evaluator.set_data(spec.q, y_model, spec.w)
        try:
            return self.evaluator.jacobian_r(x0)
        finally:
            self.evaluator.set_data(spec.q, spec.y, spec.w)  # the loaded data are the problem's again

    def _load(self, spec):
        if spec.fingerprint != self.fingerprint:
            raise ValueError("this back end was built for another residual function")
        # a problem's arrays are read-only copies: the same objects are the same data. They are kept referenced
        # (an id alone could be reused by a new array once the old one is freed)
        arrays = (spec.q, spec.y, spec.w)
        loaded = getattr(self, "_loaded", None)
        if loaded is None or any(a is not b for a, b in zip(arrays, loaded)):
            self.evaluator.set_data(*arrays)
            self._loaded = arrays

    # -- lean Gauss-Newton estimate (inner fits) -------------------------------------------------------
    @_serialised
    def gn_estimate(self, spec, w, x0, free, prior):
        """(x, success) of ``solve(spec with weights w and start x0, backend='gn', check=False, stats=False)``
        over the free mask `free`, prior = (precision, mean) as spec.prior_precision() gives them for that start,
        without the problem copy, the Solution and its diagnostics: the same arithmetic, so the same x and
        success bit for bit (the cross-validation's ~10^3 small solves are bounded by that per-solve overhead)."""
        if spec.fingerprint != self.fingerprint:
            raise ValueError("this back end was built for another residual function")
        arrays = (spec.q, spec.y, w)
        loaded = getattr(self, "_loaded", None)
        if loaded is None or any(a is not b for a, b in zip(arrays, loaded)):
            self.evaluator.set_data(*arrays)  # compares by value: new weights only rewrite the weight column
            self._loaded = arrays
        prob = _Problem(self.evaluator, spec, free, x0=x0, prior=prior)
        z0 = prob.x_full[prob.free]
        # one BLAS-thread scope for the whole loop, not one per evaluation (the evaluator's products run on one
        # thread either way)
        with one_blas_thread():
            if not prob.free.any():
                z, ok = z0, True
            else:
                z, _, _, ok = _gauss_newton(prob, z0)
            x = prob.full(z)
            f = prob.trial_f(z)  # (fgh's f: the last trial's pass, or its cache)
        if not np.all(np.isfinite(x)) or not np.isfinite(f):  # as _result (GN never returns an Ipopt status)
            ok = False
        return x, bool(ok)

    # -- solve -------------------------------------------------------------------------------------------
    @_serialised
    def solve(self, spec, backend: str = "ipopt", check: bool = True, tol: float = 1e-8, preference=None,
              stats: bool = True, ipopt_options: dict | None = None, fix_unprior: bool = False) -> Solution:
        """Solve `spec` (same residual Function, any data) with the l2 loss. check: identifiability first (fixing
        what the data cannot determine, unless a prior covers it); stats=False skips the residual statistics and
        covariance (inner loops of cross-validation)."""
        self._load(spec)
        warns: list[str] = []
        free = np.asarray(spec.free, bool)
        ident = None
        if check:
            free, ident, warns = self.check_identifiability(spec, tol=tol, preference=preference,
                                                            fix_unprior=fix_unprior, prime=True)
        prob = _Problem(self.evaluator, spec, free)
        z0 = np.asarray(spec.x0, float)[free]
        t0 = time.perf_counter()
        n = int(free.sum())
        build = 0.0
        if n == 0:
            z, status, iters, ok = z0, "nothing to estimate", 0, True
        elif backend == "ipopt":
            tb = time.perf_counter()
            opts = {**DEFAULT_IPOPT, **(ipopt_options or {})}
            # f is a sum over rows: scaled by 1/rows, Ipopt's tolerances hold per row, and the rounding noise of a
            # sum over 10^4 rows no longer keeps it iterating past the solution
            opts.setdefault("ipopt.obj_scaling_factor", 1.0 / max(1, spec.n_rows))
            # one Ipopt instance per (free count, options), its callbacks pointed at this solve's problem: the
            # cross-validation solves hundreds of problems of a few shapes (an instance keeps no state between
            # solves: no warm start is configured)
            key = (n, tuple(sorted((k, repr(v)) for k, v in opts.items())))
            built = self._ipopt.get(key)
            if built is None:
                current = _Current()
                f = _callbacks(current, n)
                x = ca.MX.sym("x", n)
                p = ca.MX.sym("p", 0, 1)
                nlp = ca.Function("nlp", [x, p], [f(x, p), ca.MX(0, 1)], ["x", "p"], ["f", "g"])
                built = self._ipopt.put(key, (ca.nlpsol("kc_ls", "ipopt", nlp, opts), current, f))
            S, current, _ = built
            current.prob, current.interrupted = prob, False
            build = time.perf_counter() - tb
            t0 = time.perf_counter()
            try:
                sol = S(x0=z0)
            finally:
                current.prob = None  # the instance holds no problem between solves
                if current.interrupted:  # Ctrl-C inside a callback: the user's interrupt, not a failed solve
                    current.interrupted = False
                    raise KeyboardInterrupt
            st = S.stats()
            z, status, iters = np.asarray(sol["x"]).ravel(), st["return_status"], st["iter_count"]
            ok = status in IPOPT_OK
        elif backend == "scipy":
            z, status, iters, ok = _scipy_lm(self, prob, z0)
        elif backend == "gn":
            z, status, iters, ok = _gauss_newton(prob, z0)
        else:
            raise ValueError(f"unknown backend '{backend}'; use ipopt, scipy or gn")
        solve_s = time.perf_counter() - t0
        return self._result(spec, prob, z, free, status, iters, ok, backend, build, solve_s, ident, warns, stats)

    def _result(self, spec, prob, z, free, status, iters, ok, backend, build, solve_s, ident, warns, stats=True):
        x = prob.full(z)
        f, g, H = prob.fgh(z)
        if not np.all(np.isfinite(x)) or not np.isfinite(f):
            ok, status = False, status + " (non-finite estimate)"
        elif not ok and status in IPOPT_STALLED and _at_minimum(f, g, H):
            # Ipopt stalls when its step is below rounding relative to x (lengths of metres, errors of microns) or
            # its gradient tolerance is below the gradient's rounding noise; the Gauss-Newton decrement says whether
            # any decrease is left
            ok, status = True, status + " (at the minimum: Gauss-Newton decrement below 1e-10 of the objective)"
        if not stats:
            return Solution(problem=spec.name, method=METHOD_NAMES[backend], names=spec.x_names, units=spec.units,
                            x=x, x0=spec.x0, free=free, success=bool(ok), status=status,
                            iterations=int(iters), build_s=self.build_s + build, solve_s=solve_s, objective=float(f),
                            rank=ident.rank if ident else int(free.sum()), identifiability=ident,
                            unidentifiable=tuple(ident.unidentifiable) if ident else (), notices=tuple(warns),
                            n_rows=spec.n_rows)
        r = self.evaluator.residuals(x)
        w = spec.w
        m = int(np.count_nonzero(w))
        nfree = int(free.sum())
        has_prior = spec.prior_sd is not None and np.any(prob.prec[free] > 0)
        rss = float(np.sum(r ** 2))
        sigma2 = rss / max(m - nfree, 1)
        cov, std = None, np.full(len(x), np.nan)
        if nfree:
            try:
                Hinv = np.linalg.inv(H)
                cov = Hinv if has_prior else sigma2 * Hinv
                std[free] = np.sqrt(np.clip(np.diag(cov), 0, None))
            except np.linalg.LinAlgError:
                warns = warns + [Notice("singular_hessian", "the Hessian is singular at the solution: no standard "
                                        "errors")]
        comp = {}
        for k, nm in enumerate(spec.residual_names):
            wk = w[:, k] != 0
            comp[nm] = float(np.sqrt(np.mean(r[wk, k] ** 2))) if wk.any() else float("nan")
        unid = ident.unidentifiable if ident is not None else ()
        fixed = tuple(n for n in unid if not free[spec.x_names.index(n)])
        return Solution(problem=spec.name, method=METHOD_NAMES[backend], names=spec.x_names, units=spec.units,
                        x=x, x0=spec.x0, free=free, success=bool(ok), status=status,
                        iterations=int(iters), build_s=self.build_s + build, solve_s=solve_s, objective=float(f),
                        std_errors=std, covariance=cov, sigma2=sigma2, rank=ident.rank if ident else nfree,
                        identifiability=ident, unidentifiable=tuple(unid), fixed_by_diagnostic=fixed,
                        notices=tuple(warns), residual_rms=comp, n_rows=spec.n_rows)


def _notes(J, names, ident, limit=3) -> tuple:
    """A ParameterNote per redundant parameter: unobserved, or confounded with (the largest contributions of) the
    identifiable parameters that absorb it."""
    from .diagnostics import confounded_with

    out = []
    for n in ident.unidentifiable:
        if n in ident.zero_columns:
            out.append(ParameterNote(n, "unobserved"))
            continue
        if n in getattr(ident, "follow_parameter", ()):  # a drift coefficient of an unidentifiable parameter
            out.append(ParameterNote(n, "its_parameter", (n.split("@", 1)[0],)))
            continue
        out.append(ParameterNote(n, "confounded", tuple(confounded_with(J, names, n, ident.identifiable, limit))))
    return tuple(out)


def _gauss_newton(prob, z0, max_iter=100, tol=1e-10):
    """Levenberg-Marquardt-damped Gauss-Newton on (f, g, H): the plain reference loop."""
    z, lam = np.asarray(z0, float).copy(), 1e-6
    # trial points by f alone where the problem offers it (_Problem.trial_f: the gradient and Hessian only at an
    # accepted point that is not the last, the same bits); else by fgh
    trial_f = getattr(prob, "trial_f", None)
    f, g, H = prob.fgh(z)
    for it in range(1, max_iter + 1):
        D = np.diag(np.maximum(H.diagonal(), 1e-12))  # (np.diag of a matrix is its diagonal(), with dispatch)
        while True:
            try:
                step = -np.linalg.solve(H + lam * D, g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            if trial_f is None:
                fn, gn, Hn = prob.fgh(z + step)
            else:
                fn, gn = trial_f(z + step), None
            if fn <= f or lam > 1e12:
                break
            if lam <= 1e-6 and -(g @ step + 0.5 * step @ H @ step) <= tol * max(f, 1e-300):
                # the undamped step's predicted decrease is at rounding level and f rose by rounding: z is the
                # minimum (raising the damping would only make steps that rounding decides, pass after pass)
                return z, "converged", it, True
            lam *= 10
        if not fn <= f:  # NaN included
            return z, "no descent", it, False
        z, lam = z + step, max(lam / 10, 1e-12)
        # converged when the decrease is at rounding level (relative 1e-10; a noise-free fit keeps iterating
        # quadratically until its step is at machine precision)
        conv = abs(f - fn) <= tol * max(f, 1e-300) or np.linalg.norm(step) <= 1e-12 * (1 + np.linalg.norm(z))
        if conv:
            return z, "converged", it, True
        f, g, H = (fn, gn, Hn) if gn is not None else (fn, *prob.fgh(z)[1:])
    return z, "max_iter", max_iter, False


def _scipy_lm(solver, prob, z0):
    """scipy least_squares(method='lm') on the same compiled residuals and Jacobian (prior as extra rows)."""
    from scipy.optimize import least_squares

    ev, fr = solver.evaluator, prob.free
    pr = np.sqrt(prob.prec)[fr]
    mu = prob.mu[fr]

    def fun(z):
        r, _ = ev.residuals_and_jacobian(prob.full(z))
        return np.concatenate([r.ravel(), pr * (z - mu)]) if np.any(pr) else r.ravel()

    def jac(z):
        _, J = ev.residuals_and_jacobian(prob.full(z))
        J = J[:, fr]
        return np.vstack([J, np.diag(pr)]) if np.any(pr) else J

    sol = least_squares(fun, z0, jac=jac, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    return sol.x, sol.message, int(sol.nfev), bool(sol.success)
