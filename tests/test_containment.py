"""The containment strategies of the exploration give the answers of the plain loop over regions."""

from __future__ import annotations

import numpy as np
import pytest

from tiltgen.explicit import examples
from tiltgen.explicit.partition import Partition
from tiltgen.explicit.solver import containment, solve
from tiltgen.explicit.solver.containment import Pairs, PlainContainment, TunedContainment
from tiltgen.explicit.solver.region_store import Region, RegionStore

TOL = 2e-7

PROBLEMS = {
    "hand_2d": examples.hand_2d,
    "dual_degenerate": examples.dual_degenerate,
    "double_integrator_N5": lambda: examples.double_integrator(5),
    "random_4x2_unstable": lambda: examples.random_system(4, 2, 3, seed=2, unstable=True),
    "near_rows": examples.near_parameter_rows,
}


@pytest.fixture(scope="module", params=list(PROBLEMS), ids=list(PROBLEMS))
def partition(request) -> Partition:
    return solve(PROBLEMS[request.param](), progress=False)


def _store(part: Partition) -> RegionStore:
    """The partition's regions as the exploration stores them (containment is the same in any
    coordinates)."""
    store = RegionStore(part.theta_lb.size)
    for i in range(part.n_regions):
        A, b = part.region(i)
        box, on = np.zeros(0, dtype=np.int16), np.full_like(A, np.nan)
        toggle = np.full(b.size, -1, dtype=np.int32)  # not known from the partition
        store.add(Region(part.active_set(i), A, b, toggle, box, on, part.interior_points[i]))
    return store


def _points(part: Partition, n: int, seed: int) -> np.ndarray:
    """Random points of the box (a share of them outside every region for the MPC examples) and
    the regions' interior points."""
    rng = np.random.default_rng(seed)
    box = rng.uniform(part.theta_lb, part.theta_ub, size=(n, part.theta_lb.size))
    return np.vstack([box, part.interior_points])


@pytest.mark.parametrize("n", [5, 63, 64, 500])
def test_in_any_strategies_match_the_plain_loop(partition: Partition, n: int) -> None:
    store = _store(partition)
    points = _points(partition, n, seed=n)
    plain = PlainContainment(store, TOL).in_any(points)
    assert plain[-partition.n_regions :].all()  # the interior points
    for strategy in (containment.any_by_region, containment.any_all_rows):
        np.testing.assert_array_equal(strategy(store, points, TOL), plain, strategy.__name__)
    np.testing.assert_array_equal(TunedContainment(store, TOL).in_any(points), plain)
    empty = np.zeros((0, partition.theta_lb.size))
    assert TunedContainment(store, TOL).in_any(empty).shape == (0,)


@pytest.mark.parametrize("n_pairs", [3, 7, 8, 200, 20_000])
def test_in_pairs_strategies_match_the_plain_loop(partition: Partition, n_pairs: int) -> None:
    store = _store(partition)
    points = _points(partition, 300, seed=n_pairs)
    rng = np.random.default_rng(n_pairs)
    index = rng.integers(0, points.shape[0], size=n_pairs)
    regions = rng.integers(0, len(store), size=n_pairs)
    # Every other pair is a region and its interior point, so that both answers occur.
    index[::2] = points.shape[0] - len(store) + regions[::2]
    pairs = Pairs(index, regions)
    plain = PlainContainment(store, TOL).in_pairs(points, pairs)
    assert plain.any() and (n_pairs < 8 or not plain.all())
    for strategy in (containment.pairs_gathered, containment.pairs_by_region):
        np.testing.assert_array_equal(strategy(store, points, pairs, TOL), plain, strategy.__name__)
    np.testing.assert_array_equal(TunedContainment(store, TOL).in_pairs(points, pairs), plain)


def test_covered_near_finds_only_containing_regions(partition: Partition) -> None:
    """Near an active set, a point is found covered only by a region that contains it, and
    always by its own region."""
    store = _store(partition)
    points = _points(partition, 400, seed=1)
    plain = PlainContainment(store, TOL)
    rng = np.random.default_rng(2)
    actives = [store.regions[j].active for j in rng.integers(0, len(store), size=400)]
    actives += [r.active for r in store.regions]  # the interior points' own sets
    for test in (plain, TunedContainment(store, TOL)):
        near = containment.covered_near(store, test, points, actives)
        assert not (near & ~plain.in_any(points)).any()
        assert near[-len(store) :].all()


def _graph_steps(store, start: int) -> dict[int, int]:
    """Breadth-first steps from region ``start`` along the store's graph (the definition)."""
    indptr, indices = store.graph()
    steps, frontier = {start: 0}, [start]
    while frontier:
        nxt = []
        for j in frontier:
            for k in indices[indptr[j] : indptr[j + 1]].tolist():
                if k not in steps:
                    steps[k] = steps[j] + 1
                    nxt.append(k)
        frontier = nxt
    return steps


def test_store_graph_links_the_sets_one_constraint_apart() -> None:
    part = solve(examples.double_integrator(5), progress=False)
    store = _store(part)
    indptr, indices = store.graph()
    for j, region in enumerate(store.regions):
        expected = sorted(store.near(region.active))
        assert sorted(indices[indptr[j] : indptr[j + 1]].tolist()) == expected
        for k in expected:  # symmetric
            assert j in indices[indptr[k] : indptr[k + 1]].tolist()


def test_covered_near_rings_reach_exactly_that_many_steps() -> None:
    """A region's interior point searched from a region s graph steps away is found with s
    rings (the first ring is the sets one constraint apart) and not with fewer."""
    part = solve(examples.double_integrator(5), progress=False)
    store = _store(part)
    points = part.interior_points
    steps = _graph_steps(store, 0)
    far = max(steps.values())
    assert far >= 3
    for rings in range(1, far + 2):
        actives = [store.regions[0].active] * len(store)
        found = containment.covered_near(
            store, TunedContainment(store, TOL), points, actives, rings
        )
        reach = np.array([steps.get(j, far + 9) <= rings for j in range(len(store))])
        # An interior point lies in its own region alone.
        np.testing.assert_array_equal(found, reach, err_msg=f"{rings} rings")


def test_a_region_without_rows_besides_the_box_contains_every_point():
    """A single law over the whole box leaves a region with no rows of its own (its box facets
    are kept apart): every strategy finds every point of the box in it."""
    part = solve(examples.double_integrator(5), progress=False)
    store = _store(part)
    empty = np.zeros((0, part.theta_lb.size))
    toggle, box = np.zeros(0, np.int32), np.zeros(0, np.int16)
    store.add(Region((99,), empty, np.zeros(0), toggle, box, empty, part.interior_points[0]))
    points = _points(part, 300, seed=4)
    last = len(store) - 1
    for strategy in (containment.any_by_region, containment.any_all_rows):
        assert strategy(store, points, TOL).all(), strategy.__name__
    pairs = Pairs(np.arange(points.shape[0]), np.full(points.shape[0], last))
    for strategy in (containment.pairs_gathered, containment.pairs_by_region):
        assert strategy(store, points, pairs, TOL).all(), strategy.__name__
    assert PlainContainment(store, TOL).in_pairs(points, pairs).all()


@pytest.fixture(scope="module", params=["double_integrator_N5", "random_4x2_unstable"])
def explored(request) -> RegionStore:
    """The regions as an exploration stored them (with the constraint across each facet)."""
    from tiltgen.explicit.solver import exploration

    kept = {}
    release = exploration.Explorer.release

    def keeping(self):
        kept["store"] = self.store
        release(self)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(exploration.Explorer, "release", keeping)
        solve(PROBLEMS[request.param](), progress=False)
    return kept["store"]


def test_across_is_the_region_with_the_rows_constraint_exchanged(explored: RegionStore) -> None:
    across, (_, offsets) = explored.across(), explored.rows()
    assert across.size == offsets[-1] and (across >= 0).any()
    for j, region in enumerate(explored.regions):
        for row, c in enumerate(region.toggle.tolist()):
            other = tuple(sorted(set(region.active) ^ {c})) if c >= 0 else None
            expected = explored.by_active.get(other, -1) if other is not None else -1
            assert across[offsets[j] + row] == expected


def test_walk_across_finds_points_only_where_they_are_and_steps_to_neighbours(
    explored: RegionStore,
) -> None:
    """From region 0, a walk of s steps finds a point only if a region within s - 1 graph steps
    contains it (each step crosses to a neighbour), and reaches nearly all regions' interior
    points."""
    store = explored
    rng = np.random.default_rng(5)
    interior = np.array([r.center for r in store.regions])
    points = np.vstack([interior, rng.uniform(-1.0, 1.0, size=(500, store.nf))])
    plain = PlainContainment(store, TOL)
    steps = _graph_steps(store, 0)
    far = max(steps.values())
    # Per point, the fewest graph steps from region 0 to a region containing it.
    every, nearest = np.arange(len(store)), np.full(points.shape[0], far + 9)
    for k in range(points.shape[0]):
        inside = plain.in_pairs(points, Pairs(np.full(len(store), k), every))
        nearest[k] = min((steps.get(j, far + 9) for j in every[inside]), default=far + 9)
    start = np.zeros(points.shape[0], dtype=np.intp)
    found = {}
    for walk in (1, 2, 3, far + 1, 16):
        found[walk] = containment.walk_across(store, TOL, points, start, walk)
        assert not (found[walk] & (nearest >= walk)).any(), walk
    assert far >= 3 and found[2].sum() < found[far + 1].sum()
    assert found[16][: len(store)].sum() >= 0.9 * len(store)


def test_covered_near_with_a_walk_finds_more_and_only_containing_regions(
    explored: RegionStore,
) -> None:
    store = explored
    rng = np.random.default_rng(6)
    points = rng.uniform(-1.0, 1.0, size=(800, store.nf))
    actives = [store.regions[0].active] * points.shape[0]
    test = TunedContainment(store, TOL)
    plain = containment.covered_near(store, test, points, actives, rings=1)
    walked = containment.covered_near(store, test, points, actives, rings=1, walk=16)
    assert not (plain & ~walked).any()
    assert walked.sum() > plain.sum()
    assert not (walked & ~PlainContainment(store, TOL).in_any(points)).any()
