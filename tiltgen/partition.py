"""The explicit solution of an mp-QP: a polyhedral partition with an affine law per region.

Region ``i`` is ``{theta : A[r] @ theta <= b[r]}`` for the rows ``r`` in
``row_offsets[i]:row_offsets[i+1]`` (a minimal H-representation with unit-norm rows, box rows
included where they are facets); on it the minimiser is ``z = K[i] @ theta + c[i]``. Ragged
per-region lists (active sets, adjacency) are stored flat with an offsets array in the same
convention. :func:`verify` referees a partition against the QP solved point by point with an
independent solver (Clarabel's interior point, polished to the exact active-set solution).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tiltgen.artifacts import load_npz, save_npz
from tiltgen.mpqp import MPQP, MPQPError, ReferenceQP

__all__ = [
    "Partition",
    "VerifyReport",
    "concatenated_ranges",
    "contains_matrix",
    "load_partition",
    "reverse_row_pairs",
    "save_partition",
    "verify",
]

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
    region ``i``'s (symmetric; see :func:`tiltgen.solver.adjacency.facet_adjacency`; empty when
    the solver was told not to compute it, ``meta["settings"]["adjacency"]``).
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


def contains_matrix(
    A: np.ndarray,
    b: np.ndarray,
    row_offsets: np.ndarray,
    thetas: np.ndarray,
    tol: float,
    *,
    max_entries: int = 20_000_000,
) -> np.ndarray:
    """Boolean (n_regions, n_points): region i (rows ``row_offsets[i]:row_offsets[i+1]`` of
    ``A theta <= b``) contains point j within ``tol``.

    Vectorised over all rows at once, in chunks of points of at most ``max_entries`` (row,
    point) pairs, to bound memory (or to keep each product on one BLAS thread).
    """
    thetas = np.atleast_2d(thetas)
    nr = row_offsets.shape[0] - 1
    out = np.zeros((nr, thetas.shape[0]), dtype=bool)
    if nr == 0:
        return out
    if A.shape[0] == 0:
        out[:] = True
        return out
    chunk = max(1, int(max_entries // A.shape[0]))
    starts = np.minimum(row_offsets[:-1], A.shape[0] - 1)
    empty = row_offsets[1:] == row_offsets[:-1]
    for j in range(0, thetas.shape[0], chunk):
        viol = (A @ thetas[j : j + chunk].T - b[:, None] > tol).astype(np.int32)
        counts = np.add.reduceat(viol, starts, axis=0)
        # reduceat gives the row itself for an empty range; a region without rows is the box.
        counts[empty] = 0
        out[:, j : j + chunk] = counts == 0
    return out


def concatenated_ranges(starts: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The indices ``starts[k] : starts[k] + sizes[k]`` for all ``k``, one range after the other
    (e.g. the rows of several regions), and where each range begins among them."""
    begins = np.cumsum(sizes) - sizes
    return np.repeat(starts - begins, sizes) + np.arange(int(sizes.sum())), begins


def reverse_row_pairs(rows: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs ``(u, v)`` with ``|rows[u] + rows[v]| <= tol`` (Euclidean), both orders.

    Rows are sorted along one fixed direction ``w`` (unit): ``|rows[u] + rows[v]| <= tol``
    implies ``|rows[u] @ w + rows[v] @ w| <= tol``, so the partners of ``u`` lie in one window of
    the sorted projections. A second direction discards most of the window, and only the rest
    is compared in full.
    """
    n = rows.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    proj = rows @ _sort_directions(rows.shape[1])
    order = np.argsort(proj[:, 0], kind="stable")
    sorted_proj = proj[order, 0]
    lo = np.searchsorted(sorted_proj, -proj[:, 0] - tol, side="left")
    hi = np.searchsorted(sorted_proj, -proj[:, 0] + tol, side="right")
    counts = np.maximum(hi - lo, 0)
    u = np.repeat(np.arange(n), counts)
    within = np.arange(u.size) - np.repeat(np.cumsum(counts) - counts, counts)
    v = order[np.repeat(lo, counts) + within]
    near = np.abs(proj[u, 1] + proj[v, 1]) <= tol
    u, v = u[near], v[near]
    close = np.zeros(u.size, dtype=bool)
    step = 1 << 16
    for k in range(0, u.size, step):
        gap = rows[u[k : k + step]] + rows[v[k : k + step]]
        close[k : k + step] = np.einsum("ij,ij->i", gap, gap) <= tol * tol
    return u[close], v[close]


@functools.cache
def _sort_directions(dim: int) -> np.ndarray:
    """The two fixed (seeded) unit directions of :func:`reverse_row_pairs` in ``dim`` dimensions,
    as columns (read-only: shared between calls)."""
    w = np.random.default_rng(12345).standard_normal((dim, 2))
    w /= np.linalg.norm(w, axis=0)
    w.flags.writeable = False
    return w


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


@dataclass(frozen=True)
class VerifyReport:
    """What :func:`verify` found on random parameters.

    ``max_abs_error`` is the largest ``|z_partition - z_referee|_inf`` over points that are
    feasible and located; ``unpolished`` counts points where the referee could not certify an
    exact active-set solution (their error is still measured against the interior point).
    """

    samples: int
    feasible: int
    max_abs_error: float
    holes: int
    overlaps_with_different_laws: int
    infeasible_but_claimed: int
    unpolished: int
    passed: bool


def verify(
    partition: Partition,
    mpqp: MPQP,
    samples: int = 10000,
    seed: int = 0,
    tol: float = 1e-6,
    locate_tol: float = 1e-9,
) -> VerifyReport:
    """Referee ``partition`` on ``samples`` uniform random parameters in the box.

    Each QP is solved by :class:`~tiltgen.mpqp.ReferenceQP` (Clarabel's interior point, not DAQP,
    which synthesis uses, polished to the exact active-set solution). A sample belongs to the
    regions containing it within ``locate_tol`` (round-off: neighbours share their facets); if
    there are none, to those within ``tol`` (slivers left by dropped lower-dimensional regions),
    and if there are none either it is a hole. A wider ``locate_tol`` would be wrong: beside a
    facet the neighbour's law differs by ``|K_i - K_j|`` times the distance, which is far above
    ``tol`` for steep laws. Counts holes (QP feasible, no region), points in two regions whose
    laws differ by more than ``tol``, and infeasible points inside a region; ``passed`` if all
    are zero and the law error of every region a point belongs to is at most
    ``tol * max(1, |z|_inf)``.
    """
    if partition.theta_lb.shape != mpqp.theta_lb.shape or partition.K.shape[1:] != (
        mpqp.nz,
        mpqp.nth,
    ):
        raise MPQPError("partition and mp-QP have different sizes")
    rng = np.random.default_rng(seed)
    thetas = rng.uniform(mpqp.theta_lb, mpqp.theta_ub, size=(samples, mpqp.nth))
    offsets = partition.row_offsets
    inside = contains_matrix(partition.A, partition.b, offsets, thetas, locate_tol)
    outside = np.flatnonzero(~inside.any(axis=0))
    near = dict(
        zip(
            outside.tolist(),
            contains_matrix(partition.A, partition.b, offsets, thetas[outside], tol).T,
            strict=True,
        )
    )
    referee = ReferenceQP(mpqp.H, mpqp.G)
    max_err, holes, overlaps, claimed, unpolished, feasible, passed_err = 0.0, 0, 0, 0, 0, 0, True
    for j in range(samples):
        theta = thetas[j]
        regions = np.flatnonzero(inside[:, j])
        ref = referee.solve(mpqp.F @ theta, mpqp.w + mpqp.S @ theta)
        if ref is None:
            claimed += int(regions.size > 0)
            continue
        z_ref = ref.z
        feasible += 1
        unpolished += int(not ref.exact)
        if regions.size == 0:
            regions = np.flatnonzero(near[j])
        if regions.size == 0:
            holes += 1
            continue
        laws = partition.K[regions] @ theta + partition.c[regions]
        if np.max(np.abs(laws - laws[0])) > tol * max(1.0, float(np.max(np.abs(laws[0])))):
            overlaps += 1
        err = float(np.max(np.abs(laws - z_ref)))
        max_err = max(max_err, err)
        passed_err &= err <= tol * max(1.0, float(np.max(np.abs(z_ref))))
    passed = passed_err and holes == 0 and overlaps == 0 and claimed == 0
    return VerifyReport(samples, feasible, max_err, holes, overlaps, claimed, unpolished, passed)
