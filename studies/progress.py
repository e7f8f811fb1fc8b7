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


def map_tasks(executor, fn, tasks, label: str, chunk_size: int | None = None, seed: int = 0, out_dir=None,
              stream=None):
    """``executor.map_chunks(fn, tasks, ...)`` with a 'label 37/100 (12 s)' line counting finished tasks on a
    terminal (``Progress``); returns the table without the executor's ``task`` column, rows in task order.

    executor: a spec string, an Executor or a dask Client (``make_executor``); one this call makes is closed here.
    The tasks' random streams are the caller's affair: a task function that draws from its own seeded stream
    (named in its payload) and ignores the executor's generator returns the same rows on every executor."""
    from .executor import auto_chunk_size, make_executor

    tasks = list(tasks)
    ex = make_executor(executor)
    try:
        size = int(chunk_size) if chunk_size is not None else auto_chunk_size(len(tasks), ex.n_workers)
        with Progress(len(tasks), label, stream) as bar:
            def on_chunk(c, _df):  # chunk c holds tasks c*size .. (c+1)*size - 1
                bar.step(min(len(tasks), (c + 1) * size) - c * size)

            df = ex.map_chunks(fn, tasks, size, seed=seed, out_dir=out_dir, on_chunk=on_chunk)
    finally:
        if ex is not executor:
            ex.close()
    return df.drop(columns="task") if "task" in df.columns else df
