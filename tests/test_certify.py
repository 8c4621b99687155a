"""Complexity certification of the active-set search (tiltgen.firmware.certify): on small
examples, every cell's interior point makes the Python model and the compiled C take the cell's
steps, sampled states never take more than the certified maximum, and a certificate one step
short is caught by the sampling check."""

from __future__ import annotations

import dataclasses
import functools
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_active_set import one_sided

from tiltgen.cli import main
from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import load_mpqp
from tiltgen.explicit.partition import load_partition
from tiltgen.explicit.solver import solve
from tiltgen.firmware.active_set import active_set_tables, distance_eps, locate
from tiltgen.firmware.build import CController
from tiltgen.firmware.certify import (
    CERTIFICATE_FILE,
    Certificate,
    CertificateError,
    CertifyOptions,
    certify,
    check_samples,
    estimate,
    load_certificate,
    operation_count,
    save_certificate,
)
from tiltgen.firmware.codegen import CodegenError, emit_c
from tiltgen.firmware.status import FirmwareStatus

SMALL = Path(__file__).resolve().parent / "data" / "di5"
PROBLEMS = {
    "double_integrator_N5": lambda: examples.double_integrator(5),
    "one_sided": one_sided,
    "random_3x1": lambda: examples.random_system(3, 1, 3, seed=0),
    "primal_degenerate": examples.primal_degenerate,
    "dual_degenerate": examples.dual_degenerate,
    "weakly_active": examples.weakly_active,
    "lower_dimensional": examples.lower_dimensional,
    "hand_2d": examples.hand_2d,
}


@functools.cache
def certified(name: str):
    mpqp = PROBLEMS[name]()
    partition = solve(mpqp, progress=False)
    tables = active_set_tables(mpqp, partition)
    return mpqp, partition, tables, certify(tables)


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_each_cell_is_where_the_model_takes_its_steps(name: str) -> None:
    """At every cell's interior point (exact rows, constant decisions as double computes
    them) the model takes the cell's trace; the certificate is complete and its worst state
    takes the maximum (unless only cells of the round-off margin do)."""
    _, partition, tables, cert = certified(name)
    assert cert.complete and cert.n_cells >= partition.n_regions
    tol = distance_eps(tables, "double")
    exact = np.flatnonzero(cert.interior)  # the others lie only in the round-off margin
    assert exact.size > 0
    for k in exact:
        found = locate(tables, cert.points[k], 1e-8, tol)
        assert found.trace == cert.trace(k), k
        assert found.steps == cert.steps[k] <= cert.max_steps
        outside = found.status == FirmwareStatus.OUTSIDE
        assert outside == (cert.status[k] == FirmwareStatus.OUTSIDE)
    worst = locate(tables, cert.worst_state, 1e-8, tol).steps
    assert worst == cert.max_steps if cert.interior[cert.worst_cell] else worst <= cert.max_steps


def test_an_incomplete_certificates_deepest_exact_cells_bound_the_maximum_from_below() -> None:
    _, _, tables, full = certified("double_integrator_N5")
    part = certify(tables, CertifyOptions(max_nodes=40))
    assert not part.complete and part.n_cells > 3
    deepest = part.deepest_exact(3)
    exact_steps = part.steps[part.interior]
    assert part.steps[deepest[0]] == exact_steps.max() and np.all(np.diff(part.steps[deepest]) <= 0)
    tol = distance_eps(tables, "double")
    for k in deepest:
        assert locate(tables, part.points[k], 1e-8, tol).steps == part.steps[k] <= full.max_steps


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_sampled_states_stay_within_the_certificate(name: str) -> None:
    mpqp, _, tables, cert = certified(name)
    rng = np.random.default_rng(5)
    n = 10_000 if name in ("double_integrator_N5", "one_sided") else 2_000
    check = check_samples(tables, cert, rng.uniform(mpqp.theta_lb, mpqp.theta_ub, (n, mpqp.nth)))
    assert check.passed, check
    assert 1 <= check.max_steps <= cert.max_steps


@pytest.mark.parametrize("name", ["dual_degenerate", "primal_degenerate"])
def test_the_ring_beyond_the_box_is_certified(name: str) -> None:
    """With ``enlarge``, the states the firmware answers beyond the box (the QP at x, a
    tolerance growing with |x|) are covered too: states up to half a half-width out."""
    mpqp, _, tables, cert = certified(name)
    ring = certify(tables, CertifyOptions(enlarge=0.5))
    assert ring.complete and len(ring.pieces) > 1 and ring.max_steps >= cert.max_steps
    half = 0.5 * (mpqp.theta_ub - mpqp.theta_lb)
    rng = np.random.default_rng(8)
    X = rng.uniform(mpqp.theta_lb - 0.5 * half, mpqp.theta_ub + 0.5 * half, (2000, mpqp.nth))
    assert check_samples(tables, ring, X).passed


def test_operation_counts_grow_along_each_trace() -> None:
    """Each cell's operation count is its trace's, and every step (a join, a drop) costs."""
    _, _, tables, cert = certified("double_integrator_N5")
    for k in range(cert.n_cells):
        trace = cert.trace(k)
        counts = [operation_count(tables, trace[:i]) for i in range(len(trace) + 1)]
        assert counts[-1] == cert.ops[k] and np.all(np.diff(counts) > 0)
    # the worst state: of most steps, exact if one such cell is, of most operations among them
    worst = (cert.steps == cert.max_steps) & cert.interior
    assert worst.any() and cert.ops[cert.worst_cell] == cert.ops[worst].max()


def test_constant_decisions_as_double_computes_them() -> None:
    """Without exploring constant decisions both ways the certificate is the double model's:
    fewer cells, no more steps, the sampled states still covered."""
    mpqp, _, tables, cert = certified("double_integrator_N5")
    model = certify(tables, CertifyOptions(constant_roundoff=False))
    assert model.complete and model.n_cells < cert.n_cells
    assert model.meta["roundoff_decisions"] == 0 and model.max_steps <= cert.max_steps
    rng = np.random.default_rng(9)
    X = rng.uniform(mpqp.theta_lb, mpqp.theta_ub, (2000, mpqp.nth))
    assert check_samples(tables, model, X).passed
    # full-dimensional cells alone: fewer still, and still every sampled state's
    solid = certify(tables, CertifyOptions(constant_roundoff=False, min_radius=1e-6))
    assert solid.complete and solid.n_cells < model.n_cells
    assert check_samples(tables, solid, X).passed


def test_emit_c_takes_only_the_firmwares_certificate(tmp_path) -> None:
    mpqp, partition, tables, _ = certified("double_integrator_N5")
    model = certify(tables, CertifyOptions(constant_roundoff=False))
    save_certificate(model, tmp_path / "m.npz", mpqp.content_hash(), partition.content_hash())
    model = load_certificate(tmp_path / "m.npz")
    with pytest.raises(CodegenError, match="emit-c takes only a default one"):
        emit_c(partition, mpqp, tmp_path / "c", certificate=model)
    assert not (tmp_path / "c").exists()


def test_a_certificate_one_step_short_is_caught() -> None:
    """Drop the cells of most steps: the sampling check at the true worst state, and at enough
    samples, finds a trace no cell has, taking more than the (now wrong) maximum."""
    _, _, tables, cert = certified("double_integrator_N5")
    keep = cert.steps < cert.max_steps
    short = _subset(cert, keep)
    assert short.max_steps == cert.max_steps - 1
    check = check_samples(tables, short, cert.worst_state[None])
    assert not check.passed and check.beyond == check.unknown == 1
    np.testing.assert_array_equal(check.first_failure, cert.worst_state)
    assert check_samples(tables, cert, cert.worst_state[None]).passed


@pytest.mark.parametrize("name", ["double_integrator_N5", "one_sided"])
def test_c_takes_the_certified_steps(name: str, tmp_path) -> None:
    """The compiled C, built with its step counter, takes the model's steps at every cell's
    interior point and at sampled states."""
    mpqp, partition, tables, cert = certified(name)
    emit_c(partition, mpqp, tmp_path)
    firmware = CController.build(tmp_path, count_steps=True)
    rng = np.random.default_rng(6)
    points = np.vstack([cert.points, rng.uniform(mpqp.theta_lb, mpqp.theta_ub, (2000, mpqp.nth))])
    status, steps = firmware.steps_many(points)
    tol = distance_eps(tables, "double")
    expected = [locate(tables, x, 1e-8, tol) for x in points]
    np.testing.assert_array_equal(steps, [e.steps for e in expected])
    np.testing.assert_array_equal(status, [e.status for e in expected])
    exact = np.flatnonzero(cert.interior)
    np.testing.assert_array_equal(steps[exact], cert.steps[exact])
    assert steps.max() == cert.max_steps


def test_a_certificate_reads_back_and_refuses_another_partition(tmp_path) -> None:
    cert = certified("dual_degenerate")[3]
    path = tmp_path / "certificate.npz"
    save_certificate(cert, path, "mpqp0", "part0")
    back = load_certificate(path, "mpqp0", "part0")
    assert back.complete == cert.complete and back.margin == cert.margin
    for k in range(cert.n_cells):
        assert back.trace(k) == cert.trace(k)
    np.testing.assert_array_equal(back.points, cert.points)
    np.testing.assert_array_equal(back.ops, cert.ops)
    with pytest.raises(CertificateError, match="stale, certifies another partition"):
        load_certificate(path, "mpqp0", "part1")


def _subset(cert: Certificate, keep: np.ndarray) -> Certificate:
    """``cert`` with only the cells ``keep`` (a certificate made wrong on purpose)."""
    traces = [cert.trace(k) for k in np.flatnonzero(keep)]
    offsets = np.concatenate([[0], np.cumsum([len(t) for t in traces])]).astype(np.int64)
    return dataclasses.replace(
        cert,
        piece=cert.piece[keep],
        steps=cert.steps[keep],
        ops=cert.ops[keep],
        status=cert.status[keep],
        trace_offsets=offsets,
        traces=np.array([e for t in traces for e in t], dtype=np.int64),
        points=cert.points[keep],
        interior=cert.interior[keep],
    )


def test_certify_then_emit_c_bounds_the_loop_by_the_certificate(tmp_path) -> None:
    """`tiltgen certify DIR` writes the certificate beside the partition; emit-c puts its
    maximum in the header as the loop bound, and the compiled search answers every sampled
    state within it; a certificate of another partition is refused (exit 2, one line)."""
    synth = tmp_path / "di5"
    shutil.copytree(SMALL, synth)
    result = CliRunner().invoke(main, ["certify", str(synth)])
    assert result.exit_code == 0, result.output
    partition, mpqp = load_partition(synth), load_mpqp(synth / "mpqp.npz")
    cert = load_certificate(synth / CERTIFICATE_FILE, mpqp.content_hash(), partition.content_hash())
    out = tmp_path / "c"
    result = CliRunner().invoke(main, ["emit-c", str(synth), "--out", str(out)])
    assert result.exit_code == 0, result.output
    header = (out / "empc.h").read_text()
    assert f"#define EMPC_CERTIFIED_MAX_STEPS {cert.max_steps}\n" in header
    assert f"#define EMPC_MAX_STEPS {cert.max_steps} " in (out / "empc_tables.h").read_text()
    rng = np.random.default_rng(7)
    X = rng.uniform(mpqp.theta_lb, mpqp.theta_ub, (2000, mpqp.nth))
    status, steps = CController.build(out, count_steps=True).steps_many(X)
    assert not np.any(status == FirmwareStatus.UNCERTIFIED) and steps.max() <= cert.max_steps
    save_certificate(cert, synth / CERTIFICATE_FILE, mpqp.content_hash(), "another")
    result = CliRunner().invoke(main, ["emit-c", str(synth), "--out", str(tmp_path / "d")])
    assert result.exit_code == 2
    assert result.output.startswith("error: ") and "stale" in result.output
    assert result.output.count("\n") == 1


@pytest.mark.parametrize("name", ["double_integrator_N5", "random_3x1"])
def test_the_estimate_predicts_the_search(name: str) -> None:
    """Knuth's estimate from 300 random walks is within 40 % of the nodes the search visits
    (it is unbiased: on these trees 300 walks land within about 15 %), reaches the certified
    maximum of steps and predicts a positive time; a wrong product of branching factors (the
    sum, or a missing level) would miss by far more."""
    _, _, tables, cert = certified(name)
    size = estimate(tables, probes=300, seed=3)
    assert abs(size.nodes - cert.meta["nodes"]) <= 0.4 * cert.meta["nodes"], size
    assert 0 < size.stderr < size.nodes and size.deepest <= cert.max_steps
    assert size.deepest >= cert.max_steps - 1 and size.seconds > 0
    with pytest.raises(ValueError, match="probes"):
        estimate(tables, probes=1)


def test_certify_estimate_writes_nothing(tmp_path) -> None:
    """`tiltgen certify DIR --estimate N` prints the estimate on one line and writes nothing."""
    synth = tmp_path / "di5"
    shutil.copytree(SMALL, synth)
    result = CliRunner().invoke(main, ["certify", str(synth), "--estimate", "50"])
    assert result.exit_code == 0, result.output
    assert result.output.startswith("certify: about ") and result.output.count("\n") == 1
    assert not (synth / CERTIFICATE_FILE).exists()


def test_a_certification_past_its_time_limit_is_incomplete_and_writes_nothing(tmp_path) -> None:
    _, _, tables, full = certified("double_integrator_N5")
    late = certify(tables, CertifyOptions(max_seconds=1e-9))
    assert full.complete and not late.complete and late.meta["open"] >= 1
    assert late.n_cells < full.n_cells
    synth = tmp_path / "di5"
    shutil.copytree(SMALL, synth)
    result = CliRunner().invoke(main, ["certify", str(synth), "--time-limit", "1e-9"])
    assert result.exit_code == 3 and "incomplete after" in result.output
    assert not (synth / CERTIFICATE_FILE).exists()
    result = CliRunner().invoke(main, ["certify", str(synth), "--time-limit", "nan"])
    assert result.exit_code == 2 and "positive finite" in result.output


def test_the_simulators_firmware_takes_the_certificate_too(tmp_path) -> None:
    """The firmware sim, demo and pil fly is emitted with DIR's certificate as emit-c's is:
    its loop bound is the certified maximum, not the generic MAX_STEPS."""
    from firmware_sim.explicit_mpc import build_firmware

    partition, mpqp = load_partition(SMALL), load_mpqp(SMALL / "mpqp.npz")
    path = tmp_path / CERTIFICATE_FILE
    save_certificate(certify(active_set_tables(mpqp, partition)), path, *_hashes(mpqp, partition))
    cert = load_certificate(path, *_hashes(mpqp, partition))
    build_firmware(None, partition, tmp_path / "fw", mpqp=mpqp, certificate=cert)
    tables = (tmp_path / "fw" / "empc_tables.h").read_text()
    assert f"#define EMPC_MAX_STEPS {cert.max_steps} " in tables
    build_firmware(None, partition, tmp_path / "plain", mpqp=mpqp)
    assert (
        f"#define EMPC_MAX_STEPS {cert.max_steps} "
        not in (tmp_path / "plain" / "empc_tables.h").read_text()
    )


def _hashes(mpqp, partition) -> tuple[str, str]:
    return mpqp.content_hash(), partition.content_hash()
