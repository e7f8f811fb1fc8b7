"""000's perturbation approach: expansions (K, L), error evaluation, reverse compensation orders."""
import casadi as ca
import numpy as np
import pytest

from kinecal.models import load_robot
from kinecal.models.expansion import Expansion, dh_q_matrices, distinct_second_derivatives
from kinecal.models.skeleton import dh_matrix
from kinecal.problems import DataError, LeastSquaresProblem, simulate
from kinecal.problems.inverse_compensation import (CompensationData, CompensationError, CompensationOptions,
                                                   series_correction)
from kinecal.problems.perturbation_evaluation import (PerturbationError, PerturbationOptions, PerturbationProblem,
                                                      closed_form_estimates, expansion_of, identifiable_errors,
                                                      perturbation_evaluation, series_inversion, truncated_residual)
from kinecal.solvers import GaussNewton, solve
from kinecal.solvers.compensation import compensate
from kinecal.studies.perturbation_orders import (evaluate, evaluation_errors, forward_remainders, good_configurations,
                                                 slope)


@pytest.fixture(scope="module")
def arms():
    return {"stanford": load_robot("stanford", model="dh"), "ur5": load_robot("ur5", model="dh")}


@pytest.mark.parametrize("name", ["stanford", "ur5"])
def test_expansion_matches_finite_differences_of_the_exact_fk(arms, name, rng):
    chain = arms[name]
    ex = Expansion(chain)
    q = good_configurations(chain, 1, rng)[0]
    m, h = len(ex.names), 1e-6
    E = np.eye(m)
    K_fd = np.array([(ex.exact(q, h * E[i]) - ex.exact(q, -h * E[i])) / (2 * h) for i in range(m)])
    assert np.abs(ex.K(q) - K_fd).max() < 1e-8
    # L from second differences of the exact FK (no AD anywhere in the twin)
    T0 = ex.exact(q, np.zeros(m))
    hh = 1e-4
    L = ex.L(q)
    for i, j in [(0, 0), (0, 3), (4, 11), (8, 9), (13, 22), (20, 23)]:
        fd = (ex.exact(q, hh * (E[i] + E[j])) - ex.exact(q, hh * (E[i] - E[j])) - ex.exact(q, hh * (E[j] - E[i]))
              + ex.exact(q, -hh * (E[i] + E[j]))) / (4 * hh * hh)
        assert np.abs(L[i, j] - fd).max() < 1e-6, (ex.names[i], ex.names[j])
    # six Cartesian errors: Kc against differences of pose_error
    Kc_fd = np.array([(ex.cartesian_error(q, h * E[i]) - ex.cartesian_error(q, -h * E[i])) / (2 * h)
                      for i in range(m)]).T
    assert np.abs(ex.Kc(q) - Kc_fd).max() < 1e-8
    assert np.abs(ex.cartesian_error(q, np.zeros(m))).max() == 0 and T0.shape == (4, 4)


def _links(chain, q):
    """Paul's A_i at q from the DH rows (numeric), the structure's fixed pre/post transforms."""
    st = chain.structure
    A = []
    for i, (j, (th, d, a, al)) in enumerate(zip(chain.skeleton.joints, st.rows)):
        th, d = (th + q[i], d) if j.kind == "R" else (th, d + q[i])
        A.append((th, d, a, al))
    return st.pre, A, st.post


@pytest.mark.parametrize("name", ["stanford", "ur5"])
def test_dA_equals_A_Q_and_the_chain_derivatives_are_products(arms, name, rng):
    """000 eqs 2.9-2.16: A^-1 dA/dparam = Q (closed form) against AD of dh_matrix; then K_i of the whole chain
    equals pre A_1 .. A_i Q_i A_i+1 .. A_6 post (products of numeric matrices) against the chain's AD."""
    chain = arms[name]
    x = ca.SX.sym("x", 4)
    A_sym = dh_matrix(x[0], x[1], x[2], x[3])
    dA = ca.Function("dA", [x], [ca.jacobian(ca.reshape(A_sym, 16, 1), x)])
    q = good_configurations(chain, 1, rng)[0]
    pre, links, post = _links(chain, q)
    ex = Expansion(chain)
    K = ex.K(q)
    for i, row in enumerate(links):
        A = np.asarray(dh_matrix(*row), float)
        Qm = dh_q_matrices(*row)
        D = np.asarray(dA(row))
        for k, comp in enumerate(("theta", "d", "a", "alpha")):
            dA_k = D[:, k].reshape(4, 4).T
            assert np.abs(np.linalg.solve(A, dA_k) - Qm[comp]).max() < 1e-12, (i, comp)
            Ms = [np.asarray(dh_matrix(*r), float) for r in links]
            Ms[i] = A @ Qm[comp]
            prod = pre
            for M in Ms:
                prod = prod @ M
            prod = prod @ post
            assert np.abs(K[ex.names.index(f"{chain.joint_names[i]}.{comp}")] - prod).max() < 1e-12


@pytest.mark.parametrize("name", ["stanford", "ur5"])
def test_structural_facts_of_000(arms, name, rng):
    chain = arms[name]
    ex = Expansion(chain)
    assert len(ex.names) == 24
    last = chain.joint_names[-1]
    for q in good_configurations(chain, 2, rng):
        K, L = ex.K(q), ex.L(q)
        lengths = [k for k, n in enumerate(ex.names) if n.endswith((".d", ".a"))]
        # only theta and alpha errors move the rotation, to every order (K and L rotation blocks vanish)
        assert np.abs(K[lengths][:, :3, :3]).max() == 0
        assert np.abs(L[lengths][:, :, :3, :3]).max() == 0 and np.abs(L[:, lengths][:, :, :3, :3]).max() == 0
        assert np.abs(K[[k for k in range(24) if k not in lengths]][:, :3, :3]).max() > 0.1
        # alpha of the last joint does not move the tool position (to second order: K and L translation)
        a6 = ex.names.index(f"{last}.alpha")
        assert np.abs(K[a6, :3, 3]).max() < 1e-15 and np.abs(L[a6, :, :3, 3]).max() < 1e-15
        assert np.abs(K[ex.names.index(f"{last}.a"), :3, 3]).max() > 0.5
        c = distinct_second_derivatives(ex, q)
        assert c["distinct"] == 300 and c["asymmetry"] == 0.0 and 0 < c["nonzero"] < 300


def test_remainder_slopes_are_two_and_three(arms):
    S = np.logspace(-4, -2, 5)
    rows = forward_remainders(arms["stanford"], S, np.random.default_rng(0), n_dir=2, n_conf=2)
    for col, want in (("first_order", 2.0), ("second_order", 3.0)):
        med = [np.median([r[col] for r in rows if r["s"] == s]) for s in S]
        assert abs(slope(S, med) - want) < 0.1, col
    est, ident = evaluation_errors(arms["ur5"], S, np.random.default_rng(1), n_dir=1)
    assert len(ident) == 22  # two of the three parallel-axis offsets d are not identifiable
    assert abs(slope(S, [r["linear"] for r in est]) - 2.0) < 0.1
    assert abs(slope(S, [r["series"] for r in est]) - 3.0) < 0.1


def test_series_inversion_is_exact_on_a_problem_built_to_be_quadratic(rng):
    """dx_a = K_aa dp_a, dx_b = K_ba dp_a + K_bb dp_b + 1/2 dp_a' L_b dp_a: the linear inversion gets dp_a right,
    so the second-order series (eq 3.7) is exact; the linear estimate is off by the quadratic term."""
    na, nb = 5, 4
    K = np.zeros((na + nb, na + nb))
    K[:na, :na] = rng.normal(size=(na, na)) + 3 * np.eye(na)
    K[na:, :na] = rng.normal(size=(nb, na))
    K[na:, na:] = rng.normal(size=(nb, nb)) + 3 * np.eye(nb)
    L = np.zeros((na + nb, na + nb, na + nb))
    for k in range(na, na + nb):
        B = rng.normal(size=(na, na))
        L[k, :na, :na] = B + B.T
    dp = 0.1 * rng.normal(size=na + nb)
    dx = K @ dp + 0.5 * np.einsum("kij,i,j->k", L, dp, dp)
    assert np.abs(series_inversion(K, L, dx, 2) - dp).max() < 1e-13
    assert np.abs(series_inversion(K, L, dx, 1) - dp).max() > 1e-3


def test_evaluation_recovers_the_truth_and_nearby_poses_are_ill_conditioned(arms):
    chain = arms["stanford"]
    rng = np.random.default_rng(3)
    Q = good_configurations(chain, 4, rng)
    ident = identifiable_errors(chain, Q)
    assert set(p.name for p in chain.structure.params) - set(ident) == {"joint2.a", "joint3.theta", "joint3.d"}
    p = chain.params.nominal.copy()
    names = [q.name for q in chain.structure.params]
    truth = np.zeros(24)
    for n in ident:
        truth[names.index(n)] = rng.normal() * 1e-3
        p[chain.params.index(n)] += truth[names.index(n)]
    out = evaluate(chain, simulate.measure(chain, Q, p, "pose"), methods=("linear", "series", "newton", "exact"),
                   identifiable=ident)
    err = {m: np.abs(out[m] - truth).max() for m in ("linear", "series", "newton", "exact")}
    assert err["exact"] < 1e-10 and out["exact_success"]
    assert err["series"] < 0.05 * err["linear"] and err["newton"] < 0.05 * err["linear"] and err["linear"] < 1e-4
    # the closed forms alone need no solver and give the same numbers
    closed = closed_form_estimates(chain, simulate.measure(chain, Q, p, "pose"), identifiable=ident)
    assert np.array_equal(closed["linear"], out["linear"]) and np.array_equal(closed["series"], out["series"])
    with pytest.raises(PerturbationError, match="method 'exact'"):
        closed_form_estimates(chain, simulate.measure(chain, Q, p, "pose"), methods=("exact",))
    # four configurations within 0.01 rad of one another: far worse conditioned than four spread ones
    from kinecal.problems.perturbation_evaluation import conditioning

    ex = expansion_of(chain, names)
    cols = [names.index(n) for n in ident]
    near = Q[0] + 0.01 * rng.uniform(-1, 1, (4, 6))
    c_spread = conditioning(ex.stacked(Q)[0][:, cols])["cond_scaled"]
    c_near = conditioning(ex.stacked(near)[0][:, cols])["cond_scaled"]
    assert c_near > 30 * c_spread
    # the overdetermined version (8 poses) solves in the least-squares sense
    Q8 = good_configurations(chain, 8, rng)
    out8 = evaluate(chain, simulate.measure(chain, Q8, p, "pose"), methods=("exact",), identifiable=ident)
    assert np.abs(out8["exact"] - truth).max() < 1e-10


def test_the_problem_is_an_immutable_least_squares_statement_answering_dp(arms):
    chain = arms["ur5"]
    rng = np.random.default_rng(4)
    Q = good_configurations(chain, 6, rng)
    names = [q.name for q in chain.structure.params]
    ident = identifiable_errors(chain, Q)
    p = simulate.perturbed_parameters(chain, 1e-4, 1e-4, rng, ident)  # errors on a base set only
    rows = simulate.measure(chain, Q, p, "pose")
    keep = rows.y.copy()
    problems = {o: perturbation_evaluation(chain, rows, PerturbationOptions(expansion=o)) for o in (1, 2, "exact")}
    for o, pr in problems.items():
        assert isinstance(pr, PerturbationProblem) and isinstance(pr, LeastSquaresProblem) and pr.expansion == o
        assert pr.name == "perturbation_evaluation" and pr.error_names == tuple(names) and pr.info["expansion"] == o
        assert not hasattr(pr, "meta") and pr.free_names == names
        for a in (pr.q, pr.y, pr.w, pr.x0, pr.free, pr.nominal):
            assert not a.flags.writeable
        with pytest.raises(ValueError):
            pr.y[0, 0] = 1.0
    rows.y[:] = 0.0  # the caller's arrays are not the problem's
    assert np.array_equal(problems[1].y, keep)
    # each residual model is its own structure: solvers built for one are never reused for another
    assert len({pr.fingerprint for pr in problems.values()}) == 3
    # answer: dp on the error parameters, 0 where the identifiability check fixed one
    sol = solve(problems[1], GaussNewton(compile=False))
    assert len(sol.fixed_by_diagnostic) == 24 - len(ident) == 2
    assert np.all(problems[1].answer(sol)[[names.index(n) for n in sol.fixed_by_diagnostic]] == 0.0)
    truth = np.array([p[chain.params.index(n)] - chain.params.nominal[chain.params.index(n)] for n in ident])
    for o in (1, 2, "exact"):
        pr = perturbation_evaluation(chain, simulate.measure(chain, Q, p, "pose"),
                                     PerturbationOptions(expansion=o, errors=tuple(ident)))
        assert set(pr.error_names) == set(ident)
        dp = pr.answer(solve(pr, GaussNewton(compile=False, check=False)))
        want = truth[[list(ident).index(n) for n in pr.error_names]]
        # the truncated models err at second (linear) or third order in |dp| ~ 1e-4; the exact one not at all
        tol = {1: 1e-2, 2: 1e-5, "exact": 1e-8}[o]
        assert np.abs(dp - want).max() < tol * np.abs(truth).max(), o


def test_caches_are_keyed_by_the_chain_value(arms):
    chain = arms["stanford"]
    names = [q.name for q in chain.structure.params]
    twin = load_robot("stanford", model="dh")  # an equal chain, another object
    assert twin is not chain and expansion_of(twin, names) is expansion_of(chain, names)
    assert truncated_residual(twin, names, 1) is truncated_residual(chain, names, 1)
    # the nominal is built into the truncated residual: a chain of equal structure but other nominal values
    # gets its own function and its own fingerprint
    from kinecal.models import Chain

    moved = Chain(chain.skeleton, "dh", (1,), None, [0.0, 0.0, 0.1, 0.0, 0.0, 0.0], chain.name)
    assert moved.fingerprint == chain.fingerprint and truncated_residual(moved, names, 1) is not \
        truncated_residual(chain, names, 1)
    Q = good_configurations(chain, 4, np.random.default_rng(0))
    a = perturbation_evaluation(chain, simulate.measure(chain, Q, chain.params.nominal, "pose"))
    b = perturbation_evaluation(moved, simulate.measure(moved, Q, moved.params.nominal, "pose"))
    assert a.fingerprint != b.fingerprint
    # both are solved right (noise-free measurements of the nominal robot: dp = 0)
    for pr in (a, b):
        assert np.abs(pr.answer(solve(pr, GaussNewton(compile=False)))).max() < 1e-9


def test_compensation_residuals_fall_with_the_order(arms):
    for name in ("ur5", "stanford"):
        chain = arms[name]
        rng = np.random.default_rng(5)
        p = simulate.perturbed_parameters(chain, 1e-3, np.deg2rad(0.1), rng, [q.name for q in chain.structure.params])
        Q = good_configurations(chain, 3, rng)
        data = CompensationData(p, Q)
        res = {o: compensate(chain, data, CompensationOptions(order=o)) for o in ("series1", "series2", "exact")}
        e0 = res["exact"].uncompensated_pos_err_m.max()
        e1, e2, ee = (res[o].pos_err_m.max() for o in ("series1", "series2", "exact"))
        assert ee < 1e-9 < e2 < 0.1 * e1 < 0.1 * e0, name
        dq = series_correction(chain, data, CompensationOptions(order="series2"))  # eq 4.9, closed form
        e49 = np.linalg.norm(chain.fk_many(Q + dq, p)[:, :3, 3] - chain.fk_many(Q)[:, :3, 3], axis=1).max()
        assert e49 < 0.1 * e1
        assert np.abs(dq - (res["series2"].q - Q)).max() < 1e-2 * np.abs(dq).max()


def test_eq_4_10_joint_offset_errors_are_undone_by_the_joints(arms, rng):
    chain = arms["stanford"]
    offsets = [f"{j.name}.theta" if j.kind == "R" else f"{j.name}.d" for j in chain.skeleton.joints]
    dp = rng.normal(size=6) * 1e-3
    p = chain.params.nominal.copy()
    for k, n in enumerate(offsets):
        p[chain.params.index(n)] += dp[k]
    Q = good_configurations(chain, 3, rng)
    r = compensate(chain, CompensationData(p, Q))
    assert np.abs(r.q - Q + dp).max() < 1e-10  # dq = -dp exactly
    # the truncated series reproduce it to their order: first order O(dp^2), second order O(dp^3)
    e1, e2 = (np.abs(series_correction(chain, CompensationData(p, Q), CompensationOptions(order=o)) + dp).max()
              for o in ("series1", "series2"))
    assert e2 < 0.05 * e1 < 0.05 * 0.05 * np.abs(dp).max()


def test_bad_requests_name_the_culprit(arms, rng):
    chain = arms["ur5"]
    Q = good_configurations(chain, 4, rng)
    rows = simulate.measure(chain, Q, chain.params.nominal, "pose")
    with pytest.raises(PerturbationError, match="expansion"):
        perturbation_evaluation(chain, rows, PerturbationOptions(expansion=3))
    from kinecal.models import ParameterError

    with pytest.raises(ParameterError, match="nothing_like_this"):
        perturbation_evaluation(chain, rows, PerturbationOptions(errors="nothing_like_this"))
    with pytest.raises(DataError, match="pose"):
        perturbation_evaluation(chain, simulate.measure(chain, Q, chain.params.nominal, "position"))
    with pytest.raises(CompensationError, match="series_correction"):
        series_correction(chain, CompensationData(chain.params.nominal, Q), CompensationOptions(order=1))
    with pytest.raises(CompensationError, match="order"):
        compensate(chain, CompensationData(chain.params.nominal, Q), CompensationOptions(order="series3"))
