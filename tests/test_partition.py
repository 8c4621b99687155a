"""The partition format, point location and the independent referee."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tiltgen import examples
from tiltgen.mpqp import MPQP, MPQPError
from tiltgen.partition import Partition, load_partition, save_partition, verify
from tiltgen.solver import solve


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
    assert back.meta == part.meta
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
    with pytest.raises(MPQPError, match="different sizes"):
        verify(part, examples.hand_2d(), samples=10)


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
