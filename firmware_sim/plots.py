"""Figures of the paper's section 6 (figures 3-6), one set per controller with the mass cases
overlaid on the reference: 3-D trajectories of the UAV and the load, Euler angles, servo and load
angles, and control signals against the actuator limits.

Figures are built on ``matplotlib.figure.Figure`` directly, never through ``pyplot``: nothing is
registered in pyplot's global figure list, so no figure outlives the call that drew it, and PNGs
render with the Agg canvas whatever backend the caller selected.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from firmware_sim.experiments import CASES, Run
from tiltgen.artifacts import save_png
from tiltgen.design.model import NQ, Q_NAMES, U_NAMES
from tiltgen.design.pipeline import Design

DPI = 150
REFERENCE_STYLE = {"color": "black", "linestyle": "--", "linewidth": 1.2}
LIMIT_STYLE = {"color": "dimgray", "linestyle": "-.", "linewidth": 1.0}
CASE_COLORS = {"nominal": "tab:blue", "heavy": "tab:red", "light": "tab:green"}
"""Fixed colours for the paper's cases, so a case looks the same in every figure."""
FALLBACK_COLORS = ("tab:purple", "tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")

LATEX = {
    "phi": r"$\phi$",
    "theta": r"$\theta$",
    "psi": r"$\psi$",
    "alpha_r": r"$\alpha_r$",
    "alpha_l": r"$\alpha_l$",
    "gamma_1": r"$\gamma_1$",
    "gamma_2": r"$\gamma_2$",
    "f_r": r"$f_r$",
    "f_l": r"$f_l$",
    "tau_r": r"$\tau_r$",
    "tau_l": r"$\tau_l$",
}
INPUT_UNITS = {"f_r": "N", "f_l": "N", "tau_r": "N m", "tau_l": "N m"}


@dataclass(frozen=True)
class Series:
    """What the figures draw of one flight (or of the reference): ``q[k]`` and ``load[k]`` at
    ``t[k]``, ``u[k]`` held over [t[k], t[k+1])."""

    label: str
    color: str
    t: np.ndarray  # (n + 1,)
    q: np.ndarray  # (n + 1, 10)
    u: np.ndarray  # (n, 4)
    load: np.ndarray  # (n + 1, 3), load centre of mass in the inertial frame, m


def load_positions(design: Design, q: np.ndarray) -> np.ndarray:
    """Load centre of mass (n, 3) for configurations ``q`` (n, 10), in one mapped CasADi call."""
    return np.array(design.model.load_position.map(len(q))(q.T)).T


def case_color(case: str, index: int) -> str:
    """The case's fixed colour, or a fallback one for cases outside the paper's three."""
    return CASE_COLORS.get(case, FALLBACK_COLORS[index % len(FALLBACK_COLORS)])


def flight_series(design: Design, run: Run, index: int) -> Series:
    """The plotted data of ``run``, the ``index``-th flight of its figure."""
    q = run.trajectory.x[:, :NQ]
    scale = CASES.get(run.case)
    label = run.case if scale is None else f"{run.case} (mass x{scale:g})"
    color = case_color(run.case, index)
    return Series(label, color, run.trajectory.t, q, run.trajectory.u, load_positions(design, q))


def reference_series(design: Design, t: np.ndarray) -> Series:
    """The reference x_sr, its load position and the feed-forward u_r on the grid ``t``."""
    x_sr, u_r = design.reference(t)
    q_r = x_sr[:, :NQ]
    return Series(
        "reference", REFERENCE_STYLE["color"], t, q_r, u_r[:-1], load_positions(design, q_r)
    )


def time_grid(
    fig: Figure,
    flights: Sequence[Series],
    reference: Series,
    names: Sequence[str],
    units: Sequence[str],
    draw: Callable[[Axes, Series, int, dict], None],
    shape: tuple[int, int],
) -> np.ndarray:
    """A grid of time plots, one per name, with every flight and the reference overlaid.

    ``draw(ax, series, j, style)`` draws column ``j`` of a series. Returns the axes, flat.
    """
    axes = fig.subplots(*shape, sharex=True, squeeze=False).ravel()
    for j, (ax, name, unit) in enumerate(zip(axes, names, units, strict=True)):
        for s in flights:
            draw(ax, s, j, {"color": s.color, "linewidth": 1.0, "label": s.label})
        draw(ax, reference, j, {**REFERENCE_STYLE, "label": reference.label})
        ax.set_ylabel(f"{LATEX.get(name, name)} ({unit})")
        ax.grid(True, alpha=0.3)
    for ax in axes[-shape[1] :]:
        ax.set_xlabel("time (s)")
    return axes


def bottom_legend(fig: Figure, ax: Axes) -> None:
    """One legend for the whole figure, below the plots, from the entries of ``ax``."""
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=len(labels))


def draw_configuration(offset: int) -> Callable[[Axes, Series, int, dict], None]:
    """A ``time_grid`` drawer of the configuration column ``offset + j``."""

    def draw(ax: Axes, s: Series, j: int, style: dict) -> None:
        ax.plot(s.t, s.q[:, offset + j], **style)

    return draw


def draw_input(ax: Axes, s: Series, j: int, style: dict) -> None:
    """A ``time_grid`` drawer of input column ``j``: ``u[k]`` held over [t[k], t[k+1])."""
    ax.stairs(s.u[:, j], s.t, baseline=None, **style)


def trajectory_figure(controller: str, flights: Sequence[Series], reference: Series) -> Figure:
    """Figure 3: UAV (solid) and load (dotted) paths in 3-D against the reference (dashed)."""
    fig = Figure(figsize=(9, 8), dpi=DPI, layout="constrained")
    ax = fig.add_subplot(projection="3d")
    for s in flights:
        ax.plot(*s.q[:, :3].T, color=s.color, linewidth=1.0, label=f"UAV, {s.label}")
        ax.plot(*s.load.T, color=s.color, linewidth=1.0, linestyle=":", label=f"load, {s.label}")
    ax.plot(*reference.q[:, :3].T, **REFERENCE_STYLE, label="UAV, reference")
    ax.plot(*reference.load.T, color="gray", linestyle="--", linewidth=1.0, label="load, reference")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(f"{controller}: UAV and load trajectories")
    # Zoomed out a little so the z label stays inside the figure; one legend column per case.
    ax.set_box_aspect(None, zoom=0.92)
    fig.legend(loc="outside lower center", ncols=len(flights) + 1)
    return fig


def euler_figure(controller: str, flights: Sequence[Series], reference: Series) -> Figure:
    """Figure 4: roll, pitch and yaw against time."""
    fig = Figure(figsize=(9, 7), dpi=DPI, layout="constrained")
    axes = time_grid(
        fig, flights, reference, Q_NAMES[3:6], ["rad"] * 3, draw_configuration(3), (3, 1)
    )
    bottom_legend(fig, axes[0])
    fig.suptitle(f"{controller}: Euler angles")
    return fig


def servo_load_figure(controller: str, flights: Sequence[Series], reference: Series) -> Figure:
    """Figure 5: servo tilt angles alpha_r, alpha_l and load angles gamma_1, gamma_2."""
    fig = Figure(figsize=(11, 7), dpi=DPI, layout="constrained")
    axes = time_grid(
        fig, flights, reference, Q_NAMES[6:10], ["rad"] * 4, draw_configuration(6), (2, 2)
    )
    bottom_legend(fig, axes[0])
    fig.suptitle(f"{controller}: servo and load angles")
    return fig


def controls_figure(
    controller: str, flights: Sequence[Series], reference: Series, design: Design
) -> Figure:
    """Figure 6: thrusts and servo torques (zero-order hold), feed-forward u_r and the limits."""
    fig = Figure(figsize=(11, 7), dpi=DPI, layout="constrained")
    units = [INPUT_UNITS[n] for n in U_NAMES]
    axes = time_grid(fig, flights, reference, U_NAMES, units, draw_input, (2, 2))
    vehicle = design.config.vehicle
    for ax, lo, hi in zip(axes, vehicle.u_min, vehicle.u_max, strict=True):
        ax.axhline(lo, **LIMIT_STYLE, label="actuator limits")
        ax.axhline(hi, **LIMIT_STYLE)
    bottom_legend(fig, axes[0])
    fig.suptitle(f"{controller}: control signals (reference: feed-forward $u_r$)")
    return fig


FIGURES = ("fig3_trajectory", "fig4_euler", "fig5_servo_load", "fig6_controls")
"""File-name stems of the figures, ``<controller>_<stem>.png``."""


def controller_figures(design: Design, runs: Sequence[Run], out_dir: Path) -> list[Path]:
    """Figures 3-6 of one controller's ``runs`` (its cases overlaid) in ``out_dir``."""
    controller = runs[0].controller
    if any(r.controller != controller for r in runs):
        raise ValueError("controller_figures: the runs must come from one controller")
    flights = [flight_series(design, r, i) for i, r in enumerate(runs)]
    longest = max((r.trajectory.t for r in runs), key=len)
    reference = reference_series(design, longest)
    figures = (
        trajectory_figure(controller, flights, reference),
        euler_figure(controller, flights, reference),
        servo_load_figure(controller, flights, reference),
        controls_figure(controller, flights, reference, design),
    )
    out_dir = Path(out_dir)
    return [
        save_png(fig, out_dir / f"{controller}_{stem}.png")
        for fig, stem in zip(figures, FIGURES, strict=True)
    ]


def write_figures(design: Design, runs: Sequence[Run], out_dir: Path) -> dict[str, list[Path]]:
    """Figures 3-6 for every controller in ``runs``, by controller in order of appearance."""
    by_controller: dict[str, list[Run]] = {}
    for r in runs:
        by_controller.setdefault(r.controller, []).append(r)
    return {c: controller_figures(design, rs, out_dir) for c, rs in by_controller.items()}
