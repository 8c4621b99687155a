"""The closed loop: plant, controller and disturbance schedule at the control period T."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from firmware_sim.plant import Plant
from tiltgen.design.config import Disturbance
from tiltgen.design.error_model import TRACKED
from tiltgen.design.model import NQ, p_nominal
from tiltgen.design.reference import Reference


class Controller(Protocol):
    """Anything that maps (time, measured state) to an input, once per control period."""

    def __call__(self, t: float, x_s: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Trajectory:
    """A simulated flight: ``x[k]`` at ``t[k]``; ``u[k]`` (saturated) held over [t[k], t[k+1]);
    ``u_cmd[k]`` is what the controller commanded before the actuators saturated it."""

    t: np.ndarray  # (n + 1,)
    x: np.ndarray  # (n + 1, 20)
    u: np.ndarray  # (n, 4)
    u_cmd: np.ndarray  # (n, 4)

    @property
    def diverged(self) -> bool:
        return not np.all(np.isfinite(self.x))


def disturbance_force(disturbances: Sequence[Disturbance], t: float) -> np.ndarray:
    """The generalized force of every disturbance switched on at or before ``t``."""
    F = np.zeros(NQ)
    for d in disturbances:
        if d.time <= t:
            F += np.asarray(d.force)
    return F


def simulate(
    plant: Plant,
    controller: Controller,
    x0: np.ndarray,
    duration: float,
    mass_scale: float = 1.0,
    disturbances: Sequence[Disturbance] = (),
) -> Trajectory:
    """Fly ``duration`` seconds from ``x0``; disturbances switch at control-period boundaries.

    Stops early (the rest of the arrays stay NaN) if the state leaves the finite numbers.
    """
    n = round(duration / plant.period)
    t = np.arange(n + 1) * plant.period
    x = np.full((n + 1, x0.size), np.nan)
    u = np.full((n, plant.u_min.size), np.nan)
    u_cmd = u.copy()
    x[0] = x0
    for k in range(n):
        u_cmd[k] = controller(t[k], x[k])
        u[k] = plant.saturate(u_cmd[k])
        p = p_nominal(mass_scale, disturbance_force(disturbances, t[k]))
        x[k + 1] = plant.step(x[k], u[k], p)
        if not np.all(np.isfinite(x[k + 1])):
            break
    return Trajectory(t=t, x=x, u=u, u_cmd=u_cmd)


class TrackingController:
    """Forms the augmented error state x_a of eq. (5) and applies u = u_r + u_tilde (eq. (18)).

    ``law(x_a, t)`` returns u_tilde. The integral states follow the Euler rule of eq. (6):
    x_a(k) carries the integrals up to k - 1, then they advance by T times the current error.
    ``x_a`` and ``law_seconds`` record the state and the wall time of every law call.
    """

    def __init__(
        self, reference: Reference, law: Callable[[np.ndarray, float], np.ndarray], period: float
    ) -> None:
        self.reference = reference
        self.law = law
        self.period = period
        self.integral = np.zeros(len(TRACKED))
        self.law_seconds: list[float] = []
        self.x_a: list[np.ndarray] = []

    def __call__(self, t: float, x_s: np.ndarray) -> np.ndarray:
        x_sr, u_r = self.reference(t)
        error = x_s - x_sr
        x_a = np.concatenate((error, self.integral))
        self.integral = self.integral + self.period * error[list(TRACKED)]
        self.x_a.append(x_a)
        start = time.perf_counter()
        u_tilde = self.law(x_a, t)
        self.law_seconds.append(time.perf_counter() - start)
        return u_r + u_tilde
