"""studies/parallel.py: the --cv folds on forked workers beside the main fit. The reference is the serial run
(jobs=1) of the same job: every number to the last bit, and the folds' progress lines in fold order. Then the
runner's own contract on cheap work functions: errors reach the parent with their type and message, the first
failing fold in fold order wins, a killed worker is an error naming its fold, Ctrl-C stops the workers, and a fork
with threads running (BLAS, a busy Python thread) does not hang."""
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from kinecal.problems import DataError
from kinecal.studies import calibrate, parallel
from kinecal.studies.calibration import CalibrateOptions, OptionError

pytestmark = pytest.mark.skipif(not parallel.fork_available(), reason="no safe fork here: the folds run serially")


def _run(jobs, **kw):
    """(Calibration, log lines, the folds the parent computed, workers started) of a small simulated job."""
    seen, lines = {}, []
    close = parallel.FoldUnits.close

    def spy(self):
        seen.setdefault("here", list(self.here))
        seen.setdefault("workers", len(self.workers))
        close(self)

    parallel.FoldUnits.close = spy
    try:
        c = calibrate(robot="ur5", poses=24, holdout=0, measure="position", cv=4, jobs=jobs, log=lines.append, **kw)
    finally:
        parallel.FoldUnits.close = close
    return c, lines, seen["here"], seen["workers"]


def _same(a, b):
    """Equal to the last bit: arrays by np.array_equal (NaN where NaN), everything else by ==."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and np.isnan(a):
        return isinstance(b, float) and np.isnan(b)
    return a == b


@pytest.mark.parametrize("kw", [dict(prior="auto"), dict(loss="cauchy", prior_mm=1.0)])
def test_two_jobs_give_the_serial_numbers_to_the_last_bit(kw):
    """jobs=2 (one worker forked beside the main fit, folds taken from one counter) against jobs=1: the result
    (times aside), the CV table and the folds' estimates are identical, and the fold lines come in fold order.
    The nested prior choice (prior auto) and robust reweighting (cauchy) are the state-heavy paths."""
    serial, lines1, here1, w1 = _run(1, **kw)
    par, lines2, here2, w2 = _run(2, **kw)
    assert (w1, here1) == (0, [0, 1, 2, 3])
    assert w2 == 1 and len(here2) < 4  # the worker computed at least one fold
    for df in ("cv_rows", "cv_parameters"):
        a, b = getattr(serial, df), getattr(par, df)
        assert list(a.columns) == list(b.columns)
        assert all(np.array_equal(a[c].to_numpy(), b[c].to_numpy(), equal_nan=a[c].dtype.kind == "f")
                   for c in a.columns)
    untimed = [{k: v for k, v in c.result.items() if k not in ("build_s", "solve_s", "total_s", "provenance")}
               for c in (serial, par)]
    assert _same(*untimed)
    assert np.array_equal(serial.solution.x, par.solution.x)
    folds = [ln for ln in lines2 if "cv fold" in ln]
    assert folds == [ln for ln in lines1 if "cv fold" in ln] and [ln.split()[2] for ln in folds] == \
        ["1/4:", "2/4:", "3/4:", "4/4:"]


def test_an_error_in_a_worker_fold_reaches_the_caller_with_its_type_and_message(monkeypatch):
    """A DataError raised inside the worker's fold is raised by calibrate() with the same message (the CLI's
    one-line input errors still apply), noted with the fold it came from; the serial run raises the same."""
    from kinecal.studies import calibration as C

    parent, real = os.getpid(), C.cv_fold

    def failing(*a):
        if a[-1] == 0:
            raise DataError(f"column 'elbow_joint': bad value in fold 1 (in the {'parent' if os.getpid() == parent else 'worker'})")
        return real(*a)

    monkeypatch.setattr(C, "cv_fold", failing)
    with pytest.raises(DataError) as e:
        _run(2, loss="l2", prior_mm=1.0)
    assert str(e.value) == "column 'elbow_joint': bad value in fold 1 (in the worker)"  # fold 1 is the worker's
    assert any("cross-validation fold 1/4, worker process" in n for n in e.value.__notes__)
    with pytest.raises(DataError, match=r"^column 'elbow_joint': bad value in fold 1 \(in the parent\)$"):
        _run(1, loss="l2", prior_mm=1.0)


# --- the runner on cheap work functions (module level: a forked child runs them as they are) --------------------
class Unpicklable(ValueError):
    def __init__(self, msg, handle):
        super().__init__(msg)
        self.handle = handle  # a lock: the exception does not pickle


def _work(f):
    """Fold f's plain data; fold 1 fails by type, fold 2 by an unpicklable exception, fold 3 kills its process, each
    only when the environment asks (a child sees the parent's os.environ as it was at the fork)."""
    import threading

    mode = os.environ.get("KC_TEST_MODE", "")
    time.sleep(0.05 * (f % 3))  # uneven folds: the workers take them out of order
    if mode == "errors" and f == 1:
        raise OptionError(f"--free: fold {f + 1} refuses 'x.*'")
    if mode == "errors" and f == 2:
        raise Unpicklable("a message that travels without its object", threading.Lock())
    if mode == "kill" and os.getpid() == int(os.environ["KC_PARENT"]):
        time.sleep(0.5)  # the parent's fold is long: the worker reaches fold 4 first
    elif mode == "kill" and f == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    return {"fold": f, "x": np.arange(3.0) * f, "pid": os.getpid()}


def _units(monkeypatch, mode, jobs=3, k=6):
    monkeypatch.setenv("KC_TEST_MODE", mode)
    monkeypatch.setenv("KC_PARENT", str(os.getpid()))
    return parallel.FoldUnits().start(_work, k, jobs)


def test_results_come_in_fold_order_and_the_parent_takes_folds_too(monkeypatch):
    with _units(monkeypatch, "") as u:
        assert len(u.workers) == 2
        out = list(u.results())
    assert [o["fold"] for o in out] == list(range(6)) and all(np.array_equal(o["x"], np.arange(3.0) * o["fold"])
                                                              for o in out)
    assert len({o["pid"] for o in out}) >= 2  # more than one process did the work


def test_the_first_failing_fold_in_fold_order_wins_and_types_survive(monkeypatch):
    """Fold 2 raises an OptionError, fold 3 an exception that does not pickle: the caller gets fold 2's, whatever
    finished first; alone, the unpicklable one arrives as its own class with its message."""
    with _units(monkeypatch, "errors") as u, pytest.raises(OptionError) as e:
        list(u.results())
    assert str(e.value) == "--free: fold 2 refuses 'x.*'"
    exc, desc = parallel._portable(Unpicklable("a message that travels without its object", None), 2, 6)
    back = parallel._rebuild(exc, desc)
    assert type(back) is Unpicklable and str(back) == "a message that travels without its object"
    import threading

    exc, desc = parallel._portable(Unpicklable("kept", threading.Lock()), 2, 6)
    assert exc is None  # it does not pickle: sent by name and message
    back = parallel._rebuild(exc, desc)
    assert type(back) is Unpicklable and str(back) == "kept" and "fold 3/6" in back.__notes__[0]


class WithField(ValueError):
    def __init__(self, msg, summary=None):
        super().__init__(msg)
        self.summary = summary  # what a handler reads (as SolveFailed.summary)
        self.lock = __import__("threading").Lock()  # the exception does not pickle


def test_an_exception_rebuilt_by_name_has_the_fields_its_constructor_sets():
    exc, desc = parallel._portable(WithField("no pickle", {"a": 1}), 0, 5)
    assert exc is None  # sent by name and message
    back = parallel._rebuild(exc, desc)
    assert type(back) is WithField and str(back) == "no pickle" and back.summary is None


def test_a_dead_worker_is_one_line_and_exit_status_1_from_the_cli(tmp_path, monkeypatch, capsys):
    from kinecal.studies import calibration, cli

    def dies(*a, **k):
        raise parallel.WorkerDied("cross-validation fold 2/5: its worker process (pid 1) was killed by signal "
                                  "SIGKILL; nothing is a result")

    monkeypatch.setattr(calibration, "calibrate", dies)
    assert cli.main(["calibrate", "--robot", "ur5", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith("was killed by signal SIGKILL; nothing is a result") and "\n" not in err
    assert not (tmp_path / "o" / "result.json").exists()


def test_a_killed_worker_is_an_error_naming_its_fold(monkeypatch):
    """The worker that takes fold 4 kills itself (SIGKILL): WorkerDied (not a SolveFailed: no solve failed; the
    CLI's one-line error and exit status 1) names fold 4/6 and the signal. Folds 1-3 were delivered before it, fold 5 and 6 never."""
    got = []
    with _units(monkeypatch, "kill", jobs=2) as u, pytest.raises(parallel.WorkerDied) as e:
        for o in u.results():
            got.append(o["fold"])
    assert got == [0, 1, 2]
    assert str(e.value).startswith("cross-validation fold 4/6: its worker process (pid ") and \
        str(e.value).endswith(") was killed by signal SIGKILL; nothing is a result")


def _script(body):
    return "import contextlib, os, sys, time, threading\nimport numpy as np\nfrom kinecal.studies import parallel\n" \
        + textwrap.dedent(body)


def test_ctrl_c_stops_the_workers():
    """SIGINT to the job's process group (what Ctrl-C sends) while two workers compute long folds: the parent
    stops with KeyboardInterrupt within seconds and no worker is left running."""
    code = _script("""
        def work(f):
            time.sleep(60)
        u = parallel.FoldUnits().start(work, 4, 3)
        print(*[p.pid for p, _, _ in u.workers], flush=True)
        try:
            with u:
                list(u.results())
        except KeyboardInterrupt:
            print("interrupted", flush=True)
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, start_new_session=True)
    pids = [int(v) for v in p.stdout.readline().split()]
    assert len(pids) == 2
    time.sleep(0.5)
    os.killpg(p.pid, signal.SIGINT)
    out, _ = p.communicate(timeout=20)
    assert "interrupted" in out
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_no_hang_when_threads_run_at_the_fork():
    """Fork right after OpenBLAS's thread pool has run a large product, inside a threadpoolctl one-thread scope of
    kinecal's and outside it, five times: the workers' BLAS products are right and the run ends (a deadlock would
    hit the timeout). Beside another Python thread that keeps calling BLAS and allocating, a fork can leave a lock
    held in the child (measured: 3 of 8 such runs hung): there the folds run serially in this process, still
    right."""
    code = _script("""
        from kinecal.solvers.evaluator import one_blas_thread
        A = np.random.default_rng(0).normal(size=(600, 600))
        def work(f):
            B = A[: 300 + f, :300]
            return float(np.abs(B @ B.T - np.einsum("ik,jk->ij", B, B)).max())
        for _ in range(5):
            A @ A  # OpenBLAS's threads have run
            for scope in (one_blas_thread, contextlib.nullcontext):
                with scope():
                    with parallel.FoldUnits().start(work, 6, 3) as u:
                        assert len(u.workers) == 2
                        assert max(u.results()) < 1e-9
        stop = False
        def busy():
            while not stop:
                (A @ A.T).sum(); [object() for _ in range(1000)]
        t = threading.Thread(target=busy, daemon=True)
        t.start()
        with parallel.FoldUnits().start(work, 6, 3) as u:
            assert u.workers == []  # another thread runs: no fork
            assert max(u.results()) < 1e-9
        stop = True
        print("done", flush=True)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "done" in r.stdout, r.stderr


def test_jobs_option(monkeypatch):
    """--jobs N|auto: a whole number >= 1 or auto (None: the available cores, capped at the units); refused
    otherwise, naming the flag. Without a safe fork the folds run serially."""
    assert CalibrateOptions(jobs="auto").jobs is None and CalibrateOptions(jobs="3").jobs == 3
    assert CalibrateOptions(jobs=2).jobs == 2
    assert CalibrateOptions.from_mapping({"jobs": "auto"}).jobs is None  # a config file's key
    assert CalibrateOptions.from_mapping({"jobs": 4}).jobs == 4
    for bad in ("0", "1.5", "many", -1):
        with pytest.raises(OptionError, match=r"^--jobs must be a whole number >= 1 or auto"):
            CalibrateOptions(jobs=bad)
    assert parallel.resolve_jobs(None, 100) == parallel.available_cores()
    assert parallel.resolve_jobs(8, 3) == 3
    monkeypatch.setattr(parallel, "fork_available", lambda: False)
    with parallel.FoldUnits().start(_work, 3, 4) as u:
        assert u.workers == [] and [o["pid"] for o in u.results()] == [os.getpid()] * 3


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_die_with_a_killed_parent():
    """A parent SIGKILLed mid-fold: its fold workers are gone at once (not finishing a 30 s fold as orphans, nor
    holding the figure worker's input open)."""
    code = _script("""
        def work(f):
            time.sleep(30)
            return f
        with parallel.FoldUnits().start(work, 3, 2) as u:
            print(" ".join(str(p.pid) for p, _, _ in u.workers), flush=True)
            list(u.results())
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    pids = [int(x) for x in p.stdout.readline().split()]
    assert pids
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        alive = [q for q in pids if os.path.exists(f"/proc/{q}") and open(f"/proc/{q}/stat").read().split()[2] != "Z"]
        if not alive:
            break
        time.sleep(0.05)
    assert not alive


def test_a_folds_warning_is_shown_as_often_as_in_the_serial_run(tmp_path):
    """Every fold warns from one line of a module (shown once serially: the default filter, once per location) and
    fold 3 warns something of its own: with workers, whichever process computed each fold, the first is shown once
    and the second once, not once per process, and the folds' results are unchanged."""
    (tmp_path / "foldwork.py").write_text(textwrap.dedent("""
        import warnings
        def work(f):
            warnings.warn("every fold says this", UserWarning)
            if f == 2:
                warnings.warn("only fold 3 says this", RuntimeWarning)
            return f
    """))
    code = _script("""
        from foldwork import work
        jobs = int(sys.argv[1])
        with parallel.FoldUnits().start(work, 5, jobs) as u:
            print(list(u.results()), u.parallel, flush=True)
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    for jobs, parallel_run in ((1, False), (3, True), (3, True), (3, True)):
        r = subprocess.run([sys.executable, "-c", code, str(jobs)], capture_output=True, text=True, timeout=60,
                           env=env)
        assert r.returncode == 0, r.stderr
        assert r.stdout.split() == ["[0,", "1,", "2,", "3,", "4]", str(parallel_run)]
        assert r.stderr.count("UserWarning: every fold says this") == 1, (jobs, r.stderr)
        assert r.stderr.count("RuntimeWarning: only fold 3 says this") == 1, (jobs, r.stderr)


def test_fold_warnings_arrive_whole_and_in_fold_order(tmp_path):
    """A warning that carries data (an attribute beside its text) reaches the parent as itself, every fold's
    warnings come in fold order whichever process computed the fold (the parent's own folds too), and a warning
    whose class cannot be rebuilt from its text (a constructor that formats a number) arrives as a UserWarning
    naming its class, never an error in the parent."""
    (tmp_path / "foldwarn.py").write_text(textwrap.dedent("""
        import time, warnings
        class Costly(UserWarning):
            def __init__(self, what, mm):
                super().__init__(what, mm)
                self.mm = mm
            def __str__(self):
                return f"{self.args[0]} ({self.mm} mm)"
        class Odd(UserWarning):
            def __init__(self, mm):
                super().__init__(f"off by {mm:.1f} mm")
        def work(f):
            time.sleep(0.05 * (4 - f))  # later folds finish first
            warnings.warn(Costly(f"fold {f}", 1.5 * f))
            warnings.warn(Odd(f))
            return f
    """))
    code = _script("""
        import warnings
        from foldwarn import work
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with parallel.FoldUnits().start(work, 5, int(sys.argv[1])) as u:
                results, ran_parallel = list(u.results()), u.parallel
        print(results, ran_parallel)
        for w in caught:
            print(w.category.__name__, "|", w.message, "|", getattr(w.message, "mm", None))
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    outs = {}
    for jobs in (1, 3):
        r = subprocess.run([sys.executable, "-c", code, str(jobs)], capture_output=True, text=True, timeout=60,
                           env=env)
        assert r.returncode == 0, r.stderr
        head, *lines = r.stdout.splitlines()
        assert head == f"[0, 1, 2, 3, 4] {jobs > 1}"
        outs[jobs] = lines
    costly = [f"Costly | fold {f} ({1.5 * f} mm) | {1.5 * f}" for f in range(5)]
    assert outs[1] == [line for f in range(5) for line in (costly[f], f"Odd | off by {f:.1f} mm | None")]
    assert outs[3][0::2] == costly
    rebuilt = [f"UserWarning | Odd: off by {f:.1f} mm | None" for f in range(5)]
    assert all(line in (outs[1][2 * f + 1], rebuilt[f]) for f, line in enumerate(outs[3][1::2]))
    assert any(line == rebuilt[f] for f, line in enumerate(outs[3][1::2]))  # (a worker computed one fold at least)
