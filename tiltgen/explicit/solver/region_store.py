"""The regions the exploration has found, indexed by active set, with all their rows stacked.

A region's facets on the parameter box are kept as indices, not rows: most facets of a region
of a many-parameter problem are box facets (71 % of the rows of the tiltrotor's M = 2
partition), and no point the exploration tests lies outside the box, so containment never
needs them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(eq=False, slots=True)
class Region:
    """A critical region in the normalised parameters ``t``: ``A t <= b`` and the box facets
    ``box`` (indices into the box rows ``[I; -I] t <= 1``), in the order of its facets (the box
    facets last). ``toggle`` holds per row of ``A`` the LDP row whose exchange crosses that
    facet (dropped from ``active`` if in it, else added; -1 for a parameter constraint), ``on``
    the point on that facet its witness was taken from (see :mod:`.facets`)."""

    active: tuple[int, ...]  # LDP rows
    A: np.ndarray
    b: np.ndarray
    toggle: np.ndarray
    box: np.ndarray
    on: np.ndarray
    center: np.ndarray

    def all_facets(self, nf: int) -> tuple[np.ndarray, np.ndarray]:
        """All its facets ``A t <= b``, the box facets included (last)."""
        A_box, b_box = box_rows(self.box, nf)
        return np.vstack((self.A, A_box)), np.concatenate((self.b, b_box))


def _room_for(buffer: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """``buffer`` with room for rows up to ``hi`` (its first ``lo`` kept): doubled when full,
    so that each row is copied O(1) times over all rounds."""
    if hi <= buffer.shape[0]:
        return buffer
    grown = np.empty((2 * hi, *buffer.shape[1:]))
    grown[:lo] = buffer[:lo]
    return grown


def _at_facets(
    rows: np.ndarray, offsets: np.ndarray, on: np.ndarray, source: np.ndarray, facet: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The normals (rows of ``[A | -b]`` without ``-b``) and points ``on`` of the facets
    ``facet[k]`` of regions ``source[k]``."""
    at = offsets[source] + facet
    return rows[at, :-1], on[at]


def box_rows(box: np.ndarray, nf: int) -> tuple[np.ndarray, np.ndarray]:
    """The rows ``A t <= b`` of the box facets ``box`` (indices into ``[I; -I] t <= 1``)."""
    eye = np.eye(nf)
    return np.vstack((eye, -eye))[box], np.ones(box.size)  # as .region_rows makes them


@dataclass(frozen=True, slots=True)
class StoreArrays:
    """What the containment tests read of a :class:`RegionStore`, as arrays: its stacked rows
    and their offsets, its graph, the region across each row and the points on the facets.
    A snapshot, sent to the workers whole (the methods are the store's)."""

    stacked: np.ndarray
    offsets: np.ndarray
    indptr: np.ndarray
    indices: np.ndarray
    across_rows: np.ndarray
    on: np.ndarray

    def __len__(self) -> int:
        return self.offsets.size - 1

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        return self.stacked, self.offsets

    def graph(self) -> tuple[np.ndarray, np.ndarray]:
        return self.indptr, self.indices

    def across(self) -> np.ndarray:
        return self.across_rows

    def facet_points(self, source: np.ndarray, facet: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _at_facets(self.stacked, self.offsets, self.on, source, facet)


class RegionStore:
    """The regions in the order found, by active set and by the subsets one constraint smaller,
    and all their rows ``[A | -b]`` (``[A | -b] (t; 1) <= 0`` inside; box facets left out, so
    only for points in the box) stacked in region order, with the region across each row."""

    def __init__(self, nf: int) -> None:
        self.nf = nf
        self.regions: list[Region] = []
        self.by_active: dict[tuple[int, ...], int] = {}
        # Regions whose active set is the key plus one constraint: (that constraint, region).
        self.by_subset: dict[tuple[int, ...], list[tuple[int, int]]] = {}
        # The first _offsets[-1] rows of a buffer that grows geometrically, and their offsets;
        # the points on the facets the same way, for the first _on_done regions.
        self._rows = np.zeros((0, nf + 1))
        self._offsets = np.zeros(1, dtype=np.intp)
        self._on, self._on_done = np.zeros((0, nf)), 0
        # The pairs of regions whose active sets differ by one constraint (both orders) and
        # that constraint, for the regions up to _linked, and their adjacency lists (CSR) once
        # asked for; the region across each row, for the rows of the first _across_done regions.
        empty = np.zeros(0, dtype=np.intp)
        self._links = (empty, empty, empty)
        self._linked = 0
        self._graph = (np.zeros(1, dtype=np.intp), empty)
        self._across, self._across_done = empty, 0

    def __len__(self) -> int:
        return len(self.regions)

    def add(self, region: Region) -> int:
        """Record ``region``; its index."""
        index = len(self.regions)
        self.regions.append(region)
        active = region.active
        self.by_active[active] = index
        for k, i in enumerate(active):
            self.by_subset.setdefault(active[:k] + active[k + 1 :], []).append((i, index))
        return index

    def near(self, active: tuple[int, ...]) -> list[int]:
        """The regions whose active set differs from ``active`` by one constraint: the subsets
        first (in the order of the dropped constraint), then the supersets (in the order found)."""
        return [j for _, j in self._toggled(active)]

    def _toggled(self, active: tuple[int, ...]) -> list[tuple[int, int]]:
        """:meth:`near` with the constraint each region's set differs by: (constraint, region)."""
        near = []
        for m, i in enumerate(active):
            j = self.by_active.get(active[:m] + active[m + 1 :], -1)
            if j >= 0:
                near.append((i, j))
        near.extend(self.by_subset.get(active, ()))
        return near

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """All regions' rows as ``[A | -b]`` (box facets left out), stacked in region order,
        and their offsets; regions added since the last call are appended."""
        done, lo = self._offsets.size - 1, int(self._offsets[-1])
        if done < len(self.regions):
            new = self.regions[done:]
            ends = np.cumsum([r.b.size for r in new]) + lo
            hi = int(ends[-1])
            self._rows = _room_for(self._rows, lo, hi)
            self._rows[lo:hi, :-1] = np.vstack([r.A for r in new])
            np.negative(np.concatenate([r.b for r in new]), out=self._rows[lo:hi, -1])
            self._offsets = np.concatenate((self._offsets, ends))
        return self._rows[: self._offsets[-1]], self._offsets

    def facet_points(self, source: np.ndarray, facet: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rows of ``A`` and the points on the facets ``facet[k]`` (rows of region
        ``source[k]``'s ``A``) the witnesses are taken from: ``(normals, points)``."""
        rows, offsets = self.rows()
        return _at_facets(rows, offsets, self._facet_points(), source, facet)

    def _facet_points(self) -> np.ndarray:
        """The points on all rows' facets (the rows of :meth:`rows`)."""
        _, offsets = self.rows()
        done = self._on_done
        if done < len(self.regions):
            lo, hi = int(offsets[done]), int(offsets[-1])
            self._on = _room_for(self._on, lo, hi)
            self._on[lo:hi] = np.vstack([r.on for r in self.regions[done:]])
            self._on_done = len(self.regions)
        return self._on[: offsets[-1]]

    def arrays(self) -> StoreArrays:
        """The store as the containment tests read it, now (:class:`StoreArrays`)."""
        rows, offsets = self.rows()
        return StoreArrays(rows, offsets, *self.graph(), self.across(), self._facet_points())

    def graph(self) -> tuple[np.ndarray, np.ndarray]:
        """The regions' :meth:`near` relation as adjacency lists: region ``j``'s neighbours are
        ``indices[indptr[j] : indptr[j + 1]]``; regions added since the last call are linked."""
        done = self._linked
        if done < len(self.regions):
            links: list[tuple[int, int, int]] = []
            for j in range(done, len(self.regions)):
                for i, k in self._toggled(self.regions[j].active):
                    links.append((j, k, i))
                    if k < done:  # a new region's old neighbour (new ones link themselves)
                        links.append((k, j, i))
            new = np.array(links, dtype=np.intp).reshape(-1, 3).T
            joined = zip(self._links, new, strict=True)
            source, target, toggled = (np.concatenate(x) for x in joined)
            self._links, self._linked = (source, target, toggled), len(self.regions)
            indptr = np.zeros(len(self.regions) + 1, dtype=np.intp)
            np.cumsum(np.bincount(source, minlength=len(self.regions)), out=indptr[1:])
            self._graph = (indptr, target[np.argsort(source, kind="stable")])
        return self._graph

    def across(self) -> np.ndarray:
        """Per row of :meth:`rows`, the region across it: the one whose active set is the row's
        region's with the row's ``toggle`` exchanged, or -1 (a parameter constraint, or no such
        region found)."""
        if self._across_done < len(self.regions):
            self.graph()
            _, offsets = self.rows()
            source, target, toggled = self._links
            toggle = np.concatenate([r.toggle for r in self.regions]).astype(np.intp)
            # Rows and links keyed by (region, constraint), matched by binary search.
            shift = np.intp(max(int(toggle.max(initial=0)), int(toggled.max(initial=0))) + 1)
            owner = np.repeat(np.arange(len(self.regions)), np.diff(offsets))
            row_key, link_key = owner * shift + toggle, source * shift + toggled
            self._across = np.full(toggle.size, -1, dtype=np.intp)
            if link_key.size:
                order = np.argsort(link_key)
                at = np.searchsorted(link_key, row_key, sorter=order)
                at = order[np.minimum(at, order.size - 1)]
                found = (toggle >= 0) & (link_key[at] == row_key)
                self._across[found] = target[at[found]]
            self._across_done = len(self.regions)
        return self._across
