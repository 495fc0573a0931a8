"""Symbolic models in CasADi: model files, vector layouts, plant dynamics, kinematics,
fractional operators, the controller and the linearised loop.

Knows nothing of code generation or simulation (data flows derive -> codegen -> sim).
"""

from . import layout
from .dynamics import Plant, derive_plant, rk4_step
from .errors import EnvironmentFailure, InputError
from .model import Model, load_model, packaged_model_path

__all__ = [
    "EnvironmentFailure",
    "InputError",
    "Model",
    "Plant",
    "derive_plant",
    "layout",
    "load_model",
    "packaged_model_path",
    "rk4_step",
]
