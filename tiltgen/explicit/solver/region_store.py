"""The regions the exploration has found, indexed by active set, with all their rows stacked."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(eq=False, slots=True)
class Region:
    """A critical region in the normalised parameters ``t``."""

    active: tuple[int, ...]  # LDP rows
    A: np.ndarray  # facets: A t <= b
    b: np.ndarray
    center: np.ndarray


class RegionStore:
    """The regions in the order found, by active set and by the subsets one constraint smaller,
    and all their rows ``[A | -b]`` (``[A | -b] (t; 1) <= 0`` inside) stacked in region order."""

    def __init__(self, nf: int) -> None:
        self.regions: list[Region] = []
        self.by_active: dict[tuple[int, ...], int] = {}
        # Regions whose active set is the key plus one constraint: (that constraint, region).
        self.by_subset: dict[tuple[int, ...], list[tuple[int, int]]] = {}
        # The first _offsets[-1] rows of a buffer that grows geometrically, and their offsets.
        self._rows = np.zeros((0, nf + 1))
        self._offsets = np.zeros(1, dtype=np.intp)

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
        near = []
        for m in range(len(active)):
            j = self.by_active.get(active[:m] + active[m + 1 :], -1)
            if j >= 0:
                near.append(j)
        near.extend(j for _, j in self.by_subset.get(active, ()))
        return near

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """All regions' rows as ``[A | -b]``, stacked in region order, and their offsets; regions
        added since the last call are appended."""
        done, lo = self._offsets.size - 1, int(self._offsets[-1])
        if done < len(self.regions):
            new = self.regions[done:]
            ends = np.cumsum([r.b.size for r in new]) + lo
            hi = int(ends[-1])
            if hi > self._rows.shape[0]:  # each row is copied O(1) times over all rounds
                grown = np.empty((2 * hi, self._rows.shape[1]))
                grown[:lo] = self._rows[:lo]
                self._rows = grown
            self._rows[lo:hi, :-1] = np.vstack([r.A for r in new])
            np.negative(np.concatenate([r.b for r in new]), out=self._rows[lo:hi, -1])
            self._offsets = np.concatenate((self._offsets, ends))
        return self._rows[: self._offsets[-1]], self._offsets
