"""Closed-loop runs of the paper's section 6: the nonlinear tiltrotor flies the reference circle
under the configured disturbance schedule, for each mass case and each controller.

Controllers: ``empc`` (the generated C, its fast path: the active-set search, or the search tree
where one is emitted), ``empc-seq`` (the generated C, the paper's sequential search), ``mpc``
(online MPC on the nominal model: exactly the QP the explicit solver partitions) and ``mpc-ltv``
(online MPC re-linearised along the reference, Andrade et al. 2016).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from firmware_sim.explicit_mpc import ExplicitMPC
from firmware_sim.loop import TrackingController, Trajectory, disturbance_force, simulate
from firmware_sim.metrics import FlightMetrics, flight_metrics
from firmware_sim.online_mpc import OnlineMPC
from firmware_sim.plant import build_plant
from tiltgen.design.condense import first_excursion
from tiltgen.design.error_model import ltv_model
from tiltgen.design.model import NQ, U_NAMES, p_nominal
from tiltgen.design.pipeline import Design
from tiltgen.design.reference import required_input
from tiltgen.firmware.build import CController

CASES = {"nominal": 1.0, "heavy": 1.3, "light": 0.7}
"""The paper's three cases: tiltrotor mass scale (section 6)."""


def online_mpc(design: Design, variant: str) -> OnlineMPC:
    """The online MPC baseline, ``variant`` 'mpc' (nominal model) or 'mpc-ltv'."""
    mpc = design.config.mpc
    ltv = ltv_model(design.model, design.reference, mpc.period) if variant == "mpc-ltv" else None
    return OnlineMPC(design.condensed, design.terminal, mpc, design.error_model.B_z, ltv)


CONTROLLERS: dict[str, Callable[[Design, CController | None], OnlineMPC | ExplicitMPC]] = {
    "empc": lambda d, fw: ExplicitMPC(_needs(fw)),
    "empc-seq": lambda d, fw: ExplicitMPC(_needs(fw), search="sequential"),
    "mpc": lambda d, fw: online_mpc(d, "mpc"),
    "mpc-ltv": lambda d, fw: online_mpc(d, "mpc-ltv"),
}
EXPLICIT = ("empc", "empc-seq")
"""The controllers that need compiled firmware."""


def case_infeasibility(design: Design, case: str, duration: float | None = None) -> str | None:
    """Why the vehicle of ``case`` cannot even hold the reference within its actuator limits
    during the flight (mass scale and the disturbances switched on by then), or None if it can:
    the input of eq. (1) along the reference, sampled every control period."""
    config = design.config
    seconds = config.simulation.duration if duration is None else duration
    t = np.arange(round(seconds / config.mpc.period) + 1) * config.mpc.period
    scale = CASES[case]
    p = np.array(
        [p_nominal(scale, disturbance_force(config.simulation.disturbances, s)) for s in t]
    )
    u = required_input(design.model, design.reference, t, p)
    lower, upper = np.asarray(config.vehicle.u_min), np.asarray(config.vehicle.u_max)
    found = first_excursion(u, lower, upper)
    if found is None:
        return None
    k, j, side = found
    bound = lower[j] if side == "below" else upper[j]
    return (
        f"case {case} (mass x{scale:g}) needs {U_NAMES[j]} = {u[k, j]:.4g} at t = {t[k]:.3g} s "
        f"to hold the reference, {side} its actuator bound {bound:g} (vehicle.u_min/u_max[{j}])"
    )


def _needs(firmware: CController | None) -> CController:
    if firmware is None:
        raise ValueError("the explicit MPC needs compiled firmware (build_firmware)")
    return firmware


@dataclass(frozen=True)
class Run:
    """One flight and its per-step controller log.

    ``status[k]`` is the controller's status at step k (a
    :class:`~tiltgen.firmware.status.FirmwareStatus`, the same for both kinds of controller: >= 0
    when a certified law was applied, negative for a fallback), ``region[k]`` the explicit MPC's
    region (-1 where none is known, and for the online MPC), ``x_a[k]`` the state it was given,
    ``law_seconds[k]`` the wall time of the call, ``deviation[k]`` the explicit MPC's distance to
    the online nominal MPC at the same state (NaN where not checked).
    """

    controller: str
    case: str
    trajectory: Trajectory
    metrics: FlightMetrics
    status: np.ndarray
    region: np.ndarray
    law_seconds: np.ndarray
    wall_seconds: float
    deviation: np.ndarray
    x_a: np.ndarray

    @property
    def label(self) -> str:
        return f"{self.controller}/{self.case}"


def fly(
    design: Design,
    controller: str,
    case: str,
    duration: float | None = None,
    firmware: CController | None = None,
    check_exactness: bool = False,
) -> Run:
    """Fly ``controller`` in ``case`` for ``duration`` s (default: the configured duration);
    the explicit controllers call ``firmware``, and with ``check_exactness`` they are refereed
    at every step by the online nominal MPC."""
    config = design.config
    plant = build_plant(design.model, config.mpc.period, config.simulation.substeps)
    law = CONTROLLERS[controller](design, firmware)
    if check_exactness and isinstance(law, ExplicitMPC):
        law.referee = online_mpc(design, "mpc")
    tracking = TrackingController(design.reference, law, config.mpc.period)
    x0 = np.concatenate((config.simulation.q0, np.zeros(NQ)))
    seconds = config.simulation.duration if duration is None else duration
    start = time.perf_counter()
    trajectory = simulate(plant, tracking, x0, seconds, CASES[case], config.simulation.disturbances)
    wall = time.perf_counter() - start
    x_sr, _ = design.reference(trajectory.t)
    status = np.array(law.status, dtype=int)
    region = np.array(getattr(law, "region", [-1] * len(status)), dtype=int)
    return Run(
        controller,
        case,
        trajectory,
        flight_metrics(trajectory, x_sr),
        status,
        region,
        np.array(tracking.law_seconds),
        wall,
        np.array(getattr(law, "deviation", None) or [np.nan] * len(status)),
        np.array(tracking.x_a),
    )


def mission_states(design: Design, duration: float | None = None) -> dict[str, np.ndarray]:
    """The error states x_a the online nominal MPC visits in every case the vehicle can fly
    (case -> (steps, 24)): the mission the explicit law has to cover."""
    cases = [case for case in CASES if case_infeasibility(design, case, duration) is None]
    return {case: fly(design, "mpc", case, duration).x_a for case in cases}


def settled(states: np.ndarray, period: float, skip: float) -> np.ndarray:
    """The rows of ``states`` (one per control period) after the first ``skip`` seconds."""
    return states[round(skip / period) :]


def propose_box(states: np.ndarray, margin: float) -> np.ndarray:
    """Half-widths of a parameter box around the origin that holds every row of ``states``
    with ``margin`` (relative) to spare, each rounded up to two significant digits (a number a
    configuration can carry); at least 1e-3, so that no coordinate collapses."""
    half = np.maximum(np.abs(states).max(axis=0) * (1.0 + margin), 1e-3)
    exponent = np.floor(np.log10(half)) - 1.0
    digits = np.ceil(half / 10.0**exponent)
    # Through the decimal text, so that 0.026 is 0.026 and not 0.026000000000000002.
    return np.array([float(f"{d:.0f}e{e:.0f}") for d, e in zip(digits, exponent, strict=True)])


def inside_box(states: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Per row of ``states``, whether it lies in the box ``|x_a| <= half``."""
    return np.all(np.abs(states) <= half, axis=1)
