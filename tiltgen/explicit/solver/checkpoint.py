"""The state of an exploration between two chunks, written to and read from an npz file, so that
a stopped or interrupted solve resumes to the partition an uninterrupted one gives.

The file (``OUT/checkpoint.npz`` for ``tiltgen synth``) holds arrays and a JSON ``meta``
(format ``tiltgen-checkpoint/3``): the mp-QP's hash and the solver settings it belongs to, the
counters, and the coverage loop's scalars (repair rounds, the random generator's state). Ragged
lists are stored flat with offsets, as in the partition: the regions (active sets in LDP rows,
facet rows ``[A | -b]`` in the normalised parameters and per row the constraint exchanged
across it and the point its witness was taken from, box facets, central points), the queue
(chunks that were in flight first, then the queue; active sets, hints, the LICQ expansion
flag), the sets already queued (bit masks, one row of bytes each), the witnesses (source region,
facet, the set searched, solved and covered flags; those found infeasible apart), and the
coverage samples still open and the cuts.
"""

from __future__ import annotations

from itertools import pairwise
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from tiltgen.artifacts import load_npz, save_npz
from tiltgen.explicit.mpqp import MPQPError
from tiltgen.explicit.solver.coverage import Probe
from tiltgen.explicit.solver.cuts import Cuts
from tiltgen.explicit.solver.evaluation import Queued
from tiltgen.explicit.solver.region_store import Region

if TYPE_CHECKING:
    from tiltgen.explicit.solver.exploration import Explorer

FORMAT = "tiltgen-checkpoint/3"
CHECKPOINT_FILE = "checkpoint.npz"  # its name in a synth output
_CUTS = tuple(f"cuts_{name}" for name in Cuts._fields)


class CoverState(NamedTuple):
    """The coverage loop's state: repair rounds taken, samples still open, the generator's
    state, the infeasible witnesses already made into cuts and the cuts."""

    rounds: int
    open_samples: np.ndarray
    rng: dict[str, Any]
    n_cut_probes: int
    cuts: Cuts


class CheckpointState(NamedTuple):
    """What a resumed solve continues from beyond the explorer (restored in place): the
    coverage loop's state if it had begun."""

    cover: CoverState | None


def save_checkpoint(path: Path | None, ex: Explorer, cover: CoverState | None) -> None:
    """Write the explorer's state (and the coverage loop's, if it began) to ``path``."""
    if path is None:
        return
    regions = ex.store.regions
    queued = [q for chunk, _ in ex.pending for q in chunk] + list(ex.queue)
    nf, m = ex.ldp.nf, ex.ldp.m
    arrays: dict[str, np.ndarray] = {
        **_ragged("region_active", [r.active for r in regions]),
        **_ragged("region_rows", [np.hstack([r.A, -r.b[:, None]]) for r in regions], nf + 1),
        **_ragged("region_box", [r.box for r in regions]),
        "region_toggle": np.concatenate([r.toggle for r in regions] or [np.zeros(0, np.int32)]),
        "region_on": np.vstack([r.on for r in regions]) if regions else np.zeros((0, nf)),
        "region_center": np.array([r.center for r in regions]).reshape(-1, nf),
        **_ragged("queue_active", [q.active for q in queued]),
        "queue_hint": np.array([q.hint for q in queued]).reshape(-1, nf),
        "queue_expand": np.array([q.expand for q in queued], dtype=bool),
        "seen": _masks(ex.seen, m),
        **_probes("probe", ex.probes),
        **_probes("infeasible", ex.infeasible_probes),
    }
    meta: dict[str, Any] = {
        "format": FORMAT,
        **ex.key,
        "status_counts": ex.status_counts,
        "n_ldp": ex.n_ldp,
        "n_lp": ex.n_lp,
        "cover": None,
    }
    if cover is not None:
        meta["cover"] = {
            "rounds": cover.rounds,
            "rng": cover.rng,
            "n_cut_probes": cover.n_cut_probes,
        }
        arrays["open_samples"] = cover.open_samples
        arrays.update(zip(_CUTS, cover.cuts, strict=True))
    save_npz(path, arrays, meta)


def load_checkpoint(path: Path | None, ex: Explorer) -> CheckpointState:
    """Restore the state in ``path`` into the (new) explorer ``ex``; MPQPError if the file is
    missing or damaged or belongs to another mp-QP or other settings."""
    if path is None or not Path(path).exists():
        raise MPQPError(f"{path}: no checkpoint to resume from")
    arrays, meta = load_npz(Path(path), None, "a checkpoint", MPQPError)
    if meta.get("format") != FORMAT:
        raise MPQPError(f"{path}: not a checkpoint of this version ({FORMAT})")
    for key, value in ex.key.items():
        if meta.get(key) != value:
            raise MPQPError(f"{path}: the checkpoint is for another mp-QP or settings ({key})")
    on, toggle = arrays["region_on"], arrays["region_toggle"].astype(np.int32)
    for active, rows, box, center, lo, hi in zip(
        _unragged(arrays, "region_active", tuple), _unragged(arrays, "region_rows", np.asarray),
        _unragged(arrays, "region_box", np.asarray), arrays["region_center"],
        arrays["region_rows_offsets"][:-1].tolist(), arrays["region_rows_offsets"][1:].tolist(),
        strict=True,
    ):  # fmt: skip
        A, b, box = rows[:, :-1].copy(), -rows[:, -1], box.astype(np.int16)
        ex.store.add(Region(active, A, b, toggle[lo:hi].copy(), box, on[lo:hi].copy(), center))
    for active, hint, expand in zip(
        _unragged(arrays, "queue_active", tuple), arrays["queue_hint"], arrays["queue_expand"],
        strict=True,
    ):  # fmt: skip
        ex.queue.append(Queued(active, hint, bool(expand)))
    ex.seen = {int.from_bytes(row.tobytes(), "little") for row in arrays["seen"]}
    ex.probes = _unprobes("probe", arrays)
    ex.infeasible_probes = _unprobes("infeasible", arrays)
    ex.status_counts = dict(meta["status_counts"])
    ex.n_ldp, ex.n_lp = int(meta["n_ldp"]), int(meta["n_lp"])
    cover = meta["cover"]
    if cover is None:
        return CheckpointState(None)
    cuts = Cuts(*(arrays[name] for name in _CUTS))
    state = CoverState(
        cover["rounds"], arrays["open_samples"], cover["rng"], cover["n_cut_probes"], cuts
    )
    return CheckpointState(state)


def _ragged(name: str, items: list, width: int | None = None) -> dict[str, np.ndarray]:
    """``items`` (sequences of ints, or arrays of ``width`` columns) flat with offsets."""
    sizes = [len(x) for x in items]
    offsets = np.zeros(len(items) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(sizes)
    if width is None:
        empty = [np.zeros(0, dtype=np.int64)]
        flat = np.concatenate([np.asarray(x, dtype=np.int64) for x in items] or empty)
    else:
        flat = np.vstack(items) if items else np.zeros((0, width))
    return {name: flat, f"{name}_offsets": offsets}


def _unragged(arrays: dict[str, np.ndarray], name: str, kind: type) -> list:
    """The items of :func:`_ragged`, as tuples of ints or as arrays."""
    flat, offsets = arrays[name], arrays[f"{name}_offsets"].tolist()
    if kind is tuple:
        values = flat.tolist()
        return [tuple(values[lo:hi]) for lo, hi in pairwise(offsets)]
    return [flat[lo:hi] for lo, hi in pairwise(offsets)]


def _masks(seen: set[int], m: int) -> np.ndarray:
    """The bit masks of ``m`` bits as rows of little-endian bytes."""
    width = max(1, (m + 7) // 8)
    data = b"".join(mask.to_bytes(width, "little") for mask in seen)
    return np.frombuffer(data, dtype=np.uint8).reshape(len(seen), width)


def _probes(name: str, probes: list[Probe]) -> dict[str, np.ndarray]:
    """The witnesses' fields as arrays."""
    return {
        f"{name}_source": np.array([p.source for p in probes], dtype=np.int64),
        f"{name}_facet": np.array([p.facet for p in probes], dtype=np.int64),
        f"{name}_solved": np.array([p.solved for p in probes], dtype=bool),
        f"{name}_covered": np.array([p.covered for p in probes], dtype=bool),
        **_ragged(f"{name}_near", [p.near for p in probes]),
    }


def _unprobes(name: str, arrays: dict[str, np.ndarray]) -> list[Probe]:
    """The witnesses of :func:`_probes`."""
    fields = zip(
        arrays[f"{name}_source"].tolist(), _unragged(arrays, f"{name}_near", tuple),
        arrays[f"{name}_facet"].tolist(), arrays[f"{name}_solved"].tolist(),
        arrays[f"{name}_covered"].tolist(), strict=True,
    )  # fmt: skip
    return [Probe(*f) for f in fields]
