"""The partition format, point location and the independent referee."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import pytest

from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP, MPQPError
from tiltgen.explicit.partition import Partition, load_partition, save_partition
from tiltgen.explicit.polytope import reverse_row_pairs
from tiltgen.explicit.solver import solve
from tiltgen.explicit.solver.adjacency import Hints, facet_adjacency
from tiltgen.explicit.verify import check_samples, verify


@pytest.fixture(scope="module")
def hand_1d():
    p = examples.hand_1d()
    return p, solve(p, progress=False)


def test_save_load_round_trip(tmp_path, hand_1d):
    _, part = hand_1d
    path = save_partition(part, tmp_path / "out")
    assert path.name == "partition.npz"
    back = load_partition(tmp_path / "out")
    for f in dataclasses.fields(Partition):
        if f.name != "meta":
            np.testing.assert_array_equal(getattr(part, f.name), getattr(back, f.name))
    assert back.meta == {**part.meta, "partition_hash": part.content_hash()}
    assert back.unmodified and part.unmodified
    assert sorted(p.name for p in path.parent.iterdir()) == ["partition.npz"]


def test_load_errors(tmp_path):
    with pytest.raises(MPQPError, match="cannot read"):
        load_partition(tmp_path)
    np.savez(tmp_path / "partition.npz", K=np.zeros((1, 1, 1)))
    with pytest.raises(MPQPError, match="not a partition"):
        load_partition(tmp_path)


def test_locate_and_evaluate(hand_1d):
    _, part = hand_1d
    regions = {part.active_set(i): i for i in range(part.n_regions)}
    assert part.locate(np.array([-1.5])) == regions[(0,)]
    assert part.locate(np.array([0.2])) == regions[()]
    assert part.locate(np.array([1.5])) == regions[(1,)]
    assert part.locate(np.array([2.5])) == -1
    np.testing.assert_allclose(part.evaluate(np.array([0.2])), [-0.2])
    assert part.evaluate(np.array([-3.0])) is None
    # on the boundary theta = 1 both neighbours contain it; the lowest index wins
    assert part.locate(np.array([1.0])) == min(regions[()], regions[(1,)])


def test_verify_passes_and_detects_errors(hand_1d):
    p, part = hand_1d
    report = verify(part, p, samples=500)
    assert report.passed and report.samples == 500 and report.feasible == 500
    assert report.max_abs_error < 1e-12

    drop = _only_regions(part, [i for i in range(part.n_regions) if part.active_set(i) != (0,)])
    bad = verify(drop, p, samples=500)
    assert bad.holes > 0 and not bad.passed

    c = np.array(part.c)
    c[0] += 1e-3
    wrong = verify(dataclasses.replace(part, c=c), p, samples=500)
    assert wrong.max_abs_error == pytest.approx(1e-3) and not wrong.passed


def test_verify_counts_overlaps_and_infeasible_claims():
    # one region claiming the whole box with law z = 0
    box = np.array([-1.0]), np.array([1.0])
    whole = Partition(
        theta_lb=box[0],
        theta_ub=box[1],
        K=np.zeros((2, 1, 1)),
        c=np.array([[0.0], [1.0]]),
        A=np.array([[1.0], [-1.0], [1.0], [-1.0]]),
        b=np.array([1.0, 1.0, 1.0, 1.0]),
        row_offsets=[0, 2, 4],
        active_sets=np.zeros(0),
        active_set_offsets=[0, 0, 0],
        adjacency=np.zeros(0),
        adjacency_offsets=[0, 0, 0],
        interior_points=np.zeros((2, 1)),
    )
    # z >= 0 and z <= theta: infeasible for theta < 0
    p = MPQP(
        H=[[1.0]], F=[[0.0]], G=[[1.0], [-1.0]], w=[0.0, 0.0], S=[[1.0], [0.0]],
        theta_lb=box[0], theta_ub=box[1],
    )  # fmt: skip
    report = verify(whole, p, samples=400)
    assert report.infeasible_but_claimed > 100
    assert report.overlaps_with_different_laws > 100
    assert not report.passed


def test_check_samples_referees_a_law_from_elsewhere(hand_1d):
    """check_samples takes any piecewise-affine law in arrays (another tool's solution): the
    partition's own arrays pass; without a region's rows it has holes, with a law moved it
    fails by that much."""
    p, part = hand_1d

    class Law(NamedTuple):
        A: np.ndarray
        b: np.ndarray
        row_offsets: np.ndarray
        K: np.ndarray
        c: np.ndarray

    law = Law(part.A, part.b, part.row_offsets, part.K, part.c)
    assert check_samples(law, p, 400).passed
    keep = [i for i in range(part.n_regions) if part.active_set(i) != (0,)]
    rows = [np.arange(part.row_offsets[i], part.row_offsets[i + 1]) for i in keep]
    holes = check_samples(
        Law(
            part.A[np.concatenate(rows)],
            part.b[np.concatenate(rows)],
            np.concatenate(([0], np.cumsum([r.size for r in rows]))),
            part.K[keep],
            part.c[keep],
        ),
        p,
        400,
    )
    assert holes.holes > 0 and not holes.passed
    moved = check_samples(law._replace(c=part.c + 1e-3), p, 400)
    assert moved.max_abs_error == pytest.approx(1e-3) and not moved.passed
    # The middle region shrunk to |theta| <= 0.95: a point of the gaps is in no region, but
    # within tol = 0.1 of its neighbour (whose law is 0.05 off at most there), so no hole;
    # with tol = 0.01 the gaps are holes.
    middle = next(i for i in range(part.n_regions) if part.active_set(i) == ())
    b = part.b.copy()
    b[part.row_offsets[middle] : part.row_offsets[middle + 1]] -= 0.05
    gaps = law._replace(b=b)
    wide = check_samples(gaps, p, 1000, tol=0.1)
    assert wide.passed and wide.holes == 0 and 0.0 < wide.max_abs_error <= 0.05
    narrow = check_samples(gaps, p, 1000, tol=0.01)
    assert narrow.holes > 0 and not narrow.passed


def test_verify_size_mismatch(hand_1d):
    _, part = hand_1d
    report = verify(part, examples.hand_2d(), samples=10)
    assert not report.passed and report.artifact[0].startswith("sizes:")


def _only_regions(part: Partition, keep: list[int]) -> Partition:
    """A copy of ``part`` with only the regions ``keep`` (adjacency dropped)."""
    rows = [np.arange(part.row_offsets[i], part.row_offsets[i + 1]) for i in keep]
    sizes = [r.size for r in rows]
    acts = [part.active_set(i) for i in keep]
    return Partition(
        theta_lb=part.theta_lb,
        theta_ub=part.theta_ub,
        K=part.K[keep],
        c=part.c[keep],
        A=part.A[np.concatenate(rows)],
        b=part.b[np.concatenate(rows)],
        row_offsets=np.concatenate([[0], np.cumsum(sizes)]),
        active_sets=np.array([j for a in acts for j in a]),
        active_set_offsets=np.concatenate([[0], np.cumsum([len(a) for a in acts])]),
        adjacency=np.zeros(0),
        adjacency_offsets=np.zeros(len(keep) + 1),
        interior_points=part.interior_points[keep],
    )


def _boxes(lb: list[float], ub: list[float], boxes: list[tuple[list, list]]) -> Partition:
    """A partition of axis-aligned boxes ``(lo, hi)`` in the box ``lb, ub`` (law z = 0), each with
    its minimal rows (box faces included where they are faces of the parameter box)."""
    nth = len(lb)
    A, b, sizes = [], [], []
    for lo, hi in boxes:
        for j in range(nth):
            A += [np.eye(nth)[j], -np.eye(nth)[j]]
            b += [hi[j], -lo[j]]
        sizes.append(2 * nth)
    return Partition(
        theta_lb=np.array(lb, float),
        theta_ub=np.array(ub, float),
        K=np.zeros((len(boxes), 1, nth)),
        c=np.zeros((len(boxes), 1)),
        A=np.array(A),
        b=np.array(b, float),
        row_offsets=np.concatenate([[0], np.cumsum(sizes)]),
        active_sets=np.zeros(0),
        active_set_offsets=np.zeros(len(boxes) + 1),
        adjacency=np.zeros(0),
        adjacency_offsets=np.zeros(len(boxes) + 1),
        interior_points=np.array([0.5 * (np.array(lo) + np.array(hi)) for lo, hi in boxes]),
    )


def _adjacency(part: Partition, points: np.ndarray | None = None) -> list[set[int]]:
    """The adjacency, with ``points`` (rows x nth, NaN where unknown) on the rows' facets."""
    hints = None
    if points is not None:
        rows = np.isfinite(points).all(axis=1).nonzero()[0]
        hints = Hints(rows, points[rows])
    flat, offsets = facet_adjacency(
        part.A, part.b, part.row_offsets, part.theta_lb, part.theta_ub, hints=hints
    )
    out = [set(flat[offsets[i] : offsets[i + 1]].tolist()) for i in range(part.n_regions)]
    for i, s in enumerate(out):  # symmetric, sorted, never a region with itself
        assert i not in s and all(i in out[j] for j in s)
        assert flat[offsets[i] : offsets[i + 1]].tolist() == sorted(s)
    return out


def test_adjacency_1d():
    part = _boxes([-1.0], [2.0], [([-1.0], [0.0]), ([0.0], [0.5]), ([0.5], [2.0])])
    assert _adjacency(part) == [{1}, {0, 2}, {1}]


def test_adjacency_facet_shared_by_two_neighbours_2d():
    # Region 0's facet theta1 = 0 is shared by regions 1 and 2 (a witness finds one of them);
    # region 3, beyond theta1 = 0.5, meets both of those but not 0.
    part = _boxes(
        [-1.0, -1.0],
        [1.0, 1.0],
        [
            ([-1.0, -1.0], [0.0, 1.0]),
            ([0.0, -1.0], [0.5, 0.2]),
            ([0.0, 0.2], [0.5, 1.0]),
            ([0.5, -1.0], [1.0, 1.0]),
        ],
    )
    assert _adjacency(part) == [{1, 2}, {0, 2, 3}, {0, 1, 3}, {1, 2}]


def test_adjacency_corners_are_not_facets_2d():
    # four quadrants: the diagonal ones share only the centre point
    quads = [([-1.0, -1.0], [0.0, 0.0]), ([0.0, -1.0], [1.0, 0.0])]
    quads += [([-1.0, 0.0], [0.0, 1.0]), ([0.0, 0.0], [1.0, 1.0])]
    part = _boxes([-1.0, -1.0], [1.0, 1.0], quads)
    assert _adjacency(part) == [{1, 2}, {0, 3}, {0, 3}, {1, 2}]


@pytest.mark.parametrize("with_hints", [False, True])
def test_adjacency_3d(with_hints):
    # 0 = {x <= 0}: its facet x = 0 is shared by 1, 2 and 3; 1's facet y = 0 by 2 and 3 (which
    # share z = 0). Beyond x = 0.5, 4 meets 1 and 5; 5 meets 2, 3 and 4. Region 1 and 5, 2 and
    # 4, 3 and 4 meet along edges only.
    part = _boxes(
        [-1.0, -1.0, -1.0],
        [1.0, 1.0, 1.0],
        [
            ([-1.0, -1.0, -1.0], [0.0, 1.0, 1.0]),
            ([0.0, -1.0, -1.0], [0.5, 0.0, 1.0]),
            ([0.0, 0.0, -1.0], [0.5, 1.0, 0.0]),
            ([0.0, 0.0, 0.0], [0.5, 1.0, 1.0]),
            ([0.5, -1.0, -1.0], [1.0, 0.0, 1.0]),
            ([0.5, 0.0, -1.0], [1.0, 1.0, 1.0]),
        ],
    )
    hints = None
    if with_hints:  # a point of each facet, on its corner: a ridge, where no ball fits
        hints = np.repeat(part.interior_points, np.diff(part.row_offsets), axis=0)
        hints = np.where(part.A > 0, part.b[:, None] * part.A, hints)
    expected = [{1, 2, 3}, {0, 2, 3, 4}, {0, 1, 3, 5}, {0, 1, 2, 5}, {1, 5}, {2, 3, 4}]
    assert _adjacency(part, hints) == expected


@pytest.mark.parametrize("window", [1, 7, None])
def test_reverse_row_pairs_finds_all(window, monkeypatch):
    """All pairs, whatever the number of window entries compared at a time (one u at a time
    up to all at once)."""
    from tiltgen.explicit import polytope

    if window is not None:
        monkeypatch.setattr(polytope, "_WINDOW_ENTRIES", window)
    rng = np.random.default_rng(3)
    rows = rng.standard_normal((300, 4))
    rows[100:150] = -rows[:50] + 1e-8 * rng.standard_normal((50, 4))  # partners
    rows[150:160] = -rows[:10]  # a second partner for some
    rows[160:170] = -rows[10:20] + 1e-4  # near misses
    u, v = reverse_row_pairs(rows, 1e-6)
    gap = np.linalg.norm(rows[:, None, :] + rows[None, :, :], axis=2)
    expected = set(zip(*np.nonzero(gap <= 1e-6), strict=True))
    assert set(zip(u.tolist(), v.tolist(), strict=True)) == expected
    assert len(expected) == 2 * (50 + 10)  # both orders, near misses excluded
    # With a key: the pairs whose keys are close, in the same order, including rows taken in
    # both orientations (projections near zero along the orienting direction).
    from tiltgen.explicit.polytope import _KEY_SEED, _directions

    d = _directions(4, _KEY_SEED)[:, 0]
    rows[170] -= (rows[170] @ d) * d  # on the orienting direction's zero
    rows[171] = -rows[170]
    u, v = reverse_row_pairs(rows, 1e-6)
    assert len(u) == len(expected) + 2
    key = rng.standard_normal(300)
    key[171] = key[170]
    key[100:150] = key[:50] + 1e-3 * rng.standard_normal(50)
    second = key + 1e-3 * rng.standard_normal(300)  # close for most pairs key_tol keeps
    for key_tol in (1e-4, 1e-3, 10.0):
        ku, kv = reverse_row_pairs(rows, 1e-6, key, key_tol)
        wanted = np.abs(key[u] - key[v]) <= key_tol
        np.testing.assert_array_equal(ku, u[wanted])
        np.testing.assert_array_equal(kv, v[wanted])
        group = np.arange(300) // 7  # each pair once, ordered by group (rows 0-6 share one)
        once = wanted & (group[u] < group[v])
        for with_key in (key, None):
            ou, ov = reverse_row_pairs(rows, 1e-6, with_key, key_tol, once_by=group)
            if with_key is None:
                once = group[u] < group[v]
            np.testing.assert_array_equal(ou, u[once])
            np.testing.assert_array_equal(ov, v[once])
        assert (170, 171) in set(zip(ku.tolist(), kv.tolist(), strict=True))
        # Keys in columns: searched along the first, the pairs within key_tol in every one.
        keys = np.column_stack((key, second))
        both = wanted & (np.abs(second[u] - second[v]) <= key_tol)
        cu, cv = reverse_row_pairs(rows, 1e-6, keys, key_tol, once_by=group)
        np.testing.assert_array_equal(cu, u[both & (group[u] < group[v])])
        np.testing.assert_array_equal(cv, v[both & (group[u] < group[v])])
    assert 0 < np.count_nonzero(np.abs(key[u] - key[v]) <= 1e-3) < u.size
    # A single row on the negative side of the orienting direction: no query row at all.
    lone = rows[:1] * (-1.0 if rows[0] @ d > 0 else 1.0)
    for lone_key in (None, key[:1]):
        eu, ev = reverse_row_pairs(lone, 1e-6, lone_key, 1e-3, once_by=group[:1])
        assert eu.size == ev.size == 0


@pytest.mark.parametrize("max_entries", [256, 256 * 7, 256 * 40, 10**9])
def test_contains_matrix_in_blocks_of_regions(max_entries):
    """Regions in blocks of rows (one region per block up to all at once), regions without rows
    (the box) among them, many points and a few (larger blocks): the containment of all at
    once."""
    from tiltgen.explicit.polytope import _contains_block, contains_matrix

    rng = np.random.default_rng(5)
    sizes = rng.integers(0, 9, size=60)
    sizes[[0, 17, 59]] = 0
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    A = rng.standard_normal((offsets[-1], 3))
    b = rng.uniform(0.2, 1.5, size=offsets[-1])
    thetas = rng.uniform(-1.0, 1.0, size=(500, 3))
    whole = _contains_block(A, b, offsets, thetas, 1e-9, 10**9)
    assert whole.any() and not whole.all()
    for i in range(sizes.size):  # the definition (an empty region at the end cut the last one)
        lo, hi = offsets[i], offsets[i + 1]
        inside = (A[lo:hi] @ thetas.T - b[lo:hi, None] <= 1e-9).all(axis=0)
        np.testing.assert_array_equal(whole[i], inside, err_msg=f"region {i}")
    for n in (500, 3):
        blocked = contains_matrix(A, b, offsets, thetas[:n], 1e-9, max_entries=max_entries)
        np.testing.assert_array_equal(blocked, whole[:, :n])
