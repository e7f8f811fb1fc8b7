"""General NLPs: Ipopt on an NlpProblem that gives ``f(x, p)`` and ``g(x, p)`` as CasADi Functions.

    min_x f(x, p)  s.t.  lbg <= g(x, p) <= ubg,  lbx <= x <= ubx,  x_fixed = x0_fixed

Built once per (problem fingerprint, free set, expand, Hessian, options); re-solved for new data ``p``, starts or
bounds. Multipliers come back by constraint name (``problem.g_names``), e.g. ``loop1[3].x``; the objective at
every Ipopt iteration as ``solution.extra['objective_history']``.
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np

from .solution import Solution

IPOPT_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

DEFAULT_OPTIONS = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-10,
                   "ipopt.max_iter": 500}


class NlpBackend:
    """Ipopt built for one NlpProblem structure and free set. ``expand``: SX-expand the graph (fast evaluation,
    when the graph is small); ``hessian``: 'exact' or 'limited-memory'; extra Ipopt options."""

    def __init__(self, problem, free, expand: bool, hessian: str, ipopt_options: dict | None = None):
        if problem.f is None:
            raise ValueError(f"{problem.name}: the problem has no objective function f(x, p)")
        t0 = time.perf_counter()
        self.fingerprint, self.has_g = problem.fingerprint, problem.g is not None
        self.f, self.g = problem.f, problem.g  # what it was built for (a cache hit checks them)
        opts = {**DEFAULT_OPTIONS, **(ipopt_options or {})}
        if hessian != "exact":
            opts["ipopt.hessian_approximation"] = hessian
        opts["expand"] = bool(expand)
        free = np.asarray(free, bool)
        n = len(problem.x0)
        np_ = 0 if problem.p is None else int(np.size(problem.p))
        xf = ca.MX.sym("x", int(free.sum()))
        pp = ca.MX.sym("p", np_ + n - int(free.sum()))  # data, then the fixed parameters' values
        parts, kf, fixed_idx = [], 0, np_
        for i in range(n):
            if free[i]:
                parts.append(xf[kf])
                kf += 1
            else:
                parts.append(pp[fixed_idx])
                fixed_idx += 1
        x = ca.vertcat(*parts)
        data = pp[:np_] if np_ else ca.MX(0, 1)
        nlp = {"x": xf, "p": pp, "f": problem.f(x, data)}
        if self.has_g:
            nlp["g"] = problem.g(x, data)
        self.S = ca.nlpsol(f"kc_{problem.name}", "ipopt", nlp, opts)
        self.build_s = time.perf_counter() - t0

    def solve(self, problem, free, method_name: str = "ipopt") -> Solution:
        free = np.asarray(free, bool)
        x0 = np.asarray(problem.x0, float)
        p = np.concatenate([np.ravel(problem.p) if problem.p is not None else np.zeros(0), x0[~free]])
        lbx = np.full(len(x0), -np.inf) if problem.lbx is None else problem.lbx
        ubx = np.full(len(x0), np.inf) if problem.ubx is None else problem.ubx
        args = dict(x0=x0[free], p=p, lbx=lbx[free], ubx=ubx[free])
        if self.has_g:
            args.update(lbg=problem.lbg, ubg=problem.ubg)
        t0 = time.perf_counter()
        sol = self.S(**args)
        solve_s = time.perf_counter() - t0
        st = self.S.stats()
        x = x0.copy()
        x[free] = np.asarray(sol["x"]).ravel()
        status = st["return_status"]
        ok = status in IPOPT_OK and np.all(np.isfinite(x))
        viol, mult = 0.0, {}
        if self.has_g:
            gv = np.asarray(sol["g"]).ravel()
            lbg, ubg = np.broadcast_to(problem.lbg, gv.shape), np.broadcast_to(problem.ubg, gv.shape)
            viol = float(np.max(np.concatenate([[0.0], lbg - gv, gv - ubg])))
            lam = np.asarray(sol["lam_g"]).ravel()
            names = problem.g_names or tuple(f"g[{i}]" for i in range(len(gv)))
            mult = {n: float(v) for n, v in zip(names, lam)}
        return Solution(problem=problem.name, method=method_name, names=problem.x_names, units=problem.units,
                        x=x, x0=x0, free=free, success=bool(ok), status=status, iterations=int(st["iter_count"]),
                        build_s=self.build_s, solve_s=solve_s, objective=float(sol["f"]),
                        constraint_violation=viol, multipliers=mult, n_rows=problem.n_rows,
                        extra={"objective_history": tuple(st.get("iterations", {}).get("obj", ()))})
