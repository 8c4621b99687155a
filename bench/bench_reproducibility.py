"""The same configuration gives the same controller whatever the BLAS: ``tiltgen mpqp`` under the
default OpenBLAS kernel and under other kernels the installed numpy supports, side by side.

Each kernel runs in its own process (``OPENBLAS_CORETYPE`` is read when OpenBLAS loads, so it is
set for that child process alone, never in the tests or CI). A kernel this CPU cannot execute
(e.g. SkylakeX without AVX-512) dies with an illegal instruction and is reported as skipped.
Every array of the mp-QP is compared with the default kernel's: max |a - b| / max |a|, target
1e-9. With ``--synth`` each kernel also solves its mp-QP; the region counts are printed (slivers
may differ between machines; see the README on what is reproducible) and each partition's laws
are compared with the default kernel's at seeded states of the box.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from tiltgen.explicit.mpqp import ARRAY_FIELDS, load_mpqp
from tiltgen.explicit.partition import Partition, load_partition

KERNELS = ("Haswell", "Zen", "Prescott", "SkylakeX")
TARGET = 1e-9


def _tiltgen(args: list[str], kernel: str | None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop("OPENBLAS_CORETYPE", None)
    if kernel is not None:
        env["OPENBLAS_CORETYPE"] = kernel
    cmd = [sys.executable, "-m", "tiltgen.cli", *args]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)


def relative_differences(a_path: Path, b_path: Path) -> dict[str, float]:
    """max |a - b| / max |a| for every array of two mp-QP files."""
    a, b = load_mpqp(a_path), load_mpqp(b_path)
    out = {}
    for name in ARRAY_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if x.shape != y.shape:
            out[name] = float("inf")
            continue
        scale = float(np.abs(x).max(initial=0.0)) or 1.0
        out[name] = float(np.abs(x - y).max(initial=0.0)) / scale
    return out


def law_agreement(a: Partition, b: Partition, samples: int = 10_000, seed: int = 0) -> str:
    """Where two partitions of (nearly) the same mp-QP answer: the laws of both at seeded uniform
    states of the box, max |z_a - z_b| / max |z_a|, and the states only one of them covers."""
    rng = np.random.default_rng(seed)
    worst, one_sided, both = 0.0, 0, 0
    scale = 0.0
    for theta in rng.uniform(a.theta_lb, a.theta_ub, size=(samples, a.theta_lb.size)):
        za, zb = a.evaluate(theta), b.evaluate(theta)
        if (za is None) != (zb is None):
            one_sided += 1
        elif za is not None:
            both += 1
            scale = max(scale, float(np.abs(za).max()))
            worst = max(worst, float(np.abs(za - zb).max()))
    return (
        f"{a.n_regions} vs {b.n_regions} regions; at {both} of {samples} states both answer, "
        f"laws agree to {worst / max(scale, 1e-300):.1e} relative; {one_sided} answered by one only"
    )


def main(argv: list[str] | None = None) -> None:
    """Print one row per kernel: the largest relative difference of each mp-QP array."""
    parser = argparse.ArgumentParser(prog="bench_reproducibility", description=__doc__)
    parser.add_argument("--preset", default="default")
    parser.add_argument("--synth", action="store_true", help="also solve under each kernel")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        runs: dict[str, Path] = {}
        for kernel in (None, *KERNELS):
            name = kernel or "default"
            out = work / f"{name}.npz"
            result = _tiltgen(["mpqp", "--preset", args.preset, "--out", str(out)], kernel)
            if result.returncode != 0:
                reason = result.stderr.strip().splitlines()[-1:] or [f"exit {result.returncode}"]
                print(f"{name:>10}: skipped ({reason[0][:80]})")
                continue
            runs[name] = out
        worst = 0.0
        header = " ".join(f"{n:>9}" for n in ARRAY_FIELDS)
        print(f"{'kernel':>10}  {header}   (max |a - b| / max |a| against the default kernel)")
        for name, path in runs.items():
            if name == "default":
                continue
            diffs = relative_differences(runs["default"], path)
            worst = max(worst, *diffs.values())
            print(f"{name:>10}  " + " ".join(f"{diffs[n]:9.1e}" for n in ARRAY_FIELDS))
        others = len(runs) - 1
        verdict = "PASS" if others >= 2 and worst <= TARGET else "FAIL"
        print(
            f"mp-QP across {others} other kernels: worst {worst:.1e} (target {TARGET:g}): {verdict}"
        )
        if args.synth:
            parts = {}
            for name, path in runs.items():
                out = work / f"synth-{name}"
                kernel = None if name == "default" else name
                result = _tiltgen(["synth", "--mpqp", str(path), "--out", str(out)], kernel)
                print(f"{name:>10}: {result.stdout.strip() or result.stderr.strip()}")
                if result.returncode == 0:
                    parts[name] = load_partition(out)
            if "default" in parts:
                for name, part in parts.items():
                    if name != "default":
                        print(f"{name:>10}: {law_agreement(parts['default'], part)}")


if __name__ == "__main__":
    main()
