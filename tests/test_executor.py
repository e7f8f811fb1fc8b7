"""studies/executor.py: serial == processes == dask to the last bit, resume, retry of a killed worker's chunk.

The identical-numbers tests run the real Monte Carlo task of studies/mc_open_chain.py (UR5 DH calibration with
Ipopt) in different processes, and check that the draws of one process reuse the solver built by its first draw
(and never evaluate another draw's data); the resume / retry tests use cheap tasks below that log every call to a file, so
the test can count which tasks ran how often. The dask tests start a LocalCluster of 2 worker processes on
127.0.0.1 (module fixture) and close it, in a child pytest of their own (test_the_dask_tests_in_their_own_process):
a closed cluster leaves threads of distributed alive in its process, and a process with other threads never forks
its folds (studies/parallel.py), so the fork tests that an xdist worker ran after them would fail."""
from __future__ import annotations

import argparse
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from kinecal.models import load_robot
from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
from kinecal.solvers import check_identifiability, clear_caches, methods, residuals_and_jacobian, solve
from kinecal.studies import executor as exe
from kinecal.studies import mc_open_chain as mc

TINY = mc.Design(n_poses=20, n_holdout=5)
DASK_HERE = os.environ.get("KINECAL_DASK_TESTS") == "this-process"  # set by the child pytest that runs them
DASK_TESTS = ("test_dask_identical_to_serial", "test_dask_killed_worker_chunk_is_retried",
              "test_study_tasks_identical_on_dask")


# ---------------------------------------------------------------------------------------------- task functions
def _log(log_dir, index):
    with open(os.path.join(log_dir, "calls.log"), "a") as f:  # O_APPEND: one line per call, any process
        f.write(f"{index}\n")


def _calls(log_dir) -> dict:
    path = os.path.join(log_dir, "calls.log")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        idx = [int(v) for v in f.read().split()]
    return {i: idx.count(i) for i in sorted(set(idx))}


def logged_task(payload, rng):
    """payload (log_dir, index): draws from the task's stream; fails while log_dir/fail-<index> exists."""
    log_dir, index = payload
    _log(log_dir, index)
    if os.path.exists(os.path.join(log_dir, f"fail-{index}")):
        raise ValueError(f"marker fail-{index} present")
    return {"index": index, "u": float(rng.normal()), "v": float(rng.uniform())}


def dying_task(payload, rng):
    """payload (log_dir, index): the process running task index 5 exits hard the first time (marker file)."""
    log_dir, index = payload
    _log(log_dir, index)
    marker = os.path.join(log_dir, "died-once")
    if index == 5 and not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(3)  # no exception, no cleanup: like a segfault or an OOM kill
    return {"index": index, "u": float(rng.normal()), "pid": 0}


def pid_task(payload, rng):
    return {"pid": os.getpid(), "u": float(rng.normal())}


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def dask_client():
    distributed = pytest.importorskip(
        "distributed", reason="dask.distributed is not installed: pip install -e '.[dask]' to run the dask tests")
    if not DASK_HERE:
        pytest.skip("the dask tests run in a child pytest of their own: test_the_dask_tests_in_their_own_process")
    cluster = distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1",
                                       dashboard_address=None)
    client = distributed.Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


@pytest.fixture(scope="module")
def pool():
    with exe.ProcessExecutor(2) as ex:
        yield ex


@pytest.fixture(scope="module")
def serial_reference():
    exe.clear_worker_cache()
    with exe.SerialExecutor() as ex:
        df = ex.map_chunks(mc.run_draw, mc.tasks_for(TINY, 6), 2, seed=7)
        return df, ex.last_run


# ---------------------------------------------------------------------------------------------- seeds / identity
def test_serial_draws_are_distinct_and_chunking_invariant(serial_reference):
    df, st = serial_reference
    assert len(df) == 12 and list(df["task"]) == sorted(df["task"])
    assert df["success"].all()
    # each draw its own stream: no two draws give the same error (a shared seed would)
    pose = df[df["kind"] == "pose"]["holdout_pos_rms_mm"]
    assert pose.nunique() == 6
    # the numbers do not depend on the chunk size (seed = (study seed, task index), not the chunk)
    with exe.SerialExecutor() as ex:
        df1 = ex.map_chunks(mc.run_draw, mc.tasks_for(TINY, 6), 1, seed=7)
    pd.testing.assert_frame_equal(df, df1, check_exact=True)
    # another study seed, other numbers
    with exe.SerialExecutor() as ex:
        df2 = ex.map_chunks(mc.run_draw, mc.tasks_for(TINY, 6), 2, seed=8)
    assert not np.allclose(df["holdout_pos_rms_mm"], df2["holdout_pos_rms_mm"])


def test_processes_identical_to_serial_and_build_once_per_worker(serial_reference, pool):
    ref, _ = serial_reference
    df = pool.map_chunks(mc.run_draw, mc.tasks_for(TINY, 6), 2, seed=7)
    pd.testing.assert_frame_equal(ref, df, check_exact=True)
    st = pool.last_run
    assert st.chunks_run == 3 and st.chunks_retried == 0
    # every worker that ran chunks loaded the chain exactly once; a second study on the same pool loads nothing
    assert all(w["builds"] == 1 for w in st.workers.values()), st.workers
    pool.map_chunks(mc.run_draw, mc.tasks_for(TINY, 4), 1, seed=9)
    assert pool.last_run.builds == 0 and pool.last_run.chunks_run == 4


def test_the_draws_of_a_process_reuse_the_solver_built_by_its_first(serial_reference, monkeypatch):
    """Each draw states a new problem (new data, same residual): the solver cache hands back the back end the first
    draw built, one per measurement kind, and the numbers are those of the reference run."""
    built = []

    class Counting(methods.LeastSquaresBackend):
        def __init__(self, problem, *a, **k):
            built.append(problem.info["kind"])
            super().__init__(problem, *a, **k)

    monkeypatch.setattr(methods, "LeastSquaresBackend", Counting)
    clear_caches()
    try:
        with exe.SerialExecutor() as ex:
            df = ex.map_chunks(mc.run_draw, mc.tasks_for(TINY, 6), 2, seed=7)
    finally:
        clear_caches()  # no counting back end outlives the test
    assert sorted(built) == ["pose", "position"]  # 12 solves, 2 builds
    pd.testing.assert_frame_equal(serial_reference[0], df, check_exact=True)


@pytest.mark.parametrize("n_rows", [32, 30])  # a whole number of chunks (no padding) and a padded one
def test_a_cached_solver_never_evaluates_stale_data(n_rows, rng):
    """Problems are immutable: changing the caller's array after building a problem changes nothing, the problem's
    arrays are read-only, and two problems of the same residual with different data, solved alternately through
    the same cached back end, each give their own answer (every evaluation path sees that problem's data)."""
    chain = load_robot("ur5", model="placement")
    Q = simulate.random_configurations(chain, n_rows, rng)
    probe = open_chain_ls(chain, simulate.measure(chain, Q, chain.params.nominal, "pose", 0, 0, rng))
    _, ident, _ = check_identifiability(probe)
    free = list(ident.identifiable)
    opts = OpenChainOptions(free=free)
    truths = [simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng, names=free) for _ in range(2)]
    rows = [simulate.measure(chain, Q, t, "pose", 0, 0, rng) for t in truths]
    problems = [open_chain_ls(chain, r, opts) for r in rows]
    assert problems[0].fingerprint == problems[1].fingerprint  # one residual: one cached back end serves both

    # the caller's arrays changed in place after the problem was built: the problem keeps its own copy
    y0 = problems[0].y.copy()
    rows[0].y[:] = rows[1].y
    rows[0].q[:] = 0.0
    assert np.array_equal(problems[0].y, y0) and not np.array_equal(problems[0].q, rows[0].q)
    # ... and nobody can change the problem's arrays
    for a in (problems[0].q, problems[0].y, problems[0].w, problems[0].x0, problems[0].free):
        assert not a.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        problems[0].y[0, 0] = 1.0

    idx = [problems[0].index(n) for n in free]
    for k in (0, 1, 0, 1):  # alternately through the same back end
        sol = solve(problems[k])
        assert sol.success and np.abs(sol.x[idx] - truths[k][idx]).max() < 1e-9, (k, sol.status)
        # the objective (summed chunk pass) and the residuals (per-row pass) evaluate this problem's data
        r, _ = residuals_and_jacobian(problems[k], sol.x)
        assert r.shape == (n_rows, 6) and abs(sol.objective - 0.5 * np.sum(r ** 2)) < 1e-12 * max(1.0, sol.objective)
    # a fresh back end for the second problem alone gives the same estimate
    clear_caches()
    fresh = solve(problems[1])
    assert np.abs(fresh.x - sol.x).max() < 1e-10


def test_dask_identical_to_serial(serial_reference, dask_client):
    ref, _ = serial_reference
    ex = exe.make_executor(dask_client)
    assert isinstance(ex, exe.DaskExecutor) and ex.n_workers == 2
    df = ex.map_chunks(mc.run_draw, mc.tasks_for(TINY, 6), 2, seed=7)
    ex.close()  # does not close a client it was given
    pd.testing.assert_frame_equal(ref, df, check_exact=True)
    assert all(w["builds"] <= 1 for w in ex.last_run.workers.values())
    # the same cluster through its address, as --executor dask://HOST:PORT gives it
    host_port = dask_client.scheduler.address.replace("tcp://", "")
    with exe.make_executor(f"dask://{host_port}") as ex2:
        df2 = ex2.map_chunks(mc.run_draw, mc.tasks_for(TINY, 6), 3, seed=7)
    pd.testing.assert_frame_equal(ref, df2, check_exact=True)
    assert dask_client.status == "running"


# ---------------------------------------------------------------------------------------------- resume
def test_resume_skips_finished_chunks(tmp_path):
    log, out = tmp_path / "log", tmp_path / "out"
    log.mkdir()
    tasks = [(str(log), i) for i in range(10)]
    (log / "fail-5").touch()
    with exe.SerialExecutor() as ex:
        with pytest.raises(exe.TaskError, match=r"task 5 \(chunk 2\)"):
            ex.map_chunks(logged_task, tasks, 2, seed=3, out_dir=str(out))
        assert ex.last_run.chunks_run == 5
        assert sorted(os.listdir(out / "chunks")) == ["chunk_00000.parquet", "chunk_00001.parquet", "manifest.json"]
        (log / "fail-5").unlink()
        before = _calls(str(log))
        df = ex.map_chunks(logged_task, tasks, 2, seed=3, out_dir=str(out))
        st = ex.last_run
    after = _calls(str(log))
    ran_again = {i: after[i] - before.get(i, 0) for i in after if after[i] != before.get(i, 0)}
    assert ran_again == {i: 1 for i in range(4, 10)}  # chunks 0 and 1 (tasks 0-3) were read, not rerun
    assert (st.chunks_resumed, st.chunks_run) == (2, 3)
    # the resumed table equals an uninterrupted run, to the last bit
    fresh = exe.SerialExecutor().map_chunks(logged_task, tasks, 2, seed=3, out_dir=str(tmp_path / "fresh"))
    pd.testing.assert_frame_equal(df, fresh, check_exact=True)
    # a third run computes nothing
    before = _calls(str(log))
    again = exe.SerialExecutor().map_chunks(logged_task, tasks, 2, seed=3, out_dir=str(out))
    assert _calls(str(log)) == before
    pd.testing.assert_frame_equal(df, again, check_exact=True)


def test_resume_with_other_settings_is_refused(tmp_path):
    log = tmp_path / "log"
    log.mkdir()
    tasks = [(str(log), i) for i in range(6)]
    exe.SerialExecutor().map_chunks(logged_task, tasks, 2, seed=3, out_dir=str(tmp_path / "o"))
    with pytest.raises(exe.ResumeMismatchError, match="chunk_size = 2.*chunk_size = 3"):
        exe.SerialExecutor().map_chunks(logged_task, tasks, 3, seed=3, out_dir=str(tmp_path / "o"))
    with pytest.raises(exe.ResumeMismatchError, match="seed"):
        exe.SerialExecutor().map_chunks(logged_task, tasks, 2, seed=4, out_dir=str(tmp_path / "o"))


# ---------------------------------------------------------------------------------------------- dead workers
def test_killed_worker_loses_only_its_chunk(tmp_path, pool):
    log = tmp_path / "log"
    log.mkdir()
    tasks = [(str(log), i) for i in range(12)]
    deaths0 = pool.deaths
    df = pool.map_chunks(dying_task, tasks, 2, seed=5, out_dir=str(tmp_path / "out"))
    st = pool.last_run
    assert pool.deaths - deaths0 == 1 and st.chunks_retried == 1
    # chunk 2 (tasks 4, 5) ran twice; every other task exactly once (the other worker's chunk was not lost)
    assert _calls(str(log)) == {i: (2 if i in (4, 5) else 1) for i in range(12)}
    assert len(pool.worker_pids()) == 2  # the dead worker was replaced
    # same numbers as a serial run in which nobody dies
    ref = exe.SerialExecutor().map_chunks(dying_task, tasks, 3, seed=5)  # marker exists now: no exit
    pd.testing.assert_frame_equal(ref, df, check_exact=True)


def test_worker_that_always_dies_gives_up(tmp_path):
    log = tmp_path / "log"
    log.mkdir()
    with exe.ProcessExecutor(1) as ex:
        with pytest.raises(exe.WorkerLostError, match=r"chunk 0 \(tasks 0\.\.0\).*died 2 times \(last exit code 4\)"):
            ex.map_chunks(_always_dies, [5], 1, retries=1)


def _always_dies(payload, rng):
    os._exit(4)


def test_dask_killed_worker_chunk_is_retried(tmp_path, dask_client):
    log = tmp_path / "log"
    log.mkdir()
    tasks = [(str(log), i) for i in range(8)]
    df = exe.DaskExecutor(dask_client).map_chunks(dying_task, tasks, 2, seed=5)
    calls = _calls(str(log))
    assert calls[5] == 2 and calls[4] == 2  # the dead worker's chunk ran again on a live worker
    ref = exe.SerialExecutor().map_chunks(dying_task, tasks, 2, seed=5)
    pd.testing.assert_frame_equal(ref, df, check_exact=True)


def test_the_dask_tests_in_their_own_process():
    """The dask tests (DASK_TESTS) pass in a child pytest: a LocalCluster, once closed, leaves threads of distributed
    running (its event loop, the offload pool), and this xdist worker's later fork tests must find none."""
    pytest.importorskip("distributed", reason="dask.distributed is not installed: pip install -e '.[dask]'")
    if DASK_HERE:
        pytest.skip("this is the child pytest")
    ids = [f"{__file__}::{name}" for name in DASK_TESTS]
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist", *ids],
                         env={**os.environ, "KINECAL_DASK_TESTS": "this-process"}, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0 and f"{len(DASK_TESTS)} passed" in run.stdout, run.stdout[-3000:] + run.stderr[-2000:]


# ---------------------------------------------------------------------------------------------- specs
@pytest.mark.parametrize("spec, culprit", [("procesess", "unknown executor 'procesess'"),
                                           ("processes:0", "positive integer, got '0'"),
                                           ("processes:two", "got 'two'"),
                                           ("dask://nohostport", "dask://HOST:PORT"),
                                           ("dask-scheduler-file:/nonexistent/s.json", "/nonexistent/s.json")])
def test_bad_executor_specs_name_the_culprit(spec, culprit):
    with pytest.raises(exe.ExecutorError, match=culprit.replace("(", r"\(")):
        exe.make_executor(spec)


def test_task_error_names_task_and_is_not_retried(tmp_path, pool):
    log = tmp_path / "log"
    log.mkdir()
    (log / "fail-3").touch()
    with pytest.raises(exe.TaskError, match=r"task 3 \(chunk 1\).*marker fail-3 present"):
        pool.map_chunks(logged_task, [(str(log), i) for i in range(6)], 2)
    assert _calls(str(log)).get(3) == 1


def test_add_executor_argument_and_specs():
    p = exe.add_executor_argument(argparse.ArgumentParser())
    assert p.parse_args([]).executor == "auto"
    assert p.parse_args(["--executor", "processes:3"]).executor == "processes:3"
    ex = exe.make_executor("processes:3")
    assert isinstance(ex, exe.ProcessExecutor) and ex.n_workers == 3 and ex.worker_pids() == []  # lazy start
    assert isinstance(exe.make_executor("serial"), exe.SerialExecutor)
    assert exe.auto_chunk_size(1000, 2) == 63 and exe.auto_chunk_size(3, 8) == 1


def test_resume_on_another_executor(tmp_path, pool):
    """Started serially, interrupted, finished on the process pool: the same table as one uninterrupted run."""
    log, out = tmp_path / "log", tmp_path / "out"
    log.mkdir()
    tasks = [(str(log), i) for i in range(8)]
    (log / "fail-6").touch()
    with pytest.raises(exe.TaskError, match="task 6"):
        exe.SerialExecutor().map_chunks(logged_task, tasks, 2, seed=11, out_dir=str(out))
    (log / "fail-6").unlink()
    df = pool.map_chunks(logged_task, tasks, 2, seed=11, out_dir=str(out))
    assert (pool.last_run.chunks_resumed, pool.last_run.chunks_run) == (3, 1)
    fresh = exe.SerialExecutor().map_chunks(logged_task, tasks, 2, seed=11)
    pd.testing.assert_frame_equal(df, fresh, check_exact=True)


def test_study_quick_writes_summary_and_resumes(tmp_path):
    s1 = mc.main(str(tmp_path), quick=True, executor="serial")
    assert s1["run"]["chunks_run"] == s1["run"]["n_chunks"] and "benchmark" not in s1
    first = pd.read_csv(tmp_path / "mc_open_chain_draws.csv")
    assert set(first["kind"]) == {"pose", "position"} and first["success"].all()
    # calibration helps: held-out error far below the uncalibrated model's
    assert (first["holdout_pos_rms_mm"] < 0.1 * first["nominal_pos_rms_mm"]).all()
    s2 = mc.main(str(tmp_path), quick=True, executor="serial")
    assert s2["run"]["chunks_resumed"] == s2["run"]["n_chunks"] and s2["run"]["chunks_run"] == 0
    pd.testing.assert_frame_equal(first, pd.read_csv(tmp_path / "mc_open_chain_draws.csv"), check_exact=True)
    assert s1["by_kind"] == s2["by_kind"]


def test_study_tasks_identical_on_dask(dask_client):
    """A study's own task function (robustness: one simulated seed, every loss) returns the same rows on dask as in
    this process: the task draws from the seed in its payload, never from where it runs."""
    from kinecal.studies import robustness as rb
    from kinecal.studies.progress import map_tasks

    free = rb.estimated_parameters(rb.study_chain())
    tasks = [rb.SeedTask(s, (0.1,), free) for s in (0, 1)]
    serial = map_tasks("serial", rb.run_seed, tasks, "seeds")
    assert len(serial) == 2 * len(rb.LOSSES) and serial["outliers"].eq(6).all()
    pd.testing.assert_frame_equal(serial, map_tasks(dask_client, rb.run_seed, tasks, "seeds", chunk_size=1),
                                  check_exact=True)
