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
:mod:`.lex`). The frontier is tested a whole breadth-first level at a time, as stacked
arrays (the per-call overheads of numpy, not arithmetic, dominate small problems); the regions
come out in the order of testing the sets one by one.

Completeness is checked, not assumed (:mod:`.coverage`): witnesses and seeded random parameters
outside every region seed further exploration, and what stays uncovered is reported in the
partition's ``meta``.

The adjacency of the output is exact (:mod:`.adjacency`): regions sharing a piece of facet,
whatever the witnesses found.
"""

from __future__ import annotations

import itertools
import sys
import time
from collections import deque
from collections.abc import Callable, Generator
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import daqp
import numpy as np

from tiltgen.explicit.checked_daqp import INF, ClosestPoint, FallbackLP
from tiltgen.explicit.mpqp import MPQP, MPQPError
from tiltgen.explicit.partition import Partition
from tiltgen.explicit.solver.adjacency import Hints, facet_adjacency
from tiltgen.explicit.solver.checkpoint import (
    CheckpointState,
    CoverState,
    load_checkpoint,
    save_checkpoint,
)
from tiltgen.explicit.solver.coverage import Coverage, Probe, beyond_facets, probe_facets
from tiltgen.explicit.solver.evaluation import (
    ChunkResult,
    Evaluator,
    Outcome,
    Queued,
    RegionFacets,
    SerialEvaluator,
)
from tiltgen.explicit.solver.laws import region_laws
from tiltgen.explicit.solver.ldp import LDPForm, to_ldp
from tiltgen.explicit.solver.reduction import RowReduction, reduce_rows
from tiltgen.explicit.solver.region_rows import DUAL, PRIMAL
from tiltgen.explicit.solver.region_store import Region, RegionStore
from tiltgen.explicit.solver.run_control import RunControl, fewer_collections, return_freed_memory
from tiltgen.explicit.solver.subproblems import Status, Subproblems
from tiltgen.explicit.tolerances import Tolerances

if TYPE_CHECKING:
    from tiltgen.explicit.solver.distributed import Cluster

# Regions mapped to theta at a time when the partition is assembled (bounded temporaries).
_ASSEMBLY_REGIONS = 4096
# Regions per piece of the laws (the same pieces whatever the evaluators: the same arithmetic).
_LAW_REGIONS = 8192
# From this many regions on, the freed exploration state is handed back to the system (the
# M = 2 tiltrotor's 78,821 regions: 0.6 GB of the peak).
_RETURN_REGIONS = 20_000
# Where DAQP cannot find a start point, HiGHS decides; if it fails too, no claim is made.
_START_LP = FallbackLP(strict=True)


@dataclass(frozen=True)
class SolverSettings:
    """Settings of :func:`solve` (all recorded in ``Partition.meta``)."""

    tolerances: Tolerances = field(default_factory=Tolerances)
    coverage_samples: int = 1000  # seeded random parameters that must be covered
    repair_rounds: int = 4  # rounds of re-seeding from uncovered points
    max_regions: int = 2_000_000
    seed: int = 0
    # Exact adjacency in Partition.adjacency (see .adjacency); off leaves it empty. It takes a
    # small share of small problems' solves and a large one of the tiltrotor's.
    adjacency: bool = True
    # Duplicate and strictly redundant rows dropped first (see .reduction).
    reduce_rows: bool = True


class Explorer:
    """The frontier of active sets still to be tested, the regions found and their witnesses.

    The partition is owned here; an :class:`~.evaluation.Evaluator` tests the candidates, in
    this process or on workers, in chunks of bounded size.
    """

    def __init__(
        self, ldp: LDPForm, settings: SolverSettings, evaluator: Evaluator, control: RunControl
    ) -> None:
        self.ldp = ldp
        self.settings = settings
        self.sub = Subproblems(ldp, settings.tolerances)
        self.evaluator = evaluator
        self.control = control
        self.queue: deque[Queued] = deque()
        self.pending: deque[tuple[list[Queued], object]] = deque()  # chunks handed out
        self.seen: set[int] = set()
        self.store = RegionStore(ldp.nf)
        self.probes: list[Probe] = []
        self.infeasible_probes: list[Probe] = []  # witnesses where the QP is infeasible
        self.status_counts = {s.value: 0 for s in Status}
        self.n_ldp = self.n_lp = 0
        self.n_qp_fallback = 0  # QPs at points decided by the reference solver, on the evaluator
        self.seconds_owner = 0.0  # applying outcomes, between chunks
        # What a checkpoint must match (the mp-QP, the settings) and what it needs beyond the
        # explorer (the coverage loop's state, once it began).
        self.key: dict = {}
        self.checkpoint_extra: Callable[[], CoverState | None] = lambda: None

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
        self.queue.append(Queued(active, hint, expand))
        return True

    def run(self) -> None:
        """Test queued active sets until the frontier is empty.

        Chunks are taken from the head of the queue and their outcomes applied in the same
        order; what a set queues goes to the tail, so the order of regions is the one of testing
        the sets one by one, whatever the chunk sizes and however many chunks are in flight.
        """
        ev = self.evaluator
        while self.queue or self.pending:
            while self.queue and len(self.pending) < ev.depth and ev.room():
                size = ev.chunk_size(len(self.queue))
                chunk = [self.queue.popleft() for _ in range(min(size, len(self.queue)))]
                handle = ev.submit([q.active for q in chunk], [q.hint for q in chunk])
                self.pending.append((chunk, handle))
            chunk, handle = self.pending[0]
            # While the head chunk runs, a worker that finishes another one gets the next chunk
            # of the queue at once (its outcomes are applied in queue order all the same).
            if self.queue and len(self.pending) < ev.depth and not ev.wait(handle):
                continue
            result = ev.result(handle)
            t0 = time.perf_counter()
            self._apply(chunk, result)
            self.pending.popleft()
            self.control.after_chunk(len(self.store), self.frontier, self.save_checkpoint)
            # The owner's own work per chunk: what bounds the speed-up of many workers.
            self.seconds_owner += time.perf_counter() - t0

    def active_sets_at(self, points: np.ndarray) -> list[tuple[int, ...] | None]:
        """The QP's optimal active set at each point (rows; None where it is infeasible),
        computed by the evaluator (on its workers, where there are many points)."""
        actives, fallbacks = self.evaluator.active_sets(points)
        self.n_qp_fallback += fallbacks
        return actives

    @property
    def frontier(self) -> int:
        """Candidates queued or in flight."""
        return len(self.queue) + sum(len(chunk) for chunk, _ in self.pending)

    def release(self) -> None:
        """Drop the regions, witnesses and sets seen, once the partition's arrays hold what is
        needed of them (a large partition's exploration state is GBs, handed back to the system
        from ``_RETURN_REGIONS`` regions on: the full garbage collection that takes costs a
        small solve 40 % of its time)."""
        large = len(self.store) >= _RETURN_REGIONS
        self.store = RegionStore(self.ldp.nf)
        self.probes, self.infeasible_probes, self.seen = [], [], set()
        self.checkpoint_extra = lambda: None
        if large:
            return_freed_memory()

    def save_checkpoint(self) -> None:
        """Write the state to the control's checkpoint file (chunks in flight queued again)."""
        save_checkpoint(self.control.checkpoint, self, self.checkpoint_extra())

    def _apply(self, chunk: list[Queued], result: ChunkResult) -> None:
        """Record the outcomes of a chunk: regions and the sets they and the others lead to."""
        new = sum(o.status is Status.REGION for o in result.outcomes)
        if len(self.store) + new > self.settings.max_regions:
            raise MPQPError(f"more than {self.settings.max_regions} regions: stopped")
        if self.control.too_many(len(self.store) + new):
            limit = f"--max-regions {self.control.max_regions}"
            self.control.stop(limit, len(self.store), self.save_checkpoint)
        self.n_ldp += result.counts.ldp
        self.n_lp += result.counts.lp
        for queued, outcome in zip(chunk, result.outcomes, strict=True):
            self.status_counts[outcome.status.value] += 1
            if outcome.region is not None:
                self._add_region(queued.active, outcome.region)
            else:
                self._push_around(queued, outcome)

    def _push_around(self, queued: Queued, outcome: Outcome) -> None:
        """Queue the sets a candidate that is no region leads to: the subsets of a set violating
        LICQ (one level deep), the lexicographically right toggles of a rejected one."""
        active, hint = queued.active, queued.hint
        if outcome.status is Status.LICQ_BROKEN and queued.expand:
            for k in range(len(active)):
                self.push(active[:k] + active[k + 1 :], hint, expand=False)
        elif outcome.status is Status.LEX_REJECTED:
            for i in outcome.weak_add:
                self.push(tuple(sorted((*active, i))), hint)
            for j in outcome.weak_drop:
                self.push(tuple(x for x in active if x != j), hint)

    def _add_region(self, active: tuple[int, ...], facets: RegionFacets) -> None:
        """Record a region (``active`` with its facets) and queue the sets across its facets."""
        kinds = facets.kinds
        toggle = np.where((kinds == PRIMAL) | (kinds == DUAL), facets.index, -1)
        region = Region(
            active, facets.A, facets.b, toggle.astype(np.int32), facets.box, facets.on,
            facets.center,
        )  # fmt: skip
        index = self.store.add(region)
        # Beyond each facet the set differing by the facet's constraint; the witness is checked
        # against it later, and only where it is not inside that region is the QP solved there.
        witnesses = beyond_facets(region.on, region.A, self.settings.tolerances.witness)
        for facet, (kind, i) in enumerate(zip(kinds.tolist(), toggle.tolist(), strict=True)):
            if kind == PRIMAL:
                neighbour = tuple(sorted((*active, i)))
            elif kind == DUAL:
                neighbour = tuple(x for x in active if x != i)
            else:
                continue
            self.probes.append(Probe(index, neighbour, facet))
            self.push(neighbour, witnesses[facet])


@fewer_collections()
def solve(
    mpqp: MPQP,
    *,
    progress: bool | None = None,
    settings: SolverSettings | None = None,
    control: RunControl | None = None,
    cluster: Cluster | None = None,
) -> Partition:
    """Explicit solution of ``mpqp`` over its parameter box: the exact critical regions.

    Returns a :class:`~tiltgen.explicit.partition.Partition` whose regions are full-dimensional, in
    minimal H-representation, cover the feasible parameters and do not overlap; lower-
    dimensional regions are dropped. The regions come in a deterministic order (breadth-first
    from the active set at the box centre), with exact adjacency; the same whatever ``cluster``
    evaluates the candidates (None: this process; see :mod:`.distributed`). ``progress=None``
    shows a progress bar only when stderr is a terminal; ``control`` (limits, checkpoints,
    progress lines, resume; see :class:`.run_control.RunControl`) overrides it. Raises
    :class:`~tiltgen.explicit.mpqp.MPQPError` if the QP is infeasible for every parameter in the
    box, :class:`.run_control.SolveStopped` if a limit of ``control`` stopped it.
    ``meta["seconds_total"]`` covers the whole solve: exploration, coverage checks, assembly and
    the adjacency (``meta["seconds_adjacency"]``).
    """
    settings = settings or SolverSettings()
    if control is None:
        control = RunControl(progress=sys.stderr.isatty() if progress is None else progress)
    t_start = time.perf_counter()
    ldp = to_ldp(mpqp, settings.tolerances.ldp)
    reduction = None
    if settings.reduce_rows:
        ldp, reduction = reduce_rows(ldp, settings.tolerances.reduction)
    if ldp.nf == 0:
        raise MPQPError("the parameter box has zero width in every direction")
    evaluator = (cluster or _IN_PROCESS).evaluator(ldp, settings.tolerances)
    try:
        ex = Explorer(ldp, settings, evaluator, control)
        ex.key = {"mpqp_hash": mpqp.content_hash(), "settings": asdict(settings)}
        state = load_checkpoint(control.checkpoint, ex) if control.resume else None
        control.begin(len(ex.store))
        if state is None:
            start, active = _start_point(ldp, ex.sub, settings.tolerances)
            if active is not None:
                ex.push(active, start)
        cover = _CoverLoop(ex, state)
        if cover.resumed is None:
            ex.run()
        t_explore = time.perf_counter() - t_start
        cover_counts = cover.run()
        control.end(len(ex.store), 0)
        control.close()
        if not len(ex.store):
            raise MPQPError(
                "the feasible parameter set has no interior in the box (no full-dimensional region)"
            )
        t_total = time.perf_counter() - t_start
        meta = _meta(ex, mpqp, (t_explore, t_total), cover_counts, reduction)
        meta["resumed"] = state is not None
        control.phase("laws and exact adjacency", len(ex.store))
        del cover  # its containment tests hold the store, which _assemble releases
        # The adjacency's pairs on the evaluator's workers too.
        return _assemble(ex, ldp, mpqp, meta)
    finally:
        control.close()
        evaluator.close()


def _meta(
    ex: Explorer,
    mpqp: MPQP,
    seconds: tuple[float, float],
    cover_counts: tuple[int, int, int],
    reduction: RowReduction | None,
) -> dict:
    """The partition's ``meta``: sizes, counters, timings (exploration, total) and settings."""
    (t_explore, t_total), (rounds, open_probes, open_samples) = seconds, cover_counts
    meta = {
        "solver": "tiltgen.solver (combinatorial adjacency + facet witnesses, lexicographic)",
        "mpqp_hash": mpqp.content_hash(),
        "nz": mpqp.nz,
        "nth": mpqp.nth,
        "nc": mpqp.nc,
        "n_regions": len(ex.store),
        "candidates_tested": len(ex.seen),
        "candidate_status": ex.status_counts,
        "ldp_solves": ex.n_ldp,
        "ldp_fallbacks": ex.n_lp,
        "qp_fallbacks": ex.sub.n_qp_fallback + ex.n_qp_fallback,
        "repair_rounds": rounds,
        "unresolved_witnesses": open_probes,
        "unresolved_samples": open_samples,
        "seconds_exploration": t_explore,
        "seconds_coverage": t_total - t_explore,
        "seconds_total": t_total,
        "seconds_owner_bookkeeping": ex.seconds_owner,
        "row_reduction": None if reduction is None else reduction._asdict(),
        "settings": asdict(ex.settings),
        "daqp_version": getattr(daqp, "__version__", "unknown"),
    }
    meta.update({k: v for k, v in mpqp.meta.items() if k in ("name", "config_hash")})
    return meta


class _InProcess:
    """The default :class:`.distributed.Cluster`: candidates evaluated in this process."""

    def evaluator(self, ldp: LDPForm, tol: Tolerances) -> Evaluator:
        return SerialEvaluator(ldp, tol)


_IN_PROCESS = _InProcess()


class _CoverLoop:
    """Exploration until the witnesses and ``coverage_samples`` seeded random parameters are
    covered or the repair rounds are used up, resumable from a checkpoint: its state (rounds,
    samples still open, the generator, the cuts) goes into every checkpoint written meanwhile.
    """

    def __init__(self, ex: Explorer, state: CheckpointState | None) -> None:
        self.ex, self.coverage = ex, Coverage(ex)
        self.rng = np.random.default_rng(ex.settings.seed)
        self.resumed = None if state is None or state.cover is None else state
        if self.resumed is None:
            self.rounds, self.open_samples = 0, None
        else:
            cover = self.resumed.cover
            self.rounds, self.open_samples = cover.rounds, cover.open_samples
            self.rng.bit_generator.state = cover.rng
            self.coverage.restore(cover.n_cut_probes, cover.cuts)

    def state(self) -> CoverState | None:
        """What a checkpoint needs of the loop; None before the loop began."""
        if self.open_samples is None:
            return None
        c = self.coverage
        rng = self.rng.bit_generator.state
        return CoverState(self.rounds, self.open_samples, rng, c.n_cut_probes, c.cuts.cuts)

    def run(self) -> tuple[int, int, int]:
        """The repair rounds taken and the witnesses and samples left uncovered."""
        ex, settings, coverage = self.ex, self.ex.settings, self.coverage
        ex.checkpoint_extra = self.state
        if self.resumed is not None:
            ex.run()
        else:
            shape = (settings.coverage_samples, ex.ldp.nf)
            self.open_samples = self.rng.uniform(-1.0, 1.0, size=shape)
        while True:
            # Witnesses and samples outside every region seed the QP's active set there; when
            # that finds nothing new, repair rounds search around them more widely. Regions are
            # only ever added, so a covered sample stays covered.
            ex.control.phase(
                f"coverage checks (repair round {self.rounds}): {len(ex.probes)} witnesses, "
                f"{self.open_samples.shape[0]} samples open",
                len(ex.store),
            )
            open_probes, new = coverage.resolve_probes()
            self.open_samples = coverage.uncovered(self.open_samples)
            new |= coverage.seed_points(self.open_samples)
            if not new and (open_probes or self.open_samples.size):
                if self.rounds < settings.repair_rounds:
                    self.rounds += 1
                    new = coverage.repair(open_probes, self.open_samples, self.rng)
            if not new:
                return self.rounds, len(open_probes), int(self.open_samples.shape[0])
            # A resume continues from here: the exploration of what the round queued.
            ex.control.check_time(len(ex.store), ex.save_checkpoint)
            ex.run()


def _start_point(
    ldp: LDPForm, sub: Subproblems, tol: Tolerances
) -> tuple[np.ndarray, tuple[int, ...] | None]:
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
    x = ClosestPoint(nf + nz, tol.start, _START_LP).closest(np.zeros(nf + nz), A, upper, lower)
    if x is None:
        raise MPQPError("the QP is infeasible for every parameter in the box")
    t = np.asarray(x[:nf])
    return t, sub.active_set_at(t)


def _assemble(ex: Explorer, ldp: LDPForm, mpqp: MPQP, meta: dict) -> Partition:
    """The partition in the original parameters, with its exact adjacency."""
    t_start = time.perf_counter()
    regions = ex.store.regions
    nr = len(regions)
    nth, nz = mpqp.nth, mpqp.nz
    row_offsets = _offsets([r.b.size + r.box.size for r in regions])
    active_offsets = _offsets([len(r.active) for r in regions])
    if nr:
        rows = ldp.rows[np.concatenate([r.active for r in regions]).astype(np.intp)]
        actives = rows.astype(np.int64)
        # The laws in pieces on the workers while the rows are mapped here, then on every
        # evaluator (both 4-6 s on the M = 2 tiltrotor, whose owner works alone in the
        # assembly; laws on one worker beside the rows kept it waiting 4 s).
        ends = [*range(0, nr, _LAW_REGIONS), nr]
        pieces = [
            (
                actives[active_offsets[lo] : active_offsets[hi]],
                active_offsets[lo : hi + 1] - active_offsets[lo],
            )
            for lo, hi in itertools.pairwise(ends)
        ]
        with ex.evaluator.sharing((mpqp, ldp.free)) as common:
            laws, (A, b) = ex.evaluator.map_beside(
                _region_laws, common, pieces, _theta_rows(regions, ldp, row_offsets)
            )
        K, c = (np.concatenate(part) for part in zip(*laws, strict=True))
        del laws
    else:
        A, b = np.zeros((0, nth)), np.zeros(0)
        K, c = np.zeros((0, nz, nth)), np.zeros((0, nz))
        actives = np.zeros(0, np.int64)
    interior = ldp.theta(np.array([r.center for r in regions]).reshape(nr, ldp.nf))
    del regions  # released with the explorer's state
    t0 = time.perf_counter()
    adjacency, adjacency_offsets = np.zeros(0, dtype=np.int64), np.zeros(nr + 1, dtype=np.int64)
    if ex.settings.adjacency and nr:
        adjacency, adjacency_offsets = _adjacency(ex, ldp, mpqp, A, b, row_offsets, (K, c))
    else:
        ex.release()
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
        interior_points=interior,
        meta=meta,
    ).sealed()


def _region_laws(
    mpqp: MPQP, free: np.ndarray, active_sets: np.ndarray, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """On any evaluator: :func:`.laws.region_laws` of a piece of the regions."""
    return region_laws(mpqp, active_sets, offsets, free)


def _theta_rows(
    regions: list[Region], ldp: LDPForm, row_offsets: np.ndarray
) -> Generator[None, None, tuple[np.ndarray, np.ndarray]]:
    """All regions' facets (the box's included) in ``theta``, ``_ASSEMBLY_REGIONS`` regions a
    step (:meth:`.evaluation.Evaluator.map_beside`; the mapping works row by row and region by
    region: the same rows as all at once, and temporaries of bounded size)."""
    A, b = np.empty((int(row_offsets[-1]), ldp.center.size)), np.empty(int(row_offsets[-1]))
    for lo in range(0, len(regions), _ASSEMBLY_REGIONS):
        hi = min(lo + _ASSEMBLY_REGIONS, len(regions))
        facets = [r.all_facets(ldp.nf) for r in regions[lo:hi]]
        rows = slice(row_offsets[lo], row_offsets[hi])
        A[rows], b[rows] = ldp.halfspaces_to_theta(
            np.vstack([A for A, _ in facets]),
            np.concatenate([b for _, b in facets]),
            row_offsets[lo : hi + 1] - row_offsets[lo],
        )
        yield
    return A, b


def _adjacency(
    ex: Explorer,
    ldp: LDPForm,
    mpqp: MPQP,
    A: np.ndarray,
    b: np.ndarray,
    row_offsets: np.ndarray,
    laws: tuple[np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """The exact adjacency of the regions ``A theta <= b`` (:func:`.adjacency.facet_adjacency`).

    The facets of constraints (primal and dual rows) may be shared, each with any number of
    regions; the points the facet witnesses were taken from certify most pairs. The explorer's
    state is released first (the partition's arrays hold what is needed of it).
    """
    source, facet = probe_facets(ex.probes + ex.infeasible_probes)
    shared = row_offsets[source] + facet
    candidates = np.zeros(b.size, dtype=bool)
    candidates[shared] = True
    hints = Hints(shared, ldp.theta(ex.store.facet_points(source, facet)[1]))
    ex.release()
    return facet_adjacency(
        A,
        b,
        row_offsets,
        mpqp.theta_lb,
        mpqp.theta_ub,
        candidates=candidates,
        hints=hints,
        laws=laws,
        tol=ex.settings.tolerances,
        pair_map=ex.evaluator,
    )


def _offsets(sizes: list[int]) -> np.ndarray:
    """The offsets (from 0) of consecutive ranges of the given sizes."""
    out = np.zeros(len(sizes) + 1, dtype=np.int64)
    out[1:] = np.cumsum(sizes)
    return out
