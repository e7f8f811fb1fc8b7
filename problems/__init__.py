"""kinecal.problems: one module per calibration variant, each building an NlpSpec; the registry."""
from .registry import register, get_problem, problem_names, describe, UnknownProblemError
from .spec import NlpSpec
from .measurements import (DataError, Rows, frame_from_rows, normalise_units, parse_measure, read_table,
                           rows_from_arrays, to_arrays, write_table)
from .open_chain_ls import OpenChainOptions, open_chain_ls, residual_function
from .frames import register_frames
from . import simulate
# every problem module registers itself on import: `kinecal problems` lists them all
from . import closed_loop, inverse_compensation, perturbation_evaluation, pose_design, single_point  # noqa: E402,F401

__all__ = ["register", "get_problem", "problem_names", "describe", "UnknownProblemError", "NlpSpec", "DataError",
           "Rows", "to_arrays", "rows_from_arrays", "frame_from_rows", "parse_measure", "read_table", "write_table",
           "normalise_units", "OpenChainOptions",
           "open_chain_ls", "residual_function", "register_frames", "simulate"]
