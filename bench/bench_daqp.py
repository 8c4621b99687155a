"""Emitted C firmware against DAQP's C on the same QP: the fast path ``empc_evaluate`` beside
DAQP (Arnström, Bemporad & Axehill, IEEE TAC 2022) compiled from its C source with a static
workspace, as DAQP's code generator lays one out, and DAQP's library API for reference.

The partition is ``--partition DIR`` (or ``$TILTGEN_BENCH_PARTITION``; a directory written by
``tiltgen synth`` whose ``mpqp.npz`` is the QP), by default the classic example of
``bench_c``. At each state x DAQP solves the mp-QP's QP ``min 1/2 z'Hz + (F x)'z s.t.
G z <= w + S x``: pairs of rows ``g'z <= a + s'x``, ``-c g'z <= b - c s'x`` become one
two-sided row (DAQP's ``blower <= A z <= bupper``), rows on x alone (G row 0) stay in as DAQP
marks them (ignored by its solver, their bounds checked), no row is a simple bound. The static
workspace holds the LDP DAQP's set-up forms (M = A R^-1 with unit rows, R^-1) and the bounds'
affine map in x; each solve is a cold start. DAQP's C comes from the PyPI sdist
``daqp==0.11.0`` (``pip download`` at run time into a cache directory; the DAQP rows are
skipped if that fails). States are drawn uniformly from the box; timing is bench_c's: one
clock_gettime pair per evaluation (``bench/bench_daqp.c``, -O2), the fastest of 3 per state,
the slowest 1 % again up to 100 times. Iterations: DAQP's count, and the active-set search's
steps from a build with ``-DEMPC_COUNT_STEPS``. Flash: Cortex-M7 objects partially linked with
``--gc-sections`` from the solve function.

The worst case: both solvers are timed at *hard states* too, the worst state of the directory's
certificate (``tiltgen certify``) or, without one, the exact cells of most steps that a bounded
certification of the double model finds (a lower bound of the worst case: a verdict on it can
fail the issue's target, not pass it).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.bench_c import default_problem, draw_states
from tiltgen.explicit.mpqp import MPQP, load_mpqp
from tiltgen.explicit.partition import Partition, load_partition
from tiltgen.explicit.qp import ReferenceQP
from tiltgen.firmware.active_set import active_set_tables
from tiltgen.firmware.build import compile_executable, read_header, section_sizes
from tiltgen.firmware.certify import CERTIFICATE_FILE, CertifyOptions, certify, load_certificate
from tiltgen.firmware.codegen import EmitOptions, emit_c, render_template
from tiltgen.firmware.status import FirmwareStatus

HARNESS = Path(__file__).with_name("bench_daqp.c")
DAQP_VERSION = "0.11.0"
DAQP_INF = 1e30
DAQP_ZERO_TOL = 1e-11  # DAQP_DEFAULT_ZERO_TOL: a row of M below it (squared norm) is a zero row
DAQP_SOLVED = (1, 2)  # DAQP_EXIT_OPTIMAL, DAQP_EXIT_SOFT_OPTIMAL
DAQP_EXITS = {2: "soft optimal", 1: "optimal", -1: "infeasible", -2: "cycling", -4: "iter limit"}
PAIR_RTOL = 1e-12
ARM_FLAGS = ("-std=c99", "-O2", "-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard")
GC_FLAGS = ("-ffunction-sections", "-fdata-sections")
# DAQP's build for the static workspace: no per-constraint soft weights (its one switch for a
# leaner embedded build; the workspace layout is the same either way).
DAQP_GEN_DEFINES = ("-DDAQP_NO_SOFT_WEIGHTS",)
SPEEDUP_MIN = 1.5
NEAR_STATES = 10_000
ROUNDS = 3
GENERATED = "DAQP generated (static workspace)"
LIBRARY = "DAQP library (setup once)"
COUNTED_STATES = 2000
SOLVE_FUNCTIONS = {"empc": "empc_evaluate", "daqp": "daqp_bench_solve", "daqplib": "daqp_lib_solve"}
BOX_O2, NEAR_O2, BOX_NATIVE = "box, -O2", "near origin, -O2", "box, -O3 -march=native"
HARD_O2 = "hard states, -O2"
# Without a certificate, the hard states come from a bounded search of the double model's
# full-dimensional cells (about two minutes on the tiltrotor): the exact cells of most steps it
# finds bound the worst case from below.
DEEP_NODES = 60_000
DEEP_OPTIONS = CertifyOptions(margin=0.0, constant_roundoff=False, min_radius=1e-6)
DEEP_STATES = 50


@dataclass(frozen=True)
class TwoSided:
    """The mp-QP's rows as DAQP's ``blower <= A z <= bupper``, bounds affine in x:
    ``bupper = wu + Su x``, ``blower = wl + Sl x`` (``wl = -DAQP_INF``, ``Sl = 0`` if one-sided);
    ``zero`` marks the rows on x alone; ``pairs`` counts the pairs merged."""

    A: np.ndarray
    wu: np.ndarray
    Su: np.ndarray
    wl: np.ndarray
    Sl: np.ndarray
    zero: np.ndarray
    pairs: int


def two_sided(mpqp: MPQP) -> TwoSided:
    """Merge each pair ``g'z <= a + s'x``, ``-c g'z <= b + t'x`` with ``t = -c s`` (the same
    x-dependence: one constraint ``-b/c + s'x <= g'z <= a + s'x``, the form DAQP's mp-QP code
    takes, both bounds moving with one map) into a two-sided row; others stay one-sided."""
    G, w, S = mpqp.G, mpqp.w, mpqp.S
    norms = np.linalg.norm(G, axis=1)
    zero = norms == 0.0
    unit = G / np.where(zero, 1.0, norms)[:, None]
    partner = -np.ones(G.shape[0], dtype=int)
    for i in range(G.shape[0]):
        if zero[i] or partner[i] >= 0:
            continue
        for j in range(i + 1, G.shape[0]):
            if zero[j] or partner[j] >= 0:
                continue
            c = norms[j] / norms[i]
            same_row = np.abs(unit[i] + unit[j]).max() <= PAIR_RTOL
            scale = max(1.0, float(np.abs(S[i]).max()))
            if same_row and np.abs(S[j] + c * S[i]).max() <= PAIR_RTOL * c * scale:
                partner[i], partner[j] = j, i
                break
    keep = [i for i in range(G.shape[0]) if partner[i] < 0 or partner[i] > i]
    wl = np.full(len(keep), -DAQP_INF)
    Sl = np.zeros((len(keep), S.shape[1]))
    for k, i in enumerate(keep):
        j = partner[i]
        if j >= 0:
            c = norms[j] / norms[i]
            wl[k], Sl[k] = -w[j] / c, S[i]
    pairs = int(np.sum(partner >= 0)) // 2
    return TwoSided(G[keep], w[keep], S[keep], wl, Sl, zero[keep], pairs)


def literal(v: float) -> str:
    """The shortest decimal that reads back as the same double."""
    text = repr(float(v))
    return text if any(ch in text for ch in ".e") else text + ".0"


def table(values: np.ndarray) -> tuple[int, list[str]]:
    """A template table: its size and one line of literals per row."""
    values = np.atleast_2d(np.asarray(values, dtype=np.float64))
    lines = [", ".join(literal(v) for v in row) for row in values if row.size]
    return values.size, lines or ["0.0"]


def ldp_context(mpqp: MPQP, rows: TwoSided, nu: int) -> dict[str, object]:
    """The static workspace: the LDP of DAQP's set-up (``u = R z + R^-T f``, H = R'R) and the
    affine maps of its bounds and of z in x."""
    R = np.linalg.cholesky(mpqp.H).T
    Rinv = np.linalg.solve(R, np.eye(mpqp.nz))
    Rinv = np.triu(Rinv)
    M = rows.A @ Rinv
    sq = np.sum(M * M, axis=1)
    zero = sq < DAQP_ZERO_TOL
    scaling = np.where(zero, 1.0, 1.0 / np.sqrt(np.where(zero, 1.0, sq)))
    M = np.where(zero[:, None], M, M * scaling[:, None])
    HinvF = Rinv @ (Rinv.T @ mpqp.F)
    # d = (b + A H^-1 f) * scaling: the QP's bounds plus M v with v = R^-T f, f = F x.
    shift = rows.A @ HinvF
    Dth = scaling[:, None] * (rows.Su + shift)
    if np.abs((rows.Sl + shift) * scaling[:, None] - Dth)[rows.wl > -DAQP_INF].max(initial=0) > 0:
        raise AssertionError("two-sided rows must share their map in x")
    packed = np.concatenate([Rinv[i, i:] for i in range(mpqp.nz)])
    return {
        "n": mpqp.nz,
        "nth": mpqp.nth,
        "nu": nu,
        "m": rows.A.shape[0],
        "M": table(M),
        "Rinv": table(packed),
        "zero_row": [bool(z) for z in zero],
        "du": table(scaling * rows.wu),
        "dl": table(scaling * rows.wl),
        "Dth": table(Dth),
        "Zth": table(-HinvF[:nu]),
    }


def library_context(mpqp: MPQP, rows: TwoSided, nu: int) -> dict[str, object]:
    """The QP data for DAQP's library API."""
    return {
        "n": mpqp.nz,
        "nth": mpqp.nth,
        "nu": nu,
        "m": rows.A.shape[0],
        "H": table(mpqp.H),
        "A": table(rows.A),
        "F": table(mpqp.F),
        "wu": table(rows.wu),
        "Su": table(rows.Su),
        "wl": table(rows.wl),
        "Sl": table(rows.Sl),
    }


def daqp_source(cache: Path) -> Path | str:
    """DAQP's ``csrc`` from the PyPI sdist (downloaded once into ``cache``), or why not."""
    csrc = cache / f"daqp-{DAQP_VERSION}" / "csrc"
    if (csrc / "src" / "daqp.c").exists():
        return csrc
    cache.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--no-binary", "daqp"]
    cmd += [f"daqp=={DAQP_VERSION}", "-d", str(cache), "-q"]
    try:
        subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.SubprocessError) as exc:
        err = getattr(exc, "stderr", None) or str(exc)
        return f"pip download daqp=={DAQP_VERSION} failed: {err.strip().splitlines()[-1:]}"
    sdist = cache / f"daqp-{DAQP_VERSION}.tar.gz"
    if not sdist.exists():
        return f"pip download daqp=={DAQP_VERSION} left no {sdist.name}"
    with tarfile.open(sdist) as tar:
        members = [m for m in tar.getmembers() if m.name.startswith(f"daqp-{DAQP_VERSION}/csrc/")]
        tar.extractall(cache, members=members, filter="data")
    return csrc if (csrc / "src" / "daqp.c").exists() else f"{sdist.name} has no csrc/src"


def render(name: str, context: dict[str, object], out: Path) -> None:
    """``templates/bench/<name>.{c,h}.j2`` rendered into ``out``."""
    for ext in ("h", "c"):
        text = render_template(f"bench/{name}.{ext}.j2", context)
        (out / f"{name}.{ext}").write_text(text)


def daqp_sources(csrc: Path) -> list[Path]:
    return sorted((csrc / "src").glob("*.c"))


def run(exe: Path, states: Path, mode: str, reps: int, out: Path, nu: int) -> dict[str, object]:
    """Run the harness: timing (ns), and per state status, iterations and u."""
    line = subprocess.run(
        [str(exe), str(states), mode, str(reps), str(out)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    rec = np.dtype([("status", "<i4"), ("iterations", "<i4"), ("u", "<f8", (nu,))])
    data = np.fromfile(out, dtype=rec)
    keys = ("n", "median", "p99", "max", "overhead")
    return {**dict(zip(keys, map(float, line), strict=True)), "data": data}


def arm_image(
    sources: list[Path],
    includes: list[Path],
    root: str,
    work: Path,
    tag: str,
    defines: tuple[str, ...] = (),
):
    """Section sizes (text, rodata, data, bss) of ``sources`` compiled for a Cortex-M7 and
    partially linked from ``root`` with --gc-sections, and the symbols left undefined; a
    string if the toolchain is missing."""
    cc, ld = shutil.which("arm-none-eabi-gcc"), shutil.which("arm-none-eabi-ld")
    if cc is None or ld is None or shutil.which("arm-none-eabi-size") is None:
        return "arm-none-eabi-gcc not installed"
    objs = []
    flags = [*ARM_FLAGS, *GC_FLAGS, *(f"-I{d}" for d in includes)]
    for src in sources:
        obj = work / f"arm_{tag}_{src.stem}.o"
        subprocess.run([cc, *flags, *defines, "-c", str(src), "-o", str(obj)], check=True)
        objs.append(str(obj))
    image = work / f"arm_{tag}.o"
    subprocess.run([ld, "-r", "--gc-sections", "-u", root, "-o", str(image), *objs], check=True)
    sizes = {"text": 0, "rodata": 0, "data": 0, "bss": 0}
    for name, size in section_sizes(image).items():
        for kind in sizes:
            if name == f".{kind}" or name.startswith(f".{kind}."):
                sizes[kind] += size
    return sizes, library_calls(image)


def library_calls(image: Path) -> list[str]:
    """The undefined symbols that the kept sections of ``image`` refer to (a partial link
    keeps the symbols of the sections it dropped)."""
    nm, objdump = shutil.which("arm-none-eabi-nm"), shutil.which("arm-none-eabi-objdump")
    if nm is None or objdump is None:
        return ["?"]
    out = subprocess.run([nm, "-u", str(image)], check=True, capture_output=True, text=True)
    undefined = {line.split()[-1] for line in out.stdout.splitlines() if line.strip()}
    out = subprocess.run([objdump, "-r", str(image)], check=True, capture_output=True, text=True)
    used = {f[-1].split("+")[0] for f in map(str.split, out.stdout.splitlines()) if len(f) == 3}
    return sorted(undefined & used)


def main(argv: list[str] | None = None) -> None:
    """Emit, render, compile, then time every build in interleaved rounds; print the tables and
    the ratios of the issue."""
    parser = argparse.ArgumentParser(prog="bench_daqp", description=__doc__.splitlines()[0])
    parser.add_argument("--partition", default=os.environ.get("TILTGEN_BENCH_PARTITION"))
    parser.add_argument("-n", type=int, default=100_000, help="box states to time")
    parser.add_argument("--rounds", type=int, default=ROUNDS, help="interleaved timing rounds")
    parser.add_argument(
        "--daqp-cache",
        default=os.environ.get("TILTGEN_DAQP_CACHE")
        or str(Path(tempfile.gettempdir()) / f"tiltgen_daqp_{DAQP_VERSION}"),
        help="where DAQP's sdist is downloaded and unpacked (or $TILTGEN_DAQP_CACHE)",
    )
    parser.add_argument("--no-library", action="store_true", help="skip DAQP's library API")
    parser.add_argument(
        "--states",
        help="hard states (.npy, one per row) timed for both solvers beside the box (default: "
        "the worst state of DIR's certificate.npz, else the states of most steps that a "
        "search of --deep-nodes nodes finds)",
    )
    parser.add_argument(
        "--deep-nodes", type=int, default=DEEP_NODES, help="0: no search for hard states"
    )
    args = parser.parse_args([] if argv is None else argv)

    if args.partition:
        partition = load_partition(args.partition)
        mpqp = load_mpqp(Path(args.partition) / "mpqp.npz")
    else:
        partition, mpqp = default_problem()
    name = args.partition or "example random_4x2_N3_unstable"
    print(
        f"partition {name}: {partition.n_regions} regions, nth {mpqp.nth}, nz {mpqp.nz}, "
        f"{mpqp.nc} constraints"
    )
    X = draw_states(partition, args.n, None, seed=0)
    hard_states = find_hard_states(args.states, args.partition, mpqp, partition, args.deep_nodes)
    if hard_states is not None:
        print(f"hard states: {hard_states.origin}")
    load = os.getloadavg()

    with tempfile.TemporaryDirectory(prefix="tiltgen_bench_daqp_") as tmp:
        work = Path(tmp)
        c_dir = work / "empc"
        report = emit_c(partition, mpqp, c_dir, EmitOptions(real="double", search="activeset"))
        info = read_header(c_dir)
        nu = info.nu
        box, near = work / "box.f64", work / "near.f64"
        X.astype(np.float64).tofile(box)
        near_origin(partition, NEAR_STATES).tofile(near)
        hard = None
        if hard_states is not None:
            hard = work / "hard.f64"
            hard_states.X.tofile(hard)
        builds = {
            "ours": Build(
                [HARNESS, *(c_dir / s for s in info.sources)], c_dir, ("-DBENCH_EMPC",), "empc"
            )
        }
        flash: dict[str, object] = {
            "ours": arm_image(
                [c_dir / s for s in info.sources], [c_dir], "empc_evaluate", work, "ours"
            )
        }
        csrc = daqp_source(Path(args.daqp_cache))
        if isinstance(csrc, str):
            print(f"DAQP rows skipped: {csrc}")
        else:
            two = two_sided(mpqp)
            print(
                f"DAQP's QP: {two.A.shape[0]} rows ({two.pairs} two-sided from pairs, "
                f"{int(two.zero.sum())} on x alone), no simple bounds; DAQP {DAQP_VERSION} "
                f"sdist, static build with {' '.join(DAQP_GEN_DEFINES)}"
            )
            gen, dsrc = work / "daqp_gen", daqp_sources(csrc)
            gen.mkdir()
            render("daqp_workspace", ldp_context(mpqp, two, nu), gen)
            inc = (f"-I{csrc / 'include'}",)
            builds[GENERATED] = Build(
                [HARNESS, gen / "daqp_workspace.c", *dsrc],
                gen,
                ("-DBENCH_DAQP", *DAQP_GEN_DEFINES, *inc),
                "daqp",
            )
            flash["daqp"] = arm_image(
                [gen / "daqp_workspace.c", *dsrc],
                [gen, csrc / "include"],
                "daqp_bench_solve",
                work,
                "daqp",
                DAQP_GEN_DEFINES,
            )
            if not args.no_library:
                lib = work / "daqp_lib"
                lib.mkdir()
                render("daqp_library", library_context(mpqp, two, nu), lib)
                builds[LIBRARY] = Build(
                    [HARNESS, lib / "daqp_library.c", *dsrc],
                    lib,
                    ("-DBENCH_DAQPLIB", *inc),
                    "daqplib",
                )
        jobs = timing_jobs(builds, box, near, work, hard)
        best = time_rounds(jobs, args.rounds, nu)
        counts = {
            key: instructions(exe, states, mode, work, mpqp.nth) for key, exe, states, mode in jobs
        }
        steps = compile_executable(
            builds["ours"].sources,
            c_dir,
            work / "ours_count",
            cflags=("-std=c99", "-O2", "-DBENCH_EMPC", "-DEMPC_COUNT_STEPS"),
        )
        counted = run(steps, box, "empc", 0, work / "count.bin", nu)["data"]["iterations"]
        if hard is not None:
            best[("ours", HARD_O2)]["data"]["iterations"] = run(
                steps, hard, "empc", 0, work / "count_hard.bin", nu
            )["data"]["iterations"]
    rows = {label: best[(label, BOX_O2)] for label in builds}
    rows["ours"]["data"]["iterations"] = counted
    report_rows(rows, X, mpqp, load, os.getloadavg(), args.rounds)
    report_conditions(best, [label for label in builds if label != LIBRARY])
    report_instructions(counts)
    report_flash(flash, report.table_bytes)
    hard_rows = {label: best[(label, HARD_O2)] for label in builds if (label, HARD_O2) in best}
    if hard_rows:
        report_hard(hard_rows)
    certified = hard_states is not None and hard_states.certified
    verdicts(rows, flash, report.table_bytes, hard_rows.get("ours"), certified)


@dataclass(frozen=True)
class HardStates:
    """States timed beside the box: ``X`` (one per row), where they come from, and whether
    they are the worst state of a complete certificate of the firmware (else they bound its
    worst case from below)."""

    X: np.ndarray
    origin: str
    certified: bool


def find_hard_states(
    path: str | None, directory: str | None, mpqp: MPQP, partition: Partition, nodes: int
) -> HardStates | None:
    """The states of ``path`` (``.npy``); else the worst state of ``directory``'s certificate;
    else the :data:`DEEP_STATES` exact cells of most steps that a certification of the double
    model's full-dimensional cells finds within ``nodes`` nodes (None if ``nodes`` is 0)."""
    if path is not None:
        X = np.atleast_2d(np.load(path)).astype(np.float64)
        if X.ndim != 2 or X.shape[1] != mpqp.nth or not np.all(np.isfinite(X)):
            raise SystemExit(f"{path}: expected finite states of {mpqp.nth} entries, got {X.shape}")
        return HardStates(X, f"{len(X)} from {path}", False)
    cert_file = Path(directory) / CERTIFICATE_FILE if directory else None
    if cert_file is not None and cert_file.is_file():
        cert = load_certificate(cert_file, mpqp.content_hash(), partition.content_hash())
        return HardStates(
            np.atleast_2d(cert.worst_state).astype(np.float64),
            f"the worst state of {cert_file} ({cert.max_steps} steps, complete: {cert.complete})",
            cert.complete,
        )
    if nodes <= 0:
        return None
    options = dataclasses.replace(DEEP_OPTIONS, max_nodes=nodes)
    cert = certify(active_set_tables(mpqp, partition), options)
    deepest = cert.deepest_exact(DEEP_STATES)
    if deepest.size == 0:
        return None
    return HardStates(
        cert.points[deepest].astype(np.float64),
        f"the {deepest.size} exact cells of most steps ({cert.steps[deepest].min()}-"
        f"{cert.steps[deepest].max()}) of {cert.n_cells} that {cert.meta['nodes']} nodes of "
        f"the double model's full-dimensional cells give (complete: {cert.complete})",
        False,
    )


def report_hard(rows: dict[str, dict[str, object]]) -> None:
    """Each solver's time and iterations at the hard states."""
    print(
        f"\n{int(rows['ours']['n'])} hard states, -O2, ns per solve (fastest of 3, least of "
        "the rounds):"
    )
    for label, r in rows.items():
        it = r["data"]["iterations"]
        print(
            f"  {label:<34} median {r['median']:>8.1f}  max {r['max']:>8.1f}  "
            f"iterations max {it.max()}"
        )


@dataclass(frozen=True)
class Build:
    """A harness build: its sources, include directory, defines and the harness's mode."""

    sources: list[Path]
    include: Path
    defines: tuple[str, ...]
    mode: str


def timing_jobs(
    builds: dict[str, Build], box: Path, near: Path, work: Path, hard: Path | None = None
) -> list[tuple[tuple[str, str], Path, Path, str]]:
    """(key, executable, states, mode) for every build on the box at -O2 and, for all but the
    library, the issue's other conditions: near the origin at -O2, the box at -O3
    -march=native, and the ``hard`` states at -O2."""
    jobs = []
    for label, b in builds.items():
        tag = label.split()[0].lower() + str(len(jobs))
        o2 = compile_executable(
            b.sources, b.include, work / f"{tag}_o2", cflags=("-std=c99", "-O2", *b.defines)
        )
        jobs.append(((label, BOX_O2), o2, box, b.mode))
        if label == LIBRARY:
            continue
        native = compile_executable(
            b.sources,
            b.include,
            work / f"{tag}_native",
            cflags=("-std=c99", "-O3", "-march=native", *b.defines),
        )
        jobs.append(((label, NEAR_O2), o2, near, b.mode))
        jobs.append(((label, BOX_NATIVE), native, box, b.mode))
        if hard is not None:
            jobs.append(((label, HARD_O2), o2, hard, b.mode))
    return jobs


def time_rounds(
    jobs: list[tuple[tuple[str, str], Path, Path, str]], rounds: int, nu: int
) -> dict[tuple[str, str], dict[str, object]]:
    """Every job once per round, the rounds interleaved so that a busy spell of this shared
    machine falls on all solvers alike; each statistic is the least over the rounds, the
    answers those of the first round."""
    best: dict[tuple[str, str], dict[str, object]] = {}
    for _ in range(max(1, rounds)):
        for key, exe, states, mode in jobs:
            r = run(exe, states, mode, 3, exe.with_suffix(".bin"), nu)
            if key not in best:
                best[key] = r
                continue
            for stat in ("median", "p99", "max"):
                best[key][stat] = min(best[key][stat], r[stat])
    return best


def near_origin(partition, n: int) -> np.ndarray:
    """``n`` states uniform within 1 % of the box's half-widths around x = 0 (the reference,
    where a closed loop spends its time), clipped to the box."""
    half = 0.5 * (partition.theta_ub - partition.theta_lb)
    rng = np.random.default_rng(1)
    X = rng.uniform(-0.01 * half, 0.01 * half, (n, half.size))
    return np.clip(X, partition.theta_lb, partition.theta_ub).astype(np.float64)


def instructions(exe: Path, states: Path, mode: str, work: Path, nth: int) -> float | None:
    """Instructions per solve, the mean over the first :data:`COUNTED_STATES` of ``states``,
    counted by valgrind (callgrind, inside the solve function alone): unlike time, the same on
    a busy machine as on an idle one. None without valgrind."""
    if shutil.which("valgrind") is None:
        return None
    head = work / f"{states.stem}_counted.f64"
    head.write_bytes(states.read_bytes()[: COUNTED_STATES * 8 * nth])
    n = head.stat().st_size // (8 * nth)
    out = work / f"{exe.name}_{states.stem}.callgrind"
    subprocess.run(
        ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}",
         f"--toggle-collect={SOLVE_FUNCTIONS[mode]}", str(exe), str(head), mode, "0",
         str(work / "counted.bin")],
        check=True, capture_output=True,
    )  # fmt: skip
    for line in out.read_text().splitlines():
        if line.startswith("totals:") or line.startswith("summary:"):
            return int(line.split()[1]) / n
    return None


def report_instructions(counts: dict[tuple[str, str], float | None]) -> None:
    """Instructions per solve (valgrind), the machine-independent side of the timings."""
    if not counts or None in counts.values():
        print("\ninstructions per solve: valgrind not installed")
        return
    labels = list(dict.fromkeys(label for label, _ in counts))
    conditions = list(dict.fromkeys(cond for _, cond in counts))
    print(f"\ninstructions per solve (valgrind callgrind, mean over {COUNTED_STATES} states):")
    print(f"{'solver':<36}" + "".join(f"{c:>24}" for c in conditions))
    for label in labels:
        cells = (counts.get((label, c)) for c in conditions)
        print(f"{label:<36}" + "".join(f"{'-' if v is None else f'{v:.0f}':>24}" for v in cells))
    gen = {c: counts.get((GENERATED, c)) for c in conditions}
    for c in conditions:
        if gen[c] and counts.get(("ours", c)):
            print(f"  {c}: DAQP generated / ours = {gen[c] / counts[('ours', c)]:.2f}")


def report_conditions(best: dict[tuple[str, str], dict[str, object]], labels: list[str]) -> None:
    """The second table: median / p99 / max ns per solver and condition."""
    conditions = (NEAR_O2, BOX_NATIVE)
    print(f"\n{'solver':<36}" + "".join(f"{n:>28}" for n in conditions))
    for label in labels:
        cells = (best[(label, n)] for n in conditions)
        text = (f"{r['median']:.0f} / {r['p99']:.0f} / {r['max']:.0f}" for r in cells)
        print(f"{label:<36}" + "".join(f"{t:>28}" for t in text))
    print(f"(median / p99 / max ns; {NEAR_STATES} states near the origin)")


def report_rows(
    rows: dict[str, dict[str, object]], X: np.ndarray, mpqp: MPQP, load, load_after, rounds: int
) -> None:
    """The timing and iteration table, and the agreement of each DAQP path with ours (at the
    state of the largest difference, both against the reference solver)."""
    n = X.shape[0]
    print(
        f"\n{n} uniform box states, ns per solve (fastest of 3 per state, of up to 103 for the "
        f"slowest 1 %, timer overhead removed; each figure the least of {rounds} interleaved "
        f"rounds), -O2; load average {load[0]:.2f} before, {load_after[0]:.2f} after:"
    )
    print(f"{'solver':<36}{'median':>9}{'p99':>10}{'max':>10}{'iter med':>10}{'p99':>6}{'max':>6}")
    for label, r in rows.items():
        it = r["data"]["iterations"]
        print(
            f"{label:<36}{r['median']:>9.1f}{r['p99']:>10.1f}{r['max']:>10.1f}"
            f"{np.median(it):>10.0f}{np.percentile(it, 99):>6.0f}{it.max():>6d}"
        )
    print(
        "(iterations: ours are the active-set search's steps, a join or a drop each; DAQP's "
        "count its loop passes, the last one finding the optimum)"
    )
    ours = rows["ours"]["data"]
    ok = np.isin(ours["status"], (FirmwareStatus.OK, FirmwareStatus.CERTIFIED_OUTSIDE))
    names = {int(s): s.name for s in FirmwareStatus}
    statuses = ", ".join(
        f"{names.get(int(s), s)} {int(np.sum(ours['status'] == s))}"
        for s in np.unique(ours["status"])
    )
    print(f"ours: {statuses}")
    for label, r in rows.items():
        if label == "ours":
            continue
        data = r["data"]
        solved = np.isin(data["status"], DAQP_SOLVED)
        flags = ", ".join(
            f"{DAQP_EXITS.get(int(s), int(s))} {int(np.sum(data['status'] == s))}"
            for s in np.unique(data["status"])
        )
        both = ok & solved
        gap = np.where(both, np.abs(ours["u"] - data["u"]).max(axis=1), 0.0)
        print(
            f"{label}: {flags}; statuses agree (ours OK <=> DAQP solved) on "
            f"{int(np.sum(ok == solved))}/{ok.size}; max |u - u_DAQP| {gap.max():.2e} on the "
            f"{int(both.sum())} states both solve, > 1e-6 on {int(np.sum(gap > 1e-6))}"
        )
        if gap.max() > 1e-6:
            k = int(np.argmax(gap))
            x = X[k]
            ref = ReferenceQP(mpqp.H, mpqp.G).solve(mpqp.F @ x, mpqp.w + mpqp.S @ x)
            if ref is not None:
                nu = ours["u"].shape[1]
                err_ours = np.abs(ours["u"][k] - ref.z[:nu]).max()
                err_daqp = np.abs(data["u"][k] - ref.z[:nu]).max()
                print(
                    f"  at that state the reference solver (exact: {ref.exact}) differs from "
                    f"ours by {err_ours:.1e}, from DAQP by {err_daqp:.1e}"
                )


def report_flash(flash: dict[str, object], table_bytes: int) -> None:
    """Cortex-M7 sizes of both images."""
    print("\nCortex-M7 (arm-none-eabi-gcc " + " ".join(ARM_FLAGS[1:]) + ", --gc-sections):")
    for key, label in (("ours", "ours (empc_evaluate)"), ("daqp", "DAQP generated")):
        sizes = flash.get(key)
        if sizes is None:
            continue
        if isinstance(sizes, str):
            print(f"  {label}: {sizes}")
            continue
        s, undefined = sizes
        total = s["text"] + s["rodata"] + s["data"]
        print(
            f"  {label:<22} text {s['text']} B, rodata {s['rodata']} B, data {s['data']} B, "
            f"bss {s['bss']} B: flash {total} B, RAM {s['data'] + s['bss']} B (left to the "
            f"C library: {', '.join(undefined) or 'nothing'})"
        )
    print(f"  our region table: {table_bytes} B")


def _flash(sizes: object) -> int | None:
    if not isinstance(sizes, tuple):
        return None
    s = sizes[0]
    return s["text"] + s["rodata"] + s["data"]


def verdicts(
    rows: dict[str, dict[str, object]],
    flash: dict[str, object],
    table: int,
    hard: dict[str, object] | None = None,
    certified: bool = False,
) -> None:
    """The ratios of issue 16; the worst case is the slowest of ours over the box and the
    ``hard`` states (a certified worst case only if they are a complete certificate's worst
    state, else a lower bound of it)."""
    gen = rows.get(GENERATED)
    if gen is None:
        return
    ours = rows["ours"]
    speed = gen["median"] / max(ours["median"], 1e-9)
    ours_max = max(ours["max"], hard["max"] if hard else 0.0)
    worst = ours_max / max(0.5 * gen["max"], 1e-9)
    print("\nagainst DAQP's generated C (issue 16):")
    print(
        f"  {'PASS' if speed >= SPEEDUP_MIN else 'FAIL'}  median: DAQP {gen['median']:.1f} ns / "
        f"ours {ours['median']:.1f} ns = {speed:.2f}x (target >= {SPEEDUP_MIN}x)"
    )
    what = "worst sampled"
    if hard is not None:
        what = (
            "certified worst" if certified else "worst of sampled and hard states (a lower bound)"
        )
    # Without a certificate, states only bound the worst case from below: they can fail it.
    verdict = "FAIL" if worst > 1 else ("PASS" if certified else "OPEN")
    print(
        f"  {verdict}  {what}: ours {ours_max:.1f} ns vs half DAQP's sampled max "
        f"{0.5 * gen['max']:.1f} ns: ratio {worst:.2f} (target <= 1)"
    )
    ours_flash, daqp_flash = _flash(flash.get("ours")), _flash(flash.get("daqp"))
    if ours_flash is not None and daqp_flash is not None:
        budget = daqp_flash + table
        print(f"        flash: ours / DAQP generated = {ours_flash / daqp_flash:.2f}")
        print(
            f"  {'PASS' if ours_flash <= budget else 'FAIL'}  flash: ours {ours_flash} B vs "
            f"DAQP generated {daqp_flash} B + our region table {table} B = {budget} B: ratio "
            f"{ours_flash / budget:.2f} (target <= 1)"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
