"""Terminal cost of eq. (10): the certificate at every vertex model, checked independently, and
the uniqueness of the construction (the same L from other coordinates and another method)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tiltgen.design.terminal_cost import TerminalCostError, terminal_cost

MARGIN = 1e-6  # terminal_cost's default


def _certificate(em, K, L, W) -> list[float]:
    """Largest eigenvalue of (A_i + B K)' L (A_i + B K) - L + W per vertex (plain eigvalsh)."""
    out = []
    for A_i in em.vertices:
        A_cl = A_i + em.B_z @ K
        X = A_cl.T @ L @ A_cl - L + W
        out.append(np.linalg.eigvalsh(0.5 * (X + X.T)).max())
    return out


def _stage(mpc, K):
    return mpc.Sigma_rho + K.T @ mpc.Sigma_lambda @ K


def test_certificate_holds_at_every_vertex(design):
    tc, em, mpc = design.terminal, design.error_model, design.config.mpc
    L, K = tc.L, tc.K
    assert np.array_equal(L, L.T) and np.linalg.eigvalsh(L).min() > 0
    W = _stage(mpc, K)
    assert max(_certificate(em, K, L, (1 + 0.5 * MARGIN) * W)) <= 0.0
    for A_i in em.vertices:
        assert np.abs(np.linalg.eigvals(A_i + em.B_z @ K)).max() < 1.0
    assert tc.margins.max() <= -0.5 * MARGIN
    assert tc.kappa == pytest.approx(np.linalg.eigvalsh(L).max(), rel=1e-12)


def test_scale_is_the_least_that_certifies(design):
    """A slightly smaller multiple of the LQR cost-to-go fails the certificate at some vertex:
    L is the least terminal cost of its family, not one of many."""
    tc, em, mpc = design.terminal, design.error_model, design.config.mpc
    W = _stage(mpc, tc.K)
    smaller = tc.scale / (1 + MARGIN) * (1 - 1e-7) * tc.P
    assert max(_certificate(em, tc.K, smaller, W)) > 0.0


def test_scale_agrees_with_a_bisection(design):
    """A second method (bisection on the plain eigenvalues of the certificate, no generalized
    eigenproblem, no Riccati identity) finds the same scale to 1e-9."""
    tc, em, mpc = design.terminal, design.error_model, design.config.mpc
    W = (1 + MARGIN) * _stage(mpc, tc.K)
    lo, hi = 1.0, 2.0 * tc.scale
    assert max(_certificate(em, tc.K, hi * tc.P, W)) <= 0 < max(_certificate(em, tc.K, tc.P, W))
    while hi - lo > 1e-12 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if max(_certificate(em, tc.K, mid * tc.P, W)) <= 0 else (mid, hi)
    assert hi == pytest.approx(tc.scale, rel=1e-9)


def test_same_terminal_cost_in_other_state_coordinates(design):
    """Solved in permuted states scaled over four decades, then mapped back, L and K are the
    same to 1e-9: nothing in the construction depends on a solver's path or on the units."""
    em, mpc = design.error_model, design.config.mpc
    n = em.A_bar_z.shape[0]
    rng = np.random.default_rng(7)
    T = np.diag(10.0 ** rng.uniform(-2, 2, n))[:, rng.permutation(n)]  # x = T x'
    Ti = np.linalg.inv(T)
    scaled = dataclasses.replace(
        em, A_bar_z=Ti @ em.A_bar_z @ T, B_z=Ti @ em.B_z, vertices=Ti @ em.vertices @ T
    )
    tc = terminal_cost(scaled, T.T @ mpc.Sigma_rho @ T, mpc.Sigma_lambda)
    L, K = Ti.T @ tc.L @ Ti, tc.K @ Ti
    ref = design.terminal
    assert np.abs(L - ref.L).max() <= 1e-9 * np.abs(ref.L).max()
    assert np.abs(K - ref.K).max() <= 1e-9 * np.abs(ref.K).max()
    assert tc.scale == pytest.approx(ref.scale, rel=1e-9)


def test_vertex_order_does_not_matter(design):
    em, mpc, ref = design.error_model, design.config.mpc, design.terminal
    shuffled = dataclasses.replace(em, vertices=em.vertices[::-1].copy())
    tc = terminal_cost(shuffled, mpc.Sigma_rho, mpc.Sigma_lambda)
    assert np.array_equal(tc.L, ref.L)


def test_infeasible_vertex_set_is_a_clear_error(design):
    em = design.error_model
    unreachable = dataclasses.replace(
        em, vertices=np.concatenate([em.vertices, [3.0 * em.A_bar_z]])
    )
    mpc = design.config.mpc
    with pytest.raises(TerminalCostError, match=r"eq\. \(10\).*vertex model 8"):
        terminal_cost(unreachable, mpc.Sigma_rho, mpc.Sigma_lambda)
