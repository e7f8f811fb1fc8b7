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

from kinecal.models.registry import Registry, UnknownNameError


class UnknownProblemError(UnknownNameError):
    pass


_PROBLEMS = Registry("problem", UnknownProblemError, attribute="problem_name")
_EXAMPLES: dict = {}


def register(name: str):
    """Decorator: ``@register("open_chain_ls")`` on a builder ``(chain, data, options) -> problem``."""
    return _PROBLEMS.register(name)


def register_example(name: str):
    """Decorator on a function of no arguments that returns a small instance of problem `name`."""
    def deco(fn):
        _EXAMPLES[name] = fn
        return fn

    return deco


def get_problem(name: str):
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
    return _PROBLEMS.names()


def summary(name: str) -> str:
    """The first line of the builder's docstring."""
    return ((get_problem(name).__doc__ or "").strip().splitlines() or [""])[0]


def describe() -> list[tuple[str, str]]:
    return [(n, summary(n)) for n in problem_names()]
