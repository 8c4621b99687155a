"""Candidate active sets evaluated in bounded chunks: what one chunk gives back to the owner of
the partition, computed in this process (:class:`SerialEvaluator`) or on workers
(:mod:`.distributed`).

A candidate's outcome depends on its active set and hint alone (the stacked computations give
the candidates of testing them one by one, whatever the chunk), so the owner may cut the frontier
into chunks of any size and hand them to any number of workers: the partition is the one of
testing the sets one by one in queue order. An outcome keeps only what the owner needs (a
region's facet rows, not the stacks it was computed from), so the memory of a chunk in flight is
bounded by the chunk.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from typing import Any, NamedTuple, Protocol, TypeVar

import numpy as np

from tiltgen.explicit.solver.ldp import LDPForm
from tiltgen.explicit.solver.region_rows import BOX
from tiltgen.explicit.solver.subproblems import Status, Subproblems
from tiltgen.explicit.tolerances import Tolerances

T = TypeVar("T")


class Queued(NamedTuple):
    """An active set waiting to be tested, a parameter near its expected region, and whether a
    LICQ violation expands it into its subsets."""

    active: tuple[int, ...]
    hint: np.ndarray
    expand: bool


class RegionFacets(NamedTuple):
    """A region's facets but the box's: rows ``A t <= b`` (unit), their ``kinds`` and ``index``
    (LDP or parameter row), per facet the point on it that its witness is taken from; the box
    facets as indices into ``[I; -I] t <= 1``; a central interior point.

    Only what the owner cannot rebuild cheaply: not the box facets' rows (:func:`.region_store.
    box_rows` of ``box``), nor the witnesses (:func:`.coverage.beyond_facets` of ``on``). With
    both, a chunk of the unreduced M = 2 came to 1.3 MB, three quarters of it for nothing.
    """

    A: np.ndarray
    b: np.ndarray
    kinds: np.ndarray
    index: np.ndarray
    on: np.ndarray
    box: np.ndarray
    center: np.ndarray


class Outcome(NamedTuple):
    """The verdict on one candidate; ``weak_add`` and ``weak_drop`` for LEX_REJECTED (see
    :class:`.subproblems.Candidate`), ``region`` for REGION."""

    status: Status
    weak_add: tuple[int, ...] = ()
    weak_drop: tuple[int, ...] = ()
    region: RegionFacets | None = None


class Counts(NamedTuple):
    """Work done for a chunk: feasibility and facet LDPs, and those decided by an LP instead."""

    ldp: int
    lp: int


class ChunkResult(NamedTuple):
    """The outcomes of a chunk, in the order of its candidates, and the work they took."""

    outcomes: list[Outcome]
    counts: Counts


def evaluate_chunk(
    sub: Subproblems, actives: Sequence[tuple[int, ...]], hints: Sequence[np.ndarray]
) -> ChunkResult:
    """Test the candidates ``actives`` (hints ``hints``) and find the facets of the regions."""
    ldp0, lp0 = sub.n_ldp, sub.n_fallback
    cands = sub.evaluate_batch(actives, hints)
    regions = [c for c in cands if c.status is Status.REGION]
    facets = iter(sub.facets_batch(regions))
    outcomes = []
    for cand in cands:
        if cand.status is Status.REGION:
            f = next(facets)
            # Copies (fancy indexing), not views: a view would keep the stacks alive.
            on_box = cand.kinds[f.rows] == BOX
            rows, box = f.rows[~on_box], f.rows[on_box]
            region = RegionFacets(
                cand.A[rows], cand.b[rows], cand.kinds[rows], cand.index[rows], f.on[~on_box],
                cand.index[box].astype(np.int16), f.center.copy(),
            )  # fmt: skip
            outcomes.append(Outcome(cand.status, region=region))
        else:
            outcomes.append(Outcome(cand.status, cand.weak_add, cand.weak_drop))
    return ChunkResult(outcomes, Counts(sub.n_ldp - ldp0, sub.n_fallback - lp0))


def active_sets_at(
    sub: Subproblems, points: np.ndarray
) -> tuple[list[tuple[int, ...] | None], int]:
    """The QP's optimal active set at each point (rows; None where it is infeasible), and how
    many of those QPs the reference solver decided (see :meth:`.Subproblems.active_set_at`)."""
    before = sub.n_qp_fallback
    return [sub.active_set_at(t) for t in points], sub.n_qp_fallback - before


class Shared(NamedTuple):
    """Arguments that every item of a map reads (:meth:`Evaluator.sharing`): ``here`` in this
    process, ``remote`` the evaluator's handle to their copies on its workers (None without
    workers)."""

    here: tuple
    remote: Any = None


class Evaluator(Protocol):
    """Evaluates chunks of candidates, up to ``depth`` of them in flight at once (submitted and
    not yet collected by :meth:`result`)."""

    depth: int

    def chunk_size(self, queued: int) -> int:
        """The number of candidates of the next chunk, with ``queued`` waiting."""
        ...

    def room(self) -> bool:
        """Whether a chunk submitted now would start at once (a worker is free); the owner
        submits only then, up to ``depth`` in flight."""
        ...

    def wait(self, head: object) -> bool:
        """Wait until the chunk ``head`` is done or a chunk in flight finishes and :meth:`room`
        opens; whether ``head`` is done."""
        ...

    def submit(self, actives: list[tuple[int, ...]], hints: list[np.ndarray]) -> object:
        """Start evaluating a chunk; a handle for :meth:`result`."""
        ...

    def result(self, handle: object) -> ChunkResult:
        """The result of a submitted chunk (waits for it)."""
        ...

    def active_sets(self, points: np.ndarray) -> tuple[list[tuple[int, ...] | None], int]:
        """:func:`active_sets_at` of the points (each QP on its own: the answers do not depend
        on where they are computed)."""
        ...

    pieces: int  # the parts worth cutting a map into (one per evaluator and more)

    def sharing(self, common: tuple, ahead: bool = False) -> AbstractContextManager[Shared]:
        """``common`` sent once to every worker, for the maps within the context: when a map
        first deals out an item, or (``ahead``) from now on, while this process goes on."""
        ...

    def map(self, fn: Callable[..., Any], common: Shared, items: Sequence[tuple]) -> list:
        """``fn(*common, *item)`` for each item (on the workers and here), the results in
        order; ``common`` from :meth:`sharing`."""
        ...

    def map_on_subproblems(
        self, fn: Callable[..., Any], common: Shared, items: Sequence[tuple]
    ) -> list:
        """:meth:`map` of ``fn(sub, *common, *item)``, ``sub`` the :class:`Subproblems` of the
        problem where the item runs (QPs at points within a piece of work)."""
        ...

    def map_beside(
        self,
        fn: Callable[..., Any],
        common: Shared,
        items: Sequence[tuple],
        steps: Generator[None, None, T],
    ) -> tuple[list, T]:
        """``(map(fn, common, items), result)``: the generator ``steps`` run to its end in this
        process, ``result`` its return value, while the workers take items (kept fed between
        its steps); then the items left (the partition's assembly: the rows in theta here,
        the laws in pieces)."""
        ...

    def close(self) -> None:
        """Release what the evaluator holds (workers' copies of the problem)."""
        ...


def run_steps(steps: Generator[None, None, T]) -> T:
    """The return value of the generator ``steps``, run to its end."""
    while True:
        try:
            next(steps)
        except StopIteration as stop:
            return stop.value


class SerialEvaluator:
    """:class:`Evaluator` in this process: one chunk at a time, of the stacked batch size, and
    maps of one piece."""

    depth = 1
    pieces = 1

    def __init__(self, ldp: LDPForm, tol: Tolerances) -> None:
        self.sub = Subproblems(ldp, tol)

    def chunk_size(self, queued: int) -> int:
        return self.sub.batch

    def room(self) -> bool:
        return True

    def wait(self, head: object) -> bool:
        return True

    def submit(self, actives: list[tuple[int, ...]], hints: list[np.ndarray]) -> object:
        return actives, hints

    def result(self, handle: object) -> ChunkResult:
        actives, hints = handle  # type: ignore[misc]
        return evaluate_chunk(self.sub, actives, hints)

    def active_sets(self, points: np.ndarray) -> tuple[list[tuple[int, ...] | None], int]:
        return active_sets_at(self.sub, points)

    @contextmanager
    def sharing(self, common: tuple, ahead: bool = False) -> Iterator[Shared]:
        yield Shared(common)

    def map(self, fn: Callable[..., Any], common: Shared, items: Sequence[tuple]) -> list:
        return [fn(*common.here, *item) for item in items]

    def map_on_subproblems(
        self, fn: Callable[..., Any], common: Shared, items: Sequence[tuple]
    ) -> list:
        return [fn(self.sub, *common.here, *item) for item in items]

    def map_beside(
        self,
        fn: Callable[..., Any],
        common: Shared,
        items: Sequence[tuple],
        steps: Generator[None, None, T],
    ) -> tuple[list, T]:
        mine = run_steps(steps)
        return self.map(fn, common, items), mine

    def close(self) -> None:
        pass
