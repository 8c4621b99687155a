"""The online MPC baseline in closed loop with the nonlinear simulator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from firmware_sim.experiments import fly, online_mpc
from tiltgen.design.error_model import NA
from tiltgen.design.pipeline import design as build_design
from tiltgen.explicit.qp import solve_qp
from tiltgen.firmware.status import FirmwareStatus


@pytest.fixture(scope="module")
def lap(design):
    """One lap (40 s) of the nominal online MPC under the configured disturbances."""
    return fly(design, "mpc", "nominal", duration=40.0)


def test_nominal_mpc_solves_the_exported_mpqp(design):
    mpqp, law = design.mpqp(), online_mpc(design, "mpc")
    rng = np.random.default_rng(0)
    for _ in range(20):
        x_a = rng.uniform(mpqp.theta_lb, mpqp.theta_ub) * 0.3
        solved = solve_qp(mpqp, x_a)
        u = law(x_a, 0.0)
        if solved is None:
            assert law.status[-1] == FirmwareStatus.OUTSIDE
        else:
            assert u == pytest.approx(solved[0][:4], abs=1e-7)


def test_one_lap_tracks_with_zero_steady_error(lap, design):
    m = lap.metrics
    assert not m.diverged
    # Disturbances switch on at 10, 20 and 30 s; the integral action removes their offset.
    assert m.final_position_error < 0.01
    assert m.max_load_angle < 0.2
    v = design.config.vehicle
    assert all(m.u_min[n] >= lo - 1e-9 for n, lo in zip(m.u_min, v.u_min, strict=True))
    assert all(m.u_max[n] <= hi + 1e-9 for n, hi in zip(m.u_max, v.u_max, strict=True))


def test_commanded_inputs_stay_within_the_actuator_limits(design):
    """u_r + u_tilde respects the limits by eq. (13), before any saturation in the plant."""
    law = online_mpc(design, "mpc")
    rng = np.random.default_rng(1)
    v = design.config.vehicle
    for k in range(50):
        t = float(k)
        x_a = rng.uniform(design.condensed.theta_lb, design.condensed.theta_ub) * 0.5
        u = design.reference(t)[1] + law(x_a, t)
        if law.status[-1] == FirmwareStatus.OK:
            assert np.all(u >= np.array(v.u_min) - 1e-7) and np.all(u <= np.array(v.u_max) + 1e-7)


def test_ltv_variant_flies_too(design):
    run = fly(design, "mpc-ltv", "heavy", duration=8.0)
    assert not run.metrics.diverged and run.metrics.max_position_error < 0.2


def test_infeasible_and_nonfinite_states_have_a_defined_fallback(design, config):
    far = np.zeros(NA)
    far[0] = 5.0  # 5 m off in x: no input keeps the predicted position within 0.1 m
    b = design.condensed.bounds
    soft = online_mpc(design, "mpc")
    u = soft(far, 0.0)  # the soft constraints of the default design: still a solution
    assert soft.status[-1] == FirmwareStatus.OK
    assert np.all((u >= b.u_tilde_min - 1e-9) & (u <= b.u_tilde_max + 1e-9))
    hard_config = dataclasses.replace(
        config, mpc=dataclasses.replace(config.mpc, soft_constraints=False)
    )
    hard_design = build_design(hard_config)
    hard = online_mpc(hard_design, "mpc")
    u = hard(far, 0.0)
    assert hard.status[-1] == FirmwareStatus.OUTSIDE
    K = hard_design.terminal.K
    assert u == pytest.approx(np.clip(K @ far, b.u_tilde_min, b.u_tilde_max))
    u = hard(np.full(NA, np.nan), 0.0)
    assert hard.status[-1] == FirmwareStatus.NONFINITE and np.array_equal(u, np.zeros(4))
