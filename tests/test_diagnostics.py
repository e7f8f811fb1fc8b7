"""solvers/diagnostics.py on small Jacobians built here with a known redundancy (which column is which combination
of which): the null-space texts against the construction's null vector (closed form), read back into numbers and
checked against J v = 0; what absorbs a parameter against the combination that built its column, in the
unit-scaled coefficients the docstring defines. Written for the mutants mutmut left alive (tests/MUTANTS.md)."""

import numpy as np
import pytest

from kinecal.solvers.diagnostics import confounded_with, null_space_combinations


def _with_dependent_column(A, v):
    """A plus one column c with [A, c] v = 0 exactly (v[-1] != 0): c = -(A v[:-1]) / v[-1]."""
    v = np.asarray(v, float)
    return np.column_stack([A, -(A @ v[:-1]) / v[-1]])


def _read(txt, names):
    """The vector a text like ``'c - 0.667*a + 0.333*e'`` stands for (coefficient 1 where none is written)."""
    s = txt if txt.startswith("- ") else "+ " + txt
    tokens = s.split(" ")
    assert len(tokens) % 2 == 0, txt
    v = np.zeros(len(names))
    for sign, term in zip(tokens[0::2], tokens[1::2]):
        assert sign in "+-", txt
        coef, _, name = term.rpartition("*")
        v[names.index(name)] = (1.0 if sign == "+" else -1.0) * (float(coef) if coef else 1.0)
    return v


@pytest.fixture
def A():
    """40 rows, 4 columns of very different scales (metres vs radians)."""
    return np.random.default_rng(5).normal(size=(40, 4)) * [1e-3, 1.0, 50.0, 0.2]


def test_one_null_direction_is_the_constructions_in_parameter_units(A):
    names = ["a", "b", "c", "d", "e"]
    # e = 2 a - 3 c: the null vector (2, 0, -3, 0, -1), scaled so its largest entry is 1, sorted by size
    J = _with_dependent_column(A, [2, 0, -3, 0, -1])
    out = null_space_combinations(J, names)
    assert len(out) == 1
    assert out[0] in ("c - 0.667*a + 0.333*e", "- c + 0.667*a - 0.333*e")
    v = _read(out[0], names)
    assert np.linalg.norm(J @ v) < 1e-3 * np.linalg.norm(J, axis=0) @ np.abs(v)  # 3 significant digits
    # a full-rank J has no null direction
    assert null_space_combinations(A, names[:4]) == []


def test_two_null_directions_span_the_null_space(A):
    names = ["a", "b", "c", "d", "e", "f"]
    J = _with_dependent_column(_with_dependent_column(A, [1, 1, 0, 0, -1]), [0, 0, 1, 4, 0, 2])
    out = null_space_combinations(J, names)
    assert len(out) == J.shape[1] - np.linalg.matrix_rank(J) == 2
    for txt in out:
        v = _read(txt, names)
        assert np.abs(v).max() == 1.0
        assert np.linalg.norm(J @ v) < 1e-3 * np.linalg.norm(J, axis=0) @ np.abs(v)
    # the two texts are independent directions
    assert np.linalg.matrix_rank(np.array([_read(t, names) for t in out])) == 2


def test_coefficients_of_one_small_ones_and_the_sort_order():
    rng = np.random.default_rng(1)
    B = rng.normal(size=(30, 4))
    names = ["p", "q", "r", "s", "t"]
    # coefficients: one exactly 1 (no factor), 0.9985 (written: differs from 1 by more than 1e-3), 1.5e-6 (kept:
    # above 1e-6), 0.5; the last column's -1 ties the largest in size: the positive of the two comes first
    J = _with_dependent_column(B, [0.9985, 1.5e-6, 0.5, 1.0, -1.0])
    (txt,) = null_space_combinations(J, names)
    assert txt in ("s - t + 0.998*p + 0.5*r + 1.5e-06*q", "t - s - 0.998*p - 0.5*r - 1.5e-06*q")
    # 0.9995 differs from 1 by less than 1e-3: written without a factor; 5e-7 is dropped (below 1e-6)
    J = _with_dependent_column(B, [0.9995, 5e-7, 0.5, 1.0, -1.0])
    (txt,) = null_space_combinations(J, names)
    assert txt in ("s - t + p + 0.5*r", "t - s - p - 0.5*r")


def test_max_terms_keeps_the_largest():
    rng = np.random.default_rng(2)
    B = rng.normal(size=(30, 7))
    names = list("abcdefgh")
    J = _with_dependent_column(B, [0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 1.0])
    (six,) = null_space_combinations(J, names)
    assert six in ("h + 0.9*a + 0.8*b + 0.7*c + 0.6*d + 0.5*e", "- h - 0.9*a - 0.8*b - 0.7*c - 0.6*d - 0.5*e")
    (two,) = null_space_combinations(J, names, max_terms=2)
    assert two in ("h + 0.9*a", "- h - 0.9*a")


def test_zero_column_and_the_rank_tolerance(A):
    names = ["a", "b", "c", "d", "z"]
    # a column that is exactly zero is a null direction on its own (no division by its zero norm)
    assert null_space_combinations(np.column_stack([A, np.zeros(40)]), names) in (["z"], ["- z"])
    # a column that is a combination up to 1e-6 of its size: above tol = 1e-8, below tol = 1e-4
    rng = np.random.default_rng(3)
    c = A[:, 0] / np.linalg.norm(A[:, 0]) + A[:, 1] / np.linalg.norm(A[:, 1])
    c = c + 1e-6 * rng.normal(size=40) / np.sqrt(40)
    J = np.column_stack([A, c])
    s = np.linalg.svd(J / np.linalg.norm(J, axis=0), compute_uv=False)
    assert 1e-8 < s[-1] / s[0] < 1e-4  # the construction does what it says
    assert null_space_combinations(J, names) == []
    (txt,) = null_space_combinations(J, names, tol=1e-4)
    v = _read(txt, names)
    # in parameter units: a / |A_a| + b / |A_b| - z, scaled to a largest entry of 1
    n = np.linalg.norm(A, axis=0)
    ref = np.array([1 / n[0], 1 / n[1], 0, 0, -1]) * n[0]
    assert np.allclose(v * np.sign(v[0]), ref, rtol=2e-3, atol=1e-5)


def _scaled_coefficients(J, target, coef):
    """The docstring's coefficients: target column = sum_i coef_i J_i, in unit columns c_i = coef_i |J_i| / |J_t|."""
    n = np.linalg.norm(J, axis=0)
    return {i: a * n[i] / n[target] for i, a in coef.items()}


def test_confounded_with_orders_by_the_unit_scaled_combination():
    rng = np.random.default_rng(4)
    B = rng.normal(size=(50, 5)) * [1e-3, 2.0, 5e-3, 3.0, 1.0]  # column norms below and above 1
    names = ["a", "b", "c", "d", "e", "t"]
    coef = {0: 100.0, 1: -0.7, 2: 2.5, 3: 0.02}  # e takes no part
    J = np.column_stack([B, B[:, list(coef)] @ list(coef.values())])
    c = _scaled_coefficients(J, 5, coef)
    order = [names[i] for i in sorted(c, key=lambda i: -abs(c[i]))]
    assert order[:3] != ["a", "b", "c"]  # the construction's raw order is not the answer
    assert confounded_with(J, names, "t") == order[:3]
    assert confounded_with(J, names, "t", limit=2) == order[:2]
    assert confounded_with(J, names, "t", limit=10) == order  # e's coefficient (0) is left out
    # restricted to the identifiable ones: the combination of those alone (least squares), the target never a partner
    sub = ["a", "c", "e", "t"]
    idx = [names.index(n) for n in sub if n != "t"]
    Js = J / np.linalg.norm(J, axis=0)
    ref = np.linalg.lstsq(Js[:, idx], Js[:, 5], rcond=None)[0]
    want = [names[idx[i]] for i in np.argsort(-np.abs(ref)) if abs(ref[i]) > 1e-3]
    assert confounded_with(J, names, "t", identifiable=sub) == want[:3]
    assert "t" not in confounded_with(J, names, "t", identifiable=names, limit=10)


def test_confounded_with_drops_contributions_below_1e_3():
    rng = np.random.default_rng(6)
    B = rng.normal(size=(50, 3))
    n = np.linalg.norm(B, axis=0)
    names = ["a", "b", "c", "t"]
    # unit-scaled coefficients 1, 1.5e-3 (kept) and 5e-4 (dropped) relative to the target's norm
    t = B[:, 0] / n[0] + 1.5e-3 * B[:, 1] / n[1] + 5e-4 * B[:, 2] / n[2]
    J = np.column_stack([B, t])
    c = _scaled_coefficients(J, 3, {0: 1 / n[0], 1: 1.5e-3 / n[1], 2: 5e-4 / n[2]})
    assert 1e-3 < abs(c[1]) < 2e-3 and abs(c[2]) < 1e-3
    assert confounded_with(J, names, "t", limit=5) == ["a", "b"]
    # a zero column among the candidates: no division by zero, and it absorbs nothing
    J0 = np.column_stack([B, np.zeros(50), t])
    assert confounded_with(J0, ["a", "b", "c", "z", "t"], "t", limit=5) == ["a", "b"]


def test_the_default_rank_tolerance_is_1e_8_of_the_largest_singular_value():
    # four columns around one common direction: the largest singular value of the unit columns is about 2.2, the
    # next about 0.37, so a threshold relative to s_0 differs from one relative to s_1 or to 1 / s_0
    rng = np.random.default_rng(8)
    g = rng.normal(size=40)
    g /= np.linalg.norm(g)
    B = np.column_stack([g + 0.3 * rng.normal(size=40) / np.sqrt(40) for _ in range(4)]) * [1e-3, 1.0, 50.0, 0.2]
    names = ["a", "b", "c", "d", "e"]
    u = B[:, 0] / np.linalg.norm(B[:, 0]) + B[:, 1] / np.linalg.norm(B[:, 1])
    d = rng.normal(size=40)
    d -= B @ np.linalg.lstsq(B, d, rcond=None)[0]  # off the other columns: the smallest singular value grows with eps

    def with_ratio(target):
        """J whose unit-column singular values have s_min / s_0 = target (it is linear in eps)."""
        def ratio(eps):
            J = np.column_stack([B, u + eps * d])
            s = np.linalg.svd(J / np.linalg.norm(J, axis=0), compute_uv=False)
            return J, s
        J, s = ratio(1e-6 * target / (ratio(1e-6)[1][-1] / ratio(1e-6)[1][0]))
        assert abs(s[-1] / s[0] / target - 1) < 0.1 and s[0] ** 2 > 4 and s[1] < 0.2 * s[0]
        return J

    J = with_ratio(1.5e-8)
    assert null_space_combinations(J, names) == []  # above 1e-8 s_0: full rank
    assert len(null_space_combinations(J, names, tol=2e-8)) == 1
    assert len(null_space_combinations(with_ratio(0.5e-8), names)) == 1  # below: a null direction
