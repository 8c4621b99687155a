"""Processor in the loop: the default configuration's full flight with the law on QEMU's
mps2-an500 (Cortex-M7, double on its FPU) and mps2-an386 (Cortex-M4, double in soft-float),
side by side in one run.

The partition is ``--partition DIR`` (or ``$TILTGEN_BENCH_PARTITION``; a directory written by
``tiltgen synth``), by default the default configuration's mp-QP solved on the spot. Per board:
flash, RAM, stack high-water mark, instructions per call (QEMU ``-icount``: instructions, not
cycles) of the flight's median state and of the worst state found (the flight's most expensive,
or the regions' interior point with the most active-set steps), every step's u against the host
build's and the flight against the host SIL flight.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

from firmware_sim.pil import fly_boards, most_steps, table
from tiltgen.design.config import load_config
from tiltgen.design.pipeline import design
from tiltgen.explicit.mpqp import load_mpqp
from tiltgen.explicit.partition import load_partition
from tiltgen.explicit.solver import solve
from tiltgen.firmware.codegen import EmitOptions, emit_c
from tiltgen.firmware.pil import BOARDS, TOOLS


def main(argv: list[str] | None = None) -> None:
    """Fly both boards; print the table, the wall time of each flight and the verdicts."""
    parser = argparse.ArgumentParser(prog="bench_pil", description=__doc__.splitlines()[0])
    parser.add_argument("--partition", default=os.environ.get("TILTGEN_BENCH_PARTITION"))
    parser.add_argument("--duration", type=float, default=None, help="seconds (default 80)")
    parser.add_argument("--case", default="nominal", choices=("nominal", "heavy", "light"))
    args = parser.parse_args(argv)
    missing = [tool for tool in TOOLS if shutil.which(tool) is None]
    if missing:
        print(f"skipped: {', '.join(missing)} not installed")
        return
    d = design(load_config())
    if args.partition:
        partition = load_partition(args.partition)
        mpqp = load_mpqp(Path(args.partition) / "mpqp.npz")
    else:
        mpqp = d.mpqp()
        partition = solve(mpqp, progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        c_dir = Path(tmp) / "c"
        report = emit_c(partition, mpqp, c_dir, EmitOptions())
        worst = most_steps(report.active_set, partition.interior_points)
        runs = fly_boards(d, c_dir, list(BOARDS.values()), Path(tmp), args.case, args.duration,
                          worst)  # fmt: skip
    print(table(runs))
    for r in runs:
        f = r.flight
        print(
            f"{r.image.board.machine}: {len(f.instructions)} steps flown in "
            f"{f.run.wall_seconds:.1f} s wall; per-step instructions min "
            f"{f.instructions.min():.0f}, max {f.instructions.max():.0f} (to one 40-instruction "
            f"tick); host agreement {'PASS' if f.agrees else 'FAIL'}; stack "
            f"{'PASS' if f.stack_high_water < r.image.stack_size else 'FAIL'}"
        )
    m7, m4 = (next(r.flight for r in runs if r.image.board.name == n) for n in ("m7", "m4"))
    print(
        f"M4 soft-float over M7 FPU, instructions per call: median state "
        f"{m4.median / m7.median:.1f}x, worst state {m4.worst / m7.worst:.1f}x"
    )


if __name__ == "__main__":
    main()
