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
from firmware_sim.loop import TrackingController, Trajectory, simulate
from firmware_sim.metrics import FlightMetrics, flight_metrics
from firmware_sim.online_mpc import OnlineMPC
from firmware_sim.plant import build_plant
from tiltgen.design.error_model import ltv_model
from tiltgen.design.model import NQ
from tiltgen.design.pipeline import Design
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


def _needs(firmware: CController | None) -> CController:
    if firmware is None:
        raise ValueError("the explicit MPC needs compiled firmware (build_firmware)")
    return firmware


@dataclass(frozen=True)
class Run:
    """One flight and its per-step controller log.

    ``status[k]`` is the controller's status at step k (0 when it found a solution, negative
    otherwise: see ``firmware_sim.online_mpc.Status`` and
    ``tiltgen.firmware.status.FirmwareStatus``), ``region[k]`` the explicit MPC's region (-1 where
    none is known, and for the online MPC), ``x_a[k]`` the state it was given,
    ``law_seconds[k]`` the wall time of the call,
    ``deviation[k]`` the explicit MPC's distance to the online nominal MPC at the same state
    (NaN where not checked).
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
