"""Progress lines: shown on a terminal, silent in CI or when the output is a file."""
import io

from kinecal.studies.progress import Progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_on_a_terminal_and_silent_in_ci(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    tty = _Tty()
    with Progress(3, "draws", stream=tty) as p:
        for _ in range(3):
            p.step()
    assert "draws 3/3" in tty.getvalue() and tty.getvalue().endswith("\n")
    monkeypatch.setenv("CI", "true")
    quiet = _Tty()
    with Progress(3, "draws", stream=quiet) as p:
        p.step()
    assert quiet.getvalue() == ""
    monkeypatch.delenv("CI")
    pipe = io.StringIO()  # not a terminal
    with Progress(3, "draws", stream=pipe) as p:
        p.step()
    assert pipe.getvalue() == ""


def square(payload, rng):
    return {"x": payload, "x2": payload * payload}


def test_map_tasks_counts_finished_tasks_per_chunk(monkeypatch):
    """map_tasks: the progress line counts tasks (chunks of 3 over 7 tasks: 3, 6, 7), the table is in task order."""
    from kinecal.studies.progress import map_tasks

    monkeypatch.delenv("CI", raising=False)
    tty = _Tty()
    df = map_tasks("serial", square, list(range(7)), "runs", chunk_size=3, stream=tty)
    assert list(df.columns) == ["x", "x2"] and df["x2"].tolist() == [i * i for i in range(7)]
    shown = [s.split()[1] for s in tty.getvalue().strip().split("\r") if s]
    assert shown == ["3/7", "6/7", "7/7"]
