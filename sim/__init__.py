"""Simulation harness, scenarios, stability analysis, plots and the command-line interface."""
