"""kinecal.problems: one module per calibration variant, each a statement (a problem object, never a solve); the
registry; measurement tables; per-row error metrics."""
from .registry import (register, register_example, build, example, get_problem, problem_names, summary, describe,
                       UnknownProblemError)
from .problem import LeastSquaresProblem, NlpProblem, ProblemError
from .loss import Loss, LossError, parse_loss
from .measurements import (DataError, Rows, frame_from_rows, normalise_units, parse_measure, read_table,
                           rows_from_arrays, to_arrays, write_table)
from .metrics import pose_distance, row_errors, rms_metrics
from .open_chain_ls import OpenChainOptions, open_chain_ls, residual_function
from .frames import register_frames
from . import simulate
# the other problem modules register themselves when imported: on first lookup or listing (registry.BUILTIN_MODULES)

__all__ = ["register", "register_example", "build", "example", "get_problem", "problem_names", "summary", "describe",
           "UnknownProblemError", "LeastSquaresProblem", "NlpProblem", "ProblemError", "Loss", "LossError",
           "parse_loss", "DataError", "Rows", "to_arrays", "rows_from_arrays", "frame_from_rows", "parse_measure",
           "read_table", "write_table", "normalise_units", "pose_distance", "row_errors", "rms_metrics",
           "OpenChainOptions", "open_chain_ls", "residual_function", "register_frames", "simulate"]
