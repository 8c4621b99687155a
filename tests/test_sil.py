"""Software in the loop: the generated C flies the nonlinear tiltrotor (paper section 6)."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.experiments import fly
from firmware_sim.explicit_mpc import build_firmware
from tiltgen.firmware.status import FirmwareStatus


@pytest.fixture(scope="module")
def firmware(design, partition, tmp_path_factory):
    directory = tmp_path_factory.mktemp("firmware")
    return build_firmware(design, partition, directory, real="double")


@pytest.mark.parametrize("controller", ["empc", "empc-seq"])
def test_short_flight_tracks_and_equals_the_online_mpc(design, firmware, controller: str):
    run = fly(design, controller, "nominal", duration=4.0, firmware=firmware, check_exactness=True)
    m, v = run.metrics, design.config.vehicle
    assert not m.diverged
    assert m.max_position_error < 0.2 and m.max_load_angle < 0.2
    commanded = run.trajectory.u_cmd
    assert np.all(commanded >= np.array(v.u_min) - 1e-9)
    assert np.all(commanded <= np.array(v.u_max) + 1e-9)
    inside = run.status == FirmwareStatus.OK
    checked = ~np.isnan(run.deviation)
    assert inside.mean() > 0.5 and np.nanmax(run.deviation) <= 1e-6
    if controller == "empc":  # the fast path has a law at every step, the take-off's included
        assert run.status.min() >= 0 and checked.all()
    else:  # Algorithm 1 answers inside the box only
        assert np.all(checked == (run.status >= 0))


def test_beyond_the_box_the_fast_path_flies_the_certified_law(design, firmware):
    """Outside the stored partition the active-set search returns the soft QP's exact solution
    (the online MPC's), with its own status; the sequential search has no law there."""
    from firmware_sim.experiments import online_mpc

    x_a = np.zeros(24)
    x_a[0] = 1.0  # a metre off in x, four times the box
    status, region, u = firmware.evaluate(x_a, "activeset")
    assert status == FirmwareStatus.CERTIFIED_OUTSIDE and region == firmware.info.n_regions
    online = online_mpc(design, "mpc")
    assert u == pytest.approx(online(x_a, 0.0), rel=1e-8, abs=1e-8)
    assert firmware.evaluate(x_a, "sequential").status == FirmwareStatus.OUTSIDE


@pytest.mark.parametrize("search", ["activeset", "sequential"])
def test_without_a_law_the_firmware_applies_the_terminal_gain(design, firmware, search):
    b = design.condensed.bounds
    x_a = np.zeros(24)
    x_a[0] = 1e12  # too far beyond the box for a certificate (tolerance 1000 times the box's)
    status, _, u = firmware.evaluate(x_a, search)
    assert status == FirmwareStatus.OUTSIDE
    expected = np.clip(design.terminal.K @ x_a, b.u_tilde_min, b.u_tilde_max)
    assert u == pytest.approx(expected, rel=1e-12, abs=1e-12)
    status, _, u = firmware.evaluate(np.full(24, np.nan), search)
    assert status == FirmwareStatus.NONFINITE and not u.any()
    # The largest finite state: K x_a is summed without inf - inf and clamped to a bound.
    status, _, u = firmware.evaluate(np.full(24, np.finfo(np.float64).max), search)
    expected = np.where(design.terminal.K.sum(axis=1) > 0, b.u_tilde_max, b.u_tilde_min)
    assert status == FirmwareStatus.OUTSIDE and np.array_equal(u, expected)
