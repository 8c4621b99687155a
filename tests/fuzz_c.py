"""Hostile inputs for the emitted C under AddressSanitizer and UBSan (``tests/c/fuzz_driver.c``).

The tests run it at a size that fits the suite; ``make fuzz`` runs it on 10^6 inputs per search:

    python tests/fuzz_c.py [--partition DIR] [-n N]

on the default configuration's partition (``DIR``, a ``tiltgen synth`` output) and on two
examples (the double integrator, with a search tree, and a projection small enough for the
active-set search in float), in double and in float where emit_c accepts float.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import scipy.optimize

from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP, FirmwareSpec, load_mpqp
from tiltgen.explicit.partition import Partition, load_partition
from tiltgen.explicit.solver import solve
from tiltgen.firmware.build import compile_executable, read_header
from tiltgen.firmware.codegen import CodegenError, EmitOptions, emit_c
from tiltgen.firmware.search_tree import default_nu

DRIVER = Path(__file__).parent / "c" / "fuzz_driver.c"
SANITIZE = (
    "-std=c99",
    "-O1",
    "-g",
    "-fsanitize=address,undefined,float-divide-by-zero,float-cast-overflow",
    "-fno-sanitize-recover=all",
    "-fno-omit-frame-pointer",
)


def facet_points(partition: Partition, per_region: int, seed: int):
    """Per region, ``per_region`` points on its facets: where a ray from its interior point in a
    random direction leaves it. Yields (region, point, the facet's unit normal)."""
    rng = np.random.default_rng(seed)
    for i in range(partition.n_regions):
        A, b = partition.region(i)
        centre = partition.interior_points[i]
        D = rng.normal(size=(per_region, centre.size))
        AD = A @ D.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(AD > 1e-12, (b - A @ centre)[:, None] / AD, np.inf)
        for k in np.flatnonzero(np.isfinite(t.min(axis=0))):
            yield i, centre + t[:, k].min() * D[k], A[np.argmin(t[:, k])]


def seed_points(partition: Partition, per_region: int, seed: int, vertices: int = 1000):
    """``per_region`` :func:`facet_points` per region and about ``vertices`` vertices of the
    regions (an LP's basic solution in a random direction, over regions drawn at random)."""
    rng = np.random.default_rng(seed)
    box = list(zip(partition.theta_lb, partition.theta_ub, strict=True))
    points = [x for _, x, _ in facet_points(partition, per_region, seed)]
    for i in rng.choice(partition.n_regions, min(partition.n_regions, vertices)):
        A, b = partition.region(i)
        direction = rng.normal(size=partition.theta_lb.size)
        vertex = scipy.optimize.linprog(direction, A_ub=A, b_ub=b, bounds=box, method="highs-ds")
        if vertex.status == 0:
            points.append(vertex.x)
    return np.clip(np.array(points), partition.theta_lb, partition.theta_ub)


def bounded(mpqp: MPQP, bound: float, gain: np.ndarray | None = None) -> MPQP:
    """``mpqp`` with a firmware spec: its first move (the example's ``meta["nu"]`` inputs) as
    the output, clamped to +-``bound``, and the fallback ``gain`` (where emit_c reads them)."""
    nu = mpqp.meta.get("nu", mpqp.nz)
    limit = np.full(nu, float(bound))
    return mpqp.replace(firmware=FirmwareSpec(nu, -limit, limit, gain, tag="fuzz"))


def write_seeds(path: Path, partition: Partition, mpqp: MPQP, points: np.ndarray) -> Path:
    """The driver's input file: box, input bounds (+-inf for none) and the seed points."""
    spec = mpqp.firmware
    nu = spec.nu if spec is not None else default_nu(partition, None)
    lo = spec.u_lb if spec is not None else np.full(nu, -np.inf)
    hi = spec.u_ub if spec is not None else np.full(nu, np.inf)
    parts = [partition.theta_lb, partition.theta_ub, lo, hi, points]
    np.concatenate([np.asarray(p, dtype=np.float64).ravel() for p in parts]).tofile(path)
    return path


def build(c_dir: Path, exe: Path, cc: str = "gcc") -> Path:
    """The driver compiled with the firmware of ``c_dir`` under the sanitizers."""
    sources = [DRIVER, *(c_dir / name for name in read_header(c_dir).sources)]
    return compile_executable(sources, c_dir, exe, cc=cc, cflags=SANITIZE)


def run(exe: Path, seeds: Path, n: int) -> tuple[dict[str, dict[str, int]], str]:
    """Run the driver on ``n`` inputs, split over one process per core (each its own random
    stream): the counts per search and the stderr (the sanitizers' and the driver's findings;
    empty when there are none)."""
    jobs = max(1, min(os.cpu_count() or 1, n // 10_000))
    procs = [
        subprocess.Popen(
            [str(exe), str(seeds), str(n // jobs + (k < n % jobs)), str(k)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for k in range(jobs)
    ]
    counts: dict[str, dict[str, int]] = {}
    findings = ""
    for proc in procs:
        out, err = proc.communicate()
        findings += err or (f"exit status {proc.returncode}\n" if proc.returncode else "")
        for line in out.splitlines():
            name, *fields = line.split()
            total = counts.setdefault(name, {})
            for key, value in zip(fields[::2], fields[1::2], strict=True):
                total[key] = total.get(key, 0) + int(value)
    return counts, findings


#: The emissions fuzzed per problem: each fast path, the sequential search beside the tree.
EXAMPLE_SEARCHES = ("activeset", "bst,sequential")


def examples_to_fuzz() -> dict[str, tuple[Partition, MPQP]]:
    """The two examples: the double integrator with its input bounds, the projection without."""
    di = bounded(examples.double_integrator(3), 1.0)
    hand = examples.hand_2d()
    return {
        "double_integrator_N3": (solve(di, progress=False), di),
        "hand_2d": (solve(hand, progress=False), hand),
    }


def fuzz_emission(
    out: Path, partition: Partition, mpqp: MPQP, options: EmitOptions, n: int
) -> tuple[dict[str, dict[str, int]], str] | None:
    """Emit into ``out``, build under the sanitizers and run ``n`` inputs (seeded with the
    partition's facet and vertex points): the counts and findings, or None if emit_c refuses
    the emission (float on an ill-conditioned problem)."""
    try:
        emit_c(partition, mpqp, out, options)
    except CodegenError as exc:
        print(f"  {options.real} {options.search}: not emitted ({exc})")
        return None
    seeds = write_seeds(out / "seeds.f64", partition, mpqp, seed_points(partition, 2, 0))
    return run(build(out, out / "fuzz"), seeds, n)


def main(argv: list[str] | None = None) -> int:
    """Fuzz every search in double and float; print the counts; 1 if anything was found."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--partition", type=Path, help="a tiltgen synth output directory")
    parser.add_argument("-n", type=int, default=1_000_000, help="inputs per search")
    args = parser.parse_args(argv)
    cases = {name: (*case, EXAMPLE_SEARCHES) for name, case in examples_to_fuzz().items()}
    if args.partition is not None:
        mpqp = load_mpqp(args.partition / "mpqp.npz")
        case = (load_partition(args.partition), mpqp, ("activeset,sequential",))
        cases[str(args.partition)] = case
    found = 0
    for label, (partition, mpqp, searches) in cases.items():
        print(f"{label}: {partition.n_regions} regions, {args.n} inputs per search")
        with tempfile.TemporaryDirectory(prefix="tiltgen_fuzz_") as tmp:
            for real in ("double", "float"):
                for search in searches:
                    out = Path(tmp) / f"{real}_{search.replace(',', '_')}"
                    options = EmitOptions(real=real, search=search)
                    result = fuzz_emission(out, partition, mpqp, options, args.n)
                    if result is None:
                        continue
                    counts, findings = result
                    for name, c in counts.items():
                        counted = ", ".join(f"{k} {v}" for k, v in c.items())
                        print(f"  {real} {search}, {name}: {counted}")
                    if findings:
                        print(findings, file=sys.stderr)
                        found += 1
    print("findings: none" if not found else f"findings in {found} runs (stderr)")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
