"""Analyses of the closed loop: linear stability, regions, sensitivities, agreement."""

from .agreement import agreement
from .region import Axis, parse_axis, region
from .sensitivity import sensitivity
from .stability import LinearLoop, argument_principle, check, linear_loop, margins

__all__ = [
    "Axis",
    "LinearLoop",
    "agreement",
    "argument_principle",
    "check",
    "linear_loop",
    "margins",
    "parse_axis",
    "region",
    "sensitivity",
]
