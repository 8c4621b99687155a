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
from typing import Any, NoReturn

import click
import numpy as np

from tiltgen import __version__
from tiltgen.artifacts import check_writable
from tiltgen.design.config import PRESETS, Config, load_config
from tiltgen.errors import InputError
from tiltgen.explicit.mpqp import MPQP, MPQPError, load_mpqp, save_mpqp

MPQP_FILE = "mpqp.npz"
"""``synth`` keeps a copy of its input beside ``partition.npz``: ``verify DIR`` stands alone."""


class Group(click.Group):
    """Every error a user can cause ends as one ``error:`` line on stderr: click's own usage
    errors (exit 2, instead of click's four-line usage text), :class:`InputError` and files that
    cannot be read or written (exit 2)."""

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        try:
            result = super().main(*args, standalone_mode=False, **kwargs)
        except click.ClickException as exc:
            _fail(exc.format_message(), exc.exit_code)
        except click.exceptions.Abort:
            _fail("aborted", 1)
        except InputError as exc:
            _fail(str(exc), 2)
        except OSError as exc:  # a path that cannot be read or written, a full disk
            _fail(f"{exc.filename}: {exc.strerror}" if exc.filename else str(exc), 2)
        if not standalone_mode:
            return result
        raise SystemExit(result if isinstance(result, int) else 0)


def _fail(message: str, code: int) -> NoReturn:
    click.echo(f"error: {' '.join(message.split())}", err=True)
    raise SystemExit(code)


def _positive_finite(ctx: click.Context, param: click.Parameter, value: float | None) -> Any:
    if value is not None and not (np.isfinite(value) and value > 0):
        raise click.BadParameter(f"must be a positive finite number, got {value}")
    return value


def _checked_duration(duration: float | None, period: float) -> float | None:
    """``--duration`` (None: the configuration's) refused below one control period."""
    if duration is not None and duration < period:
        raise click.BadParameter(
            f"must be at least one control period ({period:g} s), got {duration:g}",
            param_hint="--duration",
        )
    return duration


#: --duration of the commands that fly (positive and finite; one period at least: see
#: :func:`_checked_duration`).
duration_option = click.option(
    "--duration", type=float, callback=_positive_finite,
    help="Seconds of flight (default: from the configuration).",
)  # fmt: skip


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
    fn = duration_option(fn)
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
    (controller, case) the vehicle can fly; returns (design, runs, refused cases).

    A case whose mass and disturbances need more than the actuators give (even to hold the
    reference) is refused before flying: with ``--case`` naming it, as bad input; with ``all``,
    listed in the report."""
    from firmware_sim.experiments import CASES, CONTROLLERS, EXPLICIT, case_infeasibility, fly
    from firmware_sim.explicit_mpc import build_firmware
    from tiltgen.design.pipeline import design

    names = [c.strip() for c in controllers.split(",")]
    unknown = [c for c in names if c not in CONTROLLERS]
    if unknown:
        raise click.BadParameter(f"unknown controller {unknown[0]!r}", param_hint="--controller")
    _checked_duration(duration, config.mpc.period)
    click.echo(f"tiltgen {__version__}: configuration {config.name} ({config.hash})")
    d = design(config)
    selected, refused = [], {}
    for case in tuple(CASES) if cases == "all" else (cases,):
        reason = case_infeasibility(d, case, duration)
        if reason is None:
            selected.append(case)
        elif cases != "all":
            raise InputError(reason)
        else:
            refused[case] = reason
            click.echo(f"refused: {reason}")
    firmware = None
    if any(c in EXPLICIT for c in names):
        certificate = None
        if partition_dir is not None:
            partition, mpqp = _load_synth(partition_dir, design=d)
            certificate = _certificate(partition_dir, partition, mpqp)
        else:
            mpqp = d.mpqp()
            partition = _synthesise(mpqp)
        firmware = build_firmware(
            d, partition, work_dir / "firmware", mpqp=mpqp, certificate=certificate
        )
        click.echo(f"emit-c + cffi build: {work_dir / 'firmware'}")
    seconds = config.simulation.duration if duration is None else duration
    click.echo(
        f"{seconds:g} s along the circle from q0 = {list(config.simulation.q0)} with "
        f"{len(config.simulation.disturbances)} disturbances; cases: {', '.join(selected)}\n"
    )
    runs = [fly(d, c, case, duration, firmware) for c in names for case in selected]
    return d, runs, refused


def _load_synth(directory: Path, design: Any = None) -> tuple[Any, MPQP]:
    """The partition and mp-QP of a ``synth`` output, refused (exit 2) unless every region
    passes its KKT certificate and the content is what synth wrote; with a ``design``, also
    unless its mp-QP is the design's (to 1e-9: the mp-QP is reproducible across machines to
    that, not to the last bit; the simulation settings may differ)."""
    from tiltgen.explicit.partition import load_partition
    from tiltgen.explicit.verify import require_sound

    partition = load_partition(directory)
    mpqp_file = directory / MPQP_FILE
    if not mpqp_file.exists():
        raise MPQPError(f"{mpqp_file}: missing (tiltgen synth writes it beside partition.npz)")
    mpqp = load_mpqp(mpqp_file)
    if design is not None:  # other disturbances or cases fly the same mp-QP
        ours = design.mpqp()
        for name, value in ours.arrays().items():
            theirs = getattr(mpqp, name)
            scale = max(float(np.abs(value).max(initial=0.0)), 1e-300)
            if theirs.shape != value.shape or np.abs(theirs - value).max() > 1e-9 * scale:
                raise MPQPError(f"{directory}: its mp-QP is not this design's ({name} differs)")
    require_sound(partition, mpqp)
    return partition, mpqp


def _certificate(directory: Path, partition: Any, mpqp: MPQP) -> Any:
    """DIR's certificate of the active-set search (tiltgen certify), or None if it has none; a
    stale one (another mp-QP's or partition's) is refused: the firmware emitted from DIR is
    then the same whichever command emits it."""
    from tiltgen.firmware.certify import CERTIFICATE_FILE, load_certificate

    path = directory / CERTIFICATE_FILE
    if not path.exists():
        return None
    return load_certificate(path, mpqp.content_hash(), partition.content_hash())


def _synthesise(problem: MPQP, control: Any = None, cluster: Any = None) -> Any:
    """:func:`~tiltgen.explicit.solver.solve` (with ``control``, see
    :class:`~tiltgen.explicit.solver.run_control.RunControl`, on ``cluster``, None: in this
    process), then every region's KKT certificate: a solution that fails its own check is
    refused (exit 2) instead of written."""
    from tiltgen.explicit.solver import solve
    from tiltgen.explicit.verify import check_regions

    partition = solve(problem, control=control, cluster=cluster)
    check = check_regions(partition, problem)
    if not check.passed:
        eig = np.linalg.eigvalsh(problem.H)
        raise MPQPError(
            f"synth: {check.n_failed} of {check.regions} regions fail their KKT certificate "
            f"({check.failures[0]}); H has condition number {eig[-1] / eig[0]:.3g}"
        )
    click.echo(f"synth: {partition.n_regions} regions in {_seconds(partition):.1f} s")
    return partition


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

    check_writable(out, directory=True)
    config = load_config(config_path, preset)
    d, runs, refused = _fly_all(config, cases, controllers, duration, partition_dir, out)
    if print_tables:
        click.echo(results_markdown(metrics_document(runs, d, refused)))
    click.echo(f"results: {write_results(runs, d, out, refused)}")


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


@main.command()
@config_options
@click.option(
    "--margin", type=float, default=0.2, show_default=True, callback=_positive_finite,
    help="Relative margin of the box over the largest |x_a| flown.",
)  # fmt: skip
@duration_option
@click.option(
    "--skip", type=float, default=0.0, show_default=True,
    help="Seconds after take-off left out of the envelope (the fast path answers them outside "
    "the box with its certified law).",
)  # fmt: skip
@click.option(
    "--write",
    "write_path",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Also write a configuration with this box (starts from --preset).",
)
def box(
    config_path: Path | None,
    preset: str,
    margin: float,
    duration: float | None,
    skip: float,
    write_path: Path | None,
) -> None:
    """Propose the parameter box from the mission: fly every case with the online MPC, take
    the envelope of the error state x_a and add a margin; print the share of steps inside the
    configured box and the proposed one, per flight."""
    from firmware_sim.experiments import inside_box, mission_states, propose_box, settled
    from tiltgen.design.condense import XA_NAMES
    from tiltgen.design.pipeline import design

    if write_path is not None:
        if config_path is not None:
            raise click.BadParameter("needs --preset, not --config", param_hint="--write")
        check_writable(write_path, directory=False)
    config = load_config(config_path, preset)
    _checked_duration(duration, config.mpc.period)
    states = mission_states(design(config), duration)
    kept = np.vstack([settled(x_a, config.mpc.period, skip) for x_a in states.values()])
    current = np.asarray(config.mpc.parameter_box)
    proposed = propose_box(kept, margin)
    click.echo(f"{'x_a':>10} {'|x_a| max':>10} {'configured':>11} {'proposed':>9}")
    envelope = np.abs(kept).max(axis=0)
    for name, e, c, p in zip(XA_NAMES, envelope, current, proposed, strict=True):
        click.echo(f"{name:>10} {e:10.4g} {c:11.4g} {p:9.4g}")
    for case, x_a in states.items():
        click.echo(
            f"{case}: {inside_box(x_a, current).mean():.2%} of {len(x_a)} steps inside the "
            f"configured box, {inside_box(x_a, proposed).mean():.2%} inside the proposed one"
        )
    values = ", ".join(repr(float(v)) for v in proposed)
    snippet = f"[mpc]\nparameter_box = [{values}]\n"
    click.echo(snippet, nl=False)
    if write_path is not None:
        from tiltgen.artifacts import atomic_open

        text = (
            f'base = "{preset}"\n# from tiltgen box --margin {margin:g} --skip {skip:g}\n{snippet}'
        )
        with atomic_open(write_path) as fh:
            fh.write(text.encode())
        click.echo(str(write_path))


def _design_mpqp(config: Config) -> MPQP:
    from tiltgen.design.pipeline import design

    d = design(config)
    click.echo(
        f"mp-QP of {config.name} ({config.hash}): nz = {d.condensed.H.shape[0]}, "
        f"nth = {len(d.condensed.theta_lb)}, constraints {len(d.condensed.qp.W)} -> "
        f"{len(d.condensed.W)} after redundancy removal; terminal cost kappa = "
        f"{d.terminal.kappa:.6g} (L = {d.terminal.scale:.6g} P of the LQR), certificate margin "
        f"{-d.terminal.margins.max():.2e} W",
        err=True,
    )
    return d.mpqp()


@main.command("mpqp")
@config_options
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
def mpqp_cmd(config_path: Path | None, preset: str, out: Path) -> None:
    """Build the condensed MPC of a configuration and write it as a solver-neutral mp-QP (npz)."""
    check_writable(out, directory=False)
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
@click.option(
    "--jobs", type=click.IntRange(min=1), default=1, show_default=True,
    help="Evaluators on this machine: this process and N-1 Dask worker processes (a "
    "LocalCluster); 1: this process alone.",
)  # fmt: skip
@click.option("--scheduler", help="Address of a running Dask scheduler to evaluate on instead.")
@click.option(
    "--max-regions", type=click.IntRange(min=1),
    help="Stop (exit 3, checkpoint kept) before the partition would exceed this many regions.",
)  # fmt: skip
@click.option(
    "--time-limit", type=float, callback=_positive_finite,
    help="Stop (exit 3, checkpoint kept) after this many seconds of solving.",
)  # fmt: skip
@click.option("--resume", is_flag=True, help="Continue from OUT/checkpoint.npz.")
def synth(
    mpqp_path: Path | None,
    config_path: Path | None,
    preset: str,
    out: Path,
    jobs: int,
    scheduler: str | None,
    max_regions: int | None,
    time_limit: float | None,
    resume: bool,
) -> None:
    """Solve an mp-QP exactly into critical regions: writes OUT/partition.npz and OUT/mpqp.npz
    (together or not at all), after every region has passed its KKT certificate.

    The state goes to OUT/checkpoint.npz every 5000 regions or 5 minutes (removed once the
    partition is written); progress goes to stderr, as a log line every 5 s off a terminal. A
    run stopped by --max-regions or --time-limit exits with 3 and leaves only the checkpoint;
    --resume continues it to the partition an uninterrupted run gives (also with other
    --jobs)."""
    from tiltgen.artifacts import atomic_directory
    from tiltgen.explicit.partition import PARTITION_FILE, save_partition
    from tiltgen.explicit.solver.checkpoint import CHECKPOINT_FILE
    from tiltgen.explicit.solver.run_control import RunControl, SolveStopped
    from tiltgen.firmware.certify import CERTIFICATE_FILE

    check_writable(out, directory=True)
    if mpqp_path is not None:
        problem = load_mpqp(mpqp_path)
    else:
        problem = _design_mpqp(load_config(config_path, preset))
    out.mkdir(parents=True, exist_ok=True)
    control = RunControl(
        max_regions=max_regions,
        time_limit=time_limit,
        checkpoint=out / CHECKPOINT_FILE,
        resume=resume,
    )
    try:
        with _cluster(jobs, scheduler) as cluster:
            partition = _synthesise(problem, control, cluster)
    except SolveStopped as exc:
        for name in (MPQP_FILE, PARTITION_FILE):  # an earlier run's, not this one's
            (out / name).unlink(missing_ok=True)
        _fail(str(exc), 3)
    owned = (MPQP_FILE, PARTITION_FILE, CHECKPOINT_FILE, CERTIFICATE_FILE)  # no stale one kept
    with atomic_directory(out, owned=lambda name: name in owned) as stage:
        save_mpqp(problem, stage / MPQP_FILE)
        save_partition(partition, stage)
    click.echo(str(out / PARTITION_FILE))


def _cluster(jobs: int, scheduler: str | None) -> Any:
    """The Dask cluster of ``--scheduler`` or ``--jobs`` (imported only then), else a context
    of None (this process)."""
    import contextlib

    if scheduler is None and jobs == 1:
        return contextlib.nullcontext(None)
    from tiltgen.explicit.solver.distributed import DaskCluster

    return DaskCluster(address=scheduler, jobs=jobs)


@main.command("verify")
@click.argument("directory", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--samples", type=click.IntRange(min=1), default=10_000, show_default=True)
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--tol", type=float, default=1e-6, show_default=True, callback=_positive_finite)
def verify_cmd(directory: Path, samples: int, seed: int, tol: float) -> None:
    """Check a synth output: the artifact, every region's KKT certificate and random parameters
    solved by an independent QP solver (exit 1: a check failed)."""
    from tiltgen.explicit.partition import load_partition
    from tiltgen.explicit.verify import verify

    mpqp_file = directory / MPQP_FILE
    report = verify(load_partition(directory), load_mpqp(mpqp_file), samples, seed, tol)
    for name, value in asdict(report).items():
        if isinstance(value, tuple):
            click.echo(f"{name:>28}: {len(value) or 'none'}")
            for line in value:
                click.echo(f"{'':>30}{line}")
        else:
            click.echo(f"{name:>28}: {value}")
    if not report.passed:
        raise SystemExit(1)


@main.command()
@click.argument("directory", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--axes", default="0,1", show_default=True, help="Two coordinates: names or indices.")
@click.option("--at", "fixed", multiple=True, help="NAME=VALUE: hold a coordinate (default 0).")
@click.option(
    "--flights",
    "flights_dir",
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    help="A sim output: its flights' x_a are projected onto the slice.",
)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
def plot(
    directory: Path, axes: str, fixed: tuple[str, ...], flights_dir: Path | None, out: Path
) -> None:
    """A 2-D slice of a synth output's partition (PNG): regions coloured by active set, the
    parameter box, and optionally the flights of a sim output projected on top."""
    from tiltgen.artifacts import load_npz, save_png
    from tiltgen.explicit.partition import load_partition
    from tiltgen.explicit.plot import slice_figure

    check_writable(out, directory=False)
    partition = load_partition(directory)
    nth = partition.theta_lb.size
    names = load_mpqp(directory / MPQP_FILE).meta.get("theta_names") or [
        f"theta[{k}]" for k in range(nth)
    ]
    index = {name: k for k, name in enumerate(names)}

    def coordinate(token: str, hint: str) -> int:
        token = token.strip()
        k = int(token) if token.isdigit() else index.get(token, -1)
        if not 0 <= k < nth:
            raise click.BadParameter(f"no coordinate {token!r}", param_hint=hint)
        return k

    chosen = [coordinate(t, "--axes") for t in axes.split(",")]
    if len(chosen) != 2 or chosen[0] == chosen[1]:
        raise click.BadParameter("needs two different coordinates", param_hint="--axes")
    point = np.zeros(nth)
    for item in fixed:
        name, _, value = item.partition("=")
        try:
            point[coordinate(name, "--at")] = float(value)
        except ValueError:
            raise click.BadParameter(
                f"expected NAME=VALUE, got {item!r}", param_hint="--at"
            ) from None
    overlays = []
    if flights_dir is not None:
        from firmware_sim.report import FLIGHTS_FILE

        arrays, _ = load_npz(flights_dir / FLIGHTS_FILE, None, "a flights", MPQPError)
        overlays = [(label.replace(":", " "), states) for label, states in arrays.items()]
    fig = slice_figure(partition, (chosen[0], chosen[1]), point, names, overlays, str(directory))
    click.echo(str(save_png(fig, out)))


@main.command("emit-c")
@click.argument("directory", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--real", type=click.Choice(["float", "double"]), default="double", show_default=True)
@click.option("--prefix", default="empc", show_default=True, help="C identifier prefix.")
@click.option(
    "--search",
    default="activeset",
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
    """Emit a synth output as C (all files or none), after every region has passed its KKT
    certificate: <prefix>.h, <prefix>_tables.h, <prefix>.c, <prefix>_data.c, an example main,
    a Makefile and a CMakeLists.txt; with 'sequential' in --search also the paper's Algorithm 1
    in <prefix>_sequential.c and <prefix>_sequential_data.c. With DIR/certificate.npz (tiltgen
    certify) the active-set search's certified maximum is the header's and its loop bound (a
    stale certificate is refused)."""
    from tiltgen.firmware.certify import CERTIFICATE_FILE
    from tiltgen.firmware.codegen import EmitOptions, emit_c

    check_writable(out, directory=True)
    partition, mpqp = _load_synth(directory)
    options = EmitOptions(real=real, search=search, prefix=prefix, tree_budget=tree_budget)
    certificate = _certificate(directory, partition, mpqp) if "activeset" in search else None
    report = emit_c(partition, mpqp, out, options, certificate=certificate)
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
    if certificate is not None:
        click.echo(
            f"certified: at most {certificate.max_steps} steps ({directory / CERTIFICATE_FILE})"
        )
    if report.active_set is not None:
        from tiltgen.firmware.active_set import step_statistics

        stats = step_statistics(report.active_set, partition.interior_points)
        click.echo(
            f"active-set search: at most {report.active_set_max_steps} steps; on the "
            f"{stats['points']} regions' interior points (Python model, double): max "
            f"{stats['max_steps']} steps, {stats['outside'] + stats['uncertified']} not found"
        )


@main.command()
@click.argument("directory", type=click.Path(file_okay=False, exists=True, path_type=Path))
@config_options
@click.option(
    "--board",
    "boards",
    default="m7,m4",
    show_default=True,
    help="Comma-separated: m7 (QEMU mps2-an500, Cortex-M7, double on its FPU), m4 (mps2-an386, "
    "Cortex-M4, double in soft-float).",
)
@click.option(
    "--case", type=click.Choice(["nominal", "heavy", "light"]), default="nominal", show_default=True
)
@duration_option
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("out/pil"),
    show_default=True,
    help="Where the C, the images and OUT/pil.md go.",
)
def pil(
    directory: Path,
    config_path: Path | None,
    preset: str,
    boards: str,
    case: str,
    duration: float | None,
    out: Path,
) -> None:
    """Processor in the loop: fly a synth output's law computed on emulated Cortex-M boards
    (QEMU, -icount) every control period, compare each step's u with the host build's and the
    flight with the host SIL flight; report flash, RAM, stack high-water mark and instructions
    per call (QEMU counts instructions, not cycles). Exit 1 if a board disagrees with the host
    or fills its stack."""
    from firmware_sim.experiments import case_infeasibility
    from firmware_sim.pil import fly_boards, most_steps, table
    from tiltgen.design.pipeline import design
    from tiltgen.firmware.codegen import EmitOptions, emit_c
    from tiltgen.firmware.pil import BOARDS, PILError, require_tools

    require_tools()
    names = [b.strip() for b in boards.split(",")]
    unknown = [b for b in names if b not in BOARDS]
    if unknown:
        raise click.BadParameter(f"unknown board {unknown[0]!r}", param_hint="--board")
    check_writable(out, directory=True)
    config = load_config(config_path, preset)
    _checked_duration(duration, config.mpc.period)
    d = design(config)
    reason = case_infeasibility(d, case, duration)
    if reason is not None:
        raise InputError(reason)
    partition, mpqp = _load_synth(directory, design=d)
    certificate = _certificate(directory, partition, mpqp)
    report = emit_c(partition, mpqp, out / "c", EmitOptions(), certificate=certificate)
    worst = most_steps(report.active_set, partition.interior_points)
    try:
        runs = fly_boards(d, out / "c", [BOARDS[b] for b in names], out, case, duration, worst)
    except PILError as exc:  # the image did not build, boot or answer
        _fail(str(exc), 1)
    text = table(runs)
    (out / "pil.md").write_text(text + "\n")
    click.echo(text)
    failed = [f"{r.image.board.name} (host agreement)" for r in runs if not r.flight.agrees]
    failed += [
        f"{r.image.board.name} (stack high-water mark at the stack size)"
        for r in runs
        if r.flight.stack_high_water >= r.image.stack_size
    ]
    if failed:
        click.echo(f"pil: failed on {', '.join(failed)}", err=True)
        raise SystemExit(1)


@main.command("certify")
@click.argument("directory", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option(
    "--max-nodes",
    type=click.IntRange(min=1),
    help="Stop (exit 3, nothing written) past this many search nodes.",
)
@click.option(
    "--time-limit", type=float, callback=_positive_finite,
    help="Stop (exit 3, nothing written) after this many seconds of search.",
)  # fmt: skip
@click.option(
    "--estimate", "probes", type=click.IntRange(min=2), metavar="PROBES",
    help="Only estimate the search's size and time from PROBES random walks; write nothing.",
)  # fmt: skip
def certify_cmd(
    directory: Path, max_nodes: int | None, time_limit: float | None, probes: int | None
) -> None:
    """Certify the active-set search's worst case on a synth output: the cells of the box on
    which the firmware takes the same steps, their exact maximum and a state that attains it
    (Cimini & Bemporad, IEEE TAC 2017); writes DIR/certificate.npz, tied to the mp-QP and the
    partition, which emit-c then uses as the loop bound."""
    from tiltgen.firmware.active_set import active_set_tables
    from tiltgen.firmware.certify import (
        CERTIFICATE_FILE,
        CertifyOptions,
        certify,
        estimate,
        save_certificate,
    )

    if probes is None:
        check_writable(directory / CERTIFICATE_FILE, directory=False)
    partition, mpqp = _load_synth(directory)
    try:
        tables = active_set_tables(mpqp, partition)
    except ValueError as exc:
        raise MPQPError(str(exc)) from None
    if probes is not None:
        size = estimate(tables, probes=probes)
        click.echo(
            f"certify: about {size.nodes:.3g} search nodes (standard error {size.stderr:.2g}, "
            f"{size.probes} walks, up to {size.deepest} steps), {size.seconds:.3g} s at "
            f"{size.nodes_per_second:.0f} nodes/s here"
        )
        return
    cert = certify(tables, CertifyOptions(max_nodes=max_nodes, max_seconds=time_limit))
    meta = cert.meta
    if not cert.complete:
        _fail(
            f"certify: incomplete after {meta['nodes']} nodes, {meta['seconds']:.1f} s "
            f"({meta['open']} open, "
            f"{meta['singular']} joins only round-off could take); nothing written",
            3,
        )
    path = directory / CERTIFICATE_FILE
    save_certificate(cert, path, mpqp.content_hash(), partition.content_hash())
    worst = ", ".join(f"{v:.6g}" for v in cert.worst_state)
    click.echo(
        f"certify: {cert.n_cells} cells in {meta['seconds']:.1f} s ({meta['nodes']} nodes, "
        f"{meta['ldp']} LDPs); at most {cert.max_steps} steps, "
        f"{int(cert.ops[cert.worst_cell])} multiply-adds, at x = [{worst}]"
    )
    click.echo(str(path))


if __name__ == "__main__":
    main()
