"""Independent units of one calibrate job (the --cv folds) on forked worker processes, beside the main fit.

A ``--cv K`` job is K + 1 independent computations: the main fit (frames, joint noise, prior choice, fit) and
the K folds, each of which makes every choice from its own training rows (studies.calibration.cross_validate).
``FoldUnits.start(work, k, jobs)`` forks ``jobs - 1`` workers right after the main frames-only fit (its built
solvers, which every fold uses too, are then inherited rather than built again in each worker; measured: the
workers' first fold costs ~0.1-0.25 s CPU more than a serial fold) and before the main joint-noise, prior choice and
fit, while the process still holds the state every fold starts from; the workers and then the parent (once its
main fit is done) take the folds in order from one shared counter, so the long folds are spread however they fall.
``FoldUnits.results()`` yields each fold's plain data (arrays, dicts) in fold order, as soon as that fold and every
fold before it are done: progress lines keep their order and the numbers are those of the serial loop, fold by
fold (a fold reads no state another unit leaves behind: see cross_validate).

Why fork: a spawned interpreter re-imports numpy, CasADi, pinocchio and pandas (~1 s), about what the folds take.
Where fork is not available or not safe (Windows; macOS, whose system libraries are not fork-safe; inside a
daemonic process, which may not have children; beside other Python threads, e.g. a user's program calling
calibrate() from one of its threads) the folds run serially in this process. Threads before fork: the
fork happens in calibrate()'s own thread, outside any kinecal BLAS scope; OpenBLAS stops its thread pool around a
fork (pthread_atfork) and the child starts it again on demand, and threadpoolctl's limit is a value in the library
that the child inherits. The workers print nothing themselves: a fold's warnings travel with its result and are
issued by the parent in fold order, through its filters (a warning shown once serially is shown once).

Errors: an exception in a fold reaches the parent with its type and message (and a note with the worker's
traceback), raised when the folds before it are done, as the serial loop would raise it: the first failing fold in
fold order wins. A worker killed by a signal is a WorkerDied naming its fold. Ctrl-C: the workers ignore SIGINT
and the parent, which gets the KeyboardInterrupt, terminates them (``close``, also on any error of the main fit).
"""
from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import traceback
import warnings

from kinecal.models.common import available_cores

from .calibration import OptionError, parse_jobs


class WorkerDied(RuntimeError):
    """A worker process of the calibrate job died (killed by a signal, out of memory): nothing is a result. Not a
    SolveFailed: no solve failed, and there is no attempt to report (the CLI: one line, exit status 1)."""


def fork_available() -> bool:
    """Fork is offered and safe here: not Windows, not macOS, not a daemonic worker process, and no other Python
    thread running (a thread inside BLAS or the allocator at the fork leaves its lock held in the child: measured,
    3 of 8 runs of a fork beside a thread looping on 600x600 products hung; the folds then run serially)."""
    if sys.platform.startswith(("win", "darwin")) or "fork" not in mp.get_all_start_methods():
        return False
    return not mp.current_process().daemon and threading.active_count() == 1


def resolve_jobs(jobs, n_units: int) -> int:
    """Processes to use for n_units independent units: `jobs` (None: the available cores), at most n_units."""
    if jobs is None:
        jobs = available_cores()
    try:
        jobs = parse_jobs(jobs)  # the option's own check and message
    except OptionError as e:
        raise OptionError(f"--jobs {e}") from None
    return max(1, min(int(jobs), n_units))


def _portable(exc, f, k):
    """(exception or None, description) to send to the parent: the exception itself when it pickles to the same
    type and message, else its class's module and name and its message (rebuilt by _rebuild)."""
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    note = f"raised in cross-validation fold {f + 1}/{k}, worker process {os.getpid()}:\n{tb}"
    try:
        back = pickle.loads(pickle.dumps(exc))
        if type(back) is type(exc) and str(back) == str(exc):
            return exc, note
    except Exception:  # an exception whose arguments do not pickle: sent by name and message
        pass
    return None, (type(exc).__module__, type(exc).__qualname__, str(exc), note)


def _rebuild(sent, desc):
    """The exception a worker sent: itself, or one of the same class (found by module and name) with the same
    message; a class that cannot be found or built becomes a RuntimeError with its name in the message."""
    if sent is not None:
        exc, note = sent, desc
    else:
        module, name, msg, note = desc
        try:
            cls = sys.modules[module]
            for part in name.split("."):
                cls = getattr(cls, part)
            try:  # its constructor with the message, so that what __init__ sets exists (e.g. .summary)
                exc = cls(msg)
            except Exception:
                exc = cls.__new__(cls)
                BaseException.__init__(exc, msg)
            if str(exc) != msg:
                raise TypeError
        except Exception:
            exc = RuntimeError(f"{module}.{name}: {msg}")
    exc.add_note(note)
    return exc


def _portable_warnings(caught) -> list:
    """A fold's warnings as (category, message, filename, lineno), the message the Warning itself where it survives
    pickling (its own arguments and attributes), its text otherwise: the parent shows them (_show_warnings)."""
    out = []
    for w in caught:
        try:
            pickle.dumps(w.category)
        except Exception:  # a category defined where the parent cannot find it: shown as a UserWarning
            out.append((UserWarning, f"{w.category.__name__}: {w.message}", w.filename, w.lineno))
            continue
        message = w.message
        try:
            if type(pickle.loads(pickle.dumps(message))) is not type(message):
                raise TypeError
        except Exception:
            message = str(message)
        out.append((w.category, message, w.filename, w.lineno))
    return out


def _run_here(work, f):
    """(ok, work(f) or the exception it raised, the warnings to show) for a fold this process computes: its warnings
    go through this process's filters and registries as in a serial run, and those to be shown are kept, to be
    shown in fold order (_show_kept). Not catch_warnings: entering it marks the filters changed, which empties every
    module's registry, so a warning already shown once (a worker's fold's) was shown again (a flaky test found it)."""
    kept = []
    show = warnings.showwarning

    def keep(message, category, filename, lineno, file=None, line=None):
        kept.append((message, category, filename, lineno, file, line))

    warnings.showwarning = keep
    try:
        try:
            # one thread for its passes over several chunks: the workers have the other cores
            from kinecal.solvers.evaluator import pass_threads_limit

            with pass_threads_limit(1):
                return True, work(f), kept
        except Exception as e:  # every failure is raised by the parent, in fold order
            return False, e, kept
    finally:
        warnings.showwarning = show


def _show_kept(kept):
    """Show the warnings _run_here kept (they passed the filters when they were issued)."""
    for message, category, filename, lineno, file, line in kept:
        warnings.showwarning(message, category, filename, lineno, file, line)


def _run_recording(work, f):
    """(ok, work(f) or the exception it raised, the warnings it issued): every warning recorded, none shown, so that
    the parent's filters and registries decide when it shows them, in fold order (_show_warnings)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            return True, work(f), caught
        except Exception as e:  # every failure is raised by the parent, in fold order
            return False, e, caught


def _show_warnings(sent):
    """Issue a fold's warnings in this process, when that fold's result is taken (fold order, whichever process
    computed it), through this process's filters and the registry of the module that warned: a warning shown once
    in a serial run (the default filter: once per location) is shown once here too, not once per process."""
    for category, message, filename, lineno in sent:
        if not isinstance(message, Warning):
            try:
                message = category(message)
            except Exception:  # a category whose constructor wants more than the text: the text as a UserWarning
                message, category = UserWarning(f"{category.__name__}: {message}"), UserWarning
        module = _module_of(filename)
        registry = (_REGISTRIES.setdefault(filename, {}) if module is None  # (code not from a module file)
                    else module.__dict__.setdefault("__warningregistry__", {}))
        # (module omitted, not None, for code outside a module file: the C implementation takes an explicit None
        # as the module's name, which no filter matches, and shows nothing)
        named = {} if module is None else {"module": module.__name__}
        warnings.warn_explicit(message, category, filename, lineno, registry=registry, **named)


_REGISTRIES: dict = {}  # filename -> warnings registry, for warnings from code that is not in a module file


def _module_of(filename):
    for m in list(sys.modules.values()):
        if getattr(m, "__file__", None) == filename:
            return m
    return None


def _die_with_parent():
    """Linux: this process gets SIGKILL when its parent dies (prctl PR_SET_PDEATHSIG), so that a parent killed
    mid-fold leaves no worker finishing its fold (nor holding the figure worker's input open); elsewhere the
    orphan check between folds does."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker(conn, work, take, parent_pid, k):
    """Take folds from the shared counter until none is left, send ('done', f, ok, payload) for each."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which terminates the workers
    _die_with_parent()
    try:
        while os.getppid() == parent_pid:  # (an orphan stops after its fold)
            f = take()
            if f is None:
                break
            ok, value, caught = _run_recording(work, f)
            conn.send(("done", f, ok, value if ok else _portable(value, f, k), _portable_warnings(caught)))
    except (BrokenPipeError, EOFError, OSError):  # the parent is gone or closed the pipe: nothing to report to
        pass
    finally:
        conn.close()


class FoldUnits:
    """The folds of one job on forked workers (module docstring); serial when started with one job."""

    def __init__(self):
        self.workers = []  # [(process, connection, slot)]
        self.work, self.k = None, 0
        self.here = []  # the folds this process computed (all of them when serial), in the order it did them

    @property
    def parallel(self) -> bool:
        return bool(self.workers)

    def start(self, work, k: int, jobs=None):
        """Fork min(jobs, k + 1) - 1 workers (jobs None: the available cores) that run ``work(f)`` for the folds
        f = 0 .. k-1 they take; work(f) returns picklable plain data. No workers when fork is not available."""
        self.work, self.k = work, k
        n = resolve_jobs(jobs, k + 1)
        if n <= 1 or not fork_available():
            return self
        ctx = mp.get_context("fork")
        self._next = ctx.RawValue("i", 0)  # the next fold to take
        self._claimed = ctx.RawArray("i", [-1] * (n - 1))  # the fold each worker took last (a dead worker's fold)
        self._lock = ctx.Lock()
        for slot in range(n - 1):
            parent_end, child_end = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_worker, args=(child_end, work, self._taker(slot), os.getpid(), k), daemon=True,
                            name=f"kinecal-cv-{slot + 1}")
            p.start()
            child_end.close()
            self.workers.append((p, parent_end, slot))
        return self

    def _taker(self, slot):
        def take():
            with self._lock:
                f = self._next.value
                if f >= self.k:
                    return None
                self._next.value = f + 1
                if slot is not None:
                    self._claimed[slot] = f
                return f

        return take

    def _stop_taking(self):
        with self._lock:
            self._next.value = self.k

    def results(self):
        """Each fold's work(f), f = 0 .. k-1 in order: computed here (serial), or gathered from the workers and
        from this process's own share. A failed fold raises its exception when every fold before it is done."""
        if not self.workers:
            for f in range(self.k):
                self.here.append(f)
                yield self.work(f)
            return
        from multiprocessing.connection import wait

        take_here = self._taker(None)
        done = {}  # fold -> (ok, payload or exception)
        shown = {}  # fold -> (how to show them, the warnings of its computation: a worker's sent, or kept here)
        live = {p.sentinel: (p, conn, slot) for p, conn, slot in self.workers}
        readers = {conn: slot for _, conn, slot in self.workers}

        def receive(conn):
            try:
                _, f, ok, payload, sent_warnings = conn.recv()
            except (EOFError, OSError):  # the worker closed its end (finished, or died: its sentinel says which)
                readers.pop(conn, None)
                return
            shown[f] = (_show_warnings, sent_warnings)
            done[f] = (True, payload) if ok else (False, _rebuild(*payload))
            if not ok:
                self._stop_taking()  # the serial loop would stop at the first failure: no new folds

        def bury(sentinel):
            p, conn, slot = live.pop(sentinel)
            while conn in readers and conn.poll():  # what it sent before it ended
                receive(conn)
            p.join()
            f = self._claimed[slot]
            if p.exitcode != 0 and f >= 0 and f not in done:
                code = p.exitcode
                how = (f"was killed by signal {signal.Signals(-code).name}" if code < 0 and -code in
                       signal.valid_signals() else f"exited with code {code}")
                done[f] = (False, WorkerDied(f"cross-validation fold {f + 1}/{self.k}: its worker process (pid "
                                             f"{p.pid}) {how}; nothing is a result"))
                self._stop_taking()

        def collect(timeout):
            for ready in wait(list(readers) + list(live), timeout):
                if ready in readers:
                    receive(ready)
                elif ready in live:
                    bury(ready)

        nxt = 0
        while nxt < self.k:
            if nxt in done:
                ok, value = done.pop(nxt)
                show, fold_warnings = shown.pop(nxt, (_show_kept, ()))
                show(fold_warnings)
                if not ok:
                    raise value
                yield value
                nxt += 1
                continue
            collect(0)
            if nxt in done:
                continue
            f = take_here()
            if f is not None:  # this process takes a fold too (it has finished its main fit)
                self.here.append(f)
                ok, value, kept = _run_here(self.work, f)
                done[f], shown[f] = (ok, value), (_show_kept, kept)
                if not ok:
                    self._stop_taking()
                continue
            if not live and not readers:  # every fold taken, no one left to finish nxt
                raise WorkerDied(f"cross-validation fold {nxt + 1}/{self.k}: no worker process returned it")
            collect(None)

    def close(self):
        """Stop and reap the workers (after the results, or on an error or Ctrl-C in the parent)."""
        for p, conn, _ in self.workers:
            if p.is_alive():
                p.terminate()
        for p, conn, _ in self.workers:
            p.join()
            conn.close()
        self.workers = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
