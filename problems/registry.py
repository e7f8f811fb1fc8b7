"""The problem registry: a problem is a function ``(chain, data, options) -> NlpSpec`` registered by name."""
from __future__ import annotations

from kinecal.models.registry import Registry, UnknownNameError


class UnknownProblemError(UnknownNameError):
    pass


_PROBLEMS = Registry("problem", UnknownProblemError, attribute="problem_name")


def register(name: str):
    """Decorator: ``@register("open_chain_ls")`` on a builder ``(chain, data, options) -> NlpSpec``."""
    return _PROBLEMS.register(name)


def get_problem(name: str):
    return _PROBLEMS.get(name)


def problem_names() -> list[str]:
    return _PROBLEMS.names()


def describe() -> list[tuple[str, str]]:
    return [(n, (get_problem(n).__doc__ or "").strip().splitlines()[0]) for n in problem_names()]
