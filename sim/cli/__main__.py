"""``python -m fracjoint.sim.cli``: the same as the ``fracjoint`` console script."""

from .main import run

run()
