"""The nonlinear simulator: energy conservation, equilibrium, saturation, disturbances."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.loop import Trajectory, disturbance_force, simulate
from firmware_sim.plant import build_plant
from tiltgen.design.config import Disturbance
from tiltgen.design.model import NQ, p_nominal


@pytest.fixture(scope="module")
def plant(model, config):
    return build_plant(model, config.mpc.period, config.simulation.substeps)


def test_energy_is_conserved_without_inputs_and_friction(frictionless_model, config):
    plant = build_plant(frictionless_model, config.mpc.period, config.simulation.substeps)
    rng = np.random.default_rng(3)
    # Tumbling: every rate reaches the 20 rad/s bound of the MPC constraints during the 2 s.
    x = np.concatenate((rng.uniform(-1, 1, NQ), rng.uniform(-2, 2, NQ)))
    p = p_nominal()
    E0 = float(frictionless_model.energy(x, p))
    kinetic0 = E0 - float(frictionless_model.energy(np.concatenate((x[:NQ], np.zeros(NQ))), p))
    drift = 0.0
    for _ in range(round(2.0 / plant.period)):
        x = plant.step(x, np.zeros(4), p)
        drift = max(drift, abs(float(frictionless_model.energy(x, p)) - E0))
    # Relative to the kinetic energy: stricter than to the total, whose potential part is arbitrary.
    assert drift / kinetic0 <= 1e-6


def test_friction_dissipates_energy(model, plant):
    """dE/dt = -q_dot' Psi q_dot < 0 while the joints move."""
    x = np.concatenate((np.zeros(NQ), np.zeros(6), [2.0, -2.0, 1.0, 1.0]))
    energies = []
    for _ in range(50):
        energies.append(float(model.energy(x, p_nominal())))
        x = plant.step(x, np.zeros(4), p_nominal())
    assert np.all(np.diff(energies) < 0)


def test_equilibrium_is_kept(plant, hover):
    x = hover.x_s
    for _ in range(100):
        x = plant.step(x, hover.u, p_nominal())
    assert np.abs(x - hover.x_s).max() <= 1e-9


def test_inputs_are_saturated(plant, hover):
    huge = np.array([100.0, -5.0, 9.0, -9.0])
    assert plant.saturate(huge) == pytest.approx([15.0, 0.0, 2.0, -2.0])
    assert np.array_equal(
        plant.step(hover.x_s, huge, p_nominal()),
        plant.step(hover.x_s, plant.saturate(huge), p_nominal()),
    )


def test_disturbances_switch_on_and_stay_on():
    schedule = (
        Disturbance(1.0, (1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0)),
        Disturbance(2.0, (0, 0, -2.0, 0, 0, 0, 0, 0, 0, 0)),
    )
    assert disturbance_force(schedule, 0.99) == pytest.approx(np.zeros(NQ))
    assert disturbance_force(schedule, 1.0)[0] == 1.0
    assert disturbance_force(schedule, 5.0)[[0, 2]] == pytest.approx([1.0, -2.0])


def test_mass_scale_and_disturbance_reach_the_plant(plant, hover):
    """At hover inputs a heavier vehicle sinks, a lighter one climbs, and an x force pushes +x."""

    def hold(mass_scale, disturbances=()):
        return simulate(plant, lambda t, x: hover.u, hover.x_s, 0.5, mass_scale, disturbances).x[-1]

    assert hold(1.3)[2] < hover.q[2] - 0.01
    assert hold(0.7)[2] > hover.q[2] + 0.01
    pushed = hold(1.0, (Disturbance(0.0, (1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0)),))
    assert pushed[0] > 0.05


def test_free_fall_follows_gravity(plant):
    x0 = np.concatenate((np.array([0, 0, 10.0, 0.3, -0.2, 1.0, 0.1, -0.1, 0.2, 0.1]), np.zeros(NQ)))
    trajectory: Trajectory = simulate(plant, lambda t, x: np.zeros(4), x0, 1.0)
    g = plant.model.params.gravity
    assert trajectory.x[-1, 2] == pytest.approx(10.0 - 0.5 * g * 1.0**2, abs=1e-9)
    assert trajectory.x[-1, 3:NQ] == pytest.approx(x0[3:NQ], abs=1e-9)


def test_divergence_stops_the_simulation(plant):
    x0 = np.concatenate((np.zeros(NQ), np.full(NQ, 1e300)))
    trajectory = simulate(plant, lambda t, x: np.zeros(4), x0, 0.1)
    assert trajectory.diverged
