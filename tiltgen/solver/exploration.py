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
:mod:`.subproblems`).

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

from tiltgen.mpqp import MPQP, MPQPError
from tiltgen.partition import Partition, contains_matrix
from tiltgen.solver.adjacency import facet_adjacency
from tiltgen.solver.ldp import LDPForm, to_ldp
from tiltgen.solver.subproblems import DUAL, INF, PRIMAL, Candidate, Status, Subproblems, Tolerances

# Up to this many region rows in all, testing containment of a point costs less than a QP.
_CONTAINMENT_ROWS = 5000
# Matrix products up to this many multiply-adds run on one thread in OpenBLAS.
_BLAS_SERIAL_FLOPS = 1 << 18
# From this many points on, containment is tested region by region (see first_region).
_REGION_BY_REGION = 64


@dataclass(frozen=True)
class SolverSettings:
    """Settings of :func:`solve` (all recorded in ``Partition.meta``)."""

    tolerances: Tolerances = field(default_factory=Tolerances)
    coverage_samples: int = 1000  # seeded random parameters that must be covered
    repair_rounds: int = 4  # rounds of re-seeding from uncovered points
    max_regions: int = 2_000_000
    seed: int = 0
    # Exact adjacency in Partition.adjacency (see .adjacency); off leaves it empty. It adds a few
    # per cent to small problems' solves, about a fifth to the 3-mass and tiltrotor mp-QPs.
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
    found_in: int = -1  # region containing the point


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
        """Test queued active sets until the frontier is empty."""
        while self.queue:
            if len(self.regions) >= self.settings.max_regions:
                raise MPQPError(f"more than {self.settings.max_regions} regions: stopped")
            active, hint, expand = self.queue.popleft()
            cand = self.sub.evaluate(active, hint)
            self.status_counts[cand.status.value] += 1
            if cand.status is Status.REGION:
                self._add_region(cand)
            elif cand.status is Status.LICQ_BROKEN and expand:
                for k in range(len(active)):
                    self.push(active[:k] + active[k + 1 :], hint, expand=False)
            elif cand.status is Status.LEX_REJECTED:
                for i in cand.weak_add:
                    self.push(tuple(sorted((*active, i))), hint)
                for j in cand.weak_drop:
                    self.push(tuple(x for x in active if x != j), hint)

    def _add_region(self, cand: Candidate) -> None:
        rows, witnesses, on, center = self.sub.facets(cand)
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

    def stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All regions' facets as one row block with offsets."""
        offsets = np.zeros(len(self.regions) + 1, dtype=np.int64)
        offsets[1:] = np.cumsum([r.b.size for r in self.regions])
        if not self.regions:
            return np.zeros((0, self.ldp.nf)), np.zeros(0), offsets
        return (
            np.vstack([r.A for r in self.regions]),
            np.concatenate([r.b for r in self.regions]),
            offsets,
        )

    def first_region(self, points: np.ndarray) -> np.ndarray:
        """Per point (rows), the lowest-index region containing it, or -1.

        Many points are tested region by region in order, each point dropped once found (fewer
        products than all rows times all points); a few against all regions' rows at once.
        """
        if points.shape[0] == 0:
            return np.zeros(0, dtype=np.intp)
        if points.shape[0] >= _REGION_BY_REGION:
            out = np.full(points.shape[0], -1, dtype=np.intp)
            rest = np.arange(points.shape[0])
            PT = points.T.copy()
            for j, region in enumerate(self.regions):
                inside = (region.A @ PT - region.b[:, None] <= self.cover_tol).all(axis=0)
                if inside.any():
                    out[rest[inside]] = j
                    outside = ~inside
                    rest, PT = rest[outside], PT[:, outside]
                    if not rest.size:
                        break
            return out
        A, b, offsets = self.stacked()
        # Points in chunks that keep each product below OpenBLAS's threading threshold: on a
        # loaded machine a threaded product leaves a worker spinning for ~10 ms.
        chunk = max(1, _BLAS_SERIAL_FLOPS // max(1, A.size))
        inside = np.hstack(
            [
                contains_matrix(A, b, offsets, points[j : j + chunk], self.cover_tol)
                for j in range(0, points.shape[0], chunk)
            ]
        )
        return np.where(inside.any(axis=0), inside.argmax(axis=0), -1)

    def locate(self, point: np.ndarray, active: tuple[int, ...]) -> int:
        """A region containing ``point`` among those of ``active`` (the QP's active set at the
        point) and of the sets differing from it by one constraint (in the order of that
        constraint), or -1 if none does.

        Witnesses and samples nearly always lie there, which saves scanning every region.
        """
        j = self.by_active.get(active, -1)
        if j >= 0 and self._contains(j, point):
            return j
        near = [
            (i, self.by_active.get(active[:k] + active[k + 1 :], -1)) for k, i in enumerate(active)
        ]
        near += self.by_subset.get(active, [])
        for _, j in sorted(near):
            if j >= 0 and self._contains(j, point):
                return j
        return -1

    def _contains(self, j: int, point: np.ndarray) -> bool:
        """Whether region ``j`` contains ``point`` (within ``cover_tol``)."""
        region = self.regions[j]
        return bool((region.A @ point - region.b).max() <= self.cover_tol)

    def resolve_probes(self) -> tuple[list[_Probe], bool]:
        """Match witnesses to the regions containing them.

        A witness outside the region across its facet (degenerate facets, thin regions jumped
        over) gets the QP solved there: it is dropped if the QP is infeasible (the facet bounds
        the feasible set), else the QP's active set is queued and searched. Returns the feasible
        witnesses that no region contains and whose set was not just queued, and whether a
        set was queued.
        """
        kept, open_probes, new = [], [], False
        for probe in self.probes:
            if probe.found_in < 0:
                probe.found_in = self.locate(probe.point, probe.near)
            if probe.found_in < 0 and not probe.solved:
                active = self.sub.active_set_at(probe.point)
                if active is None:
                    self.infeasible_probes.append(probe)
                    continue
                probe.near, probe.solved = active, True
                if self.push(active, probe.point):
                    new = True
                    kept.append(probe)
                    continue
                probe.found_in = self.locate(probe.point, active)
            kept.append(probe)
            if probe.found_in < 0:
                open_probes.append(probe)
        self.probes = kept
        points = np.array([p.point for p in open_probes]).reshape(-1, self.ldp.nf)
        for probe, j in zip(open_probes, self.first_region(points), strict=True):
            probe.found_in = int(j)
        return [p for p in open_probes if p.found_in < 0], new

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
            rest = points[self.first_region(points) < 0]
            feasible = [self.sub.active_set_at(t) is not None for t in rest]
            return rest[np.asarray(feasible, dtype=bool)]
        actives = [self.sub.active_set_at(t) for t in points]
        feasible = [i for i, a in enumerate(actives) if a is not None]
        near = [self.locate(points[i], actives[i]) >= 0 for i in feasible]
        rest = points[[i for i, hit in zip(feasible, near, strict=True) if not hit]]
        return rest[self.first_region(rest) < 0]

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
        candidates = (margin > 0.0).any(axis=0).nonzero()[0]
        if not candidates.size:
            return out
        P = points[candidates]
        dist = np.sqrt(((P[None, :, :] - p[:, None, :]) ** 2).sum(axis=2))
        need = 2.0 * s[:, None] * (1.0 + dist / rho[:, None]) + 1e-9
        out[candidates] = (margin[:, candidates] > need).any(axis=0)
        return out

    def _update_cuts(self) -> None:
        """Turn the witnesses found infeasible since the last call into the cuts of
        :meth:`infeasible_beyond`: ``(a, beta, p, s, rho)`` as arrays, one row per cut."""
        new = self.infeasible_probes[self.n_cut_probes :]
        self.n_cut_probes = len(self.infeasible_probes)
        rows = []
        for probe in new:
            region = self.regions[probe.source]
            a, beta = region.A[probe.facet], region.b[probe.facet]
            p = probe.on - (a @ probe.on - beta) * a  # onto the facet's hyperplane
            s = float(a @ probe.point - beta)
            # The witness must lie on the normal through p (not clipped to the box).
            if not (s > 0.0 and np.abs(probe.point - p - s * a).max() <= 1e-12):
                continue
            others = np.ones(region.b.size, dtype=bool)
            others[probe.facet] = False
            A, b = region.A[others], region.b[others]
            slack = b - A @ p
            across = np.sqrt(np.maximum(1.0 - (A @ a) ** 2, 0.0))  # |a_i projected on the facet|
            if slack.min(initial=np.inf) <= 0.0:
                continue
            with np.errstate(divide="ignore"):
                rho = float(np.min(np.where(across > 1e-9, slack / across, np.inf)))
            if np.isfinite(rho) and rho > 0.0:
                rows.append((a, beta, p, s, rho))
        if rows:
            a, beta, p, s, rho = zip(*rows, strict=True)
            old = self.cuts
            self.cuts = (
                np.vstack([old[0], *a]),
                np.concatenate([old[1], beta]),
                np.vstack([old[2], *p]),
                np.concatenate([old[3], s]),
                np.concatenate([old[4], rho]),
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

    Returns a :class:`~tiltgen.partition.Partition` whose regions are full-dimensional, in
    minimal H-representation, cover the feasible parameters and do not overlap; lower-
    dimensional regions are dropped. The regions come in a deterministic order (breadth-first
    from the active set at the box centre), with exact adjacency. ``progress=None`` shows a
    progress bar only when stderr is a terminal. Raises :class:`~tiltgen.mpqp.MPQPError` if the
    QP is infeasible for every parameter in the box. ``meta["seconds_total"]`` covers the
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
        start = _start_point(ldp, ex.sub)
        ex.seed_point(start)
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


def _start_point(ldp: LDPForm, sub: Subproblems) -> np.ndarray:
    """A feasible normalised parameter: the box centre if feasible, else one from a lifted LDP."""
    t = np.zeros(ldp.nf)
    if sub.active_set_at(t) is not None:
        return t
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
    return np.asarray(x[:nf])


def _assemble(ex: _Explorer, ldp: LDPForm, mpqp: MPQP, meta: dict) -> Partition:
    """The partition in the original parameters, with its exact adjacency."""
    t_start = time.perf_counter()
    nr = len(ex.regions)
    nth, nz = mpqp.nth, mpqp.nz
    row_offsets = _offsets([r.b.size for r in ex.regions])
    if nr:
        A_ldp = np.vstack([r.A for r in ex.regions])
        b_ldp = np.concatenate([r.b for r in ex.regions])
        A, b = ldp.halfspaces_to_theta(A_ldp, b_ldp, row_offsets)
        K, c = ldp.law_to_theta(np.array([r.law for r in ex.regions]))
        rows = ldp.rows[np.concatenate([r.active for r in ex.regions]).astype(np.intp)]
        actives = rows.astype(np.int64)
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
        active_set_offsets=_offsets([len(r.active) for r in ex.regions]),
        adjacency=adjacency,
        adjacency_offsets=adjacency_offsets,
        interior_points=ldp.theta(np.array([r.center for r in ex.regions]).reshape(nr, ldp.nf)),
        meta=meta,
    )


def _offsets(sizes: list[int]) -> np.ndarray:
    out = np.zeros(len(sizes) + 1, dtype=np.int64)
    out[1:] = np.cumsum(sizes)
    return out
