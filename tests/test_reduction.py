"""Rows dropped before the exploration: the partition of a problem with duplicated, scaled,
redundant and parameter-only rows names the rows of the file as given and verifies against it."""

from __future__ import annotations

import numpy as np
from click.testing import CliRunner

from tiltgen.cli import main
from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP, save_mpqp
from tiltgen.explicit.solver import SolverSettings, solve
from tiltgen.explicit.solver.ldp import to_ldp
from tiltgen.explicit.solver.reduction import reduce_rows
from tiltgen.explicit.tolerances import ReductionTolerances
from tiltgen.explicit.verify import verify


def _padded() -> tuple[MPQP, MPQP, dict[int, int]]:
    """A random MPC mp-QP, and the same problem with extra rows in front and at the end: a
    strictly redundant input bound (|u| <= 10 besides |u| <= 1), parameter-only rows (one
    binding, one redundant over the box), an exact and a scaled duplicate of two rows. Also the
    map from a row of the base problem to the row of the padded one that the regions should name
    (the last copy of a duplicated row)."""
    base = examples.random_system(3, 1, 4, seed=1)
    nz, nth = base.nz, base.nth
    lead_G = np.vstack([np.eye(nz)[:1], np.zeros((2, nz))])
    lead_S = np.vstack([np.zeros((1, nth)), [[1.0, -0.5, 0.0]], [[0.0, 0.0, 1.0]]])
    lead_w = np.array([10.0, 2.0, 50.0])
    dup, scaled = 0, 9  # an input bound and a state bound, both active somewhere
    G = np.vstack([lead_G, base.G, base.G[dup], 3.0 * base.G[scaled]])
    S = np.vstack([lead_S, base.S, base.S[dup], 3.0 * base.S[scaled]])
    w = np.concatenate([lead_w, base.w, [base.w[dup], 3.0 * base.w[scaled]]])
    padded = MPQP(H=base.H, F=base.F, G=G, w=w, S=S, theta_lb=base.theta_lb,
                  theta_ub=base.theta_ub)  # fmt: skip
    rows = {i: i + lead_w.size for i in range(base.nc)}
    rows[dup], rows[scaled] = base.nc + lead_w.size, base.nc + lead_w.size + 1
    return base, padded, rows


def test_reduction_drops_what_cannot_matter():
    """The duplicates (the earlier copies), the redundant input bound and the redundant
    parameter row go; the binding parameter row stays a cut."""
    _, padded, _ = _padded()
    ldp = to_ldp(padded)
    reduced, counts = reduce_rows(ldp, ReductionTolerances())
    assert counts.duplicates == 2
    assert counts.parameter_rows == 1
    kept = set(reduced.rows.tolist())
    assert 0 not in kept  # |u| <= 10
    assert {3, 3 + 9} & kept == set()  # the earlier copies
    # The kept rows' entries are the unreduced form's, bit for bit.
    position = {int(r): k for k, r in enumerate(ldp.rows)}
    index = np.array([position[int(r)] for r in reduced.rows])
    assert np.array_equal(reduced.MM, ldp.MM[np.ix_(index, index)])
    assert np.array_equal(reduced.E, ldp.E[index])


def test_partition_names_the_rows_of_the_file_as_given(tmp_path):
    """Reduced or not, the padded problem has the regions of the base problem cut by the
    binding parameter row; the active sets name the padded problem's rows and verify against
    it, also through synth and verify on the file."""
    base, padded, rows = _padded()
    part = solve(padded, progress=False)
    plain = solve(padded, progress=False, settings=SolverSettings(reduce_rows=False))
    assert part.meta["row_reduction"]["duplicates"] == 2
    assert [part.active_set(i) for i in range(part.n_regions)] == [
        plain.active_set(i) for i in range(plain.n_regions)
    ]
    assert verify(part, padded, samples=2000).passed
    # The base problem's regions where the parameter row leaves them, renamed.
    named = {tuple(sorted(rows[j] for j in base_set)) for base_set in _active_sets(base)}
    assert set(_active_sets(padded)) <= named
    assert max(max(a, default=0) for a in _active_sets(padded)) < padded.nc
    path = tmp_path / "padded.npz"
    save_mpqp(padded, path)
    out = tmp_path / "out"
    runner = CliRunner()
    assert runner.invoke(main, ["synth", "--mpqp", str(path), "--out", str(out)]).exit_code == 0
    result = runner.invoke(main, ["verify", str(out), "--samples", "500"])
    assert result.exit_code == 0, result.output


def _active_sets(p: MPQP) -> list[tuple[int, ...]]:
    part = solve(p, progress=False)
    return [part.active_set(i) for i in range(part.n_regions)]
