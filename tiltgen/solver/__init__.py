"""Exact explicit solver for mp-QPs (see :func:`solve`)."""

from tiltgen.solver.exploration import SolverSettings, solve
from tiltgen.solver.subproblems import Tolerances

__all__ = ["SolverSettings", "Tolerances", "solve"]
