"""Methods are objects: how a problem is solved, chosen apart from what it states.

    IpoptGaussNewton()   least squares: Ipopt over the free parameters with the Gauss-Newton Hessian J'J, the
                         default for a LeastSquaresProblem (f, J'r, J'J from one chunked pass over the rows)
    ScipyLM()            least squares: scipy ``least_squares(method='lm')`` on the same compiled residuals
    GaussNewton()        least squares: a plain Levenberg-damped Gauss-Newton loop (the reference)
    Ipopt()              a general NlpProblem (exact or limited-memory Hessian: the problem's hint unless given),
                         the default for an NlpProblem; on a LeastSquaresProblem it solves 0.5 sum |r|^2 + prior
                         with the exact Hessian (the graph then grows with the rows: for comparisons)

Each is a frozen dataclass of its options; ``kinecal.solvers.solve(problem, method, **options)`` runs it. Built
solvers are kept in bounded caches keyed by the problem's fingerprint (its residual or f/g structure), so a solve
of new data of the same shape reuses them. The least-squares methods honour the problem's robust ``loss`` by
reweighting (solvers.robust): the rounds run Gauss-Newton, the final solve the chosen method.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import casadi as ca
import numpy as np

from kinecal.models.common import BoundedCache

from .least_squares import LeastSquaresBackend
from .nlp import NlpBackend

_LS_BACKENDS = BoundedCache(16)
_NLP_BACKENDS = BoundedCache(64)
_AS_NLP = BoundedCache(8)  # least-squares problems written as NLPs: f per (residual, rows)


class MethodError(ValueError):
    """A method that does not fit the problem (shape, option)."""


def _items(d):
    return tuple(sorted((d or {}).items()))


def least_squares_backend(problem, chunk: int = 512, compile: bool = True) -> LeastSquaresBackend:
    """The built back end of a least-squares problem's residual (from the cache when one of this structure was
    built before)."""
    key = (problem.fingerprint, int(chunk), bool(compile))
    be = _LS_BACKENDS.get(key)
    if be is None or not _same_functions((be.evaluator.residual,), (problem.residual,)):
        be = _LS_BACKENDS.put(key, LeastSquaresBackend(problem, compile=compile, chunk=chunk))
    return be


def _same_functions(built, given) -> bool:
    """The Functions a cached back end was built for are the problem's: the same objects (the usual case, from the
    builders' caches), or equal serialised forms. A fingerprint carried over by dataclasses.replace() with another
    residual or objective must never reuse the old build."""
    return all(a is b or (a is not None and b is not None and a.serialize() == b.serialize())
               for a, b in zip(built, given))


def clear_caches():
    """Forget every built solver (tests; a worker that changes task)."""
    _LS_BACKENDS.clear()
    _NLP_BACKENDS.clear()


@dataclass(frozen=True)
class _LeastSquaresMethod:
    """Options shared by the least-squares methods. check: identifiability first (what the data cannot determine
    is fixed unless a prior covers it); stats: residual statistics and covariance (off in inner loops);
    rank_tol: relative rank tolerance; preference: glob order of the base-parameter choice; robust_*: the
    reweighting of a robust loss (omega0: row weights to start from)."""

    backend: ClassVar[str] = "ipopt"
    check: bool = True
    stats: bool = True
    rank_tol: float = 1e-8
    preference: tuple | None = None
    ipopt_options: object = None  # dict of extra Ipopt options (ipopt-gn)
    chunk: int = 512
    compile: bool = True
    robust_tol: float = 1e-3
    robust_rounds: int = 30
    omega0: object = None
    fix_unprior: bool = False  # with a prior: fix (with a notice) an unidentifiable parameter it does not cover

    def run(self, problem):
        from kinecal.problems.problem import LeastSquaresProblem

        from .robust import solve_robust

        if not isinstance(problem, LeastSquaresProblem):
            raise MethodError(f"{type(self).__name__} solves least-squares problems; '{problem.name}' is a general "
                              f"NLP (use Ipopt())")
        be = least_squares_backend(problem, self.chunk, self.compile)
        kw = dict(check=self.check, tol=self.rank_tol, preference=self.preference, stats=self.stats,
                  fix_unprior=self.fix_unprior)
        if self.ipopt_options:
            kw["ipopt_options"] = dict(self.ipopt_options)
        return solve_robust(be, problem, self.backend, max_rounds=self.robust_rounds, change_tol=self.robust_tol,
                            omega0=self.omega0, **kw)


@dataclass(frozen=True)
class IpoptGaussNewton(_LeastSquaresMethod):
    backend: ClassVar[str] = "ipopt"


@dataclass(frozen=True)
class ScipyLM(_LeastSquaresMethod):
    backend: ClassVar[str] = "scipy"


@dataclass(frozen=True)
class GaussNewton(_LeastSquaresMethod):
    backend: ClassVar[str] = "gn"


@dataclass(frozen=True)
class Ipopt:
    """Ipopt on a general NLP. expand / hessian: None takes the problem's hints; ipopt_options: extra options."""

    expand: bool | None = None
    hessian: str | None = None
    ipopt_options: object = None

    def run(self, problem):
        from kinecal.problems.problem import LeastSquaresProblem

        if isinstance(problem, LeastSquaresProblem):
            if problem.loss.kind != "l2":
                raise MethodError(f"Ipopt() with the exact Hessian solves the l2 loss; '{problem.name}' has loss "
                                  f"{problem.loss}: use IpoptGaussNewton()")
            problem = as_nlp(problem)
        expand = problem.expand if self.expand is None else self.expand
        hessian = problem.hessian if self.hessian is None else self.hessian
        free = np.asarray(problem.free, bool)
        key = (problem.fingerprint, free.tobytes(), bool(expand), hessian, _items(self.ipopt_options))
        be = _NLP_BACKENDS.get(key)
        if be is None or not _same_functions((be.f, be.g), (problem.f, problem.g)):
            be = _NLP_BACKENDS.put(key, NlpBackend(problem, free, expand, hessian, dict(self.ipopt_options or {})))
        return be.solve(problem, free, "ipopt" if hessian == "exact" else "ipopt-lbfgs")


def as_nlp(problem):
    """A least-squares problem as a general NLP: f(x, p) = 0.5 sum_rows |r|^2 + 0.5 |(x - mu) / sd|^2 with the rows
    and the prior in p (the residual mapped over the N rows: the graph grows with N)."""
    from kinecal.problems.problem import NlpProblem

    r = problem.residual
    N = problem.n_rows
    nx, nq, ny, nw = (r.size1_in(i) for i in range(4))
    fingerprint = f"as_nlp:{problem.fingerprint}:{N}"
    f = _AS_NLP.get_or_build(fingerprint, lambda: _sum_of_squares(r, N))
    prec_v, mu_v = problem.prior_precision()
    data = np.concatenate([problem.q.ravel(), problem.y.ravel(), problem.w.ravel(), mu_v, prec_v])  # rows = columns
    return NlpProblem(name=problem.name, x_names=problem.x_names, units=problem.units, x0=problem.x0,
                      free=problem.free, lbx=problem.lbx, ubx=problem.ubx, f=f, p=data, expand=False,
                      fingerprint=fingerprint, info={"n_rows": N})


def _sum_of_squares(r, N):
    """f(x, p) = 0.5 sum of |r|^2 over N rows + the Gaussian prior, p = [q, y, w of the rows, mean, precision]."""
    nx, nq, ny, nw = (r.size1_in(i) for i in range(4))
    x = ca.MX.sym("x", nx)
    p = ca.MX.sym("p", N * (nq + ny + nw) + 2 * nx)
    o = 0
    blocks = []
    for k in (nq, ny, nw):
        blocks.append(ca.reshape(p[o:o + k * N], k, N))
        o += k * N
    mu, prec = p[o:o + nx], p[o + nx:o + 2 * nx]
    R = r.map(N)(x, *blocks)
    return ca.Function("f", [x, p], [0.5 * ca.sumsqr(R) + 0.5 * ca.sum1(prec * (x - mu) ** 2)])
