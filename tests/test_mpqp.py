"""The neutral mp-QP: validation, npz round trip, single-parameter QP."""

from __future__ import annotations

import numpy as np
import pytest

from tiltgen import examples
from tiltgen.mpqp import MPQP, MPQPError, load_mpqp, save_mpqp, solve_qp


def _fields(**changes):
    base = examples.hand_1d().arrays()
    base.update(changes)
    return base


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"H": [[np.nan]]}, "NaN"),
        ({"w": [1.0, np.inf]}, "NaN or Inf"),
        ({"G": [[1.0, 0.0], [-1.0, 0.0]]}, "inconsistent shapes"),
        ({"S": np.zeros((3, 1))}, "inconsistent shapes"),
        ({"w": [[1.0, 1.0]]}, "inconsistent shapes"),
        ({"H": [[-1.0]]}, "not positive definite"),
        ({"H": [[0.0]]}, "not positive definite"),
        ({"theta_lb": [3.0]}, "empty parameter box"),
        ({"H": "abc"}, "not a numeric array"),
    ],
)
def test_bad_input_one_line_error(changes, message):
    with pytest.raises(MPQPError, match=message) as info:
        MPQP(**_fields(**changes))
    assert "\n" not in str(info.value)
    assert isinstance(info.value, ValueError)


def test_non_symmetric_and_indefinite_2d():
    with pytest.raises(MPQPError, match="not symmetric"):
        MPQP(**{**examples.hand_2d().arrays(), "H": [[1.0, 0.5], [0.0, 1.0]]})
    with pytest.raises(MPQPError, match="not positive definite"):
        MPQP(**{**examples.hand_2d().arrays(), "H": [[1.0, 2.0], [2.0, 1.0]]})


def test_arrays_are_read_only_copies():
    H = np.array([[2.0]])
    p = MPQP(**_fields(H=H))
    H[0, 0] = -1.0
    assert p.H[0, 0] == 2.0
    with pytest.raises(ValueError):
        p.H[0, 0] = 3.0


def test_save_load_round_trip(tmp_path):
    p = examples.double_integrator(3)
    path = tmp_path / "sub" / "p.npz"
    save_mpqp(p, path)
    q = load_mpqp(path)
    for name, value in p.arrays().items():
        np.testing.assert_array_equal(value, getattr(q, name))
    assert q.meta["name"] == p.meta["name"]
    assert q.meta["mpqp_hash"] == p.content_hash() == q.content_hash()
    assert sorted(f.name for f in path.parent.iterdir()) == ["p.npz"]  # no temporary left


def test_load_errors(tmp_path):
    with pytest.raises(MPQPError, match="cannot read"):
        load_mpqp(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", H=np.eye(1))
    with pytest.raises(MPQPError, match="missing arrays"):
        load_mpqp(tmp_path / "other.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, **{**examples.hand_1d().arrays(), "H": np.array([[np.nan]])})
    with pytest.raises(MPQPError, match="NaN"):
        load_mpqp(bad)


def test_solve_qp_hand_1d():
    p = examples.hand_1d()
    for theta, z, active in [(-1.5, 1.0, (0,)), (0.3, -0.3, ()), (1.7, -1.0, (1,))]:
        sol = solve_qp(p, np.array([theta]))
        assert sol is not None
        np.testing.assert_allclose(sol[0], [z], atol=1e-12)
        assert sol[1] == active


def test_solve_qp_infeasible():
    assert solve_qp(examples.infeasible_everywhere(), np.array([0.0])) is None
