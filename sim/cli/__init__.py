"""The ``fracjoint`` command line: parses flags, reads files, calls the library."""

from .main import build_parser, main, run

__all__ = ["build_parser", "main", "run"]
