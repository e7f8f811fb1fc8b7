"""General NLPs: Ipopt on an NlpSpec that gives ``f(x, p)`` and ``g(x, p)`` as CasADi Functions.

    min_x f(x, p)  s.t.  lbg <= g(x, p) <= ubg,  lbx <= x <= ubx,  x_fixed = x0_fixed

Built once per (spec functions, free set); ``solve(spec)`` re-solves for new data ``p``, starts or bounds.
Multipliers come back by constraint name (``spec.g_names``), e.g. ``loop1[3]``.
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np

from .result import Result

IPOPT_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

DEFAULT_OPTIONS = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-10,
                   "ipopt.max_iter": 500}


class NlpSolver:
    """Ipopt for an NlpSpec with f (and optionally g). Options: ``expand`` (SX-expand the graph: fast evaluation,
    use it when the graph is small), ``hessian`` ('exact' or 'limited-memory'), extra Ipopt options."""

    def __init__(self, spec, expand: bool = True, hessian: str = "exact", ipopt_options: dict | None = None):
        if spec.f is None:
            raise ValueError(f"{spec.problem}: the NlpSpec has no objective function f(x, p)")
        self.f, self.g = spec.f, spec.g
        self.expand, self.hessian = expand, hessian
        self.options = {**DEFAULT_OPTIONS, **(ipopt_options or {})}
        if hessian != "exact":
            self.options["ipopt.hessian_approximation"] = hessian
        self._built: dict = {}
        self.build_s = 0.0

    def _build(self, spec, free):
        key = tuple(np.flatnonzero(free))
        if key in self._built:
            return self._built[key]
        t0 = time.perf_counter()
        n = len(spec.x0)
        np_ = 0 if spec.p is None else int(np.size(spec.p))
        xf = ca.MX.sym("x", int(free.sum()))
        pp = ca.MX.sym("p", np_ + n - int(free.sum()))  # data, then the fixed parameters' values
        parts, kf = [], 0
        fixed_idx = np_
        for i in range(n):
            if free[i]:
                parts.append(xf[kf])
                kf += 1
            else:
                parts.append(pp[fixed_idx])
                fixed_idx += 1
        x = ca.vertcat(*parts)
        data = pp[:np_] if np_ else ca.MX(0, 1)
        nlp = {"x": xf, "p": pp, "f": self.f(x, data)}
        if self.g is not None:
            nlp["g"] = self.g(x, data)
        opts = dict(self.options)
        opts["expand"] = self.expand
        S = ca.nlpsol(f"kc_{spec.problem}", "ipopt", nlp, opts)
        self.build_s += time.perf_counter() - t0
        self._built[key] = S
        return S

    def solve(self, spec) -> Result:
        free = np.asarray(spec.free, bool)
        S = self._build(spec, free)
        x0 = np.asarray(spec.x0, float)
        p = np.concatenate([np.ravel(spec.p) if spec.p is not None else np.zeros(0), x0[~free]])
        lbx = np.full(len(x0), -np.inf) if spec.lbx is None else np.asarray(spec.lbx, float)
        ubx = np.full(len(x0), np.inf) if spec.ubx is None else np.asarray(spec.ubx, float)
        args = dict(x0=x0[free], p=p, lbx=lbx[free], ubx=ubx[free])
        if self.g is not None:
            args.update(lbg=spec.lbg, ubg=spec.ubg)
        t0 = time.perf_counter()
        sol = S(**args)
        solve_s = time.perf_counter() - t0
        st = S.stats()
        x = x0.copy()
        x[free] = np.asarray(sol["x"]).ravel()
        status = st["return_status"]
        ok = status in IPOPT_OK and np.all(np.isfinite(x))
        viol, mult = 0.0, {}
        if self.g is not None:
            gv = np.asarray(sol["g"]).ravel()
            lbg, ubg = np.broadcast_to(spec.lbg, gv.shape), np.broadcast_to(spec.ubg, gv.shape)
            viol = float(np.max(np.concatenate([[0.0], lbg - gv, gv - ubg])))
            lam = np.asarray(sol["lam_g"]).ravel()
            names = spec.g_names or tuple(f"g[{i}]" for i in range(len(gv)))
            mult = {n: float(v) for n, v in zip(names, lam)}
        return Result(problem=spec.problem, solver="ipopt", names=tuple(spec.x_names), units=tuple(spec.units),
                      x=x, x0=x0, free=free, success=bool(ok), status=status, iterations=int(st["iter_count"]),
                      build_s=self.build_s, solve_s=solve_s, objective=float(sol["f"]),
                      constraint_violation=viol, multipliers=mult, n_rows=spec.n_rows)
