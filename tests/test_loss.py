"""problems/loss.py against independent references: scipy.stats' chi-square quantiles for the default constants,
finite differences of the documented rho(s) for the weights; the parser's accepted and refused forms. Written for
the mutants mutmut left alive with tests/test_robust.py alone (tests/MUTANTS.md)."""
from dataclasses import FrozenInstanceError

import numpy as np
import pytest
from scipy.stats import chi2

from kinecal.problems import Loss, LossError, parse_loss


@pytest.mark.parametrize("kind,q", [("huber", 0.95), ("cauchy", 0.99)])
def test_default_constants_are_the_chi_square_quantiles_of_the_row(kind, q):
    m = np.arange(1, 7)
    assert np.allclose(Loss(kind).constant(m), np.sqrt(chi2.ppf(q, m)), rtol=1e-12)
    # the module docstring's numbers (m = 3 and 6)
    assert np.round(Loss(kind).constant(np.array([3, 6])), 2).tolist() == ([2.80, 3.55] if kind == "huber"
                                                                            else [3.37, 4.10])
    assert Loss(kind, 2.5).constant(np.array([3, 6])).tolist() == [2.5, 2.5]  # a given constant is in noise sd


@pytest.mark.parametrize("kind,q", [("huber", 0.95), ("cauchy", 0.99)])
def test_the_tabled_constants_are_scipys_and_other_row_sizes_still_computed(kind, q):
    """The table that spares a command scipy.special's import holds scipy's own values (to the last bits a scipy
    release may move), and a row of more than 6 components (not in the table) still gets its chi quantile."""
    from scipy.special import gammaincinv

    from kinecal.problems.loss import _CHI_QUANTILES

    assert sorted(_CHI_QUANTILES[q]) == list(range(1, 7))
    for m, c in _CHI_QUANTILES[q].items():
        assert c == pytest.approx(np.sqrt(2.0 * gammaincinv(m / 2.0, q)), rel=1e-14, abs=0)
    big = np.array([7, 12])
    assert np.allclose(Loss(kind).constant(big), np.sqrt(chi2.ppf(q, big)), rtol=1e-12)


def _rho(kind, s, C):
    """rho(s) as the module docstring states it."""
    if kind == "huber":
        return np.where(s <= C, s ** 2 / 2, C * s - C ** 2 / 2)
    return C ** 2 / 2 * np.log1p((s / C) ** 2)


@pytest.mark.parametrize("kind", ["huber", "cauchy"])
def test_weights_are_rho_prime_over_s(kind):
    """Iteratively reweighted least squares needs w(s) = rho'(s) / s: checked by central differences of rho."""
    s = np.array([0.3, 1.0, 2.0, 3.0, 5.0, 20.0])
    for m, loss in ((3, Loss(kind)), (6, Loss(kind)), (3, Loss(kind, 1.7))):
        C = float(loss.constant(m))
        h = 1e-6
        ref = (_rho(kind, s + h, C) - _rho(kind, s - h, C)) / (2 * h) / s
        assert np.allclose(loss.weights(s, m), ref, rtol=1e-7), (kind, m)
    # default: three components per row (a position)
    assert np.array_equal(Loss(kind).weights(s), Loss(kind).weights(s, 3))
    assert Loss(kind).weights(np.array([0.0]))[0] == 1.0  # a zero residual keeps its full weight
    assert np.array_equal(Loss("l2").weights(s), np.ones_like(s))


@pytest.mark.parametrize("text,expected,shown", [
    ("l2", Loss("l2"), "l2"), (" L2 ", Loss("l2"), "l2"), ("", Loss("l2"), "l2"), (None, Loss("l2"), "l2"),
    ("huber", Loss("huber"), "huber"), ("huber:2", Loss("huber", 2.0), "huber:2"),
    ("cauchy:0.5", Loss("cauchy", 0.5), "cauchy:0.5"), ("cauchy:2.385", Loss("cauchy", 2.385), "cauchy:2.385"),
    ("trim:2", Loss("trim", 2.0), "trim:2"), ("trim:0.1", Loss("trim", 0.1), "trim:0.1")])
def test_parse_and_show_round_trip(text, expected, shown):
    """What result.json records (str of the loss) is what parses back to the same loss."""
    loss = parse_loss(text)
    assert loss == expected and str(loss) == shown and parse_loss(str(loss)) == loss
    assert str(Loss("l2", 2.0)) == "l2"  # l2 has no constant to show


@pytest.mark.parametrize("text,msg", [
    ("cauchy:0", r"^--loss cauchy:0: the constant must be positive$"),
    ("huber:-1", r"^--loss huber:-1: the constant must be positive$"),
    ("huber:inf", r"^--loss huber:inf: the constant must be positive$"),
    ("huber:x", r"^--loss huber:x: the constant after ':' must be a number \(in noise sd\)$"),
    ("trim:0", r"^--loss trim:0: trim count must be a positive finite number$"),
    ("trim:-1", r"^--loss trim:-1: trim count must be a positive finite number$"),
    ("trim:inf", r"^--loss trim:inf: trim count must be a positive finite number$"),
    ("trim:x", r"^--loss trim:x: trim needs a row count or fraction, e.g. trim:3 or trim:0.1$"),
    ("l2:1", r"^unknown loss 'l2:1': use l2, huber\[:C\], cauchy\[:C\] or trim:K$")])
def test_refused_forms_say_why_in_one_line(text, msg):
    with pytest.raises(LossError, match=msg):
        parse_loss(text)


def test_a_loss_is_an_immutable_value():
    loss = parse_loss("cauchy:3")
    with pytest.raises(FrozenInstanceError):
        loss.c = 1.0
    assert {loss: 1}[Loss("cauchy", 3.0)] == 1  # hashable, equal by value
