"""Completeness checks of the exploration: every witness beyond a facet must end up inside a
region unless the QP is infeasible there, and so must seeded random parameters; points that are
not covered seed further exploration (the QP's active set there, then repair rounds around them).

A sample outside every region that a witness beyond the feasible set shows infeasible needs no QP
(:mod:`.cuts`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from tiltgen.explicit.solver.containment import TunedContainment, covered_near
from tiltgen.explicit.solver.cuts import Cuts, InfeasibleCuts

if TYPE_CHECKING:
    from tiltgen.explicit.solver.exploration import Explorer

# Speed tuning: up to this many region rows in all, testing containment of a point costs less
# than a QP.
_CONTAINMENT_ROWS = 5000
# The repair rounds search around an uncovered point at these distances, four directions each.
_REPAIR_RADII = (1e-6, 1e-5, 1e-4, 1e-3)


@dataclass(slots=True)
class Probe:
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

    def seed_point(self, t: np.ndarray) -> bool:
        """Queue the QP's active set at ``t``; whether that set is new (False if infeasible)."""
        active = self.ex.sub.active_set_at(t)
        return active is not None and self.ex.push(active, t)

    def resolve_probes(self) -> tuple[list[Probe], bool]:
        """Match witnesses to the regions containing them.

        A witness outside the region across its facet (degenerate facets, thin regions jumped
        over) gets the QP solved there: it is dropped if the QP is infeasible (the facet bounds
        the feasible set), else the QP's active set is queued and searched. Returns the feasible
        witnesses that no region contains and whose set was not just queued, and whether a
        set was queued.
        """
        ex = self.ex
        # Regions change only in Explorer.run, so the containment tests are batched: first near
        # the sets across the facets (or the QP's, found in an earlier call), then near the QP's
        # active sets found here, then among all regions.
        self._search_near([p for p in ex.probes if not p.covered])
        kept, open_probes, solved, new = [], [], [], False
        for probe in ex.probes:
            if not probe.covered and not probe.solved:
                active = ex.sub.active_set_at(probe.point)
                if active is None:
                    ex.infeasible_probes.append(probe)
                    continue
                probe.near, probe.solved = active, True
                if ex.push(active, probe.point):
                    new = True
                    kept.append(probe)
                    continue
                solved.append(probe)
            kept.append(probe)
            open_probes.append(probe)
        ex.probes = kept
        self._search_near(solved)
        open_probes = [p for p in open_probes if not p.covered]
        points = np.array([p.point for p in open_probes]).reshape(-1, ex.ldp.nf)
        for probe, hit in zip(open_probes, self.containment.in_any(points).tolist(), strict=True):
            probe.covered = hit
        return [p for p in open_probes if not p.covered], new

    def _search_near(self, probes: list[Probe]) -> None:
        """Mark the ``probes`` that a region of their ``near`` set or its neighbours contains."""
        points = np.array([p.point for p in probes]).reshape(-1, self.ex.ldp.nf)
        hits = covered_near(self.ex.store, self.containment, points, [p.near for p in probes])
        for probe, hit in zip(probes, hits.tolist(), strict=True):
            probe.covered = hit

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
            feasible = [ex.sub.active_set_at(t) is not None for t in rest]
            return rest[np.asarray(feasible, dtype=bool)]
        actives = [ex.sub.active_set_at(t) for t in points]
        feasible = [i for i, a in enumerate(actives) if a is not None]
        rest = points[feasible]
        rest = rest[~covered_near(ex.store, containment, rest, [actives[i] for i in feasible])]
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
                np.array([q.on for q in new]),
                np.array([q.point for q in new]),
            )
        return self.cuts.beyond(points)

    def repair(self, probes: list[Probe], points: np.ndarray, rng: np.random.Generator) -> bool:
        """Seed exploration around uncovered points: QPs at nearby points, all +-1 sets of the
        region the point was probed from; whether anything new was queued."""
        ex, new = self.ex, False
        for probe in probes:
            active = ex.store.regions[probe.source].active
            for i in range(ex.ldp.m):
                if i in active:
                    new |= ex.push(tuple(x for x in active if x != i), probe.point)
                else:
                    new |= ex.push(tuple(sorted((*active, i))), probe.point)
        for t in [p.point for p in probes] + list(points):
            for radius in _REPAIR_RADII:
                for d in rng.standard_normal((4, ex.ldp.nf)):
                    new |= self.seed_point(np.clip(t + radius * d / np.linalg.norm(d), -1.0, 1.0))
        return new
