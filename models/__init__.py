"""kinecal.models: symbolic chain blocks (transforms, parameterisations, chains). No solving here."""
from .params import Param, ParamVector, ParameterError
from .skeleton import ChainError, JointSpec, Skeleton, skeleton_from_dh, skeleton_from_pinocchio
from .structures import Structure, get_model, model_names, register_model, UnknownModelError
from . import complete as _complete  # noqa: F401  (registers the complete models of 002 section 2.4)
from .chain import Chain, marker_block
from .robots import load_robot, load_pinocchio_model, pinocchio_configuration

__all__ = ["Param", "ParamVector", "ParameterError", "ChainError", "JointSpec", "Skeleton", "skeleton_from_dh",
           "skeleton_from_pinocchio", "Structure", "get_model", "model_names", "register_model",
           "UnknownModelError", "Chain", "marker_block", "load_robot", "load_pinocchio_model",
           "pinocchio_configuration"]
