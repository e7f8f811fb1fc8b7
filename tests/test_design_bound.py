"""The accuracy bars' bound (issue 21 item 5): the optimal approximate I-design over a pool bounds every exact
design of its poses from below."""
import itertools

import numpy as np
import pytest
from scipy.optimize import minimize

from kinecal.studies import pose_design as study


def _pool(rng, C=12, rows=2, m=3):
    J = rng.normal(size=(C, rows, m)) * rng.uniform(0.2, 5, size=m)
    G = rng.normal(size=(40, 3, m))
    return J, np.einsum("cri,crj->cij", J, J), np.einsum("tri,trj->ij", G, G) / len(G)


def _phi(w, Ms, A):
    return float(np.trace(np.linalg.solve(np.einsum("i,ijk->jk", w, Ms), A)))


def test_i_optimal_weights_match_an_independent_solver_and_satisfy_kiefer_wolfowitz(rng):
    J, Ms, A = _pool(rng)
    w, phi, lower, ratio, _ = study.i_optimal_weights(Ms, A, tol=1e-6)
    assert abs(w.sum() - 1) < 1e-12 and w.min() >= 0 and abs(phi - _phi(w, Ms, A)) < 1e-9 * phi
    assert ratio <= 1 + 1e-6 and lower <= phi
    # SLSQP on the simplex (bounds and one equality), an independent formulation of the same optimum
    res = minimize(_phi, np.full(len(Ms), 1 / len(Ms)), args=(Ms, A), method="SLSQP", bounds=[(1e-9, 1)] * len(Ms),
                   constraints=[{"type": "eq", "fun": lambda v: v.sum() - 1}], options={"ftol": 1e-14, "maxiter": 500})
    assert res.success and lower <= res.fun * (1 + 1e-9)  # the certified bound is below the true optimum
    assert abs(phi - res.fun) < 2e-6 * res.fun
    # directional derivatives: d_i = -dphi/dw_i, checked by finite differences at the optimum
    h, i = 1e-6, int(np.argmax(w))
    e = np.zeros(len(w)); e[i] = h
    Minv = np.linalg.inv(np.einsum("i,ijk->jk", w, Ms))
    d_i = np.trace(Minv @ A @ Minv @ Ms[i])
    assert abs(-(_phi(w + e, Ms, A) - _phi(w - e, Ms, A)) / (2 * h) - d_i) < 1e-5 * d_i


def test_no_exact_design_of_the_pool_beats_the_bound(rng):
    """Every N-subset of a 12-candidate pool (brute force): trace(M_N^-1 A) >= lower / N, and the best is close."""
    J, Ms, A = _pool(rng)
    _, phi, lower, _, _ = study.i_optimal_weights(Ms, A, tol=1e-6)
    for N in (2, 4, 6):
        best = min(study._criterion(J[list(s)].reshape(-1, 3), A) for s in itertools.combinations(range(12), N)
                   if np.linalg.matrix_rank(J[list(s)].reshape(-1, 3)) == 3)
        assert best >= lower / N * (1 - 1e-12)
        assert best < 3 * phi / N  # not vacuous: the bound is within a small factor of the best exact design
    # replicated poses: N copies of the optimal weights rounded are exactly c*/N when w is a multiple of 1/N
    assert _phi(np.full(12, 1 / 12), Ms, A) / 12 >= lower / 12


@pytest.mark.parametrize("measure", ["position", "pose"])
def test_kinecal_designs_never_beat_the_bound(measure):
    """On the UR5 with a 400-pose pool: greedy and exchange designs of the pool, and an NLP design (its poses added
    to the pool, so that the bound covers them), have criterion >= c*/N; the table's numbers are consistent."""
    out = study.accuracy_bound(measure, ns=(10, 20), pool=400, draws=5, n_test=60, nlp_ns=(20,))
    assert abs(out["check_prediction_mm"][0] / out["check_prediction_mm"][1] - 1) < 1e-9
    for r in out["rows"]:
        c = r["criteria"]
        assert c["greedy"] >= c["c_star_over_N"] * (1 - 1e-9) and c["exchange"] >= c["c_star_over_N"] * (1 - 1e-9)
        assert r["best_possible"] <= r["exchange"] <= r["greedy"] * 1.5
        assert r["gain_bound"] >= r["gain_exchange"]
        if r["N"] == 20:
            assert c["nlp"] >= c["c_star_over_N"] * (1 - 1e-9) and r["nlp"] < r["random_N"]
    assert {r["what"] for r in out["rows"]} == ({"position", "rotation"} if measure == "pose" else {"position"})
