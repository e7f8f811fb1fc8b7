"""One entry from a statement to its answer: ``solve(problem, method=None, **options) -> Solution``.

    sol = solve(problem)                               # the default method of the problem's shape
    sol = solve(problem, ScipyLM())                    # another method object
    sol = solve(problem, "gn", stats=False)            # a method by name, options replacing its fields
    answer = problem.answer(sol)                       # the variant's own result

Defaults: IpoptGaussNewton() for a LeastSquaresProblem, Ipopt() for an NlpProblem.
"""
from __future__ import annotations

import dataclasses

from .methods import GaussNewton, Ipopt, IpoptGaussNewton, MethodError, ScipyLM

METHODS = {"ipopt-gn": IpoptGaussNewton, "scipy": ScipyLM, "scipy-lm": ScipyLM, "gn": GaussNewton,
           "ipopt-exact": Ipopt}


def default_method(problem):
    from kinecal.problems.problem import LeastSquaresProblem, NlpProblem

    if isinstance(problem, LeastSquaresProblem):
        return IpoptGaussNewton()
    hint = getattr(problem, "default_method", None)  # a problem that Ipopt alone does not solve names its method
    name = hint() if callable(hint) else None
    if name is not None:
        from .pose_search import MultiStart

        searches = {"multistart": MultiStart}
        if name not in searches:
            raise MethodError(f"solve: {type(problem).__name__} names the default method '{name}'; known: "
                              f"{', '.join(searches)}")
        return searches[name]()
    if isinstance(problem, NlpProblem):
        return Ipopt()
    raise MethodError(f"solve: {type(problem).__name__} is not a problem (LeastSquaresProblem or NlpProblem)")


def method_named(name: str, problem=None):
    """'ipopt' (the problem shape's Ipopt method), 'ipopt-gn', 'ipopt-exact', 'scipy' or 'gn'."""
    if name == "ipopt":
        return default_method(problem) if problem is not None else IpoptGaussNewton()
    try:
        return METHODS[name]()
    except KeyError:
        raise MethodError(f"unknown method '{name}'; use ipopt, {', '.join(METHODS)}") from None


def solve(problem, method=None, **options):
    """Solve `problem` with `method` (an object, a name, or None for the default of its shape); `options` replace
    fields of the method (e.g. ``stats=False``, ``ipopt_options={...}``). Returns a Solution; a failed solve is a
    Solution with success False, never an exception."""
    if method is None:
        method = default_method(problem)
    elif isinstance(method, str):
        method = method_named(method, problem)
    if options:
        try:
            method = dataclasses.replace(method, **options)
        except TypeError:
            fields = [f.name for f in dataclasses.fields(method)]
            bad = [k for k in options if k not in fields]
            raise MethodError(f"{type(method).__name__} has no option(s) {', '.join(bad)}; its options: "
                              f"{', '.join(fields)}") from None
    return method.run(problem)


def residuals_and_jacobian(problem, x=None):
    """Weighted residuals (N x nr) and the stacked Jacobian (N nr x n_params) of a least-squares problem at x
    (default its x0), on the built back end."""
    from .methods import least_squares_backend

    return least_squares_backend(problem).jacobian(problem, x)


def check_identifiability(problem, tol: float = 1e-8, preference=None):
    """(free mask the solve would use, Identifiability of the free columns, notices) at the problem's x0."""
    from .methods import least_squares_backend

    return least_squares_backend(problem).check_identifiability(problem, tol=tol, preference=preference)
