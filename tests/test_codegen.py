"""The emitted C firmware: same laws as the Python partition, documented statuses, strict
compilers (host, OpenMP, Cortex-M7), sanitizers, determinism and atomic output.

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
from tiltgen.explicit.mpqp import MPQP
from tiltgen.explicit.partition import Partition, save_partition
from tiltgen.explicit.solver import solve
from tiltgen.firmware.build import CController, build_extension, section_sizes
from tiltgen.firmware.codegen import CodegenError, emit_c
from tiltgen.firmware.search_tree import build_tree, compact_partition

SAMPLES = 10_000
NU = 2
DOUBLE_TOL = 1e-9  # relative to max(1, |u|)
STRICT = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2")
ARM = ("-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard")


def require(tool: str) -> str:
    if shutil.which(tool) is None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"{tool} is not installed (required when CI=true)")
        pytest.skip(f"{tool} is not installed (set CI=true to make this a failure)")
    return tool


@pytest.fixture(scope="module")
def mpqp() -> MPQP:
    return examples.random_system(4, 2, 3, seed=2, unstable=True)


@pytest.fixture(scope="module")
def partition(mpqp: MPQP) -> Partition:
    return solve(mpqp)


@pytest.fixture(scope="module")
def tree(partition: Partition):
    return build_tree(partition, nu=NU)


ALL = "bst,activeset,sequential"
# A fallback gain for the example (outside the partition u = K_f x, clamped): entries of both
# signs, so that the largest finite states make partial sums of opposite infinities.
FALLBACK = np.array([[2.0, -3.0, 0.5, 1.0], [-2.0, 3.0, 1.0, -2.5]])


@pytest.fixture(scope="module")
def float_problem() -> tuple[MPQP, Partition]:
    """The double integrator (N = 3): conditioned for float (random_4x2 is not)."""
    mpqp = examples.double_integrator(3)
    return mpqp, solve(mpqp, progress=False)


FLOAT_SEARCH = "bst,sequential"  # emit_c refuses its active-set search in float


@pytest.fixture(scope="module")
def emitted(partition, mpqp, tree, float_problem, tmp_path_factory) -> dict[str, Path]:
    """The example in double, all three searches and a fallback gain, and the double integrator
    in float (the nearest region's law outside), input bounds +-1 (the problems')."""
    out = {"double": tmp_path_factory.mktemp("double"), "float": tmp_path_factory.mktemp("float")}
    emit_c(
        partition,
        out["double"],
        nu=NU,
        u_bounds=([-1, -1], [1, 1]),
        tree=tree,
        search=ALL,
        mpqp=mpqp,
        fallback_gain=FALLBACK,
    )
    bounds = ([-1], [1])
    emit_c(float_problem[1], out["float"], real="float", search=FLOAT_SEARCH, nu=1, u_bounds=bounds)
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
    status, u = ctrl.evaluate_many(thetas, search)
    # laws[j, i] = first move of region i at thetas[j]
    laws = np.einsum("rij,nj->nri", partition.K[:, :NU], thetas) + partition.c[None, :, :NU]
    nearest = np.argmin(worst, axis=1)
    depth = -worst[np.arange(SAMPLES), nearest]  # > 0: inside region `nearest`
    inside, outside = depth > 1e-7, depth < -1e-7
    assert inside.sum() > SAMPLES // 2 and outside.sum() > 0
    scale = np.maximum(1.0, np.abs(laws[np.arange(SAMPLES), nearest]).max(axis=1))
    # Deep inside: that region's law (and for the sequential search that region's index).
    err = np.abs(u - laws[np.arange(SAMPLES), nearest]).max(axis=1) / scale
    assert np.all(status[inside] >= 0)
    assert np.max(err[inside]) <= DOUBLE_TOL
    if search != "bst":  # region indices
        np.testing.assert_array_equal(status[inside], nearest[inside])
    # Every hit: u is the law of a region containing the point within the tolerance.
    hit = status >= 0
    err_all = np.abs(u[:, None, :] - laws).max(axis=2) / scale[:, None]
    assert np.all(np.min(np.where(worst <= 1e-8, err_all, np.inf), axis=1)[hit] <= DOUBLE_TOL)
    # Clearly outside (box points where the QP is infeasible): OUTSIDE, clamped fallback.
    assert np.all(status[outside] == -1)
    assert np.all(np.abs(u[outside]) <= 1.0)


@pytest.mark.parametrize("real", ["double", "float"])
def test_outside_box_and_nonfinite_statuses(boxes, emitted, real: str) -> None:
    ctrl = CController.build(emitted[real])
    box = boxes[real]
    centre = 0.5 * (box.theta_lb + box.theta_ub)
    top = float(np.finfo(np.float64 if real == "double" else np.float32).max)
    for search in (None, *ctrl.info.searches):

        def evaluate(x: np.ndarray, search: str | None = search) -> tuple[int, np.ndarray]:
            return ctrl.evaluate(x, search)

        far = centre.copy()
        far[1] = 1e30
        status, u = evaluate(far)
        assert status == -1 and np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)
        # The largest finite inputs: no inf - inf on the way, u finite and within the bounds.
        for huge in (np.full(centre.size, top), np.full(centre.size, -top), far * 1e8):
            status, u = evaluate(huge)
            assert status == -1 and np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)
            if real == "double":  # K_f x is beyond the bounds: the bound of its sign
                np.testing.assert_array_equal(u, np.sign(FALLBACK @ (huge / np.abs(huge).max())))
        for bad in (np.nan, np.inf, -np.inf):
            x = centre.copy()
            x[-1] = bad
            assert evaluate(x) == (-2, pytest.approx(np.zeros(u.size)))
        status, _ = evaluate(np.zeros(centre.size) * -1.0)  # -0.0 is an ordinary point
        assert status >= 0


def test_openmp_sequential_is_deterministic(emitted, samples, monkeypatch) -> None:
    # Three threads on this machine's two cores: uneven chunks; libgomp reads this on load.
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    serial = CController.build(emitted["double"])
    parallel = CController.build(emitted["double"], openmp=True)
    X = samples["theta"][:3000]
    s1, u1 = serial.evaluate_many(X, "sequential")
    s2, u2 = parallel.evaluate_many(X, "sequential")
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(u1, u2)


def test_reemission_is_byte_identical(partition, mpqp, tree, emitted, tmp_path) -> None:
    bounds = ([-1, -1], [1, 1])
    kwargs = {"u_bounds": bounds, "tree": tree, "search": ALL, "fallback_gain": FALLBACK}
    emit_c(partition, tmp_path, nu=NU, mpqp=mpqp, **kwargs)
    for name in ("empc.h", "empc.c", "empc_data.c"):
        assert (tmp_path / name).read_bytes() == (emitted["double"] / name).read_bytes()
    text = (tmp_path / "empc.h").read_text()
    assert f"tiltgen {codegen.tiltgen.__version__}" in text
    assert f"configuration hash: {partition.meta['mpqp_hash']}" in text


def test_failed_emission_leaves_no_output(partition: Partition, tree, tmp_path, monkeypatch):
    calls = []

    def failing_fsync(fd: int) -> None:
        calls.append(fd)
        if len(calls) == 2:
            raise OSError("disk full")

    monkeypatch.setattr(codegen.os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="disk full"):
        emit_c(partition, tmp_path / "out", nu=NU, tree=tree, search="bst")
    assert list((tmp_path / "out").iterdir()) == []


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"real": "half"}, "real must be"),
        ({"search": "kd"}, "search must be"),
        ({"search": "bst,kd"}, "search must be"),
        ({"search": ","}, "search must be"),
        ({"search": "activeset"}, "needs the mp-QP"),
        ({"prefix": "9lives"}, "prefix must be a C identifier"),
        ({"prefix": "a-b"}, "prefix must be a C identifier"),
        ({"nu": 7}, "nu must be"),
        ({"u_bounds": ([0.0], [1.0])}, "u bounds must have"),
    ],
)
def test_bad_input(partition: Partition, tmp_path, kwargs, message: str) -> None:
    with pytest.raises(CodegenError, match=message):
        emit_c(partition, tmp_path, **kwargs)
    assert not any(tmp_path.iterdir())


def test_empty_and_nan_partitions(partition: Partition, tmp_path) -> None:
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
        emit_c(empty, tmp_path)
    K = np.array(partition.K)
    K[3, 0, 0] = np.nan
    fields = {name: getattr(partition, name) for name in codegen.Partition.__dataclass_fields__}
    with pytest.raises(CodegenError, match="NaN"):
        emit_c(Partition(**{**fields, "K": K}), tmp_path)


@pytest.mark.parametrize("cc", ["gcc", "clang"])
@pytest.mark.parametrize("openmp", [False, True])
@pytest.mark.parametrize("real", ["float", "double"])
def test_strict_compile(emitted, tmp_path, cc: str, openmp: bool, real: str) -> None:
    require(cc)
    flags = [*STRICT, *(["-fopenmp"] if openmp else [])]
    for src in ("empc.c", "empc_data.c"):
        subprocess.run(
            [cc, *flags, "-c", str(emitted[real] / src), "-o", str(tmp_path / f"{src}.o")],
            check=True,
        )


@pytest.mark.parametrize("real", ["float", "double"])
def test_cortex_m7_compile(emitted, tmp_path, real: str) -> None:
    cc = require("arm-none-eabi-gcc")
    objects = []
    for src in ("empc.c", "empc_data.c"):
        objects.append(str(tmp_path / f"{src}.o"))
        subprocess.run(
            [cc, *STRICT, *ARM, "-c", str(emitted[real] / src), "-o", objects[-1]], check=True
        )
    size = require("arm-none-eabi-size")
    code, data = (section_sizes(obj, size) for obj in objects)
    print(
        f"\nCortex-M7 {real}: empc.c .text {code['.text']} B, "
        f"empc_data.c .rodata {data['.rodata']} B"
    )
    # The tables are in flash; nothing is in RAM.
    assert code[".text"] > 0 and data[".rodata"] > 0
    assert data.get(".data", 0) == data.get(".bss", 0) == code.get(".data", 0) == 0


def test_single_law_firmware(tmp_path) -> None:
    emit_c(single_law_partition(), tmp_path, search="bst,sequential")
    for src in ("empc.c", "empc_data.c"):
        cmd = [require("gcc"), *STRICT, "-c", str(tmp_path / src), "-o", "/dev/null"]
        subprocess.run(cmd, check=True)
    ctrl = CController.build(tmp_path)
    assert ctrl.evaluate(np.array([0.25])) == (0, pytest.approx([-0.25]))
    assert ctrl.evaluate(np.array([0.25]), "sequential") == (0, pytest.approx([-0.25]))


@pytest.mark.parametrize("real", ["float", "double"])
def test_sanitized_hostile_inputs(emitted, boxes, tmp_path, real: str) -> None:
    """tests/fuzz_c.py at 10^5 inputs per search (make fuzz runs 10^6)."""
    require("gcc")
    try:
        exe = fuzz_c.build(emitted[real], tmp_path / "fuzz")
    except subprocess.CalledProcessError as exc:
        pytest.fail(f"sanitized build failed:\n{exc.stderr}")
    points = fuzz_c.seed_points(boxes[real], 2, seed=0)
    nu = CController.build(emitted[real]).info.nu
    seeds = fuzz_c.write_seeds(tmp_path / "seeds", boxes[real], nu, ([-1] * nu, [1] * nu), points)
    counts, findings = fuzz_c.run(exe, seeds, 100_000)
    assert findings == ""
    assert set(counts) == {"evaluate", *CController.build(emitted[real]).info.searches}
    for c in counts.values():
        assert c["failures"] == 0 and c["samples"] == 100_000
        assert min(c["inside"], c["outside"], c["nonfinite"]) > 0


@pytest.mark.parametrize("search", ["bst", "activeset", "sequential"])
def test_single_search_firmware(
    partition, mpqp, tree, emitted, samples, tmp_path, search: str
) -> None:
    kwargs = {"real": "double", "nu": NU, "tree": tree, "mpqp": mpqp}
    report = emit_c(partition, tmp_path, search=search, **kwargs)
    for src in ("empc.c", "empc_data.c"):
        cmd = [require("gcc"), *STRICT, "-c", str(tmp_path / src), "-o", "/dev/null"]
        subprocess.run(cmd, check=True)
    ctrl = CController.build(tmp_path)
    assert ctrl.info.searches == (search,)
    inside = -samples["worst"].min(axis=1) > 1e-7
    X = samples["theta"][inside][:500]
    status, u = ctrl.evaluate_many(X)
    assert np.all(status >= 0)
    full = CController.build(emitted["double"])
    np.testing.assert_allclose(u, full.evaluate_many(X, search)[1], rtol=0, atol=1e-12)
    all_three = emit_c(partition, tmp_path / "all", search=ALL, **kwargs)
    assert report.table_bytes < all_three.table_bytes
    assert (report.tree_depth_max is None) == (search != "bst")
    assert (report.active_set_max_steps is None) == (search != "activeset")
    others = {"bst", "activeset", "sequential"} - {search}
    for other in others:
        with pytest.raises(RuntimeError, match=f"without the {other}"):
            ctrl.evaluate(X[0], other)


def test_active_set_needs_the_partitions_mpqp(partition, mpqp, tmp_path) -> None:
    other = examples.random_system(4, 2, 3, seed=3, unstable=True)
    with pytest.raises(CodegenError, match="not the one the partition was computed from"):
        emit_c(partition, tmp_path, nu=NU, search="activeset", mpqp=other)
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
    save_partition(solve(examples.double_integrator(5), progress=False), tmp_path / "synth")
    out = tmp_path / "c"
    args = [
        "emit-c",
        str(tmp_path / "synth"),
        "--out",
        str(out),
        "--search",
        "bst",
        "--real",
        "double",
    ]
    result = CliRunner().invoke(main, [*args, "--tree-budget", "1"])
    assert result.exit_code == 2
    assert "no search tree within the budget" in result.output and not out.exists()
    assert CliRunner().invoke(main, args).exit_code == 0 and (out / "empc_data.c").exists()


def test_omit_sequential_leaves_the_fast_path_alone(partition, mpqp, tmp_path) -> None:
    """-DEMPC_OMIT_SEQUENTIAL drops Algorithm 1 and its tables; the active-set search stays."""
    report = emit_c(
        partition, tmp_path, real="double", nu=NU, search="activeset,sequential", mpqp=mpqp
    )
    assert 0 < report.sequential_bytes < report.table_bytes
    cc, sizes = require("gcc"), {}
    for flags in ((), ("-DEMPC_OMIT_SEQUENTIAL",)):
        objects = []
        for src in ("empc.c", "empc_data.c"):
            objects.append(tmp_path / f"{src}{len(flags)}.o")
            cmd = [cc, *STRICT, *flags, "-c", str(tmp_path / src), "-o", str(objects[-1])]
            subprocess.run(cmd, check=True)
        symbols = subprocess.run(
            ["nm", str(objects[0])], check=True, capture_output=True, text=True
        ).stdout
        assert ("empc_evaluate_sequential" in symbols) == (not flags)
        assert "empc_evaluate_active_set" in symbols
        sizes[flags] = objects[1].stat().st_size
    saved = sizes[()] - sizes[("-DEMPC_OMIT_SEQUENTIAL",)]
    assert saved >= 0.9 * report.sequential_bytes
    ctrl = CController.build(tmp_path, extra_cflags=("-DEMPC_OMIT_SEQUENTIAL",))
    X = np.array([partition.interior_points[i] for i in range(0, partition.n_regions, 7)])
    status, _ = ctrl.evaluate_many(X)
    np.testing.assert_array_equal(status, np.arange(0, partition.n_regions, 7))


def test_emit_c_cli_needs_the_mpqp_for_the_active_set(tmp_path):
    """Without DIR/mpqp.npz the default search (activeset,sequential) is a one-line exit 2."""
    save_partition(solve(examples.double_integrator(5), progress=False), tmp_path / "synth")
    out = tmp_path / "c"
    result = CliRunner().invoke(main, ["emit-c", str(tmp_path / "synth"), "--out", str(out)])
    assert result.exit_code == 2 and not out.exists()
    assert "needs the mp-QP" in result.output and len(result.output.strip().splitlines()) == 1
