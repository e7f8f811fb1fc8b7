"""Searches for the pose-design problem (problems/pose_design.py): methods of ``solve(problem, method)``.

    MultiStart(starts=4, rng=0)          the NLP by Ipopt (the problem's hint: limited-memory Hessian) from the
                                         problem's start and starts - 1 random designs; the best criterion value
                                         among the starts that end inside the bounds (and the workspace box); with
                                         the context's constraints (collision, visibility), each start's answer is
                                         repaired first (``repair``: its infeasible poses replaced), then improved
                                         by DETMAX over it and a pool of allowed random poses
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
        constrained = ctx.options.constraints is not None
        # the NLP sees at most a smooth approximation of collisions and visibility (problems/cell_nlp.py, loosened where
        # it would forbid allowed poses): the poses the exact check refuses are repaired from this feasible pool
        pool = ctx.random(max(20 * N, 200), rng) if constrained else None
        method = Ipopt(ipopt_options={**POSE_DESIGN_IPOPT, **dict(self.ipopt_options or {})})
        t0 = time.perf_counter()
        sols, values, repaired, best, best_f = [], [], [], None, np.inf
        best_k = None
        for k_start, Q in enumerate(inits):
            ctx.check(Q, "start design")
            sol = method.run(problem.with_start(Q))
            sols.append(sol)
            Qs = np.clip(problem.configurations(sol.x), ctx.lower, ctx.upper)  # Ipopt may end a hair outside
            if constrained:
                Qs, k = repair_and_polish(ctx, Qs, Q, pool)
                repaired.append(k)
            fval = ctx.criterion_value(Qs, problem.criterion)
            values.append(fval)
            if ctx.box is not None and not constrained and sol.constraint_violation > 1e-6:
                continue  # not inside the workspace box (a repaired design is inside by construction)
            if np.isfinite(fval) and fval < best_f:
                best, best_f, best_k = (sol, Qs), fval, k_start
        elapsed = time.perf_counter() - t0
        extra = {"solutions": tuple(sols), "criterion_values": tuple(values)}
        if constrained:
            extra["repaired"] = tuple(repaired)  # per start: its NLP answer's poses the exact check refused
            extra["best_start"] = best_k
        iterations = sum(s.iterations for s in sols)
        if best is None:
            return replace(sols[0], method="multistart", x=problem.x0, x0=problem.x0, success=False,
                           status=f"no start of the pose-design NLP (N = {N}) ended inside the workspace box with a "
                                  f"finite criterion: statuses {[s.status for s in sols]}",
                           iterations=iterations, solve_s=elapsed, objective=float("inf"), extra=extra)
        sol, Qs = best
        return replace(sol, method="multistart", x=Qs.ravel(), x0=problem.x0, success=True, iterations=iterations,
                       solve_s=elapsed, objective=float(best_f), extra=extra)


def repair_and_polish(ctx, Q, start, pool):
    """(``repair``'s design, polished by DETMAX over it and the pool rows the repair did not copy; how many poses
    were repaired). The replacements were chosen one at a time: the exchange improves them together. The pool rows
    already in the design are left out of the exchange's candidates, so no pose is chosen twice."""
    Qs, k = repair(ctx, Q, start, pool)
    if not k:
        return Qs, 0
    pool = np.asarray(pool, float)
    in_design = (np.abs(pool[:, None, :] - Qs[None, :, :]).max(axis=2) == 0).any(axis=1)  # copied rows: exact
    C = np.vstack([Qs, pool[~in_design]])
    idx, _ = exchange_indices(ctx.scaled(C), np.arange(len(Qs)))
    return C[idx], k


def repair(ctx, Q, start, pool, steps: int = 12, ridge: float = 1e-9):
    """(Q with every pose the context does not allow replaced, how many were replaced).

    Pose i of the NLP's answer Q that collides (or is not visible, or is outside the box) is replaced by the better,
    in log det(M_rest + J'J) with M_rest the information of the other poses, of (a) the last allowed point of the
    segment from its start pose start[i] to Q[i] (bisection in `steps` halvings; only when start[i] is allowed)
    and (b) the best unused pose of `pool` (allowed configurations). Poses are replaced one at a time, in order, so
    each choice sees the ones before it. Every pose returned is allowed (ctx.feasible)."""
    Q = np.array(Q, float)
    bad = np.flatnonzero(~ctx.feasible(Q))
    if not len(bad):
        return Q, 0
    pool = np.asarray(pool, float)
    Jp = ctx.scaled(pool)
    unused = np.ones(len(pool), bool)
    start_ok = ctx.feasible(start)
    for i in bad:
        options, J = [], []
        if start_ok[i]:
            s, d, lo, hi = start[i], Q[i] - start[i], 0.0, 1.0
            for _ in range(steps):  # invariant: s + lo d is allowed
                mid = 0.5 * (lo + hi)
                if ctx.feasible(s + mid * d)[0]:
                    lo = mid
                else:
                    hi = mid
            options.append(s + lo * d)
            J.append(ctx.scaled(options[0][None])[0])
        Jr = ctx.scaled(np.delete(Q, i, axis=0)).reshape(-1, ctx.m)
        Minv = np.linalg.inv(Jr.T @ Jr + ridge * np.eye(ctx.m))
        gain_pool = np.where(unused, add_gain(Jp, Minv), -np.inf)
        k = int(np.argmax(gain_pool))
        if options and add_gain(np.array(J), Minv)[0] >= gain_pool[k]:
            Q[i] = options[0]
        else:
            Q[i], unused[k] = pool[k], False
    return Q, len(bad)


def add_gain(Jc, Minv) -> np.ndarray:
    """log det(I + J_c M^-1 J_c') for every candidate c: det(M + J_c'J_c) = det M det(I + J_c M^-1 J_c')."""
    S = np.einsum("cij,jk,clk->cil", Jc, Minv, Jc)
    return np.linalg.slogdet(np.eye(Jc.shape[1]) + S)[1]


def greedy_indices(Jc, N: int, ridge: float = 1e-6, allowed=None) -> np.ndarray:
    """Indices of N distinct candidates (scaled Jacobians Jc: C x rows x m) chosen one at a time, each maximising
    log det(M + J_c'J_c) (with a small ridge while M is singular); only `allowed` ones (a C-bool mask) if given."""
    M = ridge * np.eye(Jc.shape[2])
    chosen: list[int] = []
    avail = np.ones(len(Jc), bool) if allowed is None else np.array(allowed, bool)
    for _ in range(N):
        gain = add_gain(Jc, np.linalg.inv(M))
        gain[~avail] = -np.inf
        k = int(np.argmax(gain))
        chosen.append(k)
        avail[k] = False
        M = M + Jc[k].T @ Jc[k]
    return np.array(chosen)


def exchange_indices(Jc, start, max_iter: int = 2000, allowed=None) -> tuple[np.ndarray, int]:
    """DETMAX from the design `start` (indices into Jc): add the candidate that raises log det M most, then drop
    the design pose whose removal lowers it least; stop when the pose dropped is the one just added. log det never
    decreases. Only `allowed` candidates (a C-bool mask) are ever added. Returns (indices, excursions made)."""
    design = list(np.asarray(start, int))
    M = sum(Jc[k].T @ Jc[k] for k in design)
    rows = Jc.shape[1]
    for it in range(max_iter):
        avail = np.ones(len(Jc), bool) if allowed is None else np.array(allowed, bool)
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


def _allowed(ctx, C, N, method):
    """The candidates the context's constraints allow (None without constraints: all, as before them)."""
    if ctx.options.constraints is None:
        return None
    allowed = ctx.feasible(C)
    if allowed.sum() < N:
        raise MethodError(f"{method}: only {int(allowed.sum())} of {len(C)} candidates are {ctx.allowed_means()}, "
                          f"{N} are needed")
    return allowed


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
        allowed = _allowed(problem.context, C, problem.n_poses, "GreedySelection")
        idx = greedy_indices(Jc, problem.n_poses, self.ridge, allowed)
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
        allowed = _allowed(ctx, C, N, "ExchangeSelection")
        if self.start is None:
            start = greedy_indices(Jc, N, self.ridge, allowed)
        else:
            start = self.start
            if len(start) != N or len(set(start.tolist())) != N or start.min() < 0 or start.max() >= len(C):
                raise MethodError(f"ExchangeSelection: start must be {N} distinct indices into the {len(C)} "
                                  f"candidates, got {start.tolist()}")
            if allowed is not None and not allowed[start].all():
                raise MethodError(f"ExchangeSelection: start candidate {int(start[~allowed[start]][0])} is not "
                                  f"allowed by the design's constraints (collision or visibility)")
        ctx.check(C[start], "exchange start")
        idx, excursions = exchange_indices(Jc, start, self.max_iter, allowed)
        return _selection(problem, "exchange", C, idx, t0, excursions, f"{excursions} excursion(s)")


# -- the order in which to measure -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Tour:
    """An open path through the poses: ``order`` (indices into Q, the first pose first), ``move_s`` (the time of
    each of the N - 1 moves), ``time_s`` (their sum) and ``travel`` (per joint, the sum of |dq_j| over the moves
    [rad, m for prismatic joints])."""

    order: np.ndarray
    move_s: np.ndarray
    time_s: float
    travel: np.ndarray
    blocked: tuple = ()  # moves (i, j) of the tour, indices into Q, that `move_allowed` refused in the end


def move_times(Q, speed) -> np.ndarray:
    """N x N matrix of move times [s]: T_ab = max_j |q_aj - q_bj| / speed_j (every joint at its own speed, all
    moving at once, so the slowest joint sets the time); speed: one value or one per joint [rad/s, m/s]."""
    Q = np.atleast_2d(np.asarray(Q, float))
    speed = np.broadcast_to(np.asarray(speed, float), (Q.shape[1],))
    if not np.all(np.isfinite(speed) & (speed > 0)):
        raise MethodError(f"joint speeds must be positive and finite, got {speed.tolist()}")
    return np.max(np.abs(Q[:, None, :] - Q[None, :, :]) / speed, axis=2)


def path_time(T, order) -> float:
    """The time of the open path `order` on the move-time matrix T."""
    order = np.asarray(order, int)
    return float(np.sum(T[order[:-1], order[1:]]))


def nearest_neighbour(T, first: int = 0) -> np.ndarray:
    """The open path from pose `first` that always moves to the nearest pose not yet visited."""
    n = len(T)
    order, seen = [int(first)], np.zeros(n, bool)
    seen[first] = True
    for _ in range(n - 1):
        d = np.where(seen, np.inf, T[order[-1]])
        k = int(np.argmin(d))
        order.append(k)
        seen[k] = True
    return np.array(order)


def two_opt(T, order) -> np.ndarray:
    """2-opt on an open path (T symmetric): reverse the segment order[i..k] while that shortens the path; stops at a
    path no reversal shortens, never longer than `order`."""
    o = list(np.asarray(order, int))
    n = len(o)
    improved = True
    while improved:
        improved = False
        for i in range(n - 1):
            for k in range(i + 1, n):
                before = (T[o[i - 1], o[i]] if i > 0 else 0.0) + (T[o[k], o[k + 1]] if k < n - 1 else 0.0)
                after = (T[o[i - 1], o[k]] if i > 0 else 0.0) + (T[o[i], o[k + 1]] if k < n - 1 else 0.0)
                if after < before - 1e-12 * max(1.0, before):
                    o[i:k + 1] = o[i:k + 1][::-1]
                    improved = True
    return np.array(o)


def _tour(T, n):
    nn = min((nearest_neighbour(T, f) for f in range(n)), key=lambda o: path_time(T, o))
    return min((two_opt(T, nn), two_opt(T, np.arange(n))), key=lambda o: path_time(T, o))


def joint_tour(Q, speed, move_allowed=None, rounds: int = 6, penalty_s: float = 1e4) -> Tour:
    """A short open path through the poses Q (N x n) at joint speeds `speed` (move_times): the nearest-neighbour
    path from every first pose, the shortest improved by 2-opt, and 2-opt from the given order; the shorter of the
    two. Never longer than the given order or than the best nearest-neighbour path.

    move_allowed(qa, qb) -> bool (say, a collision check of the straight joint move): the tour's moves are checked
    lazily; a refused one costs `penalty_s` more and the tour is planned again, at most `rounds` times. The moves
    still refused are ``blocked`` (times and travel are those of the real moves, without the penalty)."""
    Q = np.atleast_2d(np.asarray(Q, float))
    T0 = move_times(Q, speed)
    n = len(Q)
    if n == 1:
        return Tour(np.zeros(1, int), np.zeros(0), 0.0, np.zeros(Q.shape[1]))
    T, checked = T0.copy(), {}
    order = _tour(T, n)
    for _ in range(rounds if move_allowed is not None else 0):
        new = False
        for a, b in zip(order[:-1], order[1:]):
            key = (min(a, b), max(a, b))
            if key not in checked:
                checked[key] = bool(move_allowed(Q[a], Q[b]))
                if not checked[key]:
                    T[a, b] = T[b, a] = T0[a, b] + penalty_s
                    new = True
        if not new:
            break
        order = _tour(T, n)
    blocked = ()
    if move_allowed is not None:  # every move of the final tour checked, also those of the last plan
        for a, b in zip(order[:-1], order[1:]):
            key = (min(a, b), max(a, b))
            if key not in checked:
                checked[key] = bool(move_allowed(Q[a], Q[b]))
        blocked = tuple((int(a), int(b)) for a, b in zip(order[:-1], order[1:]) if not checked[(min(a, b), max(a, b))])
    moves = T0[order[:-1], order[1:]]
    travel = np.sum(np.abs(np.diff(Q[order], axis=0)), axis=0)
    return Tour(order, moves, float(np.sum(moves)), travel, blocked)
