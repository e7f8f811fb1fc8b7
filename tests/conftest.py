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
