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
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from tiltgen.explicit.solver.evaluation import ChunkResult, Evaluator, evaluate_chunk
from tiltgen.explicit.solver.ldp import LDPForm
from tiltgen.explicit.solver.subproblems import Subproblems
from tiltgen.explicit.tolerances import Tolerances

if TYPE_CHECKING:
    from distributed import Client, Future

__all__ = ["Cluster", "DaskCluster"]

# Chunks in flight per worker: one running, one waiting on the worker, one on its way back.
_IN_FLIGHT = 3
# Per worker thread: the token of the problem it holds and its subproblems (one solve at a time).
_LOCAL = threading.local()


class Cluster(Protocol):
    """Where candidates are evaluated: :meth:`evaluator` for one mp-LDP."""

    def evaluator(self, ldp: LDPForm, tol: Tolerances) -> Evaluator: ...


class DaskCluster:
    """A Dask cluster to evaluate candidates on: ``address`` of a running scheduler, or (None) a
    LocalCluster of ``jobs`` worker processes with one thread each. A context manager; closing
    it stops a LocalCluster it started."""

    def __init__(self, address: str | None = None, jobs: int = 1) -> None:
        from distributed import Client, LocalCluster

        self._local = None
        if address is None:
            self._local = LocalCluster(
                n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None
            )
            self.client: Client = Client(self._local)
        else:
            self.client = Client(address)

    @property
    def threads(self) -> int:
        """Worker threads of the cluster (tasks that can run at once)."""
        workers = self.client.scheduler_info()["workers"].values()
        return max(1, sum(int(w.get("nthreads", 1)) for w in workers))

    def evaluator(self, ldp: LDPForm, tol: Tolerances) -> Evaluator:
        return DaskEvaluator(self.client, ldp, tol, self.threads)

    def close(self) -> None:
        self.client.close()
        if self._local is not None:
            self._local.close()

    def __enter__(self) -> DaskCluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DaskEvaluator:
    """:class:`~.evaluation.Evaluator` on a Dask client with ``threads`` worker threads."""

    def __init__(self, client: Client, ldp: LDPForm, tol: Tolerances, threads: int) -> None:
        self.client = client
        self.threads = threads
        self.depth = _IN_FLIGHT * threads
        self.batch = Subproblems(ldp, tol).batch
        self.problem = client.scatter((uuid.uuid4().hex, ldp, tol), broadcast=True)

    def chunk_size(self, queued: int) -> int:
        # Enough chunks for every thread, each one to four stacked batches (smaller ones pay the
        # per-call overheads of numpy and of a task for few candidates).
        share = -(-queued // (self.depth))
        return max(1, min(4 * self.batch, max(self.batch, share)))

    def submit(self, actives: list[tuple[int, ...]], hints: list[np.ndarray]) -> Future:
        return self.client.submit(_evaluate, self.problem, actives, hints, pure=False)

    def result(self, handle: Any) -> ChunkResult:
        return handle.result()

    def close(self) -> None:
        self.client.cancel(self.problem)


def _evaluate(
    problem: tuple[str, LDPForm, Tolerances],
    actives: list[tuple[int, ...]],
    hints: list[np.ndarray],
) -> ChunkResult:
    """On a worker: :func:`~.evaluation.evaluate_chunk` with this thread's subproblems of the
    problem (set up on its first chunk)."""
    token, ldp, tol = problem
    if getattr(_LOCAL, "token", None) != token:
        _LOCAL.token, _LOCAL.sub = token, Subproblems(ldp, tol)
    return evaluate_chunk(_LOCAL.sub, actives, hints)
