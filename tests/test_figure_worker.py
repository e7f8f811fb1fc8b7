"""studies/figure_worker.py: the residual figure drawn in a second process is the in-process drawing's bytes; a
worker that cannot start or that stops falls back to drawing here; its rendering error is the in-process error's
text, one line from the CLI; it ends with its parent."""
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from kinecal.studies import figure_worker
from kinecal.studies.figure_worker import FigureWorker
from kinecal.studies.style import DENSITY_ABOVE, FigureError, render_residual_figure


def _columns(n, n_hold):
    """A residuals table's plotted columns: train then held-out rows, errors over decades (a log axis)."""
    rng = np.random.default_rng(7)
    return {"set": np.array(["train"] * (n - n_hold) + ["holdout"] * n_hold, dtype=object),
            "pos_mm_frames_only": rng.lognormal(0.0, 0.3, n), "pos_mm_calibrated": rng.lognormal(-4.0, 0.3, n),
            "rot_deg_frames_only": rng.lognormal(-1, 0.2, n), "rot_deg_calibrated": rng.lognormal(-5, 0.2, n)}


def _bytes(paths):
    return [open(p, "rb").read() for p in paths]


def test_the_worker_draws_the_in_process_bytes_and_raises_its_error(tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")  # the PDF's creation date, else the second it is written
    worker = FigureWorker.start()
    assert worker is not None
    try:
        # markers (few rows) and the 2-D histogram (above DENSITY_ABOVE rows), PNG and PDF
        for n, n_hold, pdf in ((120, 30, True), (DENSITY_ABOVE + 50, 400, False)):
            cols = _columns(n, n_hold)
            worker.residual_figure(cols, f"{n} rows", str(tmp_path / f"w{n}"), pdf=pdf)
            there = worker.wait()
            here = render_residual_figure(cols, f"{n} rows", str(tmp_path / f"h{n}"), pdf=pdf)
            assert [os.path.basename(p)[1:] for p in there] == [os.path.basename(p)[1:] for p in here]
            assert len(here) == (2 if pdf else 1)
            assert _bytes(there) == _bytes(here)
        # a file that cannot be written: the in-process FigureError's text, raised by wait()
        (tmp_path / "bad.png").mkdir()
        cols = _columns(20, 5)
        with pytest.raises(FigureError) as here:
            render_residual_figure(cols, "t", str(tmp_path / "bad"))
        worker.residual_figure(cols, "t", str(tmp_path / "bad"))
        with pytest.raises(FigureError) as there:
            worker.wait()
        assert str(there.value) == str(here.value)
        assert "bad.png" in str(here.value) and "IsADirectoryError" in str(here.value)
    finally:
        worker.close()
    assert not worker.alive()


def test_a_worker_that_stops_is_replaced_by_drawing_here_with_a_note(tmp_path):
    notes = []
    worker = FigureWorker.start(log=notes.append)
    worker._proc.kill()  # a crash, an OOM kill
    worker._proc.wait()
    cols = _columns(50, 10)
    worker.residual_figure(cols, "t", str(tmp_path / "w"))
    there = worker.wait()
    assert len(notes) == 1 and "drawing it in this process" in notes[0] and "\n" not in notes[0]
    assert _bytes(there) == _bytes(render_residual_figure(cols, "t", str(tmp_path / "h")))
    worker.close()


def test_an_interrupted_wait_retires_the_worker_so_no_reply_answers_the_wrong_request(tmp_path, monkeypatch):
    """Ctrl-C while waiting for figure A leaves A's reply in the pipe: the worker is retired, and figure B is drawn
    (here, with the note) at B's path, not answered with A's reply."""
    notes = []
    worker = FigureWorker.start(log=notes.append)
    cols = _columns(40, 10)
    worker.residual_figure(cols, "a", str(tmp_path / "a"))
    real_load = figure_worker.pickle.load

    def interrupted(f):
        monkeypatch.setattr(figure_worker.pickle, "load", real_load)
        raise KeyboardInterrupt

    monkeypatch.setattr(figure_worker.pickle, "load", interrupted)
    with pytest.raises(KeyboardInterrupt):
        worker.wait()
    assert not worker.alive()
    worker.residual_figure(cols, "b", str(tmp_path / "b"))
    there = worker.wait()
    assert [os.path.basename(p) for p in there] == ["b.png"] and len(notes) == 1
    assert _bytes(there) == _bytes(render_residual_figure(cols, "b", str(tmp_path / "h")))
    worker.close()


def test_a_worker_that_cannot_start_leaves_the_cli_drawing_here(tmp_path, monkeypatch, capsys):
    from kinecal.studies.calibration import Calibration
    from kinecal.studies.cli import main

    monkeypatch.setattr(figure_worker, "command", lambda: [str(tmp_path / "no-such-python")])
    monkeypatch.setattr(figure_worker, "_SHARED", None)
    assert FigureWorker.start() is None and figure_worker.shared_worker() is None
    saved, save = [], Calibration.save
    monkeypatch.setattr(Calibration, "save", lambda self, *a, **k: saved.append(self) or save(self, *a, **k))
    pyplot = sys.modules.pop("matplotlib.pyplot", None)  # as in a fresh `kinecal` process: it would start one
    try:
        assert main(["calibrate", "--poses", "20", "--holdout", "5", "--out", str(tmp_path / "out")]) == 0
    finally:
        if pyplot is not None and "matplotlib.pyplot" not in sys.modules:
            sys.modules["matplotlib.pyplot"] = pyplot
    capsys.readouterr()
    (cal,) = saved
    here = render_residual_figure(cal._residual_columns(), cal._title(), str(tmp_path / "here"))
    assert _bytes([tmp_path / "out" / "residuals.png"]) == _bytes(here)


def test_a_rendering_error_in_the_worker_is_one_line_from_the_cli(tmp_path):
    out = tmp_path / "out"
    (out / "residuals.png").mkdir(parents=True)  # savefig cannot write there
    p = subprocess.run([sys.executable, "-m", "kinecal.studies.cli", "calibrate", "--poses", "20", "--holdout", "5",
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, p.stderr
    assert "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    with pytest.raises(FigureError) as here:
        render_residual_figure(_columns(20, 5), "t", str(out / "residuals"))
    assert lines[-1] == f"kinecal: error: {here.value}"
    assert not (out / "result.json").exists()  # its presence means success


def test_the_worker_ends_with_its_parent(tmp_path):
    # the parent dies without closing anything (os._exit: no atexit); the worker sees the end of its input
    p = subprocess.run([sys.executable, "-c", "import os\nfrom kinecal.studies.figure_worker import FigureWorker\n"
                        "w = FigureWorker.start()\nprint(w._proc.pid, flush=True)\nos._exit(0)"],
                       capture_output=True, text=True, timeout=120)
    pid = int(p.stdout.split()[-1])
    deadline = time.monotonic() + 60

    def gone():
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().split(")")[-1].split()[0] == "Z"  # exited, not yet reaped by its new parent
        except FileNotFoundError:
            return True

    while not gone() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert gone()


def test_a_rerun_removes_the_previous_runs_figure_first(tmp_path):
    """A rerun whose figure then fails must not leave the previous run's PNG beside its new tables; a folder of
    that name is not removed (the save reports it)."""
    from kinecal.studies.calibration import remove_stale_results

    for name in ("result.json", "residuals.png", "residuals.pdf", "residuals_cv.csv"):
        (tmp_path / name).write_text("old")
    (tmp_path / "parameters.csv").write_text("old")  # rewritten by every run, kept until then
    remove_stale_results(str(tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["parameters.csv"]
    (tmp_path / "residuals.png").mkdir()
    remove_stale_results(str(tmp_path))
    assert (tmp_path / "residuals.png").is_dir()


def test_on_fitted_gets_the_saved_tables_columns_before_the_cross_validation():
    """calibrate(on_fitted=...) is called once, after the main fit and before any cross-validation fold, with the
    very columns and title that the Calibration's residuals table and figure use."""
    from kinecal.studies.calibration import calibrate

    events, got = [], []

    def on_fitted(columns, title):
        events.append("fitted")
        got.append((columns, title))

    cal = calibrate(poses=40, holdout=10, cv=3, jobs=1, seed=3, on_fitted=on_fitted,
                    log=lambda m, *a, **k: events.append("cv" if "cv fold" in str(m) else "log"))
    assert events.count("fitted") == 1 and "cv" in events and events.index("fitted") < events.index("cv")
    (columns, title), = got
    table = cal._residual_columns()
    assert title == cal._title() and list(columns) == list(table)
    for c in table:
        assert np.array_equal(np.asarray(columns[c]), np.asarray(table[c])), c


def test_a_figure_asked_for_and_never_waited_for_writes_nothing(tmp_path):
    """The worker sends bytes and the parent writes them in wait(): a job that fails after asking (a fold's error,
    Ctrl-C) leaves no figure behind when the worker is closed; asked() tells save() the request in flight is this
    very figure: its files, title and every value of its columns (NaN equal to NaN)."""
    worker = FigureWorker.start()
    assert worker is not None
    stem = str(tmp_path / "residuals")
    columns = _columns(50, 10)
    columns["pos_mm_calibrated"][3] = np.nan
    worker.residual_figure(columns, "t", stem, pdf=True)
    same = {k: np.array(v, copy=True) for k, v in columns.items()}
    assert worker.asked(same, "t", stem, True)
    assert not worker.asked(same, "t", stem, False) and not worker.asked(same, "t", stem + "x", True)
    assert not worker.asked(same, "t2", stem, True)
    moved = {k: np.array(v, copy=True) for k, v in columns.items()}
    moved["rot_deg_calibrated"][7] *= 1 + 1e-12
    assert not worker.asked(moved, "t", stem, True)
    relabelled = {k: np.array(v, copy=True) for k, v in columns.items()}
    relabelled["set"][0] = "holdout"
    assert not worker.asked(relabelled, "t", stem, True)
    assert not worker.asked({k: same[k] for k in reversed(list(same))}, "t", stem, True)
    time.sleep(2.0)  # (drawn by now, on an idle machine)
    worker.close()
    assert list(tmp_path.iterdir()) == []


def test_a_job_that_fails_after_asking_for_its_figure_drops_it_and_leaves_no_thread(tmp_path, monkeypatch, capsys):
    """kinecal calibrate asks for the figure before the cross-validation; a failure there (an input error raised in
    the folds) is exit status 2 with nothing written, the request's thread ended (a live thread keeps later
    calibrate() calls of this process from forking their folds) and the next run's figure still drawn by a worker."""
    import threading

    from kinecal.studies import calibration
    from kinecal.studies.cli import main
    from kinecal.problems import DataError

    def failing(*a, **k):
        raise DataError("column 'elbow_joint': a failure inside the cross-validation")

    monkeypatch.setattr(calibration, "cross_validate", failing)
    pyplot = sys.modules.pop("matplotlib.pyplot", None)  # as in a fresh `kinecal` process: it would start one
    try:
        out = tmp_path / "out"
        assert main(["calibrate", "--poses", "30", "--holdout", "5", "--cv", "2", "--out", str(out)]) == 2
        assert "a failure inside the cross-validation" in capsys.readouterr().err
        assert not out.exists() or list(out.iterdir()) == []
        assert not [t for t in threading.enumerate() if t.name == "kinecal-figure-request" and t.is_alive()]
        shared = figure_worker._SHARED
        assert shared is not None and shared._job is None and not shared.alive()  # retired, its request dropped
        monkeypatch.undo()
        assert main(["calibrate", "--poses", "30", "--holdout", "5", "--out", str(out)]) == 0
        assert (out / "residuals.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        if pyplot is not None and "matplotlib.pyplot" not in sys.modules:
            sys.modules["matplotlib.pyplot"] = pyplot
