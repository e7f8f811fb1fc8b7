"""The linearised cross-validation score of the nested prior choice (``prior_score='linearised'``) against the exact
one (inner refits), and the option through the CLI, a config file and result.json.

Why they must agree to second order: for a candidate prior precision P the linearised score takes, in each inner
fold, one Gauss-Newton step from the fold's fit x_f, dx = -(J'WJ + P)^-1 (J'W r + P (x_f - mu)), and the held-out
residuals r_v + J_v dx. Both are exact for residuals linear in the parameters; what is neglected is the residuals'
curvature, r(x_f + D) = r + J D + O(k |D|^2 / sig) with D the distance to the candidate's exact fit and k the
kinematics' second derivative (about the reach, ~1 m, per rad^2 of angle errors: UR5). A row's scaled held-out
residual is O(1) and its change between candidates J D / sig is O(1) too, so the score's relative error is
O(k |D|^2 / sig) / O(|D| / sig) = O(k |D|) ~ 2 |D| [rad]: first order in the parameter errors (the estimate itself is
off by O(|D|^2)). With errors e and candidate widths within 10 e, |D| <= 10 e, so the bound is 2 x 10 e [rad]; and ten
times larger errors give about ten times the relative discrepancy (the tests check both, l2 loss: a robust loss's
weights are frozen at x_f, a first-order approximation of their own).
"""
import json

import numpy as np
import pytest

from kinecal.models import load_robot
from kinecal.problems import simulate
from kinecal.studies.calibration import PRIOR_LADDER, CalibrateOptions, Calibrator, _linear_score

CHAIN = None


def _chain():
    global CHAIN
    if CHAIN is None:
        CHAIN = load_robot("ur5")
    return CHAIN


def _rows(e_mm, n=12, kind="position", seed=3):
    """UR5 rows with every parameter perturbed by sd e (mm on lengths, mrad on angles) and noise sd e / 50."""
    chain = _chain()
    rng = np.random.default_rng(seed)
    Q = simulate.random_configurations(chain, n, rng)
    truth = simulate.perturbed_parameters(chain, e_mm * 1e-3, e_mm * 1e-3, rng)
    nz = e_mm * 1e-3 / 50
    rows = simulate.measure(chain, Q, truth, kind, nz, nz, rng)
    return rows, (nz, nz if kind == "pose" else 1.0)


def _choose(rows, sig, mode, loss="l2"):
    cfg = CalibrateOptions(robot="ur5", measure=rows.kind, prior_score=mode, loss=loss)
    return Calibrator(_chain(), rows.kind, cfg, lambda *a, **k: None).choose_prior(rows, sig)


def _relative(table, e_mm):
    """{(L / e, A / e): score} of a choose_prior table, widths relative to the errors' sd."""
    out = {}
    for k, v in table.items():
        if k != "frames only":
            L, A = k.replace(" mm", "").replace(" mrad", "").split(", ")
            out[(round(float(L) / e_mm, 6), round(float(A) / e_mm, 6))] = v
    return out


def test_the_linearised_score_agrees_with_the_exact_one_to_first_order_in_the_errors():
    """12 position rows (leave-one-out inner folds, the prior decides), l2: per candidate within 10 e of the errors
    (both tables scored it), |linearised - exact| / exact <= 2 x 10 e [rad] (module docstring); at ten times the
    errors the discrepancy grows about tenfold (between 3x and 30x: first order, not rounding, not a constant bias);
    and the two choices are the same pair."""
    disc = {}
    for e in (0.01, 0.1):
        rows, sig = _rows(e)
        (ce, te), (cl, tl) = _choose(rows, sig, "exact"), _choose(rows, sig, "linearised")
        assert ce == cl, e  # the same widths chosen
        ex, li = _relative(te, e), _relative(tl, e)
        disc[e] = {k: abs(li[k] - ex[k]) / ex[k] for k in ex.keys() & li.keys()
                   if 0.1 <= min(k) and max(k) <= 10 and ex[k] < np.inf}
        assert len(disc[e]) >= 4, (e, sorted(ex), sorted(li))
        bound = 2 * 10 * e * 1e-3
        assert max(disc[e].values()) <= bound, (e, disc[e])
    common = [k for k in disc[0.01].keys() & disc[0.1].keys() if disc[0.01][k] > 1e-9]  # (not a linearisation point)
    assert common
    growth = max(disc[0.1][k] for k in common) / max(disc[0.01][k] for k in common)
    assert 3 <= growth <= 30, (growth, disc)


def test_at_its_own_fit_the_linear_model_reproduces_the_exact_losses():
    """An identity of the construction, whatever the curvature: at the exact inner fit of a width pair (l2, the
    Gauss-Newton step from a converged fit is zero) the linear model's per-row held-out losses are the exact ones,
    |p_err|^2 / sig_p^2 + |r_err|^2 / mean(sig_r^2), here with three different rotation levels (pose data, errors of
    1 mm / 1 mrad); relative 1e-6 (the fit's own convergence, 1e-10 of the objective)."""
    from kinecal.studies.calibration import errors

    rows, _ = _rows(1.0, n=20, kind="pose")
    sig = (2e-5, (1e-5, 2e-5, 4e-5))
    cal = Calibrator(_chain(), "pose", CalibrateOptions(robot="ur5", measure="pose", loss="l2"), lambda *a, **k: None)
    idx = np.arange(len(rows))
    tr, va = rows.subset(idx[idx % 4 != 0]), rows.subset(idx[idx % 4 == 0])
    fold = {"train": tr, "val": va, "frames": cal.frames_and_noise(tr, sig, backend="gn"), "omega": None, "x": None,
            "x_fit": None}
    sd = PRIOR_LADDER[6] * 1e-3  # 1 mm and 1 mrad
    x, ok, _ = cal.inner_fit(fold, sd, sd)
    assert ok
    fold["x_fit"] = x
    total, per_row = _linear_score([cal.linear_fold(fold, sig)], sd, sd)
    pos, rot = errors(_chain(), x, va)  # the reference: forward kinematics, not the residual Function
    ref = pos ** 2 / sig[0] ** 2 + rot ** 2 / np.mean(np.square(sig[1]))
    assert np.allclose(per_row, ref, rtol=1e-6, atol=0) and total == pytest.approx(ref.sum(), rel=1e-6)


def test_the_option_round_trips_through_the_cli_a_config_file_and_result_json(tmp_path, capsys):
    """--prior-score linearised and `prior-score = "linearised"` in a config file give the same result, recorded as
    prior.score in result.json ('exact' by default); a bad value in a config file is a
    one-line error naming the option and the choices, on the command line argparse's refusal (exit code 2)."""
    from kinecal.studies.cli import main
    from kinecal.studies.default_method import simulate_table

    data = str(tmp_path / "d.csv")
    simulate_table((1.0, 0.5), 20, "position", 0, data)
    common = ["calibrate", "--data", data, "--measure", "position"]
    assert main(common + ["--prior-score", "linearised", "--out", str(tmp_path / "flag")]) == 0
    (tmp_path / "c.toml").write_text(f'data = "{data}"\nmeasure = "position"\nprior-score = "linearised"\n')
    assert main(["calibrate", "--config", str(tmp_path / "c.toml"), "--out", str(tmp_path / "cfg")]) == 0
    a = json.load(open(tmp_path / "flag" / "result.json"))
    b = json.load(open(tmp_path / "cfg" / "result.json"))
    assert a["prior"]["score"] == "linearised" and a["prior"] == b["prior"] and a["parameters"] == b["parameters"]
    assert a["provenance"]["options"]["prior_score"] == "linearised"
    assert CalibrateOptions().prior_score == "exact"  # the default
    capsys.readouterr()
    (tmp_path / "bad.toml").write_text('prior_score = "fast"\n')
    assert main(["calibrate", "--config", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "--prior-score: 'fast' is not one of exact, linearised" in err and err.count("\n") == 1
    with pytest.raises(SystemExit) as e:  # the flag: argparse's own refusal, as for every option with choices
        main(common + ["--prior-score", "fast", "--out", str(tmp_path / "bad")])
    assert e.value.code == 2 and "invalid choice: 'fast'" in capsys.readouterr().err
