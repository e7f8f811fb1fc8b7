"""Target-wise inverse compensation: the inverse_compensation NLP solved for each target of a problem, in turn.

    problem = inverse_compensation(chain, CompensationData(p_real, Q))
    sol = solve(problem, TargetwiseCompensation(trajectory=True, smooth=1.0))
    comp = problem.answer(sol)                      # problems.inverse_compensation.Compensation

For each target i (one built Ipopt solver for all of them, re-solved with p = target i):
  1. the problem's own formulation (default the constraint form e(q) = 0, closest to the command) from
     x0 = q_cmd,i, or in a trajectory from the previous solution shifted by the command's increment,
     x0 = q_{i-1} + (q_cmd,i - q_cmd,i-1), with the smoothness term w_s |q - q_{i-1}|^2 (w_s = ``smooth``);
  2. the target is reachable when that solve succeeds with |e_exact(q)| <= reach_tol [m, rad] (exact kinematics;
     for the series/Taylor orders the solve's success alone);
  3. otherwise the least-squares form from the same start: reachable when it drives |e_exact| within reach_tol,
     else reported unreachable with the closest pose found.
Joint limits are hard (Ipopt's bound relaxation off) and Ipopt's tol is 1e-12 unless ``ipopt_options`` say so.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinecal.problems.inverse_compensation import REACH_TOL, InverseCompensationProblem, inverse_compensation

from .methods import Ipopt, MethodError
from .solution import Solution

# joint limits are hard: no bound relaxation (Ipopt relaxes by 1e-8 by default)
DEFAULT_IPOPT_OPTIONS = {"ipopt.tol": 1e-12, "ipopt.bound_relax_factor": 0.0}


@dataclass(frozen=True)
class TargetwiseCompensation:
    """Solve an InverseCompensationProblem target by target (module docstring). trajectory: warm start from the
    previous target's solution and add the smoothness term of weight ``smooth``; reach_tol [m, rad]; ipopt_options:
    extra Ipopt options (over tol 1e-12 and no bound relaxation).

    The Solution's x is the N x n compensated joints stacked row by row (names 'joint[i]'); its ``extra`` holds per
    target: 'reachable', 'status' (Ipopt's, of the solve kept), 'iterations', 'fallback' (the least-squares form
    was solved); ``constraint_violation`` is the largest |e| component over the targets (e of the chosen order),
    ``objective`` the sum of the targets' objectives."""

    trajectory: bool = False
    smooth: float = 0.0
    reach_tol: float = REACH_TOL
    ipopt_options: object = None

    def run(self, problem) -> Solution:
        if not isinstance(problem, InverseCompensationProblem):
            raise MethodError(f"TargetwiseCompensation solves inverse_compensation problems, not "
                              f"'{getattr(problem, 'name', type(problem).__name__)}'")
        ipopt = Ipopt(ipopt_options={**DEFAULT_IPOPT_OPTIONS, **dict(self.ipopt_options or {})})
        exact_order = problem.order == "exact"
        constraint_form = problem.options.formulation == "constraint"
        ls_problem = None
        Q = problem.q_cmd
        N, n = Q.shape
        out_q = np.zeros((N, n))
        reachable, fallback = np.zeros(N, bool), np.zeros(N, bool)
        status, iterations = [], np.zeros(N, int)
        success, objective, violation, solve_s = True, 0.0, 0.0, 0.0
        build_s = {}  # per built structure (fingerprint): its build time, counted once
        w_smooth = self.smooth if self.trajectory else 0.0
        prev = None
        for i in range(N):
            q_prev = Q[i] if prev is None else prev
            x0 = Q[i] if (prev is None or not self.trajectory) else prev + (Q[i] - Q[i - 1])
            def attempt(form):
                """Solve target i in `form`; reachable when it succeeds with the exact residual within reach_tol
                (order 'exact': exact kinematics)."""
                nonlocal solve_s
                row = form.for_target(i, x0=x0, q_prev=q_prev, smooth=w_smooth)
                sol = ipopt.run(row)
                build_s.setdefault(row.fingerprint, sol.build_s)
                solve_s += sol.solve_s
                ok = sol.success and (not exact_order
                                      or np.linalg.norm(problem.exact_error(i, sol.x)) <= self.reach_tol)
                return row, sol, ok

            ok = False
            if constraint_form:
                row, sol, ok = attempt(problem)
            if not ok:
                if ls_problem is None:
                    ls_problem = problem.least_squares_form()
                row, sol, ok = attempt(ls_problem)
                fallback[i] = constraint_form
            out_q[i], reachable[i] = sol.x, bool(ok)
            status.append(sol.status)
            iterations[i] = sol.iterations
            success &= bool(sol.success)
            objective += float(sol.objective)
            violation = max(violation, float(np.max(np.abs(np.asarray(problem.residual(sol.x, row.p))))))
            prev = sol.x
        return Solution(
            problem=problem.name, method="targetwise-compensation",
            names=tuple(f"{nm}[{i}]" for i in range(N) for nm in problem.x_names), units=problem.units * N,
            x=out_q.ravel(), x0=Q.ravel(), free=np.tile(problem.free, N), success=success,
            status=status[0] if len(set(status)) == 1 else "mixed (per target: extra['status'])",
            iterations=int(iterations.sum()), build_s=float(sum(build_s.values())), solve_s=solve_s,
            objective=objective, constraint_violation=violation, n_rows=N,
            extra={"reachable": reachable, "status": tuple(status), "iterations": iterations, "fallback": fallback})


def compensate(chain, data, options=None, trajectory: bool = False, smooth: float = 0.0,
               reach_tol: float = REACH_TOL, ipopt_options: dict | None = None):
    """inverse_compensation(chain, data, options) solved target by target: its Compensation (a shorthand of
    ``problem.answer(solve(problem, TargetwiseCompensation(...)))``)."""
    problem = inverse_compensation(chain, data, options)
    method = TargetwiseCompensation(trajectory=trajectory, smooth=smooth, reach_tol=reach_tol,
                                    ipopt_options=ipopt_options)
    return problem.answer(method.run(problem))
