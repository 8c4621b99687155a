"""Processor in the loop: the tiltrotor flown with the law computed on an emulated Cortex-M.

The plant steps in Python; every control period x_a goes to the image in QEMU
(:class:`~tiltgen.firmware.pil.Target`) and its u comes back and is flown. The host build of the
same C answers at the same x_a, so that each step's u and status are compared, and the host SIL
flight (the host build in the loop) is flown beside it for the flight's comparison.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_sim.experiments import Run, fly
from tiltgen.design.pipeline import Design
from tiltgen.firmware.active_set import ActiveSetTables, distance_eps, locate
from tiltgen.firmware.build import CController, Evaluation, FirmwareInfo
from tiltgen.firmware.pil import Board, Image, Target, build_image

#: Calls between the timer reads when one state's instructions are measured exactly (a tick is
#: 40 instructions, so this resolves one call to one instruction).
REPEAT = 40
#: How close the target's u must be to the host build's, max |u_target - u_host| (double).
U_TOL = 1e-12


@dataclass
class _Twin:
    """The target called as the flight's firmware, the host build beside it at each state."""

    target: Target
    host: CController
    instructions: list[float] = field(default_factory=list)
    answers: list[Evaluation] = field(default_factory=list)
    host_answers: list[Evaluation] = field(default_factory=list)

    @property
    def info(self) -> FirmwareInfo:
        """What :class:`~firmware_sim.explicit_mpc.ExplicitMPC` reads (``n_regions``)."""
        return self.target.info

    def evaluate(self, x: np.ndarray, search: str | None = None) -> Evaluation:
        """The fast path on both (the image has no other search: ``search`` is None)."""
        call = self.target.call(x)
        self.instructions.append(call.instructions)
        self.answers.append(call.evaluation)
        self.host_answers.append(self.host.evaluate(x))
        return call.evaluation


@dataclass(frozen=True)
class PILFlight:
    """A flight with the law on the target, and how it compares with the host.

    ``run`` is the PIL flight, ``instructions[k]`` step k's call (to 40 instructions: one timer
    tick); ``u_deviation`` is max |u_target - u_host| over the steps at the same x_a,
    ``status_mismatches`` the steps whose statuses differ, ``flight_deviation`` max |x_PIL -
    x_SIL| over the flight against the host SIL flight. ``median`` and ``worst`` are the
    instructions per call, measured exactly (:data:`REPEAT` calls), of the flight's median state
    and of the worst state found (the flight's most expensive, or the candidate given, whichever
    costs more); ``stack_high_water`` is in bytes.
    """

    run: Run
    instructions: np.ndarray
    u_deviation: float
    status_mismatches: int
    flight_deviation: float
    median: float
    worst: float
    stack_high_water: int

    @property
    def agrees(self) -> bool:
        """Every step's u within :data:`U_TOL` of the host's, the same statuses and the same
        flight (to :data:`U_TOL` in the state)."""
        return (
            self.u_deviation <= U_TOL
            and self.status_mismatches == 0
            and self.flight_deviation <= U_TOL
        )


def fly_pil(
    design: Design,
    target: Target,
    host: CController,
    case: str = "nominal",
    duration: float | None = None,
    worst_candidate: np.ndarray | None = None,
    sil: Run | None = None,
) -> PILFlight:
    """Fly ``case`` for ``duration`` s with the law on ``target``, compare it with ``host`` (the
    same C built for this machine) step by step and with the host SIL flight (``sil``, the same
    case and duration flown with ``host``; flown here if None), and measure the instructions of
    the median and the worst state (``worst_candidate``: e.g. the state with the most active-set
    steps on a sample)."""
    twin = _Twin(target, host)
    run = fly(design, "empc", case, duration, firmware=twin)
    if sil is None:
        sil = fly(design, "empc", case, duration, firmware=host)
    u_target = np.array([e.u for e in twin.answers])
    u_host = np.array([e.u for e in twin.host_answers])
    mismatches = sum(
        a.status != h.status for a, h in zip(twin.answers, twin.host_answers, strict=True)
    )
    instructions = np.array(twin.instructions)
    order = np.argsort(instructions, kind="stable")
    states = [run.x_a[order[len(order) // 2]], run.x_a[order[-1]]]
    if worst_candidate is not None:
        states.append(np.asarray(worst_candidate, dtype=np.float64))
    exact = [target.call(x, REPEAT).instructions for x in states]
    return PILFlight(
        run=run,
        instructions=instructions,
        u_deviation=float(np.abs(u_target - u_host).max()),
        status_mismatches=mismatches,
        flight_deviation=_deviation(run.trajectory.x, sil.trajectory.x),
        median=exact[0],
        worst=max(exact[1:]),
        stack_high_water=target.stack_high_water(),
    )


def _deviation(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b|, infinite if the two flights stop at different steps (NaN rows)."""
    if not np.array_equal(np.isnan(a), np.isnan(b)):
        return float("inf")
    return float(np.nanmax(np.abs(a - b), initial=0.0))


def most_steps(tables: ActiveSetTables, states: np.ndarray) -> np.ndarray:
    """The row of ``states`` on which the active-set search takes the most steps (the Python
    model of the firmware's search, in double): a candidate for the worst state."""
    eps = distance_eps(tables, "double")
    steps = [locate(tables, x, 1e-8, eps).steps for x in states]
    return np.asarray(states[int(np.argmax(steps))], dtype=np.float64)


@dataclass(frozen=True)
class BoardRun:
    """One board's image and its flight."""

    image: Image
    flight: PILFlight


def fly_boards(
    design: Design,
    c_dir: Path,
    boards: Sequence[Board],
    work_dir: Path,
    case: str = "nominal",
    duration: float | None = None,
    worst_candidate: np.ndarray | None = None,
) -> list[BoardRun]:
    """Build the firmware of ``c_dir`` for the host and for each board (under ``work_dir``), and
    fly :func:`fly_pil` on each, one QEMU process per board, against one host SIL flight."""
    host = CController.build(c_dir)
    sil = fly(design, "empc", case, duration, firmware=host)
    runs = []
    for board in boards:
        image = build_image(c_dir, board, work_dir / board.name)
        with Target(image) as target:
            flight = fly_pil(design, target, host, case, duration, worst_candidate, sil)
        runs.append(BoardRun(image, flight))
    return runs


def table(runs: Sequence[BoardRun]) -> str:
    """The boards' figures as a Markdown table (sizes in bytes, instructions per call)."""
    lines = [
        "| board | precision | flash | RAM (static + stack) | stack high-water | "
        "instructions per call: median state / worst state | agreement with the host |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        b, f, image = r.image.board, r.flight, r.image
        agreement = (
            f"max \\|u - u_host\\| {f.u_deviation:.1e}, {f.status_mismatches} status "
            f"mismatches in {len(f.instructions)} steps, max \\|x - x_SIL\\| "
            f"{f.flight_deviation:.1e}"
        )
        lines.append(
            f"| {b.machine} ({b.core}) | {b.precision} | {image.flash} | "
            f"{image.ram} + {image.stack_size} | {f.stack_high_water} | "
            f"{f.median:.0f} / {f.worst:.0f} | {agreement} |"
        )
    return "\n".join(lines)
