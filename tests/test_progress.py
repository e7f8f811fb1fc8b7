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
