"""The row-vectorised kernel (models.codegen.compiled_rows, issue 17 target 2): C generated from a per-row
Function's instructions, several rows per vector; and the row interpreter (models.rowvm) that evaluates while the
kernel builds. They replace CasADi's compiled map in the least-squares evaluator only because they give the same
bits: these tests compare both with CasADi's own compiled code, operation by operation and on the calibration
residuals, and check that what they cannot do falls back to the map."""
from __future__ import annotations

import os
import warnings

import casadi as ca
import numpy as np
import pytest

from kinecal.models import codegen, rowvm

pytestmark = pytest.mark.skipif(codegen._row_target() is None, reason="the row kernel is built on x86-64 only")


def _bits(a):
    return np.ascontiguousarray(a, float).view(np.int64)


def _kernel_rows(fun, X, *row_inputs):
    """Outputs of compiled_rows(fun) over the rows of row_inputs (x shared), as (rows x nnz_out) arrays."""
    kernel, lanes = codegen.compiled_rows(fun)
    n = len(row_inputs[0])
    assert n % lanes == 0
    ins = [np.ascontiguousarray(X, float)] + [np.ascontiguousarray(a, float) for a in row_inputs]
    outs = [np.zeros((n, fun.nnz_out(k))) for k in range(fun.n_out())]
    kernel(n, *(a.ctypes.data for a in ins), *(o.ctypes.data for o in outs))
    return outs


def _interpreter_rows(fun, X, *row_inputs):
    """The same outputs from the row interpreter's program of fun."""
    prog = rowvm.row_program(fun)
    n = len(row_inputs[0])
    ins = [np.ascontiguousarray(X, float)] + [np.ascontiguousarray(a, float) for a in row_inputs]
    outs = [np.zeros((n, fun.nnz_out(k))) for k in range(fun.n_out())]
    prog(*prog.args(n, ins, outs))
    return outs


def _casadi_rows(fun, X, *row_inputs):
    """The same outputs from CasADi's compiled function, row by row."""
    ext, info = codegen.compiled(fun)
    assert info["compiled"]
    out = [[] for _ in range(fun.n_out())]
    for row in zip(*row_inputs):
        res = ext(X, *row)
        res = res if isinstance(res, (list, tuple)) else [res]
        for k, r in enumerate(res):
            out[k].append(np.asarray(r, float).ravel(order="F"))
    return [np.array(o) for o in out]


@pytest.mark.parametrize("backend,n", [("kernel", 64), ("interpreter", 64), ("interpreter", 5),
                                       ("interpreter", 136), ("interpreter", 200)])
def test_every_operation_of_the_tables_gives_casadis_bits(backend, n):
    """n rows: the interpreter's blocks are 64 rows (5: one through its zero-filled copy; 136 and 200: whole
    blocks, the last ending at row n)."""
    x, q = ca.SX.sym("x", 2), ca.SX.sym("q", 3)
    a, b, c = q[0], q[1], q[2]
    s = x[0] * 0.7 + ca.sin(x[1])  # a value of the parameters alone: computed once, before the rows
    exprs = [ca.sin(a), ca.cos(a), ca.tan(a), ca.asin(b), ca.acos(b), ca.atan(a), ca.exp(a), ca.log(c), ca.sqrt(c),
             ca.fabs(a), a ** 2, a + a, 1 / c, ca.logic_not(a > 0), ca.floor(a), ca.ceil(a), ca.sinh(a), ca.cosh(a),
             ca.tanh(a), -a, ca.fmin(a, b), ca.fmax(a, b), a < b, a <= b, a == b, a != b,
             ca.logic_and(a > 0, b > 0), ca.logic_or(a > 0, b > 0), ca.if_else(a > b, c * s, 0),
             ca.atan2(a, b), c ** b, ca.copysign(a, b), ca.fmod(a, c + 0.5), a * s - b / s, s * s + 0.1,
             a * 1e-300 * 1e-300, a + np.inf * 0 + b]
    fun = ca.Function("ops", [x, q], [ca.vertcat(*exprs)])
    rng = np.random.default_rng(3)
    Q = np.column_stack([rng.normal(size=n) * 3, rng.uniform(-1.2, 1.2, n), rng.uniform(-0.5, 4, n)])
    Q[:4] = [[0.0, -0.0, 0.0], [-0.0, 0.0, -1.0], [1.0, 1.0, 1.0], [np.nan, 2.0, np.inf]]  # signed zeros, NaN, inf
    X = np.array([0.3, -1.1])
    rows = _kernel_rows if backend == "kernel" else _interpreter_rows
    with np.errstate(all="ignore"):
        (got,), (ref,) = rows(fun, X, Q), _casadi_rows(fun, X, Q)
    assert got.shape == ref.shape == (n, len(exprs))
    assert (_bits(got) == _bits(ref)).all(), np.argwhere(_bits(got) != _bits(ref))[:5]


@pytest.mark.parametrize("robot,model,measure", [("ur5", "placement", "pose"), ("tiago", "complete", "pose"),
                                                 ("puma7", "dh", "position")])
def test_the_calibration_residuals_and_sums_are_casadis_bits(robot, model, measure, monkeypatch):
    """(r, J') of each row and (f, J'r, J'J) of the evaluator: kernel, interpreter and CasADi's map, bit for bit,
    one chunk and several."""
    from kinecal.models import load_robot
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
    from kinecal.solvers.evaluator import LeastSquaresEvaluator

    kw = {"base_frame": "xtion_rgb_optical_frame", "tool_frame": "wrist_ft_tool_link"} if robot == "tiago" else {}
    chain = load_robot(robot, model=model, **kw)
    rng = np.random.default_rng(5)
    Q = simulate.random_configurations(chain, 203, rng)
    truth = simulate.perturbed_parameters(chain, 5e-3, 0.005, rng)
    rows = simulate.measure(chain, Q, truth, measure, 1e-4, 1e-4, rng)
    spec = open_chain_ls(chain, rows, OpenChainOptions())
    fun = spec.residual
    ev = {}
    modes = ("wait", "interpreter", "0")
    for on in modes:
        monkeypatch.setenv("KINECAL_ROW_KERNEL", on)
        ev[on] = LeastSquaresEvaluator(fun, chunk=64)
    assert ev["wait"].info["row_kernel_lanes"] and ev["0"].info["row_kernel_lanes"] is None
    assert ev["interpreter"]._vm is not None and ev["interpreter"].info["row_kernel_lanes"] is None
    assert ev["wait"]._vm is None and ev["0"]._vm is None
    for e in ev.values():
        e.set_data(spec.q, spec.y, spec.w)
    assert ev["wait"]._kargs is not None and ev["interpreter"]._kargs is not None and ev["0"]._kargs is None
    x = spec.x0 + rng.normal(size=len(spec.x0)) * 1e-3
    ref = ev["0"].evaluate(x)
    for on in modes[:2]:
        for u, v in zip(ev[on].evaluate(x), ref):
            assert (_bits(u) == _bits(v)).all(), on
    # the residual-only passes (Ipopt's f after a rejected trial): the interpreter's program of r alone
    e = ev["interpreter"]
    monkeypatch.setenv("KINECAL_ROW_KERNEL", "interpreter")  # (read when the residual-only program is made)
    e._f_pending = True
    x2 = x + 1e-4
    assert _bits(e.evaluate_f(x2)) == _bits(ev["0"].evaluate(x2)[0]) and e.n_f_evals == 1
    assert e._r_prog is not None  # (on the interpreter, not CasADi's map)
    one = {}
    for on in modes:  # one chunk (the cross-validation's folds)
        monkeypatch.setenv("KINECAL_ROW_KERNEL", on)
        e = LeastSquaresEvaluator(fun, chunk=512)
        e.set_data(spec.q[:40], spec.y[:40], spec.w[:40])
        one[on] = e.evaluate(x)
    for on in modes[:2]:
        for u, v in zip(one[on], one["0"]):
            assert (_bits(u) == _bits(v)).all(), on


def _chain_residual(n_joints=5, name="bg_rows"):
    """A small per-row (r, J') Function of its own structure (a cache miss in a fresh cache folder)."""
    x, q = ca.SX.sym("x", n_joints), ca.SX.sym("q", n_joints)
    y, w = ca.SX.sym("y", 2), ca.SX.sym("w", 2)
    a = ca.cumsum(q + x)
    r = ca.vertcat(ca.sum1(ca.cos(a)) - y[0], ca.sum1(ca.sin(a)) - y[1]) * w
    return ca.Function(name, [x, q, y, w], [r])


def test_a_first_run_evaluates_on_the_interpreter_while_the_kernel_builds_then_takes_it(tmp_path, monkeypatch):
    """The default: the evaluator does not wait for gcc; set_data takes the kernel once the background build has put
    it in the cache folder; the numbers are the same bits before and after; a second evaluator of the structure
    finds the library (no second build)."""
    import time

    from kinecal.solvers.evaluator import LeastSquaresEvaluator

    monkeypatch.setenv("KINECAL_CACHE", str(tmp_path))
    monkeypatch.delenv("KINECAL_ROW_KERNEL", raising=False)
    monkeypatch.setattr(codegen, "_BUILDS", [])  # (no build of an earlier test in flight: this one starts now)
    monkeypatch.setattr(codegen, "_DEFERRED", [])
    fun = _chain_residual()
    ev = LeastSquaresEvaluator(fun, chunk=64)
    rng = np.random.default_rng(2)
    q, y, w = rng.normal(size=(30, 5)), rng.normal(size=(30, 2)), np.ones((30, 2))
    ev.set_data(q, y, w)
    kernel = ev._row_kernel
    assert kernel.proc is not None and ev._bufs[1] is ev._vm is not None  # not waited for: the interpreter evaluates
    x = rng.normal(size=5) * 0.1
    before = [np.copy(a) for a in ev.evaluate(x)]
    deadline = time.monotonic() + 120
    while kernel.ready() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert kernel.ready() is not None
    kernel.proc.wait()  # (the child removes its marker and folder after the library is in place)
    assert not os.path.exists(kernel.marker)
    ev.set_data(q, y, w)  # the same data: takes the kernel for the chunks it has
    assert ev._kargs is not None and ev.info["row_kernel_lanes"]
    ev.clear_cache()
    after = ev.evaluate(x)
    for u, v in zip(before, after):
        assert (_bits(u) == _bits(v)).all()
    monkeypatch.setattr(codegen, "_ROW_KERNELS", codegen.BoundedCache(64))  # a later run: the library on disk
    again = LeastSquaresEvaluator(fun, chunk=64)._row_kernel
    assert again.ready() is not None and again.proc is None
    assert sorted(p.name for p in (tmp_path / "jit").iterdir() if p.name.startswith("kr_")) == [
        os.path.basename(kernel.so)]  # one library, no folders or markers left


def test_a_build_already_running_elsewhere_is_not_started_again(tmp_path, monkeypatch):
    monkeypatch.setenv("KINECAL_CACHE", str(tmp_path))
    monkeypatch.delenv("KINECAL_ROW_KERNEL", raising=False)
    monkeypatch.setattr(codegen, "_BUILDS", [])
    monkeypatch.setattr(codegen, "_DEFERRED", [])
    fun = _chain_residual(4, "bg_rows_other")
    first = codegen.RowKernel(fun)
    assert first.proc is not None
    # as another process would see it: nothing in memory, no build of its own in flight, the marker on disk
    monkeypatch.setattr(codegen, "_ROW_KERNELS", codegen.BoundedCache(64))
    monkeypatch.setattr(codegen, "_BUILDS", [])
    second = codegen.RowKernel(fun)
    assert second.proc is None and os.path.exists(second.marker)
    first.proc.wait()
    assert second.ready() is not None and first.ready() is not None


def test_a_stale_marker_of_a_build_that_died_is_taken_over(tmp_path, monkeypatch):
    monkeypatch.setenv("KINECAL_CACHE", str(tmp_path))
    monkeypatch.setenv("KINECAL_ROW_KERNEL", "wait")
    monkeypatch.setattr(codegen, "_BUILDS", [])
    monkeypatch.setattr(codegen, "_DEFERRED", [])
    fun = _chain_residual(3, "bg_rows_stale")
    built = codegen.RowKernel(fun)  # (to learn its file names)
    assert built.ready() is not None
    os.remove(built.so)  # then a build that was killed: its marker left, old, and no library
    open(built.marker, "w").close()
    os.utime(built.marker, (1, 1))
    monkeypatch.setattr(codegen, "_ROW_KERNELS", codegen.BoundedCache(64))
    again = codegen.RowKernel(fun)
    assert again.proc is not None and again.ready() is not None and not os.path.exists(again.marker)


def test_what_the_generator_does_not_write_stays_on_casadis_map():
    x, q = ca.SX.sym("x", 1), ca.SX.sym("q", 1)
    fun = ca.Function("signed", [x, q], [ca.sign(q - x)])  # OP_SIGN: not in the tables
    with pytest.raises(codegen._Unsupported):
        codegen.row_kernel_source(fun, "k", 4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # not a failure: no warning
        assert codegen.compiled_rows(fun) is None


def test_a_failed_kernel_compile_is_one_warning_and_the_map_gives_the_numbers(monkeypatch):
    lanes, flags = codegen._row_target()
    monkeypatch.setattr(codegen, "_row_target", lambda: (lanes, flags + ("-fno-such-option-here",)))
    monkeypatch.setattr(codegen, "_WARNED", set())
    x, q = ca.SX.sym("x", 2), ca.SX.sym("q", 2)
    fun = ca.Function("failing_rows", [x, q], [ca.sin(x[0] * q[0]) + x[1] * q[1]])
    with pytest.warns(codegen.CompileWarning, match=r"row kernel of failing_rows failed \(gcc: .*no-such-option"):
        assert codegen.compiled_rows(fun) is None
    assert codegen.compiled_rows(fun) is None  # remembered: no second compile, no second line


def test_a_library_that_cannot_be_loaded_is_built_again(tmp_path, monkeypatch):
    import subprocess
    import sys

    monkeypatch.setenv("KINECAL_CACHE", str(tmp_path))
    monkeypatch.setenv("KINECAL_ROW_KERNEL", "wait")
    fun = _chain_residual(3, "unloadable_rows")
    fun.save(str(tmp_path / "f.casadi"))
    # built by another process (this one never maps the file, which it then replaces by a broken one)
    subprocess.run([sys.executable, "-c", "import casadi as ca, sys\nfrom kinecal.models import codegen\n"
                    "k = codegen.RowKernel(ca.Function.load(sys.argv[1]), wait=True)\nprint(k.so)",
                    str(tmp_path / "f.casadi")], check=True, capture_output=True, text=True, timeout=300)
    (so,) = [p for p in (tmp_path / "jit").iterdir() if p.name.startswith("kr_") and p.suffix == ".so"]
    (tmp_path / "broken").write_bytes(b"\x7fELF truncated")
    os.replace(tmp_path / "broken", so)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # replaced without a warning, as compiled() replaces its libraries
        k = codegen.RowKernel(fun)
    assert k.proc is not None and k.ready() is not None and so.read_bytes()[:4] == b"\x7fELF"


def test_builds_wait_for_the_one_in_flight_and_start_at_exit_at_the_latest(tmp_path):
    """One background compile at a time per process; those still waiting when the process ends start then, built
    one after the other by one child (their libraries are there for the next run)."""
    import subprocess
    import sys
    import time

    code = ("import atexit, casadi as ca, subprocess, sys\nfrom kinecal.models import codegen\n"
            "started = []\n"
            "class Counted(subprocess.Popen):\n"
            "    def __init__(self, *a, **k):\n"
            "        started.append(1)\n"
            "        super().__init__(*a, **k)\n"
            "atexit.register(lambda: print('children', len(started), flush=True))  # (runs after codegen's)\n"
            "codegen.subprocess.Popen = Counted\n"
            "x, q = ca.SX.sym('x', 2), ca.SX.sym('q', 2)\n"
            "ks = [codegen.RowKernel(ca.Function(f'f{k}', [x, q], [ca.sin(x * q + k)])) for k in range(3)]\n"
            "print(ks[0].proc is not None, all(k.proc is None and k in codegen._DEFERRED for k in ks[1:]), flush=True)\n")
    env = dict(os.environ, KINECAL_CACHE=str(tmp_path), KINECAL_ROW_KERNEL="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["True", "True", "children", "2"]  # the one in flight, one for the two left
    deadline = time.monotonic() + 120
    libs = lambda: [p for p in (tmp_path / "jit").iterdir() if p.name.startswith("kr_")]  # noqa: E731
    while (len(libs()) < 3 or any(p.suffix != ".so" for p in libs())) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(libs()) == 3 and all(p.suffix == ".so" for p in libs())  # all built, no marker or folder left
    assert [p.name for p in (tmp_path / "jit").iterdir() if not p.name.startswith("kr_")] == []
