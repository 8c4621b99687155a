"""Processor in the loop: the emitted firmware in a bare-metal image for an emulated Cortex-M
board, booted in QEMU and called once per control period over semihosting.

:func:`build_image` renders the start-up code, the linker script and the loop around
``<prefix>_evaluate`` (``templates/pil/``), cross-compiles them with the firmware for a
:class:`Board` and reports the image's flash and RAM (``arm-none-eabi-size``). :class:`Target`
keeps one QEMU process of the image alive and exchanges a state and its answer per call over
semihosting (two named pipes: one host read() per request, not one main-loop turn per byte as
QEMU's CMSDK UART takes): the raw bytes of the reals both ways, so that the comparison with the
host build is exact.

QEMU is not cycle-accurate: with ``-icount shift=0`` its virtual clock advances 1 ns per
instruction executed, and the SysTick timer the loop reads around the call runs at the board's
25 MHz, so a tick is :data:`INSTRUCTIONS_PER_TICK` instructions. Counts are instructions, not
cycles or microseconds; ``repeat`` calls between the two reads resolve a single call to
``INSTRUCTIONS_PER_TICK / repeat`` instructions.
"""

from __future__ import annotations

import errno
import os
import select
import shutil
import struct
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from tiltgen import __version__
from tiltgen.errors import InputError
from tiltgen.firmware.build import Evaluation, FirmwareInfo, read_header, section_sizes
from tiltgen.firmware.codegen import TEMPLATES, render_template
from tiltgen.firmware.status import FirmwareStatus

__all__ = [
    "BOARDS",
    "INSTRUCTIONS_PER_TICK",
    "Board",
    "Call",
    "Image",
    "PILError",
    "Target",
    "build_image",
    "qemu_command",
    "require_tools",
]

#: Instructions per SysTick tick: 1 ns per instruction (``-icount shift=0``), 40 ns per tick of
#: the MPS2 boards' 25 MHz system clock.
INSTRUCTIONS_PER_TICK = 40
#: Stack reserved above .bss, bytes (the high-water mark is measured against it).
STACK_SIZE = 16384
CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-ffunction-sections", "-fdata-sections")
LDFLAGS = ("-nostartfiles", "--specs=nano.specs", "-Wl,--gc-sections")
TOOLS = ("arm-none-eabi-gcc", "arm-none-eabi-size", "qemu-system-arm")


@dataclass(frozen=True)
class Board:
    """An MPS2 board QEMU emulates: its ``machine`` name, the core and the compiler's flags for
    it, and how the firmware's double arithmetic runs there."""

    name: str
    machine: str
    core: str
    cpu_flags: tuple[str, ...]
    precision: str


BOARDS = {
    "m7": Board(
        "m7",
        "mps2-an500",
        "Cortex-M7",
        ("-mthumb", "-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard"),
        "double, FPv5-D16 FPU",
    ),
    # The M4's FPU is single precision: double arithmetic runs in libgcc's soft-float routines.
    "m4": Board(
        "m4",
        "mps2-an386",
        "Cortex-M4",
        ("-mthumb", "-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard"),
        "double, soft-float",
    ),
}


class PILError(RuntimeError):
    """The emulated target stopped answering, answered out of protocol or ended early."""


@dataclass(frozen=True)
class Image:
    """A bare-metal ELF image of the firmware for ``board``: ``flash`` bytes (code, tables and
    .data's initial values), ``ram`` bytes of static data (.data and .bss) and the
    ``stack_size`` reserved above them."""

    path: Path
    board: Board
    info: FirmwareInfo
    flash: int
    ram: int
    stack_size: int


class Call(NamedTuple):
    """One answer of the target: the :class:`~tiltgen.firmware.build.Evaluation` and the
    instructions of one call (``INSTRUCTIONS_PER_TICK`` ticks, divided by the repeats)."""

    evaluation: Evaluation
    instructions: float


def require_tools() -> None:
    """Raise :class:`~tiltgen.errors.InputError` naming the first tool missing from ``PATH``."""
    packages = {"qemu-system-arm": "qemu-system-arm"}
    for tool in TOOLS:
        if shutil.which(tool) is None:
            package = packages.get(tool, "gcc-arm-none-eabi and libnewlib-arm-none-eabi")
            raise InputError(f"{tool} not found on PATH (Debian: apt-get install {package})")


def build_image(
    c_dir: str | Path,
    board: Board,
    out_dir: str | Path,
    prefix: str = "empc",
    stack_size: int = STACK_SIZE,
) -> Image:
    """Write the start-up code, linker script and PIL loop into ``out_dir`` (the image's sources
    beside it) and link them with the firmware sources of ``c_dir`` into
    ``out_dir/<prefix>_<board>.elf``."""
    require_tools()
    c_dir, out_dir = Path(c_dir).resolve(), Path(out_dir)
    info = read_header(c_dir, prefix)
    out_dir.mkdir(parents=True, exist_ok=True)
    context = {
        "prefix": prefix,
        "PREFIX": prefix.upper(),
        "version": __version__,
        "machine": board.machine,
        "core": board.core,
        "stack_size": stack_size,
    }
    for name in ("link.ld", "pil_main.c"):
        (out_dir / name).write_text(render_template(f"pil/{name}.j2", context))
    (out_dir / "startup.c").write_text((TEMPLATES / "pil" / "startup.c").read_text())
    sources = [out_dir / "pil_main.c", out_dir / "startup.c", *(c_dir / s for s in info.sources)]
    elf = out_dir / f"{prefix}_{board.name}.elf"
    cmd = [
        "arm-none-eabi-gcc",
        *CFLAGS,
        *board.cpu_flags,
        *LDFLAGS,
        f"-T{out_dir / 'link.ld'}",
        f"-I{c_dir}",
        *map(str, sources),
        "-lm",
        "-o",
        str(elf),
    ]
    run = subprocess.run(cmd, capture_output=True, text=True)
    if run.returncode != 0:
        raise PILError(f"arm-none-eabi-gcc failed for {board.machine}: {run.stderr.strip()}")
    sizes = section_sizes(elf)
    flash = sum(sizes.get(s, 0) for s in (".text", ".rodata", ".ARM.exidx", ".data"))
    ram = sizes.get(".data", 0) + sizes.get(".bss", 0)
    return Image(elf, board, info, flash, ram, stack_size)


def qemu_command(image: Image) -> list[str]:
    """QEMU booting ``image`` on its board, no devices but semihosting, one instruction per
    virtual nanosecond (``-icount shift=0``, so that the board timer counts instructions)."""
    return [
        "qemu-system-arm", "-M", image.board.machine, "-nodefaults", "-nic", "none",
        "-display", "none", "-semihosting-config", "enable=on,target=native",
        "-icount", "shift=0", "-kernel", str(Path(image.path).resolve()),
    ]  # fmt: skip


class Target:
    """One QEMU process running ``image``: :meth:`call` evaluates the fast path at a state (the
    answer as a :class:`~tiltgen.firmware.build.CController`'s, and its instructions),
    :meth:`stack_high_water` reads the painted stack.

    Requests and answers go through two named pipes, ``pil.in`` and ``pil.out``, in a private
    directory that is QEMU's working directory (the image opens them by semihosting). Every
    answer must come within ``timeout`` seconds of its request; :meth:`close` (or leaving the
    ``with`` block) asks the image to exit and waits for QEMU, killing it if it does not.
    """

    def __init__(self, image: Image, timeout: float = 30.0) -> None:
        require_tools()
        self.image, self.info, self.timeout = image, image.info, timeout
        self._dtype = np.dtype("<f4" if image.info.real == "float" else "<f8")
        self._dir = tempfile.TemporaryDirectory(prefix="tiltgen-pil-")
        requests, answers = (Path(self._dir.name) / name for name in ("pil.in", "pil.out"))
        os.mkfifo(requests)
        os.mkfifo(answers)
        self._answers = os.open(answers, os.O_RDONLY | os.O_NONBLOCK)
        self._requests: int | None = None
        self._connected = False
        self._qemu = subprocess.Popen(
            qemu_command(image),
            cwd=self._dir.name,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            self._requests = self._open_requests(requests)
            hello = self._read(3 + 3 + 4)
            nx, nu, real_size = hello[3:6]
            expected = (image.info.nx, image.info.nu, self._dtype.itemsize)
            if hello[:3] != b"PIL" or (nx, nu, real_size) != expected:
                raise PILError(f"{image.path.name}: unexpected greeting {hello!r}")
        except BaseException:
            self._kill()
            raise

    def __enter__(self) -> Target:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def call(self, x: np.ndarray, repeat: int = 1) -> Call:
        """``<prefix>_evaluate`` at ``x`` on the target, ``repeat`` times (>= 1) between the
        timer reads: the answer and the instructions per call."""
        x = np.asarray(x, dtype=self._dtype).reshape(-1)
        if x.shape != (self.info.nx,):
            raise ValueError(f"x must have {self.info.nx} entries, got {x.size}")
        if not 1 <= repeat < 2**32:
            raise ValueError(f"repeat must be in [1, 2^32), got {repeat}")
        self._write(b"E" + struct.pack("<I", repeat) + x.tobytes())
        answer = self._read(1 + 12 + self._dtype.itemsize * self.info.nu)
        if answer[:1] != b"U":
            raise PILError(f"{self.image.path.name}: unexpected answer {answer[:16]!r}")
        status, region, ticks = struct.unpack("<iII", answer[1:13])
        u = np.frombuffer(answer[13:], dtype=self._dtype).astype(np.float64)
        evaluation = Evaluation(FirmwareStatus(status), region, u)
        return Call(evaluation, ticks * INSTRUCTIONS_PER_TICK / repeat)

    def stack_high_water(self) -> int:
        """The deepest stack use since reset, bytes (the painted stack's overwritten part)."""
        self._write(b"S")
        answer = self._read(5)
        if answer[:1] != b"S":
            raise PILError(f"{self.image.path.name}: unexpected answer {answer!r}")
        return struct.unpack("<I", answer[1:])[0]

    def close(self) -> None:
        """Ask the image to exit (semihosting) and reap QEMU; kill it if it does not exit."""
        if self._qemu.poll() is None:
            try:
                self._write(b"Q")
                self._qemu.wait(timeout=self.timeout)
            except (PILError, subprocess.TimeoutExpired):
                self._kill()
        self._release()

    def _open_requests(self, path: Path) -> int:
        """The write end of ``pil.in``, once the image has opened its read end."""
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
            except OSError as exc:  # ENXIO: no reader yet
                if exc.errno != errno.ENXIO:
                    raise
                if self._qemu.poll() is not None:
                    raise self._ended() from None
                if time.monotonic() > deadline:
                    raise PILError(f"{self.image.path.name}: did not start within "
                                   f"{self.timeout:g} s") from None  # fmt: skip
                time.sleep(0.001)
            else:
                os.set_blocking(fd, True)
                return fd

    def _kill(self) -> None:
        self._qemu.kill()
        self._qemu.wait()
        self._release()

    def _release(self) -> None:
        for fd in (self._requests, self._answers):
            if fd is not None:
                os.close(fd)
        self._requests = self._answers = None
        if self._qemu.stderr is not None:
            self._qemu.stderr.close()
        self._dir.cleanup()

    def _write(self, data: bytes) -> None:
        if self._requests is None:
            raise PILError(f"{self.image.path.name}: the target is closed")
        try:
            os.write(self._requests, data)
        except BrokenPipeError:
            raise self._ended() from None

    def _read(self, n: int) -> bytes:
        if self._answers is None:
            raise PILError(f"{self.image.path.name}: the target is closed")
        chunks: list[bytes] = []
        got = 0
        deadline = time.monotonic() + self.timeout
        while got < n:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._answers], [], [], left)[0]:
                self._kill()
                raise PILError(f"{self.image.path.name}: no answer within {self.timeout:g} s")
            chunk = os.read(self._answers, n - got)
            if not chunk:
                if self._connected or self._qemu.poll() is not None:
                    raise self._ended()
                time.sleep(0.001)  # the image has not opened pil.out yet
                continue
            self._connected = True
            chunks.append(chunk)
            got += len(chunk)
        return b"".join(chunks)

    def _ended(self) -> PILError:
        code = self._qemu.wait()
        detail = self._qemu.stderr.read().decode(errors="replace").strip().splitlines()
        self._release()
        reason = f": {detail[-1]}" if detail else ""
        return PILError(f"QEMU ({self.image.board.machine}) ended with code {code}{reason}")
