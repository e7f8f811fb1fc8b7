"""Progress of long runs: a one-line counter on a terminal, silent in CI and when the output is not a terminal."""
from __future__ import annotations

import os
import sys
import time


def interactive(stream=None) -> bool:
    stream = stream or sys.stderr
    return bool(getattr(stream, "isatty", lambda: False)()) and not os.environ.get("CI")


class Progress:
    """``with Progress(total, "draws") as p: ... p.step()`` shows 'draws 37/100 (12 s)' on stderr, rewritten in place."""

    def __init__(self, total: int, label: str, stream=None):
        self.total, self.label, self.n = int(total), label, 0
        self.stream = stream or sys.stderr
        self.enabled = interactive(self.stream)
        self.t0 = time.perf_counter()

    def step(self, k: int = 1, note: str = ""):
        self.n += k
        if self.enabled:
            self.stream.write(f"\r{self.label} {self.n}/{self.total} ({time.perf_counter() - self.t0:.0f} s) {note}"
                              .ljust(60))
            self.stream.flush()

    def close(self):
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
