"""Loading a user's Python file that registers model structures or problems (``--plugin FILE.py``)."""
from __future__ import annotations

import os


class PluginError(ValueError):
    """A plugin file that is missing, not a Python file, or fails while it is imported (names the file)."""


def _where(e, path) -> str:
    """' (line N)' of the deepest frame of the plugin file itself in e's traceback, '' when there is none."""
    import traceback

    line = None
    for fr in traceback.extract_tb(e.__traceback__):
        if os.path.abspath(fr.filename) == os.path.abspath(path):
            line = fr.lineno
    return f" (line {line})" if line else ""


def load_plugin(path):
    """Import a user's Python file (it registers models or problems as a side effect).

    The file is the user's input: whatever it raises while importing (a syntax error, an import of a missing
    module, its own exception, even sys.exit) becomes one PluginError naming the file, the error and its line."""
    import importlib.util

    path = str(path)
    if not os.path.exists(path):
        raise PluginError(f"plugin file not found: {path}")
    if not os.path.isfile(path) or not path.endswith(".py"):
        raise PluginError(f"plugin {path}: not a Python file (expected FILE.py)")
    name = "kinecal_plugin_" + os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise PluginError(f"plugin {path}: cannot be imported as a Python module")
    mod = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(mod)
    except SyntaxError as e:  # also ValueError-free null bytes: 'source code string cannot contain null bytes'
        line = f" (line {e.lineno})" if e.lineno else ""
        raise PluginError(f"plugin {path}: {type(e).__name__}{line}: {e.msg}") from None
    except SystemExit as e:
        raise PluginError(f"plugin {path}: called sys.exit({e.code!r}) while being imported") from None
    except Exception as e:  # the user's code: any error while importing it is an error of this input
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise PluginError(f"plugin {path}: {type(e).__name__}{_where(e, path)} while importing it"
                          + (f": {msg}" if msg else "")) from None
    return mod
