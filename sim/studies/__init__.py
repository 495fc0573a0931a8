"""Finished studies: the paper's reproduction and figures, the operator report, benchmarks."""

from .bench import bench
from .figures import paper_figures
from .reproduce import reproduce

__all__ = ["bench", "paper_figures", "reproduce"]
