"""Terminal cost of eq. (10): the certificate at every vertex model, checked independently."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tiltgen.design.terminal_cost import TerminalCostError, terminal_cost


def test_certificate_holds_at_every_vertex(design):
    tc, em, mpc = design.terminal, design.error_model, design.config.mpc
    L, K = tc.L, tc.K
    assert np.allclose(L, L.T) and np.linalg.eigvalsh(L).min() > 0
    for A_i in em.vertices:
        A_cl = A_i + em.B_z @ K
        X = A_cl.T @ L @ A_cl - L + mpc.Sigma_rho + K.T @ mpc.Sigma_lambda @ K
        assert np.linalg.eigvalsh(0.5 * (X + X.T)).max() <= 1e-8 * np.linalg.norm(L, 2)
        assert np.abs(np.linalg.eigvals(A_cl)).max() < 1.0
    assert np.all(tc.margins < 0)
    assert tc.kappa >= np.linalg.eigvalsh(L).max() * (1 - 1e-6)


def test_infeasible_vertex_set_is_a_clear_error(design):
    em = design.error_model
    unreachable = dataclasses.replace(
        em, vertices=np.concatenate([em.vertices, [3.0 * em.A_bar_z]])
    )
    mpc = design.config.mpc
    with pytest.raises(TerminalCostError, match=r"eq\. \(10\)"):
        terminal_cost(unreachable, mpc.Sigma_rho, mpc.Sigma_lambda)
