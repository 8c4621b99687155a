"""The PPOPT comparison's referee: another tool's solution read into arrays and checked at our
regions' interior points (PPOPT itself is a benchmark-only dependency, so its solution is
imitated here by critical regions with its attribute names)."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_solver import PPOPTLaw, probe, run_ppopt
from tiltgen.explicit import examples
from tiltgen.explicit.solver import solve
from tiltgen.explicit.verify import check_samples


@pytest.fixture(scope="module")
def hand_2d():
    p = examples.hand_2d()
    return p, solve(p, progress=False)


def _as_ppopt(part, keep, scale=1.0, shift=0.0):
    """The regions ``keep`` of ``part`` as PPOPT critical regions (E theta <= f, x = A theta
    + b), their rows scaled by ``scale`` (PPOPT's are not unit rows) and laws moved by
    ``shift``."""
    regions = []
    for i in keep:
        A, b = part.region(i)
        regions.append(
            SimpleNamespace(
                E=scale * A, f=(scale * b)[:, None], A=part.K[i], b=(part.c[i] + shift)[:, None]
            )
        )
    return SimpleNamespace(critical_regions=regions)


def test_a_solution_equal_to_ours_passes_both_checks(hand_2d):
    p, part = hand_2d
    law = PPOPTLaw.of(_as_ppopt(part, range(part.n_regions), scale=3.0), p.nz, p.nth)
    np.testing.assert_allclose(np.linalg.norm(law.A, axis=1), 1.0)
    assert check_samples(law, p, 500).passed
    assert probe(law, part) == {"points": part.n_regions, "uncovered": 0, "wrong": 0}


def test_a_missing_region_and_a_moved_law_are_found(hand_2d):
    p, part = hand_2d
    missing = PPOPTLaw.of(_as_ppopt(part, range(1, part.n_regions)), p.nz, p.nth)
    assert probe(missing, part)["uncovered"] == 1
    moved = PPOPTLaw.of(_as_ppopt(part, range(part.n_regions), shift=1e-3), p.nz, p.nth)
    assert probe(moved, part)["wrong"] == part.n_regions


def test_a_failed_ppopt_run_reports_its_error_not_a_ratio(tmp_path):
    """run_ppopt: a child that fails (here: no such mp-QP file) gives status "error", how long
    it ran and the exception's last line, so that no bench prints a ratio for it."""
    res = run_ppopt(tmp_path / "missing.npz", "combinatorial_graph", timeout=120.0)
    assert res["status"] == "error" and res["after"] > 0.0
    assert "Error" in res["reason"], res["reason"]
