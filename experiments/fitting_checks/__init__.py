"""Diagnostics behind docs/FITTING.md, run from the repository root as
``python -m experiments.fitting_checks.NAME`` (README.md)."""
