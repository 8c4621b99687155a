"""Polytopes in H-representation, stacked: containment of points in many regions at once, the
rows of several regions gathered, and pairs of opposite rows (shared facets)."""

from __future__ import annotations

import functools
from collections.abc import Iterator

import numpy as np

__all__ = ["concatenated_ranges", "contains_matrix", "reverse_row_pairs", "sorted_unique"]


# contains_matrix multiplies blocks of rows by at least this many points at a time (or all the
# points, where there are fewer).
_MIN_COLUMNS = 256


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
    point) pairs, to bound memory (or to keep each product on one BLAS thread). Beyond
    ``max_entries / _MIN_COLUMNS`` rows the regions go in blocks of that many rows: each
    product then has that many points or more (a partition of millions of rows is read once per
    chunk of points, not once per few of them); with fewer points than that, blocks of
    ``max_entries`` entries (3 points against the 768,000 rows of 53,000 regions took 0.45 s in
    blocks of 40 rows).
    """
    thetas = np.atleast_2d(thetas)
    nr = row_offsets.shape[0] - 1
    cap = max(1, max_entries // max(1, min(thetas.shape[0], _MIN_COLUMNS)))
    if A.shape[0] <= cap:
        return _contains_block(A, b, row_offsets, thetas, tol, max_entries)
    out = np.zeros((nr, thetas.shape[0]), dtype=bool)
    first = 0
    while first < nr:
        lo = int(row_offsets[first])
        last = max(first + 1, int(np.searchsorted(row_offsets, lo + cap, side="right")) - 1)
        hi = int(row_offsets[last])
        block = row_offsets[first : last + 1] - lo
        out[first:last] = _contains_block(A[lo:hi], b[lo:hi], block, thetas, tol, max_entries)
        first = last
    return out


def _contains_block(
    A: np.ndarray,
    b: np.ndarray,
    row_offsets: np.ndarray,
    thetas: np.ndarray,
    tol: float,
    max_entries: int,
) -> np.ndarray:
    """:func:`contains_matrix` for all rows at once."""
    nr = row_offsets.shape[0] - 1
    out = np.zeros((nr, thetas.shape[0]), dtype=bool)
    if nr == 0:
        return out
    if A.shape[0] == 0:
        out[:] = True
        return out
    chunk = max(1, int(max_entries // A.shape[0]))
    # A region without rows is the box. reduceat over the other regions' starts only: an empty
    # range would give a row, and an empty region at the end would cut its predecessor's short.
    rows = row_offsets[1:] > row_offsets[:-1]
    starts = row_offsets[:-1][rows]
    out[~rows] = True
    for j in range(0, thetas.shape[0], chunk):
        excess = A @ thetas[j : j + chunk].T
        excess -= b[:, None]
        # a region's largest excess (NaN, from a NaN point, is not within tol)
        out[rows, j : j + chunk] = np.maximum.reduceat(excess, starts, axis=0) <= tol
    return out


def concatenated_ranges(starts: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The indices ``starts[k] : starts[k] + sizes[k]`` for all ``k``, one range after the other
    (e.g. the rows of several regions), and where each range begins among them."""
    begins = np.cumsum(sizes) - sizes
    return np.repeat(starts - begins, sizes) + np.arange(int(sizes.sum())), begins


def sorted_unique(x: np.ndarray) -> np.ndarray:
    """``np.unique`` of a 1-D array, which is sorted in place (no second copy of a large one):
    numpy 2.4's hashing took 0.6-0.9 s for 10^6 integers where the sort takes 10-15 ms (the
    rings' pair keys, the adjacency's pair codes)."""
    x.sort()
    first = np.empty(x.size, dtype=bool)
    first[:1] = True
    np.not_equal(x[1:], x[:-1], out=first[1:])
    return x[first]


# Speed tuning: the window searches compare at most about this many entries at a time
# (bounded memory).
_WINDOW_ENTRIES = 1 << 20


def reverse_row_pairs(
    rows: np.ndarray,
    tol: float,
    key: np.ndarray | None = None,
    key_tol: float = 0.0,
    once_by: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs ``(u, v)`` with ``|rows[u] + rows[v]| <= tol`` (Euclidean), both orders,
    ordered by ``u``, then by ``v``'s place along a fixed direction; with ``key`` (one number
    per row, or a row of them: columns), only those with ``|key[u] - key[v]| <= key_tol`` in
    every column; with ``once_by`` (one number per row), only those with
    ``once_by[u] < once_by[v]``.

    Rows are sorted along one fixed direction ``w`` (unit): ``|rows[u] + rows[v]| <= tol``
    implies ``|rows[u] @ w + rows[v] @ w| <= tol``, so the partners of ``u`` lie in one window of
    the sorted projections. A second direction and the keys discard most of the window, and
    only the rest is compared in full. With a key, the pairs are searched along a coordinate
    that combines its first column with the rows (:func:`_keyed_coordinates`), which skips the
    rows of one hyperplane whose keys differ instead of enumerating them.
    """
    n = rows.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    proj = rows @ _directions(rows.shape[1], _SORT_SEED)
    if key is None:
        at, width = proj[:, 0], tol
        queries = targets = np.arange(n)
        query_at, target_at = -at, at
    else:
        key = np.asarray(key, dtype=float).reshape(n, -1)
        first, rest = np.ascontiguousarray(key[:, 0]), key[:, 1:]
        queries, targets, query_at, target_at = _keyed_coordinates(rows, tol, first, key_tol)
        width = 2.0
        # Found in the order without a key (by u, then v's rank along the first direction), as
        # one sorted code per pair, gathered block by block (10^7 pairs on a large partition).
        by_rank = np.argsort(proj[:, 0], kind="stable")
        rank = np.empty(n, dtype=np.int64)
        rank[by_rank] = np.arange(n)
    none = np.zeros(0, dtype=np.intp)
    found_u, found_v, codes = [none], [none], [none.astype(np.int64)]
    for u, v in window_pairs(query_at, target_at, width):
        u, v = queries[u], targets[v]
        near = np.abs(proj[u, 1] + proj[v, 1]) <= tol
        if key is not None:
            near &= np.abs(first[u] - first[v]) <= key_tol
        u, v = u[near], v[near]
        if key is not None and rest.shape[1]:
            # Before the rows are gathered: on the M = 2 tiltrotor's partition the first key
            # leaves 10.9 million pairs, the others 1.3 million.
            near = (np.abs(rest[u] - rest[v]) <= key_tol).all(axis=1)
            u, v = u[near], v[near]
        close = np.zeros(u.size, dtype=bool)
        step = 1 << 16
        for k in range(0, u.size, step):
            gap = rows[u[k : k + step]] + rows[v[k : k + step]]
            close[k : k + step] = np.einsum("ij,ij->i", gap, gap) <= tol * tol
        u, v = u[close], v[close]
        if key is None:
            if once_by is not None:
                once = once_by[u] < once_by[v]
                u, v = u[once], v[once]
            found_u.append(u)
            found_v.append(v)
        else:
            # unique per block too: 0.05 GB less at the peak of the M = 2 tiltrotor's search
            codes.append(sorted_unique(_pair_codes(u, v, once_by, rank)))
    if key is None:
        return np.concatenate(found_u), np.concatenate(found_v)
    # Rows taken in both orientations meet twice.
    code = np.concatenate(codes)
    del codes
    code = sorted_unique(code)
    u = code // n
    code %= n  # in place: its rank of v (the codes are the bulk of the memory here)
    return u, by_rank[code]


def _pair_codes(
    u: np.ndarray, v: np.ndarray, once_by: np.ndarray | None, rank: np.ndarray
) -> np.ndarray:
    """``u * n + rank[v]`` per pair (``n`` rows), both orders of each; with ``once_by``, only
    the order with ``once_by[u] < once_by[v]`` (none within one group)."""
    if once_by is None:
        u, v = np.concatenate((u, v)), np.concatenate((v, u))
    else:
        swap = once_by[u] > once_by[v]
        u, v = np.where(swap, v, u), np.where(swap, u, v)
        once = once_by[u] < once_by[v]
        u, v = u[once], v[once]
    return u * np.int64(rank.size) + rank[v]


def _keyed_coordinates(
    rows: np.ndarray, tol: float, key: np.ndarray, key_tol: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Query and target rows with their coordinates for :func:`reverse_row_pairs` with a key:
    every wanted pair has its query within 2 of its target.

    Rows are oriented by the sign of their projection on a third fixed direction ``d`` (a pair's
    rows have opposite signs; rows within ``tol`` of zero are taken in both orientations); the
    positive ones query the negative ones along ``sign * (rows d') / tol + key / key_tol``
    (``d'`` a second direction), on which a pair's rows differ by at most 1 + 1.
    """
    n = rows.shape[0]
    proj = rows @ _directions(rows.shape[1], _KEY_SEED)
    both = np.abs(proj[:, 0]) <= tol
    index = np.concatenate((np.arange(n), both.nonzero()[0]))
    sign = np.where(proj[:, 0] >= 0.0, 1.0, -1.0)
    sign = np.concatenate((sign, -sign[both]))
    coordinate = sign * proj[index, 1] / tol + key[index] / key_tol
    positive = sign > 0.0
    return index[positive], index[~positive], coordinate[positive], coordinate[~positive]


def window_pairs(
    query_at: np.ndarray, target_at: np.ndarray, width: float
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """All pairs ``(q, t)`` with ``|query_at[q] - target_at[t]| <= width``, by consecutive ``q``,
    ``t`` in increasing ``target_at``, in blocks of about ``_WINDOW_ENTRIES`` pairs."""
    order = np.argsort(target_at, kind="stable")
    sorted_at = target_at[order]
    lo = np.searchsorted(sorted_at, query_at - width, side="left")
    hi = np.searchsorted(sorted_at, query_at + width, side="right")
    counts = np.maximum(hi - lo, 0)
    ends = np.cumsum(counts)
    first, n = 0, query_at.size
    while first < n:
        done = int(ends[first - 1]) if first else 0
        last = max(first + 1, int(np.searchsorted(ends, done + _WINDOW_ENTRIES, side="right")))
        c = counts[first:last]
        q = np.repeat(np.arange(first, last), c)
        within = np.arange(q.size) - np.repeat(np.cumsum(c) - c, c)
        yield q, order[np.repeat(lo[first:last], c) + within]
        first = last


# The seeds of the fixed directions: reverse_row_pairs' sorting pair, and the orienting pair of
# its search with a key (_keyed_coordinates).
_SORT_SEED, _KEY_SEED = 12345, 12346


@functools.cache
def _directions(dim: int, seed: int) -> np.ndarray:
    """Two fixed (seeded) unit directions in ``dim`` dimensions, as columns (read-only: shared
    between calls)."""
    w = np.random.default_rng(seed).standard_normal((dim, 2))
    w /= np.linalg.norm(w, axis=0)
    w.flags.writeable = False
    return w
