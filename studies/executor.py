"""One executor interface for studies: serial, a local process pool, or a dask.distributed cluster.

A study is a list of independent tasks (Monte Carlo draws, sweep points). Each task is a small picklable payload
(a frozen dataclass naming the problem and the draw) run by a module-level function ``fn(payload, rng)`` that
returns one row (dict) or a list of rows. ``Executor.map_chunks(fn, tasks, chunk_size, seed=..., out_dir=...)``

  * cuts the tasks into chunks of ``chunk_size`` consecutive tasks (chunk c = tasks c*size .. (c+1)*size - 1) and
    ships each chunk to a worker as one unit, so the per-chunk scheduling cost (a pipe round trip, ~1 ms; a dask
    task, ~5-20 ms) is paid once per ``chunk_size`` tasks. Default size: ceil(n_tasks / (8 * n_workers)), eight
    chunks per worker for load balance and resume granularity; with tasks of >= 10 ms and >= 10 tasks per chunk
    the scheduling overhead is < 1 % of the work (measured and reported in ``last_run``);
  * gives task i the generator ``np.random.default_rng(np.random.SeedSequence([seed, i]))``: its numbers depend
    only on (study seed, task index), never on the executor, the chunking or the worker that runs it, so
    serial, processes and dask return identical tables;
  * streams finished chunks back into one pandas table (column ``task`` = task index, rows sorted by it);
  * with ``out_dir``: writes one file per finished chunk, ``out_dir/chunks/chunk_00012.parquet``, atomically
    (write to a temporary name, then rename), and a manifest (number of tasks, chunk size, seed, function, a
    digest of the payloads). A rerun reads the finished chunks instead of recomputing them, so an interrupted
    study resumes; a rerun with other settings is refused (ResumeMismatchError) rather than mixing two studies;
  * a worker process that dies (segfault, OOM kill, os._exit) loses only the chunk it was running: the chunk
    goes back in the queue and a fresh worker replaces the dead one (``retries`` times per chunk, then
    WorkerLostError). On dask the scheduler does the same (``distributed.scheduler.allowed-failures``).
    A task that raises is a bug or a bad input, not bad luck: it is not retried, it stops the run with a
    TaskError naming the task, and the chunks finished so far stay on disk.

Per-worker reuse: ``worker_cached(key, build)`` returns the object built by ``build(key)`` once per process and
key (a bounded cache: the last WORKER_CACHE_SIZE keys). Task functions call it with the study's description (a
frozen dataclass: robot, model, measurement kind, ...) so every worker loads each chain once, from the
description; the solvers built for it are kept by kinecal.solvers itself (keyed by the problem's fingerprint), so
each task only states its problem and solves it. Nothing CasADi crosses a process boundary, only payloads and
result rows.

Executors: ``make_executor(spec)`` with spec

    "serial"                       in this process
    "processes" | "processes:N"    N spawned worker processes (default: the cores this process may use)
    "dask://HOST:PORT"             an existing dask scheduler (tcp://HOST:PORT), e.g. one started by dask-scheduler
    "dask-scheduler-file:PATH"     an existing dask scheduler described by its scheduler file
    "dask-local" | "dask-local:N"  a LocalCluster of N worker processes on 127.0.0.1, closed with the executor
    a dask.distributed.Client      used as is (and not closed: the caller owns it)
    "auto" | None                  processes when more than one core is free, else serial

The processes executor spawns fresh interpreters: a script that uses it needs the usual
``if __name__ == "__main__":`` guard (a worker re-imports the main module; without the guard every worker would
start the study again, die, and the chunk ends in WorkerLostError after its retries).
Dask workers must import the task function: kinecal must be installed in the workers' environment. Executors
are context managers (``with make_executor("processes:2") as ex: ...``); ``close()`` stops what they started.
"""
from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
import pickle
import socket
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import wait as _wait_ready

import numpy as np

from kinecal.models.common import BoundedCache, atomic_write, available_cores

CHUNKS_PER_WORKER = 8
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


# ---------------------------------------------------------------------------------------------- errors
class ExecutorError(ValueError):
    """A bad executor specification or resume request (the message names the culprit)."""


class ResumeMismatchError(ExecutorError):
    """out_dir/chunks holds chunks of a study run with other settings."""


class TaskError(RuntimeError):
    """A task raised: not retried (a deterministic failure), names the task and chunk, carries the traceback."""


class WorkerLostError(RuntimeError):
    """A chunk's worker died more often than the retry budget allows."""


# ---------------------------------------------------------------------------------------------- seeds
def task_rng(study_seed: int, task_index: int) -> np.random.Generator:
    """The random stream of task `task_index` of a study: a function of (study seed, task index) only."""
    return np.random.default_rng(np.random.SeedSequence([int(study_seed), int(task_index)]))


# ---------------------------------------------------------------------------------------------- per-worker cache
WORKER_CACHE_SIZE = 16
_CACHE = BoundedCache(WORKER_CACHE_SIZE)  # keys are the task descriptions (values), never id()
_CACHE_LOCK = threading.Lock()
_BUILDS = {"n": 0, "s": 0.0}  # builds done in this process (for the chunk statistics)
_MISSING = object()


def worker_cached(key, build):
    """``build(key)``, computed once per process and key (a hashable description), then reused.

    Thread-safe (dask workers may run several threads, and the LRU order changes on every read): the lookup and
    the build run under the lock, so two threads of one worker never build the same object twice."""
    with _CACHE_LOCK:
        hit = _CACHE.get(key, _MISSING)
        if hit is not _MISSING:
            return hit
        t0 = time.perf_counter()
        value = _CACHE.put(key, build(key))
        _BUILDS["n"] += 1
        _BUILDS["s"] += time.perf_counter() - t0
        return value


def clear_worker_cache():
    """Forget this process's built objects (the serial benchmark starts cold, like a fresh worker)."""
    with _CACHE_LOCK:
        _CACHE.clear()


def worker_builds() -> int:
    """Number of objects ``worker_cached`` has built in this process."""
    return _BUILDS["n"]


# ---------------------------------------------------------------------------------------------- chunk runner
@dataclass
class ChunkResult:
    chunk: int
    rows: list  # one dict per row, each with 'task'
    worker: str  # host:pid
    t_start: float  # time.time() on the worker
    t_end: float
    task_s: float  # wall time inside fn
    task_cpu_s: float  # CPU time of this process inside fn (< task_s when other processes share the core)
    build_s: float  # time inside worker_cached builds (counted inside task_s too)
    builds: int


def _run_chunk(fn, chunk: int, tasks, seed: int) -> ChunkResult:
    """Run one chunk [(task index, payload), ...] in this process."""
    t_start = time.time()
    b0n, b0s = _BUILDS["n"], _BUILDS["s"]
    rows, task_s, cpu_s = [], 0.0, 0.0
    for index, payload in tasks:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            out = fn(payload, task_rng(seed, index))
        except Exception as e:
            raise TaskError(f"task {index} (chunk {chunk}) of {_fn_name(fn)} failed: {type(e).__name__}: {e}\n"
                            f"{traceback.format_exc()}") from None
        task_s += time.perf_counter() - t0
        cpu_s += time.process_time() - c0
        for r in ([out] if isinstance(out, dict) else list(out)):
            if not isinstance(r, dict):
                raise TaskError(f"task {index} (chunk {chunk}) of {_fn_name(fn)} returned a {type(r).__name__}; "
                                f"a task returns a dict (one row) or a list of dicts")
            rows.append({"task": int(index), **r})
    return ChunkResult(chunk, rows, f"{socket.gethostname()}:{os.getpid()}", t_start, time.time(), task_s, cpu_s,
                       _BUILDS["s"] - b0s, _BUILDS["n"] - b0n)


def _fn_name(fn) -> str:
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"


def auto_chunk_size(n_tasks: int, n_workers: int) -> int:
    """ceil(n_tasks / (CHUNKS_PER_WORKER * n_workers)), at least 1."""
    return max(1, math.ceil(n_tasks / (CHUNKS_PER_WORKER * max(1, n_workers))))


# ---------------------------------------------------------------------------------------------- run statistics
@dataclass
class RunStats:
    """What one map_chunks call did. Times in seconds.

    overhead_fraction = 1 - task_s / (wall_s * n_workers): every worker-second not spent inside a task
      (process start and imports, NLP builds inside tasks excluded, idle tail, scheduling, file output);
    scheduling_overhead_fraction = (idle gaps between consecutive chunks of a worker + in-worker bookkeeping
      outside the tasks) / task_s: the cost of chunked scheduling per unit of work;
    cpu_share = task_cpu_s / task_s: CPU seconds per task second (1 for a single-threaded task on a free core;
      below 1 when other processes of this OS compete for the cores; above 1 when BLAS threads spin). Contention
      from outside the OS (a virtual machine's host) does not show here: the tasks just take longer."""
    executor: str
    n_workers: int
    n_tasks: int
    chunk_size: int
    n_chunks: int
    chunks_run: int
    chunks_resumed: int
    chunks_retried: int
    wall_s: float = 0.0
    task_s: float = 0.0
    task_cpu_s: float = 0.0
    build_s: float = 0.0
    builds: int = 0
    gap_s: float = 0.0
    bookkeeping_s: float = 0.0
    workers: dict = field(default_factory=dict)  # worker -> {chunks, tasks_s, builds}

    @property
    def overhead_fraction(self) -> float:
        return float(1 - self.task_s / (self.wall_s * self.n_workers)) if self.wall_s > 0 else float("nan")

    @property
    def scheduling_overhead_fraction(self) -> float:
        return float((self.gap_s + self.bookkeeping_s) / self.task_s) if self.task_s > 0 else float("nan")

    @property
    def cpu_share(self) -> float:
        return float(self.task_cpu_s / self.task_s) if self.task_s > 0 else float("nan")

    def as_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("executor", "n_workers", "n_tasks", "chunk_size", "n_chunks",
                                           "chunks_run", "chunks_resumed", "chunks_retried", "wall_s", "task_s",
                                           "task_cpu_s", "build_s", "builds", "gap_s", "bookkeeping_s")}
        d["overhead_fraction"] = self.overhead_fraction
        d["scheduling_overhead_fraction"] = self.scheduling_overhead_fraction
        d["cpu_share"] = self.cpu_share
        d["workers"] = self.workers
        return d

    def _absorb(self, results: list[ChunkResult]):
        by_worker: dict = {}
        for r in results:
            by_worker.setdefault(r.worker, []).append(r)
            self.task_s += r.task_s
            self.task_cpu_s += r.task_cpu_s
            self.build_s += r.build_s
            self.builds += r.builds
            self.bookkeeping_s += max(0.0, (r.t_end - r.t_start) - r.task_s)
        for w, rs in by_worker.items():
            rs.sort(key=lambda r: r.t_start)
            self.gap_s += sum(max(0.0, b.t_start - a.t_end) for a, b in zip(rs[:-1], rs[1:]))
            self.workers[w] = {"chunks": len(rs), "task_s": sum(r.task_s for r in rs),
                               "builds": sum(r.builds for r in rs)}


# ---------------------------------------------------------------------------------------------- chunk files
class _ChunkStore:
    """out_dir/chunks: manifest.json + chunk_NNNNN.parquet (csv when pyarrow is missing)."""

    def __init__(self, out_dir, manifest: dict):
        self.dir = os.path.join(out_dir, "chunks")
        os.makedirs(self.dir, exist_ok=True)
        try:
            import pyarrow  # noqa: F401
            self.ext = "parquet"
        except ImportError:
            self.ext = "csv"
        path = os.path.join(self.dir, "manifest.json")
        if os.path.exists(path):
            with open(path) as f:
                old = json.load(f)
            for k, v in manifest.items():
                if old.get(k) != v:
                    raise ResumeMismatchError(
                        f"{path} was written by a run with {k} = {old.get(k)!r}, this run has {k} = {v!r}: rerun "
                        f"with the same settings to resume, or use another output directory")
        else:
            atomic_write(path, lambda f: json.dump(manifest, f, indent=2))

    def path(self, chunk: int) -> str:
        return os.path.join(self.dir, f"chunk_{chunk:05d}.{self.ext}")

    def finished(self, n_chunks: int) -> list[int]:
        return [c for c in range(n_chunks) if os.path.exists(self.path(c))]

    def read(self, chunk: int):
        import pandas as pd

        p = self.path(chunk)
        return pd.read_parquet(p) if self.ext == "parquet" else pd.read_csv(p)

    def write(self, chunk: int, df):
        # atomic: a chunk file either exists complete or not at all (resume trusts every chunk file it finds)
        if self.ext == "parquet":
            atomic_write(self.path(chunk), lambda p: df.to_parquet(p, index=False), binary_path=True)
        else:  # %.17g: floats round-trip exactly
            atomic_write(self.path(chunk), lambda p: df.to_csv(p, index=False, float_format="%.17g"),
                         binary_path=True)


def _frame(rows):
    import pandas as pd

    return pd.DataFrame(rows) if rows else pd.DataFrame({"task": pd.Series([], dtype="int64")})


# ---------------------------------------------------------------------------------------------- executors
class Executor:
    """Base: chunking, seeds, resume and result assembly; subclasses only run chunks (``_run``)."""

    name = "executor"
    n_workers = 1

    def __init__(self):
        self.last_run: RunStats | None = None

    def map_chunks(self, fn, tasks, chunk_size: int | None = None, *, seed: int = 0, out_dir: str | None = None,
                   retries: int = 2, on_chunk=None):
        """Run ``fn(payload, rng)`` on every payload of `tasks`, chunked; return one pandas DataFrame.

        fn: a module-level function (pickled by reference), returning a dict (one row) or a list of dicts.
        chunk_size: tasks per chunk [default auto_chunk_size]. seed: the study seed (task i gets task_rng(seed, i)).
        out_dir: write/resume out_dir/chunks/. retries: re-runs of a chunk whose worker died. on_chunk(chunk,
        DataFrame): called as each chunk arrives (in completion order). Statistics in ``self.last_run``."""
        tasks = list(tasks)
        n = len(tasks)
        size = int(chunk_size) if chunk_size is not None else auto_chunk_size(n, self.n_workers)
        if size < 1:
            raise ExecutorError(f"chunk_size must be >= 1, got {chunk_size}")
        if retries < 0:
            raise ExecutorError(f"retries must be >= 0, got {retries}")
        n_chunks = math.ceil(n / size)
        chunks = {c: [(i, tasks[i]) for i in range(c * size, min(n, (c + 1) * size))] for c in range(n_chunks)}
        frames: dict = {}
        store = None
        t0 = time.perf_counter()
        if out_dir is not None:
            store = _ChunkStore(out_dir, {"n_tasks": n, "chunk_size": size, "seed": int(seed), "fn": _fn_name(fn),
                                          "tasks_sha256": _digest(tasks)})
            for c in store.finished(n_chunks):
                frames[c] = store.read(c)
        todo = [c for c in range(n_chunks) if c not in frames]
        stats = RunStats(self.name, self.n_workers, n, size, n_chunks, len(todo), n_chunks - len(todo), 0)
        results: list[ChunkResult] = []

        def accept(res: ChunkResult):
            df = _frame(res.rows)
            if store is not None:
                store.write(res.chunk, df)
            frames[res.chunk] = df
            results.append(res)
            if on_chunk is not None:
                on_chunk(res.chunk, df)

        try:
            if todo:
                stats.chunks_retried = self._run(fn, [(c, chunks[c]) for c in todo], int(seed), accept, retries)
        finally:
            stats.wall_s = time.perf_counter() - t0
            stats._absorb(results)
            self.last_run = stats
        import pandas as pd

        parts = [frames[c] for c in range(n_chunks) if len(frames[c])]
        if not parts:
            return _frame([])
        return pd.concat(parts, ignore_index=True).sort_values("task", kind="stable").reset_index(drop=True)

    def _run(self, fn, chunks, seed, accept, retries) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def describe(self) -> str:
        return f"{self.name} ({self.n_workers} worker{'s' if self.n_workers != 1 else ''})"


def _digest(tasks) -> str:
    try:
        return hashlib.sha256(pickle.dumps(tasks, protocol=4)).hexdigest()[:16]
    except (pickle.PicklingError, TypeError, AttributeError) as e:
        raise ExecutorError(f"the task payloads must be picklable (they go to worker processes): {e}") from None


class SerialExecutor(Executor):
    """Chunks run one after the other in this process (the reference; also the cache of this process)."""

    name = "serial"

    def _run(self, fn, chunks, seed, accept, retries):
        for c, tasks in chunks:
            accept(_run_chunk(fn, c, tasks, seed))
        return 0


def _process_worker(conn, env):
    """Worker loop: receive (fn, chunk, tasks, seed), send ('ok', ChunkResult) or ('error', message)."""
    os.environ.update(env)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        fn, chunk, tasks, seed = msg
        try:
            out = ("ok", _run_chunk(fn, chunk, tasks, seed))
        except TaskError as e:
            out = ("error", str(e))
        except Exception as e:  # anything else here is an executor bug: report it, keep the traceback
            out = ("error", f"chunk {chunk}: {type(e).__name__}: {e}\n{traceback.format_exc()}")
        conn.send(out)


class _Worker:
    def __init__(self, ctx, env):
        self.conn, child = ctx.Pipe()
        # the BLAS thread pools of N workers would oversubscribe the cores: one thread each
        self.process = ctx.Process(target=_process_worker, args=(child, env), daemon=True,
                                   name="kinecal-worker")
        self.process.start()
        child.close()
        self.chunk = None  # (chunk id, tasks) being run


class ProcessExecutor(Executor):
    """N worker processes (spawned: a fresh interpreter, nothing inherited but sys.path and the environment),
    each with its own pipe. The pool survives between map_chunks calls (the workers keep their built NLPs);
    a dead worker is replaced and its chunk re-queued."""

    name = "processes"

    def __init__(self, n_workers: int | None = None, start_method: str = "spawn"):
        super().__init__()
        n = available_cores() if n_workers is None else int(n_workers)
        if n < 1:
            raise ExecutorError(f"processes executor needs >= 1 worker, got {n_workers}")
        self.n_workers = n
        self._ctx = mp.get_context(start_method)
        self._env = {k: "1" for k in THREAD_ENV}
        self._workers: list[_Worker] = []
        self.deaths = 0  # workers that died during this executor's life

    def _ensure_workers(self):
        self._workers = [w for w in self._workers if w.process.is_alive()]
        while len(self._workers) < self.n_workers:
            self._workers.append(_Worker(self._ctx, self._env))

    def _run(self, fn, chunks, seed, accept, retries):
        self._ensure_workers()
        try:
            return self._dispatch(fn, chunks, seed, accept, retries)
        except BaseException:
            # a failed or interrupted run: the busy workers' answers would reach the next run, so stop them
            for w in self._workers:
                if w.chunk is not None:
                    w.process.terminate()
                    w.process.join(timeout=5)
                    w.conn.close()
            self._workers = [w for w in self._workers if w.chunk is None]
            raise

    def _dispatch(self, fn, chunks, seed, accept, retries):
        pending = deque(chunks)
        attempts: dict = {}
        retried = 0
        while pending or any(w.chunk is not None for w in self._workers):
            for w in self._workers:
                if w.chunk is None and pending:
                    c, tasks = pending.popleft()
                    w.chunk = (c, tasks)
                    w.conn.send((fn, c, tasks, seed))
            busy = [w for w in self._workers if w.chunk is not None]
            ready = set(_wait_ready([w.conn for w in busy] + [w.process.sentinel for w in busy]))
            for w in busy:
                if w.conn in ready or w.process.sentinel in ready:
                    msg = None
                    try:
                        if w.conn.poll():
                            msg = w.conn.recv()
                    except (EOFError, OSError):
                        msg = None
                    if msg is None:  # died without answering: only its own chunk is lost
                        if w.process.is_alive():
                            continue
                        c, tasks = w.chunk
                        attempts[c] = attempts.get(c, 0) + 1
                        self.deaths += 1
                        w.process.join()
                        code = w.process.exitcode
                        self._workers.remove(w)
                        if attempts[c] > retries:
                            raise WorkerLostError(f"chunk {c} (tasks {tasks[0][0]}..{tasks[-1][0]}): its worker "
                                                  f"died {attempts[c]} times (last exit code {code}); giving up "
                                                  f"after {retries} retries")
                        retried += 1
                        pending.appendleft((c, tasks))
                        self._workers.append(_Worker(self._ctx, self._env))
                        continue
                    w.chunk = None
                    kind, payload = msg
                    if kind == "error":
                        raise TaskError(payload)
                    # hand the idle worker its next chunk before writing this one to disk
                    if pending:
                        c, tasks = pending.popleft()
                        w.chunk = (c, tasks)
                        w.conn.send((fn, c, tasks, seed))
                    accept(payload)
        return retried

    def close(self):
        for w in self._workers:
            try:
                w.conn.send(None)
            except (OSError, BrokenPipeError):
                pass
        for w in self._workers:
            w.process.join(timeout=5)
            if w.process.is_alive():  # stuck in a task: stop it
                w.process.terminate()
                w.process.join(timeout=5)
            w.conn.close()
        self._workers = []

    def worker_pids(self) -> list[int]:
        return [w.process.pid for w in self._workers]


class DaskExecutor(Executor):
    """Chunks as dask.distributed tasks (at most 2 per worker in flight, so results stream back and the
    scheduler keeps every worker fed). Worker deaths are retried by the dask scheduler itself."""

    name = "dask"

    def __init__(self, client, owns_client: bool = False, cluster=None):
        super().__init__()
        self.client, self._owns, self._cluster = client, owns_client, cluster
        info = client.scheduler_info()
        self.n_workers = max(1, sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()))
        self.address = client.scheduler.address

    def _run(self, fn, chunks, seed, accept, retries):
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        token = hashlib.sha256(f"{time.time_ns()}-{os.getpid()}".encode()).hexdigest()[:10]
        queue = deque(chunks)
        meta: dict = {}

        def submit():
            c, tasks = queue.popleft()
            fut = self.client.submit(_run_chunk, fn, c, tasks, seed, key=f"kinecal-chunk-{token}-{c}", pure=False)
            meta[fut.key] = (c, tasks)
            return fut

        live: dict = {}
        first = [submit() for _ in range(min(len(queue), 2 * self.n_workers))]
        live.update((f.key, f) for f in first)
        ac = as_completed(first)
        try:
            for fut in ac:
                live.pop(fut.key, None)
                c, tasks = meta.pop(fut.key)
                try:
                    res = fut.result()
                except KilledWorker as e:
                    raise WorkerLostError(f"chunk {c} (tasks {tasks[0][0]}..{tasks[-1][0]}): the dask scheduler "
                                          f"gave up after its workers died running it ({e})") from None
                if queue:
                    nxt = submit()
                    live[nxt.key] = nxt
                    ac.add(nxt)
                accept(res)
        except BaseException:
            if live:  # a failed run leaves nothing running on the cluster
                self.client.cancel(list(live.values()))
            raise
        return 0  # dask retries deaths internally and does not report them

    def close(self):
        if self._owns:
            self.client.close()
            if self._cluster is not None:
                self._cluster.close()

    def describe(self) -> str:
        return f"dask at {self.address} ({self.n_workers} worker threads)"


# ---------------------------------------------------------------------------------------------- factory
def local_dask_cluster(n_workers: int = 2):
    """A dask LocalCluster of n worker processes on loopback, one thread each, no dashboard."""
    from distributed import LocalCluster

    return LocalCluster(n_workers=n_workers, processes=True, threads_per_worker=1, host="127.0.0.1",
                        dashboard_address=None)


def _positive(spec, text):
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise ExecutorError(f"executor '{spec}': the worker count must be a positive integer, got '{text}'")
    return n


def _dask():
    try:
        import distributed
    except ImportError:
        raise ExecutorError("the dask executors need dask.distributed: pip install 'dask[distributed]' "
                            "(or pip install -e '.[dask]')") from None
    return distributed


def make_executor(spec=None) -> Executor:
    """An Executor from a specification (see the module docstring); an Executor is returned as is."""
    if isinstance(spec, Executor):
        return spec
    if spec is None or spec == "auto":
        return ProcessExecutor() if available_cores() > 1 else SerialExecutor()
    if not isinstance(spec, str):
        try:
            from distributed import Client
        except ImportError:
            Client = None
        if Client is not None and isinstance(spec, Client):
            return DaskExecutor(spec, owns_client=False)
        raise ExecutorError(f"executor must be a string, an Executor or a dask Client, got {type(spec).__name__}")
    s = spec.strip()
    if s == "serial":
        return SerialExecutor()
    if s == "processes" or s.startswith("processes:"):
        return ProcessExecutor(None if s == "processes" else _positive(spec, s.split(":", 1)[1]))
    if s.startswith("dask://"):
        addr = s[len("dask://"):]
        host, _, port = addr.rpartition(":")
        if not host or not port.isdigit():
            raise ExecutorError(f"executor '{spec}': expected dask://HOST:PORT")
        client = _dask().Client(f"tcp://{host}:{port}", timeout=10)
        return DaskExecutor(client, owns_client=True)
    if s.startswith("dask-scheduler-file:"):
        path = s.split(":", 1)[1]
        if not os.path.exists(path):
            raise ExecutorError(f"executor '{spec}': scheduler file {path} does not exist")
        client = _dask().Client(scheduler_file=path, timeout=10)
        return DaskExecutor(client, owns_client=True)
    if s == "dask-local" or s.startswith("dask-local:"):
        n = 2 if s == "dask-local" else _positive(spec, s.split(":", 1)[1])
        _dask()
        cluster = local_dask_cluster(n)
        from distributed import Client

        return DaskExecutor(Client(cluster), owns_client=True, cluster=cluster)
    raise ExecutorError(f"unknown executor '{spec}': use serial, processes[:N], dask://HOST:PORT, "
                        f"dask-scheduler-file:PATH, dask-local[:N] or auto")


def map_chunks(fn, tasks, chunk_size: int | None = None, executor="serial", **kwargs):
    """One-shot ``make_executor(executor).map_chunks(fn, tasks, chunk_size, **kwargs)``; closes what it
    started (an Executor or Client passed in stays open)."""
    ex = make_executor(executor)
    try:
        return ex.map_chunks(fn, tasks, chunk_size, **kwargs)
    finally:
        if ex is not executor and not _is_client(executor):
            ex.close()


def _is_client(obj) -> bool:
    try:
        from distributed import Client
    except ImportError:
        return False
    return isinstance(obj, Client)


def add_executor_argument(parser, default: str = "auto"):
    """``--executor SPEC`` on an argparse parser (value: see make_executor)."""
    parser.add_argument("--executor", default=default, metavar="SPEC",
                        help="where a study's tasks run: serial | processes[:N] | dask://HOST:PORT | "
                             "dask-scheduler-file:PATH | dask-local[:N] | auto (processes when more than one "
                             f"core is free) [{default}]")
    return parser
