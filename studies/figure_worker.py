"""The residual figure drawn in a second process, so that matplotlib's import (~0.5 s) and the drawing run on
another core while the calibrate job imports, fits and writes its tables.

    worker = FigureWorker.start()          # None when no process can be started: draw in-process then
    ...                                     # the job's imports and fits; the worker imports matplotlib meanwhile
    worker.residual_figure(columns, title, stem, pdf)   # returns at once: the request is sent by a thread
    ...                                     # the cross-validation, the tables (kinecal calibrate asks as soon
                                            # as the main fit is done: calibrate(on_fitted=...))
    paths = worker.wait()                   # the files written here; the worker's FigureError raised here
    worker.close()                          # (the CLI keeps one per process: shared_worker(), closed at exit)

The worker (``python -m kinecal.studies.figure_worker``) draws with the same function as the in-process path,
style.residual_figure_bytes, in the same interpreter and matplotlib, and sends the files' bytes back; wait() writes
them (atomically, style.write_residual_figure), so nothing is written before the job asks for its files and the
files are the same bytes (the PDF holds its creation date, to the second, as matplotlib writes it in-process too;
SOURCE_DATE_EPOCH fixes it).
Requests and replies are pickled tuples on the worker's stdin and a private copy of its stdout (anything it prints
goes to stderr). It exits at end of input: when the parent closes the pipe or dies, never lingering. A worker that
stops without an answer (killed, crashed) costs a one-line note and the figure is drawn in-process.
"""
from __future__ import annotations

import atexit
import os
import pickle
import subprocess
import sys
import threading

from .style import FigureError, render_residual_figure, residual_figure_bytes, write_residual_figure


def command() -> list[str]:
    """The worker's command line: this interpreter, this module."""
    return [sys.executable, "-m", "kinecal.studies.figure_worker"]


def _same_columns(a, b) -> bool:
    """Two residuals tables (name -> column) with the same names in the same order and equal values (NaN equal)."""
    import numpy as np

    if list(a) != list(b):
        return False
    for name in a:
        x, y = np.asarray(a[name]), np.asarray(b[name])
        try:
            if not np.array_equal(x, y, equal_nan=True):
                return False
        except TypeError:  # (text columns: no NaN to compare)
            if not np.array_equal(x, y):
                return False
    return True


class FigureWorker:
    """The parent's handle on one worker process; one request at a time."""

    def __init__(self, proc, log=None):
        self._proc = proc
        self._log = log or (lambda m: print(m, file=sys.stderr))
        self._job = None  # the arguments of the request in flight (kept to draw in-process if the worker stops)
        self._sender = None

    @classmethod
    def start(cls, log=None) -> FigureWorker | None:
        """A worker started now (it imports matplotlib at once), or None when no process can be started."""
        try:
            # its own session: a Ctrl-C at the terminal stops the parent, whose exit ends the worker's input
            proc = subprocess.Popen(command(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True)
        except (OSError, ValueError, subprocess.SubprocessError):
            return None
        return cls(proc, log)

    def residual_figure(self, columns, title, stem, pdf=False):
        """Ask the worker to draw style.render_residual_figure(columns, title, stem, pdf); returns at once. The worker
        replies with the files' bytes and wait() writes them (atomically) and returns the paths; nothing is written
        before wait(). columns: the residuals table's columns (arrays); stem: the file path without extension."""
        if self._job is not None:  # a request its caller never waited for (its save failed): its reply dropped
            self._reply()
            self._job = None
        self._job = (columns, title, os.path.abspath(stem), bool(pdf))
        request = pickle.dumps(("residual", self._job), protocol=pickle.HIGHEST_PROTOCOL)

        def send():  # a thread: megabytes into a pipe the worker reads only after its imports must not block us
            try:
                self._proc.stdin.write(request)
                self._proc.stdin.flush()
            except (OSError, ValueError):  # it has stopped: wait() finds no answer and draws in-process
                pass

        self._sender = threading.Thread(target=send, name="kinecal-figure-request", daemon=True)
        self._sender.start()

    def asked(self, columns, title, stem, pdf=False) -> bool:
        """Whether the request in flight is this figure: the same columns (names, order and values), title and files
        (stem.png, and stem.pdf with pdf), so that a caller never writes a figure drawn from other residuals."""
        if self._job is None:
            return False
        have, have_title, have_stem, have_pdf = self._job
        return ((have_title, have_stem, have_pdf) == (title, os.path.abspath(stem), bool(pdf))
                and _same_columns(have, columns))

    def _reply(self):
        """The worker's reply to the request in flight, or None when it stopped without one. Interrupted (Ctrl-C)
        with the reply unread or half read, the pipe's next bytes are no longer a reply to the next request: the
        worker is retired (shared_worker starts a new one) rather than answering the next request with this one."""
        try:
            self._sender.join()
            try:
                return pickle.load(self._proc.stdout)
            except (EOFError, OSError, pickle.UnpicklingError):
                return None
        except BaseException:
            self._job = None
            self._kill()
            raise

    def _kill(self):
        """Retire the worker process now (shared_worker starts a new one when asked)."""
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.wait()

    def wait(self) -> list[str]:
        """Write the files of the request in flight and return their paths: the worker's bytes, or, when it stopped
        without answering, a one-line note and the figure drawn here. Its drawing error, or a file that cannot be
        written, is the FigureError the in-process drawing raises (same text)."""
        job = self._job
        if job is None:
            raise RuntimeError("FigureWorker: no figure was asked for")
        reply = self._reply()
        self._job = None
        if isinstance(reply, tuple) and reply[:1] == ("ok",):
            return write_residual_figure(job[2], reply[1])
        if isinstance(reply, tuple) and reply[:1] == ("error",):
            raise FigureError(reply[1])
        status = self._proc.poll()
        self._log(f"note: the figure process stopped without drawing the residual figure (exit status "
                  f"{'unknown' if status is None else status}); drawing it in this process")
        return render_residual_figure(*job)

    def cancel(self):
        """Drop the request in flight, if any (the job failed after asking): the worker is retired (killed, so the
        request's thread ends even mid-send; shared_worker starts a new one) and nothing is written."""
        if self._job is None:
            return
        self._job = None
        self._kill()
        self._sender.join()

    def alive(self) -> bool:
        return self._proc.poll() is None

    def close(self):
        """End the worker at once: it writes no file (its replies are bytes), so a figure asked for and never
        waited for (a fit or a table that failed) is simply dropped."""
        self._job = None
        self._kill()
        for f in (self._proc.stdin, self._proc.stdout):
            try:
                f.close()
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_SHARED: FigureWorker | None = None


def shared_worker(log=None) -> FigureWorker | None:
    """This process's one worker: started on the first call, reused by later ones (many runs in one process, a
    test session's, pay its start once), closed at exit; None when no process can be started."""
    global _SHARED
    if _SHARED is None or not _SHARED.alive():
        _SHARED = FigureWorker.start(log)
        if _SHARED is not None:
            atexit.register(_SHARED.close)
    return _SHARED


def main() -> int:
    """The worker: import matplotlib, then answer each pickled request on stdin until its end."""
    reply = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # a stray print (a library's) goes to stderr, never into the replies
    try:
        from .style import plt

        plt()  # the import and the style, ahead of the request
    except Exception:  # noqa: BLE001  the request reports it, as the in-process drawing would
        pass
    requests = sys.stdin.buffer
    while True:
        try:
            kind, job = pickle.load(requests)
        except EOFError:
            return 0
        try:
            answer = ("ok", residual_figure_bytes(*job)) if kind == "residual" else (
                "error", f"figure worker: unknown request {kind!r}")
        except FigureError as e:
            answer = ("error", str(e))
        pickle.dump(answer, reply, protocol=pickle.HIGHEST_PROTOCOL)
        reply.flush()


if __name__ == "__main__":
    sys.exit(main())
