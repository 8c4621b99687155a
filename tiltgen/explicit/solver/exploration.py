"""Exploration of the critical regions of an mp-QP.

Combinatorial adjacency exploration after Arnström & Axehill, "A high-performant
multi-parametric quadratic programming solver", CDC 2024 (ParametricDAQP.jl): active sets are
tested by one least-distance feasibility problem each and the frontier moves by adding or
removing one constraint. Here the moves are steered by the facets of each region found, which
the output needs anyway (minimal H-representation): the set differing by each facet's constraint
is queued, and a witness point just beyond the facet must lie in its region; where it does not
(degenerate facets, thin regions stepped over), the QP is solved at the witness and its active
set queued (the geometric step of Bemporad et al., 2002). Sets violating LICQ are not regions but
their subsets one exchange deep are explored; degenerate ties are broken lexicographically (see
:mod:`.subproblems`). The frontier is tested a whole breadth-first level at a time, as stacked
arrays (the per-call overheads of numpy, not arithmetic, dominate small problems); the regions
come out in the order of testing the sets one by one.

Completeness is checked, not assumed: every witness must end up inside a region unless the QP
is infeasible there, and so must a fixed number of seeded random parameters; points that are
not covered seed further exploration (repair rounds), and what stays uncovered is reported in
the partition's ``meta``. A sample outside every region that a witness beyond the feasible set
shows infeasible needs no QP (:meth:`_Explorer.infeasible_beyond`).

The adjacency of the output is exact (:mod:`.adjacency`): regions sharing a piece of facet,
whatever the witnesses found.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, field

import daqp
import numpy as np
from tqdm import tqdm

from tiltgen.explicit.mpqp import MPQP, MPQPError
from tiltgen.explicit.partition import Partition
from tiltgen.explicit.polytope import concatenated_ranges, contains_matrix
from tiltgen.explicit.solver.adjacency import facet_adjacency
from tiltgen.explicit.solver.laws import region_laws
from tiltgen.explicit.solver.ldp import LDPForm, to_ldp
from tiltgen.explicit.solver.subproblems import (
    DUAL,
    INF,
    PRIMAL,
    Candidate,
    Status,
    Subproblems,
    Tolerances,
)

# Up to this many region rows in all, testing containment of a point costs less than a QP.
_CONTAINMENT_ROWS = 5000
# Matrix products up to this many multiply-adds run on one thread in OpenBLAS.
_BLAS_SERIAL_FLOPS = 1 << 18
# From this many points on, containment is tested region by region (see covered).
_REGION_BY_REGION = 64
# Below this many (point, region) pairs, they are tested one by one (see _mark_inside).
_PAIRS_BATCHED = 8
# Batched pairs go in chunks of at most this many gathered rows (bounded copies).
_GATHERED_ROWS = 1 << 16
# Beyond this many gathered row entries per region, batched pairs are tested region by region
# (one product per region costs about as much as gathering 8000 entries).
_GATHER_PER_REGION = 8000


@dataclass(frozen=True)
class SolverSettings:
    """Settings of :func:`solve` (all recorded in ``Partition.meta``)."""

    tolerances: Tolerances = field(default_factory=Tolerances)
    coverage_samples: int = 1000  # seeded random parameters that must be covered
    repair_rounds: int = 4  # rounds of re-seeding from uncovered points
    max_regions: int = 2_000_000
    seed: int = 0
    # Exact adjacency in Partition.adjacency (see .adjacency); off leaves it empty. It takes
    # 5-10 % of small problems' solves and about a quarter of the tiltrotor's (4.9 of 19.9 s).
    adjacency: bool = True


@dataclass(eq=False, slots=True)
class _Region:
    active: tuple[int, ...]  # LDP rows
    A: np.ndarray  # facets in t
    b: np.ndarray
    law: np.ndarray  # z = law (t; 1)
    center: np.ndarray


@dataclass(slots=True)
class _Probe:
    """A witness point beyond a facet of region ``source``.

    ``near`` is the active set whose region and neighbours are searched for the point: the set
    across the facet, and once the QP has been solved there (``solved``), its active set.
    """

    source: int
    point: np.ndarray
    near: tuple[int, ...]
    facet: int = -1  # the facet's row in the source region
    on: np.ndarray | None = None  # the point the witness was taken from (on the facet)
    solved: bool = False
    covered: bool = False  # a region contains the point


class _Explorer:
    def __init__(self, ldp: LDPForm, settings: SolverSettings, bar: tqdm) -> None:
        self.ldp = ldp
        self.settings = settings
        self.sub = Subproblems(ldp, settings.tolerances)
        # (active set, hint, whether a LICQ violation expands it into its subsets)
        self.queue: deque[tuple[tuple[int, ...], np.ndarray, bool]] = deque()
        self.seen: set[int] = set()
        self.regions: list[_Region] = []
        self.by_active: dict[tuple[int, ...], int] = {}
        # Regions whose active set is the key plus one constraint: (that constraint, region).
        self.by_subset: dict[tuple[int, ...], list[tuple[int, int]]] = {}
        self.probes: list[_Probe] = []
        # Witnesses where the QP is infeasible, and the cuts made of them (infeasible_beyond).
        self.infeasible_probes: list[_Probe] = []
        self.n_cut_probes = 0
        nf = ldp.nf
        self.cuts = (np.zeros((0, nf)), np.zeros(0), np.zeros((0, nf)), np.zeros(0), np.zeros(0))
        self.status_counts = {s.value: 0 for s in Status}
        self.bar = bar
        # Regions thinner than ``lowdim`` are dropped, which leaves slivers of that width between
        # regions: a point this close to a region counts as covered.
        self.cover_tol = 2.0 * settings.tolerances.lowdim
        # All regions' rows [A | -b] stacked in region order (the first _row_offsets[-1] rows of
        # a buffer that grows geometrically) and their offsets, see region_rows.
        self._rows = np.zeros((0, nf + 1))
        self._row_offsets = np.zeros(1, dtype=np.intp)

    def push(self, active: tuple[int, ...], hint: np.ndarray, expand: bool = True) -> bool:
        """Queue ``active`` unless it was queued before; whether it is new.

        ``expand=False`` marks a subset of a set violating LICQ: if it violates LICQ too, its own
        subsets are not queued. One exchange beyond a degenerate facet finds the sets there;
        deeper exchanges are nearly all empty (2-mass example: 18 000 candidates giving 14
        regions, which are found without them too), and what they could find is reached through
        the witnesses, whose coverage is checked.
        """
        mask = 0
        for i in active:
            mask |= 1 << i
        if mask in self.seen:
            return False
        self.seen.add(mask)
        self.queue.append((active, hint, expand))
        return True

    def run(self) -> None:
        """Test queued active sets until the frontier is empty.

        The queue is taken a whole frontier at a time and tested as one batch (see
        :meth:`Subproblems.evaluate_batch`); what a set queues goes behind the frontier, so the
        order of regions is the one of testing the sets one by one.
        """
        while self.queue:
            batch = list(self.queue)
            self.queue.clear()
            cands = self.sub.evaluate_batch([a for a, _, _ in batch], [h for _, h, _ in batch])
            regions = [c for c in cands if c.status is Status.REGION]
            if len(self.regions) + len(regions) > self.settings.max_regions:
                raise MPQPError(f"more than {self.settings.max_regions} regions: stopped")
            facets = iter(self.sub.facets_batch(regions))
            for (active, hint, expand), cand in zip(batch, cands, strict=True):
                self.status_counts[cand.status.value] += 1
                if cand.status is Status.REGION:
                    self._add_region(cand, *next(facets))
                elif cand.status is Status.LICQ_BROKEN and expand:
                    for k in range(len(active)):
                        self.push(active[:k] + active[k + 1 :], hint, expand=False)
                elif cand.status is Status.LEX_REJECTED:
                    for i in cand.weak_add:
                        self.push(tuple(sorted((*active, i))), hint)
                    for j in cand.weak_drop:
                        self.push(tuple(x for x in active if x != j), hint)

    def _add_region(
        self,
        cand: Candidate,
        rows: np.ndarray,
        witnesses: np.ndarray,
        on: np.ndarray,
        center: np.ndarray,
    ) -> None:
        """Record a region (``cand`` with the facets of :meth:`Subproblems.facets_batch`) and
        queue the sets across its facets."""
        index = len(self.regions)
        self.regions.append(_Region(cand.active, cand.A[rows], cand.b[rows], cand.law, center))
        self.by_active[cand.active] = index
        active = cand.active
        for k, i in enumerate(active):
            subset = active[:k] + active[k + 1 :]
            self.by_subset.setdefault(subset, []).append((i, index))
        # Beyond each facet the set differing by the facet's constraint; the witness is checked
        # against it later, and only where it is not inside that region is the QP solved there.
        kinds, indices = cand.kinds[rows].tolist(), cand.index[rows].tolist()
        for facet, (kind, i) in enumerate(zip(kinds, indices, strict=True)):
            if kind == PRIMAL:
                neighbour = tuple(sorted((*active, i)))
            elif kind == DUAL:
                neighbour = tuple(x for x in active if x != i)
            else:
                continue
            witness = witnesses[facet]
            self.probes.append(_Probe(index, witness, neighbour, facet=facet, on=on[facet]))
            self.push(neighbour, witness)
        self.bar.update(1)
        if index % 64 == 0:
            self.bar.set_postfix(frontier=len(self.queue), tested=len(self.seen), refresh=False)

    def seed_point(self, t: np.ndarray) -> bool:
        """Queue the QP's active set at ``t``; whether that set is new (False if infeasible)."""
        active = self.sub.active_set_at(t)
        return active is not None and self.push(active, t)

    def region_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """All regions' rows as ``[A | -b]`` (``[A | -b] (t; 1) <= 0`` inside), stacked in region
        order, and their offsets; regions added since the last call are appended."""
        done, lo = self._row_offsets.size - 1, int(self._row_offsets[-1])
        if done < len(self.regions):
            new = self.regions[done:]
            ends = np.cumsum([r.b.size for r in new]) + lo
            hi = int(ends[-1])
            if hi > self._rows.shape[0]:  # each row is copied O(1) times over all rounds
                grown = np.empty((2 * hi, self.ldp.nf + 1))
                grown[:lo] = self._rows[:lo]
                self._rows = grown
            self._rows[lo:hi, :-1] = np.vstack([r.A for r in new])
            np.negative(np.concatenate([r.b for r in new]), out=self._rows[lo:hi, -1])
            self._row_offsets = np.concatenate((self._row_offsets, ends))
        return self._rows[: self._row_offsets[-1]], self._row_offsets

    def covered(self, points: np.ndarray) -> np.ndarray:
        """Per point (rows): whether a region contains it (within ``cover_tol``).

        Many points are tested region by region, each point dropped once covered (fewer
        products than all rows times all points); a few against all regions' rows at once.
        """
        n = points.shape[0]
        rows, offsets = self.region_rows()
        if not n or not self.regions:
            return np.zeros(n, dtype=bool)
        lifted = np.hstack((points, np.ones((n, 1))))  # (t; 1)
        if n >= _REGION_BY_REGION:
            rest, lifted_T = np.arange(n), lifted.T.copy()
            for lo, hi in zip(offsets[:-1].tolist(), offsets[1:].tolist(), strict=True):
                outside = (rows[lo:hi] @ lifted_T).max(axis=0) > self.cover_tol
                if not outside.all():
                    rest, lifted_T = rest.compress(outside), lifted_T.compress(outside, axis=1)
                    if not rest.size:
                        break
            out = np.ones(n, dtype=bool)
            out[rest] = False
            return out
        # Points in chunks that keep each product below OpenBLAS's threading threshold: on a
        # loaded machine a threaded product leaves a worker spinning for ~10 ms.
        inside = contains_matrix(
            rows[:, :-1],
            -rows[:, -1],
            offsets,
            points,
            self.cover_tol,
            max_entries=_BLAS_SERIAL_FLOPS // rows.shape[1],
        )
        return inside.any(axis=0)

    def covered_near(self, points: np.ndarray, actives: list[tuple[int, ...]]) -> np.ndarray:
        """Per point (rows): whether a region contains it among those of its active set
        ``actives[k]`` (the QP's, or the set across a facet) and of the sets differing from it
        by one constraint.

        Witnesses and samples nearly always lie there, which saves scanning every region: the
        region of the set itself is tried for all points at once, then the others for the
        points still open.
        """
        out = np.zeros(points.shape[0], dtype=bool)
        own = [self.by_active.get(active, -1) for active in actives]
        index = [k for k, j in enumerate(own) if j >= 0]
        if index:
            self._mark_inside(out, points, index, [own[k] for k in index])
        index, regions = [], []
        for k, (active, hit) in enumerate(zip(actives, out.tolist(), strict=True)):
            if hit:
                continue
            for m in range(len(active)):
                j = self.by_active.get(active[:m] + active[m + 1 :], -1)
                if j >= 0:
                    index.append(k)
                    regions.append(j)
            for _, j in self.by_subset.get(active, ()):
                index.append(k)
                regions.append(j)
        if index:
            self._mark_inside(out, points, index, regions)
        return out

    def _mark_inside(
        self, out: np.ndarray, points: np.ndarray, index: list[int], regions: list[int]
    ) -> None:
        """Set ``out[index[k]]`` where region ``regions[k]`` contains ``points[index[k]]``
        (within ``cover_tol``).

        A few pairs are tested one by one; more with all their rows gathered in one pass (which
        costs about as much as eight single tests), or, where that would gather many rows per
        region (large regions, many points each), with one product per region.
        """
        if len(index) < _PAIRS_BATCHED:
            for k, j in zip(index, regions, strict=True):
                region = self.regions[j]
                out[k] = out[k] or (region.A @ points[k] - region.b).max() <= self.cover_tol
            return
        rows, offsets = self.region_rows()
        index_, regions_ = np.array(index), np.array(regions)
        region_sizes = np.diff(offsets)
        lifted = np.hstack((points, np.ones((points.shape[0], 1))))  # (t; 1)
        gathered = int(region_sizes[regions_].sum()) * lifted.shape[1]
        if gathered > _GATHER_PER_REGION * len(self.regions):
            order = np.argsort(regions_, kind="stable")
            index_, regions_ = index_[order], regions_[order]
            first = np.flatnonzero(np.diff(regions_, prepend=-1)).tolist()
            for lo, hi in zip(first, [*first[1:], regions_.size], strict=True):
                j = int(regions_[lo])
                block = rows[offsets[j] : offsets[j + 1]]
                # Points in chunks that keep each product on one thread (see covered).
                step = max(1, _BLAS_SERIAL_FLOPS // block.size)
                for k in range(lo, hi, step):
                    points_k = index_[k : min(hi, k + step)]
                    inside = (block @ lifted[points_k].T).max(axis=0) <= self.cover_tol
                    out[points_k[inside]] = True
            return
        step = max(1, _GATHERED_ROWS // int(region_sizes[regions_].max()))
        for lo in range(0, index_.size, step):
            k, j = index_[lo : lo + step], regions_[lo : lo + step]
            sizes = region_sizes[j]
            row, starts = concatenated_ranges(offsets[j], sizes)
            excess = np.einsum("ij,ij->i", rows[row], lifted[np.repeat(k, sizes)])
            out[k[np.maximum.reduceat(excess, starts) <= self.cover_tol]] = True

    def resolve_probes(self) -> tuple[list[_Probe], bool]:
        """Match witnesses to the regions containing them.

        A witness outside the region across its facet (degenerate facets, thin regions jumped
        over) gets the QP solved there: it is dropped if the QP is infeasible (the facet bounds
        the feasible set), else the QP's active set is queued and searched. Returns the feasible
        witnesses that no region contains and whose set was not just queued, and whether a
        set was queued.
        """
        # Regions change only in run(), so the containment tests are batched: first near the
        # sets across the facets (or the QP's, found in an earlier call), then near the QP's
        # active sets found here, then among all regions.
        self._search_near([p for p in self.probes if not p.covered])
        kept, open_probes, solved, new = [], [], [], False
        for probe in self.probes:
            if not probe.covered and not probe.solved:
                active = self.sub.active_set_at(probe.point)
                if active is None:
                    self.infeasible_probes.append(probe)
                    continue
                probe.near, probe.solved = active, True
                if self.push(active, probe.point):
                    new = True
                    kept.append(probe)
                    continue
                solved.append(probe)
            kept.append(probe)
            open_probes.append(probe)
        self.probes = kept
        self._search_near(solved)
        open_probes = [p for p in open_probes if not p.covered]
        points = np.array([p.point for p in open_probes]).reshape(-1, self.ldp.nf)
        for probe, hit in zip(open_probes, self.covered(points).tolist(), strict=True):
            probe.covered = hit
        return [p for p in open_probes if not p.covered], new

    def _search_near(self, probes: list[_Probe]) -> None:
        """Mark the ``probes`` that a region of their ``near`` set or its neighbours contains."""
        points = np.array([p.point for p in probes]).reshape(-1, self.ldp.nf)
        hits = self.covered_near(points, [p.near for p in probes])
        for probe, hit in zip(probes, hits.tolist(), strict=True):
            probe.covered = hit

    def uncovered(self, points: np.ndarray) -> np.ndarray:
        """The points (rows) that no region contains and where the QP is feasible.

        While the regions have few rows in all, containment is tested first for all points at
        once, and the QP is solved only at the points outside; beyond that one QP per point
        and a look-up among the regions of its active set and its neighbours is cheaper.
        """
        n_rows = sum(r.b.size for r in self.regions)
        if n_rows <= _CONTAINMENT_ROWS:
            # Points shown infeasible by a witness beyond the feasible set are in no region
            # either (they are ~1e-5 or more outside it, see infeasible_beyond).
            points = points[~self.infeasible_beyond(points)]
            rest = points[~self.covered(points)]
            feasible = [self.sub.active_set_at(t) is not None for t in rest]
            return rest[np.asarray(feasible, dtype=bool)]
        actives = [self.sub.active_set_at(t) for t in points]
        feasible = [i for i, a in enumerate(actives) if a is not None]
        rest = points[feasible]
        rest = rest[~self.covered_near(rest, [actives[i] for i in feasible])]
        return rest[~self.covered(rest)]

    def infeasible_beyond(self, points: np.ndarray) -> np.ndarray:
        """Per point (rows), whether it is shown infeasible by a witness where the QP is.

        Such a witness ``w = p + s a`` lies beyond the facet ``a't = beta`` of a region ``R``
        (``a`` unit, ``p`` on the facet) and outside the feasible set ``F``, which is convex and
        contains ``R``. So the segment from ``p`` to ``w`` leaves ``F`` at some
        ``q = p + s' a``, ``s' <= s``, where ``F`` has a supporting hyperplane ``g't <= g'q``
        (``g`` unit). ``R``'s facet contains the ball of radius ``rho`` about ``p`` in its
        hyperplane, so ``g = alpha a + h`` with ``h`` orthogonal to ``a`` and
        ``rho |h| <= alpha s'`` (then ``alpha > 0``). For any ``t``,
        ``g'(t - q) >= alpha (a'(t - p) - s' - (s' / rho) |t - p|)``, so ``t`` is outside ``F``
        when ``a't - beta > s (1 + |t - p| / rho)``; twice that plus 1e-9 is required, against
        round-off. This is as sound as the QP verdict at ``w`` it rests on, and it saves the QPs
        that would show most random samples beyond the feasible set infeasible.
        """
        out = np.zeros(points.shape[0], dtype=bool)
        self._update_cuts()
        a, beta, p, s, rho = self.cuts
        if not beta.size or not points.shape[0]:
            return out
        margin = a @ points.T - beta[:, None]  # (cuts, points)
        # The bound is at least 2 s + 1e-9 (|t - p| >= 0): only pairs beyond that need |t - p|.
        cut, k = (margin > 2.0 * s[:, None] + 1e-9).nonzero()
        dist = np.sqrt(((points[k] - p[cut]) ** 2).sum(axis=1))
        need = 2.0 * s[cut] * (1.0 + dist / rho[cut]) + 1e-9
        out[k[margin[cut, k] > need]] = True
        return out

    def _update_cuts(self) -> None:
        """Turn the witnesses found infeasible since the last call into the cuts of
        :meth:`infeasible_beyond`: ``(a, beta, p, s, rho)`` as arrays, one row per cut (all new
        witnesses at once)."""
        new = self.infeasible_probes[self.n_cut_probes :]
        self.n_cut_probes = len(self.infeasible_probes)
        if not new:
            return
        rows, offsets = self.region_rows()
        nf = self.ldp.nf
        source = np.array([q.source for q in new])
        facet = offsets[source] + np.array([q.facet for q in new])
        on, witness = np.array([q.on for q in new]), np.array([q.point for q in new])
        a, beta = rows[facet, :nf], -rows[facet, nf]
        p = on - (np.einsum("ij,ij->i", a, on) - beta)[:, None] * a  # onto the facet's hyperplane
        s = np.einsum("ij,ij->i", a, witness) - beta
        # The witness must lie on the normal through p (not clipped to the box).
        keep = (s > 0.0) & (np.abs(witness - p - s[:, None] * a).max(axis=1) <= 1e-12)
        if not keep.any():
            return
        # Per row of each source region: the slack at p and |a_i projected on the facet|; the
        # facet's own row is left out (infinite slack).
        sizes = np.diff(offsets)[source]
        row, starts = concatenated_ranges(offsets[source], sizes)
        cut = np.repeat(np.arange(len(new)), sizes)
        A, own = rows[row, :nf], row == facet[cut]
        slack = -rows[row, nf] - np.einsum("ij,ij->i", A, p[cut])
        slack[own] = np.inf
        across = np.sqrt(np.maximum(1.0 - np.einsum("ij,ij->i", A, a[cut]) ** 2, 0.0))
        ratio = np.divide(slack, across, out=np.full(row.size, np.inf), where=across > 1e-9)
        rho = np.minimum.reduceat(ratio, starts)
        keep &= (np.minimum.reduceat(slack, starts) > 0.0) & np.isfinite(rho) & (rho > 0.0)
        old = self.cuts
        self.cuts = (
            np.vstack((old[0], a[keep])),
            np.concatenate((old[1], beta[keep])),
            np.vstack((old[2], p[keep])),
            np.concatenate((old[3], s[keep])),
            np.concatenate((old[4], rho[keep])),
        )

    def repair(self, probes: list[_Probe], points: np.ndarray, rng: np.random.Generator) -> bool:
        """Seed exploration around uncovered points: QPs at nearby points, all +-1 sets of the
        region the point was probed from; whether anything new was queued."""
        new = False
        for probe in probes:
            active = self.regions[probe.source].active
            for i in range(self.ldp.m):
                if i in active:
                    new |= self.push(tuple(x for x in active if x != i), probe.point)
                else:
                    new |= self.push(tuple(sorted((*active, i))), probe.point)
        for t in [p.point for p in probes] + list(points):
            for radius in (1e-6, 1e-5, 1e-4, 1e-3):
                for d in rng.standard_normal((4, self.ldp.nf)):
                    new |= self.seed_point(np.clip(t + radius * d / np.linalg.norm(d), -1.0, 1.0))
        return new


def solve(
    mpqp: MPQP, *, progress: bool | None = None, settings: SolverSettings | None = None
) -> Partition:
    """Explicit solution of ``mpqp`` over its parameter box: the exact critical regions.

    Returns a :class:`~tiltgen.explicit.partition.Partition` whose regions are full-dimensional, in
    minimal H-representation, cover the feasible parameters and do not overlap; lower-
    dimensional regions are dropped. The regions come in a deterministic order (breadth-first
    from the active set at the box centre), with exact adjacency. ``progress=None`` shows a
    progress bar only when stderr is a terminal. Raises
    :class:`~tiltgen.explicit.mpqp.MPQPError` if the QP is infeasible for every parameter in the
    box. ``meta["seconds_total"]`` covers the
    whole solve: exploration, coverage checks, assembly and the adjacency
    (``meta["seconds_adjacency"]``).
    """
    settings = settings or SolverSettings()
    if progress is None:
        progress = sys.stderr.isatty()
    t_start = time.perf_counter()
    ldp = to_ldp(mpqp)
    if ldp.nf == 0:
        raise MPQPError("the parameter box has zero width in every direction")
    rng = np.random.default_rng(settings.seed)
    with tqdm(desc="regions", unit="reg", disable=not progress, leave=False) as bar:
        ex = _Explorer(ldp, settings, bar)
        start, active = _start_point(ldp, ex.sub)
        if active is not None:
            ex.push(active, start)
        ex.run()
        t_explore = time.perf_counter() - t_start
        open_samples = rng.uniform(-1.0, 1.0, size=(settings.coverage_samples, ldp.nf))
        rounds = 0
        while True:
            # Witnesses and samples outside every region seed the QP's active set there; when
            # that finds nothing new, repair rounds search around them more widely. Regions are
            # only ever added, so a covered sample stays covered.
            open_probes, new = ex.resolve_probes()
            open_samples = ex.uncovered(open_samples)
            for t in open_samples:
                new |= ex.seed_point(t)
            if not new and (open_probes or open_samples.size) and rounds < settings.repair_rounds:
                rounds += 1
                new = ex.repair(open_probes, open_samples, rng)
            if not new:
                break
            ex.run()
    if not ex.regions:
        raise MPQPError(
            "the feasible parameter set has no interior in the box (no full-dimensional region)"
        )
    t_total = time.perf_counter() - t_start
    meta = {
        "solver": "tiltgen.solver (combinatorial adjacency + facet witnesses, lexicographic)",
        "mpqp_hash": mpqp.content_hash(),
        "nz": mpqp.nz,
        "nth": mpqp.nth,
        "nc": mpqp.nc,
        "n_regions": len(ex.regions),
        "candidates_tested": len(ex.seen),
        "candidate_status": ex.status_counts,
        "ldp_solves": ex.sub.n_ldp,
        "ldp_fallbacks": ex.sub.n_fallback,
        "qp_fallbacks": ex.sub.n_qp_fallback,
        "repair_rounds": rounds,
        "unresolved_witnesses": len(open_probes),
        "unresolved_samples": int(open_samples.shape[0]),
        "seconds_exploration": t_explore,
        "seconds_coverage": t_total - t_explore,
        "seconds_total": t_total,
        "settings": asdict(settings),
        "daqp_version": getattr(daqp, "__version__", "unknown"),
    }
    meta.update({k: v for k, v in mpqp.meta.items() if k in ("name", "config_hash")})
    return _assemble(ex, ldp, mpqp, meta)


def _start_point(ldp: LDPForm, sub: Subproblems) -> tuple[np.ndarray, tuple[int, ...] | None]:
    """A feasible normalised parameter, the box centre if feasible, else one from a lifted LDP;
    and the QP's active set there (None if the QP is found infeasible at the lifted LDP's)."""
    t = np.zeros(ldp.nf)
    active = sub.active_set_at(t)
    if active is not None:
        return t, active
    # Feasibility in (t, u): M u - E_t t <= E_c, the box and the parameter constraints.
    nf, nz = ldp.nf, ldp.nz
    A = np.vstack(
        [
            np.hstack([-ldp.E[:, :-1], ldp.M]),
            np.hstack([ldp.param_A, np.zeros((ldp.param_b.size, nz))]),
        ]
    )
    b = np.concatenate([ldp.E[:, -1], ldp.param_b])
    upper = np.concatenate([np.ones(nf), np.full(nz, INF), b])
    lower = np.concatenate([-np.ones(nf), np.full(nz, -INF), np.full(b.size, -INF)])
    x, _, flag, _ = daqp.solve(
        np.eye(nf + nz), np.zeros(nf + nz), A, upper, lower, np.zeros(upper.size, dtype=np.int32)
    )
    if flag not in (1, 2):
        raise MPQPError("the QP is infeasible for every parameter in the box")
    t = np.asarray(x[:nf])
    return t, sub.active_set_at(t)


def _assemble(ex: _Explorer, ldp: LDPForm, mpqp: MPQP, meta: dict) -> Partition:
    """The partition in the original parameters, with its exact adjacency."""
    t_start = time.perf_counter()
    nr = len(ex.regions)
    nth, nz = mpqp.nth, mpqp.nz
    row_offsets = _offsets([r.b.size for r in ex.regions])
    active_offsets = _offsets([len(r.active) for r in ex.regions])
    if nr:
        A_ldp = np.vstack([r.A for r in ex.regions])
        b_ldp = np.concatenate([r.b for r in ex.regions])
        A, b = ldp.halfspaces_to_theta(A_ldp, b_ldp, row_offsets)
        rows = ldp.rows[np.concatenate([r.active for r in ex.regions]).astype(np.intp)]
        actives = rows.astype(np.int64)
        K, c = region_laws(mpqp, actives, active_offsets, ldp.free)
    else:
        A, b = np.zeros((0, nth)), np.zeros(0)
        K, c = np.zeros((0, nz, nth)), np.zeros((0, nz))
        actives = np.zeros(0, np.int64)
    # Adjacency: the facets of constraints (primal and dual rows) may be shared, each with any
    # number of regions; the points the facet witnesses were taken from certify most pairs.
    t0 = time.perf_counter()
    adjacency, adjacency_offsets = np.zeros(0, dtype=np.int64), np.zeros(nr + 1, dtype=np.int64)
    if ex.settings.adjacency and nr:
        probes = ex.probes + ex.infeasible_probes
        shared = np.array([row_offsets[p.source] + p.facet for p in probes], dtype=np.intp)
        candidates = np.zeros(b.size, dtype=bool)
        candidates[shared] = True
        hints = np.full((b.size, nth), np.nan)
        if probes:
            hints[shared] = ldp.theta(np.array([p.on for p in probes]))
        adjacency, adjacency_offsets = facet_adjacency(
            A,
            b,
            row_offsets,
            mpqp.theta_lb,
            mpqp.theta_ub,
            candidates=candidates,
            hints=hints,
            laws=(K, c),
        )
    meta["seconds_adjacency"] = time.perf_counter() - t0
    meta["seconds_total"] += time.perf_counter() - t_start
    return Partition(
        theta_lb=mpqp.theta_lb,
        theta_ub=mpqp.theta_ub,
        K=K,
        c=c,
        A=A,
        b=b,
        row_offsets=row_offsets,
        # LDP rows are in increasing constraint order and active sets sorted: no sort needed.
        active_sets=actives,
        active_set_offsets=active_offsets,
        adjacency=adjacency,
        adjacency_offsets=adjacency_offsets,
        interior_points=ldp.theta(np.array([r.center for r in ex.regions]).reshape(nr, ldp.nf)),
        meta=meta,
    ).sealed()


def _offsets(sizes: list[int]) -> np.ndarray:
    out = np.zeros(len(sizes) + 1, dtype=np.int64)
    out[1:] = np.cumsum(sizes)
    return out
