"""Hand-written mutants that the suite must kill (issue 24): each is applied to a copy of the package, and the tests
named with it must then fail.

Each mutant is a textual replacement in one file of the package that must match exactly once (an edit of the code
that moves the anchor makes this test fail loudly: update the anchor, not the check). The copy is laid out as the
installed package (`<tmp>/kinecal/{models,problems,solvers,studies}`) and put first on PYTHONPATH, so that
`import kinecal.solvers` reads the mutant and not the editable install; the tests themselves run from this tests/
folder. A mutant is killed when pytest reports failed tests (exit status 1); a collection or usage error (2, 4) or a
copy that did not shadow the install (7) fails this test.

    python -m pytest tests/test_mutants.py -k hessian     # one mutant
`make mutation` runs mutmut over solvers/, problems/ and studies/calibration.py; tests/MUTANTS.md lists what survived.
"""
import os
import shutil
import subprocess
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PACKAGES = ("models", "problems", "solvers", "studies")
REF = "tests/test_references.py::"

# name: (file, exact text, replacement, tests that must fail); or ([(file, text, replacement), ...], None, None, tests)
MUTANTS = {
    "posterior_covariance_x0.01": (
        "solvers/least_squares.py",
        "cov = Hinv if has_prior else sigma2 * Hinv",
        "cov = 0.01 * Hinv if has_prior else sigma2 * Hinv",
        [REF + "test_map_covariance_is_the_inverse_of_the_gauss_newton_hessian_from_finite_differences"]),
    "least_squares_covariance_x0.01": (
        "solvers/least_squares.py",
        "cov = Hinv if has_prior else sigma2 * Hinv",
        "cov = Hinv if has_prior else 0.01 * sigma2 * Hinv",
        ["tests/test_calibration.py::test_reported_standard_errors_match_monte_carlo_spread"]),
    "failed_solve_exit_2": (
        "studies/cli.py",
        "        error(e)\n        return 3\n    except WorkerDied as e:",
        "        error(e)\n        return 2\n    except WorkerDied as e:",
        [REF + "test_a_solve_that_does_not_converge_exits_3_and_writes_no_result"]),
    "compensation_no_smoothness_no_warm_start": (
        [("problems/inverse_compensation.py", "smooth = 0.5 * w_s * ca.dot(d_prev, d_prev)",
          "smooth = 0.0 * w_s * ca.dot(d_prev, d_prev)"),
         ("solvers/compensation.py", "x0 = Q[i] if (prev is None or not self.trajectory) else prev + (Q[i] - Q[i - 1])",
          "x0 = Q[i]")],
        None, None,
        [REF + "test_trajectory_compensation_with_freedom_satisfies_its_optimality_conditions"]),
    "report_prediction_x1.3": (
        "studies/report.py",
        "pos_new_mm=floor * grow)",
        "pos_new_mm=1.3 * floor * grow)",
        [REF + "test_report_predicted_held_out_accuracy_matches_achieved_on_many_new_poses"]),
    "single_point_noise_x3": (
        "studies/single_point.py",
        "    out = np.empty_like(T_true)\n",
        "    dax, dang, dp = 3 * dax, 3 * dang, 3 * dp\n    out = np.empty_like(T_true)\n",
        [REF + "test_single_point_monte_carlo_reproduces_the_report_tables"]),
    "prior_on_fixed_parameters_only_is_a_posterior": (
        "solvers/least_squares.py",
        "has_prior = spec.prior_sd is not None and np.any(prob.prec[free] > 0)",
        "has_prior = spec.prior_sd is not None",
        ["tests/test_least_squares.py::test_a_prior_on_fixed_parameters_only_is_no_prior"]),
    "silent_robust_fall_back": (
        "solvers/robust.py",
        "return replace(res, notices=res.notices + (note,), row_weights=np.ones(N))",
        "return replace(res, row_weights=np.ones(N))",
        ["tests/test_robust.py::test_a_failed_first_reweighted_solve_falls_back_to_least_squares_and_says_so"]),
    "ipopt_hessian_x3": (
        "solvers/least_squares.py",
        "_out(res[0], (n, n))[:] = prob.fgh(_in(arg[0]))[2]",
        "_out(res[0], (n, n))[:] = 3 * prob.fgh(_in(arg[0]))[2]",
        [REF + "test_ipopt_with_the_gauss_newton_hessian_takes_the_gauss_newton_steps"]),
}


def mutated_copy(dst, file, old=None, new=None):
    """The package copied to dst/kinecal with `old` replaced by `new` in `file` (which must hold it exactly once);
    `file` may instead be a list of (file, old, new) edits."""
    for p in PACKAGES:
        shutil.copytree(os.path.join(ROOT, p), os.path.join(dst, "kinecal", p),
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for f, o, n in (file if isinstance(file, list) else [(file, old, new)]):
        path = os.path.join(dst, "kinecal", f)
        with open(path) as fh:
            src = fh.read()
        count = src.count(o)
        assert count == 1, f"mutant anchor found {count} times in {f} (expected once): {o!r}"
        with open(path, "w") as fh:
            fh.write(src.replace(o, n))
    return dst


def run_tests_on(copy, tests, timeout=300):
    """(exit status, output) of pytest on `tests` with the package copy first on the path; 7 if the copy did not
    shadow the installed package."""
    code = ("import sys, kinecal.solvers, kinecal.studies\n"
            f"copy = {os.path.join(copy, 'kinecal')!r}\n"
            "if not all(m.__file__.startswith(copy) for m in (kinecal.solvers, kinecal.studies)): sys.exit(7)\n"
            "import pytest\n"
            f"sys.exit(pytest.main(['-q', '-x', '-p', 'no:cacheprovider', *{list(tests)!r}]))\n")
    env = dict(os.environ, PYTHONPATH=copy + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=timeout)
    return p.returncode, p.stdout[-3000:] + p.stderr[-2000:]


@pytest.mark.parametrize("name", list(MUTANTS))
def test_mutant_is_killed(name, tmp_path):
    file, old, new, tests = MUTANTS[name]
    copy = mutated_copy(str(tmp_path), file, old, new)
    status, out = run_tests_on(copy, tests)
    assert status != 7, "the copy did not shadow the installed kinecal"
    assert status == 1, f"mutant {name} survived (pytest exit {status}):\n{out}"


def test_the_copy_without_a_mutant_passes(tmp_path):
    """The harness itself: the same copy with a no-op edit passes the cheapest of the tests above (so a killed
    mutant is the mutant's doing, not the copy's)."""
    anchor = MUTANTS["ipopt_hessian_x3"][1]
    copy = mutated_copy(str(tmp_path), "solvers/least_squares.py", anchor, anchor)
    status, out = run_tests_on(copy, MUTANTS["ipopt_hessian_x3"][3])
    assert status == 0, out
