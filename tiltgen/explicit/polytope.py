"""Polytopes in H-representation, stacked: containment of points in many regions at once, the
rows of several regions gathered, and pairs of opposite rows (shared facets)."""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["concatenated_ranges", "contains_matrix", "reverse_row_pairs"]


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
