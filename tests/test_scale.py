"""Large solves: the frontier in bounded chunks, the same partition on Dask workers, stops by a
limit with a checkpoint and resumes from it, and the progress line off a terminal."""

from __future__ import annotations

import io
import os
import platform
import sys
import threading
import time
from collections.abc import Generator

import numpy as np
import pytest
from click.testing import CliRunner

from tiltgen.artifacts import load_npz
from tiltgen.cli import main
from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import save_mpqp
from tiltgen.explicit.solver import solve
from tiltgen.explicit.solver.evaluation import SerialEvaluator
from tiltgen.explicit.solver.ldp import LDPForm
from tiltgen.explicit.solver.run_control import RunControl, SolveStopped, return_freed_memory
from tiltgen.explicit.tolerances import Tolerances


def _problem():
    return examples.random_system(4, 2, 3, seed=2, unstable=True)


@pytest.fixture(scope="module")
def serial():
    return solve(_problem(), progress=False)


class _Recording:
    """A cluster whose evaluator hands out chunks of at most ``size`` candidates, ``depth`` at
    a time, and records the largest chunk and the most candidates in flight."""

    def __init__(self, size: int, depth: int) -> None:
        self.size, self.depth = size, depth
        self.largest = self.most_in_flight = 0

    def evaluator(self, ldp: LDPForm, tol: Tolerances):
        rec, inner = self, SerialEvaluator(ldp, tol)
        in_flight = []

        class Evaluator:
            depth = rec.depth

            def chunk_size(self, queued: int) -> int:
                return rec.size

            def room(self) -> bool:
                return True

            def wait(self, head) -> bool:
                return True

            def submit(self, actives, hints):
                rec.largest = max(rec.largest, len(actives))
                in_flight.append(len(actives))
                rec.most_in_flight = max(rec.most_in_flight, sum(in_flight))
                return inner.submit(actives, hints)

            def result(self, handle):
                in_flight.pop(0)
                return inner.result(handle)

            pieces = inner.pieces

            def active_sets(self, points):
                return inner.active_sets(points)

            def sharing(self, common, ahead=False):
                return inner.sharing(common, ahead)

            def map(self, fn, common, items):
                return inner.map(fn, common, items)

            def map_on_subproblems(self, fn, common, items):
                return inner.map_on_subproblems(fn, common, items)

            def map_beside(self, fn, common, items, steps):
                return inner.map_beside(fn, common, items, steps)

            def close(self) -> None:
                pass

        return Evaluator()


@pytest.mark.parametrize(("size", "depth"), [(1, 1), (7, 3)])
def test_frontier_in_bounded_chunks_gives_the_same_partition(serial, size, depth):
    """However the frontier is cut and however many chunks are in flight, the partition is the
    one of the default chunks, bit for bit; no chunk exceeds its size and no more than
    ``size * depth`` candidates are out at once (the bound on the memory of a step)."""
    rec = _Recording(size, depth)
    part = solve(_problem(), progress=False, cluster=rec)
    assert part.content_hash() == serial.content_hash()
    assert rec.largest == size
    assert 1 < rec.most_in_flight <= size * depth or size * depth == 1


def test_witnesses_in_pieces_give_the_same_partition(serial, monkeypatch):
    """The coverage checks' searches and QPs in pieces of 3 witnesses, their sets queued in
    blocks of 8: the partition of the default pieces."""
    from tiltgen.explicit.solver import coverage

    monkeypatch.setattr(coverage, "_SEARCH_PIECE", 3)
    monkeypatch.setattr(coverage, "_PROBE_BLOCK", 8)
    rec = _InPieces(1)
    part = solve(_problem(), progress=False, cluster=rec)
    solving = [n for fn, sizes in rec.calls if fn == "_solve_uncovered" for n in sizes]
    searching = [n for fn, sizes in rec.calls if fn == "_covered_piece" for n in sizes]
    assert max(solving) == 3 and len(solving) > 1 and searching
    assert part.content_hash() == serial.content_hash()


def _assert_only_the_problem_held(cluster, evaluator) -> None:
    """The items and tasks of the maps released (cancelling is asynchronous): the cluster holds
    only the evaluator's problem."""
    problem = {future.key for future in evaluator.problem}
    for _ in range(100):
        if set(cluster.client.who_has()) == problem:
            break
        time.sleep(0.05)
    assert set(cluster.client.who_has()) == problem


@pytest.fixture
def deal_every_map(monkeypatch):
    """The adjacency's pairs, the QPs at points, the coverage checks' witnesses and the laws
    dealt out however few there are, the facets' rows sent ahead."""
    from tiltgen.explicit.solver import adjacency, coverage, distributed, exploration

    monkeypatch.setattr(adjacency, "_SPLIT_PAIRS", 1)
    monkeypatch.setattr(adjacency, "_AHEAD_ROWS", 1)
    monkeypatch.setattr(distributed, "_SPLIT_POINTS", 1)
    monkeypatch.setattr(coverage, "_SEARCH_PIECE", 64)
    monkeypatch.setattr(exploration, "_LAW_REGIONS", 5)


def _ldp() -> LDPForm:
    from tiltgen.explicit.solver.ldp import to_ldp

    return to_ldp(_problem(), Tolerances().ldp)


@pytest.mark.parametrize("owner_evaluates", [False, None])
def test_dask_local_cluster_gives_the_serial_partition(
    serial, owner_evaluates, monkeypatch, deal_every_map
):
    """Two evaluators on a LocalCluster (two workers, or the owner and one worker), chunks
    given to whichever is free, the adjacency's pairs and the coverage checks' QPs at points
    split between them, the laws in pieces: the same regions in the same order."""
    from tiltgen.explicit.solver import distributed
    from tiltgen.explicit.solver.distributed import DaskCluster, DaskEvaluator

    sent = []
    send = DaskEvaluator._send

    def recording_send(self, task, item, worker):
        sent.append(task[1 if task[0] is distributed._call else 0].__name__)
        return send(self, task, item, worker)

    monkeypatch.setattr(DaskEvaluator, "_send", recording_send)
    ahead = []
    send_common = distributed._SentOnce._send

    def recording_send_common(self):
        ahead.append(threading.current_thread() is not threading.main_thread())
        return send_common(self)

    monkeypatch.setattr(distributed._SentOnce, "_send", recording_send_common)
    settings = _dask_settings()
    with DaskCluster(jobs=2, owner_evaluates=owner_evaluates) as cluster:
        # By default the owner is one of the two evaluators: one worker process.
        assert cluster.threads == (2 if owner_evaluates is False else 1)
        evaluator = cluster.evaluator(_ldp(), Tolerances())
        assert evaluator.pieces == 2 * distributed._PIECES_PER_THREAD
        evaluator.close()
        part = solve(_problem(), progress=False, cluster=cluster)
        # Messages sent are not kept for debugging (they held the chunks' data), and workers
        # do not trim their heap at every free.
        assert len(cluster.client.scheduler_comm.recent_message_log) == 0
        assert cluster.client.direct_to_workers  # data not copied through the scheduler
        trim = cluster.client.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_")
        assert set(trim.values()) == {None}
    assert _dask_settings() == settings
    assert part.content_hash() == serial.content_hash()
    assert part.meta["ldp_solves"] == serial.meta["ldp_solves"]
    maps = {"_adjacent_pairs", "_covered_piece", "_region_laws"}
    assert maps | {"_active_sets", "_call_on_subproblems"} <= set(sent)
    assert any(ahead) and not all(ahead)  # the adjacency's rows sent ahead, the others not


def test_synth_on_a_running_scheduler_gives_the_serial_partition(serial, tmp_path, deal_every_map):
    """``tiltgen synth --scheduler ADDRESS`` on a cluster started elsewhere (its own scheduler
    and worker processes; the owner only hands out work): the serial partition, and the
    cluster still up afterwards (synth closes its client, not the user's cluster)."""
    from distributed import Client, LocalCluster

    from tiltgen.explicit.partition import load_partition

    path, out = tmp_path / "p.npz", tmp_path / "out"
    save_mpqp(_problem(), path)
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster:
        args = ["synth", "--mpqp", str(path), "--out", str(out)]
        result = CliRunner().invoke(main, [*args, "--scheduler", cluster.scheduler_address])
        assert result.exit_code == 0, result.output
        with Client(cluster.scheduler_address) as client:
            assert len(client.scheduler_info()["workers"]) == 2
    part = load_partition(out / "partition.npz")
    assert part.content_hash() == serial.content_hash()


def _chunk_or_error(fail: bool) -> str:
    if fail:
        raise ValueError("no such chunk")
    return "outcomes"


def test_a_workers_chunk_comes_to_the_owner_before_it_asks():
    """A chunk's outcomes are fetched as soon as the worker is done (while the owner is busy
    with its own chunk), and a worker's error is raised where the owner asks for them."""
    from tiltgen.explicit.solver.distributed import DaskCluster, _Fetched

    with DaskCluster(jobs=1) as cluster:
        handles = [_Fetched(cluster.client.submit(_chunk_or_error, f, pure=False)) for f in (0, 1)]
        deadline = time.monotonic() + 60.0
        while not all(h.done() for h in handles) and time.monotonic() < deadline:
            time.sleep(0.01)  # nothing asks for the outcomes meanwhile
        assert all(h.done() for h in handles)
        assert handles[0].result() == "outcomes"
        with pytest.raises(ValueError, match="no such chunk"):
            handles[1].result()


def test_an_evaluator_closed_beside_another_of_the_same_problem_leaves_it_working():
    """Two solves of one problem on one cluster (a warm-up, repeated runs, a shared scheduler):
    closing the first evaluator must not cancel what the second sent to the workers, though the
    problem is the same (content-addressed keys would be shared and cancelled with the first:
    'lost dependencies', seen in 2 of 6 runs of a warm-up then the default problem)."""
    from tiltgen.explicit.solver.distributed import DaskCluster

    ldp = _ldp()
    with DaskCluster(jobs=2, owner_evaluates=False) as cluster:
        first = cluster.evaluator(ldp, Tolerances())
        second = cluster.evaluator(ldp, Tolerances())
        first.close()
        handle = second.submit([()], [np.zeros(ldp.nf)])
        assert len(second.result(handle).outcomes) == 1
        for _ in range(5):  # each context sends and then cancels the same common arguments
            with second.sharing((np.arange(3.0),)) as common:
                out = second.map(np.add, common, [(1.0,), (2.0,)])
            assert out[1].tolist() == [2.0, 3.0, 4.0]
        second.close()


def test_items_dealt_to_workers_go_straight_to_them():
    """Large items (the adjacency's pairs and hint points: 100 MB pieces on the M = 2 tiltrotor)
    are sent to their workers, not inside the task graph through the scheduler (which warns)."""
    import warnings

    from tiltgen.explicit.solver.distributed import DaskCluster

    big = np.ones(3_000_000)  # 24 MB, above Dask's 10 MB warning threshold
    with DaskCluster(jobs=2, owner_evaluates=False) as cluster:
        evaluator = cluster.evaluator(_ldp(), Tolerances())
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with evaluator.sharing((1.0,)) as one:
                out = evaluator.map(np.add, one, [(big,), (2 * big,)])
        evaluator.close()
    assert [float(x[-1]) for x in out] == [2.0, 3.0]
    assert not [w for w in caught if "large graph" in str(w.message)]


def _piece_and_process(slow_pid: int, k: int) -> tuple[int, int]:
    time.sleep(0.1 if os.getpid() == slow_pid else 0.02)
    return k, os.getpid()


def test_map_deals_items_to_whichever_of_the_worker_and_the_owner_is_free():
    """The items of a map go to the worker from the front and to the owner from the back as
    each finishes one: where the worker's take five times as long, the owner takes most; the
    results come in the items' order, and the items are released."""
    from tiltgen.explicit.solver.distributed import DaskCluster

    with DaskCluster(jobs=2) as cluster:
        evaluator = cluster.evaluator(_ldp(), Tolerances())
        worker_pid = next(iter(cluster.client.run(os.getpid).values()))
        with evaluator.sharing((worker_pid,)) as common:
            out = evaluator.map(_piece_and_process, common, [(k,) for k in range(24)])
        _assert_only_the_problem_held(cluster, evaluator)
        evaluator.close()
    assert [k for k, _ in out] == list(range(24))
    by_worker = [pid == worker_pid for _, pid in out]
    assert by_worker[0] and not by_worker[-1]  # the worker from the front, the owner the back
    assert sum(by_worker) <= 8 and by_worker == sorted(by_worker, reverse=True)


def test_map_beside_keeps_the_worker_fed_through_the_owners_steps():
    """``map_beside``: the owner's own steps run in the owner while the worker takes items from
    the front, topped up between the steps (more than it holds at once); the owner then takes
    the last ones; the results in order, the steps' return value; no items, the steps all the
    same (serially too)."""
    from tiltgen.explicit.solver.distributed import _ITEMS_IN_FLIGHT, DaskCluster

    def steps() -> Generator[None, None, tuple[int, float]]:
        for _ in range(10):
            time.sleep(0.1)
            yield
        return os.getpid(), time.time()

    with DaskCluster(jobs=2) as cluster:
        evaluator = cluster.evaluator(_ldp(), Tolerances())
        worker_pid = next(iter(cluster.client.run(os.getpid).values()))
        with evaluator.sharing((0.05,)) as common:
            out, (pid, done) = evaluator.map_beside(
                _piece_at, common, [(k,) for k in range(40)], steps()
            )
            assert evaluator.map_beside(_piece_at, common, [], steps())[0] == []
        _assert_only_the_problem_held(cluster, evaluator)
        evaluator.close()
    assert pid == os.getpid()
    assert [k for k, _, _ in out] == list(range(40))
    by_worker = [p == worker_pid for _, p, _ in out]
    assert by_worker[0] and not by_worker[-1] and by_worker == sorted(by_worker, reverse=True)
    during = sum(p == worker_pid and t < done for _, p, t in out)
    assert during > 2 * _ITEMS_IN_FLIGHT  # fed between the steps, not only before them
    assert done < out[-1][2]  # the owner's items after its steps
    serial = SerialEvaluator(_ldp(), Tolerances())
    with serial.sharing((0.0,)) as common:
        assert serial.map_beside(_piece_at, common, [(0,), (1,)], steps())[1][0] == os.getpid()


def test_map_keeps_the_worker_fed_while_the_owner_runs_a_dear_item():
    """The workers are topped up while the owner runs an item of its own: with the owner's
    items twelve times the worker's, the worker finishes more items during the owner's first
    than it holds at once; the results in order."""
    from tiltgen.explicit.solver.distributed import _ITEMS_IN_FLIGHT, DaskCluster

    with DaskCluster(jobs=2) as cluster:
        evaluator = cluster.evaluator(_ldp(), Tolerances())
        worker_pid = next(iter(cluster.client.run(os.getpid).values()))
        with evaluator.sharing((os.getpid(),)) as common:
            out = evaluator.map(_dear_here, common, [(k,) for k in range(40)])
        _assert_only_the_problem_held(cluster, evaluator)
        evaluator.close()
    assert [k for k, _, _ in out] == list(range(40))
    first_here = min(t for _, p, t in out if p == os.getpid())
    during = sum(p == worker_pid and t < first_here for _, p, t in out)
    assert during > 2 * _ITEMS_IN_FLIGHT


def _dear_here(owner_pid: int, k: int) -> tuple[int, int, float]:
    return _piece_at(0.6 if os.getpid() == owner_pid else 0.05, k)


def _piece_at(seconds: float, k: int) -> tuple[int, int, float]:
    time.sleep(seconds)
    return k, os.getpid(), time.time()


@pytest.mark.parametrize("n_points", [3, 9000])
def test_qps_at_points_dealt_out_give_the_serial_answers(n_points, monkeypatch):
    """The QPs at points dealt out to the worker and the owner (or, for few, solved here) give
    the serial answers."""
    from tiltgen.explicit.solver import distributed
    from tiltgen.explicit.solver.distributed import DaskCluster

    monkeypatch.setattr(distributed, "_SPLIT_POINTS", 256)  # 9000 points: 32 pieces
    ldp = _ldp()
    points = np.random.default_rng(3).uniform(-1.0, 1.0, size=(n_points, ldp.nf))
    expected = SerialEvaluator(ldp, Tolerances()).active_sets(points)
    sent, here = [], []
    with DaskCluster(jobs=2) as cluster:
        evaluator = cluster.evaluator(ldp, Tolerances())
        owners, sends = evaluator.local.active_set_at, evaluator._send
        evaluator.local.active_set_at = lambda t: here.append(1) or owners(t)
        evaluator._send = lambda *args: sent.append(1) or sends(*args)
        got = evaluator.active_sets(points)
        evaluator.close()
    assert got == expected
    assert (len(sent) > 2, len(here) > 0) == ((True, True) if n_points > 256 else (False, True))


def _fails_at(bad: int, k: int) -> int:
    if k == bad:
        raise ValueError(f"no piece {k}")
    return k


@pytest.mark.parametrize(("owner_evaluates", "bad"), [(False, 3), (None, 5)])
def test_a_failing_piece_is_raised_by_the_map_and_releases_the_rest(owner_evaluates, bad):
    """A piece that fails on a worker (its result fetched in Dask's callback thread), or in the
    owner (which takes the last piece first), raises in the owner's map, and the other pieces
    and their items are released."""
    from tiltgen.explicit.solver.distributed import DaskCluster

    with DaskCluster(jobs=2, owner_evaluates=owner_evaluates) as cluster:
        evaluator = cluster.evaluator(_ldp(), Tolerances())
        with evaluator.sharing((-1,)) as none:
            assert evaluator.map(_fails_at, none, [(k,) for k in range(6)]) == list(range(6))
        with pytest.raises(ValueError, match=f"no piece {bad}"), evaluator.sharing((bad,)) as one:
            evaluator.map(_fails_at, one, [(k,) for k in range(6)])
        _assert_only_the_problem_held(cluster, evaluator)
        evaluator.close()


class _InPieces:
    """A cluster evaluating in this process whose maps come in ``pieces`` parts (the adjacency's
    pairs; ``calls``: the function of each map and the sizes of its items' second arrays)."""

    def __init__(self, pieces: int) -> None:
        self.pieces, self.calls = pieces, []

    def evaluator(self, ldp: LDPForm, tol: Tolerances):
        rec = self

        class Evaluator(SerialEvaluator):
            pieces = rec.pieces

            def map(self, fn, common, items):
                rec.calls.append((fn.__name__, [np.size(item[1]) for item in items]))
                return super().map(fn, common, items)

            def map_on_subproblems(self, fn, common, items):
                rec.calls.append((fn.__name__, [np.size(item[1]) for item in items]))
                return super().map_on_subproblems(fn, common, items)

        return Evaluator(ldp, tol)


def test_adjacency_in_pieces_gives_the_same_partition(serial, monkeypatch):
    """The adjacency's candidate pairs dealt out in three parts: the same adjacency."""
    from tiltgen.explicit.solver import adjacency

    monkeypatch.setattr(adjacency, "_SPLIT_PAIRS", 1)
    rec = _InPieces(3)
    part = solve(_problem(), progress=False, cluster=rec)
    assert [len(sizes) for fn, sizes in rec.calls if fn == "_adjacent_pairs"] == [3]
    assert part.content_hash() == serial.content_hash()
    np.testing.assert_array_equal(part.adjacency, serial.adjacency)


def test_stop_and_resume_gives_the_uninterrupted_partition(serial, tmp_path):
    """Stopped by the region limit, then by a time limit after every chunk (through the
    coverage loop's exploration too), and resumed each time: the uninterrupted partition."""
    checkpoint = tmp_path / "checkpoint.npz"
    with pytest.raises(SolveStopped, match="--max-regions 50"):
        solve(_problem(), control=RunControl(max_regions=50, checkpoint=checkpoint,
                                             progress=False))  # fmt: skip
    assert checkpoint.exists()
    stops = 0
    while True:
        control = RunControl(time_limit=1e-9, checkpoint=checkpoint, resume=True, progress=False)
        try:
            part = solve(_problem(), control=control)
            break
        except SolveStopped:
            stops += 1
    assert stops > 5
    assert part.content_hash() == serial.content_hash()
    assert part.meta["resumed"]


def test_a_checkpoint_keeps_the_constraint_across_each_facet(tmp_path, monkeypatch):
    """The regions read back from a checkpoint know per facet the constraint exchanged across
    it, as the stopped exploration did (the coverage checks' walk follows them)."""
    from tiltgen.explicit.solver import exploration

    saved, loaded = [], []
    save, load = exploration.save_checkpoint, exploration.load_checkpoint

    def saving(path, ex, cover):
        saved[:] = [r.toggle.copy() for r in ex.store.regions]
        save(path, ex, cover)

    def loading(path, ex):
        state = load(path, ex)
        loaded[:] = [r.toggle for r in ex.store.regions]
        return state

    monkeypatch.setattr(exploration, "save_checkpoint", saving)
    monkeypatch.setattr(exploration, "load_checkpoint", loading)
    checkpoint = tmp_path / "checkpoint.npz"
    with pytest.raises(SolveStopped):
        solve(_problem(), control=RunControl(max_regions=50, checkpoint=checkpoint,
                                             progress=False))  # fmt: skip
    solve(_problem(), control=RunControl(checkpoint=checkpoint, resume=True, progress=False))
    assert len(saved) == len(loaded) >= 20 and any((t >= 0).any() for t in saved)
    for before, after in zip(saved, loaded, strict=True):
        assert after.dtype == before.dtype
        np.testing.assert_array_equal(after, before)


def test_resume_refuses_a_checkpoint_of_an_earlier_format(tmp_path):
    """A checkpoint written by an earlier release (format 2: no constraint per facet row) is
    refused with one line naming the format, not half read."""
    from tiltgen.artifacts import save_npz
    from tiltgen.explicit.mpqp import MPQPError

    checkpoint = tmp_path / "checkpoint.npz"
    with pytest.raises(SolveStopped):
        solve(_problem(), control=RunControl(max_regions=20, checkpoint=checkpoint,
                                             progress=False))  # fmt: skip
    arrays, meta = load_npz(checkpoint, None, "a checkpoint", Exception)
    del arrays["region_toggle"]
    save_npz(checkpoint, arrays, {**meta, "format": "tiltgen-checkpoint/2"})
    resume = RunControl(checkpoint=checkpoint, resume=True, progress=False)
    with pytest.raises(
        MPQPError, match=r"not a checkpoint of this version \(tiltgen-checkpoint/3\)"
    ):
        solve(_problem(), control=resume)


class _StopAfterCoverageRound(RunControl):
    """Stops at the first time check outside the exploration's chunks: after a coverage round."""

    in_chunk = False

    def after_chunk(self, regions, frontier, save):
        self.in_chunk = True
        try:
            super().after_chunk(regions, frontier, save)
        finally:
            self.in_chunk = False

    def check_time(self, regions, save):
        if not self.in_chunk:
            self.stop("after a coverage round", regions, save)


def test_time_limit_stops_after_a_coverage_round_and_resumes(tmp_path):
    """The time limit is also checked after each coverage round (a large problem's coverage
    checks took minutes between two chunks); resumed from there: the uninterrupted partition.
    The primal degenerate example's witnesses queue new sets in a coverage round."""
    uninterrupted = solve(examples.primal_degenerate(), progress=False)
    checkpoint = tmp_path / "checkpoint.npz"
    control = _StopAfterCoverageRound(checkpoint=checkpoint, progress=False)
    with pytest.raises(SolveStopped, match="after a coverage round"):
        solve(examples.primal_degenerate(), control=control)
    assert load_npz(checkpoint, None, "a checkpoint", Exception)[1]["cover"] is not None
    resume = RunControl(checkpoint=checkpoint, resume=True, progress=False)
    part = solve(examples.primal_degenerate(), control=resume)
    assert part.content_hash() == uninterrupted.content_hash()
    assert part.meta["resumed"]


def test_resume_refuses_another_problem(tmp_path):
    checkpoint = tmp_path / "checkpoint.npz"
    with pytest.raises(SolveStopped):
        solve(_problem(), control=RunControl(max_regions=20, checkpoint=checkpoint,
                                             progress=False))  # fmt: skip
    other = examples.random_system(4, 2, 3, seed=3, unstable=True)
    with pytest.raises(Exception, match="another mp-QP or settings"):
        solve(other, control=RunControl(checkpoint=checkpoint, resume=True, progress=False))


def test_progress_lines_off_a_terminal():
    """Off a terminal, one line per interval (here every chunk), one as each phase without
    chunks begins (the coverage checks, the laws and adjacency: a long one must not look like
    a stall), and the exploration's last count."""
    stream = io.StringIO()
    part = solve(_problem(), control=RunControl(progress_seconds=0.0, stream=stream))
    lines = stream.getvalue().splitlines()
    assert len(lines) > 3
    assert all(line.startswith("synth: ") and "MB peak" in line for line in lines)
    phases = [line for line in lines if "frontier" not in line]
    assert phases[0].startswith("synth: coverage checks (repair round 0): ")
    assert phases[-1].startswith(f"synth: laws and exact adjacency; {part.n_regions} regions,")
    assert lines[-2].startswith(f"synth: {part.n_regions} regions, frontier 0,")


def test_synth_stopped_by_a_limit_leaves_only_the_checkpoint(tmp_path):
    """Exit 3, no partition (an earlier run's is removed, not left beside the checkpoint), the
    progress line on stderr (not a terminal); --resume writes the uninterrupted partition."""
    path, out = tmp_path / "p.npz", tmp_path / "out"
    save_mpqp(_problem(), path)
    runner = CliRunner()
    assert runner.invoke(main, ["synth", "--mpqp", str(path), "--out", str(out)]).exit_code == 0
    first = np.load(out / "partition.npz")["b"]
    stopped = runner.invoke(
        main, ["synth", "--mpqp", str(path), "--out", str(out), "--max-regions", "40"]
    )
    assert stopped.exit_code == 3, stopped.output
    assert "stopped: --max-regions 40" in stopped.stderr
    assert "synth: " in stopped.stderr and "frontier" in stopped.stderr
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.npz"]
    resumed = runner.invoke(main, ["synth", "--mpqp", str(path), "--out", str(out), "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert sorted(p.name for p in out.iterdir()) == ["mpqp.npz", "partition.npz"]
    assert np.array_equal(np.load(out / "partition.npz")["b"], first)


def _resident_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="glibc's malloc_trim",
)
def test_freed_small_blocks_go_back_to_the_system():
    """Small blocks freed between survivors stay resident until :func:`return_freed_memory`
    (what the explorer's release relies on before the exact adjacency)."""
    blocks = [np.ones(512) for _ in range(60_000)]  # 4 kB each, from malloc's heap
    survivors = blocks[::50]
    del blocks
    before = _resident_bytes()
    return_freed_memory()
    assert before - _resident_bytes() > 100e6  # of the 240 MB freed
    assert all(s.sum() == 512 for s in survivors)


def test_a_solve_collects_garbage_less_often_and_restores_the_thresholds(monkeypatch):
    """Within a solve the youngest generation is collected after many more allocations than
    Python's default; the thresholds are restored afterwards, also when the solve fails."""
    import gc

    from tiltgen.explicit.mpqp import MPQPError
    from tiltgen.explicit.solver import exploration

    seen = []
    run = exploration.Explorer.run

    def recording_run(self):
        seen.append(gc.get_threshold())
        return run(self)

    monkeypatch.setattr(exploration.Explorer, "run", recording_run)
    before = gc.get_threshold()
    solve(examples.double_integrator(), progress=False)
    assert seen and seen[0][0] >= 50 * before[0] and seen[0][1:] == before[1:]
    assert gc.get_threshold() == before
    with pytest.raises(MPQPError):
        solve(examples.infeasible_everywhere(), progress=False)
    assert gc.get_threshold() == before


def test_dask_cluster_that_does_not_come_up_restores_the_configuration():
    """No scheduler at the address: the error, and Dask's settings as they were."""
    import dask

    from tiltgen.explicit.solver.distributed import DaskCluster

    settings = _dask_settings()
    with dask.config.set({"distributed.comm.timeouts.connect": "0.5s"}):
        with pytest.raises(OSError):
            DaskCluster(address="tcp://127.0.0.1:9")
    assert _dask_settings() == settings


def _dask_settings() -> tuple:
    """Dask's settings that DaskCluster changes while it is open (distributed imported first:
    it registers the defaults)."""
    import dask
    import distributed  # noqa: F401

    return (
        dask.config.get("distributed.admin.low-level-log-length"),
        dask.config.get("distributed.nanny.pre-spawn-environ"),
    )
