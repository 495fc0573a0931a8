"""Simulation and analysis of the closed loop, in four parts (imports flow downwards):

- :mod:`fracjoint.sim.core`: scenarios, the closed loop, the CasADi and compiled backends,
  batches and output files;
- :mod:`fracjoint.sim.analysis`: what the loop does over parameters (stability, regions,
  sensitivities, linear/nonlinear agreement);
- :mod:`fracjoint.sim.studies`: finished studies (the paper's reproduction and figures, the
  operator report, benchmarks);
- :mod:`fracjoint.sim.cli`: the ``fracjoint`` command line, the only code that reads flags.
"""

__all__ = ["analysis", "cli", "core", "studies"]
