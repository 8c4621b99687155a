"""Which regions of a :class:`~.region_store.RegionStore` contain which points (within ``tol``).

:class:`PlainContainment` is the definition, a straightforward loop over regions;
:class:`TunedContainment` gives the same answers faster, choosing by problem size among the
strategies below (one matrix product per region, all rows at once, gathered rows of given
(point, region) pairs, ...). Both answer "is a point in any region" (:meth:`in_any`) and "is each
point in its given region" (:meth:`in_pairs`); :func:`covered_near` looks for each point only
among the regions of an active set and its neighbours, and :func:`walk_across` from a region
across the facets the point violates.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple, Protocol

import numpy as np

from tiltgen.explicit.polytope import concatenated_ranges, contains_matrix, sorted_unique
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

    tol: float

    def in_any(self, points: np.ndarray) -> np.ndarray:
        """Per point: whether a region contains it."""
        ...

    def in_pairs(self, points: np.ndarray, pairs: Pairs) -> np.ndarray:
        """Per pair: whether its region contains its point."""
        ...


class Store(Protocol):
    """What the tests read of a :class:`~.region_store.RegionStore` (or of its
    :class:`~.region_store.StoreArrays`, on a worker)."""

    def __len__(self) -> int: ...

    def rows(self) -> tuple[np.ndarray, np.ndarray]: ...

    def graph(self) -> tuple[np.ndarray, np.ndarray]: ...

    def across(self) -> np.ndarray: ...


class PlainContainment:
    """The definition of :class:`Containment`: every region's ``max(A t - b) <= tol``."""

    def __init__(self, store: Store, tol: float) -> None:
        self.store, self.tol = store, tol

    def in_any(self, points: np.ndarray) -> np.ndarray:
        regions = range(len(self.store))
        return np.array([any(self._inside(t, j) for j in regions) for t in points], dtype=bool)

    def in_pairs(self, points: np.ndarray, pairs: Pairs) -> np.ndarray:
        each = zip(pairs.index.tolist(), pairs.regions.tolist(), strict=True)
        return np.array([self._inside(points[k], j) for k, j in each], dtype=bool)

    def _inside(self, t: np.ndarray, j: int) -> bool:
        rows, offsets = self.store.rows()
        block = rows[offsets[j] : offsets[j + 1]]
        # The region's own A and b, bit for bit (a contiguous copy multiplies as A does).
        A, b = np.ascontiguousarray(block[:, :-1]), -block[:, -1]
        return bool((A @ t - b).max(initial=-np.inf) <= self.tol)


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
    walk: int = 0,
) -> np.ndarray:
    """Per point (rows): whether a region contains it among those of its active set
    ``actives[k]`` (the QP's, or the set across a facet), of the sets differing from it by
    one constraint (:meth:`RegionStore.near`), of a walk of up to ``walk`` steps from its set's
    region (:func:`walk_across`) and, for ``rings`` > 1, of the regions up to ``rings - 1``
    further steps away along :meth:`RegionStore.graph`.

    Witnesses and samples nearly always lie there, which saves scanning every region: the region
    of the set itself is tried for all points at once, then the others for the points still
    open. The work is the pairs tried, whatever the number of regions. The sets are looked up
    here (:func:`near_start`), the rest reads arrays only (:func:`covered_from`).
    """
    own, near = near_start(store, actives)
    return covered_from(store, containment, points, own, near, rings, walk)


def near_start(store: RegionStore, actives: Sequence[tuple[int, ...]]) -> tuple[np.ndarray, Pairs]:
    """Per active set, its region (-1 if none: :meth:`RegionStore.by_active`); and for the sets
    without one, the regions of the sets one constraint apart (:meth:`RegionStore.near`, once
    per distinct set), as pairs (the set's index, region)."""
    own = np.array([store.by_active.get(active, -1) for active in actives], dtype=np.intp)
    index: list[int] = []
    regions: list[int] = []
    near_of: dict[tuple[int, ...], list[int]] = {}
    for k in np.flatnonzero(own < 0).tolist():
        active = actives[k]
        near = near_of.get(active)
        if near is None:
            near = near_of[active] = store.near(active)
        index.extend([k] * len(near))
        regions.extend(near)
    return own, Pairs(np.array(index, dtype=np.intp), np.array(regions, dtype=np.intp))


def covered_from(
    store: Store,
    containment: Containment,
    points: np.ndarray,
    own: np.ndarray,
    near: Pairs,
    rings: int = 1,
    walk: int = 0,
) -> np.ndarray:
    """:func:`covered_near` from its look-ups (:func:`near_start`): per point, its set's region
    ``own[k]`` (or -1) and, for points without one, the regions ``near`` of the sets one
    constraint apart."""
    out = np.zeros(points.shape[0], dtype=bool)
    tried = Pairs(np.flatnonzero(own >= 0), own[own >= 0])
    _mark(out, containment, points, tried)
    # The neighbours of a set's region are its links in the graph; those of a set without one
    # were looked up.
    indptr, indices = store.graph()
    by_graph = np.flatnonzero((own >= 0) & ~out)
    degree = indptr[own[by_graph] + 1] - indptr[own[by_graph]]
    step, _starts = concatenated_ranges(indptr[own[by_graph]], degree)
    near_pairs = Pairs(
        np.concatenate((np.repeat(by_graph, degree), near.index)),
        np.concatenate((indices[step], near.regions)),
    )
    _mark(out, containment, points, near_pairs)
    if walk:
        start = np.flatnonzero((own >= 0) & ~out)
        out[start] = walk_across(store, containment.tol, points[start], own[start], walk)
    if rings > 1:
        tried = Pairs(*(np.concatenate(x) for x in zip(tried, near_pairs, strict=True)))
        _search_rings(out, store, containment, points, tried, rings - 1)
    return out


def walk_across(
    store: Store, tol: float, points: np.ndarray, start: np.ndarray, steps: int
) -> np.ndarray:
    """Per point (rows): whether a walk from region ``start[k]`` finds a region containing it
    (within ``tol``), each step crossing the most violated facet that has a region across it
    (:meth:`RegionStore.across`), at most ``steps`` steps.

    A point a few regions away costs a few regions' rows, where the rings of
    :func:`covered_near` test all regions that many graph steps away (62.5 million pairs for
    the witnesses of the tiltrotor's M = 2 partition). The walk stops where no violated facet
    leads on: a facet of the feasible set, or a degenerate one whose neighbour has another set.
    """
    rows, offsets = store.rows()
    across, sizes = store.across(), np.diff(offsets)
    lifted = np.hstack((points, np.ones((points.shape[0], 1))))  # (t; 1)
    out = np.zeros(points.shape[0], dtype=bool)
    k, j = np.arange(points.shape[0]), start.astype(np.intp)
    for _ in range(steps):
        # A region without rows (besides the box's) contains every point of the box.
        empty = sizes[j] == 0
        out[k[empty]] = True
        k, j = k[~empty], j[~empty]
        if not k.size:
            break
        nxt = np.empty_like(j)
        chunk = max(1, _GATHERED_ROWS // int(sizes[j].max()))
        for lo in range(0, k.size, chunk):
            kc, jc = k[lo : lo + chunk], j[lo : lo + chunk]
            excess, row, starts = _gathered_excess(rows, offsets, lifted, kc, jc)
            inside = np.maximum.reduceat(excess, starts) <= tol
            out[kc[inside]] = True
            # The most violated row with a region across it, where one is violated.
            leads = np.where(across[row] >= 0, excess, -np.inf)
            worst = np.maximum.reduceat(leads, starts)
            is_worst = leads == np.repeat(worst, sizes[jc])
            first = np.minimum.reduceat(
                np.where(is_worst, np.arange(row.size), row.size - 1), starts
            )
            nxt[lo : lo + chunk] = np.where(~inside & (worst > tol), across[row[first]], -1)
        k, j = k[nxt >= 0], nxt[nxt >= 0]
    return out


def _search_rings(
    out: np.ndarray,
    store: Store,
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
        seen = sorted_unique(k * nr + j)  # sorted pair keys, kept sorted by merging
        for ring in range(rings):
            degree = indptr[j + 1] - indptr[j]
            step, _starts = concatenated_ranges(indptr[j], degree)
            key = sorted_unique(np.repeat(k, degree) * nr + indices[step])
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


def _mark(out: np.ndarray, containment: Containment, points: np.ndarray, pairs: Pairs) -> None:
    """Set ``out[pairs.index[k]]`` where region ``pairs.regions[k]`` contains that point."""
    if pairs.index.size:
        out[pairs.index[containment.in_pairs(points, pairs)]] = True


def any_by_region(store: Store, points: np.ndarray, tol: float) -> np.ndarray:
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


def any_all_rows(store: Store, points: np.ndarray, tol: float) -> np.ndarray:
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


def pairs_gathered(store: Store, points: np.ndarray, pairs: Pairs, tol: float) -> np.ndarray:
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
        if not some.any():
            continue
        excess, _row, starts = _gathered_excess(rows, offsets, lifted, k[some], j[some])
        out[lo : lo + step][some] = np.maximum.reduceat(excess, starts) <= tol
    return out


def _gathered_excess(
    rows: np.ndarray, offsets: np.ndarray, lifted: np.ndarray, k: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For the pairs (point ``k``, region ``j``, which has rows), ``a' t - b`` of each of the
    region's rows at the point, one pair after the other; the rows and where each pair begins."""
    sizes = offsets[j + 1] - offsets[j]
    row, starts = concatenated_ranges(offsets[j], sizes)
    return np.einsum("ij,ij->i", rows[row], lifted[np.repeat(k, sizes)]), row, starts


def pairs_by_region(store: Store, points: np.ndarray, pairs: Pairs, tol: float) -> np.ndarray:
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
