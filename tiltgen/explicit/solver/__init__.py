"""Exact explicit solver for mp-QPs (see :func:`solve`)."""

from tiltgen.explicit.solver.exploration import SolverSettings, solve
from tiltgen.explicit.tolerances import Tolerances

__all__ = ["SolverSettings", "Tolerances", "solve"]
