"""Emitted C firmware: evaluation time of the search tree against the paper's sequential search
(1 thread, and OpenMP with 2 threads), table sizes against the paper's layout, Cortex-M7 sizes.

The partition is ``--partition DIR`` (or ``$TILTGEN_BENCH_PARTITION``; a directory written by
``tiltgen synth``), by default a classic example solved on the spot. States are drawn uniformly
from the box, plus closed-loop states from ``--states FILE.npy`` (or ``$TILTGEN_BENCH_STATES``,
shape (n, nth)) if given. Timing is one clock_gettime pair per evaluation in a C harness
(``bench/bench_c.c``) built with -O2; each state is evaluated three times and its fastest kept,
so the maximum is the slowest state's cost, not the machine's worst preemption.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from firmware_sim.build import compile_executable, section_sizes
from tiltgen import examples
from tiltgen.codegen import emit_c
from tiltgen.partition import Partition, load_partition
from tiltgen.search_tree import build_tree
from tiltgen.solver import solve

HARNESS = Path(__file__).with_name("bench_c.c")
KIB = 1024
# Targets for the tiltrotor partition.
BST_WORST_NS = 1000.0
SPEEDUP_MIN = 1000.0
FLOAT_TABLE_MAX = 512 * KIB
SHRINK_MIN = 50.0


def default_partition() -> tuple[Partition, int]:
    """A 4-state, 2-input random MPC (189 regions, solved in about a second) and its nu."""
    mpqp = examples.random_system(4, 2, 3, seed=2, unstable=True)
    return solve(mpqp), mpqp.meta["nu"]


def draw_states(partition: Partition, n: int, states_file: str | None, seed: int) -> np.ndarray:
    """``n`` uniform box states, followed by the closed-loop states of ``states_file``."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(partition.theta_lb, partition.theta_ub, size=(n, partition.theta_lb.size))
    if states_file:
        loop = np.load(states_file)
        if loop.ndim != 2 or loop.shape[1] != X.shape[1]:
            raise SystemExit(f"{states_file}: expected shape (n, {X.shape[1]}), got {loop.shape}")
        X = np.vstack([X, loop])
    return X


def time_search(exe: Path, states: Path, mode: str, threads: int) -> dict[str, float]:
    """Run the harness; ns per evaluation (median, p99, max) and the timer overhead removed."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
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
        obj = work / f"arm_{src}.o"
        subprocess.run([cc, *flags, str(c_dir / src), "-o", str(obj)], check=True)
        parts.append(f"{src} {section} {section_sizes(obj).get(section, 0)} B")
    return ", ".join(parts)


def main(argv: list[str] | None = None) -> None:
    """Emit, compile and time; print the table and the verdicts against the targets."""
    parser = argparse.ArgumentParser(prog="bench_c", description=__doc__.splitlines()[0])
    parser.add_argument("--partition", default=os.environ.get("TILTGEN_BENCH_PARTITION"))
    parser.add_argument("--states", default=os.environ.get("TILTGEN_BENCH_STATES"))
    parser.add_argument("-n", type=int, default=100_000, help="box states to time")
    parser.add_argument("--real", choices=("float", "double"), default="float")
    parser.add_argument("--nu", type=int, default=None)
    args = parser.parse_args([] if argv is None else argv)

    if args.partition:
        partition, nu = load_partition(args.partition), args.nu
    else:
        partition, nu = default_partition()
        nu = args.nu or nu
    name = args.partition or partition.meta.get("name", "example")
    tree = build_tree(partition, nu=nu)
    print(
        f"partition {name}: {partition.n_regions} regions, nth {partition.theta_lb.size}, "
        f"{tree.tables.n_laws} distinct laws (nu {tree.tables.nu})"
    )
    print(
        f"tree: depth max {tree.depth_max}, mean {tree.depth_mean:.2f} (unweighted over "
        f"{tree.n_leaves} leaves), {tree.n_internal} nodes, {tree.leaf_regions.size} leaf "
        f"candidates, {tree.lp_solves} LPs, built in {tree.build_seconds:.2f} s"
    )
    with tempfile.TemporaryDirectory(prefix="tiltgen_bench_c_") as tmp:
        work = Path(tmp)
        # The flight layout is the tree alone; "both" adds the region rows of the sequential
        # search (the reference, and what the timing below compares against).
        reports = {}
        for real in ("float", "double"):
            for search in ("bst", "both"):
                out = work / (real if search == "both" else f"{real}_bst")
                reports[real, search] = emit_c(
                    partition, out, real=real, nu=nu, search=search, tree=tree
                )
        paper = reports["float", "bst"].paper_bytes
        print(f"paper's layout (double, m_max rows per region): {paper / KIB:.1f} KiB")
        for (real, search), rep in reports.items():
            print(
                f"tables {real:<6} {search:<4}: {rep.table_bytes / KIB:9.1f} KiB, "
                f"{paper / rep.table_bytes:6.1f}x smaller than the paper's"
            )
        print(f"Cortex-M7 ({args.real}): {arm_sizes(work / args.real, work)}")

        X = draw_states(partition, args.n, args.states, seed=0)
        states = work / "states.f64"
        X.astype(np.float64).tofile(states)
        c_dir = work / args.real
        sources = [HARNESS, c_dir / "empc.c", c_dir / "empc_data.c"]
        serial = compile_executable(sources, c_dir, work / "bench_serial")
        omp = compile_executable(
            sources, c_dir, work / "bench_omp", cflags=("-std=c99", "-O2", "-fopenmp")
        )
        rows = {
            "BST": time_search(serial, states, "bst", 1),
            "sequential, 1 thread": time_search(serial, states, "seq", 1),
            "sequential, OpenMP 2 threads": time_search(omp, states, "seq", 2),
        }
    bst = rows["BST"]
    print(
        f"\n{X.shape[0]} states ({args.real}), ns per evaluation (fastest of 3 per state, "
        "timer overhead removed):"
    )
    print(f"{'search':<30}{'median':>12}{'p99':>12}{'max':>12}{'median / BST':>14}")
    for label, r in rows.items():
        ratio = r["median"] / max(bst["median"], 1e-9)
        print(f"{label:<30}{r['median']:>12.1f}{r['p99']:>12.1f}{r['max']:>12.1f}{ratio:>14.1f}")
    print(f"(timer overhead {bst['overhead']:.1f} ns per pair)")

    seq = rows["sequential, 1 thread"]
    table = reports["float", "bst"].table_bytes
    verdicts = [
        (f"BST worst case <= {BST_WORST_NS:.0f} ns", bst["max"] <= BST_WORST_NS),
        (
            f"BST >= {SPEEDUP_MIN:.0f}x faster than the sequential median",
            seq["median"] >= SPEEDUP_MIN * max(bst["median"], 1e-9),
        ),
        (f"float tree tables <= {FLOAT_TABLE_MAX // KIB} KiB", table <= FLOAT_TABLE_MAX),
        (
            f"float tree tables >= {SHRINK_MIN:.0f}x smaller than the paper's",
            paper >= SHRINK_MIN * table,
        ),
    ]
    print("\ntargets (set for the tiltrotor partition):")
    for label, ok in verdicts:
        print(f"  {'PASS' if ok else 'FAIL'}  {label}")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
