"""Long solves a user can manage: limits that stop the exploration with a checkpoint, periodic
checkpoints, and a progress line (regions, frontier, rate, memory) on stderr, as a bar on a
terminal and as a log line every few seconds elsewhere (CI, a cluster's job log).

The owner of the partition calls :meth:`RunControl.after_chunk` between two chunks of candidates:
the state is then consistent (every chunk handed out but not yet taken back is queued again in a
checkpoint, see :mod:`.checkpoint`).
"""

from __future__ import annotations

import ctypes
import gc
import resource
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from tqdm import tqdm

__all__ = ["RunControl", "SolveStopped", "fewer_collections", "return_freed_memory"]

# Allocations between two collections of the youngest generation during a solve (Python's
# default: 700). The exploration's state is millions of small objects (a million witnesses on
# the M = 2 tiltrotor); with the default, 19 full collections took 5.9 s of its exploration
# with two jobs (up to 0.9 s each, the worker idle meanwhile), all collections 7.5 s; with
# 50,000, one full collection and 2.2 s in all.
_YOUNG_COLLECTION = 50_000


class SolveStopped(Exception):
    """The solve was stopped by a limit; the checkpoint (if one was asked for) holds its state."""

    def __init__(self, reason: str, regions: int, checkpoint: Path | None) -> None:
        where = f"; checkpoint {checkpoint} (resume with --resume)" if checkpoint else ""
        super().__init__(f"stopped: {reason} after {regions} regions{where}")
        self.reason, self.regions, self.checkpoint = reason, regions, checkpoint


def peak_memory_bytes() -> int:
    """The peak resident memory of this process (Linux reports kB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


@contextmanager
def fewer_collections() -> Iterator[None]:
    """Python's garbage collector run less often within the context (``_YOUNG_COLLECTION``
    allocations between the collections of the youngest generation, and so fewer full ones),
    its thresholds restored on exit: cycles are freed later, and each collection costs
    little more."""
    thresholds = gc.get_threshold()
    gc.set_threshold(max(_YOUNG_COLLECTION, thresholds[0]), *thresholds[1:])
    try:
        yield
    finally:
        gc.set_threshold(*thresholds)


def return_freed_memory() -> None:
    """Hand the memory freed so far back to the system: glibc keeps the blocks of freed small
    objects for reuse (a large partition's exploration state is millions of them), and the
    exact adjacency's arrays, too large for those blocks, would come on top. Elsewhere than on
    glibc, only a garbage collection."""
    gc.collect()
    if not sys.platform.startswith("linux"):
        return
    try:
        trim = ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):  # not glibc (musl has no malloc_trim)
        return
    trim(0)


@dataclass
class RunControl:
    """Limits, checkpoints and progress of one solve.

    ``max_regions`` and ``time_limit`` (seconds) stop the exploration between chunks (the time
    limit also after each coverage round) with :class:`SolveStopped`, after writing the
    checkpoint. A checkpoint goes to ``checkpoint``
    (None: none) every ``checkpoint_regions`` new regions or ``checkpoint_seconds``, whichever
    comes first. With ``progress``, a bar if ``stream`` (default stderr) is a terminal, else a
    line every ``progress_seconds`` and one at the end. ``resume`` starts from the checkpoint.
    """

    max_regions: int | None = None
    time_limit: float | None = None
    checkpoint: Path | None = None
    checkpoint_regions: int = 5000
    checkpoint_seconds: float = 300.0
    progress: bool = True
    progress_seconds: float = 5.0
    stream: TextIO | None = None
    resume: bool = False
    started: float = field(default_factory=time.perf_counter)
    _bar: tqdm | None = field(default=None, repr=False)
    _last_line: float = field(default=-float("inf"), repr=False)
    _last_checkpoint: tuple[int, float] = field(default=(0, 0.0), repr=False)

    @property
    def out(self) -> TextIO:
        return self.stream or sys.stderr

    def elapsed(self) -> float:
        return time.perf_counter() - self.started

    def begin(self, regions: int) -> None:
        """Start the progress display (``regions`` already found, on a resume)."""
        self._last_checkpoint = (regions, self.elapsed())
        if self.progress and self.out.isatty():
            self._bar = tqdm(desc="regions", unit="reg", initial=regions, leave=False,
                             file=self.out)  # fmt: skip

    def too_many(self, regions: int) -> bool:
        """Whether ``regions`` would exceed ``max_regions``."""
        return self.max_regions is not None and regions > self.max_regions

    def after_chunk(self, regions: int, frontier: int, save: Callable[[], None]) -> None:
        """Between two chunks: the progress, a checkpoint when due (``save`` writes it), and
        the time limit (raises :class:`SolveStopped` after saving)."""
        now = self.elapsed()
        self._show(regions, frontier, now)
        self.check_time(regions, save)
        done, when = self._last_checkpoint
        due = regions - done >= self.checkpoint_regions or now - when >= self.checkpoint_seconds
        if self.checkpoint is not None and due:
            save()
            self._last_checkpoint = (regions, now)

    def check_time(self, regions: int, save: Callable[[], None]) -> None:
        """Stop (see :meth:`stop`) if the time limit has passed: between chunks and after each
        coverage round."""
        if self.time_limit is not None and self.elapsed() > self.time_limit:
            self.stop(f"time limit {self.time_limit:g} s", regions, save)

    def stop(self, reason: str, regions: int, save: Callable[[], None]) -> None:
        """Write the checkpoint (if asked for) and raise :class:`SolveStopped`."""
        if self.checkpoint is not None:
            save()
        self.close()
        raise SolveStopped(reason, regions, self.checkpoint)

    def phase(self, text: str, regions: int) -> None:
        """Say that a phase without chunks begins (the coverage checks, the adjacency), so that
        a long one does not look like a stall: a line (or the bar's description)."""
        if not self.progress:
            return
        if self._bar is not None:
            self._bar.set_description(text, refresh=True)
            return
        now = self.elapsed()
        self._last_line = now
        mb = peak_memory_bytes() / 1e6
        self.out.write(f"synth: {text}; {regions} regions, {mb:.0f} MB peak, {now:.0f} s\n")
        self.out.flush()

    def end(self, regions: int, frontier: int) -> None:
        """The last progress line."""
        self._last_line = -float("inf")
        self._show(regions, frontier, self.elapsed())
        self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def _show(self, regions: int, frontier: int, now: float) -> None:
        if not self.progress:
            return
        if self._bar is not None:
            self._bar.update(regions - self._bar.n)
            self._bar.set_postfix(frontier=frontier, refresh=False)
        elif now - self._last_line >= self.progress_seconds:
            self._last_line = now
            self.out.write(progress_line(regions, frontier, now) + "\n")
            self.out.flush()


def progress_line(regions: int, frontier: int, seconds: float) -> str:
    """``synth: R regions, frontier F, X regions/s, M MB peak, S s``."""
    rate = regions / seconds if seconds > 0 else 0.0
    mb = peak_memory_bytes() / 1e6
    return (
        f"synth: {regions} regions, frontier {frontier}, {rate:.0f} regions/s, "
        f"{mb:.0f} MB peak, {seconds:.0f} s"
    )
