"""The partition format, point location and the independent referee."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP, MPQPError
from tiltgen.explicit.partition import Partition, load_partition, save_partition
from tiltgen.explicit.polytope import reverse_row_pairs
from tiltgen.explicit.solver import solve
from tiltgen.explicit.solver.adjacency import facet_adjacency
from tiltgen.explicit.verify import verify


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


def _adjacency(part: Partition, hints: np.ndarray | None = None) -> list[set[int]]:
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


def test_reverse_row_pairs_finds_all():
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
