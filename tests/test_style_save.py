"""style.save writes each figure file atomically: a write that fails half-way leaves the previous file as it was and
no temporary file behind."""
import pytest

from kinecal.studies import style


def _figure():
    p = style.plt()
    fig, ax = p.subplots()
    ax.plot([0, 1], [1, 0])
    return fig


def test_a_failed_write_keeps_the_previous_file_and_leaves_no_partial(tmp_path, monkeypatch):
    stem = str(tmp_path / "fig")
    style.save(_figure(), stem, pdf=False)
    before = (tmp_path / "fig.png").read_bytes()
    assert before[:8] == b"\x89PNG\r\n\x1a\n"
    import io
    import os

    real_fdopen = os.fdopen

    class HalfWritten(io.BytesIO):
        def __init__(self, f):
            super().__init__()
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.f.close()

        def write(self, data):
            self.f.write(data[:10])
            raise OSError(28, "No space left on device")

    def opener(fd, mode="r", *a, **k):  # the temporary file atomic_write fills
        f = real_fdopen(fd, mode, *a, **k)
        return HalfWritten(f) if "w" in mode else f

    monkeypatch.setattr(os, "fdopen", opener)
    with pytest.raises(OSError, match="No space left"):
        style.save(_figure(), stem, pdf=False)
    assert (tmp_path / "fig.png").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.png"]
