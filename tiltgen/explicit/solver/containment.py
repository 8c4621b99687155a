"""Which regions of a :class:`~.region_store.RegionStore` contain which points (within ``tol``).

:class:`PlainContainment` is the definition, a straightforward loop over regions;
:class:`TunedContainment` gives the same answers faster, choosing by problem size among the
strategies below (one matrix product per region, all rows at once, gathered rows of given
(point, region) pairs, ...). Both answer "is a point in any region" (:meth:`in_any`) and "is each
point in its given region" (:meth:`in_pairs`); :func:`covered_near` looks for each point only
among the regions of an active set and its neighbours.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple, Protocol

import numpy as np

from tiltgen.explicit.polytope import concatenated_ranges, contains_matrix
from tiltgen.explicit.solver.region_store import RegionStore

# Speed tuning, not tolerances: the thresholds that choose among equivalent strategies.
# Matrix products up to this many multiply-adds run on one thread in OpenBLAS; on a loaded
# machine a threaded product leaves a worker spinning for a while after it returns.
_BLAS_SERIAL_FLOPS = 1 << 18
# From this many points on, containment in any region is tested region by region.
_REGION_BY_REGION = 64
# Below this many (point, region) pairs, they are tested one by one.
_PAIRS_BATCHED = 8
# Batched pairs go in chunks of at most this many gathered rows (bounded copies).
_GATHERED_ROWS = 1 << 16
# The graph search of covered_near goes through the points in blocks of this many (bounded
# pair arrays: a point meets a few hundred regions within three steps).
_RING_POINTS = 2048
# Beyond this many gathered row entries per region met, batched pairs are tested region by
# region: one product per region costs about as much as gathering 2000-4000 entries (measured
# on the default problem's and the unreduced M = 2's coverage checks).
_GATHER_PER_REGION = 3000


class Pairs(NamedTuple):
    """(point, region) pairs: point ``index[k]`` with region ``regions[k]``."""

    index: np.ndarray
    regions: np.ndarray


class Containment(Protocol):
    """Containment of points (rows) in the regions of a store, within a tolerance."""

    def in_any(self, points: np.ndarray) -> np.ndarray:
        """Per point: whether a region contains it."""
        ...

    def in_pairs(self, points: np.ndarray, pairs: Pairs) -> np.ndarray:
        """Per pair: whether its region contains its point."""
        ...


class PlainContainment:
    """The definition of :class:`Containment`: every region's ``max(A t - b) <= tol``."""

    def __init__(self, store: RegionStore, tol: float) -> None:
        self.store, self.tol = store, tol

    def in_any(self, points: np.ndarray) -> np.ndarray:
        regions = range(len(self.store))
        return np.array([any(self._inside(t, j) for j in regions) for t in points], dtype=bool)

    def in_pairs(self, points: np.ndarray, pairs: Pairs) -> np.ndarray:
        each = zip(pairs.index.tolist(), pairs.regions.tolist(), strict=True)
        return np.array([self._inside(points[k], j) for k, j in each], dtype=bool)

    def _inside(self, t: np.ndarray, j: int) -> bool:
        region = self.store.regions[j]
        return bool((region.A @ t - region.b).max(initial=-np.inf) <= self.tol)


class TunedContainment(PlainContainment):
    """:class:`Containment` by the fastest of the strategies for the size at hand.

    Many points are tested region by region (:func:`any_by_region`), a few against all regions'
    rows at once (:func:`any_all_rows`). A few pairs are tested one by one (the plain loop);
    more with all their rows gathered in one pass
    (:func:`pairs_gathered`, which costs about as much as eight single tests), or, where that
    would gather many rows per region (large regions, many points each), with one product per
    region (:func:`pairs_by_region`).
    """

    def in_any(self, points: np.ndarray) -> np.ndarray:
        strategy = any_by_region if points.shape[0] >= _REGION_BY_REGION else any_all_rows
        return strategy(self.store, points, self.tol)

    def in_pairs(self, points: np.ndarray, pairs: Pairs) -> np.ndarray:
        if pairs.index.size < _PAIRS_BATCHED:
            return super().in_pairs(points, pairs)
        rows, offsets = self.store.rows()
        gathered = int(np.diff(offsets)[pairs.regions].sum()) * rows.shape[1]
        met = np.count_nonzero(np.bincount(pairs.regions, minlength=len(self.store)))
        if gathered > _GATHER_PER_REGION * met:
            return pairs_by_region(self.store, points, pairs, self.tol)
        return pairs_gathered(self.store, points, pairs, self.tol)


def covered_near(
    store: RegionStore,
    containment: Containment,
    points: np.ndarray,
    actives: Sequence[tuple[int, ...]],
    rings: int = 1,
) -> np.ndarray:
    """Per point (rows): whether a region contains it among those of its active set
    ``actives[k]`` (the QP's, or the set across a facet), of the sets differing from it by
    one constraint (:meth:`RegionStore.near`) and, for ``rings`` > 1, of the regions up to
    ``rings - 1`` further steps away along :meth:`RegionStore.graph`.

    Witnesses and samples nearly always lie there, which saves scanning every region: the region
    of the set itself is tried for all points at once, then the others ring by ring for the
    points still open. The work is the pairs tried, whatever the number of regions.
    """
    out = np.zeros(points.shape[0], dtype=bool)
    own = [store.by_active.get(active, -1) for active in actives]
    index = [k for k, j in enumerate(own) if j >= 0]
    tried_index, tried_regions = list(index), [own[k] for k in index]
    if index:
        _mark(out, containment, points, index, tried_regions)
    index, regions = [], []
    for k, (active, hit) in enumerate(zip(actives, out.tolist(), strict=True)):
        if not hit:
            near = store.near(active)
            index.extend([k] * len(near))
            regions.extend(near)
    if index:
        _mark(out, containment, points, index, regions)
    if rings > 1:
        tried = Pairs(
            np.array(tried_index + index, dtype=np.intp),
            np.array(tried_regions + regions, dtype=np.intp),
        )
        _search_rings(out, store, containment, points, tried, rings - 1)
    return out


def _search_rings(
    out: np.ndarray,
    store: RegionStore,
    containment: Containment,
    points: np.ndarray,
    tried: Pairs,
    rings: int,
) -> None:
    """Set ``out[k]`` where a region ``rings`` or fewer graph steps from the regions ``tried``
    for point ``k`` contains it (points already covered skipped), in blocks of points."""
    indptr, indices = store.graph()
    nr = np.intp(len(store))
    open_ = ~out[tried.index]
    if not open_.any():
        return
    order = np.argsort(tried.index[open_], kind="stable")
    by_point, regions = tried.index[open_][order], tried.regions[open_][order]
    # Blocks of _RING_POINTS open points, each a slice of the pairs sorted by point.
    first = np.flatnonzero(np.diff(by_point, prepend=-1))[::_RING_POINTS]
    for lo, hi in zip(first.tolist(), [*first[1:].tolist(), by_point.size], strict=True):
        k, j = by_point[lo:hi], regions[lo:hi]
        seen = np.unique(k * nr + j)  # sorted pair keys, kept sorted by merging
        for ring in range(rings):
            degree = indptr[j + 1] - indptr[j]
            step, _starts = concatenated_ranges(indptr[j], degree)
            key = np.unique(np.repeat(k, degree) * nr + indices[step])
            # Binary searches in the sorted keys seen, not np.isin and np.union1d: those sort
            # everything seen again at every ring (60 % of the search on the default problem).
            at = np.searchsorted(seen, key)
            key = key[seen[np.minimum(at, seen.size - 1)] != key]
            if not key.size:
                break
            if ring + 1 < rings:
                seen = np.insert(seen, np.searchsorted(seen, key), key)
            k, j = key // nr, key % nr
            hit = containment.in_pairs(points, Pairs(k, j))
            out[k[hit]] = True
            still = ~out[k]
            k, j = k[still], j[still]


def _mark(
    out: np.ndarray,
    containment: Containment,
    points: np.ndarray,
    index: list[int],
    regions: list[int],
) -> None:
    """Set ``out[index[k]]`` where region ``regions[k]`` contains ``points[index[k]]``."""
    pairs = Pairs(np.array(index), np.array(regions))
    out[pairs.index[containment.in_pairs(points, pairs)]] = True


def any_by_region(store: RegionStore, points: np.ndarray, tol: float) -> np.ndarray:
    """:meth:`Containment.in_any` region by region, each point dropped once covered (fewer
    products than all rows times all points)."""
    n = points.shape[0]
    rows, offsets = store.rows()
    if not n or not len(store):
        return np.zeros(n, dtype=bool)
    rest, lifted_T = np.arange(n), np.hstack((points, np.ones((n, 1)))).T.copy()  # (t; 1)
    for lo, hi in zip(offsets[:-1].tolist(), offsets[1:].tolist(), strict=True):
        outside = (rows[lo:hi] @ lifted_T).max(axis=0, initial=-np.inf) > tol
        if not outside.all():
            rest, lifted_T = rest.compress(outside), lifted_T.compress(outside, axis=1)
            if not rest.size:
                break
    out = np.ones(n, dtype=bool)
    out[rest] = False
    return out


def any_all_rows(store: RegionStore, points: np.ndarray, tol: float) -> np.ndarray:
    """:meth:`Containment.in_any` against all regions' rows at once, in chunks of points that
    keep each product on one BLAS thread."""
    n = points.shape[0]
    rows, offsets = store.rows()
    if not n or not len(store):
        return np.zeros(n, dtype=bool)
    inside = contains_matrix(
        rows[:, :-1],
        -rows[:, -1],
        offsets,
        points,
        tol,
        max_entries=_BLAS_SERIAL_FLOPS // rows.shape[1],
    )
    return inside.any(axis=0)


def pairs_gathered(store: RegionStore, points: np.ndarray, pairs: Pairs, tol: float) -> np.ndarray:
    """:meth:`Containment.in_pairs` with the rows of all pairs gathered (in chunks of bounded
    size), one row product each."""
    rows, offsets = store.rows()
    index_, regions_ = pairs
    region_sizes = np.diff(offsets)
    lifted = np.hstack((points, np.ones((points.shape[0], 1))))  # (t; 1)
    # A region without rows (besides the box's) contains every point of the box.
    out = region_sizes[regions_] == 0
    step = max(1, _GATHERED_ROWS // max(1, int(region_sizes[regions_].max(initial=0))))
    for lo in range(0, index_.size, step):
        k, j = index_[lo : lo + step], regions_[lo : lo + step]
        some = region_sizes[j] > 0
        k, j, sizes = k[some], j[some], region_sizes[j[some]]
        if not k.size:
            continue
        row, starts = concatenated_ranges(offsets[j], sizes)
        excess = np.einsum("ij,ij->i", rows[row], lifted[np.repeat(k, sizes)])
        out[lo : lo + step][some] = np.maximum.reduceat(excess, starts) <= tol
    return out


def pairs_by_region(store: RegionStore, points: np.ndarray, pairs: Pairs, tol: float) -> np.ndarray:
    """:meth:`Containment.in_pairs` region by region: one matrix product per region for all its
    points (in chunks that keep each product on one BLAS thread)."""
    rows, offsets = store.rows()
    order = np.argsort(pairs.regions, kind="stable")
    index_, regions_ = pairs.index[order], pairs.regions[order]
    lifted = np.hstack((points, np.ones((points.shape[0], 1))))  # (t; 1)
    out = np.zeros(index_.size, dtype=bool)
    first = np.flatnonzero(np.diff(regions_, prepend=-1)).tolist()
    for lo, hi in zip(first, [*first[1:], regions_.size], strict=True):
        j = int(regions_[lo])
        block = rows[offsets[j] : offsets[j + 1]]
        step = max(1, _BLAS_SERIAL_FLOPS // max(1, block.size))
        for k in range(lo, hi, step):
            points_k = index_[k : min(hi, k + step)]
            inside = (block @ lifted[points_k].T).max(axis=0, initial=-np.inf) <= tol
            out[order[k : k + points_k.size]] = inside
    return out
