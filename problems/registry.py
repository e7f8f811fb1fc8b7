"""The problem registry: a problem is a function ``(chain, data, options) -> NlpSpec`` registered by name."""
from __future__ import annotations

_PROBLEMS: dict = {}


class UnknownProblemError(KeyError):
    def __str__(self):
        return self.args[0]


def register(name: str):
    """Decorator: ``@register("open_chain_ls")`` on a builder ``(chain, data, options) -> NlpSpec``."""

    def deco(fn):
        if name in _PROBLEMS and _PROBLEMS[name] is not fn:
            raise ValueError(f"problem '{name}' is already registered ({_PROBLEMS[name].__module__})")
        fn.problem_name = name
        _PROBLEMS[name] = fn
        return fn

    return deco


def get_problem(name: str):
    try:
        return _PROBLEMS[name]
    except KeyError:
        raise UnknownProblemError(f"unknown problem '{name}'; registered: {', '.join(sorted(_PROBLEMS))}") from None


def problem_names() -> list[str]:
    return sorted(_PROBLEMS)


def describe() -> list[tuple[str, str]]:
    return [(n, (_PROBLEMS[n].__doc__ or "").strip().splitlines()[0]) for n in problem_names()]
