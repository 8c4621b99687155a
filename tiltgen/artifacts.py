"""Writing artifacts: atomically (temporary file in the same folder, then rename), so a failed
run never leaves a half-written file behind, and with a content hash to trace them back."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[BinaryIO]:
    """Open a temporary file beside ``path``; rename it onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make the artifact private
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def save_npz(path: str | Path, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
    """Write ``arrays`` plus ``meta`` (stored as a JSON string array named ``meta``) atomically."""
    payload = {k: np.asarray(v) for k, v in arrays.items()}
    payload["meta"] = np.array(json.dumps(dict(meta), sort_keys=True))
    with atomic_open(path) as fh:
        np.savez(fh, **payload)


def load_npz(
    path: Path, names: tuple[str, ...], kind: str, error: type[Exception]
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays ``names`` and the meta of an npz artifact; ``error`` (one line) if unusable."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [name for name in names if name not in npz]
            if missing:
                raise error(f"{path}: not {kind} file, missing arrays {', '.join(missing)}")
            return {name: npz[name] for name in names}, load_meta(npz)
    except (OSError, ValueError) as exc:
        if isinstance(exc, error):
            raise
        raise error(f"{path}: cannot read {kind} file: {exc}") from None


def load_meta(npz: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """The ``meta`` JSON of an opened npz file, or {} if it has none."""
    return json.loads(str(npz["meta"])) if "meta" in npz else {}


def hash_arrays(*arrays: np.ndarray) -> str:
    """SHA-256 (first 16 hex digits) of the arrays' shapes and float64 bytes."""
    digest = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a, dtype=np.float64)
        digest.update(str(a.shape).encode())
        digest.update(a.tobytes())
    return digest.hexdigest()[:16]
