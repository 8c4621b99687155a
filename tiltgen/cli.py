"""The ``tiltgen`` command line: a thin layer over one public function per stage.

Exit codes: 0 success, 1 a check failed (e.g. ``verify``), 2 bad input (a malformed or
inconsistent configuration or file), reported as one ``error:`` line on stderr. The simulation
commands import ``firmware_sim`` lazily: the CLI is the one place that reaches both packages.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import click
import numpy as np

from tiltgen import __version__
from tiltgen.config import PRESETS, Config, ConfigError, load_config
from tiltgen.equilibrium import EquilibriumError, solve_equilibrium
from tiltgen.error_model import StabilizabilityError
from tiltgen.model import Q_NAMES, U_NAMES, build_model

INPUT_ERRORS: tuple[type[Exception], ...] = (
    ConfigError,
    EquilibriumError,
    StabilizabilityError,
)
"""Exceptions that mean bad input: one line on stderr and exit code 2."""


class Group(click.Group):
    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except INPUT_ERRORS as exc:
            click.echo(f"error: {exc}", err=True)
            ctx.exit(2)


def config_options(fn: Callable) -> Callable:
    """--config FILE and --preset NAME (used when --config is not given)."""
    fn = click.option(
        "--preset",
        type=click.Choice(PRESETS),
        default="default",
        show_default=True,
        help="Built-in configuration, used when --config is not given.",
    )(fn)
    return click.option(
        "--config",
        "config_path",
        type=click.Path(dir_okay=False, path_type=Path),
        help="TOML configuration (may start with base = '<preset>').",
    )(fn)


@click.group(cls=Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="tiltgen")
def main() -> None:
    """tiltgen: from a nonlinear vehicle model to certified explicit MPC firmware in C."""


@main.command("config")
@config_options
def config_cmd(config_path: Path | None, preset: str) -> None:
    """Validate a configuration and print it resolved (JSON) with its hash."""
    config = load_config(config_path, preset)
    click.echo(json.dumps({"name": config.name, "hash": config.hash, **asdict(config)}, indent=2))


@main.command()
@config_options
@click.option("--position", nargs=3, type=float, default=(0.0, 0.0, 0.0), show_default=True)
@click.option("--psi", type=float, default=0.0, show_default=True, help="Yaw, rad.")
@click.option("--mass-scale", type=float, default=1.0, show_default=True)
def equilibrium(
    config_path: Path | None,
    preset: str,
    position: tuple[float, float, float],
    psi: float,
    mass_scale: float,
) -> None:
    """Hover equilibrium q*, u* at a position and yaw (paper eq. (2))."""
    from tiltgen.model import p_nominal

    config = load_config(config_path, preset)
    eq = solve_equilibrium(build_model(config.vehicle), position, psi, p_nominal(mass_scale))
    for name, value in zip(Q_NAMES, eq.q, strict=True):
        click.echo(f"{name:>8} = {value: .9f}")
    for name, value in zip(U_NAMES, eq.u, strict=True):
        click.echo(f"{name:>8} = {value: .9f}")
    click.echo(f"residual ||f||_inf = {eq.residual:.2e}")


@main.command()
@config_options
@click.option(
    "--case",
    "cases",
    type=click.Choice(["nominal", "heavy", "light", "all"]),
    default="all",
    show_default=True,
)
@click.option("--duration", type=float, help="Seconds of flight (default: from the configuration).")
def demo(config_path: Path | None, preset: str, cases: str, duration: float | None) -> None:
    """Fly the hover-and-track scenario on the nonlinear model and print a summary."""
    from firmware_sim.demo import CASES, format_report, run_cases

    config = load_config(config_path, preset)
    selected = tuple(CASES) if cases == "all" else (cases,)
    if duration is not None and not (np.isfinite(duration) and duration > 0):
        raise click.BadParameter("must be a positive number of seconds", param_hint="--duration")
    click.echo(f"tiltgen {__version__}: configuration {config.name} ({config.hash})")
    click.echo(report_header(config, duration))
    click.echo(format_report(run_cases(config, selected, duration)))


def report_header(config: Config, duration: float | None) -> str:
    seconds = config.simulation.duration if duration is None else duration
    return (
        f"hover-and-track: {seconds:g} s along the circle from q0 = {list(config.simulation.q0)}, "
        f"{len(config.simulation.disturbances)} disturbances, controller: LQR on the nominal "
        "error model (stand-in until the explicit MPC lands)\n"
    )
