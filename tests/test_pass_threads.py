"""Passes over several chunks on several threads (solvers/evaluator.py, issue 17 targets 3 and 4): each thread
evaluates its chunks into buffers of its own and computes their products; the products are added in chunk order.
So the sums must be the one thread's bits whatever the number of threads, on the row kernel, the row interpreter
(a context per thread) and CasADi's map (which runs on one thread: its calls hold the GIL)."""
from __future__ import annotations

import multiprocessing as mp
import threading

import numpy as np
import pytest

from kinecal.models import codegen
from kinecal.solvers import evaluator as evmod


def _bits(a):
    return np.ascontiguousarray(a, float).view(np.int64)


@pytest.fixture(scope="module")
def spec():
    from kinecal.models import load_robot
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate

    chain = load_robot("ur5", model="placement")
    rng = np.random.default_rng(11)
    Q = simulate.random_configurations(chain, 203, rng)
    truth = simulate.perturbed_parameters(chain, 2e-3, 0.002, rng)
    rows = simulate.measure(chain, Q, truth, "pose", 1e-4, 1e-4, rng)
    return open_chain_ls(chain, rows, OpenChainOptions())


class _Counted(threading.Thread):
    started = 0

    def start(self):
        type(self).started += 1
        super().start()


def _everything(spec, x):
    """Every multi-chunk sum of a fresh evaluator at points near x: evaluate, the residual-only pass, jacobian_r
    with and without priming, the residuals."""
    ev = evmod.LeastSquaresEvaluator(spec.residual, chunk=64)
    ev.set_data(spec.q, spec.y, spec.w)
    assert len(ev._chunks) == 4
    out = list(ev.evaluate(x))
    ev._f_pending = True  # the last point asked for f was rejected: residual-only passes from here
    out.append(ev.evaluate_f(x + 1e-4))
    out.append(ev.jacobian_r(x + 2e-4))
    out.append(ev.jacobian_r(x + 3e-4, prime=True))
    out.extend(ev.evaluate(x + 3e-4))  # (the primed pass's sums)
    out.append(ev.residuals(x + 3e-4))
    out.append(ev.residuals(x + 4e-4))
    return ev, out


@pytest.mark.parametrize("mode", ["wait", "interpreter", "0"])
def test_any_number_of_threads_gives_the_one_threads_bits(spec, mode, monkeypatch):
    if mode != "0" and codegen._row_target() is None:
        pytest.skip("the row kernel and interpreter run on x86-64 only")
    monkeypatch.setenv("KINECAL_ROW_KERNEL", mode)
    monkeypatch.setattr(evmod.threading, "Thread", _Counted)
    x = spec.x0 + np.random.default_rng(2).normal(size=len(spec.x0)) * 1e-3
    got = {}
    for t in (1, 2, 3):
        monkeypatch.setenv("KINECAL_PASS_THREADS", str(t))
        before, _Counted.started = threading.active_count(), 0
        ev, got[t] = _everything(spec, x)
        assert threading.active_count() == before  # no thread outlives its pass
        if mode == "0":
            assert ev._kargs is None and _Counted.started == 0  # CasADi's map: one thread
        else:
            assert ev._kargs is not None and (_Counted.started > 0) == (t > 1)
        if mode == "interpreter":
            assert ev._vm is not None and ev._r_prog is not None
        if mode == "wait":
            assert ev._rows is not None  # (the kernel, not the interpreter again)
    for t in (2, 3):
        for k, (u, v) in enumerate(zip(got[t], got[1])):
            u, v = np.asarray(u), np.asarray(v)
            assert u.shape == v.shape and (_bits(u) == _bits(v)).all(), (t, k)


def test_a_thread_that_fails_raises_in_the_caller_after_every_thread_ended(spec, monkeypatch):
    monkeypatch.setenv("KINECAL_PASS_THREADS", "3")
    ev = evmod.LeastSquaresEvaluator(spec.residual, chunk=64)
    ev.set_data(spec.q, spec.y, spec.w)
    if ev._kargs is None:
        pytest.skip("CasADi's map runs on one thread")
    before = threading.active_count()

    def each(J, seen=[]):
        seen.append(1)
        if len(seen) == 2:
            raise FloatingPointError("chunk failed")
        return J.shape

    with pytest.raises(FloatingPointError, match="chunk failed"):
        ev._pass(spec.x0, each=each)
    assert threading.active_count() == before
    f, g, H = ev.evaluate(spec.x0)  # the evaluator still works
    assert np.isfinite(f) and np.isfinite(H).all()


def _slowed(ev, seconds):
    """ev with the second thread's chunks made slow (its lane's run sleeps first)."""
    import time

    threads = ev._threads

    def slow(kind, T):
        lanes = threads(kind, T)
        if len(lanes) > 1:
            outs, run = lanes[1]
            lanes = [lanes[0], (outs, lambda k, run=run: (time.sleep(seconds), run(k)))]
        return lanes

    ev._threads = slow
    return ev


@pytest.mark.skipif(not hasattr(__import__("signal"), "pthread_kill"), reason="POSIX signals")
def test_a_ctrl_c_during_a_threaded_pass_is_raised_after_every_thread_ended(spec, monkeypatch):
    """The interrupt lands while the caller waits for a slow thread: it is raised once no thread writes into the
    buffers any more, and the next passes give the same bits as before it (on Python 3.11 an interrupted
    Thread.join marked a running thread as ended)."""
    import signal

    monkeypatch.setenv("KINECAL_PASS_THREADS", "2")
    ev = evmod.LeastSquaresEvaluator(spec.residual, chunk=48)
    ev.set_data(spec.q, spec.y, spec.w)
    if ev._kargs is None:
        pytest.skip("CasADi's map runs on one thread")
    x = spec.x0.copy()
    ref = [np.array(a, copy=True) for a in ev.evaluate(x)]
    ev.clear_cache()
    _slowed(ev, 0.2)
    main = threading.main_thread().ident
    timer = threading.Timer(0.1, lambda: signal.pthread_kill(main, signal.SIGINT))
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        ev.evaluate(x)
    timer.join()
    assert not [t for t in threading.enumerate() if t.name.startswith("kinecal-pass")]
    del ev._threads  # (the slow lanes gone)
    for _ in range(5):
        ev.clear_cache()
        assert all((_bits(u) == _bits(v)).all() for u, v in zip(ev.evaluate(x), ref))


def test_numpys_error_settings_hold_in_the_threads(spec, monkeypatch):
    """np.errstate is the caller's in every thread: an overflow in one chunk raises on any number of threads."""
    w = np.array(spec.w, float, copy=True)
    w[60:100] = 1e160  # rows of the second chunk (chunks of 48 rows)
    for t in ("1", "3"):
        monkeypatch.setenv("KINECAL_PASS_THREADS", t)
        ev = evmod.LeastSquaresEvaluator(spec.residual, chunk=48)
        ev.set_data(spec.q, spec.y, w)
        with np.errstate(all="raise"), pytest.raises(FloatingPointError):
            ev.evaluate(spec.x0)
        ev.clear_cache()
        with np.errstate(all="ignore"):
            assert ev.evaluate(spec.x0)[0] == np.inf


def test_chunk_qr_is_numpys_qr_to_the_last_bit():
    cfg = np.__config__.CONFIG["Build Dependencies"]["lapack"]
    if cfg.get("name") == "scipy-openblas" and "USE64BITINT" in cfg.get("openblas configuration", ""):
        assert evmod._geqrf() is not None  # numpy's wheels: the GIL-free path is the one tested
    rng = np.random.default_rng(4)
    for m, n in [(3024, 48), (504, 30), (48, 48), (10, 48), (1, 1), (7, 3), (2000, 66)]:
        for k in range(3):
            A = rng.standard_normal((m, n)) * rng.uniform(1e-6, 1e3, n)
            if k == 2 and n > 3:
                A[:, 3] = 2 * A[:, 1]  # rank deficient
            got, ref = evmod.chunk_qr_r(A), np.linalg.qr(A, mode="r")
            assert got.shape == ref.shape and got.tobytes() == ref.tobytes(), (m, n, k)


def test_threads_for_a_pass(monkeypatch):
    monkeypatch.delenv("KINECAL_PASS_THREADS", raising=False)
    n = evmod.pass_threads()
    assert 1 <= n <= 8
    with evmod.pass_threads_limit(1):
        assert evmod.pass_threads() == 1
        with evmod.pass_threads_limit(4):  # a limit inside a limit does not raise it
            assert evmod.pass_threads() == 1
    assert evmod.pass_threads() == n
    seen = []
    th = threading.Thread(target=lambda: seen.append(evmod.pass_threads()))  # a caller's thread pool shares the cores
    th.start()
    th.join()
    assert seen == [1]
    monkeypatch.setenv("KINECAL_PASS_THREADS", "3")  # (overrides every rule)
    assert evmod.pass_threads() == 3
    monkeypatch.setenv("KINECAL_PASS_THREADS", "two")
    with pytest.raises(ValueError, match="KINECAL_PASS_THREADS='two'"):
        evmod.pass_threads()


def _report(q):
    q.put(evmod.pass_threads())


@pytest.mark.skipif("fork" not in mp.get_all_start_methods(), reason="fork")
def test_worker_processes_and_the_parents_own_folds_use_one_thread(monkeypatch):
    """The cross-validation's workers and an executor's (daemonic processes), and a user's process pool (not
    daemonic): their siblings have the other cores. The parent's own folds, beside its workers, run on one thread."""
    from concurrent.futures import ProcessPoolExecutor

    from kinecal.studies import parallel

    monkeypatch.delenv("KINECAL_PASS_THREADS", raising=False)
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_report, args=(q,), daemon=True)
    p.start()
    assert q.get(timeout=60) == 1
    p.join()
    with ProcessPoolExecutor(1, mp_context=ctx) as pool:
        assert pool.submit(evmod.pass_threads).result(timeout=60) == 1
    ok, value, _ = parallel._run_here(lambda f: evmod.pass_threads(), 0)
    assert ok and value == 1
