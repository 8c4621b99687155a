"""The active-set point location: the region and law of the partition from the QP data alone,
in Python (its model) and in the emitted C, on classic, degenerate and the tiltrotor mp-QPs."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.build import CController
from tiltgen import examples
from tiltgen.active_set import OUTSIDE, active_set_tables, locate, step_statistics
from tiltgen.codegen import emit_c
from tiltgen.mpqp import solve_qp
from tiltgen.partition import Partition
from tiltgen.solver import solve

PROBLEMS = {
    "double_integrator_N10": lambda: examples.double_integrator(10),  # 60 rows: two mask words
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
        assert found.status >= 0, (i, found)
        # Under degeneracy several active sets share the law (the vertex of primal_degenerate,
        # the meeting faces of dual_degenerate): the one found may be no region's.
        assert (
            found.status in (i, partition.n_regions) or partition.containing(x, 1e-7)[found.status]
        ), (i, found)
        # The partition's laws are verified to 1e-6 (some are off by 1e-7); the search
        # evaluates the law from its active set, which keeps those rows tight to round-off.
        law = partition.K[i] @ x + partition.c[i]
        assert np.max(np.abs(found.z - law)) <= 1e-6 * max(1.0, np.abs(law).max())
        active = list(found.active)
        tight = mpqp.G[active] @ found.z - mpqp.w[active] - mpqp.S[active] @ x
        assert np.all(np.abs(tight) <= 1e-10)
        assert found.steps <= tables.max_steps


def test_locate_says_outside_where_the_qp_is_infeasible() -> None:
    mpqp = examples.double_integrator(5)
    tables = active_set_tables(mpqp, solve(mpqp, progress=False))
    rng = np.random.default_rng(3)
    X = rng.uniform(mpqp.theta_lb, mpqp.theta_ub, size=(2000, mpqp.nth))
    infeasible = np.array([solve_qp(mpqp, x) is None for x in X])
    assert 0 < infeasible.sum() < len(X)
    outside = np.array([locate(tables, x).status == OUTSIDE for x in X])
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
    emit_c(partition, tmp_path, real="double", search="activeset", mpqp=mpqp)
    status, u = CController.build(tmp_path).evaluate_many(points)
    expected = np.array([locate(tables, x).status for x in points])
    np.testing.assert_array_equal(status, expected)
    deep = d > 1e-6
    np.testing.assert_array_equal(status[deep], owner[deep])
    law = np.einsum("nij,nj->ni", partition.K[owner], points) + partition.c[owner]
    scale = np.maximum(1.0, np.abs(law).max(axis=1))
    # The laws' gains reach 1e7 here: the error is measured relative to |K| |x|, which is what
    # round-off in either evaluation is proportional to.
    gain = np.abs(partition.K[owner]).max(axis=(1, 2)) * np.abs(points).max(axis=1)
    err = np.abs(u - law).max(axis=1) / np.maximum(scale, gain)
    assert err[deep].max() <= 1e-9
