"""Coverage of the mission: soft state constraints (a solution everywhere, the hard one where it
is cheap), the parameter box chosen from the flights, and the partition's 2-D slice."""

from __future__ import annotations

import dataclasses

import daqp
import numpy as np
import pytest
from click.testing import CliRunner

from firmware_sim.experiments import fly, inside_box, propose_box
from tiltgen.cli import main
from tiltgen.design.condense import unit_rows
from tiltgen.design.config import load_config
from tiltgen.design.pipeline import design as build_design
from tiltgen.design.soft_constraints import exact_penalty_weight, soften
from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP, save_mpqp
from tiltgen.explicit.plot import slice_polygons
from tiltgen.explicit.qp import solve_qp
from tiltgen.explicit.solver import solve
from tiltgen.firmware.status import FirmwareStatus


def _daqp(p: MPQP, theta: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    h = p.w + p.S @ theta
    z, _, flag, info = daqp.solve(
        np.array(p.H), p.F @ theta, np.array(p.G), h, np.full(p.nc, -1e30),
        np.zeros(p.nc, dtype=np.int32),
    )  # fmt: skip
    return (np.asarray(z) if flag in (1, 2) else None), np.asarray(info["lam"])


@pytest.fixture(scope="module")
def hard_design(config):
    return build_design(
        dataclasses.replace(config, mpc=dataclasses.replace(config.mpc, soft_constraints=False))
    )


def test_soft_equals_hard_where_the_hard_multipliers_are_below_the_weight(design, hard_design):
    soft, hard = design.mpqp(), hard_design.mpqp()
    spec = design.condensed.soft
    state_rows = np.ones(hard.nc, dtype=bool)
    state_rows[np.all(hard.S == 0, axis=1) & (np.count_nonzero(hard.G, axis=1) == 1)] = False
    rng = np.random.default_rng(3)
    equal = exact = 0
    for theta in rng.uniform(soft.theta_lb, soft.theta_ub, size=(3000, soft.nth)):
        z_soft, _ = _daqp(soft, theta)
        assert z_soft is not None  # a solution everywhere
        z_hard, lam = _daqp(hard, theta)
        if z_hard is None or lam[state_rows].sum() >= spec.rho * (1 - 1e-6):
            continue
        exact += 1
        equal += bool(np.allclose(z_soft[:4], z_hard, rtol=1e-7, atol=1e-7))
        assert spec.kappa * z_soft[4] - 1 == pytest.approx(0.0, abs=1e-9)  # eps = 0
    assert exact > 500 and equal == exact


def test_soft_qp_is_feasible_far_outside_the_box(design):
    soft = design.mpqp()
    rng = np.random.default_rng(4)
    for theta in rng.uniform(3 * soft.theta_lb, 3 * soft.theta_ub, size=(300, soft.nth)):
        assert solve_qp(soft, theta) is not None


def test_automatic_weight_is_an_exact_penalty_on_a_benign_problem():
    """The double integrator's state bounds, softened with the automatic weight: the soft
    solution is the hard one at every parameter where the hard QP is feasible."""
    hard = examples.double_integrator(4, x_max=5.0)
    G, W, E = unit_rows(hard.G, hard.w, hard.S)
    hard = hard.replace(G=G, w=W, S=E)
    state_rows = np.arange(hard.nc) >= 2 * hard.nz
    rho = exact_penalty_weight(hard.H, hard.F, G, W, E, state_rows, hard.theta_ub)
    H, F, G_s, W_s, E_s, _ = soften(hard.H, hard.F, G, W, E, state_rows, rho)
    soft = MPQP(H=H, F=F, G=G_s, w=W_s, S=E_s, theta_lb=hard.theta_lb, theta_ub=hard.theta_ub)
    rng = np.random.default_rng(5)
    compared = 0
    for theta in rng.uniform(hard.theta_lb, hard.theta_ub, size=(2000, hard.nth)):
        z_hard = solve_qp(hard, theta)
        z_soft = solve_qp(soft, theta)
        assert z_soft is not None
        if z_hard is not None:
            compared += 1
            np.testing.assert_allclose(z_soft[0][: hard.nz], z_hard[0], atol=1e-7)
    assert compared > 200
    # and its partition covers more than the hard one: every parameter of the box
    part = solve(soft, progress=False)
    thetas = rng.uniform(hard.theta_lb, hard.theta_ub, size=(500, hard.nth))
    assert all(part.locate(t) >= 0 for t in thetas)


def test_online_soft_mpc_flies_from_take_off_without_a_fallback(design):
    run = fly(design, "mpc", "nominal", duration=2.0)
    assert run.status.min() >= 0 and not run.metrics.diverged


def test_proposed_box_holds_the_states_with_the_margin():
    rng = np.random.default_rng(6)
    states = rng.standard_normal((500, 5)) * np.array([1e-3, 0.02, 0.3, 4.0, 70.0])
    box = propose_box(states, 0.2)
    need = np.abs(states).max(axis=0) * 1.2
    assert np.all(box >= need) and np.all(box <= 1.1 * need + 1e-12)
    assert inside_box(states, box).all()
    assert all(v == float(f"{v:.2g}") for v in box)  # two significant digits


def test_box_command_writes_a_configuration_with_its_proposal(tmp_path):
    out = tmp_path / "boxed.toml"
    result = CliRunner().invoke(
        main, ["box", "--duration", "1", "--skip", "0.2", "--margin", "0.5", "--write", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "of 100 steps inside the configured box" in result.output
    printed = result.output.split("parameter_box = [")[1].split("]")[0]
    box = [float(v) for v in printed.split(",")]
    assert list(load_config(out).mpc.parameter_box) == box


def test_slice_tiles_the_box_where_the_qp_is_feasible():
    p = examples.double_integrator(5)
    part = solve(p, progress=False)
    polygons = slice_polygons(part, (0, 1), np.zeros(2))
    assert len(polygons) == part.n_regions  # a 2-D problem: the slice is the partition
    area = sum(_area(v) for _, v in polygons)
    rng = np.random.default_rng(7)
    thetas = rng.uniform(p.theta_lb, p.theta_ub, size=(4000, 2))
    feasible = np.mean([solve_qp(p, t) is not None for t in thetas])
    box = np.prod(p.theta_ub - p.theta_lb)
    assert area / box == pytest.approx(feasible, abs=0.03)
    for region, vertices in polygons[:10]:
        A, b = part.region(region)
        assert np.all(vertices @ A.T <= b + 1e-9)


def _area(v: np.ndarray) -> float:
    return 0.5 * abs(float(v[:, 0] @ np.roll(v[:, 1], -1) - v[:, 1] @ np.roll(v[:, 0], -1)))


def test_plot_command_writes_a_png_with_flights(tmp_path):
    p = examples.double_integrator(5)
    save_mpqp(p, tmp_path / "di5.npz")
    synth = ["synth", "--mpqp", str(tmp_path / "di5.npz"), "--out", str(tmp_path / "s")]
    assert CliRunner().invoke(main, synth).exit_code == 0
    flights = tmp_path / "sim"
    flights.mkdir()
    states = np.linspace(-8, 8, 50)[:, None] * [1, -0.5]
    np.savez(flights / "flights.npz", **{"mpc:nominal": states})
    png = tmp_path / "p.png"
    args = ["plot", str(tmp_path / "s"), "--flights", str(flights), "--out", str(png)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = CliRunner().invoke(main, ["plot", str(tmp_path / "s"), "--axes", "0,0", "--out", "x"])
    assert bad.exit_code == 2 and "--axes" in bad.stderr


@pytest.fixture(scope="module")
def firmware(design, partition, tmp_path_factory):
    from firmware_sim.explicit_mpc import build_firmware

    return build_firmware(design, partition, tmp_path_factory.mktemp("fw"), search="activeset")


# Four times the default magnitudes on x and y, twice on z, at other instants and signs than the
# strong-disturbances preset; upward in z so that the heavy case stays within the rotors' thrust.
_REVERSED = """base = "default"
[simulation]
disturbances = [
    { time = 1.5, force = [-2.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0] },
    { time = 5.0, force = [0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0] },
]
"""


@pytest.mark.parametrize(
    ("scenario", "case"),
    [("strong-disturbances", "nominal"), ("strong-disturbances", "light"), ("reversed", "heavy")],
)
def test_strong_disturbances_fly_wherever_the_online_mpc_does(firmware, scenario, case, tmp_path):
    """Four times the default forces, switched at other instants: the explicit controller (the
    partition of the same mp-QP, answering beyond its box with the certified law) has no more
    fallback steps than the online MPC, equals it wherever both answer, and tracks as well."""
    if scenario == "reversed":
        path = tmp_path / "reversed.toml"
        path.write_text(_REVERSED)
        strong = build_design(load_config(path))
    else:
        strong = build_design(load_config(None, scenario))
    explicit = fly(strong, "empc", case, 9.0, firmware, check_exactness=True)
    online = fly(strong, "mpc", case, 9.0)
    assert np.sum(explicit.status < 0) <= np.sum(online.status < 0)
    assert np.isnan(explicit.deviation).sum() == np.sum(online.status < 0)
    assert np.nanmax(explicit.deviation) <= 1e-6
    assert np.any(explicit.status == FirmwareStatus.CERTIFIED_OUTSIDE)  # beyond the box
    e, o = explicit.metrics.final_position_error, online.metrics.final_position_error
    assert abs(e - o) <= 0.1 * o
