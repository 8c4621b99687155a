"""The hover-and-track demonstration: the nonlinear tiltrotor flies the reference circle under the
configured disturbance schedule, for the paper's three mass cases.

Until the explicit MPC exists, the controller is the unconstrained LQR of the nominal error model
(eq. (7)) with the MPC weights of eq. (9): a stand-in that exercises the model, the reference, the
error model and the simulator end to end.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from firmware_sim.loop import TrackingController, simulate
from firmware_sim.metrics import FlightMetrics, flight_metrics
from firmware_sim.plant import build_plant
from tiltgen.config import Config
from tiltgen.equilibrium import solve_equilibrium
from tiltgen.error_model import build_error_model
from tiltgen.model import NQ, Q_NAMES, U_NAMES, build_model
from tiltgen.reference import build_reference
from tiltgen.terminal_cost import lqr

CASES = {"nominal": 1.0, "heavy": 1.3, "light": 0.7}
"""The paper's three cases: tiltrotor mass scale (section 6)."""


@dataclass(frozen=True)
class CaseResult:
    case: str
    metrics: FlightMetrics
    wall_seconds: float


def run_cases(
    config: Config, cases: tuple[str, ...] = tuple(CASES), duration: float | None = None
) -> list[CaseResult]:
    """Fly each case of ``cases`` for ``duration`` s (default: the configured duration)."""
    model = build_model(config.vehicle)
    reference = build_reference(model, config.reference, solve_equilibrium(model))
    error_model = build_error_model(model, reference, config.mpc.period)
    K, _ = lqr(error_model.A_bar_z, error_model.B_z, config.mpc.Sigma_rho, config.mpc.Sigma_lambda)
    plant = build_plant(model, config.mpc.period, config.simulation.substeps)
    x0 = np.concatenate((config.simulation.q0, np.zeros(NQ)))
    duration = config.simulation.duration if duration is None else duration
    results = []
    for case in cases:
        controller = TrackingController(reference, lambda x_a: K @ x_a, config.mpc.period)
        start = time.perf_counter()
        trajectory = simulate(
            plant, controller, x0, duration, CASES[case], config.simulation.disturbances
        )
        wall = time.perf_counter() - start
        x_sr, _ = reference(trajectory.t)
        results.append(CaseResult(case, flight_metrics(trajectory, x_sr), wall))
    return results


def format_report(results: list[CaseResult]) -> str:
    """Markdown tables: MSE per output, total variation per input, and a flight summary."""

    def table(title: str, names: tuple[str, ...], value: Callable[[CaseResult, str], float]) -> str:
        head = f"| {title} | " + " | ".join(r.case for r in results) + " |"
        rule = "|---|" + "---|" * len(results)
        rows = [
            f"| {n} | " + " | ".join(f"{value(r, n):.4g}" for r in results) + " |" for n in names
        ]
        return "\n".join([head, rule, *rows])

    summary = {
        "max position error (m)": lambda r: r.metrics.max_position_error,
        "position error, last 5 s (m)": lambda r: r.metrics.final_position_error,
        "max load angle |gamma| (rad)": lambda r: r.metrics.max_load_angle,
        "wall time (s)": lambda r: r.wall_seconds,
    }
    return "\n\n".join(
        [
            table("MSE", Q_NAMES, lambda r, n: r.metrics.mse[n]),
            table("total variation", U_NAMES, lambda r, n: r.metrics.total_variation[n]),
            table("flight", tuple(summary), lambda r, n: summary[n](r)),
        ]
    )
