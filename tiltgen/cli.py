"""The ``tiltgen`` command line: a thin layer over one public function per stage.

Exit codes: 0 success, 1 a check failed (e.g. ``verify``), 2 bad input (any
:class:`~tiltgen.errors.InputError`: a malformed or inconsistent configuration or file), reported
as one ``error:`` line on stderr. Each command imports the stages it runs when it runs: ``synth
--mpqp`` and ``verify`` load neither CasADi nor cvxpy, and only the simulation commands reach
``firmware_sim``. The CLI is the one place that joins all the stages.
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
from tiltgen.design.config import PRESETS, Config, load_config
from tiltgen.errors import InputError
from tiltgen.explicit.mpqp import MPQP, MPQPError, load_mpqp, save_mpqp

MPQP_FILE = "mpqp.npz"
"""``synth`` keeps a copy of its input beside ``partition.npz``: ``verify DIR`` stands alone."""


class Group(click.Group):
    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except InputError as exc:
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
    from tiltgen.design.equilibrium import solve_equilibrium
    from tiltgen.design.model import Q_NAMES, U_NAMES, build_model, p_nominal

    config = load_config(config_path, preset)
    eq = solve_equilibrium(build_model(config.vehicle), position, psi, p_nominal(mass_scale))
    for name, value in zip(Q_NAMES, eq.q, strict=True):
        click.echo(f"{name:>8} = {value: .9f}")
    for name, value in zip(U_NAMES, eq.u, strict=True):
        click.echo(f"{name:>8} = {value: .9f}")
    click.echo(f"residual ||f||_inf = {eq.residual:.2e}")


def flight_options(fn: Callable) -> Callable:
    """--case, --controller, --partition and --duration of the closed-loop commands."""
    fn = click.option(
        "--duration", type=float, help="Seconds of flight (default: from the configuration)."
    )(fn)
    fn = click.option(
        "--controller",
        "controllers",
        default="empc,empc-seq,mpc",
        show_default=True,
        help="Comma-separated: empc (generated C, active-set search), empc-seq (generated C, "
        "sequential search), mpc (online, nominal model), mpc-ltv (online, LTV model).",
    )(fn)
    fn = click.option(
        "--partition",
        "partition_dir",
        type=click.Path(file_okay=False, exists=True, path_type=Path),
        help="A synth output for the explicit controllers (default: synthesise it now).",
    )(fn)
    return click.option(
        "--case",
        "cases",
        type=click.Choice(["nominal", "heavy", "light", "all"]),
        default="all",
        show_default=True,
    )(fn)


def _fly_all(
    config: Config,
    cases: str,
    controllers: str,
    duration: float | None,
    partition_dir: Path | None,
    work_dir: Path,
) -> tuple:
    """Design, build the firmware if an explicit controller is asked for, then fly every
    (controller, case); returns (design, runs)."""
    from firmware_sim.experiments import CASES, CONTROLLERS, EXPLICIT, fly
    from firmware_sim.explicit_mpc import build_firmware
    from tiltgen.design.pipeline import design
    from tiltgen.explicit.partition import load_partition
    from tiltgen.explicit.solver import solve

    names = [c.strip() for c in controllers.split(",")]
    unknown = [c for c in names if c not in CONTROLLERS]
    if unknown:
        raise click.BadParameter(f"unknown controller {unknown[0]!r}", param_hint="--controller")
    if duration is not None and not (np.isfinite(duration) and duration > 0):
        raise click.BadParameter("must be a positive number of seconds", param_hint="--duration")
    selected = tuple(CASES) if cases == "all" else (cases,)
    seconds = config.simulation.duration if duration is None else duration
    click.echo(f"tiltgen {__version__}: configuration {config.name} ({config.hash})")
    d = design(config)
    firmware = None
    if any(c in EXPLICIT for c in names):
        if partition_dir is not None:
            partition = load_partition(partition_dir)
            if partition.meta.get("config_hash") != config.hash:
                raise MPQPError(f"{partition_dir}: partition was made for another configuration")
        else:
            partition = solve(d.mpqp())
            click.echo(f"synth: {partition.n_regions} regions in {_seconds(partition):.1f} s")
        firmware = build_firmware(d, partition, work_dir / "firmware")
        click.echo(f"emit-c + cffi build: {work_dir / 'firmware'}")
    click.echo(
        f"{seconds:g} s along the circle from q0 = {list(config.simulation.q0)} with "
        f"{len(config.simulation.disturbances)} disturbances; cases: {', '.join(selected)}\n"
    )
    runs = [fly(d, c, case, duration, firmware) for c in names for case in selected]
    return d, runs


def _seconds(partition: Any) -> float:
    return float(partition.meta.get("seconds_total", float("nan")))


def _sim(
    config_path: Path | None,
    preset: str,
    cases: str,
    controllers: str,
    partition_dir: Path | None,
    duration: float | None,
    out: Path,
    print_tables: bool,
) -> None:
    from firmware_sim.report import metrics_document, results_markdown, write_results

    config = load_config(config_path, preset)
    d, runs = _fly_all(config, cases, controllers, duration, partition_dir, out)
    if print_tables:
        click.echo(results_markdown(metrics_document(runs, d)))
    click.echo(f"results: {write_results(runs, d, out)}")


@main.command()
@config_options
@flight_options
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
def sim(**options: Any) -> None:
    """Software-in-the-loop flights: OUT/metrics.json, OUT/report.md and the figures."""
    _sim(**options, print_tables=False)


@main.command()
@config_options
@flight_options
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("out/demo"),
    show_default=True,
    help="Where the results, figures and firmware build go.",
)
def demo(**options: Any) -> None:
    """The whole chain: design, synth, emit-c, build, fly the cases, print the paper's tables."""
    _sim(**options, print_tables=True)


def _design_mpqp(config: Config) -> MPQP:
    from tiltgen.design.pipeline import design

    d = design(config)
    click.echo(
        f"mp-QP of {config.name} ({config.hash}): nz = {d.condensed.qp.H.shape[0]}, "
        f"nth = {len(d.condensed.theta_lb)}, constraints {len(d.condensed.qp.W)} -> "
        f"{len(d.condensed.W)} after redundancy removal; terminal cost kappa = "
        f"{d.terminal.kappa:.6g}, certificate margin <= {d.terminal.margins.max():.2e} ||L||",
        err=True,
    )
    return d.mpqp()


@main.command("mpqp")
@config_options
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
def mpqp_cmd(config_path: Path | None, preset: str, out: Path) -> None:
    """Build the condensed MPC of a configuration and write it as a solver-neutral mp-QP (npz)."""
    save_mpqp(_design_mpqp(load_config(config_path, preset)), out)
    click.echo(str(out))


@main.command()
@click.option(
    "--mpqp",
    "mpqp_path",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Solve this mp-QP file instead of building one from a configuration.",
)
@config_options
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
def synth(mpqp_path: Path | None, config_path: Path | None, preset: str, out: Path) -> None:
    """Solve an mp-QP exactly into critical regions: writes OUT/partition.npz (and OUT/mpqp.npz)."""
    from tiltgen.explicit.partition import save_partition
    from tiltgen.explicit.solver import solve

    if mpqp_path is not None:
        problem = load_mpqp(mpqp_path)
    else:
        problem = _design_mpqp(load_config(config_path, preset))
    partition = solve(problem)
    save_mpqp(problem, out / MPQP_FILE)
    path = save_partition(partition, out)
    seconds = partition.meta.get("seconds_total", float("nan"))
    click.echo(f"{partition.n_regions} regions in {seconds:.1f} s -> {path}")


@main.command("verify")
@click.argument("directory", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--samples", type=click.IntRange(min=1), default=10_000, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--tol", type=float, default=1e-6, show_default=True)
def verify_cmd(directory: Path, samples: int, seed: int, tol: float) -> None:
    """Check a partition against an independent QP solver on random parameters (exit 1: failed)."""
    from tiltgen.explicit.partition import load_partition
    from tiltgen.explicit.verify import verify

    report = verify(load_partition(directory), load_mpqp(directory / MPQP_FILE), samples, seed, tol)
    for name, value in asdict(report).items():
        click.echo(f"{name:>28}: {value}")
    if not report.passed:
        raise SystemExit(1)


@main.command("emit-c")
@click.argument("directory", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--real", type=click.Choice(["float", "double"]), default="float", show_default=True)
@click.option("--prefix", default="empc", show_default=True, help="C identifier prefix.")
@click.option(
    "--search",
    default="activeset,sequential",
    show_default=True,
    help="Comma-separated point locations: bst (search tree), activeset (dual active-set "
    "search on the mp-QP data), sequential (the paper's Algorithm 1); 'both' = bst,sequential. "
    "The first of bst, activeset, sequential present is <prefix>_evaluate.",
)
@click.option(
    "--tree-budget",
    type=click.IntRange(min=1),
    default=1_000_000,
    show_default=True,
    help="Work limit of the search-tree construction (region visits); past it: exit 2.",
)
def emit_c_cmd(
    directory: Path, out: Path, real: str, prefix: str, search: str, tree_budget: int
) -> None:
    """Emit a partition (a synth output) as C: <prefix>.h, <prefix>.c, <prefix>_data.c."""
    from tiltgen.explicit.partition import load_partition
    from tiltgen.firmware.codegen import EmitOptions, emit_c

    partition = load_partition(directory)
    mpqp_file = directory / MPQP_FILE
    mpqp = load_mpqp(mpqp_file) if mpqp_file.exists() else None
    options = EmitOptions(real=real, search=search, prefix=prefix, tree_budget=tree_budget)
    report = emit_c(partition, mpqp, out, options)
    for path in report.files:
        click.echo(str(path))
    click.echo(
        f"{report.n_regions} regions, {report.n_laws} unique laws, {report.n_rows} rows; tables "
        f"{report.table_bytes} bytes ({real}) against {report.paper_bytes} bytes in the paper's "
        f"layout ({report.paper_bytes / report.table_bytes:.0f}x)"
    )
    if report.sequential_bytes:
        fast = report.table_bytes - report.sequential_bytes
        click.echo(
            f"built with -D{prefix.upper()}_OMIT_SEQUENTIAL: {fast} bytes "
            f"({report.paper_bytes / fast:.0f}x smaller than the paper's layout)"
        )
    if report.tree_depth_max is not None:
        click.echo(
            f"search tree: depth max {report.tree_depth_max}, mean {report.tree_depth_mean:.1f}, "
            f"{report.tree_leaves} leaves, built in {report.tree_build_seconds:.1f} s"
        )
    if report.active_set is not None:
        from tiltgen.firmware.active_set import step_statistics

        stats = step_statistics(report.active_set, partition.interior_points)
        click.echo(
            f"active-set search: at most {report.active_set_max_steps} steps; on the "
            f"{stats['points']} regions' interior points (Python model, double): max "
            f"{stats['max_steps']} steps, {stats['outside'] + stats['uncertified']} not found"
        )
