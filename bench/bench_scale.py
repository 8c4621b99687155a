"""Large, unreduced mp-QPs of the tiltrotor's shape, serial against --jobs 2 (Dask) and against
PPOPT, side by side in one run; then the tiltrotor with control horizon M = 2 with two jobs and
serially (one run each).

The unreduced problems are the condensed QP of eq. (8)-(16) of the default configuration with
every input and state row kept (24 states, 4 inputs, horizon 5, M = 1 and M = 2; rows on x_a
alone and rows redundant over the box included), hard constraints. Each solve runs in its own
process, so that its peak memory is its own: serially and with ``--jobs 2`` (the owner and one
LocalCluster worker, started before the clock; the partitions must be identical), ``ROUNDS``
of each alternately, the fastest of each compared; then two serial solves at once, their
clocks started together after both warmed up, which shows what two processes can gain on this
machine at the time (with the 1-minute load average before each solve). Within a process a
solve is timed as PPOPT's child times its own: the fastest of repeats within a budget
(``fastest``). Every partition is verified on 10^4 samples
(:func:`tiltgen.explicit.verify.verify`: holes, wrong laws). PPOPT runs its combinatorial_graph
algorithm (its fastest on the solver bench) with a time limit of ten times our serial time (at
least 60 s): a timeout proves the ratio, a failure (PPOPT raises on the unreduced M = 2) is
printed with its time and reason. Memory: the peak resident set of the owner process, and of
each worker.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.bench_solver import (
    WARM_UP,
    PPOPTLaw,
    ensure_ppopt,
    fastest,
    ppopt_checks,
    run_ppopt,
)
from tiltgen.explicit.mpqp import MPQP, load_mpqp, save_mpqp
from tiltgen.explicit.partition import load_partition, save_partition
from tiltgen.explicit.verify import verify

PPOPT_ALGORITHM = "combinatorial_graph"
SAMPLES = 10_000
JOBS = 2
# Serial and JOBS solves alternately, this many of each, the fastest of each compared: this
# host's speed changes by up to 1.8x from one second to the next (a spin loop on one core:
# 0.19-0.36 s), and for minutes at a time.
ROUNDS = 2


def tiltrotor(control_horizon: int, unreduced: bool) -> MPQP:
    """The default configuration with ``control_horizon`` moves: its mp-QP as synth solves it,
    or (``unreduced``) the hard condensed QP with every row."""
    from tiltgen.design.config import load_config
    from tiltgen.design.pipeline import design

    config = load_config()
    config = dataclasses.replace(
        config, mpc=dataclasses.replace(config.mpc, control_horizon=control_horizon)
    )
    d = design(config)
    if not unreduced:
        return d.mpqp()
    qp, box = d.condensed.qp, d.condensed
    name = f"tiltrotor_unreduced_M{control_horizon}"
    return MPQP(H=qp.H, F=qp.F.T, G=qp.G, w=qp.W, S=qp.E, theta_lb=box.theta_lb,
                theta_ub=box.theta_ub, meta={"name": name})  # fmt: skip


def child(mpqp_path: str, jobs: int, out: str, barrier: bool = False) -> None:
    """Subprocess entry: solve (serially for ``jobs`` 0, else on a LocalCluster of ``jobs``
    workers, started first) after a warm-up solve, the fastest of repeats as PPOPT's child
    times its solve, save the partition to ``out``, print figures as JSON. With ``barrier``,
    the clock starts when a line arrives on stdin, after ``ready`` is printed (solves that are
    to run at once start together, whatever their start-ups took)."""
    from tiltgen.explicit.solver import solve
    from tiltgen.explicit.solver.run_control import peak_memory_bytes

    p = load_mpqp(mpqp_path)
    before = peak_memory_bytes()
    workers: dict = {}
    cluster = None
    with contextlib.ExitStack() as stack:
        if jobs:
            from tiltgen.explicit.solver.distributed import DaskCluster

            cluster = stack.enter_context(DaskCluster(jobs=jobs))
        solve(WARM_UP(), progress=False, cluster=cluster)
        if barrier:
            print("ready", flush=True)
            sys.stdin.readline()
        part, seconds = fastest(lambda: solve(p, progress=False, cluster=cluster))
        if cluster is not None:
            workers = cluster.client.run(peak_memory_bytes)
    save_partition(part, out)
    figures = {
        "regions": part.n_regions,
        "seconds": seconds,
        "hash": part.content_hash(),
        "peak": peak_memory_bytes(),
        "grown": peak_memory_bytes() - before,
        "workers_peak": sorted(workers.values()),
        "owner": part.meta["seconds_owner_bookkeeping"],
        "phases": [part.meta[f"seconds_{k}"] for k in ("exploration", "coverage", "adjacency")],
        "reduction": part.meta["row_reduction"],
    }
    print(json.dumps(figures))


def _child_cmd(path: Path, jobs: int, out: Path, barrier: bool = False) -> list[str]:
    cmd = [sys.executable, "-m", "bench.bench_scale", "--child", str(path), str(jobs), str(out)]
    return cmd + ["--barrier"] * barrier


def _figures(returncode: int, stdout: str, stderr: str) -> dict:
    lines = [line for line in stdout.splitlines() if line.startswith("{")]
    if returncode or not lines:
        raise RuntimeError(f"bench child failed: {stderr[-2000:]}")
    return json.loads(lines[-1])


def run_child(path: Path, jobs: int, out: Path) -> dict:
    """:func:`child` in a subprocess (its ``load``: the 1-minute load average before it)."""
    load = os.getloadavg()[0]
    res = subprocess.run(_child_cmd(path, jobs, out), capture_output=True, text=True, check=False)
    return {**_figures(res.returncode, res.stdout, res.stderr), "load": load, "out": out}


def alternate(path: Path, tmp: Path) -> tuple[dict, dict, bool, str]:
    """``ROUNDS`` serial and ``JOBS`` solves of ``path``, alternately: the fastest of each,
    whether all partitions are the same, and the seconds of every run."""
    runs: dict[int, list[dict]] = {0: [], JOBS: []}
    for k in range(ROUNDS):
        for jobs, done in runs.items():
            done.append(run_child(path, jobs, tmp / f"{path.stem}-{jobs}-{k}"))
    one, two = (min(done, key=lambda f: f["seconds"]) for done in runs.values())
    same = len({f["hash"] for done in runs.values() for f in done}) == 1
    seconds = "; ".join(
        f"{'serial' if jobs == 0 else f'{jobs} jobs'} "
        + ", ".join(f"{f['seconds']:.1f}" for f in done)
        for jobs, done in runs.items()
    )
    return one, two, same, seconds


def concurrent_ceiling(path: Path, tmp: Path, serial_seconds: float) -> float:
    """What two processes at once give on this machine now: two serial solves whose clocks
    start together, ``2 * serial_seconds`` over the slower one's time (2.0 on two free cores;
    less where the cores are shared with other work)."""
    procs = [
        subprocess.Popen(_child_cmd(path, 0, tmp / f"ceiling-{k}", barrier=True),
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
        for k in range(2)
    ]  # fmt: skip
    for proc in procs:
        assert proc.stdout is not None
        if proc.stdout.readline().strip() != "ready":
            proc.wait()
    for proc in procs:
        assert proc.stdin is not None
        if proc.poll() is None:
            proc.stdin.write("go\n")
            proc.stdin.flush()
    slower = 0.0
    for proc in procs:
        out, err = proc.communicate()
        slower = max(slower, _figures(proc.returncode, out, err)["seconds"])
    return 2.0 * serial_seconds / slower


def verdict(path: Path, out: Path) -> str:
    """Verification of a saved partition on ``SAMPLES`` samples: ``ok`` or what failed."""
    report = verify(load_partition(out), load_mpqp(path), samples=SAMPLES)
    counts = f"{report.holes} holes, {report.overlaps_with_different_laws} wrong"
    return f"{'ok' if report.passed else 'FAIL'} ({counts})"


def compare(name: str, p: MPQP, tmp: Path, have_ppopt: bool) -> None:
    """One bench row: serial, two workers, PPOPT (its solution refereed as ours is)."""
    path = tmp / f"{name}.npz"
    save_mpqp(p, path)
    one, two, same, seconds = alternate(path, tmp)
    ceiling = concurrent_ceiling(path, tmp, one["seconds"])
    timeout = max(60.0, 10.0 * one["seconds"])
    law_path = tmp / f"{name}-ppopt.npz"
    pp = run_ppopt(path, PPOPT_ALGORITHM, timeout, law_path) if have_ppopt else {"status": ""}
    if not pp["status"]:
        ppopt = "not installed, not run"
    elif pp["status"] == "ok":
        ratio = pp["seconds"] / one["seconds"]
        # PPOPT's solution has no adjacency; ours less its adjacency phase is like for like.
        like = pp["seconds"] / (one["seconds"] - one["phases"][2])
        ours = load_partition(one["out"])
        checks = ppopt_checks(PPOPTLaw.load(law_path), p, ours, SAMPLES)
        ppopt = (
            f"{pp['regions']} regions {pp['seconds']:.1f} s, ratio {ratio:.1f} ({like:.1f} "
            f"against our solve less its exact adjacency, which PPOPT does not compute); {checks}"
        )
    elif pp["status"] == "error":  # no answer to compare: only how long it ran without one
        ppopt = f"failed after {pp['after']:.0f} s ({pp['reason']}), no partition"
    else:
        ppopt = f"{pp['status']}, ratio > {timeout / one['seconds']:.1f}"
    per_region = one["grown"] / one["regions"]
    print(
        f"{name}: nz {p.nz}, nth {p.nth}, nc {p.nc} (kept {one['reduction']}); "
        f"{one['regions']} regions; serial {one['seconds']:.1f} s (load {one['load']:.1f}), "
        f"{JOBS} jobs {two['seconds']:.1f} s (load {two['load']:.1f}; "
        f"{'same' if same else 'DIFFERENT'} partitions; fastest of {seconds} s), speed-up "
        f"{one['seconds'] / two['seconds']:.2f} (two serial solves at once: {ceiling:.2f}; "
        f"exploration / coverage checks / adjacency {_phases(one)} s serial, {_phases(two)} s "
        f"with {JOBS} jobs); "
        f"peak {one['peak'] / 1e6:.0f} MB serial ({per_region / 1e3:.1f} kB/region grown), "
        f"owner {two['peak'] / 1e6:.0f} MB + workers "
        f"{', '.join(f'{w / 1e6:.0f}' for w in two['workers_peak'])} MB; owner bookkeeping "
        f"{1e6 * one['owner'] / one['regions']:.0f} us/region of "
        f"{1e6 * one['seconds'] / one['regions']:.0f} serial, "
        f"{1e6 * two['owner'] / two['regions']:.0f} us/region with {JOBS} jobs; "
        f"verify {verdict(path, one['out'])}; "
        f"PPOPT {PPOPT_ALGORITHM}: {ppopt}",
        flush=True,
    )


def _phases(figures: dict) -> str:
    return " / ".join(f"{t:.1f}" for t in figures["phases"])


def main(argv: list[str] | None = None) -> None:
    """Print the rows."""
    parser = argparse.ArgumentParser(prog="python -m bench.bench_scale", description=__doc__)
    parser.add_argument("--child", nargs=3, metavar=("MPQP", "JOBS", "OUT"), help=argparse.SUPPRESS)
    parser.add_argument("--barrier", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--skip-m2", action="store_true", help="leave out the M = 2 tiltrotor")
    args = parser.parse_args([] if argv is None and __name__ != "__main__" else argv)
    if args.child:
        child(args.child[0], int(args.child[1]), args.child[2], args.barrier)
        return
    have_ppopt = ensure_ppopt()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for M in (1, 2):
            compare(f"tiltrotor_unreduced_M{M}", tiltrotor(M, unreduced=True), tmp, have_ppopt)
        if args.skip_m2 or os.environ.get("TILTGEN_BENCH_SKIP_M2"):
            return
        tiltrotor_m2_row(tmp)


def tiltrotor_m2_row(tmp: Path) -> None:
    """The M = 2 tiltrotor's row: one run each (4-8 minutes serially), the two-job one first
    (the target's run)."""
    path = tmp / "tiltrotor_M2.npz"
    save_mpqp(tiltrotor(2, unreduced=False), path)
    two = run_child(path, JOBS, tmp / "m2")
    one = run_child(path, 0, tmp / "m2-serial")
    workers = ", ".join(f"{w / 1e9:.2f}" for w in two["workers_peak"])
    print(
        f"tiltrotor M = 2 ({JOBS} jobs): {two['regions']} regions in "
        f"{two['seconds'] / 60:.1f} min, peak of the owner {two['peak'] / 1e9:.2f} GB "
        f"(target 4), of the workers {workers} GB; "
        f"verify {verdict(path, tmp / 'm2')}; serially {one['seconds'] / 60:.1f} min "
        f"({one['peak'] / 1e9:.2f} GB), speed-up {one['seconds'] / two['seconds']:.2f} "
        f"(one run each; exploration / coverage checks / adjacency {_phases(one)} s serial, "
        f"{_phases(two)} s with {JOBS} jobs; "
        f"{'same' if one['hash'] == two['hash'] else 'DIFFERENT'} partitions)",
        flush=True,
    )


if __name__ == "__main__":
    main()
