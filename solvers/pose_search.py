"""Searches for the pose-design problem (problems/pose_design.py): methods of ``solve(problem, method)``.

    MultiStart(starts=4, rng=0)          the NLP by Ipopt (the problem's hint: limited-memory Hessian) from the
                                         problem's start and starts - 1 random designs; the best criterion value
                                         among the starts that end inside the bounds (and the workspace box)
    GreedySelection(candidates)          N of the candidates, one at a time, each maximising log det(M + J_c'J_c)
    ExchangeSelection(candidates, start) DETMAX (Mitchell 1974, excursions of one) from `start` (indices into the
                                         candidates; default the greedy design)

The selectors use the D criterion (log det of the column-scaled information matrix M) whatever the problem's, on
the problem's context (identifiable columns, fixed column scales); N is the problem's number of poses. Each returns
a Solution whose x is the designed poses (``problem.answer(solution)``: N x n) and whose ``extra`` holds the search's
own outputs: 'indices' of the chosen candidates, or the per-start 'solutions' and 'criterion_values' of MultiStart.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from kinecal.models.common import frozen_array

from .methods import Ipopt, MethodError
from .solution import Solution

# a design needs the criterion to a few digits, not 1e-10: L-BFGS on -log det creeps for hundreds of iterations
POSE_DESIGN_IPOPT = {"ipopt.max_iter": 300, "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4}


def _design_problem(problem, method):
    from kinecal.problems.pose_design import PoseDesignProblem

    if not isinstance(problem, PoseDesignProblem):
        raise MethodError(f"{method} searches pose designs; '{getattr(problem, 'name', problem)}' is not a "
                          f"pose_design problem")
    return problem


def _rng(rng):
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


@dataclass(frozen=True)
class MultiStart:
    """Ipopt on the design NLP from the problem's start, then from starts - 1 random designs within the limits
    (and the box). rng: a seed (every run draws the same starts) or a numpy Generator (consumed: successive runs
    draw new starts). ipopt_options: over POSE_DESIGN_IPOPT. Each start is rank-checked before its solve.

    success: some start ended inside the bounds and the box with a finite criterion (Ipopt's own status of the
    best start is the Solution's status; every start's Solution is in extra['solutions'])."""

    starts: int = 4
    rng: object = 0
    ipopt_options: object = None

    def run(self, problem) -> Solution:
        problem = _design_problem(problem, "MultiStart")
        ctx, N = problem.context, problem.n_poses
        rng = _rng(self.rng)
        inits = [problem.configurations(problem.x0)]
        inits += [ctx.random(N, rng) for _ in range(max(0, self.starts - 1))]
        method = Ipopt(ipopt_options={**POSE_DESIGN_IPOPT, **dict(self.ipopt_options or {})})
        t0 = time.perf_counter()
        sols, values, best, best_f = [], [], None, np.inf
        for Q in inits:
            ctx.check(Q, "start design")
            sol = method.run(problem.with_start(Q))
            sols.append(sol)
            Qs = np.clip(problem.configurations(sol.x), ctx.lower, ctx.upper)  # Ipopt may end a hair outside
            fval = ctx.criterion_value(Qs, problem.criterion)
            values.append(fval)
            if ctx.box is not None and sol.constraint_violation > 1e-6:
                continue  # not inside the workspace box
            if np.isfinite(fval) and fval < best_f:
                best, best_f = (sol, Qs), fval
        elapsed = time.perf_counter() - t0
        extra = {"solutions": tuple(sols), "criterion_values": tuple(values)}
        iterations = sum(s.iterations for s in sols)
        if best is None:
            return replace(sols[0], method="multistart", x=problem.x0, x0=problem.x0, success=False,
                           status=f"no start of the pose-design NLP (N = {N}) ended inside the workspace box with a "
                                  f"finite criterion: statuses {[s.status for s in sols]}",
                           iterations=iterations, solve_s=elapsed, objective=float("inf"), extra=extra)
        sol, Qs = best
        return replace(sol, method="multistart", x=Qs.ravel(), x0=problem.x0, success=True, iterations=iterations,
                       solve_s=elapsed, objective=float(best_f), extra=extra)


def add_gain(Jc, Minv) -> np.ndarray:
    """log det(I + J_c M^-1 J_c') for every candidate c: det(M + J_c'J_c) = det M det(I + J_c M^-1 J_c')."""
    S = np.einsum("cij,jk,clk->cil", Jc, Minv, Jc)
    return np.linalg.slogdet(np.eye(Jc.shape[1]) + S)[1]


def greedy_indices(Jc, N: int, ridge: float = 1e-6) -> np.ndarray:
    """Indices of N distinct candidates (scaled Jacobians Jc: C x rows x m) chosen one at a time, each maximising
    log det(M + J_c'J_c) (with a small ridge while M is singular)."""
    M = ridge * np.eye(Jc.shape[2])
    chosen: list[int] = []
    avail = np.ones(len(Jc), bool)
    for _ in range(N):
        gain = add_gain(Jc, np.linalg.inv(M))
        gain[~avail] = -np.inf
        k = int(np.argmax(gain))
        chosen.append(k)
        avail[k] = False
        M = M + Jc[k].T @ Jc[k]
    return np.array(chosen)


def exchange_indices(Jc, start, max_iter: int = 2000) -> tuple[np.ndarray, int]:
    """DETMAX from the design `start` (indices into Jc): add the candidate that raises log det M most, then drop
    the design pose whose removal lowers it least; stop when the pose dropped is the one just added. log det never
    decreases. Returns (indices, excursions made)."""
    design = list(np.asarray(start, int))
    M = sum(Jc[k].T @ Jc[k] for k in design)
    rows = Jc.shape[1]
    for it in range(max_iter):
        avail = np.ones(len(Jc), bool)
        avail[design] = False
        gain = add_gain(Jc, np.linalg.inv(M))
        gain[~avail] = -np.inf
        add = int(np.argmax(gain))
        M1 = M + Jc[add].T @ Jc[add]
        cand = design + [add]
        Minv1 = np.linalg.inv(M1)
        loss = np.array([np.linalg.slogdet(np.eye(rows) - Jc[k] @ Minv1 @ Jc[k].T)[1]
                         for k in cand])  # log det(M1 - J_k'J_k) - log det M1, <= 0
        drop = int(np.argmax(loss))
        if drop == len(design) or loss[drop] <= loss[-1] + 1e-12:
            return np.array(design), it  # dropping the pose just added is best: no excursion improves the design
        M = M1 - Jc[cand[drop]].T @ Jc[cand[drop]]
        design = cand[:drop] + cand[drop + 1:]
    return np.array(design), max_iter


def _selection(problem, method, C, idx, t0, iterations, status):
    Q = C[idx]
    return Solution(problem=problem.name, method=method, names=problem.x_names, units=problem.units,
                    x=Q.ravel(), x0=problem.x0, free=problem.free, success=True, status=status,
                    iterations=int(iterations), build_s=0.0, solve_s=time.perf_counter() - t0,
                    objective=-problem.context.log_det(Q), extra={"indices": np.asarray(idx, int)})


@dataclass(frozen=True)
class GreedySelection:
    """The problem's N poses chosen one at a time from `candidates` (C x n), each maximising log det M (ridge:
    added to M while it is singular)."""

    candidates: np.ndarray
    ridge: float = 1e-6

    def __post_init__(self):
        object.__setattr__(self, "candidates", frozen_array(self.candidates))

    def run(self, problem) -> Solution:
        problem = _design_problem(problem, "GreedySelection")
        t0 = time.perf_counter()
        C = problem.context.as_configurations(self.candidates)
        Jc = problem.context.candidate_jacobians(C, problem.n_poses)
        idx = greedy_indices(Jc, problem.n_poses, self.ridge)
        return _selection(problem, "greedy", C, idx, t0, problem.n_poses, "selected")


@dataclass(frozen=True)
class ExchangeSelection:
    """DETMAX exchange over `candidates` (C x n) from `start` (the problem's N indices into the candidates;
    None: the greedy design), at most max_iter excursions. The start is rank-checked first."""

    candidates: np.ndarray
    start: object = None
    max_iter: int = 2000
    ridge: float = 1e-6  # of the greedy start

    def __post_init__(self):
        object.__setattr__(self, "candidates", frozen_array(self.candidates))
        if self.start is not None:
            object.__setattr__(self, "start", frozen_array(self.start, int))

    def run(self, problem) -> Solution:
        problem = _design_problem(problem, "ExchangeSelection")
        ctx, N = problem.context, problem.n_poses
        t0 = time.perf_counter()
        C = ctx.as_configurations(self.candidates)
        Jc = ctx.candidate_jacobians(C, N)
        if self.start is None:
            start = greedy_indices(Jc, N, self.ridge)
        else:
            start = self.start
            if len(start) != N or len(set(start.tolist())) != N or start.min() < 0 or start.max() >= len(C):
                raise MethodError(f"ExchangeSelection: start must be {N} distinct indices into the {len(C)} "
                                  f"candidates, got {start.tolist()}")
        ctx.check(C[start], "exchange start")
        idx, excursions = exchange_indices(Jc, start, self.max_iter)
        return _selection(problem, "exchange", C, idx, t0, excursions, f"{excursions} excursion(s)")
