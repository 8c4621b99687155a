"""Point location in an explicit MPC partition: compact tables and a binary search tree.

The tree is the one of Tøndel, Johansen & Bemporad, "Evaluation of piecewise affine control via
binary search tree", Automatica 39 (2003): every internal node holds a hyperplane ``h'theta = d``
(a region facet), the leaves hold an affine law. Unlike a tree over regions, it separates *laws*:
two regions with the same first move need never be told apart, which is where the tree gets most
of its depth back. Leaves keep the regions of their law that meet the leaf's cell and, to tell
the firmware whether ``theta`` really lies in one of them, those regions' facets on the outer
boundary of the partition (equivalent inside the cell, and far fewer rows; see
:class:`SearchTree`).

Complexity reduction that keeps the law exact inside the partition (:func:`compact_partition`):

* only the first ``nu`` entries of ``z`` (the move applied) are kept, and laws equal on those
  entries up to ``law_tol`` (round-off of the solver) are stored once;
* box rows are dropped from the regions: the firmware checks the box first, once, so a region's
  box facets are implied.

Saturated laws are *not* merged by clipping (Kvasnica & Fikar 2010): the merged law is exact
only where every clipped region lies beyond the bound of the law that replaces it, a certificate
per pair of regions that multi-input laws (which saturate one input while the others stay
affine) rarely pass. A saturated constant is instead simply one more shared law, stored once.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from tiltgen.explicit.checked_daqp import INF, ClosestPoint, FallbackLP
from tiltgen.explicit.partition import Partition
from tiltgen.explicit.polytope import reverse_row_pairs
from tiltgen.explicit.tolerances import CheckTolerances, TreeTolerances

__all__ = [
    "CompactPartition",
    "SearchTree",
    "TreeTooLargeError",
    "build_tree",
    "compact_partition",
    "default_nu",
]

_TOLERANCES = TreeTolerances()
# The effort of the split heuristic, not tolerances:
_RAYS = 16  # sample directions per region for the split heuristic (in +- pairs)
_MAX_CANDIDATES = 256  # hyperplanes scored per node (a seeded subset beyond that)
_LOOKAHEAD = 3  # best estimated splits applied exactly at each node
_SCORE_CHUNK = 64  # candidate hyperplanes scored per vectorised pass
# Laws are grouped for the exact comparison by rounding to this many times their tolerance.
_LAW_KEY = 1e3


class TreeTooLargeError(ValueError):
    """The tree construction exceeded its work budget (``max_region_visits`` of
    :func:`build_tree`): the partition's facets cut too many regions for an exact tree of
    reasonable size; the sequential search remains exact."""


def default_nu(partition: Partition, nu: int | None = None) -> int:
    """The number of leading entries of ``z`` the firmware applies: ``nu`` if given, else
    ``partition.meta["nu"]`` if present, else all of ``z``."""
    nz = partition.K.shape[1]
    nu = int(partition.meta.get("nu", nz)) if nu is None else int(nu)
    if not 1 <= nu <= nz:
        raise ValueError(f"nu must be in 1..{nz}, got {nu}")
    return nu


@dataclass(frozen=True, eq=False)
class CompactPartition:
    """The partition as the firmware stores it.

    ``laws[k] = [K_k | c_k]`` (``nu x (nth+1)``) are the distinct first-move laws,
    ``region_law[i]`` the law of region ``i`` (its representative is the lowest-index region with
    that law). Region ``i`` is ``rows[r, :nth] @ theta <= rows[r, nth]`` for ``r`` in
    ``row_offsets[i]:row_offsets[i+1]`` intersected with the box ``theta_lb <= theta <= theta_ub``
    (box rows removed). ``law_error`` bounds ``|u_stored - u_region|_inf`` over the box.
    """

    nu: int
    theta_lb: np.ndarray
    theta_ub: np.ndarray
    laws: np.ndarray
    region_law: np.ndarray
    rows: np.ndarray
    row_offsets: np.ndarray
    law_error: float

    @property
    def nth(self) -> int:
        return self.theta_lb.shape[0]

    @property
    def n_regions(self) -> int:
        return self.region_law.shape[0]

    @property
    def n_laws(self) -> int:
        return self.laws.shape[0]


def compact_partition(
    partition: Partition, nu: int | None = None, tol: TreeTolerances = _TOLERANCES
) -> CompactPartition:
    """Deduplicate the first-move laws (equal within ``tol.law_rtol``) and drop the box rows of
    ``partition`` (see module doc)."""
    nu = default_nu(partition, nu)
    nr, nth = partition.n_regions, partition.theta_lb.shape[0]
    if nr == 0:
        raise ValueError("the partition has no regions")
    laws = np.concatenate([partition.K[:, :nu, :], partition.c[:, :nu, None]], axis=2)
    theta_abs = np.maximum(np.abs(partition.theta_lb), np.abs(partition.theta_ub))
    weights = np.append(theta_abs, 1.0)  # |K theta + c| <= sum |K_j| |theta_j|max + |c|
    u_scale = max(1.0, float(np.max(np.abs(laws) @ weights)))
    law_tol = tol.law_rtol * u_scale
    # Candidate groups by coarse rounding, then an exact bound within each group: a rounding
    # boundary can split equal laws (less compression) but never merge different ones.
    keys = np.round(laws.reshape(nr, -1) / (_LAW_KEY * law_tol)).astype(np.int64)
    _, group = np.unique(keys, axis=0, return_inverse=True)
    region_law = np.full(nr, -1, dtype=np.int64)
    reps: list[int] = []
    err = 0.0
    group_reps: dict[int, list[int]] = {}
    for i in range(nr):
        for k in group_reps.setdefault(int(group[i]), []):
            gap = float(np.max(np.abs(laws[i] - laws[reps[k]]) @ weights))
            if gap <= law_tol:
                region_law[i] = k
                err = max(err, gap)
                break
        else:
            region_law[i] = len(reps)
            group_reps[int(group[i])].append(len(reps))
            reps.append(i)
    keep = ~_box_rows(partition, tol)
    counts = np.bincount(_region_of_row(partition)[keep], minlength=nr)
    rows = np.hstack([partition.A, partition.b[:, None]])[keep]
    return CompactPartition(
        nu=nu,
        theta_lb=partition.theta_lb,
        theta_ub=partition.theta_ub,
        laws=laws[reps],
        region_law=region_law,
        rows=rows.reshape(-1, nth + 1),
        row_offsets=np.concatenate([[0], np.cumsum(counts)]),
        law_error=err,
    )


def _box_rows(partition: Partition, tol: TreeTolerances) -> np.ndarray:
    """Which rows of ``partition.A theta <= b`` are a face of the box ``theta_lb, theta_ub``
    (within ``tol.box_face``)."""
    A, b = partition.A, partition.b
    nth = A.shape[1]
    j = np.argmax(np.abs(A), axis=1)
    sign = np.sign(A[np.arange(len(b)), j])
    unit = np.abs(np.abs(A[np.arange(len(b)), j]) - 1.0) <= tol.box_face
    if nth > 1:
        off = np.abs(A).sum(axis=1) - np.abs(A[np.arange(len(b)), j]) <= tol.box_face
        unit &= off
    face = np.where(sign > 0, partition.theta_ub[j], -partition.theta_lb[j])
    return unit & (np.abs(b - face) <= tol.box_face * _box_scale(partition))


def _box_scale(partition: Partition) -> float:
    """The scale of the parameter box, ``max(1, |theta_lb|, |theta_ub|)``."""
    return max(1.0, float(np.max(np.abs(np.r_[partition.theta_lb, partition.theta_ub]))))


def _region_of_row(partition: Partition) -> np.ndarray:
    """The region each row of ``partition.A`` belongs to."""
    return np.repeat(np.arange(partition.n_regions), np.diff(partition.row_offsets))


@dataclass(frozen=True, eq=False)
class SearchTree:
    """A binary search tree over the laws of a :class:`CompactPartition`, stored breadth-first.

    Internal node ``n`` (``0 <= n < n_internal``) tests ``hyperplanes[node_hyperplane[n]] =
    [h | d]``: ``h @ theta <= d`` continues at ``node_children[n, 0]``, otherwise at
    ``node_children[n, 1]``. A child ``k < n_internal`` is an internal node, ``k >= n_internal``
    is leaf ``k - n_internal`` (with no internal node the tree is leaf 0). Leaf ``l`` applies law
    ``leaf_law[l]``; its candidate regions, all with that law and meeting the leaf's cell, are
    ``leaf_regions[leaf_offsets[l]:leaf_offsets[l+1]]`` (a cell that meets no region keeps the
    region nearest to it, so the firmware always has a law to fall back on).

    Whether ``theta`` (in the box) lies in a candidate needs only the candidates' facets on the
    partition's outer boundary: inside the cell every region met has the leaf's law, the union
    of all regions is the convex feasible set, and in the cell it is cut out by those facets.
    They are ``outer_rows[leaf_checks[leaf_check_offsets[l]:leaf_check_offsets[l+1]]]`` as
    ``[a | b]`` (``a @ theta <= b``; row 0 is never satisfied and marks a cell outside the
    partition). This is the firmware's test: the tree needs no region rows.

    The depth of a leaf is the number of hyperplanes evaluated to reach it; ``depth_mean`` is
    the unweighted mean over leaves. ``unresolved_leaves`` counts leaves whose cell still met
    several laws when no facet was left to split on (overlapping regions with different laws; 0
    for a valid partition). ``region_visits`` measures the construction's work (see
    :func:`build_tree`).
    """

    tables: CompactPartition
    hyperplanes: np.ndarray
    node_hyperplane: np.ndarray
    node_children: np.ndarray
    leaf_law: np.ndarray
    leaf_offsets: np.ndarray
    leaf_regions: np.ndarray
    outer_rows: np.ndarray
    leaf_check_offsets: np.ndarray
    leaf_checks: np.ndarray
    leaf_depth: np.ndarray
    build_seconds: float
    lp_solves: int
    region_visits: int
    unresolved_leaves: int

    @property
    def n_internal(self) -> int:
        return self.node_hyperplane.shape[0]

    @property
    def n_leaves(self) -> int:
        return self.leaf_law.shape[0]

    @property
    def depth_max(self) -> int:
        return int(self.leaf_depth.max())

    @property
    def depth_mean(self) -> float:
        return float(self.leaf_depth.mean())

    def leaf(self, theta: np.ndarray) -> int:
        """The leaf ``theta`` reaches (the firmware's descent, in double)."""
        theta = np.asarray(theta, dtype=np.float64)
        k = 0
        while k < self.n_internal:
            hd = self.hyperplanes[self.node_hyperplane[k]]
            k = int(self.node_children[k, int(hd[:-1] @ theta > hd[-1])])
        return k - self.n_internal if self.n_internal else 0

    def contains(self, theta: np.ndarray, eps: float = 1e-8) -> bool:
        """Whether ``theta`` passes its leaf's check, i.e. lies in the partition (within
        ``eps``; ``theta`` in the box)."""
        theta = np.asarray(theta, dtype=np.float64)
        leaf = self.leaf(theta)
        rows = self.outer_rows[
            self.leaf_checks[self.leaf_check_offsets[leaf] : self.leaf_check_offsets[leaf + 1]]
        ]
        return bool(np.all(rows[:, :-1] @ theta - rows[:, -1] <= eps))

    def law(self, theta: np.ndarray) -> np.ndarray:
        """The first move the tree's leaf applies at ``theta`` (valid inside the partition)."""
        kc = self.tables.laws[self.leaf_law[self.leaf(theta)]]
        return kc[:, :-1] @ np.asarray(theta, dtype=np.float64) + kc[:, -1]


def build_tree(
    partition: Partition,
    *,
    nu: int | None = None,
    seed: int = 0,
    tol: TreeTolerances = _TOLERANCES,
    max_region_visits: int | None = None,
) -> SearchTree:
    """Build the search tree of Tøndel, Johansen & Bemporad (2003) over the distinct laws.

    Candidate splits are the regions' facets (box facets excluded, as the root cell is the box),
    normalised with a sign convention and deduplicated. At each node the split minimising the
    larger number of laws on either side (then their sum, then the regions cut) is chosen,
    scored on sample points of the regions (interior points and points along rays from them)
    for speed. The chosen split is then applied exactly: a region goes to a side if it has a
    sample point there, or an LP (DAQP, HiGHS as fallback) finds one in the region, the cell and
    that side; a region whose facet the split is lies on one side only by construction.

    The work is about proportional to the region visits: the sum, over the nodes split, of the
    regions meeting the node's cell. When every split cuts a large share of the regions (a
    high-dimensional partition of long, thin regions), they grow geometrically with the depth
    and so does the tree. ``max_region_visits`` (None: no limit) bounds them: past it,
    :class:`TreeTooLargeError` is raised instead of building on.
    """
    start = time.perf_counter()
    tables = compact_partition(partition, nu, tol)
    builder = _Builder(partition, tables, np.random.default_rng(seed), tol, max_region_visits)
    tree = builder.run()
    return SearchTree(tables=tables, **tree, build_seconds=time.perf_counter() - start)


@dataclass
class _Node:
    regions: np.ndarray
    cell_hp: list[int]  # hyperplane index per cell row (signed side in cell_side)
    cell_side: list[int]  # +1: h theta <= d, -1: h theta >= d
    depth: int
    hyperplane: int = -1
    children: tuple[int, int] = (-1, -1)


class _Hyperplanes:
    """The catalogue of candidate splits: the partition's non-box facets in sign-canonical form,
    deduplicated, with per (kept) row its region, hyperplane and side, and the partition's outer
    boundary (see :func:`_boundary_rows`)."""

    def __init__(self, partition: Partition, tol: TreeTolerances) -> None:
        self.p = partition
        nth = partition.theta_lb.shape[0]
        rows = np.hstack([partition.A, partition.b[:, None]])
        keep = ~_box_rows(partition, tol)
        # Sign-canonical form: the first clearly non-zero coefficient of h is positive.
        first = np.argmax(np.abs(rows[:, :nth]) > tol.sign, axis=1)
        sign = np.sign(rows[np.arange(len(rows)), first])
        canon = rows * sign[:, None]
        unit = np.append(np.ones(nth), _box_scale(partition))
        key = np.round(canon / unit, tol.hyperplane_decimals)
        _, first_row, inverse = np.unique(key[keep], axis=0, return_index=True, return_inverse=True)
        self.hyperplanes = canon[keep][first_row]
        self.row_region = _region_of_row(partition)[keep]
        self.row_hp = inverse.ravel()
        self.row_sign = sign[keep].astype(np.int64)
        self.outer_rows, self.row_outer = _boundary_rows(partition, keep, tol)

    def cell(self, node: _Node) -> tuple[np.ndarray, np.ndarray]:
        """The cell of ``node`` as ``A theta <= b`` (its path's hyperplanes, box excluded)."""
        if not node.cell_hp:
            return np.zeros((0, self.p.theta_lb.shape[0])), np.zeros(0)
        hd = self.hyperplanes[node.cell_hp] * np.asarray(node.cell_side)[:, None]
        return hd[:, :-1], hd[:, -1]

    def facet_signs(self, regions: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """(candidates, regions): +1 if the candidate is a facet with the region below it
        (``h theta <= d`` on the region), -1 if above, 0 if it is no facet of the region."""
        pos_c = np.full(self.hyperplanes.shape[0], -1)
        pos_c[candidates] = np.arange(candidates.size)
        pos_r = np.full(self.p.n_regions, -1)
        pos_r[regions] = np.arange(regions.size)
        sel = (pos_r[self.row_region] >= 0) & (pos_c[self.row_hp] >= 0)
        F = np.zeros((candidates.size, regions.size), dtype=np.int64)
        F[pos_c[self.row_hp[sel]], pos_r[self.row_region[sel]]] = self.row_sign[sel]
        return F

    def leaf_checks(self, regions: np.ndarray) -> np.ndarray:
        """The outer rows (indices into ``outer_rows``) of the ``regions``' facets."""
        mine = np.zeros(self.p.n_regions, dtype=bool)
        mine[regions] = True
        checks = self.row_outer[mine[self.row_region]]
        return np.unique(checks[checks > 0])


class _Samples:
    """Sample points per region: its interior point and points 9/10 of the way to its boundary
    along seeded random directions (in +- pairs), and the points the exact splits find."""

    def __init__(self, partition: Partition, rng: np.random.Generator, tol: TreeTolerances):
        self.points = [_ray_points(partition, i, rng, tol.ray) for i in range(partition.n_regions)]

    def __getitem__(self, region: int) -> np.ndarray:
        return self.points[region]

    def add(self, region: int, point: np.ndarray) -> None:
        """One more sample point of ``region``."""
        self.points[region] = np.vstack([self.points[region], point])

    def in_cell(
        self, regions: np.ndarray, A: np.ndarray, b: np.ndarray, margin: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The sample points of ``regions`` in the cell ``A theta <= b + margin``, and their
        owners' positions in ``regions``."""
        pts, owner = [], []
        for pos, r in enumerate(regions):
            P = self.points[r]
            P = P[np.all(P @ A.T <= b + margin, axis=1)] if A.shape[0] else P
            pts.append(P)
            owner.append(np.full(P.shape[0], pos))
        return np.vstack(pts), np.concatenate(owner)


def _ray_points(partition: Partition, i: int, rng: np.random.Generator, ray: float) -> np.ndarray:
    """The interior point of region ``i`` and points 9/10 of the way to its boundary along
    ``_RAYS`` seeded random directions (rows with ``a'd <= ray`` do not stop a ray)."""
    A, b = partition.region(i)
    p0 = partition.interior_points[i]
    half = rng.standard_normal((_RAYS // 2, p0.shape[0]))
    D = np.vstack([half, -half])
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    AD = A @ D.T
    slack = (b - A @ p0)[:, None]
    with np.errstate(divide="ignore"):
        t = np.where(AD > ray, slack / np.where(AD > ray, AD, 1.0), np.inf).min(axis=0)
    t = np.where(np.isfinite(t), t, 0.0)
    return np.vstack([p0, p0 + 0.9 * t[:, None] * D])


class _Splitter:
    """The exact split of a node's regions by a hyperplane, with the LPs it takes.

    A region goes to a side if it has a sample point there with a margin of ``side_tol`` to every
    row of the region, the cell and the side, or a point of the region, the cell and the side
    shrunk by twice that margin exists (DAQP, checked within ``side_tol``; HiGHS's largest margin
    where DAQP fails or its answer fails the check): intersections thinner than that (touching
    faces, slivers) carry no volume and would only keep laws apart forever.
    """

    def __init__(
        self,
        partition: Partition,
        hyperplanes: _Hyperplanes,
        samples: _Samples,
        tol: TreeTolerances,
    ) -> None:
        self.p, self.hyperplanes, self.samples = partition, hyperplanes, samples
        self.side_tol = tol.side_rtol * _box_scale(partition)
        check = CheckTolerances(daqp=tol.daqp, daqp_sing=None, feasible=self.side_tol, highs=None)
        lp = FallbackLP(bounds=(partition.theta_lb, partition.theta_ub), margin=True)
        self.points = ClosestPoint(partition.theta_lb.shape[0], check, lp)

    @property
    def lp_solves(self) -> int:
        return self.points.n_daqp

    def split(self, node: _Node, j: int) -> tuple[np.ndarray, np.ndarray]:
        """The regions of ``node`` below (``h theta <= d``) and above hyperplane ``j``."""
        h, d = self.hyperplanes.hyperplanes[j, :-1], self.hyperplanes.hyperplanes[j, -1]
        A_cell, b_cell = self.hyperplanes.cell(node)
        m = self.side_tol
        F = self.hyperplanes.facet_signs(node.regions, np.array([j]))[0]
        below, above = [], []
        for pos, r in enumerate(node.regions):
            P = self.samples[r]
            P = P[np.all(P @ A_cell.T <= b_cell - m, axis=1)]
            s = P @ h - d
            A_r, b_r = self.p.region(r)
            for side, out in ((1, below), (-1, above)):
                if F[pos] == -side:
                    continue  # the region's own facet: it lies on the other side
                if np.any(side * s < -m):
                    out.append(r)
                    continue
                # Tightened by twice the margin so that the checked answer keeps one.
                A = np.vstack([A_r, A_cell, side * h])
                b = np.concatenate([b_r, b_cell, [side * d]]) - 2.0 * m
                point = self.points.closest(self.p.interior_points[r], A, b, np.full(b.size, -INF))
                if point is not None:
                    self.samples.add(r, point)
                    out.append(r)
        return np.array(below, dtype=np.int64), np.array(above, dtype=np.int64)

    def nearest_region(self, node: _Node) -> int:
        """The region with the smallest largest violation at a point of ``node``'s cell."""
        A, b = self.hyperplanes.cell(node)
        lb, ub = self.p.theta_lb, self.p.theta_ub
        centre = 0.5 * (lb + ub)
        # The box as simple bounds ahead of the cell's rows.
        upper, lower = np.concatenate([ub, b]), np.concatenate([lb, np.full(b.size, -INF)])
        point = self.points.closest(centre, A, upper, lower)
        point = centre if point is None else point
        viol = self.p.A @ point - self.p.b
        worst = np.full(self.p.n_regions, -np.inf)
        np.maximum.at(worst, _region_of_row(self.p), viol)
        return int(np.argmin(worst))


class _Estimate:
    """The split heuristic: candidate hyperplanes scored on the regions' sample points."""

    def __init__(
        self,
        tables: CompactPartition,
        hyperplanes: _Hyperplanes,
        samples: _Samples,
        rng: np.random.Generator,
        side_tol: float,
    ) -> None:
        self.tables, self.hyperplanes, self.samples = tables, hyperplanes, samples
        self.rng, self.side_tol = rng, side_tol

    def choose(self, node: _Node) -> list[int]:
        """The best few hyperplanes to split ``node`` on by the estimate, best first (none if
        no facet is left to split on)."""
        hyperplanes = self.hyperplanes
        mine = np.isin(hyperplanes.row_region, node.regions)
        candidates = np.setdiff1d(np.unique(hyperplanes.row_hp[mine]), node.cell_hp)
        if candidates.size == 0:
            return []
        A, b = hyperplanes.cell(node)
        pts, owner = self.samples.in_cell(node.regions, A, b, self.side_tol)
        L = self.law_indicator(node.regions)
        subset = candidates
        if candidates.size > _MAX_CANDIDATES:
            subset = np.sort(self.rng.choice(candidates, _MAX_CANDIDATES, replace=False))
        scores = self._score(node, subset, pts, owner, L)
        if scores[0, 0] and subset.size < candidates.size:
            scores = self._score(node, candidates, pts, owner, L)
        return [int(j) for j in scores[:_LOOKAHEAD, -1]]

    def law_indicator(self, regions: np.ndarray) -> np.ndarray:
        """(regions, distinct laws among them): 1 where the region has the law."""
        _, law_pos = np.unique(self.tables.region_law[regions], return_inverse=True)
        L = np.zeros((regions.size, law_pos.max() + 1 if regions.size else 0))
        L[np.arange(regions.size), law_pos] = 1.0
        return L

    def _score(
        self,
        node: _Node,
        candidates: np.ndarray,
        pts: np.ndarray,
        owner: np.ndarray,
        L: np.ndarray,
    ) -> np.ndarray:
        """Rows (not separating, larger law count, law sum, regions cut, hyperplane) for
        ``candidates`` estimated on the sample points, sorted best first."""
        order = np.argsort(owner, kind="stable")
        starts = np.searchsorted(owner[order], np.arange(node.regions.size))
        # A region without a point in the cell counts on both sides (reduceat cannot say).
        empty = np.diff(np.append(starts, owner.size)) == 0
        starts = np.minimum(starts, owner.size - 1)
        pts = pts[order]
        side_tol = self.side_tol
        scores = []
        for lo in range(0, candidates.size, _SCORE_CHUNK):
            chunk = candidates[lo : lo + _SCORE_CHUNK]
            hd = self.hyperplanes.hyperplanes[chunk]
            s = pts @ hd[:, :-1].T - hd[:, -1]
            plus = np.logical_or.reduceat(s > side_tol, starts, axis=0).T
            minus = np.logical_or.reduceat(s < -side_tol, starts, axis=0).T
            plus[:, empty] = minus[:, empty] = True
            F = self.hyperplanes.facet_signs(node.regions, chunk)
            plus = (plus & (F != 1)) | (F == -1)
            minus = (minus & (F != -1)) | (F == 1)
            scores.append(_split_scores(minus, plus, L, chunk))
        scores = np.vstack(scores)
        return scores[np.lexsort(scores.T[::-1])]


class _Builder:
    """One tree construction: nodes split breadth-first until each cell meets one law."""

    def __init__(
        self,
        partition: Partition,
        tables: CompactPartition,
        rng: np.random.Generator,
        tol: TreeTolerances,
        max_region_visits: int | None = None,
    ):
        self.p = partition
        self.max_region_visits = max_region_visits
        self.region_visits = 0
        self.tables = tables
        self.hyperplanes = _Hyperplanes(partition, tol)
        samples = _Samples(partition, rng, tol)
        self.splitter = _Splitter(partition, self.hyperplanes, samples, tol)
        self.estimate = _Estimate(tables, self.hyperplanes, samples, rng, self.splitter.side_tol)

    def run(self) -> dict[str, object]:
        """Split the nodes breadth-first; the tree's arrays (see :class:`SearchTree`)."""
        nodes = [_Node(np.arange(self.p.n_regions), [], [], 0)]
        queue = deque([0])
        unresolved = 0
        while queue:
            node = nodes[queue.popleft()]
            if np.unique(self.tables.region_law[node.regions]).size <= 1:
                continue
            self._count_visits(node, len(nodes))
            candidates = self.estimate.choose(node)
            if not candidates:
                unresolved += 1
                continue
            # The estimate picks a few; the exact splits decide among them.
            L = self.estimate.law_indicator(node.regions)
            tried = []
            for j in candidates:
                parts = self.splitter.split(node, j)
                sides = [np.isin(node.regions, part)[None, :] for part in parts]
                tried.append((tuple(_split_scores(*sides, L, np.array([j]))[0]), parts))
            (*_, j), parts = min(tried, key=lambda t: t[0])
            node.hyperplane = int(j)
            node.children = (len(nodes), len(nodes) + 1)
            for side, regions in zip((1, -1), parts, strict=True):
                cell_hp, cell_side = [*node.cell_hp, int(j)], [*node.cell_side, side]
                nodes.append(_Node(regions, cell_hp, cell_side, node.depth + 1))
                queue.append(len(nodes) - 1)
        return self._flatten(nodes, unresolved)

    def _count_visits(self, node: _Node, n_nodes: int) -> None:
        """Count the regions of ``node`` as visited; TreeTooLargeError past the budget."""
        self.region_visits += node.regions.size
        if self.max_region_visits is not None and self.region_visits > self.max_region_visits:
            raise TreeTooLargeError(
                f"tree construction stopped after {self.region_visits} region visits "
                f"(max_region_visits={self.max_region_visits}) at depth {node.depth}, "
                f"{n_nodes} nodes, {self.splitter.lp_solves} LPs: splits keep cutting most "
                f"regions ({node.regions.size} of {self.p.n_regions} at this node)"
            )

    def _flatten(self, nodes: list[_Node], unresolved: int) -> dict[str, object]:
        """Number internal nodes and leaves breadth-first (creation order is breadth-first)."""
        internal = [k for k, n in enumerate(nodes) if n.hyperplane >= 0]
        leaves = [k for k, n in enumerate(nodes) if n.hyperplane < 0]
        index = np.zeros(len(nodes), dtype=np.int64)
        index[internal] = np.arange(len(internal))
        index[leaves] = len(internal) + np.arange(len(leaves))
        used, hp_index = np.unique(
            np.array([nodes[k].hyperplane for k in internal], dtype=np.int64), return_inverse=True
        )
        children = np.array([index[list(nodes[k].children)] for k in internal], dtype=np.int64)
        leaf_regions, leaf_law, leaf_checks = [], [], []
        for k in leaves:
            regions = nodes[k].regions
            if regions.size == 0:
                # Nothing to find here: the always-violated row 0, the nearest region's law.
                regions = np.array([self.splitter.nearest_region(nodes[k])])
                leaf_checks.append(np.zeros(1, dtype=np.int64))
            else:
                leaf_checks.append(self.hyperplanes.leaf_checks(regions))
            law = self.tables.region_law[regions]
            # An unresolved leaf keeps its lowest law and the regions with it.
            leaf_regions.append(np.sort(regions[law == law.min()]))
            leaf_law.append(int(law.min()))
        hyperplanes = self.hyperplanes.hyperplanes
        return {
            "hyperplanes": hyperplanes[used].reshape(-1, hyperplanes.shape[1]),
            "node_hyperplane": np.asarray(hp_index, dtype=np.int64).reshape(-1),
            "node_children": children.reshape(-1, 2),
            "leaf_law": np.array(leaf_law, dtype=np.int64),
            "leaf_offsets": np.concatenate([[0], np.cumsum([r.size for r in leaf_regions])]),
            "leaf_regions": np.concatenate(leaf_regions).astype(np.int64),
            "outer_rows": self.hyperplanes.outer_rows,
            "leaf_check_offsets": np.concatenate([[0], np.cumsum([c.size for c in leaf_checks])]),
            "leaf_checks": np.concatenate(leaf_checks).astype(np.int64),
            "leaf_depth": np.array([nodes[k].depth for k in leaves], dtype=np.int64),
            "lp_solves": self.splitter.lp_solves,
            "region_visits": self.region_visits,
            "unresolved_leaves": unresolved,
        }


def _split_scores(
    minus: np.ndarray, plus: np.ndarray, L: np.ndarray, hyperplanes: np.ndarray
) -> np.ndarray:
    """Per candidate (rows of the boolean ``minus``/``plus``, candidates x regions): whether it
    fails to separate laws, the larger law count of its two sides, their sum, the regions it cuts
    and its index: Tøndel et al.'s criterion, then tie-breaks, as an integer row."""
    n_minus = np.count_nonzero(minus.astype(np.float64) @ L, axis=1)
    n_plus = np.count_nonzero(plus.astype(np.float64) @ L, axis=1)
    worst = np.maximum(n_minus, n_plus)
    cut = np.count_nonzero(minus & plus, axis=1)
    return np.column_stack([worst >= L.shape[1], worst, n_minus + n_plus, cut, hyperplanes]).astype(
        np.int64
    )


def _boundary_rows(
    partition: Partition, keep: np.ndarray, tol: TreeTolerances
) -> tuple[np.ndarray, np.ndarray]:
    """The distinct facets of the partition's outer boundary, and per kept row its index there.

    The union of the regions is the feasible parameter set, which is convex: a hyperplane that
    carries a facet of it has the whole set on one side, so no region can have that facet facing
    the other way, while an inner facet is the reverse of its neighbour's. A (non-box) row is
    therefore outer if and only if no region has its reverse (within ``tol.match``, see
    :func:`~tiltgen.explicit.polytope.reverse_row_pairs`). Returns ``outer`` = ``[a | b]`` rows,
    ``outer[0] = [0 | -1]`` being never satisfied, and ``row_outer`` (per kept row: its index
    in ``outer``, 0 for inner rows).
    """
    nth = partition.theta_lb.shape[0]
    unit = np.append(np.ones(nth), _box_scale(partition))
    rows = np.hstack([partition.A, partition.b[:, None]])[keep] / unit
    outer = np.ones(len(rows), dtype=bool)
    outer[reverse_row_pairs(rows, tol.match)[0]] = False
    key = np.round(rows[outer], tol.hyperplane_decimals)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    row_outer = np.zeros(len(rows), dtype=np.int64)
    row_outer[outer] = 1 + inverse.ravel()
    never = np.append(np.zeros(nth), -1.0)
    return np.vstack([never, rows[outer][first] * unit]), row_outer
