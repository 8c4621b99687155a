"""The condensed MPC of eq. (8)-(16) and its solver-neutral export."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from tiltgen.cli import main
from tiltgen.design.condense import condensed_qp, prediction_matrices, remove_redundant
from tiltgen.design.error_model import NA
from tiltgen.design.model import NU
from tiltgen.explicit.mpqp import load_mpqp


@pytest.mark.parametrize(("N", "M"), [(5, 1), (4, 2), (3, 3)])
def test_predictions_equal_a_step_by_step_rollout(design, N, M):
    A, B = design.error_model.A_bar_z, design.error_model.B_z
    P, Q = prediction_matrices(A, B, N, M)
    rng = np.random.default_rng(N + M)
    u_hat, x = rng.normal(size=M * NU), rng.normal(size=NA)
    predicted = P @ u_hat + Q @ x
    for i in range(N):
        u = u_hat[i * NU : (i + 1) * NU] if i < M else np.zeros(NU)  # u_tilde = 0 after M moves
        x = A @ x + B @ u
        assert predicted[i * NA : (i + 1) * NA] == pytest.approx(x, rel=1e-12, abs=1e-12)


def test_condensed_cost_is_the_stagewise_sum_of_eq_9(design):
    mpc, em = design.config.mpc, design.error_model
    N, M = 4, 2
    qp = condensed_qp(
        em.A_bar_z,
        em.B_z,
        N,
        M,
        mpc.Sigma_rho,
        mpc.Sigma_lambda,
        design.terminal.L,
        design.condensed.bounds,
    )
    rng = np.random.default_rng(1)
    u_hat, x0 = rng.normal(size=M * NU), rng.normal(scale=0.1, size=NA)
    x, J = x0, 0.0
    for i in range(N):
        u = u_hat[i * NU : (i + 1) * NU] if i < M else np.zeros(NU)
        J += u @ mpc.Sigma_lambda @ u
        x = em.A_bar_z @ x + em.B_z @ u
        J += x @ (design.terminal.L if i == N - 1 else mpc.Sigma_rho) @ x
    assert qp.cost(u_hat, x0) == pytest.approx(J, rel=1e-10)
    assert np.linalg.eigvalsh(qp.H).min() > 0


def test_input_error_bounds_follow_eq_13(design):
    b = design.condensed.bounds
    _, u_r = design.reference(np.linspace(0, 40, 401))
    v = design.config.vehicle
    assert b.u_tilde_max == pytest.approx(np.array(v.u_max) - u_r.max(axis=0), abs=1e-4)
    assert b.u_tilde_min == pytest.approx(np.array(v.u_min) - u_r.min(axis=0), abs=1e-4)
    # x: |x| <= 0.6 m around a circle of radius 0.5 leaves +-0.1 m of error (eq. (14)).
    assert b.x_tilde_max[0] == pytest.approx(0.1, abs=1e-6)
    assert b.x_tilde_min[0] == pytest.approx(-0.1, abs=1e-6)


def test_redundancy_removal_keeps_exactly_the_binding_rows():
    # In 1-D with the box |x| <= 1: u <= 2 + x (kept), u <= 5 + x (implied by the first over the
    # box), u <= 2 + x again (duplicate), -u <= 1 (kept).
    G = np.array([[1.0], [1.0], [1.0], [-1.0]])
    W = np.array([2.0, 5.0, 2.0, 1.0])
    E = np.array([[1.0], [1.0], [1.0], [0.0]])
    keep = remove_redundant(G, W, E, np.array([-1.0]), np.array([1.0]))
    assert keep.tolist() in ([2, 3], [0, 3])


def test_reduced_constraints_are_implied_on_samples(design):
    """Random (u_hat, x_a) meeting the kept rows also meet every removed row."""
    c = design.condensed
    qp = c.qp
    rng = np.random.default_rng(2)
    x = rng.uniform(c.theta_lb, c.theta_ub, size=(20000, NA))
    u = rng.uniform(c.bounds.u_tilde_min, c.bounds.u_tilde_max, size=(20000, NU))
    G, W, E = qp.G[c.rows], qp.W[c.rows], qp.E[c.rows]
    kept_ok = np.all(u @ G.T <= W + x @ E.T + 1e-12, axis=1)
    all_ok = np.all(u @ qp.G.T <= qp.W + x @ qp.E.T + 1e-9, axis=1)
    assert kept_ok.sum() > 100
    assert np.array_equal(all_ok[kept_ok], np.ones(kept_ok.sum(), dtype=bool))
    assert len(c.rows) < len(qp.W)


def test_mpqp_export_is_the_documented_format(tmp_path):
    out = tmp_path / "tilt.npz"
    result = CliRunner().invoke(main, ["mpqp", "--out", str(out)])
    assert result.exit_code == 0, result.output
    with np.load(out) as npz:
        assert set(npz.files) == {"H", "F", "G", "w", "S", "theta_lb", "theta_ub", "meta"}
    p = load_mpqp(out)
    assert (p.nz, p.nth) == (5, 24)  # four moves of the first input, the slack
    assert p.meta["z_names"][-1] == "s (slack)" and p.meta["soft"]["rho"] == 1000.0
    assert p.meta["config"] == "default" and len(p.meta["theta_names"]) == 24
    assert p.meta["constraints_before_reduction"] == 208 and p.nc < 208
    assert "after redundancy removal" in result.output
