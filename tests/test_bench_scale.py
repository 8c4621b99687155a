"""The scale bench's clocks: two serial solves that are to run at once start their clocks
together, after both processes have started and warmed up (a small problem's solve is shorter
than a process's start-up, which a ceiling measured from the launch would count)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_scale import _child_cmd, _figures
from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import save_mpqp
from tiltgen.explicit.solver import solve

ROOT = Path(__file__).resolve().parents[1]


def test_a_child_with_a_barrier_solves_only_after_the_go_line(tmp_path):
    p = examples.double_integrator(3)
    path, out = tmp_path / "p.npz", tmp_path / "part"
    save_mpqp(p, path)
    proc = subprocess.Popen(
        _child_cmd(path, 0, out, barrier=True),
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        cwd=ROOT,
    )  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "ready"
        # Waiting on stdin, whatever the time: no partition saved, the process still running.
        assert proc.poll() is None and not out.exists()
        stdout, stderr = proc.communicate("go\n", timeout=300)
    finally:
        proc.kill()
    figures = _figures(proc.returncode, stdout, stderr)
    assert figures["regions"] == solve(p, progress=False).n_regions
    assert out.exists()
