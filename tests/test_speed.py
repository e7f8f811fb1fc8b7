"""Issue 17 (speed): the compiled-code cache works whatever filesystems the cache folder and the system's temporary
folder are on, a failed compile is one warning line naming the compiler's error; PNG-only figures by default; the
vectorised rotation metrics equal the row-by-row ones."""
import errno
import os
import subprocess
import sys
import tempfile
import warnings

import casadi as ca
import numpy as np
import pytest

from kinecal.models import codegen as ev


def _fun(tag):
    x = ca.SX.sym("x", 3)
    return ca.Function(f"kc_test_{tag}", [x], [ca.sin(x) * x + ca.dot(x, x)])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty cache folder and an empty in-memory cache (every compile below is a miss first)."""
    d = tmp_path / "cache"
    monkeypatch.setenv("KINECAL_CACHE", str(d))
    monkeypatch.setattr(ev, "_COMPILED", ev.BoundedCache(8))
    monkeypatch.setattr(ev, "_WARNED", set())
    return d


def test_second_run_hits_the_cache_when_the_temporary_folder_is_on_another_filesystem(cache, tmp_path, monkeypatch):
    """The system's temporary folder on "another filesystem": os.replace raises EXDEV (as the kernel does) for any
    rename that is not inside the cache folder. The library must still land in the cache, and the next process
    (memory cache empty) must load it from disk instead of compiling again."""
    other = tmp_path / "other-fs-tmp"
    other.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(other))
    real_replace = os.replace
    root = str(cache)

    def replace(src, dst, *a, **k):
        inside = [os.path.abspath(p).startswith(root + os.sep) for p in (src, dst)]
        if not all(inside):
            raise OSError(errno.EXDEV, "Invalid cross-device link", src)
        return real_replace(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", replace)
    f = _fun("xdev")
    x = np.array([0.3, -1.2, 2.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error", ev.CompileWarning)  # a fallback would fail the test
        g1, info1 = ev.compiled(f)
        assert info1["compiled"] and info1["cache"] == "miss"
        ev._COMPILED.clear()  # a new process: only the disk cache is left
        g2, info2 = ev.compiled(f)
    assert info2["compiled"] and info2["cache"] == "disk"
    assert len(os.listdir(cache / "jit")) == 1  # the library, no temporary folder left beside it
    # the compiled functions are the expression: same values as CasADi's virtual machine, to rounding
    np.testing.assert_allclose(np.asarray(g2(x)).ravel(), np.asarray(f(x)).ravel(), rtol=1e-14, atol=1e-14)


def test_an_unloadable_library_in_the_cache_is_built_again(cache):
    """A truncated library, or one built on another machine, at the key's path (a cache folder shared by cluster
    workers): rebuilt and loaded, never a traceback and never a silent fallback."""
    f = _fun("broken")
    lib = os.path.join(ev.cache_dir(), f"kc_{ev._build_key(f, os.environ.get('CC', 'gcc'))}.so")
    with open(lib, "wb") as fh:  # before any load: a library already loaded in this process is reused by path
        fh.write(b"\x7fELF not a library")
    with warnings.catch_warnings():
        warnings.simplefilter("error", ev.CompileWarning)
        g, info = ev.compiled(f)
    assert info["compiled"] and info["cache"] == "miss" and info["replaced_unloadable"]
    x = np.array([0.1, 0.2, -0.7])
    np.testing.assert_allclose(np.asarray(g(x)).ravel(), np.asarray(f(x)).ravel(), rtol=1e-14, atol=1e-14)


def test_the_cache_key_names_the_platform_the_casadi_version_and_the_compiler(monkeypatch):
    f = _fun("key")
    k = ev._build_key(f, "gcc")
    assert ev._build_key(f, "clang") != k
    monkeypatch.setattr(ca, "__version__", ca.__version__ + ".other")
    assert ev._build_key(f, "gcc") != k
    monkeypatch.undo()
    monkeypatch.setattr(ev.platform, "machine", lambda: "another-arch")
    assert ev._build_key(f, "gcc") != k


def test_a_missing_compiler_is_one_warning_line_and_the_same_numbers(cache, monkeypatch):
    monkeypatch.setenv("CC", "kinecal-no-such-compiler")
    f = _fun("nocc")
    with pytest.warns(ev.CompileWarning) as rec:
        g, info = ev.compiled(f)
        ev.compiled(_fun("nocc2"))  # the same failure again: not repeated
    assert len(rec) == 1
    msg = str(rec[0].message)
    assert "\n" not in msg and "kinecal-no-such-compiler" in msg and "not found" in msg
    assert not info["compiled"] and info["cache"] == "failed"
    x = np.array([0.1, 0.2, 0.3])
    assert np.array_equal(np.asarray(g(x)), np.asarray(f(x)))


def test_a_compiler_error_names_the_compilers_message(cache, tmp_path, monkeypatch):
    cc = tmp_path / "badcc"
    cc.write_text("#!/bin/sh\necho 'x.c:1:9: error: expected expression before token' >&2\nexit 1\n")
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    with pytest.warns(ev.CompileWarning, match="error: expected expression before token"):
        _, info = ev.compiled(_fun("badcc"))
    assert not info["compiled"] and "expected expression" in info["error"]
    assert not any(p.endswith(".so") for p in os.listdir(cache / "jit"))  # nothing half-built left as a library


def test_the_command_line_prints_the_failure_as_one_line(tmp_path):
    env = {**os.environ, "KINECAL_CACHE": str(tmp_path / "cache"), "CC": "kinecal-no-such-compiler"}
    p = subprocess.run([sys.executable, "-m", "kinecal.studies.cli", "calibrate", "--poses", "12", "--holdout", "0",
                        "--out", str(tmp_path / "out")], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    lines = [ln for ln in (p.stdout + p.stderr).splitlines() if "compil" in ln]
    assert len(lines) == 1 and lines[0].startswith("kinecal: warning: compiling ") and "not found" in lines[0]


def test_pdf_on_request_and_no_stale_pdf(tmp_path, capsys):
    """The residual figure is PNG only by default; --pdf adds the PDF, and a later run without it removes the
    previous run's PDF (no file beside the results that this run did not write)."""
    from kinecal.studies.cli import main

    args = ["calibrate", "--poses", "12", "--holdout", "0", "--out", str(tmp_path)]
    assert main(args + ["--pdf"]) == 0
    pdf = tmp_path / "residuals.pdf"
    assert pdf.exists() and pdf.read_bytes()[:5] == b"%PDF-"
    assert main(args) == 0
    assert (tmp_path / "residuals.png").exists() and not pdf.exists()
    capsys.readouterr()


def test_vectorised_rotation_angles_and_logs_equal_the_row_by_row_ones():
    """rotation_angles / rotation_logs (vectorised, used on every row of the error metrics) against the scalar
    rotation_angle / rotation_log, and against the angle-axis the rotations were made from, over angles from 1e-14
    to pi - 1e-9 and the identity and pi itself (the special branches)."""
    from kinecal.models import transforms as tf

    rng = np.random.default_rng(5)
    angles = np.concatenate([[0.0, 1e-14, 1e-7, np.pi - 1e-9, np.pi], rng.uniform(0, np.pi, 60)])
    axes = rng.normal(size=(len(angles), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R = np.array([np.asarray(tf.axis_angle(a, t), float)[:3, :3] for a, t in zip(axes, angles)])  # Rodrigues
    np.testing.assert_allclose(tf.rotation_angles(R), [tf.rotation_angle(r) for r in R], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(tf.rotation_angles(R), angles, rtol=1e-9, atol=1e-12)
    logs = tf.rotation_logs(R)
    np.testing.assert_allclose(logs, [tf.rotation_log(r) for r in R], rtol=1e-12, atol=1e-15)
    ok = angles < np.pi - 1e-6  # at pi the axis sign is a choice
    np.testing.assert_allclose(logs[ok], (axes * angles[:, None])[ok], rtol=1e-9, atol=1e-12)


def test_compiled_kinematics_over_many_rows_equal_the_virtual_machines_and_pickle():
    """From Chain.COMPILE_ROWS rows on, fk_many / points_many run compiled code: the same numbers as CasADi's
    virtual machine (same operations, no reordering), and a pickled chain (an executor's task) rebuilds its cache."""
    import pickle

    from kinecal.models import load_robot

    chain = load_robot("ur5")
    Q = np.random.default_rng(2).uniform(-3, 3, size=(chain.COMPILE_ROWS, 6))
    p = chain.params.nominal + np.random.default_rng(3).normal(size=len(chain.params)) * 1e-3
    with warnings.catch_warnings():
        warnings.simplefilter("error", ev.CompileWarning)  # a silent fallback to the virtual machine fails here
        fast = chain.fk_many(Q, p)
    assert chain._maps.get(("fk", "compiled")).is_a("External")  # the compiled library, not the virtual machine
    vm = np.array([chain.fk(q, p) for q in Q[:50]])  # one row at a time: the virtual machine
    np.testing.assert_array_equal(fast[:50], vm)
    copy = pickle.loads(pickle.dumps(chain))
    np.testing.assert_array_equal(copy.fk_many(Q, p), fast)
    np.testing.assert_array_equal(copy.points_many(Q[:3], p)[:, 0], fast[:3, :3, 3])


def test_nested_one_blas_thread_scopes_keep_one_thread_until_the_outer_ends():
    """one_blas_thread inside one_blas_thread costs nothing and must not lift the limit when the inner one ends
    (the lean inner fits hold one scope around the whole Gauss-Newton loop). The BLAS thread count is process-wide
    state: the check runs in a fresh interpreter, so no other test's thread (a scope still open in a pytest-xdist
    worker) can change what it reads."""
    pytest.importorskip("threadpoolctl")
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import sys, threadpoolctl
        from kinecal.solvers.evaluator import one_blas_thread

        def blas_threads():
            return {i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"}

        before = blas_threads()
        if not before:
            print("no BLAS library that threadpoolctl controls"); sys.exit(5)
        with one_blas_thread():
            with one_blas_thread():
                assert blas_threads() == {1}, blas_threads()
            assert blas_threads() == {1}, ("inner scope lifted the limit", blas_threads())
        assert blas_threads() == before, ("not restored", before, blas_threads())
    """)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    if run.returncode == 5:
        pytest.skip(run.stdout.strip())
    assert run.returncode == 0, run.stdout + run.stderr


def test_two_threads_solving_one_structure_get_their_own_answers():
    """Two threads solve problems of one structure (one shared back end: its evaluator buffers and Ipopt instance)
    with different data: each answer equals that problem's answer solved alone."""
    from concurrent.futures import ThreadPoolExecutor

    from kinecal.models import load_robot
    from kinecal.problems import open_chain_ls, simulate
    from kinecal.solvers import solve

    chain = load_robot("ur5")
    specs = []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        truth = simulate.perturbed_parameters(chain, 1e-3, 1e-3, rng)
        rows = simulate.measure(chain, simulate.random_configurations(chain, 40 + 10 * seed, rng), truth, "pose",
                                2e-5, 3e-5, rng)
        specs.append(open_chain_ls(chain, rows))
    alone = [solve(s).x for s in specs]
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(lambda s: solve(s).x, specs * 3))
    for i, x in enumerate(together):
        np.testing.assert_allclose(x, alone[i % 4], rtol=0, atol=1e-10)
