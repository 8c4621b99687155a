"""The binary search tree and the compact tables: exact laws inside the partition."""

from __future__ import annotations

import numpy as np
import pytest

from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP
from tiltgen.explicit.partition import Partition
from tiltgen.explicit.polytope import contains_matrix
from tiltgen.explicit.solver import solve
from tiltgen.firmware.search_tree import TreeTooLargeError, build_tree, compact_partition

SAMPLES = 10_000


@pytest.fixture(scope="module")
def partition() -> Partition:
    # 189 regions, 87 distinct first moves (nu = 2), nth = 4.
    return solve(examples.random_system(4, 2, 3, seed=2, unstable=True))


@pytest.fixture(scope="module")
def tree(partition: Partition):
    return build_tree(partition, nu=2)


def single_law_partition() -> Partition:
    """An mp-QP whose constraint is never active over the box: one region, one law."""
    return solve(
        MPQP(H=[[1.0]], F=[[1.0]], G=[[1.0]], w=[100.0], S=[[0.0]], theta_lb=[-1.0], theta_ub=[1.0])
    )


def random_inside(partition: Partition, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Uniform points of the box and, per point, which regions contain it (within 1e-9)."""
    rng = np.random.default_rng(seed)
    thetas = rng.uniform(partition.theta_lb, partition.theta_ub, size=(n, partition.K.shape[2]))
    return thetas, contains_matrix(partition.A, partition.b, partition.row_offsets, thetas, 1e-9)


def test_tree_law_is_exact_inside(partition: Partition, tree) -> None:
    thetas, inside = random_inside(partition, SAMPLES, seed=0)
    checked = 0
    for j in np.flatnonzero(inside.any(axis=0)):
        regions = np.flatnonzero(inside[:, j])
        leaf = tree.leaf(thetas[j])
        candidates = tree.leaf_regions[tree.leaf_offsets[leaf] : tree.leaf_offsets[leaf + 1]]
        # The leaf holds the law of a region containing theta, and lists such a region.
        assert np.any(tree.tables.region_law[regions] == tree.leaf_law[leaf])
        assert np.intersect1d(regions, candidates).size > 0
        ref = partition.K[regions, :2] @ thetas[j] + partition.c[regions, :2]
        assert np.min(np.max(np.abs(ref - tree.law(thetas[j])), axis=1)) <= 1e-12
        checked += 1
    assert checked > SAMPLES // 2


def test_tree_layout(tree) -> None:
    assert tree.unresolved_leaves == 0
    n_int = tree.n_internal
    # Breadth-first: every child comes after its parent, the root is node 0.
    parents = np.repeat(np.arange(n_int), 2)
    assert np.all(tree.node_children.ravel() > parents)
    assert sorted(tree.node_children.ravel()) == list(range(1, n_int + tree.n_leaves))
    # Leaves list regions of their own law only, and the depth statistics add up.
    for leaf in range(tree.n_leaves):
        regions = tree.leaf_regions[tree.leaf_offsets[leaf] : tree.leaf_offsets[leaf + 1]]
        assert regions.size >= 1
        assert np.all(tree.tables.region_law[regions] == tree.leaf_law[leaf])
    assert tree.depth_max <= n_int
    assert 1 <= tree.depth_mean <= tree.depth_max
    assert tree.build_seconds > 0
    assert np.linalg.norm(tree.hyperplanes[:, :-1], axis=1) == pytest.approx(1.0)


def test_tree_is_deterministic(partition: Partition, tree) -> None:
    again = build_tree(partition, nu=2)
    for name in ("hyperplanes", "node_hyperplane", "node_children", "leaf_law", "leaf_regions"):
        np.testing.assert_array_equal(getattr(again, name), getattr(tree, name))


def test_compact_tables_keep_regions_and_laws(partition: Partition, tree) -> None:
    t = tree.tables
    assert t.n_laws < partition.n_regions
    assert t.rows.shape[0] < partition.A.shape[0]  # the box rows went
    laws = np.concatenate([partition.K[:, :2], partition.c[:, :2, None]], axis=2)
    assert np.max(np.abs(t.laws[t.region_law] - laws)) <= 1e-10
    assert t.law_error <= 1e-10
    # Without its box rows a region still holds exactly the same points of the box.
    thetas, inside = random_inside(partition, 2000, seed=1)
    compact = contains_matrix(t.rows[:, :-1], t.rows[:, -1], t.row_offsets, thetas, 1e-9)
    np.testing.assert_array_equal(compact, inside)


def test_single_law_gives_a_single_leaf() -> None:
    p = single_law_partition()
    tree = build_tree(p)
    assert (tree.n_internal, tree.n_leaves, tree.depth_max) == (0, 1, 0)
    assert tree.law(np.array([0.3])) == pytest.approx(-0.3)


def test_saturated_laws_are_shared() -> None:
    # The double integrator's saturated regions (u = +-1) collapse onto two laws; their gains are
    # zero up to the round-off of z = K theta + c (~1e-16).
    p = solve(examples.double_integrator(5))
    t = compact_partition(p, nu=1)
    constant = np.all(np.abs(t.laws[:, 0, :-1]) <= 1e-12, axis=1)
    assert sorted(t.laws[constant, 0, -1]) == pytest.approx([-1.0, 1.0])
    assert np.count_nonzero(np.isin(t.region_law, np.flatnonzero(constant))) > 2


def test_nu_is_checked(partition: Partition) -> None:
    with pytest.raises(ValueError, match="nu must be"):
        compact_partition(partition, nu=0)


def test_leaf_check_tells_inside_from_outside(partition: Partition, tree) -> None:
    thetas, _ = random_inside(partition, 3000, seed=2)
    worst = np.maximum.reduceat(thetas @ partition.A.T - partition.b, partition.row_offsets[:-1], 1)
    depth = -worst.min(axis=1)  # > 0 inside the partition
    inside = np.array([tree.contains(x) for x in thetas])
    assert np.all(inside[depth > 1e-7]) and not np.any(inside[depth < -1e-7])
    assert np.count_nonzero(depth < -1e-7) > 0
    # Only outer facets are checked: far fewer rows than the regions have.
    assert tree.outer_rows.shape[0] < tree.tables.rows.shape[0] // 10


def test_work_budget_stops_the_construction(partition: Partition, tree) -> None:
    assert tree.region_visits >= partition.n_regions
    with pytest.raises(TreeTooLargeError, match="region visits"):
        build_tree(partition, nu=2, max_region_visits=tree.region_visits - 1)
    again = build_tree(partition, nu=2, max_region_visits=tree.region_visits)
    np.testing.assert_array_equal(again.node_children, tree.node_children)
