"""Compile the C firmware emitted by :func:`tiltgen.firmware.codegen.emit_c` into a Python
extension (cffi, API mode) so the simulator and the tests call the very code that goes to flight.

Builds are cached by content: the module name carries a hash of the sources, the flags and the
interpreter, so a second :func:`build_extension` on unchanged sources just imports the module.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.machinery
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from types import ModuleType
from typing import Any, NamedTuple

import cffi
import numpy as np

from tiltgen.firmware.status import FirmwareStatus, c_enum

__all__ = [
    "CController",
    "Evaluation",
    "FirmwareInfo",
    "build_extension",
    "compile_executable",
    "default_build_dir",
    "read_header",
    "section_sizes",
]

BASE_CFLAGS = ("-std=c99", "-O2")
SANITIZE_FLAGS = ("-fsanitize=address,undefined", "-fno-omit-frame-pointer")


def default_build_dir() -> Path:
    """``$TILTGEN_BUILD_DIR`` if set, else ``tiltgen/cffi`` in the user's cache directory
    (``$XDG_CACHE_HOME``, or ``~/.cache``): build products stay out of the source tree and out
    of an installed package."""
    env = os.environ.get("TILTGEN_BUILD_DIR")
    if env:
        return Path(env)
    cache = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(cache) / "tiltgen" / "cffi"


@dataclasses.dataclass(frozen=True)
class FirmwareInfo:
    """What the generated header declares: sizes, scalar type and the searches present
    (``searches``: a subset of ``("bst", "activeset", "sequential")``, the fast path first)."""

    prefix: str
    nx: int
    nu: int
    n_regions: int
    real: str
    searches: tuple[str, ...]

    @property
    def sources(self) -> tuple[str, ...]:
        """The C sources of the firmware (the example apart)."""
        p = self.prefix
        extra = (
            (f"{p}_sequential.c", f"{p}_sequential_data.c") if "sequential" in self.searches else ()
        )
        return (f"{p}.c", f"{p}_data.c", *extra)


class Evaluation(NamedTuple):
    """What an evaluate function returned: the status, the region (``n_regions``, the header's
    ``NO_REGION``, unless the status is OK and the search knows it) and ``u`` as float64."""

    status: FirmwareStatus
    region: int
    u: np.ndarray


#: Per search: the header macro saying it is present, and its function's name after the prefix.
_SEARCH_MACROS = {"bst": "HAS_BST", "activeset": "HAS_ACTIVE_SET", "sequential": "HAS_SEQUENTIAL"}
_FUNCTIONS = {"bst": "tree", "activeset": "active_set", "sequential": "sequential"}


def read_header(c_dir: str | Path, prefix: str = "empc") -> FirmwareInfo:
    """Parse ``<prefix>.h`` (as emitted) for its dimensions, real type and searches."""
    text = (Path(c_dir) / f"{prefix}.h").read_text()
    P = prefix.upper()

    def macro(name: str) -> int:
        match = re.search(rf"^#define {P}_{name} (\d+)", text, re.MULTILINE)
        if match is None:
            raise ValueError(f"{prefix}.h: no {P}_{name} (not emitted by tiltgen?)")
        return int(match.group(1))

    real = re.search(rf"^typedef (float|double) {prefix}_real;", text, re.MULTILINE)
    if real is None:
        raise ValueError(f"{prefix}.h: no {prefix}_real typedef")
    return FirmwareInfo(
        prefix=prefix,
        nx=macro("NX"),
        nu=macro("NU"),
        n_regions=macro("N_REGIONS"),
        real=real.group(1),
        searches=tuple(s for s, flag in _SEARCH_MACROS.items() if macro(flag)),
    )


def build_extension(
    c_dir: str | Path,
    prefix: str = "empc",
    *,
    openmp: bool = False,
    extra_cflags: tuple[str, ...] = (),
    sanitize: bool = False,
    count_steps: bool = False,
    build_dir: str | Path | None = None,
) -> ModuleType:
    """Compile the firmware sources of ``c_dir`` into an extension module (cached under
    ``build_dir``, default :func:`default_build_dir`) and import it.

    ``sanitize`` adds ``-fsanitize=address,undefined``; such a module only loads into a Python
    started with the ASan runtime preloaded (``LD_PRELOAD=$(gcc -print-file-name=libasan.so)``).
    The module's ``lib`` has the evaluate functions, the status enum and the size macros;
    ``count_steps`` (an active-set search needed) builds with ``-D<PREFIX>_COUNT_STEPS``, which
    adds ``lib.<prefix>_steps``, the steps of the last active-set search.
    """
    c_dir = Path(c_dir).resolve()
    info = read_header(c_dir, prefix)
    sources = [c_dir / name for name in info.sources]
    cflags = [*BASE_CFLAGS, *(("-fopenmp",) if openmp else ()), *extra_cflags]
    cflags += list(SANITIZE_FLAGS) if sanitize else []
    if count_steps:
        if "activeset" not in info.searches:
            raise ValueError("count_steps needs the active-set search")
        cflags.append(f"-D{prefix.upper()}_COUNT_STEPS")
    ldflags = [f for f in cflags if f.startswith(("-fopenmp", "-fsanitize"))]
    digest = hashlib.sha256()
    for path in [c_dir / f"{prefix}.h", c_dir / f"{prefix}_tables.h", *sources]:
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    cdef = _cdef(info, count_steps)
    digest.update(repr((cflags, cdef, sys.version, cffi.__version__)).encode())
    name = f"_{prefix}_{digest.hexdigest()[:16]}"
    out = Path(build_dir) if build_dir is not None else default_build_dir()
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    target = out / f"{name}{suffix}"
    if not target.exists():
        ffi = cffi.FFI()
        ffi.cdef(cdef)
        ffi.set_source(
            name,
            f'#include "{prefix}.h"',
            sources=[str(s) for s in sources],
            include_dirs=[str(c_dir)],
            extra_compile_args=cflags,
            extra_link_args=ldflags,
            libraries=["m"],
        )
        out.mkdir(parents=True, exist_ok=True)
        # Compile in a private directory and rename: concurrent builds never see half a module.
        with tempfile.TemporaryDirectory(dir=out) as work:
            built = Path(ffi.compile(tmpdir=work, verbose=False))
            shutil.move(str(built), target.with_suffix(".tmp"))
            os.replace(target.with_suffix(".tmp"), target)
    spec = importlib.util.spec_from_file_location(name, target)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _cdef(info: FirmwareInfo, count_steps: bool = False) -> str:
    """The declarations cffi needs from ``<prefix>.h`` (pointers instead of sized arrays), the
    status enum from :class:`~tiltgen.firmware.status.FirmwareStatus`, and the step counter of
    an instrumented build."""
    p, P = info.prefix, info.prefix.upper()
    statuses = ", ".join(f"{name} = {value}" for name, value, _ in c_enum(p))
    signature = f"(const {p}_real *x, {p}_real *u, uint32_t *region);"
    lines = [
        f"typedef {info.real} {p}_real;",
        f"typedef enum {{ {statuses} }} {p}_status;",
        f"#define {P}_NX {info.nx}",
        f"#define {P}_NU {info.nu}",
        f"{p}_status {p}_evaluate{signature}",
    ]
    lines += [f"{p}_status {p}_evaluate_{_FUNCTIONS[s]}{signature}" for s in info.searches]
    lines += [f"extern uint32_t {p}_steps;"] if count_steps else []
    return "\n".join(lines)


class CController:
    """The compiled firmware called from Python with numpy arrays.

    ``evaluate(x)`` is the fast path (``<prefix>_evaluate``), ``evaluate(x, search)`` one of the
    searches emitted (``"bst"``, ``"activeset"``, ``"sequential"``); each returns an
    :class:`Evaluation`.
    """

    def __init__(self, module: ModuleType, info: FirmwareInfo):
        self.info = info
        self._ffi, self._lib = module.ffi, module.lib
        self._dtype = np.float32 if info.real == "float" else np.float64
        self._ctype = f"{info.prefix}_real[]"
        self._functions = {None: getattr(self._lib, f"{info.prefix}_evaluate")}
        for search in info.searches:
            name = f"{info.prefix}_evaluate_{_FUNCTIONS[search]}"
            self._functions[search] = getattr(self._lib, name)

    @classmethod
    def build(cls, c_dir: str | Path, prefix: str = "empc", **kwargs: Any) -> CController:
        """:func:`build_extension` then wrap it."""
        return cls(build_extension(c_dir, prefix, **kwargs), read_header(c_dir, prefix))

    def evaluate(self, x: np.ndarray, search: str | None = None) -> Evaluation:
        """Status, region and first move at parameter ``x`` (fast path, or the named search)."""
        if search not in self._functions:
            raise RuntimeError(f"the firmware was emitted without the {search} search")
        x = np.ascontiguousarray(x, dtype=self._dtype).reshape(-1)
        if x.shape != (self.info.nx,):
            raise ValueError(f"x must have {self.info.nx} entries, got {x.size}")
        u = np.zeros(self.info.nu, dtype=self._dtype)
        region = self._ffi.new("uint32_t *")
        status = self._functions[search](
            self._ffi.from_buffer(self._ctype, x),
            self._ffi.from_buffer(self._ctype, u, require_writable=True),
            region,
        )
        return Evaluation(FirmwareStatus(status), int(region[0]), u.astype(np.float64))

    def steps_many(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Statuses (n,) and active-set steps (n,) at the parameters ``X`` (n, nx), from a
        module built with ``count_steps``."""
        name = f"{self.info.prefix}_steps"
        if not hasattr(self._lib, name):
            raise RuntimeError("the firmware was built without count_steps")
        status, steps = [], []
        for x in np.atleast_2d(np.asarray(X, dtype=np.float64)):
            status.append(int(self.evaluate(x, "activeset").status))
            steps.append(int(getattr(self._lib, name)))
        return np.array(status, dtype=np.int64), np.array(steps, dtype=np.int64)

    def evaluate_many(
        self, X: np.ndarray, search: str | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Statuses (n,), regions (n,) and moves (n, nu) for the parameters ``X`` (n, nx)."""
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        out = [self.evaluate(x, search) for x in X]
        status = np.array([e.status for e in out], dtype=np.int64)
        region = np.array([e.region for e in out], dtype=np.int64)
        return status, region, np.array([e.u for e in out])


def compile_executable(
    sources: list[str | Path],
    include_dir: str | Path,
    out: str | Path,
    *,
    cc: str = "gcc",
    cflags: tuple[str, ...] = ("-std=c99", "-O2"),
) -> Path:
    """Compile a standalone C program (a test or timing driver plus the emitted firmware) with
    ``cc``; raises :class:`subprocess.CalledProcessError` with the compiler's output."""
    out = Path(out)
    cmd = [cc, *cflags, f"-I{include_dir}", *map(str, sources), "-lm", "-o", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out


def section_sizes(obj: str | Path, size_tool: str = "arm-none-eabi-size") -> dict[str, int]:
    """Section sizes in bytes of an object file, from ``<size_tool> -A`` (System V format)."""
    out = subprocess.run([size_tool, "-A", str(obj)], check=True, capture_output=True, text=True)
    fields = (line.split() for line in out.stdout.splitlines())
    return {f[0]: int(f[1]) for f in fields if len(f) == 3 and f[0].startswith(".")}
