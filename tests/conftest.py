import os
import tempfile

import numpy as np
import pytest

# compiled code cache of the tests: a per-session folder, so CI starts cold and never touches the user's cache
os.environ.setdefault("KINECAL_CACHE", tempfile.mkdtemp(prefix="kinecal-test-cache-"))

HERE = os.path.dirname(os.path.abspath(__file__))
REAL = os.path.join(HERE, "..", "studies", "data", "real")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def _untimed(obj):
    """A study summary without its timings (keys ending in _s) and figure paths (they name the output folder)."""
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items()
                if not k.endswith("_s") and k not in ("figures", "design_figure")}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


@pytest.fixture(scope="session")
def same_on_processes():
    """``check(main, serial_dir, other_dir)``: runs ``main(other_dir, quick=True, executor=POOL)`` on one
    2-worker process pool (spawned once per session) and asserts that its summary.json and every table (*.csv)
    equal the serial run's in serial_dir to the last bit, timings aside."""
    import glob
    import json

    import pandas as pd

    from kinecal.studies.executor import make_executor

    pool = make_executor("processes:2")

    def check(main, serial_dir, other_dir):
        main(str(other_dir), quick=True, executor=pool)
        # the last map ran in the pool's worker processes, not in this one
        workers = set(pool.last_run.workers)
        assert workers and not any(w.endswith(f":{os.getpid()}") for w in workers)
        read = [json.load(open(os.path.join(d, "summary.json"))) for d in (serial_dir, other_dir)]
        assert _untimed(read[0]) == _untimed(read[1])
        tables = sorted(glob.glob(os.path.join(serial_dir, "*.csv")))
        assert tables
        for path in tables:
            a, b = pd.read_csv(path), pd.read_csv(os.path.join(other_dir, os.path.basename(path)))
            keep = [c for c in a.columns if not c.endswith("_s")]
            pd.testing.assert_frame_equal(a[keep], b[keep], check_exact=True)

    try:
        yield check
    finally:
        pool.close()
