"""Complexity certification of the active-set search: certification time and peak memory, the
certified maximum of steps against the most steps sampled states take in the instrumented C,
and the certified worst state's time against the slowest sampled state, timed side by side in
one run (``bench/bench_c.c``, -O2). An incomplete certificate bounds nothing from above, but
its cells are real: their most steps and that cell's state bound the worst case from below.

The partition is ``--partition DIR`` (or ``$TILTGEN_BENCH_PARTITION``, a ``tiltgen synth``
output), by default the 5-step double integrator solved on the spot; ``--max-nodes`` (or
``$TILTGEN_BENCH_CERTIFY_NODES``) bounds the certification's search; without it, a search that the
estimate of ``--probes`` random walks puts beyond 10 minutes is stopped after 10 minutes.
``--margin``, ``--model`` and ``--min-radius`` are
:class:`~tiltgen.firmware.certify.CertifyOptions`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.bench_c import _harness, draw_states, time_search
from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import load_mpqp
from tiltgen.explicit.partition import load_partition
from tiltgen.explicit.solver import solve
from tiltgen.firmware.active_set import active_set_tables
from tiltgen.firmware.build import CController
from tiltgen.firmware.certify import CertifyOptions, certify, estimate
from tiltgen.firmware.codegen import emit_c

# Seconds a certification may take here (the target for the tiltrotor); a search estimated
# (:func:`~tiltgen.firmware.certify.estimate`) to take longer stops there.
TIME_BUDGET = 600.0


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="bench_certify", description=__doc__.splitlines()[0])
    parser.add_argument("--partition", default=os.environ.get("TILTGEN_BENCH_PARTITION"))
    nodes = os.environ.get("TILTGEN_BENCH_CERTIFY_NODES")
    parser.add_argument("--max-nodes", type=int, default=int(nodes) if nodes else None)
    parser.add_argument("--margin", type=float, help="round-off margin (default: half AS_EPS)")
    parser.add_argument(
        "--model", action="store_true", help="constant decisions as double computes them"
    )
    parser.add_argument("--min-radius", type=float, default=0.0, help="full-dimensional cells")
    parser.add_argument("-n", type=int, default=1_000_000, help="sampled box states")
    parser.add_argument("--timed", type=int, default=100_000, help="of them, timed in C")
    parser.add_argument("--probes", type=int, default=200, help="random walks of the estimate")
    args = parser.parse_args([] if argv is None else argv)
    if args.partition:
        partition = load_partition(args.partition)
        mpqp = load_mpqp(Path(args.partition) / "mpqp.npz")
    else:
        mpqp = examples.double_integrator(5)
        partition = solve(mpqp, progress=False)
    tables = active_set_tables(mpqp, partition)
    name = args.partition or "example double_integrator_N5"
    print(f"partition {name}: {partition.n_regions} regions, nz {tables.nz}, nc {tables.nc}")

    options = CertifyOptions(
        margin=args.margin, constant_roundoff=not args.model, min_radius=args.min_radius
    )
    size = estimate(tables, options, probes=args.probes)
    print(
        f"estimate ({size.probes} walks): {size.nodes:.3g} nodes (standard error "
        f"{size.stderr:.2g}, up to {size.deepest} steps), {size.seconds:.3g} s at "
        f"{size.nodes_per_second:.0f} nodes/s"
    )
    limit = None
    if args.max_nodes is None and size.seconds > TIME_BUDGET:
        # A time budget, not the estimate's rate in nodes: a walk's nodes are not the search's.
        limit = TIME_BUDGET
        print(f"past the bench's {TIME_BUDGET:.0f} s: certifying within {TIME_BUDGET:.0f} s")
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.perf_counter()
    cert = certify(
        tables, dataclasses.replace(options, max_nodes=args.max_nodes, max_seconds=limit)
    )
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    meta = cert.meta
    print(
        f"certify: {seconds:.1f} s, peak RSS {peak / 1024:.0f} MiB (before {before / 1024:.0f}); "
        f"{cert.n_cells} cells ({int(cert.interior.sum())} exact), {meta['nodes']} nodes, "
        f"{meta['ldp']} LDPs, complete: {cert.complete} ({meta['open']} open, "
        f"{meta['singular']} singular joins); most steps in a cell {cert.max_steps}"
    )
    X = draw_states(partition, args.n, None, seed=0)
    with tempfile.TemporaryDirectory(prefix="tiltgen_bench_certify_") as tmp:
        work = Path(tmp)
        emit_c(partition, mpqp, work / "c")
        status, steps = CController.build(work / "c", count_steps=True).steps_many(X)
        worst = int(np.argmax(steps))
        codes, counts = np.unique(status, return_counts=True)
        tally = dict(zip(codes.tolist(), counts.tolist(), strict=True))
        print(
            f"instrumented C on {len(X)} box states: steps max {steps.max()}, median "
            f"{np.median(steps):.0f}; statuses {tally}"
        )
        if cert.complete:
            print(
                f"certified max {cert.max_steps} steps (at x = "
                f"{np.array2string(cert.worst_state)}), sampled max {steps.max()}: ratio "
                f"{cert.max_steps / max(steps.max(), 1):.2f}; states beyond the certificate: "
                f"{int(np.sum(steps > cert.max_steps))}"
            )
        deepest = cert.deepest_exact()
        if not cert.complete and deepest.size:
            print(
                f"no certified maximum (incomplete certificate); its exact cells bound it from "
                f"below: {cert.steps[deepest[0]]} steps (the sampled max {steps.max()})"
            )
        exe = _harness(work / "c", work / "bench", ("-std=c99", "-O2"))
        files = {"box": X[: args.timed], "most": X[worst]}
        if cert.complete:
            files["certified"] = cert.worst_state
        elif deepest.size:
            files["certified"] = cert.points[deepest[0]]
        ns = {}
        for label, states in files.items():
            np.atleast_2d(states).astype(np.float64).tofile(work / f"{label}.f64")
            ns[label] = time_search(exe, work / f"{label}.f64", "activeset", 1)
    slowest = max(ns["box"]["max"], 1e-9)
    print(
        f"C -O2, ns: {args.timed} sampled states median {ns['box']['median']:.0f}, max "
        f"{ns['box']['max']:.0f}; the sampled state of most steps {ns['most']['max']:.0f} "
        f"({ns['most']['max'] / slowest:.2f} of the slowest sampled)"
    )
    if "certified" in files:
        what = "the certified worst state" if cert.complete else "the deepest exact cell's state"
        print(
            f"{what}: {ns['certified']['max']:.0f} ns "
            f"({ns['certified']['max'] / slowest:.2f} of the slowest sampled)"
        )


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
