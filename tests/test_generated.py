"""`generated/` holds the C for the default configuration; it must be what the tools emit now."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner

from tiltgen.cli import MPQP_FILE, main
from tiltgen.explicit.mpqp import save_mpqp
from tiltgen.explicit.partition import save_partition

GENERATED = Path(__file__).resolve().parent.parent / "generated"
EMIT_ARGS = ("--real", "double", "--search", "activeset,sequential")
"""The arguments `make generated` passes to `tiltgen emit-c`."""


def test_generated_c_is_up_to_date(design, partition, tmp_path):
    synth = tmp_path / "synth"
    save_partition(partition, synth)
    save_mpqp(design.mpqp(), synth / MPQP_FILE)
    out = tmp_path / "generated"
    result = CliRunner().invoke(main, ["emit-c", str(synth), "--out", str(out), *EMIT_ARGS])
    assert result.exit_code == 0, result.output
    emitted = sorted(p.name for p in out.iterdir())
    assert emitted == sorted(p.name for p in GENERATED.iterdir())
    stale = [n for n in emitted if (out / n).read_bytes() != (GENERATED / n).read_bytes()]
    assert not stale, f"generated/ is stale ({', '.join(stale)}): run `make generated`"
