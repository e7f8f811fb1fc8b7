"""kinecal.solvers: Ipopt and reference back ends, results, diagnostics."""
from .diagnostics import (IdentifiabilityError, Identifiability, confounded_with, frozen_joints, identifiability,
                          null_space_combinations)
from .evaluator import LeastSquaresEvaluator, compiled
from .least_squares import LeastSquaresSolver
from .nlp import NlpSolver
from .result import Result, SolveError
from .robust import Loss, LossError, parse_loss, solve_robust

__all__ = ["IdentifiabilityError", "Identifiability", "identifiability", "null_space_combinations", "confounded_with", "frozen_joints",
           "LeastSquaresEvaluator", "compiled", "LeastSquaresSolver", "NlpSolver", "Result", "SolveError", "Loss", "LossError", "parse_loss",
           "solve_robust"]
