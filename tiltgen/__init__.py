"""tiltgen: certified explicit MPC firmware in plain C from a nonlinear vehicle model."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("tiltgen")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0"
