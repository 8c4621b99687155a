"""Writing and reading artifacts: atomically (a file through a temporary beside it, a set of files
through a staging directory beside theirs), so a failed run never leaves a half-written file or
a mixed set behind; with content hashes to trace them back; and read back with one-line errors
for anything unusable."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import zipfile
import zlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from tiltgen.errors import InputError

# What reading a damaged or foreign npz file can raise (numpy does not wrap them).
_READ_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)


class ArtifactError(InputError):
    """An artifact cannot be written where asked, or read as what it should be."""


def check_writable(path: str | Path, directory: bool) -> None:
    """Raise ArtifactError unless ``path`` (a directory if ``directory``, else a file) could be
    written: checked before a long computation, so that it does not end in a failed write."""
    path = Path(path)
    if path.exists() and path.is_dir() != directory:
        kind = "is not a directory" if directory else "is a directory"
        raise ArtifactError(f"{path}: cannot write there ({path} {kind})")
    ancestor = path.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ArtifactError(f"{path}: cannot write there ({ancestor} is not a directory)")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ArtifactError(f"{path}: cannot write there ({ancestor} is not writable)")


def _writable_dir(directory: Path) -> None:
    """Create ``directory`` (and its parents), or raise ArtifactError saying why not."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ArtifactError(f"{directory}: cannot create the directory ({_reason(exc)})") from None


def _reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[BinaryIO]:
    """Open a temporary file beside ``path``; rename it onto ``path`` only if the block succeeds."""
    path = Path(path)
    _writable_dir(path.parent)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise ArtifactError(f"{path}: cannot write ({_reason(exc)})") from None
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would make the artifact private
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


@contextlib.contextmanager
def atomic_directory(target: str | Path, owned: Callable[[str], bool]) -> Iterator[Path]:
    """A staging directory beside ``target`` for a set of files that must appear together.

    ``owned(name)`` says which names belong to the set. If the block succeeds, the staging
    directory becomes ``target``; files of ``target`` that are not owned are carried over, owned
    ones the block did not write again are removed (a stale member beside a new set would be a
    mixture too). Readers see the old set or the new one, never a mixture (between the two
    renames ``target`` is briefly absent). If the block fails, ``target`` is left as it was.
    """
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise ArtifactError(f"{target}: exists and is not a directory")
    _writable_dir(target.parent)
    try:
        stage = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".new"))
    except OSError as exc:
        raise ArtifactError(f"{target}: cannot write ({_reason(exc)})") from None
    try:
        yield stage
        stage.chmod(0o777 & ~_umask())  # mkdtemp's 0700 would make the output private
        if target.exists():
            old = Path(
                tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".old")
            )
            os.replace(target, old / target.name)
            os.replace(stage, target)
            for item in (old / target.name).iterdir():
                if not owned(item.name) and not (target / item.name).exists():
                    os.replace(item, target / item.name)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(stage, target)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def save_png(fig: Any, path: str | Path, dpi: int = 150) -> Path:
    """Write a matplotlib figure atomically as a PNG at ``path``."""
    path = Path(path)
    with atomic_open(path) as fh:
        fig.savefig(fh, format="png", dpi=dpi)
    return path


def save_npz(path: str | Path, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
    """Write ``arrays`` plus ``meta`` (stored as a JSON string array named ``meta``) atomically."""
    payload = {k: np.asarray(v) for k, v in arrays.items()}
    payload["meta"] = np.array(json.dumps(dict(meta), sort_keys=True))
    with atomic_open(path) as fh:
        np.savez(fh, **payload)


def load_npz(
    path: Path, names: tuple[str, ...] | None, kind: str, error: type[Exception]
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays ``names`` (None: all but ``meta``) and the meta of an npz artifact; ``error``
    (one line) if the file is missing, damaged (truncated, bad CRC), not an npz archive, lacks
    an array, or its meta is not a JSON object."""
    try:
        npz = np.load(path, allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise error(f"{path}: not {kind} file (a single .npy array, not an npz archive)")
        with npz:
            if names is None:
                names = tuple(name for name in npz.files if name != "meta")
            missing = [name for name in names if name not in npz]
            if missing:
                raise error(f"{path}: not {kind} file, missing arrays {', '.join(missing)}")
            return {name: npz[name] for name in names}, load_meta(npz, path, error)
    except _READ_ERRORS as exc:
        if isinstance(exc, error):
            raise
        detail = _reason(exc) if isinstance(exc, OSError) else str(exc) or type(exc).__name__
        raise error(f"{path}: cannot read {kind} file ({detail})") from None


def load_meta(
    npz: Mapping[str, np.ndarray], path: Path | str = "", error: type[Exception] = ArtifactError
) -> dict[str, Any]:
    """The ``meta`` JSON object of an opened npz file, {} if it has none; ``error`` if it is not
    a JSON object."""
    if "meta" not in npz:
        return {}
    try:
        meta = json.loads(str(npz["meta"]))
    except json.JSONDecodeError as exc:
        raise error(f"{path}: meta is not JSON ({exc.msg})") from None
    if not isinstance(meta, dict):
        raise error(f"{path}: meta is a JSON {type(meta).__name__}, not an object")
    return meta


def hash_arrays(*arrays: np.ndarray) -> str:
    """SHA-256 (first 16 hex digits) of the arrays' shapes and float64 bytes."""
    digest = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a, dtype=np.float64)
        digest.update(str(a.shape).encode())
        digest.update(a.tobytes())
    return digest.hexdigest()[:16]
