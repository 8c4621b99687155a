"""The neutral mp-QP: validation, npz round trip, single-parameter QP."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize

from tiltgen.explicit import checked_daqp, examples
from tiltgen.explicit.mpqp import MPQP, MPQPError, load_mpqp, save_mpqp
from tiltgen.explicit.qp import ReferenceQP, solve_qp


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


def test_solve_qp_daqp_failure_on_an_infeasible_qp_answers_none(monkeypatch):
    """A DAQP failure (forced: exit flag -2, cycling) where the QP is infeasible: the reference
    solver decides, and solve_qp answers None instead of raising."""
    p = examples.oscillating_masses(3, 3)
    thetas = np.random.default_rng(0).uniform(p.theta_lb, p.theta_ub, size=(200, p.nth))
    theta = next(t for t in thetas if solve_qp(p, t) is None)
    h = p.w + p.S @ theta
    # infeasible indeed: the least achievable largest violation of G z <= h is positive
    lp = scipy.optimize.linprog(
        np.r_[np.zeros(p.nz), 1.0],
        A_ub=np.hstack([p.G, -np.ones((p.nc, 1))]),
        b_ub=h,
        bounds=(None, None),
    )
    assert lp.status == 0 and lp.fun > 1e-6
    calls = []

    def cycling(*args, **kwargs):
        calls.append(1)
        return None, None, -2, {}

    monkeypatch.setattr(checked_daqp.daqp, "solve", cycling)
    assert solve_qp(p, theta) is None
    assert calls


def test_solve_qp_daqp_failure_uses_reference(monkeypatch):
    """A DAQP failure on a feasible QP gives the reference solver's exact solution."""
    p = examples.oscillating_masses(2, 4)
    thetas = np.random.default_rng(1).uniform(p.theta_lb, p.theta_ub, size=(20, p.nth))
    expected = [solve_qp(p, theta) for theta in thetas]
    monkeypatch.setattr(checked_daqp.daqp, "solve", lambda *a, **k: (None, None, -2, {}))
    for theta, want in zip(thetas, expected, strict=True):
        got = solve_qp(p, theta)
        assert (got is None) == (want is None)
        if want is not None:
            np.testing.assert_allclose(got[0], want[0], atol=1e-9)
            assert got[1] == want[1]


def test_reference_qp_matches_hand_1d():
    sol = ReferenceQP(np.eye(1), np.array([[1.0], [-1.0]])).solve(np.array([-1.7]), np.ones(2))
    assert sol is not None and sol.exact and sol.active == (0,)
    np.testing.assert_allclose(sol.z, [1.0], atol=1e-12)
    np.testing.assert_allclose(sol.lam, [0.7, 0.0], atol=1e-12)
