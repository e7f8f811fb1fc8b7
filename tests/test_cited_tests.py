"""Comments, docstrings and the README cite tests by file (and sometimes by name): each cited file exists, and a
test named beside it, ``tests/test_x.py (test_y)``, is defined in that file."""
import os
import re

from conftest import HERE

ROOT = os.path.dirname(HERE)
CITE = re.compile(r"tests/(test_\w+\.py)(?:\s*\((test_\w+)\))?")


def _sources():
    for layer in ("models", "problems", "solvers", "studies"):
        for d, _, files in os.walk(os.path.join(ROOT, layer)):
            yield from (os.path.join(d, f) for f in files if f.endswith(".py"))
    yield os.path.join(ROOT, "README.md")


def test_every_cited_test_file_and_test_exists():
    missing = []
    for path in _sources():
        text = open(path, encoding="utf-8").read()
        for m in CITE.finditer(re.sub(r"\n\s*#\s*", " ", text)):  # a citation may wrap onto the next comment line
            target = os.path.join(HERE, m.group(1))
            if not os.path.exists(target):
                missing.append(f"{os.path.relpath(path, ROOT)}: {m.group(0)}")
            elif m.group(2) and f"def {m.group(2)}(" not in open(target, encoding="utf-8").read():
                missing.append(f"{os.path.relpath(path, ROOT)}: {m.group(0)} (no such test)")
    assert not missing, missing
