"""kinecal.solvers: one entry, ``solve(problem, method=None, **options) -> Solution``; the methods; diagnostics."""
from .diagnostics import (IdentifiabilityError, Identifiability, confounded_with, frozen_joints, identifiability,
                          null_space_combinations)
from .evaluator import LeastSquaresEvaluator, compiled
from .methods import GaussNewton, Ipopt, IpoptGaussNewton, MethodError, ScipyLM, clear_caches
from .solution import Notice, ParameterNote, Solution, SolveError
from .solve import check_identifiability, default_method, residuals_and_jacobian, solve
from .compensation import TargetwiseCompensation, compensate
from .pose_search import ExchangeSelection, GreedySelection, MultiStart
from .root_solve import FourTouchRoot
from .profile import NoiseScales, ScaleEstimate, estimate_joint_noise_scale, estimate_noise_scales

__all__ = ["solve", "Solution", "SolveError", "Notice", "ParameterNote", "IpoptGaussNewton", "ScipyLM", "GaussNewton",
           "Ipopt", "TargetwiseCompensation", "compensate", "ExchangeSelection", "GreedySelection", "MultiStart",
           "FourTouchRoot", "MethodError", "default_method", "clear_caches", "residuals_and_jacobian",
           "check_identifiability", "IdentifiabilityError", "Identifiability", "identifiability",
           "null_space_combinations", "confounded_with", "frozen_joints", "LeastSquaresEvaluator", "compiled",
           "estimate_joint_noise_scale", "ScaleEstimate", "estimate_noise_scales", "NoiseScales"]
