"""pose_design: choose the N joint configurations to measure so that the calibration is as accurate as possible.

For position measurements of the chain's markers at configurations q_1..q_N, the identification Jacobian of pose i
is J_i(q_i) = d p(q_i, x) / d x_id at the nominal parameters (3K x m, metres per parameter unit, over the m
identifiable parameters x_id), scaled by fixed column scales c (the RMS of each column per row over a reference set
of random poses, so criteria of different designs compare). The information matrix is

    M(Q) = sum_i  diag(1/c) J_i(q_i)' J_i(q_i) diag(1/c)

and the NLP over the N x n joint values is

    min_Q  -log det M(Q)   (criterion 'D')   or   trace M(Q)^-1   (criterion 'A')
    s.t.   lower_j <= q_ij <= upper_j                     (joint limits, shrunk by `margin` of the range)
           box_lo <= p(q_i, x_nominal) <= box_hi          (optional workspace box of the first marker, metres)

solved by Ipopt (limited-memory Hessian) from several starts. The per-pose term is one CasADi Function mapped over
the N poses, so the graph does not grow with N. The discrete alternatives pick N rows from a candidate set:
greedy (add the pose that raises log det most) and a DETMAX exchange (add the best candidate, drop the pose whose
removal costs least, until the drop is the one just added). Before any optimisation a design is checked for rank:
a rank-deficient start raises RankDeficientDesignError naming the parameters it cannot identify.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .open_chain_ls import residual_function, structurally_absent
from .registry import register
from .spec import NlpSpec


class PoseDesignError(ValueError):
    """A pose-design input is invalid (unknown criterion or method, bad shape, bound outside the limits)."""


class RankDeficientDesignError(PoseDesignError):
    """The pose set cannot identify the parameters asked for; `unidentifiable` names them."""

    def __init__(self, message, unidentifiable=()):
        super().__init__(message)
        self.unidentifiable = tuple(unidentifiable)


CRITERIA = ("D", "A")
METHODS = ("random", "greedy", "exchange", "nlp")


@dataclass(frozen=True)
class PoseDesignOptions:
    criterion: str = "D"  # 'D' (max log det M) or 'A' (min trace M^-1) for the NLP; selectors use D
    free: tuple | str | None = None  # parameters to identify (names/globs); default: the identifiable base set
    fix: tuple | str | None = None
    margin: float = 0.05  # joint limits shrunk by this fraction of the range at each end
    workspace_lo_m: tuple | None = None  # optional box for the first marker's position (x, y, z) [m]
    workspace_hi_m: tuple | None = None
    n_reference: int = 300  # random poses of the reference set (identifiable set and column scales)
    seed: int = 0  # of the reference set
    tol: float = 1e-8  # rank tolerance (relative, column-scaled)


class PoseDesign:
    """The design context of one chain: identifiable parameters, column scales and Jacobian functions.

    ``jacobians(Q)`` -> N x 3K x m (unscaled, metres per parameter unit), ``information(Q)`` -> m x m (scaled),
    ``criteria(Q)``, ``predicted_rms(Q, Q_test, sigma_m)``, ``check(Q)``; designs: ``random``, ``greedy``,
    ``exchange``, ``nlp``."""

    def __init__(self, chain, options: PoseDesignOptions | None = None):
        from kinecal.solvers.diagnostics import identifiability

        self.chain, self.options = chain, options or PoseDesignOptions()
        if self.options.criterion not in CRITERIA:
            raise PoseDesignError(f"unknown criterion '{self.options.criterion}'; use one of {', '.join(CRITERIA)}")
        if chain.n_inputs != chain.n_joints:
            raise PoseDesignError(f"{chain.name}: pose design needs a chain whose inputs are its joints only "
                                  f"({chain.n_inputs} inputs for {chain.n_joints} joints: joint compliance?)")
        lo, hi = chain.skeleton.limits
        span = hi - lo
        self.lower, self.upper = lo + self.options.margin * span, hi - self.options.margin * span
        self.x_nominal = chain.params.nominal
        self._build_functions()
        self._box = self._workspace_box()
        # reference set: which parameters the measurements can identify, and the fixed column scales
        pv = chain.params.with_free(self.options.free, self.options.fix)
        absent = set(structurally_absent(chain, "position"))
        asked = [p.name for p in pv if p.free and p.name not in absent]
        if not asked:
            raise PoseDesignError(f"{chain.name}: no free parameter is seen by position measurements")
        Qref = self.random(self.options.n_reference, np.random.default_rng(self.options.seed))
        idx = [chain.params.index(nm) for nm in asked]
        Jref = self._jac_all(Qref)[:, :, idx].reshape(-1, len(idx))
        ident = identifiability(Jref, asked, tol=self.options.tol)
        if self.options.free is not None and ident.unidentifiable:
            raise RankDeficientDesignError(
                f"{chain.name}: {len(ident.unidentifiable)} of the parameters asked for cannot be identified from "
                f"position measurements at any of {len(Qref)} random poses: {', '.join(ident.unidentifiable)}",
                ident.unidentifiable)
        self.names = tuple(n for n in asked if n in set(ident.identifiable))  # in chain order
        self.index = np.array([chain.params.index(n) for n in self.names])
        self.m = len(self.names)
        self.rows_per_pose = 3 * len(chain.markers)
        self.min_poses = int(np.ceil(self.m / self.rows_per_pose))
        Jid = self._jac_all(Qref)[:, :, self.index]
        self.scale = np.sqrt(np.mean(Jid.reshape(-1, self.m) ** 2, axis=0))
        self._nlp_cache: dict = {}

    # -- functions ----------------------------------------------------------------------------------------
    def _build_functions(self):
        ch = self.chain
        f = residual_function(ch, "position")
        x = ca.SX.sym("x", len(ch.params))
        q = ca.SX.sym("q", ch.n_joints)
        ny = f.size1_in(2)
        # the measured value only offsets a position residual; unit weights: J in metres per parameter unit
        r = f(x, q, ca.DM.zeros(ny), ca.DM.ones(ny))
        self._J_full = ca.Function("kc_design_J", [q, x], [ca.densify(ca.jacobian(r, x))], ["q", "x"], ["J"])
        self._pos = ca.Function("kc_design_p", [q, x], [ch.symbolic_fk(q, x)[:3, 3]], ["q", "x"], ["p"])
        self._maps: dict = {}

    def _jac_all(self, Q) -> np.ndarray:
        """N x 3K x n_params Jacobians at the nominal parameters."""
        Q = self._as_Q(Q)
        N = len(Q)
        key = ("J", N)
        if key not in self._maps:
            self._maps[key] = self._J_full.map(N, "serial")
        out = np.asarray(self._maps[key](Q.T, self.x_nominal))
        nr, npar = self._J_full.size1_out(0), len(self.x_nominal)
        return out.reshape(nr, N, npar).transpose(1, 0, 2)

    def positions(self, Q, x=None) -> np.ndarray:
        """N x 3 position of the first marker [m] at Q (nominal parameters unless x)."""
        Q = self._as_Q(Q)
        out = self._pos.map(len(Q), "serial")(Q.T, self.x_nominal if x is None else x)
        return np.asarray(out).T

    def _as_Q(self, Q) -> np.ndarray:
        Q = np.atleast_2d(np.asarray(Q, float))
        if Q.ndim != 2 or Q.shape[1] != self.chain.n_joints:
            raise PoseDesignError(f"{self.chain.name}: configurations must be N x {self.chain.n_joints} "
                                  f"({', '.join(self.chain.joint_names)}), got shape {np.shape(Q)}")
        if not np.all(np.isfinite(Q)):
            raise PoseDesignError(f"configuration {int(np.argwhere(~np.isfinite(Q))[0, 0])} is not finite")
        return Q

    def _workspace_box(self):
        o = self.options
        if o.workspace_lo_m is None and o.workspace_hi_m is None:
            return None
        lo = np.broadcast_to(np.asarray(o.workspace_lo_m if o.workspace_lo_m is not None else -np.inf, float), 3)
        hi = np.broadcast_to(np.asarray(o.workspace_hi_m if o.workspace_hi_m is not None else np.inf, float), 3)
        if np.any(lo >= hi):
            axis = "xyz"[int(np.flatnonzero(lo >= hi)[0])]
            raise PoseDesignError(f"workspace box: lower bound >= upper bound on {axis}")
        return lo.copy(), hi.copy()

    # -- criteria -------------------------------------------------------------------------------------------
    def jacobians(self, Q) -> np.ndarray:
        """N x 3K x m identification Jacobians of the identifiable parameters (unscaled)."""
        return self._jac_all(Q)[:, :, self.index]

    def scaled(self, Q) -> np.ndarray:
        return self.jacobians(Q) / self.scale

    def information(self, Q) -> np.ndarray:
        Js = self.scaled(Q).reshape(-1, self.m)
        return Js.T @ Js

    def criteria(self, Q):
        from kinecal.solvers.observability import criteria

        Q = self._as_Q(Q)
        return criteria(self.jacobians(Q), n_poses=len(Q), scale=self.scale)

    def log_det(self, Q) -> float:
        sign, ld = np.linalg.slogdet(self.information(Q))
        return float(ld) if sign > 0 else -np.inf

    def predicted_rms(self, Q, Q_test, sigma_m: float) -> float:
        """Cramer-Rao held-out RMS [m] of the first marker's position over Q_test for noise sigma_m per component."""
        from kinecal.solvers.observability import predicted_rms

        return predicted_rms(self.jacobians(Q).reshape(-1, self.m), self.jacobians(Q_test)[:, :3, :], sigma_m)

    def check(self, Q, what: str = "design"):
        """Raise RankDeficientDesignError (naming the parameters) unless Q identifies all m parameters."""
        from kinecal.solvers.diagnostics import frozen_joints, identifiability

        Q = self._as_Q(Q)
        if len(Q) * self.rows_per_pose < self.m:
            ident = identifiability(self.jacobians(Q).reshape(-1, self.m), self.names, tol=self.options.tol)
            raise RankDeficientDesignError(
                f"{what}: {len(Q)} poses give {len(Q) * self.rows_per_pose} measured components for {self.m} "
                f"identifiable parameters (at least {self.min_poses} poses); unidentifiable: "
                f"{', '.join(ident.unidentifiable)}", ident.unidentifiable)
        ident = identifiability(self.jacobians(Q).reshape(-1, self.m), self.names, tol=self.options.tol)
        if ident.unidentifiable:
            frozen = frozen_joints(Q, self.chain.joint_names)
            hint = f" (joints never moved: {', '.join(n for n, _ in frozen)})" if frozen else ""
            raise RankDeficientDesignError(
                f"{what}: rank {ident.rank} of {self.m}; unidentifiable: {', '.join(ident.unidentifiable)}{hint}",
                ident.unidentifiable)
        return ident

    # -- designs ------------------------------------------------------------------------------------------------
    def random(self, N: int, rng, max_tries: int = 200) -> np.ndarray:
        """N configurations uniform within the (shrunk) limits and inside the workspace box (rejection)."""
        n = self.chain.n_joints
        if self._box is None:
            return self.lower + rng.random((N, n)) * (self.upper - self.lower)
        out = np.zeros((0, n))
        for _ in range(max_tries):
            Q = self.lower + rng.random((max(4 * N, 64), n)) * (self.upper - self.lower)
            P = self.positions(Q)
            ok = np.all((P >= self._box[0]) & (P <= self._box[1]), axis=1)
            out = np.vstack([out, Q[ok]])
            if len(out) >= N:
                return out[:N]
        raise PoseDesignError(f"only {len(out)} of {N} random configurations fall inside the workspace box")

    def greedy(self, candidates, N: int, ridge: float = 1e-6) -> np.ndarray:
        """Indices of N distinct candidates chosen one at a time, each maximising log det(M + J_c'J_c) (with a small
        ridge while M is singular): det(M + J_c'J_c) = det M det(I + J_c M^-1 J_c')."""
        Jc = self._candidate_jacobians(candidates, N)
        M = ridge * np.eye(self.m)
        chosen: list[int] = []
        avail = np.ones(len(Jc), bool)
        for _ in range(N):
            gain = self._add_gain(Jc, np.linalg.inv(M))
            gain[~avail] = -np.inf
            k = int(np.argmax(gain))
            chosen.append(k)
            avail[k] = False
            M = M + Jc[k].T @ Jc[k]
        return np.array(chosen)

    def exchange(self, candidates, N: int | None = None, start=None, rng=None, max_iter: int = 2000) -> np.ndarray:
        """DETMAX (Mitchell 1974, excursions of one): from `start` (indices into candidates; default the greedy
        design), add the candidate that raises log det M most, then drop the design pose whose removal lowers it
        least; stop when the pose dropped is the one just added. log det never decreases."""
        if start is None:
            start = self.greedy(candidates, N) if N is not None else None
            if start is None:
                raise PoseDesignError("exchange needs N or a start design")
        design = list(np.asarray(start, int))
        Jc = self._candidate_jacobians(candidates, len(design))
        self.check(np.asarray(candidates)[design], "exchange start")
        M = sum(Jc[k].T @ Jc[k] for k in design)
        for _ in range(max_iter):
            avail = np.ones(len(Jc), bool)
            avail[design] = False
            gain = self._add_gain(Jc, np.linalg.inv(M))
            gain[~avail] = -np.inf
            add = int(np.argmax(gain))
            M1 = M + Jc[add].T @ Jc[add]
            cand = design + [add]
            Minv1 = np.linalg.inv(M1)
            loss = np.array([np.linalg.slogdet(np.eye(self.rows_per_pose) - Jc[k] @ Minv1 @ Jc[k].T)[1]
                             for k in cand])  # log det(M1 - J_k'J_k) - log det M1, <= 0
            drop = int(np.argmax(loss))
            if drop == len(design) or loss[drop] <= loss[-1] + 1e-12:
                break  # dropping the pose just added is best: no excursion improves the design
            M = M1 - Jc[cand[drop]].T @ Jc[cand[drop]]
            design = cand[:drop] + cand[drop + 1:]
        return np.array(design)

    def _candidate_jacobians(self, candidates, N):
        C = self._as_Q(candidates)
        if N is not None and not 1 <= N <= len(C):
            raise PoseDesignError(f"cannot choose {N} poses from {len(C)} candidates")
        if self._box is not None:
            P = self.positions(C)
            out = ~np.all((P >= self._box[0]) & (P <= self._box[1]), axis=1)
            if out.any():
                raise PoseDesignError(f"candidate {int(np.flatnonzero(out)[0])} lies outside the workspace box")
        return self.scaled(C)

    @staticmethod
    def _add_gain(Jc, Minv):
        """log det(I + J_c M^-1 J_c') for every candidate c."""
        S = np.einsum("cij,jk,clk->cil", Jc, Minv, Jc)
        return np.linalg.slogdet(np.eye(Jc.shape[1]) + S)[1]

    def nlp(self, N: int, starts: int = 4, rng=None, Q0=None, ipopt_options=None):
        """The NLP from `starts` starts (Q0 first when given, then random ones): (best Q, list of Results)."""
        from kinecal.solvers import NlpSolver

        rng = rng if rng is not None else np.random.default_rng(0)
        inits = ([self._as_Q(Q0)] if Q0 is not None else [])
        inits += [self.random(N, rng) for _ in range(max(0, starts - len(inits)))]
        spec = pose_design(self.chain, inits[0], self.options, context=self)
        key = (N, self.options.criterion)
        if key not in self._nlp_cache:
            opts = {"ipopt.max_iter": 300, "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4,
                    **(ipopt_options or {})}
            self._nlp_cache[key] = NlpSolver(spec, expand=False, hessian="limited-memory", ipopt_options=opts)
        solver = self._nlp_cache[key]
        results, best, best_f = [], None, np.inf
        for Q in inits:
            self.check(Q, "start design")
            res = solver.solve(spec.with_x0(np.clip(Q, self.lower, self.upper).ravel()))
            results.append(res)
            Qs = np.clip(res.x.reshape(N, -1), self.lower, self.upper)
            fval = -self.log_det(Qs) if self.options.criterion == "D" else \
                float(np.trace(np.linalg.inv(self.information(Qs))))
            if self._box is not None and res.constraint_violation > 1e-6:
                continue  # not inside the workspace box
            if np.isfinite(fval) and fval < best_f:
                best, best_f = Qs, fval
        if best is None:
            raise PoseDesignError(f"no start of the pose-design NLP (N = {N}) ended inside the workspace box: "
                                  f"statuses {[r.status for r in results]}")
        return best, results

    def design(self, method: str, N: int, rng, candidates=None, starts: int = 4):
        """(Q, seconds) of one method: 'random', 'greedy', 'exchange' (candidate set: 20 N random poses unless
        given) or 'nlp'."""
        if method not in METHODS:
            raise PoseDesignError(f"unknown design method '{method}'; use one of {', '.join(METHODS)}")
        if N < self.min_poses:
            self.check(self.random(N, rng), f"{N} poses")
        t0 = time.perf_counter()
        if method == "random":
            Q = self.random(N, rng)
        elif method == "nlp":
            Q, _ = self.nlp(N, starts=starts, rng=rng)
        else:
            C = self.random(max(20 * N, 200), rng) if candidates is None else self._as_Q(candidates)
            idx = self.greedy(C, N) if method == "greedy" else self.exchange(C, N)
            Q = C[idx]
        return Q, time.perf_counter() - t0


def _nlp_functions(ctx: PoseDesign, N: int, criterion: str):
    """f(x, p) and g(x, p) of the design NLP (x = the N x n joint values row by row, p = nominal parameters)."""
    key = ("nlp_fun", N, criterion)
    if key in ctx._maps:
        return ctx._maps[key]
    n, m = ctx.chain.n_joints, ctx.m
    q = ca.SX.sym("q", n)
    x = ca.SX.sym("x", len(ctx.x_nominal))
    Js = ctx._J_full(q, x)[:, ctx.index.tolist()] @ ca.diag(1.0 / ctx.scale)
    info = ca.Function("kc_design_info", [q, x], [Js.T @ Js])
    total = info.map("kc_design_M", "serial", N, [1], [0])  # x is shared, the N per-pose terms are summed
    X = ca.MX.sym("x", N * n)
    P = ca.MX.sym("p", len(ctx.x_nominal))
    M = total(ca.reshape(X, n, N), P)
    if criterion == "D":
        f = -ca.log(ca.det(M))
    else:
        f = ca.trace(ca.inv(M))
    F = ca.Function("kc_design_f", [X, P], [f])
    G = None
    if ctx._box is not None:
        pos = ctx._pos.map("kc_design_pos", "serial", N, [1], [])
        G = ca.Function("kc_design_g", [X, P], [ca.vec(pos(ca.reshape(X, n, N), P))])
    ctx._maps[key] = (F, G)
    return F, G


_CONTEXTS: dict = {}


@register("pose_design")
def pose_design(chain, data, options: PoseDesignOptions | None = None, context: PoseDesign | None = None) -> NlpSpec:
    """Optimal pose set: max log det (or min trace inverse) of the information matrix over N configurations."""
    opts = options or PoseDesignOptions()
    if context is None:
        key = (id(chain), opts)
        hit = _CONTEXTS.get(key)
        if hit is None or hit.chain is not chain:
            hit = PoseDesign(chain, opts)
            _CONTEXTS[key] = hit
        context = hit
    ctx = context
    Q0 = ctx._as_Q(data)
    ctx.check(Q0, "start design")  # before optimising: a rank-deficient start has log det = -inf
    N, n = Q0.shape
    F, G = _nlp_functions(ctx, N, opts.criterion)
    lbx, ubx = np.tile(ctx.lower, N), np.tile(ctx.upper, N)
    x0 = np.clip(Q0, ctx.lower, ctx.upper).ravel()
    names = tuple(f"pose{i}.{j}" for i in range(N) for j in ctx.chain.joint_names)
    units = tuple(("m" if k.kind == "P" else "rad") for _ in range(N) for k in ctx.chain.skeleton.joints)
    g_kw = {}
    if G is not None:
        g_kw = dict(g=G, lbg=np.tile(ctx._box[0], N), ubg=np.tile(ctx._box[1], N),
                    g_names=tuple(f"workspace{i}[{c}]" for i in range(N) for c in "xyz"))
    return NlpSpec(problem="pose_design", x_names=names, units=units, x0=x0, free=np.ones(N * n, bool), f=F,
                   p=ctx.x_nominal, lbx=lbx, ubx=ubx,
                   meta={"criterion": opts.criterion, "identifiable": ctx.names, "scale": ctx.scale,
                         "n_poses": N, "chain": chain.name, "model": chain.model}, **g_kw)
