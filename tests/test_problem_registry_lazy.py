"""kinecal.problems imports the problem modules other than open_chain_ls when one of their problems is first looked
up or listed (problems/registry.py BUILTIN_MODULES): the table names every module's @register lines, the lookups
and listings see every problem as before, and a plugin's problem named as one of kinecal's is still an error."""
import os
import re
import subprocess
import sys

import pytest

from conftest import HERE

PROBLEMS = os.path.join(os.path.dirname(HERE), "problems")


def test_the_table_names_every_registered_problem_of_every_module():
    from kinecal.problems.registry import BUILTIN_MODULES

    found = {}
    for f in sorted(os.listdir(PROBLEMS)):
        if f.endswith(".py") and f not in ("registry.py", "open_chain_ls.py"):
            src = open(os.path.join(PROBLEMS, f), encoding="utf-8").read()
            found.update({n: f[:-3] for n in re.findall(r'^@register\("([^"]+)"\)', src, re.M)})
    assert found == BUILTIN_MODULES


def test_lookups_and_listings_load_them_and_nothing_else_does():
    code = ("import sys\nimport kinecal.studies.cli, kinecal.problems as P\n"
            "lazy = ('closed_loop', 'hand_eye', 'perturbation_evaluation', 'pose_design', 'sensor_check')\n"
            "print([m for m in lazy if 'kinecal.problems.' + m in sys.modules])\n"
            "print(P.get_problem('hand_eye_motion').__module__, 'kinecal.problems.sensor_check' in sys.modules)\n"
            "print(P.problem_names() == sorted(P.registry.BUILTIN_MODULES.keys() | {'open_chain_ls'}))\n"
            "print(all(m in sys.modules for m in ('kinecal.problems.' + m for m in lazy)))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split("\n")[:4] == ["[]", "kinecal.problems.hand_eye False", "True", "True"]


def test_a_plugin_problem_named_as_a_lazy_builtin_is_an_error_at_once():
    code = ("from kinecal.problems import register\n"
            "try:\n    register('sensor_check')(lambda chain, data, options=None: None)\n"
            "except ValueError as e:\n    print(e)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip() == "problem 'sensor_check' is already registered (kinecal.problems.sensor_check)"
