"""Results of the section 6 flights: ``metrics.json`` (the machine-readable record), ``report.md``
(the paper's tables 1-3 plus constraint and solver counts, with figures 3-6) and the README's
results section, regenerated from ``metrics.json`` alone.

Layout of ``metrics.json`` (``schema`` :data:`SCHEMA`, ``schema_version`` :data:`SCHEMA_VERSION`)::

    {"schema", "schema_version", "config": {"name", "hash"}, "outputs": [10], "inputs": [4],
     "runs": {controller: {case: {
         "mass_scale", "duration_s", "steps",
         "mse": {output: m^2 or rad^2},                    # Table 1
         "total_variation": {input: N or N m},             # Table 2
         "law_time_us": {"min", "mean", "p99", "max"},     # Table 3
         "no_solution_steps", "inside_box_steps", "certified_outside_steps",
         "negative_status": {code: steps},
         "constraint_violations": {"steps", "state", "input", "by_state": {state: samples}},
         "max_position_error_m", "final_position_error_m", "max_load_angle_rad",
         "diverged", "wall_seconds"}}},
     "refused_cases": {case: reason}}

Non-finite numbers (a diverged flight) are stored as ``null`` so the file stays strict JSON.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.experiments import CASES, Run, inside_box
from firmware_sim.loop import Trajectory
from firmware_sim.plots import write_figures
from tiltgen.artifacts import atomic_open, save_npz
from tiltgen.design.config import Config
from tiltgen.design.model import Q_NAMES, U_NAMES, X_NAMES
from tiltgen.design.pipeline import Design
from tiltgen.errors import InputError
from tiltgen.firmware.status import FirmwareStatus

SCHEMA = "tiltgen.flight-metrics"
SCHEMA_VERSION = 1
BOUND_TOLERANCE = 1e-9
"""How far beyond a bound a state or input must be to count as a violation (round-off slack)."""
FIGURES_DIR = "figures"
FLIGHTS_FILE = "flights.npz"
"""The error states x_a of every flight (array ``<controller>:<case>``), for ``tiltgen plot``."""
README_BEGIN = "<!-- results:begin -->"
README_END = "<!-- results:end -->"


class ReportError(InputError):
    """A metrics document or README cannot be used; the message is one line naming the file."""


@dataclass(frozen=True)
class Violations:
    """Bound violations of a flight. ``state`` counts samples x[k], k >= 1, outside
    ``mpc.state_min/max`` (x[0] is the take-off point, not the controller's doing); ``input``
    counts steps with u[k] outside ``u_min/u_max``; ``steps`` counts steps k where either x[k + 1]
    or u[k] is; ``by_state`` the samples per state, for the states that left their bounds."""

    steps: int
    state: int
    input: int
    by_state: dict[str, int]


def outside(values: np.ndarray, lower: Sequence[float], upper: Sequence[float]) -> np.ndarray:
    """Boolean mask of the entries of ``values`` (rows of samples) beyond their bounds.

    NaN entries (the rest of a diverged flight) compare false: divergence is reported apart.
    """
    lo, hi = np.asarray(lower), np.asarray(upper)
    return (values < lo - BOUND_TOLERANCE) | (values > hi + BOUND_TOLERANCE)


def constraint_violations(trajectory: Trajectory, config: Config) -> Violations:
    """The state and input bound violations of ``trajectory`` under ``config``."""
    state = outside(trajectory.x[1:], config.mpc.state_min, config.mpc.state_max)
    inputs = outside(trajectory.u_cmd, config.vehicle.u_min, config.vehicle.u_max)
    state_steps, input_steps = state.any(axis=1), inputs.any(axis=1)
    per_state = state.sum(axis=0)
    return Violations(
        steps=int(np.sum(state_steps | input_steps)),
        state=int(state_steps.sum()),
        input=int(input_steps.sum()),
        by_state={n: int(c) for n, c in zip(X_NAMES, per_state, strict=True) if c},
    )


def finite_or_none(value: float) -> float | None:
    """``value`` as a Python float, or None if it is not finite (JSON has no NaN)."""
    value = float(value)
    return value if np.isfinite(value) else None


def finite_dict(values: dict[str, float]) -> dict[str, float | None]:
    """``values`` with each value through :func:`finite_or_none`."""
    return {k: finite_or_none(v) for k, v in values.items()}


def law_time_us(law_seconds: np.ndarray) -> dict[str, float | None]:
    """Min, mean, 99th percentile and max of the control-law wall times, in microseconds."""
    if len(law_seconds) == 0:
        return dict.fromkeys(("min", "mean", "p99", "max"))
    us = np.asarray(law_seconds, dtype=float) * 1e6
    stats = {"min": us.min(), "mean": us.mean(), "p99": np.percentile(us, 99), "max": us.max()}
    return finite_dict(stats)


def run_entry(run: Run, config: Config) -> dict[str, Any]:
    """The metrics document entry of one flight."""
    m, violations = run.metrics, constraint_violations(run.trajectory, config)
    negative = run.status[run.status < 0]
    codes, counts = np.unique(negative, return_counts=True)
    return {
        "mass_scale": CASES.get(run.case),
        "duration_s": float(run.trajectory.t[-1]),
        "steps": len(run.trajectory.u),
        "mse": finite_dict(m.mse),
        "total_variation": finite_dict(m.total_variation),
        "law_time_us": law_time_us(run.law_seconds),
        "no_solution_steps": len(negative),
        "inside_box_steps": int(inside_box(run.x_a, np.asarray(config.mpc.parameter_box)).sum()),
        "certified_outside_steps": int(np.sum(run.status == FirmwareStatus.CERTIFIED_OUTSIDE)),
        "negative_status": {str(c): int(n) for c, n in zip(codes, counts, strict=True)},
        "constraint_violations": {
            "steps": violations.steps,
            "state": violations.state,
            "input": violations.input,
            "by_state": violations.by_state,
        },
        "max_position_error_m": finite_or_none(m.max_position_error),
        "final_position_error_m": finite_or_none(m.final_position_error),
        "max_load_angle_rad": finite_or_none(m.max_load_angle),
        "diverged": bool(m.diverged),
        "wall_seconds": float(run.wall_seconds),
    }


def metrics_document(
    runs: Sequence[Run], design: Design, refused: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """The JSON-able metrics of ``runs`` (one per controller and case), in the order given, and
    the cases ``refused`` before flying (case -> reason)."""
    config = design.config
    by_controller: dict[str, dict[str, Any]] = {}
    for run in runs:
        cases = by_controller.setdefault(run.controller, {})
        if run.case in cases:
            raise ReportError(f"metrics: two runs of {run.label}")
        cases[run.case] = run_entry(run, config)
    return {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "config": {"name": config.name, "hash": config.hash},
        "outputs": list(Q_NAMES),
        "inputs": list(U_NAMES),
        "runs": by_controller,
        "refused_cases": dict(refused or {}),
    }


def read_metrics(path: str | Path) -> dict[str, Any]:
    """Load a ``metrics.json``, refusing another schema or version with a one-line message."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ReportError(f"{path}: cannot read metrics ({exc})") from None
    found = (doc.get("schema"), doc.get("schema_version")) if isinstance(doc, dict) else None
    if found != (SCHEMA, SCHEMA_VERSION):
        raise ReportError(f"{path}: expected {SCHEMA} version {SCHEMA_VERSION}, got {found}")
    return doc


def columns(metrics: dict[str, Any]) -> Iterator[tuple[str, dict[str, Any]]]:
    """(column label ``controller case``, entry) of every run, in document order."""
    for controller, cases in metrics["runs"].items():
        for case, entry in cases.items():
            yield f"{controller} {case}", entry


def cell(value: Any) -> str:
    """A table cell: 4 significant digits for floats, 'n/a' for a missing (non-finite) value."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    return f"{value:.4g}"


def markdown_table(corner: str, rows: dict[str, list[Any]], labels: Sequence[str]) -> str:
    """A markdown table: one row per ``rows`` item (label -> values), ``labels`` as columns."""
    head = f"| {corner} | " + " | ".join(labels) + " |"
    rule = "|---|" + "---:|" * len(labels)
    body = [f"| {name} | " + " | ".join(map(cell, values)) + " |" for name, values in rows.items()]
    return "\n".join([head, rule, *body])


SUMMARY_ROWS = {
    "steps without a solution (status < 0)": lambda e: e["no_solution_steps"],
    "steps with x_a inside the partition box": lambda e: e["inside_box_steps"],
    "steps answered beyond the box by the certified law": lambda e: e["certified_outside_steps"],
    "steps violating a bound": lambda e: e["constraint_violations"]["steps"],
    "steps with the state outside mpc.state_min/max": lambda e: e["constraint_violations"]["state"],
    "steps with the input outside u_min/u_max": lambda e: e["constraint_violations"]["input"],
    "max position error (m)": lambda e: e["max_position_error_m"],
    "position error, last 5 s (m)": lambda e: e["final_position_error_m"],
    "max load angle abs(gamma) (rad)": lambda e: e["max_load_angle_rad"],
    "diverged": lambda e: e["diverged"],
    "flight (s)": lambda e: e["duration_s"],
    "wall time (s)": lambda e: e["wall_seconds"],
}
"""Rows of the summary table: label -> value of a run entry."""


def results_markdown(metrics: dict[str, Any]) -> str:
    """The results tables (paper tables 1-3 and a summary) as markdown, from a metrics document."""
    labels, entries = zip(*columns(metrics), strict=True) if metrics["runs"] else ((), ())
    config = metrics["config"]

    def rows(names: Sequence[str], value: Any) -> dict[str, list[Any]]:
        return {n: [value(e, n) for e in entries] for n in names}

    sections = [
        f"Closed-loop flights of paper section 6, configuration `{config['name']}` "
        f"(hash `{config['hash']}`); columns are controller and mass case.",
        "**Table 1.** MSE of the outputs (m², rad²).",
        markdown_table("output", rows(metrics["outputs"], lambda e, n: e["mse"][n]), labels),
        "**Table 2.** Total variation of the control signals (N, N m).",
        markdown_table(
            "input", rows(metrics["inputs"], lambda e, n: e["total_variation"][n]), labels
        ),
        "**Table 3.** Wall time of the control-law computation (µs).",
        markdown_table(
            "statistic",
            rows(("min", "mean", "p99", "max"), lambda e, n: e["law_time_us"][n]),
            labels,
        ),
        "**Flight summary.** Bounds are checked with a tolerance of "
        f"{BOUND_TOLERANCE:g}; the take-off state is not counted.",
        markdown_table("", rows(SUMMARY_ROWS, lambda e, n: SUMMARY_ROWS[n](e)), labels),
    ]
    refused = metrics.get("refused_cases", {})
    if refused:
        sections.append(
            "**Refused before flying** (the actuators cannot hold the reference): "
            + "; ".join(refused.values())
            + "."
        )
    return "\n\n".join(sections) + "\n"


FIGURE_CAPTIONS = (
    "Figure 3: UAV and load trajectories",
    "Figure 4: Euler angles",
    "Figure 5: servo and load angles",
    "Figure 6: control signals",
)


def figures_markdown(figures: dict[str, list[Path]], root: Path) -> str:
    """Figures embedded by path relative to ``root``, one section per controller."""
    parts = []
    for controller, paths in figures.items():
        parts.append(f"### {controller}")
        for caption, path in zip(FIGURE_CAPTIONS, paths, strict=True):
            parts.append(f"![{caption}, {controller}]({path.relative_to(root).as_posix()})")
    return "\n\n".join(parts) + "\n"


def write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) atomically."""
    with atomic_open(path) as fh:
        fh.write(text.encode())


def write_results(
    runs: Sequence[Run],
    design: Design,
    out_dir: str | Path,
    refused: Mapping[str, str] | None = None,
) -> Path:
    """Write ``metrics.json``, ``flights.npz``, the figures (in ``figures/``) and ``report.md``
    into ``out_dir``;
    returns the path of ``report.md``. Each file is written atomically, and ``report.md`` last, so
    that a report on disk always has its figures and metrics beside it."""
    out_dir = Path(out_dir)
    metrics = metrics_document(runs, design, refused)
    figures = write_figures(design, runs, out_dir / FIGURES_DIR)
    write_text(out_dir / "metrics.json", json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    save_npz(out_dir / FLIGHTS_FILE, {f"{r.controller}:{r.case}": r.x_a for r in runs}, {})
    report = out_dir / "report.md"
    write_text(
        report,
        "# tiltgen flight report\n\n"
        + results_markdown(metrics)
        + "\n## Figures\n\n"
        + figures_markdown(figures, out_dir),
    )
    return report


def update_readme(readme_path: str | Path, metrics: dict[str, Any]) -> None:
    """Replace the text between the README's results markers by ``results_markdown(metrics)``.

    Raises :class:`ReportError` unless each marker occurs exactly once, begin before end.
    """
    path = Path(readme_path)
    text = path.read_text()
    if text.count(README_BEGIN) != 1 or text.count(README_END) != 1:
        raise ReportError(f"{path}: needs one '{README_BEGIN}' and one '{README_END}' line")
    head, rest = text.split(README_BEGIN)
    if README_END not in rest:
        raise ReportError(f"{path}: '{README_END}' comes before '{README_BEGIN}'")
    tail = rest.split(README_END)[1]
    section = results_markdown(metrics)
    write_text(path, f"{head}{README_BEGIN}\n{section}{README_END}{tail}")
