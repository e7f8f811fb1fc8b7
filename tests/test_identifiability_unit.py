"""problems/identifiability.py on small Jacobians built here, against numpy's SVD and rank of the unit-scaled columns
and the construction's own redundancy (which column is a combination of which): rank, singular values, condition
number, zero columns, the preference order and prefer_stronger's tie-break, the drift helpers, frozen_joints.
Written for the mutants mutmut left alive with tests/test_identifiability.py as runner (tests/MUTANTS.md)."""
import numpy as np
import pytest

from kinecal.problems.identifiability import (DEFAULT_PREFERENCE, drift_parameter, frozen_joints,
                                             identifiability, identification_point)


def _unit(J):
    n = np.linalg.norm(J, axis=0)
    return J / np.where(n > 0, n, 1.0)


@pytest.fixture
def J():
    """40 rows, 5 columns of very different scales (metres vs radians); column 4 = 2 col0 - 3 col2 exactly."""
    rng = np.random.default_rng(5)
    A = rng.normal(size=(40, 4)) * [1e-3, 1.0, 50.0, 0.2]
    return np.column_stack([A, 2 * A[:, 0] - 3 * A[:, 2]])


def test_rank_singular_values_and_condition_number_against_numpy(J):
    names = ["a", "b", "c", "d", "e"]
    ident = identifiability(J, names, preference=())
    s = np.linalg.svd(_unit(J), compute_uv=False)
    assert ident.rank == np.linalg.matrix_rank(_unit(J)) == 4 and ident.n_params == 5
    assert np.allclose(ident.singular_values, s, rtol=1e-12, atol=1e-14)
    assert ident.condition_number == pytest.approx(s[0] / s[3], rel=1e-10)
    # the redundant group is {a, c, e}: exactly one of them is left out, b and d always kept
    assert len(ident.unidentifiable) == 1 and ident.unidentifiable[0] in ("a", "c", "e")
    assert set(ident.identifiable) | set(ident.unidentifiable) == set(names) and ident.zero_columns == ()
    full = identifiability(J[:, :4], names[:4])
    s4 = np.linalg.svd(_unit(J[:, :4]), compute_uv=False)
    assert full.rank == 4 and full.unidentifiable == ()
    assert full.condition_number == pytest.approx(s4[0] / s4[-1], rel=1e-10)


def test_the_preference_order_decides_which_of_a_redundant_group_is_kept(J):
    names = ["j1.x", "base.y", "tool0.z", "j2.rx", "j3.x"]  # a, c, e redundant: j1.x, tool0.z, j3.x
    assert DEFAULT_PREFERENCE == ("base.*", "tool*.*")
    ident = identifiability(J, names)  # the default order: base, then tool, then the rest
    assert "tool0.z" in ident.identifiable and ident.unidentifiable in (("j1.x",), ("j3.x",))
    assert ident.identifiable[:2] == ("base.y", "tool0.z")  # taken class by class, in the preference's order
    first = identifiability(J, names, preference=("j3.*", "j1.*"))
    assert first.unidentifiable == ("tool0.z",) and first.identifiable[:2] == ("j3.x", "j1.x")


def test_prefer_stronger_is_off_by_default():
    """An exact tie (b = 2a: unit columns equal bit for bit): pivoted QR keeps the first of equal norms, and
    prefer_stronger the second, seen twice as strongly."""
    rng = np.random.default_rng(4)
    a, q = rng.normal(size=(2, 30))
    J = np.column_stack([a, 0.1 * q, 2.0 * a])
    assert np.array_equal(_unit(J)[:, 0], _unit(J)[:, 2])
    assert identifiability(J, "pqr", preference=()).unidentifiable == ("r",)
    assert identifiability(J, "pqr", preference=(), prefer_stronger=True).unidentifiable == ("p",)


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_prefer_stronger_keeps_the_column_the_data_see_most(order):
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(30, 2)).T
    cols = [a, 3.0 * a]  # equal after the unit scaling; the second is seen 3x as strongly
    J = np.column_stack([cols[order[0]], b, cols[order[1]]])
    names = ["p", "q", "r"]
    strong = names[0] if order[0] == 1 else names[2]
    ident = identifiability(J, names, preference=(), prefer_stronger=True)
    assert ident.rank == 2 and ident.identifiable.count(strong) == 1 and "q" in ident.identifiable
    # the nudge is 1e-9, far below the rank tolerance: the rank and singular values are the plain ones
    plain = identifiability(J, names, preference=())
    assert plain.rank == 2 and np.allclose(plain.singular_values, ident.singular_values, rtol=1e-12, atol=1e-14)


def test_zero_columns_are_relative_to_the_largest(J):
    names = ["a", "b", "c", "d"]
    K = J[:, :4].copy()
    big = np.linalg.norm(K, axis=0).max()
    K[:, 0] *= 0.9e-12 * big / np.linalg.norm(K[:, 0])  # below 1e-12 of the largest: not seen
    ident = identifiability(K, names)
    assert ident.zero_columns == ("a",) and ident.unidentifiable == ("a",) and ident.rank == 3
    # the singular values are those of the unit columns with the unseen one set to 0
    Ks = _unit(K)
    Ks[:, 0] = 0.0
    assert np.allclose(ident.singular_values, np.linalg.svd(Ks, compute_uv=False), rtol=1e-12, atol=1e-14)
    K[:, 0] *= 1.1 / 0.9  # 1.1e-12 of the largest: seen (the unit scaling makes it as good as any)
    seen = identifiability(K, names)
    assert seen.zero_columns == () and seen.rank == 4
    empty = identifiability(np.zeros((6, 2)), ["u", "v"])
    assert empty.rank == 0 and empty.zero_columns == ("u", "v") and empty.condition_number == np.inf
    assert empty.singular_values.tolist() == [0.0, 0.0]
    norows = identifiability(np.zeros((0, 2)), ["u", "v"])  # min(0, 2) = no singular values
    assert norows.rank == 0 and norows.unidentifiable == ("u", "v") and norows.singular_values.shape == (0,)


def test_rank_tolerance_is_relative_to_the_largest_singular_value():
    rng = np.random.default_rng(9)
    U = np.linalg.qr(rng.normal(size=(20, 3)))[0]
    J = U * [1.0, 1e-3, 1e-6]  # orthogonal columns: unit scaling makes them all 1; tilt the third toward the first
    J[:, 2] = U[:, 0] + 1e-6 * U[:, 2]  # its unit column differs from column 0 by ~1e-6
    s = np.linalg.svd(_unit(J), compute_uv=False)
    assert 1e-7 < s[-1] / s[0] < 1e-5
    assert identifiability(J, "xyz", tol=1e-8).rank == 3
    assert identifiability(J, "xyz", tol=1e-5).rank == 2
    # the default 1e-8 (relative to s_1 = sqrt 2 here): a unit column 2e-8 away from another is still counted
    u0, u1 = U[:, 0], U[:, 1]
    K = np.column_stack([u0, u0 + 2e-8 * u1])
    assert identifiability(K, "uv").rank == identifiability(K, "uv", tol=1e-8).rank == 2
    assert identifiability(K, "uv", tol=2e-8).rank == 1


def test_drift_helpers():
    assert drift_parameter("elbow_joint.ry@temperature_C^2") == "elbow_joint.ry"
    assert drift_parameter("base.z") is None
    names = ["base.z", "base.z@T^1", "j.x", "j.x@T^2"]
    x = np.array([1.0, 2.0, 3.0, 4.0])
    pt = identification_point(names, x)
    assert pt.tolist() == [1.0, 0.0, 3.0, 0.0] and x.tolist() == [1.0, 2.0, 3.0, 4.0]  # a copy


def test_frozen_joints_by_range():
    Q = np.array([[0.0, 0.0, 0.0, 1.0],
                  [0.5, 4e-4, 0.0, 1.0 + 2e-3],
                  [-0.5, 9e-4, 1e-3, 1.0]])
    names = ["j1", "j2", "j3", "j4"]
    got = frozen_joints(Q, names)
    assert [n for n, _ in got] == ["j2"]  # j3 moves exactly 1e-3 (not below), j4 2e-3, j1 1 rad
    assert got[0][1] == pytest.approx(9e-4, abs=1e-18) and isinstance(got[0][1], float)
    assert [n for n, _ in frozen_joints(Q, names, min_range_rad=0.01)] == ["j2", "j3", "j4"]
    one = frozen_joints(Q[0], names)  # one configuration: nothing moves
    assert [n for n, _ in one] == names and all(r == 0.0 for _, r in one)


def test_an_identifiability_result_cannot_be_changed(J):
    """Solutions and notices share it: a frozen record."""
    import dataclasses

    ident = identifiability(J, "abcde")
    with pytest.raises(dataclasses.FrozenInstanceError):
        ident.rank = 5


def test_drift_coefficients_left_out_and_those_of_a_parameter_not_estimated():
    """tests/test_drift.py's construction (p = a + 0.01 b, slopes' columns J_k c): p's slope is left out, and the
    singular values are those of the unit columns with its column set to 0; a slope whose parameter is not among
    the names (held fixed) is an ordinary column."""
    rng = np.random.default_rng(8)
    n = 200
    a, b, c = rng.normal(size=n), rng.normal(size=n), rng.uniform(-5, 5, n)
    p = a + 0.01 * b
    J = np.column_stack([a, b, p, a * c, p * c])
    ident = identifiability(J, ["base.z", "base.y", "p.z", "base.z@T^1", "p.z@T^1"])
    assert ident.follow_parameter == ("p.z@T^1",) and ident.rank == 3
    Js = _unit(J)
    Js[:, 4] = 0.0
    assert np.allclose(ident.singular_values, np.linalg.svd(Js, compute_uv=False), rtol=1e-12, atol=1e-14)
    held = identifiability(np.column_stack([a, b, p * c]), ["base.z", "base.y", "p.z@T^1"])
    assert held.rank == 3 and held.follow_parameter == () and held.unidentifiable == ()


def test_small_cases_one_row_one_direction_and_an_unseen_preferred_class():
    rng = np.random.default_rng(6)
    a, b = rng.normal(size=(2, 12))
    twice = identifiability(np.column_stack([a, -3 * a]), "pq")  # one direction: s = (sqrt 2, 0)
    assert twice.rank == 1 and twice.condition_number == pytest.approx(1.0, rel=1e-12)
    unseen_q = identifiability(np.column_stack([a, 0 * a]), "pq")  # s = (1, 0): the kept direction's is 1
    assert unseen_q.rank == 1 and unseen_q.condition_number == pytest.approx(1.0, rel=1e-12)
    one_row = identifiability(np.array([[1.0, 2.0]]), "pq")  # one measured component: rank 1
    assert one_row.rank == 1 and len(one_row.unidentifiable) == 1
    # the preferred class (base.*) unseen: the next classes still decide
    unseen = identifiability(np.column_stack([np.zeros(12), a, b]), ["base.x", "j.x", "j.y"])
    assert unseen.rank == 2 and unseen.unidentifiable == ("base.x",)


# -- pivoted_qr: scipy.linalg.qr's LAPACK routine loaded alone, the same bytes ------------------------------------------
def _scipy_qr(A):
    import scipy.linalg as sla

    _, R, piv = sla.qr(A, mode="economic", pivoting=True)
    return R, piv


@pytest.mark.parametrize("shape", [(1, 1), (7, 3), (3, 7), (240, 48), (600, 30), (48, 48)])
def test_pivoted_qr_is_scipy_linalg_qr_to_the_last_bit(shape):
    from kinecal.problems import identifiability as idm

    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    A = rng.normal(size=shape) * np.geomspace(1e-3, 1e2, shape[1])
    if shape[1] > 3:  # a redundant column and a duplicate: the ties a base set meets
        A[:, -1] = 2 * A[:, 0] - 3 * A[:, 2]
        A[:, -2] = A[:, 1]
    for M in (A, np.asfortranarray(A), A[:, ::-1]):  # C order, Fortran order, a strided view
        before = M.copy()
        R, piv = idm.pivoted_qr(M)
        R0, piv0 = _scipy_qr(M)
        assert idm._geqp3() is not None  # the direct path ran, not the fallback
        assert R.shape == R0.shape and R.dtype == R0.dtype and R.tobytes() == R0.tobytes()
        assert piv.dtype == piv0.dtype and piv.tolist() == piv0.tolist()
        assert np.array_equal(M, before)  # the input is not overwritten
    # and what it is: A[:, piv] = Q R with R upper triangular, |R_kk| non-increasing (independent of scipy)
    R, piv = idm.pivoted_qr(A)
    d = np.abs(np.diag(R))
    assert np.all(np.diff(d) <= 1e-12 * d[0]) and np.allclose(np.tril(R, -1), 0)
    assert np.allclose(np.linalg.svd(R, compute_uv=False), np.linalg.svd(A, compute_uv=False), rtol=1e-10,
                       atol=1e-12 * d[0])
    assert sorted(piv.tolist()) == list(range(shape[1]))
    assert np.allclose(R.T @ R, A[:, piv].T @ A[:, piv], rtol=1e-10, atol=1e-10 * d[0] ** 2)  # Q'Q = I


def test_pivoted_qr_input_errors_and_fallback_match_scipy(monkeypatch):
    from kinecal.problems import identifiability as idm

    A = np.random.default_rng(0).normal(size=(9, 4))
    bad = A.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="infs or NaNs"):
        idm.pivoted_qr(bad)
    with pytest.raises(ValueError, match="infs or NaNs"):
        _scipy_qr(bad)
    R0, piv0 = _scipy_qr(A)
    monkeypatch.setattr(idm, "_GEQP3", [None])  # the extension file not found: scipy.linalg.qr itself
    R, piv = idm.pivoted_qr(A)
    assert R.tobytes() == R0.tobytes() and piv.tolist() == piv0.tolist()
    for odd in (np.zeros((0, 3)), A.astype(np.float32)):  # empty, single precision: scipy's own handling
        R, piv = idm.pivoted_qr(odd)
        R0, piv0 = _scipy_qr(odd)
        assert R.shape == R0.shape and R.dtype == R0.dtype and np.array_equal(R, R0) and piv.tolist() == piv0.tolist()


def test_pivoted_qr_falls_back_when_the_wrapper_call_does_not_fit(monkeypatch):
    """A scipy whose dgeqp3 wrapper takes other arguments: the call's TypeError sends this and later calls to
    scipy.linalg.qr (the same numbers), never to the user."""
    from kinecal.problems import identifiability as idm

    def other_signature(*a, **k):
        raise TypeError("dgeqp3() got an unexpected keyword argument 'lwork'")

    state = [other_signature]
    monkeypatch.setattr(idm, "_GEQP3", state)
    A = np.random.default_rng(1).normal(size=(7, 5))
    R, piv = idm.pivoted_qr(A)
    R0, piv0 = _scipy_qr(A)
    assert R.tobytes() == R0.tobytes() and piv.tolist() == piv0.tolist()
    assert state == [None]


def test_pivoted_qr_leaves_no_scipy_submodule_without_its_package():
    """In a fresh process: pivoted_qr loads scipy's LAPACK extension alone, and sys.modules holds no scipy module
    afterwards (a submodule filed without its package), and scipy.linalg imported later works and agrees."""
    import subprocess
    import sys

    code = ("import sys, numpy as np\n"
            "from kinecal.problems import identifiability as idm\n"
            "A = np.random.default_rng(1).normal(size=(20, 6))\n"
            "R, piv = idm.pivoted_qr(A)\n"
            "assert idm._geqp3() is not None\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))\n"
            "import scipy.linalg\n"
            "R0, piv0 = scipy.linalg.qr(A, mode='r', pivoting=True)\n"
            "print(R.tobytes() == R0[:6].tobytes() and piv.tolist() == piv0.tolist())\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:2] == ["[]", "True"], r.stdout
