"""The explicit solution of an mp-QP: a polyhedral partition with an affine law per region.

Region ``i`` is ``{theta : A[r] @ theta <= b[r]}`` for the rows ``r`` in
``row_offsets[i]:row_offsets[i+1]`` (a minimal H-representation with unit-norm rows, box rows
included where they are facets); on it the minimiser is ``z = K[i] @ theta + c[i]``. Ragged
per-region lists (active sets, adjacency) are stored flat with an offsets array in the same
convention. :mod:`tiltgen.explicit.verify` referees a partition against its mp-QP.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tiltgen.artifacts import hash_arrays, load_npz, save_npz
from tiltgen.explicit.mpqp import MPQPError
from tiltgen.explicit.polytope import contains_matrix

__all__ = ["PARTITION_FILE", "Partition", "load_partition", "save_partition"]

PARTITION_FILE = "partition.npz"
_ARRAYS = (
    "theta_lb",
    "theta_ub",
    "K",
    "c",
    "A",
    "b",
    "row_offsets",
    "active_sets",
    "active_set_offsets",
    "adjacency",
    "adjacency_offsets",
    "interior_points",
)
# Offsets arrays and the arrays they index; these and the index lists hold integers.
_OFFSETS = {
    "row_offsets": "b",
    "active_set_offsets": "active_sets",
    "adjacency_offsets": "adjacency",
}
_INTEGER = (*_OFFSETS, "active_sets", "adjacency")


@dataclass(frozen=True, eq=False)
class Partition:
    """Critical regions, their affine laws, active sets and adjacency.

    ``active_sets[active_set_offsets[i]:active_set_offsets[i+1]]`` are the constraint indices
    (sorted) active in region ``i``; ``adjacency[adjacency_offsets[i]:adjacency_offsets[i+1]]``
    are the regions (sorted) whose closures share an ``(nth-1)``-dimensional piece of facet with
    region ``i``'s (symmetric; see :func:`tiltgen.explicit.solver.adjacency.facet_adjacency`;
    empty when the solver was told not to compute it, ``meta["settings"]["adjacency"]``).
    ``interior_points[i]`` lies inside region ``i`` with a positive margin.
    """

    theta_lb: np.ndarray
    theta_ub: np.ndarray
    K: np.ndarray
    c: np.ndarray
    A: np.ndarray
    b: np.ndarray
    row_offsets: np.ndarray
    active_sets: np.ndarray
    active_set_offsets: np.ndarray
    adjacency: np.ndarray
    adjacency_offsets: np.ndarray
    interior_points: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in _ARRAYS:
            object.__setattr__(self, name, _array(name, getattr(self, name), name in _INTEGER))
        object.__setattr__(self, "meta", dict(self.meta))
        self._check_layout()

    def _check_layout(self) -> None:
        """Raise :class:`~tiltgen.explicit.mpqp.MPQPError` (one line) unless every array has
        the shape the region count implies and every offset and index points inside its
        array: enough to index the partition safely (whether the numbers are right is for
        :mod:`tiltgen.explicit.verify`)."""
        nth = self.theta_lb.shape[0] if self.theta_lb.ndim == 1 else -1
        nr = self.K.shape[0] if self.K.ndim == 3 else -1
        nz = self.K.shape[1] if self.K.ndim == 3 else -1
        expected = {
            "theta_lb": (nth,),
            "theta_ub": (nth,),
            "K": (nr, nz, nth),
            "c": (nr, nz),
            "A": (self.b.shape[0], nth),
            "b": (self.b.shape[0],),
            "interior_points": (nr, nth),
        }
        for name in _OFFSETS:
            expected[name] = (nr + 1,)
        for name, shape in expected.items():
            if min(shape) < 0 or getattr(self, name).shape != shape:
                raise MPQPError(
                    f"partition array {name} has shape {getattr(self, name).shape}, expected "
                    f"{tuple(max(n, 0) for n in shape)} (region counts or sizes disagree)"
                )
        for offsets, target in _OFFSETS.items():
            o, size = getattr(self, offsets), getattr(self, target).shape[0]
            if o[0] != 0 or o[-1] != size or np.any(np.diff(o) < 0):
                raise MPQPError(
                    f"partition {offsets} must rise from 0 to {size} (the length of {target})"
                )
        if self.active_sets.size and self.active_sets.min() < 0:
            raise MPQPError("partition active_sets has a negative constraint index")
        if self.adjacency.size and not 0 <= self.adjacency.min() <= self.adjacency.max() < nr:
            raise MPQPError(f"partition adjacency names a region outside 0..{nr - 1}")

    def content_hash(self) -> str:
        """Hash of every array (not of ``meta``): :func:`save_partition` records it, so that a
        partition changed after synthesis can be told from the one synthesised."""
        return hash_arrays(*(getattr(self, name) for name in _ARRAYS))

    def sealed(self) -> Partition:
        """This partition with its content hash in ``meta`` (``partition_hash``): what the
        solver returns and :func:`save_partition` writes."""
        return dataclasses.replace(self, meta={**self.meta, "partition_hash": self.content_hash()})

    @property
    def unmodified(self) -> bool:
        """Whether the arrays are those :func:`save_partition` hashed into ``meta``."""
        return self.meta.get("partition_hash") == self.content_hash()

    @property
    def n_regions(self) -> int:
        """Number of critical regions."""
        return self.K.shape[0]

    def region(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The H-representation ``(A_i, b_i)`` of region ``i``."""
        lo, hi = self.row_offsets[i], self.row_offsets[i + 1]
        return self.A[lo:hi], self.b[lo:hi]

    def active_set(self, i: int) -> tuple[int, ...]:
        """The active constraints of region ``i``."""
        lo, hi = self.active_set_offsets[i], self.active_set_offsets[i + 1]
        return tuple(int(j) for j in self.active_sets[lo:hi])

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Regions adjacent to region ``i``."""
        lo, hi = self.adjacency_offsets[i], self.adjacency_offsets[i + 1]
        return tuple(int(j) for j in self.adjacency[lo:hi])

    def containing(self, theta: np.ndarray, tol: float = 1e-7) -> np.ndarray:
        """Indices of all regions containing ``theta`` within ``tol`` (boolean per region)."""
        theta = np.asarray(theta, dtype=np.float64)
        return contains_matrix(self.A, self.b, self.row_offsets, theta.reshape(1, -1), tol)[:, 0]

    def locate(self, theta: np.ndarray, tol: float = 1e-7) -> int:
        """Lowest-index region containing ``theta`` (within ``tol``), or -1 (sequential search)."""
        theta = np.asarray(theta, dtype=np.float64)
        if np.any(theta < self.theta_lb - tol) or np.any(theta > self.theta_ub + tol):
            return -1
        hits = np.flatnonzero(self.containing(theta, tol))
        return int(hits[0]) if hits.size else -1

    def evaluate(self, theta: np.ndarray, tol: float = 1e-7) -> np.ndarray | None:
        """The explicit law at ``theta``, or None outside the partition."""
        i = self.locate(theta, tol)
        return None if i < 0 else self.K[i] @ np.asarray(theta, dtype=np.float64) + self.c[i]


def _array(name: str, value: Any, integer: bool) -> np.ndarray:
    """A read-only float64 (or, for ``integer``, int64) copy; MPQPError if ``value`` is not a
    real numeric array or an integer array holds non-integers."""
    if np.iscomplexobj(value):
        raise MPQPError(f"partition array {name} is complex")
    try:
        out = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MPQPError(f"partition array {name} is not numeric: {exc}") from None
    if integer:
        if not np.all(np.isfinite(out)) or np.any(out != np.round(out)):
            raise MPQPError(f"partition array {name} must hold integers")
        out = out.astype(np.int64)
    out.setflags(write=False)
    return out


def save_partition(partition: Partition, directory: str | Path) -> Path:
    """Write ``directory/partition.npz`` atomically, with the content hash in its meta
    (``partition_hash``), and return its path."""
    path = Path(directory) / PARTITION_FILE
    meta = partition.sealed().meta
    save_npz(path, {name: getattr(partition, name) for name in _ARRAYS}, meta)
    return path


def load_partition(directory: str | Path) -> Partition:
    """Read a partition written by :func:`save_partition` (raises :class:`MPQPError`)."""
    path = Path(directory)
    if path.is_dir():
        path = path / PARTITION_FILE
    arrays, meta = load_npz(path, _ARRAYS, "a partition", MPQPError)
    try:
        return Partition(**arrays, meta=meta)
    except MPQPError as exc:
        raise MPQPError(f"{path}: {exc}") from None
