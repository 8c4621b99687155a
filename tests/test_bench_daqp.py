"""bench/bench_daqp.py's DAQP build: DAQP's C with the static workspace the bench renders solves
the example mp-QP's QP at sampled states as the emitted active-set search does, to 1e-8, with
the same verdicts. Skipped without gcc or DAQP's sdist (pip)."""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import bench_daqp
from tiltgen.explicit import examples
from tiltgen.explicit.solver import solve
from tiltgen.firmware.active_set import active_set_tables
from tiltgen.firmware.build import compile_executable, read_header
from tiltgen.firmware.certify import certify, save_certificate
from tiltgen.firmware.codegen import EmitOptions, emit_c
from tiltgen.firmware.status import FirmwareStatus

CACHE = os.environ.get("TILTGEN_DAQP_CACHE") or str(
    Path(tempfile.gettempdir()) / f"tiltgen_daqp_{bench_daqp.DAQP_VERSION}"
)


@pytest.fixture(scope="module")
def daqp_csrc() -> Path:
    if shutil.which("gcc") is None:
        pytest.skip("no gcc")
    csrc = bench_daqp.daqp_source(Path(CACHE))
    if isinstance(csrc, str):
        pytest.skip(csrc)
    return csrc


def test_static_daqp_solves_as_our_c(daqp_csrc: Path, tmp_path: Path) -> None:
    mpqp = examples.random_system(3, 1, 3, seed=1, unstable=True)
    partition = solve(mpqp)
    c_dir = tmp_path / "empc"
    emit_c(partition, mpqp, c_dir, EmitOptions(search="activeset"))
    info = read_header(c_dir)
    rows = bench_daqp.two_sided(mpqp)
    assert rows.pairs > 0 and rows.A.shape[0] == mpqp.nc - rows.pairs  # |u| <= 1, |x| <= 5
    # A wider box than the partition's: states where the QP is infeasible are in it too.
    rng = np.random.default_rng(3)
    X = rng.uniform(1.5 * partition.theta_lb, 1.5 * partition.theta_ub, (400, mpqp.nth))
    states = tmp_path / "states.f64"
    X.tofile(states)
    inc = f"-I{daqp_csrc / 'include'}"
    sources = [bench_daqp.HARNESS, *(c_dir / s for s in info.sources)]
    ours = compile_executable(
        sources, c_dir, tmp_path / "ours", cflags=("-O2", "-DBENCH_EMPC", "-DEMPC_COUNT_STEPS")
    )
    ours = bench_daqp.run(ours, states, "empc", 0, tmp_path / "ours.bin", info.nu)["data"]
    ok = np.isin(ours["status"], (FirmwareStatus.OK, FirmwareStatus.CERTIFIED_OUTSIDE))
    assert 50 < ok.sum() < ok.size and ours["iterations"][ok].max() >= 2
    out = tmp_path / "daqp"
    out.mkdir()
    bench_daqp.render("daqp_workspace", bench_daqp.ldp_context(mpqp, rows, info.nu), out)
    exe = compile_executable(
        [bench_daqp.HARNESS, out / "daqp_workspace.c", *bench_daqp.daqp_sources(daqp_csrc)],
        out,
        out / "bench",
        cflags=("-O2", inc, "-DBENCH_DAQP", *bench_daqp.DAQP_GEN_DEFINES),
    )
    # One timed pass first: the results come after it, from a workspace used many times.
    data = bench_daqp.run(exe, states, "daqp", 1, out / "out.bin", info.nu)["data"]
    solved = np.isin(data["status"], bench_daqp.DAQP_SOLVED)
    inside = np.all((X >= partition.theta_lb) & (X <= partition.theta_ub), axis=1)
    # Inside the box ours answers exactly where the QP is feasible; beyond it ours gives up far
    # out, never where DAQP finds the QP infeasible.
    np.testing.assert_array_equal(ok[inside], solved[inside])
    assert not np.any(ok & ~solved)
    np.testing.assert_allclose(data["u"][ok], ours["u"][ok], rtol=0, atol=1e-8)
    assert np.all(data["iterations"][solved] >= 1)


def _row(median: float, most: float) -> dict[str, object]:
    return {"median": median, "max": most}


@pytest.mark.parametrize(
    ("given_max", "certified", "verdict"),
    [(900.0, False, "FAIL"), (900.0, True, "FAIL"), (400.0, True, "PASS"), (400.0, False, "OPEN")],
)
def test_the_worst_case_verdict_needs_a_certificate_to_pass(
    given_max: float, certified: bool, verdict: str, capsys: pytest.CaptureFixture[str]
) -> None:
    # Half of DAQP's sampled max is 500 ns; ours sampled stays below it on the box.
    rows = {"ours": _row(200.0, 450.0), bench_daqp.GENERATED: _row(400.0, 1000.0)}
    bench_daqp.verdicts(rows, {}, 0, _row(given_max, given_max), certified)
    worst = [line for line in capsys.readouterr().out.splitlines() if "half DAQP" in line]
    assert len(worst) == 1 and worst[0].split()[0] == verdict


def test_hard_states_come_from_a_file_the_certificate_or_a_search(tmp_path: Path) -> None:
    mpqp = examples.double_integrator(3)
    partition = solve(mpqp, progress=False)
    tables = active_set_tables(mpqp, partition)
    assert bench_daqp.find_hard_states(None, str(tmp_path), mpqp, partition, 0) is None
    searched = bench_daqp.find_hard_states(None, str(tmp_path), mpqp, partition, 10**6)
    deep = certify(tables, bench_daqp.DEEP_OPTIONS)
    # The states of most steps come first, and they are not called a certificate.
    assert not searched.certified and len(searched.X) == min(bench_daqp.DEEP_STATES, deep.n_cells)
    steps = deep.steps[[int(np.flatnonzero((deep.points == x).all(axis=1))[0]) for x in searched.X]]
    assert steps[0] == deep.max_steps and np.all(np.diff(steps) <= 0)
    cert = certify(tables)
    save_certificate(
        cert, tmp_path / "certificate.npz", mpqp.content_hash(), partition.content_hash()
    )
    worst = bench_daqp.find_hard_states(None, str(tmp_path), mpqp, partition, 10**6)
    assert worst.certified == cert.complete and np.array_equal(worst.X[0], cert.worst_state)
    np.save(tmp_path / "x.npy", np.zeros((3, mpqp.nth + 1)))
    with pytest.raises(SystemExit, match="expected finite states"):
        bench_daqp.find_hard_states(str(tmp_path / "x.npy"), None, mpqp, partition, 0)
