"""The one exception type for bad input, whatever stage finds it."""

from __future__ import annotations


class InputError(ValueError):
    """Bad input (a malformed or inconsistent configuration or file, an infeasible design, a
    problem the tools refuse); the message is one line, fit for ``error: <message>`` on the
    command line, which exits with code 2."""
