"""Analyses of the closed loop: linear stability and the coupled margins, regions,
sensitivities, agreement, uncertainty sets, the robust tuner and its certificate, Monte Carlo
(one module each, imported where used: they load CasADi and SciPy)."""

__all__ = ["agreement", "certify", "margins", "montecarlo", "region", "sensitivity",
           "stability", "tune", "uncertainty"]
