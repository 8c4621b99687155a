"""The explicit controller over whole missions, side by side with the online MPC: the default
configuration, the strong-disturbances preset (4x forces on x and y at other instants) and the
heavy-load preset's feasible cases, 80 s each, all mass cases the vehicle can fly.

Per flight: steps answered inside the partition box, beyond it by the certified law, and on the
fallback (for both controllers), the largest distance between the two laws where both answer,
and the position error over the last 5 s of each (target: within 10 % of the online MPC's).
A scenario whose mp-QP is the default's reuses one synthesis (disturbances do not enter the
design).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from firmware_sim.experiments import CASES, case_infeasibility, fly
from firmware_sim.explicit_mpc import build_firmware
from tiltgen.design.config import load_config
from tiltgen.design.pipeline import design
from tiltgen.explicit.solver import solve
from tiltgen.firmware.status import FirmwareStatus

SCENARIOS = ("default", "strong-disturbances", "heavy-load")


def main(argv: list[str] | None = None) -> None:
    """Fly every scenario and case; print one row per flight and the verdicts."""
    parser = argparse.ArgumentParser(prog="bench_coverage", description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=None, help="seconds (default 80)")
    parser.add_argument("--scenarios", nargs="*", default=list(SCENARIOS), choices=SCENARIOS)
    args = parser.parse_args(argv)
    firmwares: dict[str, object] = {}
    print(
        f"{'scenario':>20} {'case':>8} | {'in box':>6} {'beyond':>6} {'fallback':>8} | online "
        f"{'fallback':>8} | {'max |du|':>9} | last-5-s error explicit / online"
    )
    verdicts = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenarios:
            d = design(load_config(None, name))
            key = d.mpqp().content_hash()
            if key not in firmwares:
                start = time.perf_counter()
                partition = solve(d.mpqp(), progress=False)
                firmwares[key] = build_firmware(d, partition, Path(tmp) / key, search="activeset")
                print(f"{name}: synthesis {partition.n_regions} regions in "
                      f"{time.perf_counter() - start:.0f} s")  # fmt: skip
            for case in CASES:
                reason = case_infeasibility(d, case, args.duration)
                if reason is not None:
                    print(f"{name:>20} {case:>8} | refused: {reason}")
                    continue
                e = fly(d, "empc", case, args.duration, firmwares[key], check_exactness=True)
                o = fly(d, "mpc", case, args.duration)
                inside = int(np.sum(e.status == FirmwareStatus.OK))
                beyond = int(np.sum(e.status == FirmwareStatus.CERTIFIED_OUTSIDE))
                fallback, online_fallback = int(np.sum(e.status < 0)), int(np.sum(o.status < 0))
                err_e, err_o = e.metrics.final_position_error, o.metrics.final_position_error
                deviation = float(np.nanmax(e.deviation))
                ok = fallback <= online_fallback and deviation <= 1e-6
                ok = ok and abs(err_e - err_o) <= 0.1 * err_o
                verdicts.append(ok)
                print(
                    f"{name:>20} {case:>8} | {inside:6d} {beyond:6d} {fallback:8d} |        "
                    f"{online_fallback:8d} | {deviation:9.1e} | {err_e:.4g} / {err_o:.4g} m "
                    f"{'PASS' if ok else 'FAIL'}"
                )
    print(f"coverage: {sum(verdicts)} of {len(verdicts)} flights pass")


if __name__ == "__main__":
    main()
