"""Completeness checks of the exploration: every witness beyond a facet must end up inside a
region unless the QP is infeasible there, and so must seeded random parameters; points that are
not covered seed further exploration (the QP's active set there, then repair rounds around them).

A sample outside every region that a witness beyond the feasible set shows infeasible needs no QP
(:mod:`.cuts`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from tiltgen.explicit.solver.containment import (
    Pairs,
    TunedContainment,
    covered_from,
    covered_near,
    near_start,
)
from tiltgen.explicit.solver.cuts import Cuts, InfeasibleCuts
from tiltgen.explicit.solver.evaluation import active_sets_at
from tiltgen.explicit.solver.region_store import RegionStore, StoreArrays

if TYPE_CHECKING:
    from tiltgen.explicit.solver.exploration import Explorer
    from tiltgen.explicit.solver.subproblems import Subproblems

# Speed tuning: up to this many region rows in all, testing containment of a point costs less
# than a QP.
_CONTAINMENT_ROWS = 5000
# The repair rounds search around an uncovered point at these distances, four directions each.
_REPAIR_RADII = (1e-6, 1e-5, 1e-4, 1e-3)
# Graph steps searched around the QP's region of a witness or sample before all regions are: on
# the tiltrotor's M = 2 partition (78,821 regions) 13 % of the witnesses that miss the region
# across their facet also miss the QP's region and its neighbours; three steps further leave
# 0.6 % of them to the scan over all regions.
_RINGS = 4
# Before the rings, a walk of at most this many steps across facets from the QP's region: it
# finds 73 % of the points the rings would (of 109,490 such witnesses of that partition, 79,492
# in 0.8 s, where the rings took 64 s); one of them needed more than 16 steps.
_WALK_STEPS = 16
# The searches near the witnesses' sets go in pieces of this many witnesses, each on any
# evaluator (the points computed there from the store's arrays, sent once): the same pieces
# whatever the number of evaluators, so that the same arithmetic decides each witness.
_SEARCH_PIECE = 1 << 14
# The witnesses whose QP a search left open are queued in blocks of this many (their points
# are recomputed, not kept: 25 MB a block). The searches and QPs themselves are one map:
# dealt out in blocks, every block's end left an evaluator idle (the unreduced M = 2's coverage
# checks took two jobs 16.4-18.2 s in blocks of 32,768 witnesses, 14.5-14.7 s in blocks of
# 131,072).
_PROBE_BLOCK = 1 << 17


@dataclass(slots=True)
class Probe:
    """The witness beyond facet ``facet`` (a row of its ``A``) of region ``source``.

    ``near`` is the active set whose region and neighbours are searched for the point: the set
    across the facet, and once the QP has been solved there (``solved``), its active set. The
    points are not kept (a million witnesses in the tiltrotor's M = 2 solve) but recomputed
    from the region (:func:`on_facets`, :func:`witness_points`).
    """

    source: int
    near: tuple[int, ...]
    facet: int
    solved: bool = False
    covered: bool = False  # a region contains the point


def probe_facets(probes: list[Probe]) -> tuple[np.ndarray, np.ndarray]:
    """The regions the witnesses of ``probes`` were taken from and their facets (rows of the
    regions' ``A``): ``(source, facet)``."""
    source = np.fromiter((p.source for p in probes), dtype=np.intp, count=len(probes))
    facet = np.fromiter((p.facet for p in probes), dtype=np.intp, count=len(probes))
    return source, facet


def _facet_points(store: RegionStore, probes: list[Probe]) -> tuple[np.ndarray, np.ndarray]:
    """The normals of the facets the witnesses of ``probes`` were taken from and the points on
    them (rows)."""
    return store.facet_points(*probe_facets(probes))


def on_facets(store: RegionStore, probes: list[Probe]) -> np.ndarray:
    """The points on the facets the witnesses of ``probes`` were taken from (rows)."""
    return _facet_points(store, probes)[1]


def beyond_facets(on: np.ndarray, A: np.ndarray, step: float) -> np.ndarray:
    """The witnesses beyond facets (rows): ``step`` beyond each point ``on`` a facet along the
    facet's unit normal (the row of ``A``), clipped to the box."""
    return np.clip(on + step * A, -1.0, 1.0)


def witness_points(store: RegionStore, probes: list[Probe], step: float) -> np.ndarray:
    """The witnesses of ``probes`` (rows), as the exploration queued the sets across them."""
    normals, on = _facet_points(store, probes)
    return beyond_facets(on, normals, step)


class Coverage:
    """The completeness checks of one exploration (its regions, witnesses and queue)."""

    def __init__(self, explorer: Explorer) -> None:
        self.ex = explorer
        # Regions thinner than ``lowdim`` are dropped, which leaves slivers of that width between
        # regions: a point this close to a region counts as covered.
        tol = explorer.settings.tolerances
        self.containment = TunedContainment(explorer.store, 2.0 * tol.lowdim)
        self.cuts = InfeasibleCuts(explorer.ldp.nf, tol.coverage)
        self.n_cut_probes = 0  # infeasible witnesses made into cuts

    def restore(self, n_cut_probes: int, cuts: Cuts) -> None:
        """The cuts made so far, from a checkpoint."""
        self.n_cut_probes, self.cuts.cuts = n_cut_probes, cuts

    def seed_points(self, points: np.ndarray) -> bool:
        """Queue the QP's active set at each point (rows, in order; none where the QP is
        infeasible); whether a set was new."""
        new = False
        for t, active in zip(points, self.ex.active_sets_at(points), strict=True):
            new |= active is not None and self.ex.push(active, t)
        return new

    def resolve_probes(self) -> tuple[list[Probe], bool]:
        """Match witnesses to the regions containing them.

        A witness outside the region across its facet and its neighbours (degenerate facets,
        thin regions jumped over) gets the QP solved there: it is dropped if the QP is
        infeasible (the facet bounds the feasible set), else the QP's active set is queued and
        its region searched, with the regions up to ``_RINGS`` steps from it; only what is still
        open is tested against all regions. The searches and the QPs go to the evaluators in
        pieces (:func:`_solve_uncovered`, :func:`_covered_piece`), one map each. Returns the
        feasible witnesses that no region contains and whose set was not just queued, and
        whether a set was queued.
        """
        ex = self.ex
        dropped, queued, solved, new = set(), set(), [], False
        with ex.evaluator.sharing(self._search_common()) as common:
            todo = [p for p in ex.probes if not p.covered]
            pieces = _SearchPieces(ex.store, todo, rings=1, solve=True)
            results = ex.evaluator.map_on_subproblems(_solve_uncovered, common, pieces)
            covered = np.concatenate([np.zeros(0, dtype=bool), *(r[0] for r in results)])
            for probe, hit in zip(todo, covered.tolist(), strict=True):
                probe.covered = hit
            ask = [p for p in todo if not p.covered and not p.solved]
            actives = [a for _, piece, _ in results for a in piece]
            ex.n_qp_fallback += sum(n for _, _, n in results)
            del results, covered
            for lo in range(0, len(ask), _PROBE_BLOCK):
                block, block_actives = ask[lo : lo + _PROBE_BLOCK], actives[lo : lo + _PROBE_BLOCK]
                points = self.points(block)
                for probe, point, active in zip(block, points, block_actives, strict=True):
                    if active is None:
                        ex.infeasible_probes.append(probe)
                        dropped.add(id(probe))
                        continue
                    probe.near, probe.solved = active, True
                    if ex.push(active, point):
                        new = True
                        queued.add(id(probe))
                        continue
                    solved.append(probe)
            ex.probes = [p for p in ex.probes if id(p) not in dropped]
            pieces = _SearchPieces(ex.store, solved, rings=_RINGS)
            hits = [np.zeros(0, dtype=bool), *ex.evaluator.map(_covered_piece, common, pieces)]
            for probe, hit in zip(solved, np.concatenate(hits).tolist(), strict=True):
                probe.covered = hit
        open_probes = [p for p in ex.probes if not p.covered and id(p) not in queued]
        hits = self.containment.in_any(self.points(open_probes))
        for probe, hit in zip(open_probes, hits.tolist(), strict=True):
            probe.covered = hit
        return [p for p in open_probes if not p.covered], new

    def points(self, probes: list[Probe]) -> np.ndarray:
        """The witnesses' points (rows)."""
        return witness_points(self.ex.store, probes, self.ex.settings.tolerances.witness)

    def _search_common(self) -> tuple[StoreArrays, float, float]:
        """What every piece of the searches near the witnesses' sets reads: the store's arrays,
        the containment's tolerance and the witnesses' step."""
        step = self.ex.settings.tolerances.witness
        return self.ex.store.arrays(), self.containment.tol, step

    def uncovered(self, points: np.ndarray) -> np.ndarray:
        """The points (rows) that no region contains and where the QP is feasible.

        While the regions have few rows in all, containment is tested first for all points at
        once, and the QP is solved only at the points outside; beyond that one QP per point
        and a look-up among the regions of its active set and its neighbours is cheaper.
        """
        ex, containment = self.ex, self.containment
        if sum(r.b.size for r in ex.store.regions) <= _CONTAINMENT_ROWS:
            # Points shown infeasible by a witness beyond the feasible set are in no region
            # either (they are ~1e-5 or more outside it, see .cuts).
            points = points[~self.infeasible_beyond(points)]
            rest = points[~containment.in_any(points)]
            feasible = [a is not None for a in ex.active_sets_at(rest)]
            return rest[np.asarray(feasible, dtype=bool)]
        actives = ex.active_sets_at(points)
        feasible = [i for i, a in enumerate(actives) if a is not None]
        rest = points[feasible]
        near = [actives[i] for i in feasible]
        rest = rest[~covered_near(ex.store, containment, rest, near, _RINGS, _WALK_STEPS)]
        return rest[~containment.in_any(rest)]

    def infeasible_beyond(self, points: np.ndarray) -> np.ndarray:
        """Per point (rows), whether a witness where the QP is infeasible shows it infeasible
        (the witnesses found since the last call made into cuts first)."""
        new = self.ex.infeasible_probes[self.n_cut_probes :]
        self.n_cut_probes = len(self.ex.infeasible_probes)
        if new:
            rows, offsets = self.ex.store.rows()
            self.cuts.add(
                rows,
                offsets,
                np.array([q.source for q in new]),
                np.array([q.facet for q in new]),
                on_facets(self.ex.store, new),
                self.points(new),
            )
        return self.cuts.beyond(points)

    def repair(self, probes: list[Probe], points: np.ndarray, rng: np.random.Generator) -> bool:
        """Seed exploration around uncovered points: QPs at nearby points, all +-1 sets of the
        region the point was probed from; whether anything new was queued."""
        ex, new = self.ex, False
        witnesses = self.points(probes)
        for probe, point in zip(probes, witnesses, strict=True):
            active = ex.store.regions[probe.source].active
            for i in range(ex.ldp.m):
                if i in active:
                    new |= ex.push(tuple(x for x in active if x != i), point)
                else:
                    new |= ex.push(tuple(sorted((*active, i))), point)
        seeds = [
            np.clip(t + radius * d / np.linalg.norm(d), -1.0, 1.0)
            for t in [*witnesses, *points]
            for radius in _REPAIR_RADII
            for d in rng.standard_normal((4, ex.ldp.nf))
        ]
        return self.seed_points(np.reshape(seeds, (-1, ex.ldp.nf))) | new


class _SearchPieces(Sequence[tuple]):
    """The items of :func:`_covered_piece` (``solve``: of :func:`_solve_uncovered`) for
    ``probes``, each made (the sets looked up in the store) when an evaluator takes it: the
    look-ups of the unreduced M = 2's witnesses took 1.8 s, which the workers' first pieces
    now overlap."""

    def __init__(
        self, store: RegionStore, probes: list[Probe], rings: int, solve: bool = False
    ) -> None:
        self.store, self.probes, self.rings, self.solve = store, probes, rings, solve

    def __len__(self) -> int:
        return -(-len(self.probes) // _SEARCH_PIECE)

    def __getitem__(self, k: int) -> tuple:  # type: ignore[override]
        if not 0 <= k < len(self):
            raise IndexError(k)
        piece = self.probes[k * _SEARCH_PIECE : (k + 1) * _SEARCH_PIECE]
        own, near = near_start(self.store, [p.near for p in piece])
        item = (self.rings, *probe_facets(piece), own, *near)
        if not self.solve:
            return item
        return (*item, np.fromiter((p.solved for p in piece), dtype=bool, count=len(piece)))


def _covered_piece(*piece: Any) -> np.ndarray:
    """On any evaluator: the coverage of :func:`_search` (arrays in and out: a list goes through
    Dask's messages item by item)."""
    return _search(*piece)[0]


def _solve_uncovered(
    sub: Subproblems, *piece: Any
) -> tuple[np.ndarray, list[tuple[int, ...] | None], int]:
    """On any evaluator (``sub``: its subproblems): :func:`_search` of ``piece[:-1]``,
    and the QP's active set at each witness not covered there and not ``solved`` before
    (``piece[-1]``) with the QPs the reference solver decided (:func:`.evaluation.active_sets_at`):
    the search and the QPs of a witness in one piece, so that neither waits for the other."""
    *search, solved = piece
    covered, points = _search(*search)
    actives, fallbacks = active_sets_at(sub, points[~covered & ~solved])
    return covered, actives, fallbacks


def _search(
    arrays: StoreArrays,
    tol: float,
    step: float,
    rings: int,
    source: np.ndarray,
    facet: np.ndarray,
    own: np.ndarray,
    near_index: np.ndarray,
    near_regions: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per witness (beyond facet ``facet[k]`` of region ``source[k]``): whether a region near
    its set contains it (:func:`.containment.covered_from` with ``rings``, and the walk across
    facets before more than one, of the set's region ``own[k]`` and the regions of sets one
    constraint apart, ``near_regions`` for the witnesses ``near_index``); and the witnesses
    (rows)."""
    normals, on = arrays.facet_points(source, facet)
    points = beyond_facets(on, normals, step)
    near = Pairs(near_index, near_regions)
    walk = _WALK_STEPS if rings > 1 else 0
    containment = TunedContainment(arrays, tol)
    return covered_from(arrays, containment, points, own, near, rings, walk), points
