"""kinecal.problems: one module per calibration variant, each building an NlpSpec; the registry."""
from .registry import register, get_problem, problem_names, describe, UnknownProblemError
from .spec import NlpSpec
from .measurements import DataError, Rows, to_arrays, rows_from_arrays, frame_from_rows, parse_measure
from .open_chain_ls import OpenChainOptions, open_chain_ls, residual_function
from .frames import register_frames
from . import simulate

__all__ = ["register", "get_problem", "problem_names", "describe", "UnknownProblemError", "NlpSpec", "DataError",
           "Rows", "to_arrays", "rows_from_arrays", "frame_from_rows", "parse_measure", "OpenChainOptions",
           "open_chain_ls", "residual_function", "register_frames", "simulate"]
