"""The explicit solution of an mp-QP: a polyhedral partition with an affine law per region.

Region ``i`` is ``{theta : A[r] @ theta <= b[r]}`` for the rows ``r`` in
``row_offsets[i]:row_offsets[i+1]`` (a minimal H-representation with unit-norm rows, box rows
included where they are facets); on it the minimiser is ``z = K[i] @ theta + c[i]``. Ragged
per-region lists (active sets, adjacency) are stored flat with an offsets array in the same
convention. :mod:`tiltgen.explicit.verify` referees a partition against its mp-QP.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tiltgen.artifacts import load_npz, save_npz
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
            dtype = np.int64 if "offsets" in name or name in ("active_sets", "adjacency") else None
            value = np.array(getattr(self, name), dtype=dtype or np.float64)
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        nr = self.K.shape[0]
        ok = (
            self.c.shape[0] == nr
            and self.row_offsets.shape == (nr + 1,)
            and self.active_set_offsets.shape == (nr + 1,)
            and self.adjacency_offsets.shape == (nr + 1,)
            and self.A.shape[0] == self.b.shape[0] == (self.row_offsets[-1] if nr else 0)
            and self.interior_points.shape == (nr, self.theta_lb.shape[0])
        )
        if not ok:
            raise MPQPError("inconsistent partition arrays (region counts or offsets disagree)")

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


def save_partition(partition: Partition, directory: str | Path) -> Path:
    """Write ``directory/partition.npz`` atomically and return its path."""
    path = Path(directory) / PARTITION_FILE
    save_npz(path, {name: getattr(partition, name) for name in _ARRAYS}, partition.meta)
    return path


def load_partition(directory: str | Path) -> Partition:
    """Read a partition written by :func:`save_partition` (raises :class:`MPQPError`)."""
    path = Path(directory)
    if path.is_dir():
        path = path / PARTITION_FILE
    arrays, meta = load_npz(path, _ARRAYS, "a partition", MPQPError)
    return Partition(**arrays, meta=meta)
