"""The report's four-touch root solve of the orientation-fixture problem (002 section 2.5, eq 80-81), a method.

    sol = solve(fixture_problem, FourTouchRoot())        # fixture_problem from problems.single_point_fixture
    est = fixture_problem.answer(sol)                    # X, sT_o (as the report forms it), touch residual rms

Exactly four touches of four different fixture points, read as SEED-NOTES reads eq 80-81: with S'_k the points in
the fixture's canonical frame F (origin S_a, x towards S_b, xy plane through S_c; F = I for the report's fixture),
q_i(X) = wT_s,i^-1 X the pointer in the sensor frame at touch i, p = q_a, n = unit(q_b - p),
o = unit(q_c - p - X'_c n), the three equations in X

    f(X) = q_d - p - X'_d n - Y'_d o - Z'_d (n x o) = 0

are solved with MINPACK hybrd (scipy.optimize.root(method='hybr')) from X = 0 (the report) with at most `max_fev`
function evaluations (the report's "iterated 1000 times"); when it does not converge the last estimate is kept, as
the report did. Then sT_o = [n, o, n x o, p] F^-1, only approximately orthonormal (as in the report): it travels in
``Solution.extra['sT_o']``; ``Solution.x`` holds X and that sT_o in the problem's chart (rotation projected on
SO(3)). extra also holds 'converged', 'nfev', 'residual_norm' (|f(X)| [length unit]) and 'message'.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from kinecal.problems.single_point import FixtureError, canonical_frame, rigid_inverse

from .methods import MethodError
from .solution import Solution


@dataclass(frozen=True)
class FourTouchRoot:
    """The report's exactly determined four-touch solve (module docstring). max_fev: function evaluations at most;
    X0: start of X [length unit] (None: X = 0, the report)."""

    max_fev: int = 1000
    X0: tuple | None = None

    def run(self, problem) -> Solution:
        from scipy.optimize import root

        for attr in ("wT_s", "point_index", "points", "chart"):
            if not hasattr(problem, attr):
                raise MethodError(f"FourTouchRoot solves a single_point_fixture problem (its touches wT_s, "
                                  f"point_index, points); '{problem.name}' is a {type(problem).__name__}")
        T, k, S = np.asarray(problem.wT_s, float), np.asarray(problem.point_index, int), np.asarray(problem.points)
        if len(T) != 4 or len(set(k.tolist())) != 4:
            raise FixtureError(f"the four-touch solve needs exactly four touches of four different fixture points, "
                               f"got {len(T)} touch(es) of point(s) {', '.join(f'S{v}' for v in k)}")
        F, (a, b, c) = canonical_frame(S, k.tolist())
        d = [v for v in k.tolist() if v not in (a, b, c)][0]
        Sp = (rigid_inverse(F) @ np.column_stack([S, np.ones(len(S))]).T).T[:, :3]
        touch = {int(v): i for i, v in enumerate(k)}
        Tinv = [rigid_inverse(T[touch[v]]) for v in (a, b, c, d)]
        Xc, (X3, Y3, Z3) = Sp[c][0], Sp[d]

        def frame(X):
            q = [Ti[:3, :3] @ X + Ti[:3, 3] for Ti in Tinv]  # the pointer in the sensor frame at each touch
            p = q[0]
            n = (q[1] - p) / np.linalg.norm(q[1] - p)
            o = q[2] - p - Xc * n
            o = o / np.linalg.norm(o)
            return p, n, o

        def fun(X):
            q3 = Tinv[3][:3, :3] @ X + Tinv[3][:3, 3]
            p, n, o = frame(X)
            return q3 - p - X3 * n - Y3 * o - Z3 * np.cross(n, o)

        start = np.zeros(3) if self.X0 is None else np.asarray(self.X0, float)
        t0 = time.perf_counter()
        sol = root(fun, start, method="hybr", options={"maxfev": int(self.max_fev)})
        solve_s = time.perf_counter() - t0
        X = np.asarray(sol.x, float)
        p, n, o = frame(X)
        sTF = np.eye(4)
        sTF[:3, 0], sTF[:3, 1], sTF[:3, 2], sTF[:3, 3] = n, o, np.cross(n, o), p
        sT_o = sTF @ rigid_inverse(F)
        finite = bool(np.all(np.isfinite(sT_o)))
        x = problem.chart(X, sT_o) if finite else np.concatenate([X, np.full(6, np.nan)])
        converged = bool(sol.success)
        resid = float(np.linalg.norm(fun(X)))
        err = problem.touch_errors(X, sT_o) / problem.sigma
        x0 = np.array(problem.x0, float)
        x0[:3] = start
        return Solution(problem=problem.name, method="four-touch-root", names=problem.x_names, units=problem.units,
                        x=x, x0=x0, free=np.ones(len(x), bool), success=converged and finite,
                        status=str(sol.message), iterations=int(sol.nfev), build_s=0.0, solve_s=solve_s,
                        objective=float(0.5 * np.sum(err ** 2)), n_rows=len(T),
                        extra={"sT_o": sT_o, "converged": converged, "nfev": int(sol.nfev), "residual_norm": resid,
                               "message": str(sol.message)})
