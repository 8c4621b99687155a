"""Candidates evaluated on the workers of a Dask cluster (dask + distributed, imported only here
and only when a cluster is asked for): a LocalCluster of ``jobs`` processes on this machine, or
an existing cluster by its scheduler's address.

The process that calls :func:`~.exploration.solve` owns the partition; workers receive the
mp-LDP once (scattered to all of them) and then chunks of candidates (active sets and hints),
and send back their :class:`~.evaluation.Outcome` s. The owner applies the chunks in queue
order, so the partition does not depend on the number of workers or on which finishes first.
"""

from __future__ import annotations

import threading
import uuid
from collections.abc import Callable, Generator, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from functools import partial
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

import numpy as np

from tiltgen.explicit.solver.evaluation import (
    ChunkResult,
    Evaluator,
    Shared,
    active_sets_at,
    evaluate_chunk,
    run_steps,
)
from tiltgen.explicit.solver.ldp import LDPForm
from tiltgen.explicit.solver.subproblems import Subproblems
from tiltgen.explicit.tolerances import Tolerances

if TYPE_CHECKING:
    from distributed import Client

__all__ = ["Cluster", "DaskCluster"]

# Chunks out per worker thread: running, or done and waiting to be applied in queue order. With
# 3 the owner, its own chunks done, waited 3.2-4.3 s of the unreduced M = 2's 70-72 s of
# exploration for the worker's chunk at the head; with 6, 0.3-0.4 s (it takes more chunks).
_IN_FLIGHT = 6
# Per worker thread: the token of the problem it holds and its subproblems (one solve at a time).
_LOCAL = threading.local()
# The owner's own slot among the evaluators' (DaskCluster(owner_evaluates=True)).
_OWNER = "owner"
_DONE = object()  # the end of the owner's steps (see DaskEvaluator._deal)
T = TypeVar("T")
# Pieces of a map (the adjacency's pairs, the QPs at points) per evaluator, and those sent to a
# worker thread at a time: the workers and the owner take them as they finish the last, so that
# they end together (the owner has the phase's serial work to do first) to within about the
# pieces a worker holds: with four per evaluator the unreduced M = 2's adjacency left the owner
# idle for the last 22.8 s (the worker's two last pieces of 12 s), with 16 for 0.3 s.
_PIECES_PER_THREAD = 16
_ITEMS_IN_FLIGHT = 2
# Points per piece at least where the QPs at points are dealt out (fewer: solved in the owner;
# a QP takes about 13 microseconds, a task with its points sent and its result back 10-15 ms
# from a busy worker): 32,768 points took two jobs 0.36-0.41 s in pieces of 1,024, 0.24-0.26 s
# in pieces of 4,096, against 0.40-0.47 s in the owner alone.
_SPLIT_POINTS = 4096


class Cluster(Protocol):
    """Where candidates are evaluated: :meth:`evaluator` for one mp-LDP."""

    def evaluator(self, ldp: LDPForm, tol: Tolerances) -> Evaluator: ...


class DaskCluster:
    """A Dask cluster to evaluate candidates on: ``address`` of a running scheduler, or (None) a
    LocalCluster on this machine, ``jobs`` evaluators in all. A context manager; closing it
    stops a LocalCluster it started.

    ``owner_evaluates``: the owner of the partition evaluates chunks too, whenever it would
    wait for a worker (default: on a LocalCluster of two or more jobs, which then has
    ``jobs - 1`` worker processes of one thread). On a 2-core machine, two workers and the owner
    compete for the cores; the owner's bookkeeping (tens of microseconds per region) leaves it
    free nearly all of the time. Off for a remote scheduler (the owner's machine is not the
    workers'), and for ``jobs`` 1 (one worker process)."""

    def __init__(
        self, address: str | None = None, jobs: int = 1, owner_evaluates: bool | None = None
    ) -> None:
        import dask
        from distributed import Client, LocalCluster

        # A worker's environment as Dask sets it, but without MALLOC_TRIM_THRESHOLD_: a trim at
        # every free of more than 64 kB made each temporary array a fresh mapping, and the same
        # adjacency pairs took a worker 1.2-1.3 s against 0.8 s without it.
        environ = dask.config.get("distributed.nanny.pre-spawn-environ", {})
        environ = {k: v for k, v in environ.items() if k != "MALLOC_TRIM_THRESHOLD_"}
        # Every connection's sender keeps its last messages under 1 MB for debugging (1000 by
        # default): here the chunks' candidates and their hints, which pinned about a GB of the
        # owner's memory on the M = 2 tiltrotor (the LocalCluster's scheduler runs in it too).
        # Both restored on close (or if no cluster comes up).
        self._config = dask.config.set(
            {
                "distributed.admin.low-level-log-length": 0,
                "distributed.nanny.pre-spawn-environ": environ,
            }
        )
        self._local = None
        if owner_evaluates is None:
            owner_evaluates = address is None and jobs >= 2
        self.owner_evaluates = owner_evaluates
        try:
            if address is None:
                n_workers = max(1, jobs - 1) if owner_evaluates else jobs
                self._local = LocalCluster(
                    n_workers=n_workers,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                )
                # Data straight to the workers, not through the scheduler, which runs in this
                # process and holds a second copy of what it forwards (the adjacency's rows and
                # laws: GBs on the M = 2 tiltrotor) and takes longer (400 MB scattered: the
                # owner's peak +383 MB and 5.96 s, against +1 MB and 3.35 s direct).
                self.client: Client = Client(self._local, direct_to_workers=True)
            else:
                self.client = Client(address)
        except BaseException:
            self._config.__exit__(None, None, None)
            raise

    @property
    def threads(self) -> int:
        """Worker threads of the cluster (tasks that can run at once)."""
        workers = self.client.scheduler_info()["workers"].values()
        return max(1, sum(int(w.get("nthreads", 1)) for w in workers))

    def evaluator(self, ldp: LDPForm, tol: Tolerances) -> Evaluator:
        return DaskEvaluator(self.client, ldp, tol, self.threads, self.owner_evaluates)

    def close(self) -> None:
        self.client.close()
        if self._local is not None:
            self._local.close()
        self._config.__exit__(None, None, None)

    def __enter__(self) -> DaskCluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DaskEvaluator:
    """:class:`~.evaluation.Evaluator` on a Dask client with ``threads`` worker threads.

    Each chunk goes to a worker with a free thread (the owner assigns them, ``workers=``), and
    only then: a chunk queued behind a long one on a busy worker while another worker is idle
    would hold up the exploration, and the scheduler places tasks that depend on the scattered
    problem eagerly. Up to ``depth`` chunks are out, those done waiting to be applied in order.
    """

    def __init__(
        self,
        client: Client,
        ldp: LDPForm,
        tol: Tolerances,
        threads: int,
        owner_evaluates: bool = False,
    ) -> None:
        self.client = client
        # The owner's subproblems: for its share of the chunks where it evaluates them too, and
        # for QPs at too few points to send out.
        self.local = Subproblems(ldp, tol)
        self.owner_evaluates = owner_evaluates
        self.threads = threads + int(owner_evaluates)
        self.depth = _IN_FLIGHT * self.threads
        self.batch = self.local.batch
        self.problem = _scatter(client, (uuid.uuid4().hex, ldp, tol))
        workers = client.scheduler_info()["workers"]
        # Free threads per worker; the chunks running, by the worker they were given to.
        # (None: no worker known yet, the scheduler places the chunks.) Where the owner
        # evaluates chunks too (_OWNER), it cannot hand out chunks meanwhile: each worker thread
        # gets a second one to go on with.
        per_thread = 2 if owner_evaluates else 1
        self.nthreads: dict[str | None, int] = {
            w: max(1, int(info.get("nthreads", 1))) for w, info in workers.items()
        } or {None: threads}
        self.free = {w: per_thread * n for w, n in self.nthreads.items()}
        if owner_evaluates:
            self.free[_OWNER] = 1
        self.running: dict[_LocalChunk | _Fetched, str | None] = {}

    def _collect(self) -> None:
        """Free the threads of the chunks that finished."""
        for handle in [h for h in self.running if h.finished()]:
            self.free[self.running.pop(handle)] += 1

    def _run_local(self) -> bool:
        """Evaluate the owner's chunk if one waits; whether one did."""
        for handle in self.running:
            if isinstance(handle, _LocalChunk):
                handle.evaluate(self.local)
                self._collect()
                return True
        return False

    def room(self) -> bool:
        self._collect()
        return any(n > 0 for n in self.free.values())

    def chunk_size(self, queued: int) -> int:
        # The queue shared out over the free threads, at most one stacked batch each (what a
        # serial solve evaluates at once; larger ones hold up the in-order application).
        free = max(1, sum(self.free.values()))
        return max(1, min(self.batch, -(-queued // free)))

    def submit(self, actives: list[tuple[int, ...]], hints: list[np.ndarray]) -> Any:
        worker = max(self.free, key=self.free.__getitem__)  # the first with most free threads
        self.free[worker] -= 1
        if worker is _OWNER:
            local = _LocalChunk(actives, hints)
            self.running[local] = worker
            return local
        future = self.client.submit(
            _evaluate, self.problem, actives, hints, pure=False,
            workers=None if worker is None else [worker], allow_other_workers=True,
        )  # fmt: skip
        handle = _Fetched(future)
        self.running[handle] = worker
        return handle

    def wait(self, head: Any) -> bool:
        if not head.done() and not self._run_local():
            on_workers = [h for h in self.running if isinstance(h, _Fetched)]
            _wait_any([head] if head in on_workers and head.finished() else on_workers)
        self._collect()
        return head.done()

    def result(self, handle: Any) -> ChunkResult:
        # The owner's chunk first, whether it is this one or one behind it.
        while not handle.done() and self._run_local():
            pass
        out = handle.result()
        if handle in self.running:
            self.free[self.running.pop(handle)] += 1
        return out

    @property
    def pieces(self) -> int:
        return _PIECES_PER_THREAD * self.threads

    @contextmanager
    def sharing(self, common: tuple, ahead: bool = False) -> Iterator[Shared]:
        sent = _SentOnce(self.client, common, ahead)
        try:
            yield Shared(common, sent)
        finally:
            sent.cancel()

    def map(self, fn: Callable[..., Any], common: Shared, items: Sequence[tuple]) -> list:
        """``fn(*common, *item)`` per item, the items dealt out to the worker threads and the
        owner (see :meth:`_deal_shared`)."""
        return self._deal_shared(items, (_call, fn), common, partial(_call, fn, common.here))

    def map_beside(
        self,
        fn: Callable[..., Any],
        common: Shared,
        items: Sequence[tuple],
        steps: Generator[None, None, T],
    ) -> tuple[list, T]:
        mine: list[T] = []

        def owner() -> Generator[None, None, None]:
            mine.append((yield from steps))

        out = self._deal_shared(
            items, (_call, fn), common, partial(_call, fn, common.here), owner()
        )
        return out, mine[0]

    def map_on_subproblems(
        self, fn: Callable[..., Any], common: Shared, items: Sequence[tuple]
    ) -> list:
        task = (_call_on_subproblems, fn, self.problem)
        return self._deal_shared(items, task, common, partial(fn, self.local, *common.here))

    def _deal_shared(
        self,
        items: Sequence[tuple],
        task: tuple,
        common: Shared,
        here: Callable[..., Any],
        steps: Generator[None, None, None] | None = None,
    ) -> list:
        """:meth:`_deal` of ``task`` with the workers' copies of ``common`` as its last
        argument, sent only when an item is dealt out: one item runs here where the owner
        evaluates (sending it would only add the round trip), after ``steps``."""
        if len(items) == 1 and self.owner_evaluates:
            if steps is not None:
                run_steps(steps)
            return [here(*items[0])]
        return self._deal(items, (*task, common.remote.futures()), here, steps)

    def active_sets(self, points: np.ndarray) -> tuple[list[tuple[int, ...] | None], int]:
        pieces = min(self.pieces, points.shape[0] // _SPLIT_POINTS)
        if pieces <= 1:
            return active_sets_at(self.local, points)
        items = [(part,) for part in np.array_split(points, pieces)]
        parts = self._deal(items, (_active_sets, self.problem), partial(active_sets_at, self.local))
        return [a for actives, _ in parts for a in actives], sum(n for _, n in parts)

    def _deal(
        self,
        items: Sequence[tuple],
        task: tuple,
        here: Callable[..., Any],
        steps: Generator[None, None, None] | None = None,
    ) -> list:
        """Per item ``task[0](*task[1:], *item)`` on the worker threads, and where the owner
        evaluates too, ``here(*item)`` in this process; the results in the order of the items.
        The owner's own ``steps`` run here first, one at a time, the workers' items topped up
        between them (run in one go, the M = 2 tiltrotor's rows in theta left the worker idle
        for 4.4 s once its first law pieces were done).

        The workers take items from the front, ``_ITEMS_IN_FLIGHT`` per thread at most, and
        the owner takes them from the back whenever it would wait: whoever is faster takes
        more, and all end together to within about one item (the owner has the phase's serial
        work to do first, and the items differ in cost). The owner's item runs in a thread of
        its own, so that the workers are topped up while it runs: topped up only between the
        owner's items, the worker waited 0.9-1.5 s while the owner ran the dearest of the M = 2
        tiltrotor's adjacency pieces (1.9 s serially against 0.3-1.5 s for the others).
        """
        out: list[Any] = [None] * len(items)
        front, back = 0, len(items)
        # Items sent out, by handle: their index, their scattered arguments and their worker
        # (a worker's slot free once it is done, the item kept here until its result is).
        running: dict[_Fetched, tuple[int, list, str | None]] = {}
        # The owner's item and its index. ``wake`` is set whenever an item here or on a worker
        # finishes or its result arrives (after the state it reports), and cleared before the
        # state is read, so that no change is missed.
        mine: Future | None = None
        mine_at = -1
        wake = threading.Event()

        def busy(worker: str | None) -> int:
            return sum(w == worker and not h.finished() for h, (_, _, w) in running.items())

        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="owner-item") as pool:
            try:
                while front < back or running or steps is not None or mine is not None:
                    wake.clear()
                    while front < back:
                        w = min(self.nthreads, key=busy)
                        if busy(w) >= _ITEMS_IN_FLIGHT * self.nthreads[w]:
                            break
                        args, future = self._send(task, items[front], w)
                        running[_Fetched(future, wake)] = (front, args, w)
                        front += 1
                    if steps is not None:
                        if next(steps, _DONE) is _DONE:
                            steps = None
                    else:
                        if mine is None and self.owner_evaluates and front < back:
                            back -= 1
                            mine, mine_at = pool.submit(here, *items[back]), back
                            mine.add_done_callback(lambda _: wake.set())
                        if not (mine is not None and mine.done()) and not any(
                            h.done() for h in running
                        ):
                            wake.wait()
                    if mine is not None and mine.done():
                        out[mine_at], mine = mine.result(), None
                    for handle in [h for h in running if h.done()]:
                        k, args, _ = running[handle]
                        out[k] = handle.result()  # a worker's error: its items released below
                        del running[handle]
                        self.client.cancel(args)
            finally:
                self.client.cancel([f for _, args, _ in running.values() for f in args])
                self.client.cancel([h.future for h in running])
        return out

    def _send(self, task: tuple, item: tuple, worker: str | None) -> tuple[list, Any]:
        """``task[0](*task[1:], *item)`` submitted to ``worker`` (None: any), the item sent
        straight to it (held here until its result is in: as a task's argument it would travel
        in the task graph through the scheduler, the M = 2 tiltrotor's adjacency: 100 MB
        pieces); the item's futures and the task's."""
        workers = None if worker is None else [worker]
        args = self.client.scatter(list(item), workers=workers, hash=False)
        future = self.client.submit(
            *task, *args, pure=False, workers=workers, allow_other_workers=True
        )
        return args, future

    def close(self) -> None:
        self.client.cancel(self.problem)


class _SentOnce:
    """``common`` on every worker, sent when a map first deals out an item (a map that runs
    here sends nothing), or (``ahead``) from the start in a thread of its own (the sending
    waits on sockets, the owner's work beside it on the interpreter little); released by
    :meth:`cancel`."""

    def __init__(self, client: Client, common: tuple, ahead: bool = False) -> None:
        self.client, self.common = client, common
        self._futures: Any = None
        self._error: BaseException | None = None
        self._sender: threading.Thread | None = None
        if ahead:
            self._sender = threading.Thread(target=self._send, daemon=True)
            self._sender.start()

    def _send(self) -> None:
        try:
            self._futures = _scatter(self.client, self.common)
        except BaseException as exc:  # raised where the futures are asked for
            self._error = exc

    def _joined(self) -> None:
        if self._sender is not None:
            self._sender.join()
            self._sender = None

    def futures(self) -> Any:
        self._joined()
        if self._futures is None and self._error is None:
            self._send()
        if self._error is not None:
            raise self._error
        return self._futures

    def cancel(self) -> None:
        self._joined()
        if self._futures is not None:
            self.client.cancel([self._futures])


class _Fetched:
    """A task on a worker (a chunk, a piece of a map) whose result comes here as soon as it is
    done, in Dask's callback thread while the owner goes on with its own work. Fetched when the
    owner asked for them, a chunk's outcomes kept it waiting 9-15 ms (the worker's reply waits
    on its busy thread; 44 regions' outcomes are 1.3 MB), 8.4 s of the unreduced M = 2's
    exploration with two jobs; the QPs at 32,768 points, in pieces of 1,024, gained nothing
    from the worker (0.37-0.39 s against 0.42 s in the owner alone)."""

    def __init__(self, future: Any, wake: threading.Event | None = None) -> None:
        self.future = future
        self.fetched = threading.Event()
        self._wake = wake
        self._out: Any = None
        self._error: BaseException | None = None
        if wake is not None:  # when its thread is free, and again when its result is here
            future.add_done_callback(lambda _: wake.set())
        future.add_done_callback(self._fetch)

    def _fetch(self, future: Any) -> None:
        try:
            self._out = future.result()
        except BaseException as exc:  # raised where the owner asks for the result
            self._error = exc
        finally:
            self.fetched.set()
            if self._wake is not None:
                self._wake.set()

    def finished(self) -> bool:
        """Whether the worker is done with it (its thread is free)."""
        return self.future.done()

    def done(self) -> bool:
        """Whether its result is here."""
        return self.fetched.is_set()

    def result(self) -> Any:
        self.fetched.wait()
        if self._error is not None:
            raise self._error
        return self._out


def _wait_any(handles: Sequence[_Fetched]) -> None:
    """Until the result of one of ``handles`` that a worker is done with is here, or else until
    one still running is done (its thread free)."""
    fetching = [h for h in handles if h.finished() and not h.done()]
    if fetching:
        fetching[0].fetched.wait()
        return
    running = [h.future for h in handles if not h.finished()]
    if running:
        from distributed import wait

        wait(running, return_when="FIRST_COMPLETED")


class _LocalChunk:
    """A chunk the owner evaluates itself, when it would wait otherwise."""

    def __init__(self, actives: list[tuple[int, ...]], hints: list[np.ndarray]) -> None:
        self.actives, self.hints = actives, hints
        self.out: ChunkResult | None = None

    def evaluate(self, sub: Subproblems) -> None:
        self.out = evaluate_chunk(sub, self.actives, self.hints)
        self.actives, self.hints = [], []

    def done(self) -> bool:
        return self.out is not None

    finished = done

    def result(self) -> ChunkResult:
        assert self.out is not None
        return self.out


def _scatter(client: Client, items: tuple) -> Any:
    """``items`` on every worker, under keys of their own: Dask's default keys are the content's
    hash, so a second evaluator of the same problem would share them and lose its data when
    the first one cancels them."""
    return client.scatter(items, broadcast=True, hash=False)


def _call(fn: Callable[..., Any], common: tuple, *item: Any) -> Any:
    """On a worker: ``fn(*common, *item)``."""
    return fn(*common, *item)


def _call_on_subproblems(
    fn: Callable[..., Any], problem: tuple[str, LDPForm, Tolerances], common: tuple, *item: Any
) -> Any:
    """On a worker: ``fn(sub, *common, *item)`` with this thread's subproblems."""
    return fn(_subproblems(problem), *common, *item)


def _evaluate(
    problem: tuple[str, LDPForm, Tolerances],
    actives: list[tuple[int, ...]],
    hints: list[np.ndarray],
) -> ChunkResult:
    """On a worker: :func:`~.evaluation.evaluate_chunk` with this thread's subproblems."""
    return evaluate_chunk(_subproblems(problem), actives, hints)


def _active_sets(
    problem: tuple[str, LDPForm, Tolerances], points: np.ndarray
) -> tuple[list[tuple[int, ...] | None], int]:
    """On a worker: :func:`~.evaluation.active_sets_at` with this thread's subproblems."""
    return active_sets_at(_subproblems(problem), points)


def _subproblems(problem: tuple[str, LDPForm, Tolerances]) -> Subproblems:
    """This worker thread's subproblems of the problem (set up on its first task)."""
    token, ldp, tol = problem
    if getattr(_LOCAL, "token", None) != token:
        _LOCAL.token, _LOCAL.sub = token, Subproblems(ldp, tol)
    return _LOCAL.sub
