"""Emitted C firmware: evaluation time of the fast path (search tree, active-set search) against
the paper's sequential search (1 thread, and OpenMP with 2 threads), table sizes against the
paper's layout, Cortex-M7 sizes.

The partition is ``--partition DIR`` (or ``$TILTGEN_BENCH_PARTITION``; a directory written by
``tiltgen synth``, whose ``mpqp.npz`` the active-set search needs), by default a classic example
solved on the spot. States are drawn uniformly from the box, plus closed-loop states: from
``--states FILE.npy`` (or ``$TILTGEN_BENCH_STATES``, shape (n, nth)), or with ``--flight S`` (or
``$TILTGEN_BENCH_FLIGHT``) the x_a of S-second flights of the online MPC in the three mass cases
of the default configuration. Timing is one clock_gettime pair per evaluation in a C harness
(``bench/bench_c.c``) built with -O2 (the fast path also with -O3 -march=native); each state is
evaluated three times and its fastest kept, and the slowest 1 % are evaluated up to 100 times
more, so the maximum is the slowest state's cost, not the machine's worst preemption. All searches
are timed in one run, on the same states.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP, load_mpqp
from tiltgen.explicit.partition import Partition, load_partition
from tiltgen.explicit.solver import solve
from tiltgen.firmware.build import compile_executable, read_header, section_sizes
from tiltgen.firmware.codegen import CodegenError, EmitOptions, EmitReport, emit_c
from tiltgen.firmware.search_tree import SearchTree, TreeTooLargeError, build_tree

HARNESS = Path(__file__).with_name("bench_c.c")
KIB = 1024
# Targets for the tiltrotor partition.
FAST_WORST_NS = 1000.0
SPEEDUP_MIN = 1000.0
TABLE_MAX = 512 * KIB
SHRINK_MIN = 50.0
TREE_BUDGET = 100_000  # region visits (the example takes about 6,000)


def default_problem() -> tuple[Partition, MPQP]:
    """A 4-state, 2-input random MPC (189 regions, solved in about a second)."""
    mpqp = examples.random_system(4, 2, 3, seed=2, unstable=True)
    return solve(mpqp), mpqp


def flight_states(seconds: float) -> np.ndarray:
    """x_a of the online nominal MPC flying each mass case of the default configuration."""
    from firmware_sim.experiments import CASES, fly
    from tiltgen.design.config import load_config
    from tiltgen.design.pipeline import design

    d = design(load_config(None, "default"))
    return np.vstack([fly(d, "mpc", case, seconds).x_a for case in CASES])


def draw_states(partition: Partition, n: int, loop: np.ndarray | None, seed: int) -> np.ndarray:
    """``n`` uniform box states, followed by the closed-loop states ``loop``."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(partition.theta_lb, partition.theta_ub, size=(n, partition.theta_lb.size))
    if loop is not None:
        if loop.ndim != 2 or loop.shape[1] != X.shape[1]:
            raise SystemExit(f"closed-loop states: expected (n, {X.shape[1]}), got {loop.shape}")
        X = np.vstack([X, loop])
    return X


def time_search(exe: Path, states: Path, mode: str, threads: int) -> dict[str, float]:
    """Run the harness; ns per evaluation (median, p99, max) and the timer overhead removed."""
    # Spinning workers: a sleeping team takes tens of microseconds to wake on every call.
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "OMP_WAIT_POLICY": "ACTIVE"}
    out = subprocess.run(
        [str(exe), str(states), mode], check=True, capture_output=True, text=True, env=env
    ).stdout.split()
    return dict(zip(("median", "p99", "max", "overhead"), map(float, out[1:5]), strict=True))


def arm_sizes(c_dir: Path, work: Path) -> str:
    """``.text`` of the code and ``.rodata`` of the tables compiled for a Cortex-M7."""
    cc = shutil.which("arm-none-eabi-gcc")
    if cc is None or shutil.which("arm-none-eabi-size") is None:
        return "arm-none-eabi-gcc not installed"
    flags = ["-std=c99", "-O2", "-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard", "-c"]
    parts = []
    for src, section in (("empc.c", ".text"), ("empc_data.c", ".rodata")):
        obj = work / f"arm_{c_dir.name}_{src}.o"
        subprocess.run([cc, *flags, str(c_dir / src), "-o", str(obj)], check=True)
        parts.append(f"{src} {section} {section_sizes(obj).get(section, 0)} B")
    return ", ".join(parts)


def _harness(c_dir: Path, exe: Path, cflags: tuple[str, ...]) -> Path:
    """The timing harness compiled with the firmware emitted into ``c_dir``."""
    sources = [HARNESS, *(c_dir / name for name in read_header(c_dir).sources)]
    return compile_executable(sources, c_dir, exe, cflags=cflags)


def _tree(partition: Partition, nu: int | None) -> SearchTree | None:
    try:
        tree = build_tree(partition, nu=nu, max_region_visits=TREE_BUDGET)
    except TreeTooLargeError as exc:
        print(f"tree: none within {TREE_BUDGET} region visits ({str(exc).split(':')[0]})")
        return None
    print(
        f"tree: depth max {tree.depth_max}, mean {tree.depth_mean:.2f} (unweighted over "
        f"{tree.n_leaves} leaves), {tree.n_internal} nodes, {tree.leaf_regions.size} leaf "
        f"candidates, {tree.lp_solves} LPs, built in {tree.build_seconds:.2f} s"
    )
    return tree


def main(argv: list[str] | None = None) -> None:
    """Emit, compile and time; print the table and the verdicts against the targets."""
    parser = argparse.ArgumentParser(prog="bench_c", description=__doc__.splitlines()[0])
    parser.add_argument("--partition", default=os.environ.get("TILTGEN_BENCH_PARTITION"))
    parser.add_argument("--states", default=os.environ.get("TILTGEN_BENCH_STATES"))
    parser.add_argument(
        "--flight",
        type=float,
        default=float(os.environ.get("TILTGEN_BENCH_FLIGHT", 0)) or None,
        help="seconds of closed-loop flight per mass case (or $TILTGEN_BENCH_FLIGHT)",
    )
    parser.add_argument("-n", type=int, default=100_000, help="box states to time")
    parser.add_argument("--real", choices=("float", "double"), default="double")
    args = parser.parse_args([] if argv is None else argv)

    if args.partition:
        partition = load_partition(args.partition)
        mpqp_file = Path(args.partition) / "mpqp.npz"
        mpqp = load_mpqp(mpqp_file) if mpqp_file.exists() else None
    else:
        partition, mpqp = default_problem()
    nu = mpqp.meta.get("nu") if mpqp is not None else None
    name = args.partition or "example random_4x2_N3_unstable"
    print(f"partition {name}: {partition.n_regions} regions, nth {partition.theta_lb.size}")
    tree = _tree(partition, nu)
    fast = [s for s, ok in (("bst", tree is not None), ("activeset", mpqp is not None)) if ok]
    if not fast:
        raise SystemExit("no fast path: no tree within the budget and no mp-QP for the active set")
    loop = np.load(args.states) if args.states else None
    if args.flight:
        loop = flight_states(args.flight)
        print(f"closed-loop states: {len(loop)} from {args.flight:g} s flights x 3 mass cases")
    X = draw_states(partition, args.n, loop, seed=0)

    with tempfile.TemporaryDirectory(prefix="tiltgen_bench_c_") as tmp:
        work = Path(tmp)
        reports: dict[tuple[str, str], EmitReport] = {}
        for real in ("float", "double"):
            for search in (*fast, ",".join([*fast, "sequential"])):
                out = work / f"{real}_{search.replace(',', '_')}"
                options = EmitOptions(real=real, search=search)
                try:
                    reports[real, search] = emit_c(partition, mpqp, out, options, tree=tree)
                except CodegenError as exc:  # float on an ill-conditioned problem
                    print(f"tables {real:<6} {search:<30}: not emitted ({exc})")
        if (args.real, fast[0]) not in reports:
            raise SystemExit(f"--real {args.real}: emit_c refused the firmware (see above)")
        paper = reports["double", fast[0]].paper_bytes
        print(f"paper's layout (double, m_max rows per region): {paper / KIB:.1f} KiB")
        for (real, search), rep in reports.items():
            print(
                f"tables {real:<6} {search:<30}: {rep.table_bytes / KIB:9.1f} KiB, "
                f"{paper / rep.table_bytes:8.1f}x smaller than the paper's"
            )
        for real, search in reports:
            if search in fast:
                c_dir = work / f"{real}_{search}"
                print(f"Cortex-M7 {real} {search}: {arm_sizes(c_dir, work)}")

        states = work / "states.f64"
        X.astype(np.float64).tofile(states)
        labels = {"bst": "BST", "activeset": "active set"}
        rows = {}
        # Each fast path from its own emission, the sequential search from the one holding all
        # (its files apart from the fast path's).
        for s in fast:
            exe = _harness(work / f"{args.real}_{s}", work / f"bench_{s}", ("-std=c99", "-O2"))
            rows[labels[s]] = time_search(exe, states, s, 1)
            native = ("-std=c99", "-O3", "-march=native")
            exe = _harness(work / f"{args.real}_{s}", work / f"bench_{s}_native", native)
            rows[f"{labels[s]}, -O3 -march=native"] = time_search(exe, states, s, 1)
        c_dir = work / f"{args.real}_{'_'.join([*fast, 'sequential'])}"
        serial = _harness(c_dir, work / "bench_serial", ("-std=c99", "-O2"))
        omp = _harness(c_dir, work / "bench_omp", ("-std=c99", "-O2", "-fopenmp"))
        rows["sequential, 1 thread"] = time_search(serial, states, "seq", 1)
        rows["sequential, OpenMP 2 threads (active wait)"] = time_search(omp, states, "seq", 2)
    best = rows[labels[fast[0]]]
    print(
        f"\n{X.shape[0]} states ({args.real}), ns per evaluation (fastest of 3 per state, of up "
        "to 103 for the slowest 1 %, timer overhead removed):"
    )
    print(f"{'search':<44}{'median':>10}{'p99':>12}{'max':>12}{'median / fast':>15}")
    for label, r in rows.items():
        ratio = r["median"] / max(best["median"], 1e-9)
        print(f"{label:<44}{r['median']:>10.1f}{r['p99']:>12.1f}{r['max']:>12.1f}{ratio:>15.1f}")
    print(f"(timer overhead {best['overhead']:.1f} ns per pair; all -O2 unless marked)")
    seq = rows["sequential, 1 thread"]
    print(
        f"sequential 1 thread / {labels[fast[0]]}: median {seq['median'] / best['median']:.1f}x, "
        f"p99 {seq['p99'] / best['p99']:.1f}x, max {seq['max'] / best['max']:.1f}x"
    )

    table = reports["double", fast[0]].table_bytes
    which = labels[fast[0]]
    verdicts = [
        (f"{which} worst case <= {FAST_WORST_NS:.0f} ns", best["max"] <= FAST_WORST_NS),
        (
            f"{which} >= {SPEEDUP_MIN:.0f}x faster than the sequential median",
            seq["median"] >= SPEEDUP_MIN * max(best["median"], 1e-9),
        ),
        (f"double {which} tables <= {TABLE_MAX // KIB} KiB", table <= TABLE_MAX),
        (
            f"double {which} tables >= {SHRINK_MIN:.0f}x smaller than the paper's",
            paper >= SHRINK_MIN * table,
        ),
    ]
    print("\ntargets (set for the tiltrotor partition):")
    for label, ok in verdicts:
        print(f"  {'PASS' if ok else 'FAIL'}  {label}")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
