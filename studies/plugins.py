"""Loading a user's Python file that registers model structures or problems (``--plugin FILE.py``)."""
from __future__ import annotations

import os


def load_plugin(path):
    """Import a user's Python file (it registers models or problems as a side effect)."""
    import importlib.util

    if not os.path.exists(path):
        raise FileNotFoundError(f"plugin file not found: {path}")
    name = "kinecal_plugin_" + os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
