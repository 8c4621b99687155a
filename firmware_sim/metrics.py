"""Flight metrics of the paper's section 6: MSE of the 10 outputs, total variation of the inputs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim.loop import Trajectory
from tiltgen.design.model import NQ, Q_NAMES, U_NAMES


@dataclass(frozen=True)
class FlightMetrics:
    """Per-output MSE of q - q_r (m^2, rad^2), per-input total variation sum |u(k+1) - u(k)|,
    and the largest errors over the last ``settle_window`` seconds."""

    mse: dict[str, float]
    total_variation: dict[str, float]
    max_position_error: float  # m, over the whole flight
    final_position_error: float  # m, max over the settle window
    max_load_angle: float  # rad, max |gamma|
    u_min: dict[str, float]
    u_max: dict[str, float]
    diverged: bool


def flight_metrics(
    trajectory: Trajectory, x_sr: np.ndarray, settle_window: float = 5.0
) -> FlightMetrics:
    """Metrics of ``trajectory`` against the reference ``x_sr`` sampled at ``trajectory.t``."""
    error = trajectory.x[:, :NQ] - x_sr[:, :NQ]
    position = np.linalg.norm(error[:, :3], axis=1)
    settle = trajectory.t >= trajectory.t[-1] - settle_window
    tv = np.abs(np.diff(trajectory.u, axis=0)).sum(axis=0)
    return FlightMetrics(
        mse={n: float(v) for n, v in zip(Q_NAMES, np.mean(error**2, axis=0), strict=True)},
        total_variation={n: float(v) for n, v in zip(U_NAMES, tv, strict=True)},
        max_position_error=float(position.max()),
        final_position_error=float(position[settle].max()),
        max_load_angle=float(np.abs(trajectory.x[:, 8:10]).max()),
        u_min={n: float(v) for n, v in zip(U_NAMES, trajectory.u.min(axis=0), strict=True)},
        u_max={n: float(v) for n, v in zip(U_NAMES, trajectory.u.max(axis=0), strict=True)},
        diverged=trajectory.diverged,
    )
