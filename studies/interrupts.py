"""A Ctrl-C that the command line saw, even where a library swallowed its KeyboardInterrupt.

CasADi turns a KeyboardInterrupt raised in a Python callback (kinecal's residuals, evaluated by Ipopt, and the
Callbacks' derivative constructions while an Ipopt instance is built) into a failed evaluation or a RuntimeError:
the job would then report a failed solve, a CasADi error, or go on with a fold counted as failed. The command line
notes SIGINT here when it arrives; whatever the job then returns or raises is the user's interrupt, and no
result.json is written after it (Calibration.save asks `check`)."""
from __future__ import annotations

import signal
import threading

_SEEN = [False]


def _note(signum, frame):
    _SEEN[0] = True
    raise KeyboardInterrupt


def install():
    """Note SIGINT from now on (Python's default handler otherwise: KeyboardInterrupt); returns the function that
    puts the previous handler back. A no-op off the main thread or where SIGINT is not Python's default (ignored,
    or a caller's own handler)."""
    _SEEN[0] = False
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = signal.getsignal(signal.SIGINT)
    if previous is not signal.default_int_handler:
        return lambda: None
    signal.signal(signal.SIGINT, _note)
    return lambda: signal.signal(signal.SIGINT, previous)


def seen() -> bool:
    """A SIGINT arrived since install()."""
    return _SEEN[0]


def check():
    """KeyboardInterrupt if a SIGINT arrived since install() (before a result is written)."""
    if _SEEN[0]:
        raise KeyboardInterrupt
