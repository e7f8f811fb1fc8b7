"""The row interpreter (models.rowvm): one compiled library that runs any per-row Function's instructions, the
least-squares evaluator's path while a model structure's row kernel builds. Its numbers are CasADi's bits (every
operation and the calibration residuals: tests/test_row_kernel.py); here, the steps it makes of the instructions
(fused products, operands of the parameters alone), its library's build and its failures."""
from __future__ import annotations

import os
import subprocess
import sys
import warnings

import casadi as ca
import numpy as np
import pytest

from kinecal.models import codegen, rowvm

pytestmark = pytest.mark.skipif(codegen._row_target() is None, reason="the interpreter runs on x86-64 only")


def _bits(a):
    return np.ascontiguousarray(a, float).view(np.int64)


def _casadi(fun, X, Q):
    ext, info = codegen.compiled(fun)
    assert info["compiled"]
    return np.array([np.asarray(ext(X, row), float).ravel(order="F") for row in Q])


def test_fused_products_kept_where_read_again_and_parameter_operands_give_casadis_bits():
    """A product of two row values read by the next addition and again later (the fused step writes it to its slot
    too), products and sums with a factor of the parameters alone (read as scalars), over 200 rows."""
    x, q = ca.SX.sym("x", 3), ca.SX.sym("q", 3)
    p = q[0] * q[1]  # two row values
    c = ca.sin(q[2])  # (computed first: the product is then followed by the addition that reads it)
    s = ca.sin(x[0]) * x[1]  # the parameters alone
    exprs = [c, p + c, p * 3.0, c - p, ca.cos(p), s * q[0] + q[1], q[1] - s * q[2], q[0] / s, s - q[1],
             q[2] * s, q[0] + s, (x[2] * q[0]) * q[1] + x[0]]
    fun = ca.Function("steps", [x, q], [ca.vertcat(*exprs)])
    prog = rowvm.row_program(fun)
    steps = prog._arrays[1]
    fused = np.isin(steps[:, 0], [rowvm.MA_L, rowvm.MA_R, rowvm.MS_L, rowvm.MS_R])
    assert (fused & (steps[:, 5] >= 0)).any()  # a fused product also written to its slot
    assert np.isin(steps[:, 0], list(rowvm._SCALAR_A.values())).any()
    assert np.isin(steps[:, 0], list(rowvm._SCALAR_B.values())).any()
    rng = np.random.default_rng(4)
    X, Q = np.array([0.4, -1.3, 0.7]), rng.normal(size=(200, 3))
    out = np.zeros((200, len(exprs)))
    prog(*prog.args(200, [X, Q], [out]))
    assert (_bits(out) == _bits(_casadi(fun, X, Q))).all()


def test_a_failed_interpreter_compile_is_one_warning_and_the_map_gives_the_numbers(monkeypatch, tmp_path):
    from kinecal.solvers.evaluator import LeastSquaresEvaluator

    name, cc, flags, src = rowvm._spec()
    monkeypatch.setenv("KINECAL_CACHE", str(tmp_path))
    monkeypatch.setenv("KINECAL_ROW_KERNEL", "interpreter")
    monkeypatch.setattr(rowvm, "_spec", lambda: ("kv_failing", cc, flags + ("-fno-such-option-here",), src))
    monkeypatch.setattr(codegen, "_WARNED", set())
    rowvm.vm_library.cache_clear()
    try:
        x, q, y, w = ca.SX.sym("x", 2), ca.SX.sym("q", 2), ca.SX.sym("y", 1), ca.SX.sym("w", 1)
        fun = ca.Function("r", [x, q, y, w], [(ca.sin(x[0] * q[0]) + x[1] * q[1] - y) * w])
        with pytest.warns(codegen.CompileWarning, match=r"row interpreter failed \(gcc: .*no-such-option"):
            ev = LeastSquaresEvaluator(fun)
        assert ev._vm is None and ev.info["compiled"]  # CasADi's compiled map
        rng = np.random.default_rng(1)
        ev.set_data(rng.normal(size=(20, 2)), rng.normal(size=(20, 1)), np.ones((20, 1)))
        assert ev._kargs is None and np.isfinite(ev.evaluate(np.array([0.1, 0.2]))[0])
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # remembered: no second compile, no second line
            assert rowvm.row_program(fun) is None
    finally:
        rowvm.vm_library.cache_clear()
    assert not [p for p in (tmp_path / "jit").iterdir() if p.name.startswith("kv_")]  # nothing left behind


_CHILD = """
import os, sys
from kinecal.models import codegen, rowvm
rowvm.start_build()
assert len(rowvm._PENDING) == 1
if sys.argv[1] == "take":
    def no_second_build(*a, **k):
        raise OSError("vm_library compiled the interpreter itself")
    codegen._build_library = no_second_build  # it must take the background build's library
    assert rowvm.vm_library() is not None and not rowvm._PENDING
"""


@pytest.mark.parametrize("how", ["take", "exit"])
def test_the_background_build_is_taken_or_ends_after_the_process_leaving_only_the_library(tmp_path, how):
    """start_build (what `kinecal calibrate` does first) compiles while the job starts: vm_library() waits for its
    library; a command that ends before it (a bad option) leaves the build to finish on its own, then the library
    alone (no folder, no marker)."""
    import time

    env = dict(os.environ, KINECAL_CACHE=str(tmp_path), KINECAL_ROW_KERNEL="1")
    out = subprocess.run([sys.executable, "-c", _CHILD, how], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    deadline = time.monotonic() + 120
    left = lambda: sorted(p.name for p in (tmp_path / "jit").iterdir())  # noqa: E731
    while len(left()) != 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(left()) == 1 and left()[0].startswith("kv_") and left()[0].endswith(".so")


def test_an_unloadable_interpreter_library_is_built_again(tmp_path, monkeypatch):
    monkeypatch.setenv("KINECAL_CACHE", str(tmp_path))
    name = rowvm._spec()[0]
    (tmp_path / "jit").mkdir(parents=True, exist_ok=True)
    (tmp_path / "jit" / f"{name}.so").write_bytes(b"\x7fELF truncated")
    rowvm.vm_library.cache_clear()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # replaced without a warning
            assert rowvm.vm_library() is not None
    finally:
        rowvm.vm_library.cache_clear()
    assert (tmp_path / "jit" / f"{name}.so").stat().st_size > 1000
