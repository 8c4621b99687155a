"""The active-set point location: the region and law of the partition from the QP data alone,
in Python (its model) and in the emitted C, on classic, degenerate and the tiltrotor mp-QPs."""

from __future__ import annotations

import numpy as np
import pytest
from fuzz_c import facet_points

from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP
from tiltgen.explicit.partition import Partition
from tiltgen.explicit.qp import solve_qp
from tiltgen.explicit.solver import solve
from tiltgen.firmware.active_set import active_set_tables, evaluate, locate, step_statistics
from tiltgen.firmware.build import CController
from tiltgen.firmware.codegen import emit_c
from tiltgen.firmware.status import FirmwareStatus


def one_sided() -> MPQP:
    """The double integrator (N = 5) with the lower bounds of the first two inputs and of three
    states dropped: normals without a negation, between and after those with one."""
    full = examples.double_integrator(5)
    keep = [i for i in range(full.nc) if i not in (5, 6, 20, 22, 29)]
    return MPQP(
        H=full.H,
        F=full.F,
        G=full.G[keep],
        w=full.w[keep],
        S=full.S[keep],
        theta_lb=full.theta_lb,
        theta_ub=full.theta_ub,
    )


PROBLEMS = {
    "double_integrator_N10": lambda: examples.double_integrator(10),  # 60 rows: two mask words
    "one_sided": one_sided,
    "masses_2_N4": lambda: examples.oscillating_masses(2, 4),
    "random_4x2_unstable": lambda: examples.random_system(4, 2, 3, seed=2, unstable=True),
    "primal_degenerate": examples.primal_degenerate,
    "dual_degenerate": examples.dual_degenerate,
    "weakly_active": examples.weakly_active,
    "duplicated_constraints": examples.duplicated_constraints,
    "near_parameter_rows": examples.near_parameter_rows,
}


def probe_points(partition: Partition, rays: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Every region's interior point and points 9/10 of the way to its boundary along random
    rays (slivers included), with the region each lies in."""
    rng = np.random.default_rng(seed)
    points, owner = [], []
    for i in range(partition.n_regions):
        A, b = partition.region(i)
        centre = partition.interior_points[i]
        D = rng.normal(size=(rays, centre.size))
        D /= np.linalg.norm(D, axis=1)[:, None]
        AD = A @ D.T
        with np.errstate(divide="ignore"):
            t = np.where(AD > 1e-12, (b - A @ centre)[:, None] / AD, np.inf).min(axis=0)
        points += [centre, *(centre + 0.9 * s * d for s, d in zip(t, D, strict=True))]
        owner += [i] * (rays + 1)
    return np.array(points), np.array(owner)


def depth(partition: Partition, points: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """How far inside its owner's rows each point lies."""
    return np.array(
        [
            np.min(partition.region(i)[1] - partition.region(i)[0] @ x)
            for x, i in zip(points, owner, strict=True)
        ]
    )


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_locate_finds_every_region(name: str) -> None:
    mpqp = PROBLEMS[name]()
    partition = solve(mpqp, progress=False)
    tables = active_set_tables(mpqp, partition)
    points, owner = probe_points(partition, rays=4, seed=1)
    deep = depth(partition, points, owner) > 1e-7
    for x, i in zip(points[deep], owner[deep], strict=True):
        found = locate(tables, x)
        assert found.status == FirmwareStatus.OK, (i, found)
        # Under degeneracy several active sets share the law (the vertex of primal_degenerate,
        # the meeting faces of dual_degenerate): the one found may be no region's.
        assert (
            found.region in (i, partition.n_regions) or partition.containing(x, 1e-7)[found.region]
        ), (i, found)
        # The partition's laws are verified to 1e-6 (some are off by 1e-7); the search
        # evaluates the law from its active set, which keeps those rows tight to round-off.
        law = partition.K[i] @ x + partition.c[i]
        assert np.max(np.abs(found.z - law)) <= 1e-6 * max(1.0, np.abs(law).max())
        active = list(found.active)
        tight = mpqp.G[active] @ found.z - mpqp.w[active] - mpqp.S[active] @ x
        assert np.all(np.abs(tight) <= 1e-10)
        assert found.steps <= tables.max_steps


@pytest.mark.parametrize("name", ["double_integrator_N10", "one_sided", "near_parameter_rows"])
def test_tables_hold_the_mp_qp_rows(name: str) -> None:
    """Each search row is its mp-QP row scaled to unit length in the H^-1 metric, a negation is
    exactly its normal negated, and the rows on theta alone are kept apart unscaled."""
    mpqp = PROBLEMS[name]()
    t = active_set_tables(mpqp, solve(mpqp, progress=False))
    rows = np.column_stack([t.G_rows, t.S_rows, t.w])
    original = np.column_stack([mpqp.G, mpqp.S, mpqp.w])[t.row_index]
    scale = np.linalg.norm(rows, axis=1) / np.linalg.norm(original, axis=1)
    np.testing.assert_allclose(rows, original * scale[:, None], rtol=1e-14, atol=1e-300)
    np.testing.assert_allclose(np.diag(t.M), 1.0, rtol=1e-12)
    P = t.n_pairs
    np.testing.assert_array_equal(original[t.n_normals :, :-1], -original[:P, :-1])
    assert P == {"double_integrator_N10": 30, "one_sided": 10}.get(name, P)
    param = np.flatnonzero(~np.any(mpqp.G != 0, axis=1))
    assert t.param_w.size <= param.size and set(t.row_index).isdisjoint(param)
    if name == "near_parameter_rows":
        assert t.param_w.size > 0


@pytest.mark.parametrize("name", ["one_sided", "near_parameter_rows"])
def test_c_takes_the_decisions_of_its_model(name: str, tmp_path) -> None:
    """Unpaired normals and rows on theta alone in C: the same status at every probe point,
    points beyond the box included (answered there with the QP's certified law)."""
    mpqp = PROBLEMS[name]()
    partition = solve(mpqp, progress=False)
    tables = active_set_tables(mpqp, partition)
    points, _ = probe_points(partition, rays=4, seed=4)
    rng = np.random.default_rng(4)
    box = rng.uniform(mpqp.theta_lb, mpqp.theta_ub, (500, mpqp.nth))
    beyond = rng.uniform(2 * mpqp.theta_lb, 2 * mpqp.theta_ub, (500, mpqp.nth))
    points = np.vstack([points, box, beyond])
    emit_c(partition, mpqp, tmp_path)
    status, region, u = CController.build(tmp_path).evaluate_many(points)
    expected = [evaluate(tables, x, 1e-8, "double") for x in points]
    np.testing.assert_array_equal(status, [e.status for e in expected])
    np.testing.assert_array_equal(region, [e.region for e in expected])
    answered = status >= 0
    outside = status == FirmwareStatus.CERTIFIED_OUTSIDE
    assert 0 < (status == FirmwareStatus.OK).sum() and outside.any() and not answered.all()
    z = np.array([e.z[: u.shape[1]] for e, ok in zip(expected, answered, strict=True) if ok])
    np.testing.assert_allclose(u[answered], z, rtol=1e-9, atol=1e-9)
    # beyond the box the certified law is the QP's exact solution there
    for x, u_x in zip(points[outside], u[outside], strict=True):
        exact = solve_qp(mpqp, x)
        assert exact is not None
        np.testing.assert_allclose(u_x, exact[0][: u.shape[1]], rtol=1e-7, atol=1e-7)


def test_locate_says_outside_where_the_qp_is_infeasible() -> None:
    mpqp = examples.double_integrator(5)
    tables = active_set_tables(mpqp, solve(mpqp, progress=False))
    rng = np.random.default_rng(3)
    X = rng.uniform(mpqp.theta_lb, mpqp.theta_ub, size=(2000, mpqp.nth))
    infeasible = np.array([solve_qp(mpqp, x) is None for x in X])
    assert 0 < infeasible.sum() < len(X)
    outside = np.array([locate(tables, x).status == FirmwareStatus.OUTSIDE for x in X])
    np.testing.assert_array_equal(outside, infeasible)


def test_tables_refuse_a_foreign_partition() -> None:
    partition = solve(examples.double_integrator(5), progress=False)
    with pytest.raises(ValueError, match="not computed from this mp-QP"):
        active_set_tables(examples.double_integrator(6), partition)


def test_tiltrotor_partition_in_python_and_c(design, partition, tmp_path) -> None:
    """Every region of the tiltrotor partition is found (0 false OUTSIDE, the region index deep
    inside), and the C (double) takes exactly the same decisions as its Python model."""
    mpqp = design.mpqp()
    tables = active_set_tables(mpqp, partition)
    points, owner = probe_points(partition, rays=2, seed=2)
    d = depth(partition, points, owner)
    stats = step_statistics(tables, points)
    assert stats["outside"] == stats["uncertified"] == 0
    assert stats["max_steps"] <= tables.max_steps // 4
    emit_c(partition, mpqp, tmp_path)
    status, region, u = CController.build(tmp_path).evaluate_many(points)
    expected = [locate(tables, x) for x in points]
    np.testing.assert_array_equal(status, [e.status for e in expected])
    np.testing.assert_array_equal(region, [e.region for e in expected])
    deep = d > 1e-6
    assert np.all(status[deep] == FirmwareStatus.OK)
    np.testing.assert_array_equal(region[deep], owner[deep])
    nu = mpqp.firmware.nu  # the first move; the slack is not an output
    K, c = partition.K[owner, :nu], partition.c[owner, :nu]
    law = np.einsum("nij,nj->ni", K, points) + c
    scale = np.maximum(1.0, np.abs(law).max(axis=1))
    # The laws' gains are large here: the error is measured relative to |K| |x|, which is what
    # round-off in either evaluation is proportional to.
    gain = np.abs(K).max(axis=(1, 2)) * np.abs(points).max(axis=1)
    err = np.abs(u - law).max(axis=1) / np.maximum(scale, gain)
    assert err[deep].max() <= 1e-9


def test_tiltrotor_facets_are_certified(design, partition, tmp_path) -> None:
    """On the facets, where a multiplier vanishes, nearly dependent active sets (condition up to
    5e8) compute it as about -1e-7: the certificate allows the solve's forward error there, in
    Python and in C alike (which may tell OK from OUTSIDE otherwise on the partition's outer
    boundary, at the tolerance)."""
    mpqp = design.mpqp()
    tables = active_set_tables(mpqp, partition)
    points = np.array([x for _, x, _ in facet_points(partition, 1, seed=3)])
    assert step_statistics(tables, points)["uncertified"] == 0
    emit_c(partition, mpqp, tmp_path)
    status, _, _ = CController.build(tmp_path).evaluate_many(points)
    assert not np.any(status == FirmwareStatus.UNCERTIFIED)
    assert np.mean(status == FirmwareStatus.OK) > 0.99
