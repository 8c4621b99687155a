"""Our explicit mp-QP solver against PPOPT (geometric, graph, combinatorial_graph) on classic MPC
mp-QPs, side by side in one run.

PPOPT is installed into the running environment on first use (``pip install ppopt cvxopt``; it is
a benchmark-only dependency). Each PPOPT algorithm runs in a subprocess with a time limit so a
slow or hanging one cannot stall the benchmark. PPOPT's form ``min 1/2 x'Qx + theta'H'x s.t.
Ax <= b + F theta, A_t theta <= b_t`` maps one to one onto ours (Q = H, H = F, F = S).

Both sides are timed the same way, in one process each: a warm-up solve of a small problem first
(imports, lazy set-up, caches), then the solve alone, repeated while the runs so far took less
than ``REPEAT_BUDGET`` seconds (at most ``REPEATS`` runs), and the fastest run kept, so that a
busy second core does not decide a ratio. Where both sides take under ``REPEAT_BUDGET`` seconds,
both (ours and PPOPT's fastest algorithm) are timed a second time, minutes later, and each keeps
its faster time: this shared machine has slow phases of seconds, which would otherwise decide
the ratios of the smallest problems.

Where no PPOPT algorithm finds our region count, the fastest one's solution is refereed as ours
is (:func:`tiltgen.explicit.verify.check_samples`) and at our regions' interior points, where our
law is KKT-certified (:func:`probe`): holes too small for uniform samples, and wrong laws.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import NamedTuple

import numpy as np

from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP, load_mpqp, save_mpqp
from tiltgen.explicit.partition import Partition
from tiltgen.explicit.polytope import contains_matrix
from tiltgen.explicit.solver import solve
from tiltgen.explicit.verify import check_samples, verify

ALGORITHMS = ("geometric", "graph", "combinatorial_graph")
REPEATS = 20
REPEAT_BUDGET = 2.0  # seconds
PROOF_RATIO = 10.0  # a PPOPT run may take this many times our time, at least --timeout

WARM_UP = partial(examples.double_integrator, 3)
PROBLEMS: dict[str, Callable[[], MPQP]] = {
    "double_integrator_N5": lambda: examples.double_integrator(5),
    "double_integrator_N10": lambda: examples.double_integrator(10),
    "double_integrator_N20": lambda: examples.double_integrator(20),
    "random_3x1_N4": lambda: examples.random_system(3, 1, 4, seed=1),
    "random_4x2_N3_unstable": lambda: examples.random_system(4, 2, 3, seed=2, unstable=True),
    "masses_2_N4": lambda: examples.oscillating_masses(2, 4),
    "masses_3_N3": lambda: examples.oscillating_masses(3, 3),
}


def ensure_ppopt() -> bool:
    """Install PPOPT and cvxopt with pip if missing; whether PPOPT can be imported."""
    if importlib.util.find_spec("ppopt") is None or importlib.util.find_spec("cvxopt") is None:
        print("installing ppopt and cvxopt for the benchmark ...", flush=True)
        subprocess.run(
            [sys.executable, "-m", "pip", "install", "-q", "ppopt", "cvxopt"], check=False
        )
        importlib.invalidate_caches()
    return importlib.util.find_spec("ppopt") is not None


class PPOPTLaw(NamedTuple):
    """A PPOPT solution as the arrays :func:`tiltgen.explicit.verify.check_samples` referees:
    each critical region's ``E theta <= f`` with unit rows, and its law ``x = A theta + b``."""

    A: np.ndarray
    b: np.ndarray
    row_offsets: np.ndarray
    K: np.ndarray
    c: np.ndarray

    @classmethod
    def load(cls, path: Path) -> PPOPTLaw:
        with np.load(path) as data:
            return cls(**{name: data[name] for name in cls._fields})

    @classmethod
    def of(cls, solution: object, nz: int, nth: int) -> PPOPTLaw:
        regions = solution.critical_regions  # type: ignore[attr-defined]
        E = np.vstack([np.reshape(cr.E, (-1, nth)) for cr in regions] or [np.zeros((0, nth))])
        f = np.concatenate([np.ravel(cr.f) for cr in regions] or [np.zeros(0)])
        norms = np.linalg.norm(E, axis=1)
        norms[norms == 0.0] = 1.0  # a row without theta: 0 <= f stays as it is
        sizes = [np.reshape(cr.E, (-1, nth)).shape[0] for cr in regions]
        return cls(
            A=E / norms[:, None],
            b=f / norms,
            row_offsets=np.concatenate(([0], np.cumsum(sizes))).astype(np.int64),
            K=np.array([np.reshape(cr.A, (nz, nth)) for cr in regions]).reshape(-1, nz, nth),
            c=np.array([np.ravel(cr.b) for cr in regions]).reshape(-1, nz),
        )


def ppopt_child(mpqp_path: str, algorithm: str, law_path: str | None = None) -> None:
    """Subprocess entry: solve with one PPOPT algorithm, print regions and seconds as JSON; with
    ``law_path``, save the solution there as a :class:`PPOPTLaw` (for the checks, untimed)."""
    from ppopt.mp_solvers.solve_mpqp import mpqp_algorithm, solve_mpqp
    from ppopt.mpqp_program import MPQP_Program

    def program(p: MPQP) -> MPQP_Program:
        eye = np.eye(p.nth)
        return MPQP_Program(
            A=np.array(p.G),
            b=p.w.reshape(-1, 1),
            c=np.zeros((p.nz, 1)),
            H=np.array(p.F),
            Q=np.array(p.H),
            A_t=np.vstack([eye, -eye]),
            b_t=np.concatenate([p.theta_ub, -p.theta_lb]).reshape(-1, 1),
            F=np.array(p.S),
        )

    algo = getattr(mpqp_algorithm, algorithm)
    solve_mpqp(program(WARM_UP()), algo)
    p = load_mpqp(mpqp_path)
    solution, seconds = fastest(lambda: solve_mpqp(program(p), algo))
    if law_path:
        np.savez(law_path, **PPOPTLaw.of(solution, p.nz, p.nth)._asdict())
    print(json.dumps({"regions": len(solution.critical_regions), "seconds": seconds}))


def probe(law: PPOPTLaw, ours: Partition) -> dict:
    """Another solver's ``law`` at the interior points of our (verified) partition ``ours``,
    where our law is KKT-certified: points no region of ``law`` holds within 1e-6 (holes the
    size of our smallest regions, which uniform samples rarely meet), and points it holds within
    1e-9 with a law more than 1e-6 (relative) from ours."""
    points = ours.interior_points
    uncovered = ~contains_matrix(law.A, law.b, law.row_offsets, points, 1e-6).any(axis=0)
    inside = contains_matrix(law.A, law.b, law.row_offsets, points, 1e-9)
    wrong = 0
    for j in np.flatnonzero(inside.any(axis=0)):
        regions = np.flatnonzero(inside[:, j])
        theirs = law.K[regions] @ points[j] + law.c[regions]
        exact = ours.K[j] @ points[j] + ours.c[j]
        wrong += int(np.abs(theirs - exact).max() > 1e-6 * max(1.0, np.abs(exact).max()))
    return {"points": int(points.shape[0]), "uncovered": int(uncovered.sum()), "wrong": wrong}


def fastest(run: Callable[[], object]) -> tuple[object, float]:
    """``run()`` repeated while the runs so far took under ``REPEAT_BUDGET`` seconds (at most
    ``REPEATS`` times): the result of the fastest run and its seconds."""
    best, spent, runs = (None, np.inf), 0.0, 0
    while runs < REPEATS and spent < REPEAT_BUDGET:
        t0 = time.perf_counter()
        out = run()
        seconds = time.perf_counter() - t0
        spent, runs = spent + seconds, runs + 1
        if seconds < best[1]:
            best = (out, seconds)
    return best


def run_ppopt(
    mpqp_path: Path, algorithm: str, timeout: float, law_path: Path | None = None
) -> dict:
    """One PPOPT algorithm in a subprocess: regions and seconds, or a status on failure
    (``timeout``, or ``error`` with the seconds until it and the exception's last line); with
    ``law_path``, its solution saved there (:meth:`PPOPTLaw.load`)."""
    cmd = [sys.executable, "-m", "bench.bench_solver", "--ppopt-child", str(mpqp_path), algorithm]
    cmd += ["--ppopt-law", str(law_path)] if law_path else []
    t0 = time.perf_counter()
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {"status": f">{timeout:.0f}s"}
    lines = [line for line in out.stdout.splitlines() if line.startswith("{")]
    if out.returncode != 0 or not lines:
        reason = (out.stderr.strip().splitlines() or ["no output"])[-1]
        return {"status": "error", "after": time.perf_counter() - t0, "reason": reason}
    return {"status": "ok", **json.loads(lines[-1])}


def main(argv: list[str] | None = None) -> None:
    """Print the comparison table."""
    parser = argparse.ArgumentParser(prog="python -m bench.bench_solver", description=__doc__)
    parser.add_argument(
        "--timeout",
        type=float,
        default=120.0,
        help=f"least seconds per PPOPT run (each gets at least {PROOF_RATIO:g} x our time)",
    )
    parser.add_argument("--problems", nargs="*", default=list(PROBLEMS), choices=list(PROBLEMS))
    parser.add_argument("--verify-samples", type=int, default=5000)
    parser.add_argument(
        "--mpqp-file",
        action="append",
        default=[p for p in os.environ.get("TILTGEN_BENCH_MPQP", "").split(os.pathsep) if p],
        help="also an mp-QP file (repeatable; default: $TILTGEN_BENCH_MPQP, ':'-separated)",
    )
    parser.add_argument("--ppopt-child", nargs=2, metavar=("MPQP", "ALGO"), help=argparse.SUPPRESS)
    parser.add_argument("--ppopt-law", help=argparse.SUPPRESS)
    # Run from ``python -m bench`` (argv None), the command line belongs to the runner.
    args = parser.parse_args([] if argv is None and __name__ != "__main__" else argv)
    if args.ppopt_child:
        ppopt_child(*args.ppopt_child, args.ppopt_law)
        return
    have_ppopt = ensure_ppopt()
    head = f"{'problem':24} {'nz':>3} {'nth':>3} {'nc':>4} | {'ours':>6} {'s':>8} {'verify':>8}"
    head += "".join(f" | {a[:12]:>12} {'s':>8}" for a in ALGORITHMS) + " | ratio"
    print(head)
    print("-" * len(head))
    solve(WARM_UP(), progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        files = {Path(f).stem: partial(load_mpqp, f) for f in args.mpqp_file}
        for name, make in [(n, PROBLEMS[n]) for n in args.problems] + list(files.items()):
            p = make()
            path = Path(tmp) / f"{name}.npz"
            save_mpqp(p, path)
            part, ours = fastest(partial(solve, p, progress=False))
            report = verify(part, p, samples=args.verify_samples)
            laws = {algo: Path(tmp) / f"{name}-{algo}.npz" for algo in ALGORITHMS}
            # Long enough that a timeout proves the ratio.
            limit = max(args.timeout, PROOF_RATIO * ours)
            results = {
                algo: run_ppopt(path, algo, limit, laws[algo]) if have_ppopt else {"status": "n/a"}
                for algo in ALGORITHMS
            }
            same = {
                algo: res["seconds"]
                for algo, res in results.items()
                if res["status"] == "ok" and res["regions"] == part.n_regions
            }
            if same and max(ours, min(same.values())) < REPEAT_BUDGET:
                ours = min(ours, fastest(partial(solve, p, progress=False))[1])
                algo = min(same, key=same.__getitem__)
                again = run_ppopt(path, algo, limit)
                if again["status"] == "ok" and again["regions"] == part.n_regions:
                    results[algo]["seconds"] = same[algo] = min(same[algo], again["seconds"])
            row = f"{name:24} {p.nz:>3} {p.nth:>3} {p.nc:>4} | {part.n_regions:>6} {ours:>8.4f}"
            row += f" {'ok' if report.passed else 'FAIL':>4} {report.max_abs_error:.0e}"
            for res in results.values():
                if res["status"] == "ok":
                    row += f" | {res['regions']:>12} {res['seconds']:>8.4f}"
                else:
                    row += f" | {res['status']:>12} {'':>8}"
            if same:
                row += f" | {ours / min(same.values()):.3f}"
            elif all(r["status"].startswith(">") for r in results.values()):
                row += f" | <{ours / limit:.3f}"  # every algorithm timed out
            else:
                row += " |   -"
            print(row, flush=True)
            solved = {a: r for a, r in results.items() if r["status"] == "ok"}
            if solved and not same:
                algo = min(solved, key=lambda a: solved[a]["seconds"])
                checks = ppopt_checks(PPOPTLaw.load(laws[algo]), p, part, args.verify_samples)
                print(
                    f"  {name}: PPOPT's fastest, {algo} ({solved[algo]['regions']} regions), "
                    f"ratio {ours / solved[algo]['seconds']:.3f}; {checks}",
                    flush=True,
                )
    print(
        "ratio: our seconds / fastest PPOPT algorithm with the same region count (each the "
        f"fastest of up to {REPEATS} runs within {REPEAT_BUDGET:g} s, after a warm-up solve; "
        f"under {REPEAT_BUDGET:g} s on both sides, the faster of two such timings minutes apart); "
        "where none has our count, the fastest, checked as ours is and at our regions' interior "
        "points"
    )


def ppopt_checks(law: PPOPTLaw, p: MPQP, ours: Partition, samples: int) -> str:
    """PPOPT's solution refereed as ours is (``samples`` samples) and at our regions' interior
    points (:func:`probe`)."""
    check = check_samples(law, p, samples)
    at = probe(law, ours)
    return (
        f"its verify {'ok' if check.passed else 'FAIL'} ({check.holes} holes, "
        f"{check.overlaps_with_different_laws} wrong), at our {at['points']} regions' interior "
        f"points {at['uncovered']} uncovered, {at['wrong']} wrong"
    )


if __name__ == "__main__":
    main()
