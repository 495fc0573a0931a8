"""Symbolic models in CasADi: model files, plant dynamics, kinematics, fractional operators.

Knows nothing of code generation or simulation (data flows derive -> codegen -> sim).
"""

from .dynamics import Plant, derive_plant, rk4_step
from .errors import InputError
from .model import Model, load_model, packaged_model_path, param_names

__all__ = [
    "InputError",
    "Model",
    "Plant",
    "derive_plant",
    "load_model",
    "packaged_model_path",
    "param_names",
    "rk4_step",
]
