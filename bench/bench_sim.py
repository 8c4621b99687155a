"""Simulator speed: wall seconds for 80 s of flight at 100 Hz (target <= 5 s), compiled f against
CasADi's virtual machine, side by side in one run."""

from __future__ import annotations

import time

import numpy as np

from firmware_sim.plant import build_plant
from tiltgen.design.config import load_config
from tiltgen.design.equilibrium import solve_equilibrium
from tiltgen.design.model import build_model, p_nominal


def flight_seconds(plant, x0: np.ndarray, u: np.ndarray, steps: int) -> float:
    p = p_nominal()
    start = time.perf_counter()
    x = x0
    for _ in range(steps):
        x = plant.step(x, u, p)
    return time.perf_counter() - start


def main() -> None:
    config = load_config()
    model = build_model(config.vehicle)
    hover = solve_equilibrium(model, (0.0, 0.0, 3.0))
    steps = round(config.simulation.duration / config.mpc.period)
    print(
        f"simulator: {config.simulation.duration:g} s of flight, {steps} control steps of "
        f"{config.mpc.period * 1e3:g} ms, {config.simulation.substeps} RK4 sub-steps each"
    )
    rows = []
    for compiled in (True, False):
        start = time.perf_counter()
        plant = build_plant(model, config.mpc.period, config.simulation.substeps, compiled)
        build = time.perf_counter() - start
        n = steps if compiled else steps // 8  # the interpreted plant is timed on a slice
        seconds = flight_seconds(plant, hover.x_s, hover.u, n) * steps / n
        rows.append((compiled, build, seconds))
    print(f"{'f evaluation':<22}{'build s':>10}{'80 s flight, s':>16}{'target 5 s':>12}")
    for compiled, build, seconds in rows:
        name = "compiled C (cached)" if compiled else "CasADi VM"
        verdict = "met" if seconds <= 5.0 else "missed"
        print(f"{name:<22}{build:>10.2f}{seconds:>16.2f}{verdict:>12}")
    print(f"speed-up of compiled over VM: {rows[1][2] / rows[0][2]:.1f}x")


if __name__ == "__main__":
    main()
