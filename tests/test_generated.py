"""`generated/` holds the firmware of the default configuration, as a firmware engineer takes it.

Its freshness is checked semantically, so that the check holds on any CPU and BLAS: the default
configuration still gives the mp-QP it was emitted from (to 1e-9; the terminal cost is unique by
construction), its header names the configuration, and the committed C, compiled here, computes
the laws of a fresh synthesis at points inside the fresh regions. Byte identity of emit-c is
checked on a committed small partition instead (emitted twice, in two interpreters).
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tiltgen.explicit.mpqp import ARRAY_FIELDS, load_mpqp
from tiltgen.explicit.partition import load_partition
from tiltgen.explicit.polytope import contains_matrix
from tiltgen.firmware.build import CController
from tiltgen.firmware.codegen import emit_c
from tiltgen.firmware.status import FirmwareStatus

ROOT = Path(__file__).resolve().parent.parent
GENERATED = ROOT / "generated"
DATA = Path(__file__).resolve().parent / "data"
COMMITTED_MPQP = DATA / "default_mpqp.npz"
SMALL = DATA / "di5"
"""A committed synth output of the 5-step double integrator (51 regions)."""
FIRMWARE_FILES = {
    "empc.h", "empc_tables.h", "empc.c", "empc_data.c", "empc_example.c", "Makefile",
    "CMakeLists.txt",
}  # fmt: skip


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max(initial=0.0)) / max(float(np.abs(a).max(initial=0.0)), 1e-300)


def test_the_default_configuration_gives_the_committed_mpqp(design):
    fresh, committed = design.mpqp(), load_mpqp(COMMITTED_MPQP)
    for name in ARRAY_FIELDS:
        assert _relative(getattr(committed, name), getattr(fresh, name)) <= 1e-9, name
    spec, ref = fresh.firmware, committed.firmware
    assert (spec.nu, spec.tag) == (ref.nu, ref.tag)
    for name in ("u_lb", "u_ub", "fallback_gain"):
        assert _relative(getattr(ref, name), getattr(spec, name)) <= 1e-9, name


def test_generated_holds_the_firmware_of_the_default_configuration(design):
    assert {p.name for p in GENERATED.iterdir()} == FIRMWARE_FILES
    header = (GENERATED / "empc.h").read_text()
    found = re.search(r'#define EMPC_CONFIG_HASH "([0-9a-f]+)"', header)
    assert found and found.group(1) == design.config.hash, "run `make generated`"
    assert "typedef double empc_real;" in header


def test_generated_c_computes_the_laws_of_a_fresh_synthesis(design, partition):
    """At random box states lying 1e-6 deep inside a region of the fresh partition, the
    committed C (compiled here) returns that region's law: the firmware computes the law from
    the mp-QP data, so regions that differ in slivers between machines do not matter."""
    firmware = CController.build(GENERATED)
    nu = design.mpqp().firmware.nu
    rng = np.random.default_rng(11)
    X = rng.uniform(partition.theta_lb, partition.theta_ub, size=(20_000, partition.theta_lb.size))
    deep = contains_matrix(partition.A, partition.b, partition.row_offsets, X, -1e-6)
    owner = deep.argmax(axis=0)
    X, owner = X[deep.any(axis=0)], owner[deep.any(axis=0)]
    assert len(X) > 1000
    status, _, u = firmware.evaluate_many(X)
    assert np.all(status == FirmwareStatus.OK)
    K, c = partition.K[owner, :nu], partition.c[owner, :nu]
    law = np.einsum("nij,nj->ni", K, X) + c
    # relative to |K| |x|: round-off in either evaluation is proportional to it
    scale = np.maximum(1.0, np.abs(K).max(axis=(1, 2)) * np.abs(X).max(axis=1))
    assert (np.abs(u - law).max(axis=1) / scale).max() <= 1e-9


@pytest.fixture(scope="module")
def small():
    return load_partition(SMALL), load_mpqp(SMALL / "mpqp.npz")


def test_emit_c_is_byte_identical_twice_and_in_another_interpreter(small, tmp_path):
    partition, mpqp = small
    first, second = tmp_path / "first", tmp_path / "second"
    emit_c(partition, mpqp, first)
    emit_c(partition, mpqp, second)
    program = (
        "import sys\nfrom tiltgen.cli import main\n"
        f"main(['emit-c', {str(SMALL)!r}, '--out', {str(tmp_path / 'third')!r}])\n"
    )
    subprocess.run([sys.executable, "-c", program], check=True, capture_output=True)
    names = sorted(p.name for p in first.iterdir())
    assert names == sorted(p.name for p in second.iterdir())
    assert names == sorted(p.name for p in (tmp_path / "third").iterdir())
    for name in names:
        text = (first / name).read_bytes()
        assert text == (second / name).read_bytes() == (tmp_path / "third" / name).read_bytes()
