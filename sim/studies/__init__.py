"""Finished studies: the paper's reproduction and figures, the operator report, benchmarks,
the robust design, the Monte Carlo study and the microcontroller study (one module each,
imported where used: they load matplotlib, SymPy or SciPy)."""

__all__ = ["bench", "embed", "figures", "montecarlo", "operator_report", "reproduce", "robust"]
