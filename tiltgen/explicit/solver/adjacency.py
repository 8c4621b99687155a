"""Exact adjacency of the regions of a partition: which closures meet in a shared piece of facet.

Regions ``i`` and ``j`` are adjacent when their closures meet in an ``(nth-1)``-dimensional set.
That set lies in a hyperplane carrying a facet of each, with opposite normals, so the candidate
pairs are the pairs of facet rows ``[a | b]`` that are opposite (found by
:func:`~tiltgen.explicit.polytope.reverse_row_pairs`, box faces excluded). A facet may have any
number of them: one region's facet can be shared by several regions on the other side, and rows of
regions far apart can lie on one hyperplane too. A candidate pair is adjacent when the two facets
contain one ball of radius ``lowdim`` (the solver's tolerance for full-dimensional regions, see
:class:`~tiltgen.explicit.tolerances.Tolerances`) within the common hyperplane: regions touching
along a ridge (a lower-dimensional set) have none, and neither have slivers thinner than a region
can be. That is decided exactly (intervals) for one and two free parameters, and beyond by a
containment test at cheap points (facet witnesses from the solver), then, where that does not
decide, by one least-distance problem on the hyperplane per pair (DAQP, answers checked, an LP
where they cannot be trusted: :mod:`tiltgen.explicit.checked_daqp`).

Everything is measured in the parameter box normalised to ``[-1, 1]`` per free parameter, with
unit rows, as in the solver.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np

from tiltgen.explicit.checked_daqp import ClosestPoint, FallbackLP
from tiltgen.explicit.polytope import concatenated_ranges, reverse_row_pairs, sorted_unique
from tiltgen.explicit.tolerances import AdjacencyTolerances, Tolerances

if TYPE_CHECKING:
    from tiltgen.explicit.solver.evaluation import Shared

__all__ = ["Hints", "PairMap", "facet_adjacency"]

_DEFAULT = Tolerances()
# Speed tuning, not tolerances:
# (pair, row) entries per vectorised test, so that the temporaries stay in cache: 2^18 entries
# (50 MB arrays) took the unreduced M = 1's adjacency 0.74 s against 0.30 s, the default's 2.4 s
# against 1.2 s.
_ENTRIES = 1 << 14
# Beyond this many (pair, row) entries containment is tested by region: one product per region
# instead of gathering every pair's rows (4-5x faster from the unreduced M = 1's 1.4 million on).
_GROUPED = 1 << 16
_LAW_PAIRS = 1 << 14  # candidate pairs per vectorised law comparison
_LAW_KEYS = 3  # projections of the laws on a hyperplane (see _LawKeys)
# Candidate pairs per piece at least where the pairs are dealt out (fewer: tested in this
# process). Every worker gets the facets' rows first: the unreduced M = 1's 7,803 pairs (0.15 s)
# took two jobs 0.23-0.27 s in 8 pieces against 0.18-0.23 s here, alternately in one cluster.
_SPLIT_PAIRS = 8192
# Candidate rows from which the facets' rows are sent to the workers ahead, while the candidate
# pairs are found: below, pairs too few to deal out are common (the unreduced M = 1: 0.27 ->
# 0.30 s with its rows sent ahead for nothing).
_AHEAD_ROWS = 1 << 15
_BALL_PAIRS = 1 << 17  # candidate pairs per containment test at the hint points


class PairMap(Protocol):
    """Where the candidate pairs are tested: ``pieces`` parts of them, each
    ``fn(*common, *item)`` for ``item`` in ``items``, the results in order (on workers, with
    ``common`` sent to each once: :meth:`.evaluation.Evaluator.map`)."""

    pieces: int

    def sharing(self, common: tuple, ahead: bool = False) -> AbstractContextManager[Shared]: ...

    def map(self, fn: Callable[..., Any], common: Shared, items: Sequence[tuple]) -> list: ...


class Hints(NamedTuple):
    """Points ``points[k]`` (in ``theta``) on the facet of row ``rows[k]``."""

    rows: np.ndarray
    points: np.ndarray


def facet_adjacency(
    A: np.ndarray,
    b: np.ndarray,
    row_offsets: np.ndarray,
    theta_lb: np.ndarray,
    theta_ub: np.ndarray,
    *,
    candidates: np.ndarray | None = None,
    hints: Hints | None = None,
    laws: tuple[np.ndarray, np.ndarray] | None = None,
    tol: Tolerances = _DEFAULT,
    pair_map: PairMap | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact adjacency of the regions ``A[r] theta <= b[r]`` (rows of region ``i`` in
    ``row_offsets[i]:row_offsets[i+1]``, minimal H-representations): ``(adjacency, offsets)``
    in the convention of :class:`~tiltgen.explicit.partition.Partition` (sorted, symmetric).

    ``candidates`` (a mask of rows) restricts the rows that may be shared (default: all rows but
    the box faces). ``hints`` are points on some rows' facets, tried first (both rows' of a pair
    and their midpoint). ``laws = (K, c)`` of a continuous
    solution (an mp-QP's) rule out pairs whose laws differ on the common hyperplane (on a shared
    piece they are equal, and so on its whole hyperplane). ``tol`` is the solver's tolerances.
    ``pair_map`` tests the pairs in parts (on workers); each pair's verdict is its own, so the
    adjacency is the same.
    """
    row_offsets = np.asarray(row_offsets, dtype=np.int64)
    theta_lb, theta_ub = np.asarray(theta_lb, float), np.asarray(theta_ub, float)
    nr = row_offsets.size - 1
    region = np.repeat(np.arange(nr), np.diff(row_offsets))
    At, bt, center, half, free = _normalised_rows(np.asarray(A, float), np.asarray(b, float),
                                                  theta_lb, theta_ub)  # fmt: skip
    law_keys = None if laws is None else _LawKeys(laws, center, half, free, tol.adjacency)
    facets = _FacetRows(At, bt, region, row_offsets)
    if At.shape[1] <= 2:
        u, v = _candidate_pairs(At, bt, region, candidates, tol.adjacency, law_keys)
        keep = _agreeing(facets, law_keys, u, v)
        u, v = u[keep], v[keep]
        adjacent = _overlap_on_line(facets, u, v, tol)
    else:
        at = None if hints is None else _HintPoints(hints, b.size, center, half, free)
        common = (facets, tol, law_keys, at)
        if pair_map is None:
            u, v = _candidate_pairs(At, bt, region, candidates, tol.adjacency, law_keys)
            adjacent = _adjacent_pairs(*common, u, v, _grouped(facets, u, v))
        else:
            # The rows go to the workers while the candidate pairs are found (the M = 2
            # tiltrotor's: 2.6 s beside 4 s), where there are rows enough for pieces.
            n_rows = b.size if candidates is None else int(np.count_nonzero(candidates))
            with pair_map.sharing(common, ahead=n_rows >= _AHEAD_ROWS) as shared:
                u, v = _candidate_pairs(At, bt, region, candidates, tol.adjacency, law_keys)
                adjacent = _pairs_in_pieces(pair_map, shared, u, v, _grouped(facets, u, v))
    # Both orders of each adjacent pair of regions, once each, sorted by region, then neighbour.
    i, j = region[u[adjacent]], region[v[adjacent]]
    code = sorted_unique(np.concatenate((i * nr + j, j * nr + i)))
    offsets = np.zeros(nr + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(np.bincount(code // nr, minlength=nr))
    return code % nr, offsets


def _pairs_in_pieces(
    pair_map: PairMap, shared: Shared, u: np.ndarray, v: np.ndarray, grouped: bool
) -> np.ndarray:
    """:func:`_adjacent_pairs` of the pairs ``(u, v)`` in parts on ``pair_map`` (here, for too
    few pairs to deal out)."""
    pieces = min(pair_map.pieces, u.size // _SPLIT_PAIRS)
    if pieces <= 1:
        return _adjacent_pairs(*shared.here, u, v, grouped)
    # Consecutive pairs (sorted by u: those of a few hundred regions) in each piece, as in one
    # serial pass: the hint tests go region by region over the regions a piece meets, and
    # pieces dealt out in turn met nearly all of them (the unreduced M = 2's pairs took 48
    # such pieces 105 s against 82 s in one pass; consecutive, 83 s). The pieces differ in
    # cost (0.8-2.6 s there); the map evens out their dealing.
    ends = [k * u.size // pieces for k in range(pieces + 1)]
    items = [(u[lo:hi], v[lo:hi], grouped) for lo, hi in itertools.pairwise(ends)]
    return np.concatenate(pair_map.map(_adjacent_pairs, shared, items))


class _HintPoints:
    """The hints in the normalised free parameters, by row (NaN for rows without one)."""

    def __init__(
        self, hints: Hints, n_rows: int, center: np.ndarray, half: np.ndarray, free: np.ndarray
    ) -> None:
        self.where = np.full(n_rows, -1, dtype=np.intp)
        self.where[np.asarray(hints.rows, dtype=np.intp)] = np.arange(len(hints.rows))
        with np.errstate(invalid="ignore"):
            scaled = (np.asarray(hints.points, float) - center) / np.where(free, half, 1.0)
        self.points = scaled[:, free]

    def at(self, rows: np.ndarray) -> np.ndarray:
        """The hints of ``rows`` (points as rows)."""
        k = self.where[rows]
        out = np.full((rows.size, self.points.shape[1]), np.nan)
        out[k >= 0] = self.points[k[k >= 0]]
        return out


def _agreeing(
    facets: _FacetRows, law_keys: _LawKeys | None, u: np.ndarray, v: np.ndarray
) -> np.ndarray:
    """Per candidate pair, whether the laws agree on the common hyperplane (all, without laws)."""
    if law_keys is None or not u.size:
        return np.ones(u.size, dtype=bool)
    return law_keys.agree(u, facets.region[u], facets.region[v], facets.At, facets.bt)


def _adjacent_pairs(
    facets: _FacetRows,
    tol: Tolerances,
    law_keys: _LawKeys | None,
    at: _HintPoints | None,
    u: np.ndarray,
    v: np.ndarray,
    grouped: bool,
) -> np.ndarray:
    """Per candidate pair, for three or more free parameters: whether the laws agree
    (:meth:`_LawKeys.agree`) and the facets share a ball (:func:`_shared_facets`, tried at
    the hints ``at`` first). A pair's verdict is its own: the pairs may be split anyhow."""
    keep = _agreeing(facets, law_keys, u, v)
    u, v = u[keep], v[keep]
    hu, hv = (None, None) if at is None else (at.at(u), at.at(v))
    out = np.zeros(keep.size, dtype=bool)
    out[keep] = _shared_facets(facets, tol, u, v, hu, hv, grouped)
    return out


class _Normalised(NamedTuple):
    """Rows ``At t <= bt`` in the free parameters ``t`` of ``theta = center + half * t``, unit
    norm (zero rows left zero), and the mask of free parameters."""

    At: np.ndarray
    bt: np.ndarray
    center: np.ndarray
    half: np.ndarray
    free: np.ndarray


def _normalised_rows(
    A: np.ndarray, b: np.ndarray, theta_lb: np.ndarray, theta_ub: np.ndarray
) -> _Normalised:
    """The rows ``A theta <= b`` in the normalised free parameters (:class:`_Normalised`)."""
    free = theta_ub > theta_lb
    center = np.where(free, 0.5 * (theta_lb + theta_ub), theta_lb)
    half = np.where(free, 0.5 * (theta_ub - theta_lb), 0.0)
    At = A[:, free]  # a copy, scaled in place (the rows of a large partition fill GBs)
    At *= half[free]
    bt = b - A @ center
    norms = np.sqrt(np.einsum("ij,ij->i", At, At))
    scale = np.where(norms > 0.0, norms, 1.0)
    At /= scale[:, None]
    return _Normalised(At, bt / scale, center, half, free)


def _candidate_pairs(
    At: np.ndarray,
    bt: np.ndarray,
    region: np.ndarray,
    candidates: np.ndarray | None,
    tol: AdjacencyTolerances,
    law_keys: _LawKeys | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The pairs of opposite rows ``(u, v)`` (within ``tol.match``) of two regions, each pair
    once with ``region[u] < region[v]``; box faces and ``candidates``' complement left out.
    With ``law_keys``, pairs whose laws cannot agree (see :meth:`_LawKeys.agree`) may be left
    out too (a large partition has many regions on either side of one hyperplane: 279 million
    opposite pairs on the M = 2 tiltrotor's, whose laws tell them apart)."""
    rows = np.einsum("ij,ij->i", At, At) > 0.5  # rows on fixed parameters only have a = 0
    largest = np.maximum(At.max(axis=1, initial=0.0), -At.min(axis=1, initial=0.0))
    box_face = (largest >= 1.0 - tol.box_normal) & (np.abs(bt - 1.0) <= tol.box_offset)
    rows &= ~box_face
    if candidates is not None:
        rows &= np.asarray(candidates, dtype=bool)
    idx = rows.nonzero()[0]
    x = np.hstack([At[idx], bt[idx, None]])
    # Each pair once, and never a region with itself.
    if law_keys is None:
        u, v = reverse_row_pairs(x, tol.match, once_by=region[idx])
    else:
        # Searched along the first key; the others rule out most of what that leaves.
        keys = law_keys.project(region[idx], x[:, :-1], x[:, -1])
        slack = law_keys.slack(x[:, -1], tol.match)
        u, v = reverse_row_pairs(x, tol.match, keys, slack, once_by=region[idx])
    return idx[u], idx[v]


class _LawKeys:
    """The laws ``z = K theta + c`` of the regions of a continuous solution, in the normalised
    free parameters ``t`` (``z = Kt t + ct``), restricted to the hyperplanes of facets.

    On the hyperplane ``a't = b`` (``a`` unit) of a facet of region ``r``, its law is
    ``R = [Kt_r - (Kt_r a) a' | (Kt_r a) b + ct_r]`` (the same for ``(-a, -b)``); the laws of
    two regions sharing a piece of it are equal there. :meth:`project` gives ``_LAW_KEYS`` fixed
    random projections of ``R`` (unit), so that candidate pairs can be searched by the first and
    sifted by the others: on the M = 2 tiltrotor's partition the first leaves 10.9 million
    pairs, whose laws agree for 0.53 million, and telling them apart by :meth:`agree` took 23 s.
    """

    def __init__(
        self,
        laws: tuple[np.ndarray, np.ndarray],
        center: np.ndarray,
        half: np.ndarray,
        free: np.ndarray,
        tol: AdjacencyTolerances,
    ) -> None:
        K, c = (np.asarray(x, dtype=float) for x in laws)
        self.Kt = (K * half)[:, :, free]
        self.ct = c + K @ center
        self.tol = tol
        sums = np.abs(self.Kt).sum(axis=2).max(axis=1, initial=0.0)
        scale = np.abs(self.ct).max(axis=1, initial=0.0) + sums
        self.bound = tol.law_rtol * max(1.0, float(scale.max(initial=0.0)))
        nz, nf = self.ct.shape[1], self.Kt.shape[2]
        L = np.random.default_rng(54321).standard_normal((_LAW_KEYS, nz * (nf + 1)))
        L /= np.linalg.norm(L, axis=1, keepdims=True)
        self.L_K, self.L_c = L[:, : nz * nf].reshape(_LAW_KEYS, nz, nf), L[:, nz * nf :]
        self.K_norm = float(np.sqrt((self.Kt**2).sum(axis=(1, 2))).max(initial=0.0))

    def project(self, r: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``<R, L>`` of the rows ``a't = b`` of regions ``r`` for each key's ``L`` (columns):
        ``<Kt_r, L_K> + ct_r L_c + (Kt_r a) (b L_c - L_K a)``."""
        per_region = np.einsum("rzf,lzf->rl", self.Kt, self.L_K) + self.ct @ self.L_c.T
        out = per_region[r]
        for lo in range(0, r.size, _LAW_PAIRS):
            rr, aa = r[lo : lo + _LAW_PAIRS], a[lo : lo + _LAW_PAIRS]
            Ka = np.einsum("pzf,pf->pz", self.Kt[rr], aa)
            w = b[lo : lo + _LAW_PAIRS, None, None] * self.L_c - np.einsum(
                "lzf,pf->plz", self.L_K, aa
            )
            out[lo : lo + rr.size] += np.einsum("pz,plz->pl", Ka, w)
        return out

    def slack(self, b: np.ndarray, match: float) -> float:
        """A bound on each key's ``|project(u) - project(v)|`` for every pair of rows within
        ``match`` of each other's negative whose laws :meth:`agree`: ``|R_u - R_v| <= sqrt(nz)
        bound`` on ``u``'s hyperplane (each component's difference is at most ``bound`` in l1), plus
        what ``v``'s row being off ``u``'s by ``match`` moves ``R_v``
        (``|Kt| (4 + max |b|) match``), with room for round-off."""
        nz = self.ct.shape[1]
        b_max = float(np.abs(b).max(initial=0.0))
        exact = np.sqrt(nz) * self.bound + self.K_norm * (4.0 + b_max) * match
        return 1.01 * exact + 1e-12 * max(1.0, self.K_norm * (1.0 + b_max))

    def agree(
        self, u: np.ndarray, i: np.ndarray, j: np.ndarray, At: np.ndarray, bt: np.ndarray
    ) -> np.ndarray:
        """Per candidate pair (row ``u`` of region ``i``, a row of region ``j``): whether the
        laws agree on row ``u``'s hyperplane ``a't = b`` within ``tol.law_rtol``. With
        ``D = Kt_i - Kt_j`` and ``d = ct_i - ct_j`` the difference on the hyperplane is
        ``(D - (D a) a') t + (D a) b + d``, bounded over the box by the row sums of the first
        term plus the second."""
        keep = np.zeros(u.size, dtype=bool)
        for lo in range(0, u.size, _LAW_PAIRS):
            uu, ii, jj = (x[lo : lo + _LAW_PAIRS] for x in (u, i, j))
            D, d = self.Kt[ii] - self.Kt[jj], self.ct[ii] - self.ct[jj]
            a = At[uu]
            Da = np.einsum("pzf,pf->pz", D, a)
            rest = D - Da[:, :, None] * a[:, None, :]
            gap = np.abs(rest).sum(axis=2) + np.abs(Da * bt[uu][:, None] + d)
            keep[lo : lo + uu.size] = gap.max(axis=1, initial=0.0) <= self.bound
        return keep


class _PairRows(NamedTuple):
    """A chunk of candidate pairs: their slice of the pairs, per entry the row and the pair, and
    where each pair's segment of entries starts."""

    pairs: slice
    rows: np.ndarray
    pair: np.ndarray
    bounds: np.ndarray


class _FacetRows:
    """The normalised rows of all regions, and the rows that bound two facets of a pair."""

    def __init__(
        self, At: np.ndarray, bt: np.ndarray, region: np.ndarray, row_offsets: np.ndarray
    ) -> None:
        self.At, self.bt, self.region, self.row_offsets = At, bt, region, row_offsets
        self.sizes = np.diff(row_offsets)
        self.nf = At.shape[1]

    def entries(self, u: np.ndarray, v: np.ndarray) -> Iterator[_PairRows]:
        """Chunks of pairs: the rows of ``u``'s region but ``u`` and of ``v``'s region but ``v``,
        pair after pair (``u`` and ``v`` rows of two different regions)."""
        offsets = self.row_offsets
        i, j = self.region[u], self.region[v]
        ends = np.cumsum(self.sizes[i] + self.sizes[j])
        lo = 0
        while lo < u.size:
            base = ends[lo - 1] if lo else 0
            hi = max(lo + 1, int(np.searchsorted(ends, base + _ENTRIES, side="right")))
            ii, jj = i[lo:hi], j[lo:hi]
            # Per pair the two regions' row ranges, one after the other.
            starts = np.stack((offsets[ii], offsets[jj]), axis=1).ravel()
            seg = np.stack((self.sizes[ii], self.sizes[jj]), axis=1).ravel()
            q, bounds = concatenated_ranges(starts, seg)
            pair = np.repeat(np.arange(lo, hi), seg[0::2] + seg[1::2])
            keep = (q != u[pair]) & (q != v[pair])
            # Each pair's segment loses exactly its two own rows.
            yield _PairRows(
                slice(lo, hi), q[keep], pair[keep], bounds[0::2] - 2 * np.arange(hi - lo)
            )
            lo = hi


def _overlap_on_line(
    facets: _FacetRows, u: np.ndarray, v: np.ndarray, tol: Tolerances
) -> np.ndarray:
    """Per pair, exactly for one or two free parameters: whether the facets (intervals of the
    line ``a't = b``, or its point) share an interval of length ``2 lowdim`` (for one parameter:
    whether the point satisfies both regions' other rows)."""
    At, bt, nf = facets.At, facets.bt, facets.nf
    parallel, feasible = tol.adjacency.parallel, tol.checks.feasible
    out = np.zeros(u.size, dtype=bool)
    if not u.size:
        return out
    a = At[u]
    x0 = bt[u][:, None] * a  # the foot of the origin on the hyperplane
    d = np.column_stack([-a[:, 1], a[:, 0]]) if nf == 2 else np.zeros((u.size, 1))
    for pairs, q, pair, bounds in facets.entries(u, v):
        Aq = At[q]
        slope = np.einsum("ij,ij->i", Aq, d[pair])  # row q along the line: slope s <= room
        room = bt[q] - np.einsum("ij,ij->i", Aq, x0[pair])
        with np.errstate(divide="ignore", invalid="ignore"):
            limit = room / slope
        # Rows with |slope| <= parallel bound nothing, and block the line if room < 0; per pair
        # the least upper bound, greatest lower bound and any blocking row.
        bound = np.stack(
            (
                np.where(slope > parallel, limit, np.inf),
                np.where(slope < -parallel, -limit, np.inf),
                np.where((np.abs(slope) <= parallel) & (room < -feasible), -1.0, 0.0),
            )
        )
        hi, minus_lo, blocked = _segment_min(bound, bounds, pair.size)
        length = 2.0 * tol.lowdim if nf == 2 else 0.0
        out[pairs] = (blocked >= 0.0) & (hi + minus_lo >= length)
    return out


def _shared_facets(
    facets: _FacetRows,
    tol: Tolerances,
    u: np.ndarray,
    v: np.ndarray,
    hu: np.ndarray | None,
    hv: np.ndarray | None,
    grouped: bool,
) -> np.ndarray:
    """Per pair, for three or more free parameters: whether the facets share a ball of radius
    ``lowdim``, shown at the hint points ``hu``, ``hv`` (per pair, on row ``u``'s and row
    ``v``'s facet, normalised; NaN where unknown) and their midpoint where that suffices, else
    by an LDP on the hyperplane. ``grouped``: the points' rows gathered region by region
    (:func:`_grouped` of all the pairs, so that the arithmetic does not depend on how they are
    split)."""
    adjacent = np.zeros(u.size, dtype=bool)
    if hu is not None and hv is not None:
        # Both rows' points and their midpoint, in one pass per block of pairs (NaN points
        # certify nothing; blocks as the pieces on workers: each pair's verdict is its own).
        for lo in range(0, u.size, _BALL_PAIRS):
            part = slice(lo, lo + _BALL_PAIRS)
            hu_, hv_, u_, v_ = hu[part], hv[part], u[part], v[part]
            points = np.concatenate((hu_, hv_, 0.5 * (hu_ + hv_)))
            uuu, vvv = np.concatenate((u_, u_, u_)), np.concatenate((v_, v_, v_))
            ball = _ball_at(facets, points, uuu, vvv, tol.lowdim, grouped)
            adjacent[part] = ball.reshape(3, u_.size).any(axis=0)
    todo = (~adjacent).nonzero()[0]
    if todo.size:
        targets = None if hu is None else hu[todo]
        adjacent[todo] = _HyperplaneLDP(facets, tol).shared(u[todo], v[todo], targets)
    return adjacent


def _grouped(facets: _FacetRows, u: np.ndarray, v: np.ndarray) -> bool:
    """Whether :func:`_ball_at` for the pairs ``(u, v)``, at their three points each, takes
    their rows region by region (too many to gather pair by pair)."""
    sizes, region = facets.sizes, facets.region
    return 3 * int(sizes[region[u]].sum() + sizes[region[v]].sum()) > _GROUPED


def _ball_at(
    facets: _FacetRows,
    points: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    radius: float,
    grouped: bool,
) -> np.ndarray:
    """Per pair: whether ``points`` (projected onto row ``u``'s hyperplane) has slack at least
    ``radius`` in every row of both facets (the rows of ``u``'s region but ``u`` and of ``v``'s
    but ``v``): then the ball of that radius about it within the hyperplane lies in both (a row's
    part within the hyperplane is at most unit). The rows of all pairs at once, or
    (``grouped``, for many pairs) region by region."""
    a = facets.At[u]
    x = points - (np.einsum("ij,ij->i", a, points) - facets.bt[u])[:, None] * a
    if not grouped:
        return _ball_at_pairs(facets, x, u, v, radius)
    return _ball_at_by_region(facets, x, u, v, radius)


def _ball_at_pairs(
    facets: _FacetRows, x: np.ndarray, u: np.ndarray, v: np.ndarray, radius: float
) -> np.ndarray:
    """:func:`_ball_at` at the projected points ``x`` with the rows of all pairs gathered."""
    At, bt = facets.At, facets.bt
    out = np.zeros(u.size, dtype=bool)
    for pairs, q, pair, bounds in facets.entries(u, v):
        slack = bt[q] - np.einsum("ij,ij->i", At[q], x[pair])
        out[pairs] = _segment_min(slack, bounds, pair.size) >= radius
    return out


def _ball_at_by_region(
    facets: _FacetRows, x: np.ndarray, u: np.ndarray, v: np.ndarray, radius: float
) -> np.ndarray:
    """:func:`_ball_at` at the projected points ``x``, region by region: one matrix product for
    all points on its facets."""
    At, bt, offsets = facets.At, facets.bt, facets.row_offsets
    out = np.ones(u.size, dtype=bool)
    for rows in (u, v):
        side = facets.region[rows]
        order = np.argsort(side, kind="stable")
        first = np.flatnonzero(np.diff(side[order], prepend=-1))
        for lo, hi in zip(first.tolist(), [*first[1:].tolist(), order.size], strict=True):
            P = order[lo:hi]
            r0, r1 = offsets[side[P[0]]], offsets[side[P[0]] + 1]
            slack = bt[r0:r1, None] - At[r0:r1] @ x[P].T
            slack[rows[P] - r0, np.arange(P.size)] = np.inf
            out[P] &= slack.min(axis=0) >= radius
    return out


class _HyperplaneLDP:
    """Whether two facets share a ball, by least-distance problems on their hyperplane.

    On the hyperplane, ``t = x0 + N y`` (``x0`` the foot of the origin, ``N`` an orthonormal
    basis of ``a``'s complement from the Householder reflection ``H = I - 2 w w' / w'w``,
    ``w = a + sign(a_0) e_0``, which maps ``a`` to ``-sign(a_0) e_0``), the other rows become
    ``(A_q N) y <= b_q - A_q x0`` and are scaled to unit norm, so the ball is the set shrunk by
    the radius: the feasibility LDPs of the solver's own candidates, with its checks
    (:meth:`~tiltgen.explicit.checked_daqp.ClosestPoint.interior_point`).
    """

    def __init__(self, facets: _FacetRows, tol: Tolerances) -> None:
        self.facets, self.tol = facets, tol
        # A point of the box on a hyperplane that meets it is within 2 sqrt(nf) of the foot of
        # the origin on it: a bound on the LPs' coordinates on the hyperplane. HiGHS's presolve
        # costs more than it saves on these small LPs.
        reach = 2.0 * np.sqrt(facets.nf) + 1.0
        self.reach = reach
        self.points = ClosestPoint(
            facets.nf - 1, tol.checks, FallbackLP(bounds=(-reach, reach), presolve=False)
        )
        self.radius_lp = FallbackLP(bounds=(-reach, reach), margin=True, presolve=False)

    def shared(self, u: np.ndarray, v: np.ndarray, targets: np.ndarray | None) -> np.ndarray:
        """Per pair: whether the facets of rows ``u`` and ``v`` share a ball of radius
        ``lowdim`` within row ``u``'s hyperplane, the LDPs started from ``targets`` (rows, NaN
        where unknown; None: the foot of the origin).

        The rows of all pairs are transformed at once (rows parallel to the hyperplane are
        constants: they empty the set or drop out), then one pair after the other is tested
        (one LDP for most).
        """
        At, bt, parallel = self.facets.At, self.facets.bt, self.tol.adjacency.parallel
        out = np.zeros(u.size, dtype=bool)
        a = At[u]
        x0 = bt[u][:, None] * a
        w = a.copy()
        w[:, 0] += np.where(a[:, 0] >= 0.0, 1.0, -1.0)
        scale = 1.0 / (1.0 + np.abs(a[:, 0]))  # 2 / w'w for unit a
        starts = np.zeros((u.size, self.facets.nf - 1))
        if targets is not None:
            z = np.where(np.isfinite(targets), targets, x0) - x0  # (H z)[1:] on the hyperplane
            starts = z[:, 1:] - (scale * np.einsum("ij,ij->i", z, w))[:, None] * w[:, 1:]
        for pairs, q, pair, bounds in self.facets.entries(u, v):
            Aq = At[q]
            C = (
                Aq[:, 1:]
                - (np.einsum("ij,ij->i", Aq, w[pair]) * scale[pair])[:, None] * w[pair, 1:]
            )
            norms = np.sqrt(np.einsum("ij,ij->i", C, C))
            room = bt[q] - np.einsum("ij,ij->i", Aq, x0[pair])
            flat = norms <= parallel
            blocking = (flat & (room < -self.tol.checks.feasible)).astype(float)
            blocked = -_segment_min(-blocking, bounds, q.size)
            keep = ~flat
            C = C[keep] / norms[keep, None]
            room = room[keep] / norms[keep]
            # The pairs' segments once parallel rows are out.
            kept = np.concatenate(([0], np.cumsum(keep)))
            first, ends = kept[bounds], kept[np.append(bounds[1:], q.size)]
            for k, lo, hi in zip(
                range(pairs.start, pairs.stop), first.tolist(), ends.tolist(), strict=True
            ):
                if blocked[k - pairs.start] > 0.0:
                    continue
                out[k] = hi == lo or self._contains_ball(C[lo:hi], room[lo:hi], starts[k])
        return out

    def _contains_ball(self, C: np.ndarray, room: np.ndarray, start: np.ndarray) -> bool:
        """Whether ``{C y <= room - lowdim}`` (unit rows) is non-empty."""
        radius = self.tol.lowdim
        return self.points.interior_point(C, room, radius, start, self._last_resort) is not None

    def _last_resort(
        self, C: np.ndarray, room: np.ndarray, shrunk: np.ndarray
    ) -> np.ndarray | None:
        """The decision where DAQP finds the shrunk set empty but not the unshrunk one: a point
        of ``{C y + r <= room}`` with ``r`` at least ``lowdim`` (up to ``radius_rtol``) from the
        LP ``max r`` (unit rows: ``r`` is the radius within the hyperplane), or None."""
        radius = self.tol.lowdim
        # Touching along a ridge: two rows that are nearly opposite, c_q = -c_p + e, hold the set
        # to a slab of width room_p + room_q + |e| reach (|y| <= reach), too thin for the ball.
        gap = np.sqrt(np.maximum(2.0 + 2.0 * (C @ C.T), 0.0))  # |c_p + c_q|
        if (room[:, None] + room[None, :] + gap * self.reach).min() < 2.0 * radius:
            return None
        accept = -radius * (1.0 - self.tol.adjacency.radius_rtol)
        no_lower = self.points.no_lower(room.size)
        return self.points.lp_point(C, room, no_lower, lp=self.radius_lp, accept=accept)


def _segment_min(values: np.ndarray, bounds: np.ndarray, n: int) -> np.ndarray:
    """The minimum of ``values`` (along the last axis, of length ``n``) over each segment
    starting at ``bounds`` (+inf if empty)."""
    out = np.full((*values.shape[:-1], bounds.size), np.inf)
    if not n:
        return out
    nonempty = np.append(bounds[1:], n) > bounds
    out[..., nonempty] = np.minimum.reduceat(values, bounds[nonempty], axis=-1)
    return out
