"""The emitted C firmware: same laws as the Python partition, documented statuses, the files a
firmware engineer takes (API header, example, Makefile, CMakeLists.txt) built and run, strict
compilers (host, OpenMP, Cortex-M7), cppcheck and its MISRA addon, sanitizers, determinism and
atomic output.

Tests needing a tool that is absent are skipped, unless CI=true, where they fail.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import fuzz_c
import numpy as np
import pytest
from click.testing import CliRunner
from test_search_tree import single_law_partition

import tiltgen.firmware.codegen as codegen
from tiltgen.cli import main
from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP, FirmwareSpec, MPQPError, save_mpqp
from tiltgen.explicit.partition import Partition, save_partition
from tiltgen.explicit.solver import solve
from tiltgen.firmware.build import CController, build_extension, read_header, section_sizes
from tiltgen.firmware.codegen import CodegenError, EmitOptions, emit_c
from tiltgen.firmware.search_tree import build_tree, compact_partition
from tiltgen.firmware.status import FirmwareStatus

SAMPLES = 10_000
NU = 2
DOUBLE_TOL = 1e-9  # relative to max(1, |u|)
STRICT = ("-std=c99", "-Wall", "-Wextra", "-Wshadow", "-Wconversion", "-Werror", "-pedantic", "-O2")
ARM = ("-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard")
OK, OUTSIDE, NONFINITE = FirmwareStatus.OK, FirmwareStatus.OUTSIDE, FirmwareStatus.NONFINITE
ALL = "bst,activeset,sequential"
# A fallback gain for the example (outside the partition u = K_f x, clamped): entries of both
# signs, so that the largest finite states make partial sums of opposite infinities.
FALLBACK = np.array([[2.0, -3.0, 0.5, 1.0], [-2.0, 3.0, 1.0, -2.5]])
# cppcheck does not read the compiler's float.h: the values of IEEE 754 arithmetic.
CPPCHECK_FLOAT = ("-DFLT_RADIX=2", "-DDBL_MANT_DIG=53", "-DFLT_MANT_DIG=24")
# The MISRA C:2012 rules the firmware deviates from (all advisory), and why.
MISRA_DEVIATIONS = {
    "2.5": "the header's macros (sizes, flags, the configuration hash) are for the caller",
    "5.9": "the opt-in sequential source repeats the fast path's static helpers, to stand alone",
    "8.7": "each search's evaluate function is API, though only <prefix>_evaluate calls it",
}


def require(tool: str) -> str:
    if shutil.which(tool) is None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"{tool} is not installed (required when CI=true)")
        pytest.skip(f"{tool} is not installed (set CI=true to make this a failure)")
    return tool


@pytest.fixture(scope="module")
def mpqp() -> MPQP:
    """The random example with input bounds +-1 (the problem's) and a fallback gain."""
    return fuzz_c.bounded(examples.random_system(4, 2, 3, seed=2, unstable=True), 1.0, FALLBACK)


@pytest.fixture(scope="module")
def partition(mpqp: MPQP) -> Partition:
    return solve(mpqp)


@pytest.fixture(scope="module")
def tree(partition: Partition):
    return build_tree(partition, nu=NU)


@pytest.fixture(scope="module")
def float_problem() -> tuple[MPQP, Partition]:
    """The double integrator (N = 3), input bounds +-1: conditioned for float in the tree and
    the sequential search (emit_c refuses float for its active-set search, and for the random
    example)."""
    mpqp = fuzz_c.bounded(examples.double_integrator(3), 1.0)
    return mpqp, solve(mpqp, progress=False)


@pytest.fixture(scope="module")
def emitted(partition, mpqp, tree, float_problem, tmp_path_factory) -> dict[str, Path]:
    """The example in double with all three searches and a fallback gain; the double
    integrator in float with the tree and the sequential search (the nearest region's law
    outside)."""
    out = {"double": tmp_path_factory.mktemp("double"), "float": tmp_path_factory.mktemp("float")}
    emit_c(partition, mpqp, out["double"], EmitOptions(search=ALL), tree=tree)
    options = EmitOptions(real="float", search="bst,sequential")
    emit_c(float_problem[1], float_problem[0], out["float"], options)
    return out


@pytest.fixture(scope="module")
def boxes(partition, float_problem) -> dict[str, Partition]:
    """The partition emitted in each real type."""
    return {"double": partition, "float": float_problem[1]}


@pytest.fixture(scope="module")
def samples(partition: Partition) -> dict[str, np.ndarray]:
    """Random box points and each point's largest violation of every region's rows."""
    rng = np.random.default_rng(7)
    thetas = rng.uniform(partition.theta_lb, partition.theta_ub, size=(SAMPLES, 4))
    viol = thetas @ partition.A.T - partition.b
    return {"theta": thetas, "worst": np.maximum.reduceat(viol, partition.row_offsets[:-1], 1)}


@pytest.mark.parametrize("search", ["bst", "activeset", "sequential"])
def test_c_matches_partition(partition, emitted, samples, search: str) -> None:
    """Double (float is tests/test_precision.py's)."""
    ctrl = CController.build(emitted["double"])
    thetas, worst = samples["theta"], samples["worst"]
    status, region, u = ctrl.evaluate_many(thetas, search)
    # laws[j, i] = first move of region i at thetas[j]
    laws = np.einsum("rij,nj->nri", partition.K[:, :NU], thetas) + partition.c[None, :, :NU]
    nearest = np.argmin(worst, axis=1)
    depth = -worst[np.arange(SAMPLES), nearest]  # > 0: inside region `nearest`
    inside, outside = depth > 1e-7, depth < -1e-7
    assert inside.sum() > SAMPLES // 2 and outside.sum() > 0
    scale = np.maximum(1.0, np.abs(laws[np.arange(SAMPLES), nearest]).max(axis=1))
    # Deep inside: that region's law and index (the tree knows laws, not regions).
    err = np.abs(u - laws[np.arange(SAMPLES), nearest]).max(axis=1) / scale
    assert np.all(status[inside] == OK)
    assert np.max(err[inside]) <= DOUBLE_TOL
    expected = nearest[inside] if search != "bst" else partition.n_regions
    np.testing.assert_array_equal(region[inside], expected)
    # Every hit: u is the law of a region containing the point within the tolerance.
    hit = status == OK
    err_all = np.abs(u[:, None, :] - laws).max(axis=2) / scale[:, None]
    assert np.all(np.min(np.where(worst <= 1e-8, err_all, np.inf), axis=1)[hit] <= DOUBLE_TOL)
    # Clearly outside (box points where the QP is infeasible): OUTSIDE, no region, the
    # fallback clamped to the bounds.
    assert np.all(status[outside] == OUTSIDE) and np.all(region[~hit] == partition.n_regions)
    np.testing.assert_allclose(u[outside], np.clip(thetas[outside] @ FALLBACK.T, -1, 1))


@pytest.mark.parametrize("real", ["double", "float"])
def test_outside_box_and_nonfinite_statuses(boxes, emitted, real: str) -> None:
    ctrl = CController.build(emitted[real])
    box = boxes[real]
    centre = 0.5 * (box.theta_lb + box.theta_ub)
    top = float(np.finfo(np.float64 if real == "double" else np.float32).max)
    for search in (None, *ctrl.info.searches):
        far = centre.copy()
        far[1] = 1e30
        status, region, u = ctrl.evaluate(far, search)
        assert status == OUTSIDE and region == box.n_regions
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)
        # The largest finite inputs: no inf - inf on the way, u finite and within the bounds.
        for huge in (np.full(centre.size, top), np.full(centre.size, -top), far * 1e8):
            status, _, u = ctrl.evaluate(huge, search)
            assert status == OUTSIDE and np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)
            if real == "double":  # K_f x is beyond the bounds: the bound of its sign
                np.testing.assert_array_equal(u, np.sign(FALLBACK @ (huge / np.abs(huge).max())))
        for bad in (np.nan, np.inf, -np.inf):
            x = centre.copy()
            x[-1] = bad
            assert ctrl.evaluate(x, search)[:2] == (NONFINITE, box.n_regions)
            assert not ctrl.evaluate(x, search).u.any()
        assert ctrl.evaluate(np.zeros(centre.size) * -1.0, search).status == OK  # -0.0: a point


def test_openmp_sequential_is_deterministic(emitted, samples, monkeypatch) -> None:
    # Three threads on this machine's two cores: uneven chunks; libgomp reads this on load.
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    serial = CController.build(emitted["double"])
    parallel = CController.build(emitted["double"], openmp=True)
    X = samples["theta"][:3000]
    expected, found = (c.evaluate_many(X, "sequential") for c in (serial, parallel))
    for a, b in zip(expected, found, strict=True):
        np.testing.assert_array_equal(a, b)


def test_status_enum_is_the_pythons(emitted) -> None:
    """The header's enum is rendered from FirmwareStatus, the one definition."""
    text = (emitted["double"] / "empc.h").read_text()
    body = re.search(r"typedef enum \{(.*?)\} empc_status;", text, re.DOTALL).group(1)
    found = dict(re.findall(r"EMPC_(\w+) = (-?\d+)", body))
    assert found == {s.name: str(int(s)) for s in FirmwareStatus}
    assert "struct" not in text  # no table layout (nor a build flag's) in the API


def test_default_emission_is_the_firmware(partition, mpqp, tmp_path) -> None:
    """Double, the active-set search, no sequential search: the files a firmware takes."""
    report = emit_c(partition, mpqp, tmp_path)
    assert (report.real, report.search, report.sequential_bytes) == ("double", "activeset", 0)
    names = {"empc.h", "empc_tables.h", "empc.c", "empc_data.c", "empc_example.c"}
    assert {p.name for p in report.files} == {*names, "Makefile", "CMakeLists.txt"}
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in report.files)
    header = (tmp_path / "empc.h").read_text()
    assert f'#define EMPC_CONFIG_HASH "{mpqp.firmware.tag}"' in header


def test_size_guards_stop_the_build(partition, mpqp, tmp_path) -> None:
    """The size assumptions are #error guards: tables edited past them do not compile."""
    cc = require("gcc")
    emit_c(partition, mpqp, tmp_path)
    tables = tmp_path / "empc_tables.h"
    text = tables.read_text()
    for macro, value in (("NC", "300"), ("N_WORDS", "0")):
        pattern = re.compile(rf"^#define EMPC_{macro} \d+", re.MULTILINE)
        edited = pattern.sub(f"#define EMPC_{macro} {value}", text, count=1)
        tables.write_text(edited)
        run = subprocess.run(
            [cc, *STRICT, "-c", str(tmp_path / "empc.c"), "-o", os.devnull],
            capture_output=True,
            text=True,
        )
        assert run.returncode != 0 and "#error" in run.stderr
    tables.write_text(text)


def test_reemission_is_byte_identical(partition, mpqp, tree, emitted, tmp_path) -> None:
    report = emit_c(partition, mpqp, tmp_path, EmitOptions(search=ALL), tree=tree)
    for path in report.files:
        assert path.read_bytes() == (emitted["double"] / path.name).read_bytes()
    assert f"tiltgen {codegen.tiltgen.__version__}" in (tmp_path / "empc.h").read_text()


def test_sequential_is_opt_in_and_leaves_the_fast_path_alone(partition, mpqp, tmp_path) -> None:
    """Algorithm 1 and its tables are files of their own: the fast path's sources are the same
    with or without them."""
    fast = emit_c(partition, mpqp, tmp_path / "fast")
    both = emit_c(partition, mpqp, tmp_path / "both", EmitOptions(search="activeset,sequential"))
    assert 0 < both.sequential_bytes == both.table_bytes - fast.table_bytes
    for name in ("empc.c", "empc_data.c"):
        assert (tmp_path / "fast" / name).read_bytes() == (tmp_path / "both" / name).read_bytes()
    assert read_header(tmp_path / "both").sources[2:] == (
        "empc_sequential.c",
        "empc_sequential_data.c",
    )
    ctrl = CController.build(tmp_path / "both")
    X = np.array([partition.interior_points[i] for i in range(0, partition.n_regions, 7)])
    for search in ("activeset", "sequential"):
        np.testing.assert_array_equal(
            ctrl.evaluate_many(X, search)[1], np.arange(0, partition.n_regions, 7)
        )


def test_failed_emission_leaves_no_output(partition: Partition, mpqp, tmp_path, monkeypatch):
    calls = []

    def failing_fsync(fd: int) -> None:
        calls.append(fd)
        if len(calls) == 2:
            raise OSError("disk full")

    monkeypatch.setattr(codegen.os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="disk full"):
        emit_c(partition, mpqp, tmp_path / "out")
    assert list((tmp_path / "out").iterdir()) == []


@pytest.mark.parametrize(
    ("options", "meta", "message"),
    [
        ({"real": "half"}, {}, "real must be"),
        ({"search": "kd"}, {}, "search must be"),
        ({"search": "bst,kd"}, {}, "search must be"),
        ({"search": ","}, {}, "search must be"),
        ({"search": "sequential"}, {}, "beside a fast path"),
        ({"prefix": "9lives"}, {}, "prefix must be a C identifier"),
        ({"prefix": "a-b"}, {}, "prefix must be a C identifier"),
    ],
)
def test_bad_input(partition, mpqp, tmp_path, options, meta, message: str) -> None:
    with pytest.raises(CodegenError, match=message):
        emit_c(partition, mpqp, tmp_path, EmitOptions(**options))
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"nu": 7}, "nu must be an integer in 1..6"),
        ({"u_lb": [0.0]}, "u_lb and u_ub must have 2 entries"),
        ({"u_lb": [2.0, 2.0]}, "must not exceed"),
        ({"u_ub": [np.inf, 1.0]}, "finite"),
        ({"fallback_gain": [[1.0]]}, "fallback_gain must be 2 x 4"),
    ],
)
def test_bad_firmware_spec(mpqp, spec, message: str) -> None:
    """The spec is checked where it is made, whatever emits it later."""
    fields = {**mpqp.firmware.to_json(), **spec}
    with pytest.raises(MPQPError, match=message):
        mpqp.replace(firmware=FirmwareSpec(**fields))


def test_empty_and_nan_partitions(partition: Partition, mpqp, tmp_path) -> None:
    empty = Partition(
        **{
            name: getattr(partition, name)[:0]
            for name in ("K", "c", "interior_points", "active_sets", "adjacency", "A", "b")
        },
        theta_lb=partition.theta_lb,
        theta_ub=partition.theta_ub,
        row_offsets=[0],
        active_set_offsets=[0],
        adjacency_offsets=[0],
    )
    with pytest.raises(CodegenError, match="no regions"):
        emit_c(empty, mpqp, tmp_path)
    K = np.array(partition.K)
    K[3, 0, 0] = np.nan
    fields = {name: getattr(partition, name) for name in codegen.Partition.__dataclass_fields__}
    with pytest.raises(CodegenError, match="NaN"):
        emit_c(Partition(**{**fields, "K": K}), mpqp, tmp_path)


def c_sources(c_dir: Path) -> list[Path]:
    """Every C source emitted into ``c_dir``, the example included."""
    return [c_dir / name for name in (*read_header(c_dir).sources, "empc_example.c")]


@pytest.mark.parametrize("cc", ["gcc", "clang"])
@pytest.mark.parametrize("openmp", [False, True])
@pytest.mark.parametrize("real", ["float", "double"])
def test_strict_compile(emitted, tmp_path, cc: str, openmp: bool, real: str) -> None:
    require(cc)
    flags = [*STRICT, *(["-fopenmp"] if openmp else [])]
    for src in c_sources(emitted[real]):
        out = tmp_path / f"{src.name}.o"
        run = subprocess.run([cc, *flags, "-c", str(src), "-o", str(out)], capture_output=True)
        assert run.returncode == 0 and not run.stderr, run.stderr.decode()


@pytest.mark.parametrize("real", ["float", "double"])
def test_cppcheck(emitted, real: str) -> None:
    """cppcheck finds nothing (serial and OpenMP); its MISRA C:2012 addon, where it runs, finds
    nothing but the recorded deviations in the firmware's sources."""
    cppcheck = require("cppcheck")
    base = [cppcheck, "--std=c99", *CPPCHECK_FLOAT, "--error-exitcode=1", "-q"]
    checks = "--enable=warning,style,performance,portability"
    for defines in ((), ("-D_OPENMP",)):
        run = subprocess.run([*base, checks, *defines, str(emitted[real])], capture_output=True)
        assert run.returncode == 0 and not run.stderr, run.stderr.decode()
    probe = subprocess.run([*base, "--addon=misra", os.devnull], capture_output=True, text=True)
    if probe.returncode != 0 or "addon" in probe.stderr.lower():
        require("cppcheck MISRA addon (python)")  # skip, or fail when CI=true
    sources = [str(emitted[real] / name) for name in read_header(emitted[real]).sources]
    suppress = [f"--suppress=misra-c2012-{rule}" for rule in MISRA_DEVIATIONS]
    run = subprocess.run([*base, "--addon=misra", *suppress, *sources], capture_output=True)
    assert run.returncode == 0 and not run.stderr, run.stderr.decode()


@pytest.mark.parametrize("real", ["float", "double"])
def test_example_builds_and_runs_with_make_and_cmake(emitted, tmp_path, real: str) -> None:
    """The emitted Makefile and CMakeLists.txt build the library and the example, whose status
    checks pass."""
    make, cmake = require("make"), require("cmake")
    work = tmp_path / "make"
    shutil.copytree(emitted[real], work)
    subprocess.run([make, "-C", str(work), "-s", "CFLAGS=" + " ".join(STRICT[1:])], check=True)
    run = subprocess.run([str(work / "empc_example")], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout
    assert [line.split()[:3] for line in run.stdout.splitlines()[1:]] == [
        ["inside", "status", "0,"],
        ["beyond", "status", "-1,"],
        ["nan", "status", "-2,"],
    ]
    build = tmp_path / "cmake"
    options = ["-DEMPC_OPENMP=ON"] if "sequential" in read_header(emitted[real]).searches else []
    subprocess.run([cmake, "-S", str(emitted[real]), "-B", str(build), *options], check=True)
    subprocess.run([cmake, "--build", str(build)], check=True, capture_output=True)
    again = subprocess.run([str(build / "empc_example")], capture_output=True, text=True)
    assert again.returncode == 0 and again.stdout == run.stdout


@pytest.mark.parametrize("real", ["float", "double"])
def test_cortex_m7_build(emitted, tmp_path, real: str) -> None:
    """The sources compile warning-free for a Cortex-M7, the tables land in flash, and the
    Makefile cross-builds the example (linked against newlib's stubs)."""
    cc = require("arm-none-eabi-gcc")
    objects = {}
    for src in c_sources(emitted[real]):
        objects[src.name] = tmp_path / f"{src.name}.o"
        cmd = [cc, *STRICT, *ARM, "-c", str(src), "-o", str(objects[src.name])]
        run = subprocess.run(cmd, capture_output=True, text=True)
        assert run.returncode == 0 and not run.stderr, run.stderr
    size = require("arm-none-eabi-size")
    code, data = (section_sizes(objects[name], size) for name in ("empc.c", "empc_data.c"))
    print(f"\nCortex-M7 {real}: .text {code['.text']} B, tables .rodata {data['.rodata']} B")
    # The tables are in flash; nothing is in RAM.
    assert code[".text"] > 0 and data[".rodata"] > 0
    assert data.get(".data", 0) == data.get(".bss", 0) == code.get(".data", 0) == 0
    work = tmp_path / "make"
    shutil.copytree(emitted[real], work)
    flags = " ".join((*STRICT[1:], *ARM))
    cross = [f"CC={cc}", f"CFLAGS={flags}", "LDFLAGS=--specs=nosys.specs"]
    subprocess.run([require("make"), "-C", str(work), "-s", *cross], check=True)
    elf = (work / "empc_example").read_bytes()
    assert elf[:4] == b"\x7fELF" and int.from_bytes(elf[18:20], "little") == 40  # EM_ARM


def test_single_law_firmware(tmp_path) -> None:
    """A partition without its mp-QP: the tree (and the sequential search) alone."""
    emit_c(single_law_partition(), None, tmp_path, EmitOptions(search="bst,sequential"))
    ctrl = CController.build(tmp_path)
    for search in (None, "sequential"):
        status, region, u = ctrl.evaluate(np.array([0.25]), search)
        assert status == OK and u == pytest.approx([-0.25])
        assert region == (0 if search else 1)  # the tree knows no region: NO_REGION = 1


@pytest.mark.parametrize("real", ["float", "double"])
def test_sanitized_hostile_inputs(emitted, boxes, float_problem, mpqp, tmp_path, real) -> None:
    """tests/fuzz_c.py at 10^5 inputs per search (make fuzz runs 10^6)."""
    require("gcc")
    try:
        exe = fuzz_c.build(emitted[real], tmp_path / "fuzz")
    except subprocess.CalledProcessError as exc:
        pytest.fail(f"sanitized build failed:\n{exc.stderr}")
    points = fuzz_c.seed_points(boxes[real], 2, seed=0)
    problem = mpqp if real == "double" else float_problem[0]
    seeds = fuzz_c.write_seeds(tmp_path / "seeds.f64", boxes[real], problem, points)
    counts, findings = fuzz_c.run(exe, seeds, 100_000)
    assert findings == ""
    assert set(counts) == {"evaluate", *read_header(emitted[real]).searches}
    for c in counts.values():
        assert c["failures"] == 0 and c["samples"] == 100_000
        assert min(c["inside"], c["outside"], c["nonfinite"]) > 0


@pytest.mark.parametrize("search", ["bst", "activeset"])
def test_single_fast_path(partition, mpqp, tree, emitted, samples, tmp_path, search: str) -> None:
    report = emit_c(partition, mpqp, tmp_path, EmitOptions(search=search), tree=tree)
    ctrl = CController.build(tmp_path)
    assert ctrl.info.searches == (search,)
    inside = -samples["worst"].min(axis=1) > 1e-7
    X = samples["theta"][inside][:500]
    status, _, u = ctrl.evaluate_many(X)
    assert np.all(status == OK)
    full = CController.build(emitted["double"])
    np.testing.assert_allclose(u, full.evaluate_many(X, search)[2], rtol=0, atol=1e-12)
    all_three = emit_c(partition, mpqp, tmp_path / "all", EmitOptions(search=ALL), tree=tree)
    assert report.table_bytes < all_three.table_bytes
    assert (report.tree_depth_max is None) == (search != "bst")
    assert (report.active_set_max_steps is None) == (search != "activeset")
    for other in {"bst", "activeset", "sequential"} - {search}:
        with pytest.raises(RuntimeError, match=f"without the {other}"):
            ctrl.evaluate(X[0], other)


def test_active_set_needs_the_partitions_mpqp(partition, tmp_path) -> None:
    other = examples.random_system(4, 2, 3, seed=3, unstable=True)
    with pytest.raises(CodegenError, match="not the one the partition was computed from"):
        emit_c(partition, other, tmp_path)
    with pytest.raises(CodegenError, match="needs the mp-QP"):
        emit_c(partition, None, tmp_path)
    assert not any(tmp_path.iterdir())


def test_extension_build_is_cached(emitted, tmp_path) -> None:
    first = build_extension(emitted["double"], build_dir=tmp_path)
    built = sorted(tmp_path.glob("*.so"))
    again = build_extension(emitted["double"], build_dir=tmp_path)
    assert sorted(tmp_path.glob("*.so")) == built and len(built) == 1
    assert again.__file__ == first.__file__


@pytest.mark.parametrize("real", ["float", "double"])
def test_numbers_round_trip(emitted, boxes, real: str) -> None:
    text = (emitted[real] / "empc_data.c").read_text()
    block = text.split("laws[EMPC_N_LAWS]")[1].split("};\n")[0].split("= {", 1)[1]
    literals = re.findall(r"-?\d[\d.e+-]*f?", block)
    values = np.array([float(v.rstrip("f")) for v in literals])
    expected = compact_partition(boxes[real], NU if real == "double" else 1).laws.ravel()
    if real == "float":
        expected = expected.astype(np.float32)
        values = values.astype(np.float32)
    np.testing.assert_array_equal(values, expected)


def test_emit_c_cli_stops_a_tree_over_budget_with_exit_2(tmp_path):
    """A tree too large to build is a clear error, not a hang, and writes nothing."""
    problem = examples.double_integrator(5)
    save_partition(solve(problem, progress=False), tmp_path / "synth")
    save_mpqp(problem, tmp_path / "synth" / "mpqp.npz")
    out = tmp_path / "c"
    args = ["emit-c", str(tmp_path / "synth"), "--out", str(out), "--search", "bst"]
    args += ["--real", "double"]
    result = CliRunner().invoke(main, [*args, "--tree-budget", "1"])
    assert result.exit_code == 2
    assert "no search tree within the budget" in result.output and not out.exists()
    assert CliRunner().invoke(main, args).exit_code == 0 and (out / "empc_data.c").exists()


def test_emit_c_cli_needs_the_mpqp_for_the_active_set(tmp_path):
    """Without DIR/mpqp.npz (every command checks the partition against it) a one-line exit 2."""
    save_partition(solve(examples.double_integrator(5), progress=False), tmp_path / "synth")
    out = tmp_path / "c"
    result = CliRunner().invoke(main, ["emit-c", str(tmp_path / "synth"), "--out", str(out)])
    assert result.exit_code == 2 and not out.exists()
    assert "mpqp.npz: missing" in result.output and len(result.output.strip().splitlines()) == 1
