"""The problem registry: a problem is a builder ``(chain, data, options) -> problem`` registered by name, with a
small example instance, so that every registered problem (a user's plugin's included) can be listed, built and
solved by name.

    @register("open_chain_ls")
    def open_chain_ls(chain, rows, options=None) -> LeastSquaresProblem: ...

    @register_example("open_chain_ls")
    def _example(): return open_chain_ls(...)          # seconds to build and solve

    build("open_chain_ls", chain, rows, options)        # dispatch by name
    example("open_chain_ls")                            # the example instance
"""
from __future__ import annotations

import importlib
import sys

from kinecal.models.registry import Registry, UnknownNameError


class UnknownProblemError(UnknownNameError):
    pass


_PROBLEMS = Registry("problem", UnknownProblemError, attribute="problem_name")
_EXAMPLES: dict = {}


# kinecal's own problems beyond open_chain_ls and the modules that register them: a module is imported (and so
# registers) when one of its problems is first looked up, or at the first listing, not with kinecal.problems: an
# open-chain calibration uses none of them, and their imports cost every run ~0.1 s (tests check this table against
# the modules' @register lines)
BUILTIN_MODULES = {"closed_loop": "closed_loop", "hand_eye": "hand_eye", "hand_eye_motion": "hand_eye",
                   "inverse_compensation": "inverse_compensation", "perturbation_evaluation": "perturbation_evaluation",
                   "pose_design": "pose_design", "sensor_check": "sensor_check",
                   "single_point_fixture": "single_point", "single_point_fixture_combined": "single_point"}


def _load_builtin(name: str):
    """Import the kinecal module that registers problem `name`, when it is one and not imported yet (a module being
    imported is in sys.modules already: its own @register lines do not import it again)."""
    module = BUILTIN_MODULES.get(name)
    if module is not None and f"kinecal.problems.{module}" not in sys.modules:
        importlib.import_module(f"kinecal.problems.{module}")


def _load_builtins():
    for name in BUILTIN_MODULES:
        _load_builtin(name)


def register(name: str):
    """Decorator: ``@register("open_chain_ls")`` on a builder ``(chain, data, options) -> problem``. A plugin's
    problem named as one of kinecal's is an error here, as ever: kinecal's is registered first."""
    _load_builtin(name)
    return _PROBLEMS.register(name)


def register_example(name: str):
    """Decorator on a function of no arguments that returns a small instance of problem `name`."""
    def deco(fn):
        _EXAMPLES[name] = fn
        return fn

    return deco


def get_problem(name: str):
    _load_builtin(name)
    if name not in _PROBLEMS.names():
        _load_builtins()  # the error lists every registered name
    return _PROBLEMS.get(name)


def build(name: str, *args, **kwargs):
    """The problem `name` built from (chain, data, options)."""
    return get_problem(name)(*args, **kwargs)


def example(name: str):
    """The example instance of problem `name` (every registered problem has one)."""
    get_problem(name)
    if name not in _EXAMPLES:
        raise UnknownProblemError(f"problem '{name}' has no example; register one with @register_example('{name}')")
    return _EXAMPLES[name]()


def problem_names() -> list[str]:
    _load_builtins()
    return _PROBLEMS.names()


def summary(name: str) -> str:
    """The first line of the builder's docstring."""
    return ((get_problem(name).__doc__ or "").strip().splitlines() or [""])[0]


def describe() -> list[tuple[str, str]]:
    return [(n, summary(n)) for n in problem_names()]
