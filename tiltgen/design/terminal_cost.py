"""Terminal cost L and terminal gain K of the MPC (paper eq. (9)-(10)).

Eq. (10) asks for L = M^-1 and K = Y M^-1 such that, at every vertex model A_i of the polytope of
reference accelerations,

    (A_i + B K)' L (A_i + B K) - L + Sigma_rho + K' Sigma_lambda K  <=  0,            (certificate)

with the smallest bound kappa on L. Solved jointly in (M, Y), eq. (10) is a semidefinite program
with eight 76 x 76 blocks that Clarabel, an interior-point method, takes minutes on and, with the
near-identity Euler models of eq. (6), does not finish accurately. We split it: K is the LQR gain of
the nominal model (optimal there), and L solves the same vertex condition as an LMI that is linear
in L once K is fixed (eight 24 x 24 blocks, seconds). kappa bounds the largest eigenvalue of L,
i.e. the terminal cost of a unit error (the paper's [[kappa, 0], [0, M]] > 0 read for |x| <= 1).
The condition is imposed with a margin, so the certificate holds strictly despite solver tolerances.
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import scipy.linalg

from tiltgen.design.error_model import ErrorModel
from tiltgen.errors import InputError


class TerminalCostError(InputError):
    """No terminal cost satisfies eq. (10) at every vertex for the terminal gain."""


@dataclass(frozen=True)
class TerminalCost:
    """L (24 x 24), K (4 x 24), kappa >= lambda_max(L), and per vertex the certificate margin
    lambda_max((A_i + B K)' L (A_i + B K) - L + Sigma_rho + K' Sigma_lambda K) / ||L||_2 (< 0)."""

    L: np.ndarray
    K: np.ndarray
    kappa: float
    margins: np.ndarray


def lqr(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete LQR: (K, L) with u = K x minimising sum x'Qx + u'Ru, L the Riccati solution."""
    L = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ L @ B, B.T @ L @ A)
    return K, L


def certificate_margins(
    vertices: np.ndarray,
    B: np.ndarray,
    K: np.ndarray,
    L: np.ndarray,
    Sigma_rho: np.ndarray,
    Sigma_lambda: np.ndarray,
) -> np.ndarray:
    """The certificate's largest eigenvalue at each vertex, relative to ||L||_2 (eq. (10))."""
    margins = []
    for A_i in vertices:
        A_cl = A_i + B @ K
        X = A_cl.T @ L @ A_cl - L + Sigma_rho + K.T @ Sigma_lambda @ K
        margins.append(np.linalg.eigvalsh(0.5 * (X + X.T)).max())
    return np.array(margins) / np.linalg.norm(L, 2)


def terminal_cost(
    error_model: ErrorModel,
    Sigma_rho: np.ndarray,
    Sigma_lambda: np.ndarray,
    margin: float = 1e-6,
) -> TerminalCost:
    """Solve eq. (10) over the vertex models of ``error_model`` (see the module docstring).

    ``margin`` (relative to ||Sigma_rho + K' Sigma_lambda K||) is how far below zero the
    certificate is required to be.

    Raises:
        TerminalCostError: if the LMI is infeasible or the solver fails.
    """
    B = error_model.B_z
    K, _ = lqr(error_model.A_bar_z, B, Sigma_rho, Sigma_lambda)
    W = Sigma_rho + K.T @ Sigma_lambda @ K
    n = W.shape[0]
    L = cp.Variable((n, n), symmetric=True)
    kappa = cp.Variable()
    slack = margin * np.linalg.norm(W, 2) * np.eye(n)
    constraints = [L << kappa * np.eye(n)]
    for A_i in error_model.vertices:
        A_cl = A_i + B @ K
        X = A_cl.T @ L @ A_cl - L + W
        constraints.append(0.5 * (X + X.T) << -slack)
    problem = cp.Problem(cp.Minimize(kappa), constraints)
    try:
        problem.solve(solver=cp.CLARABEL)
    except cp.SolverError as exc:
        raise TerminalCostError(f"terminal-cost LMI (eq. (10)): solver failed ({exc})") from None
    if problem.status != cp.OPTIMAL:
        raise TerminalCostError(f"terminal-cost LMI (eq. (10)) is {problem.status}")
    L_value = 0.5 * (L.value + L.value.T)
    margins = certificate_margins(error_model.vertices, B, K, L_value, Sigma_rho, Sigma_lambda)
    return TerminalCost(L=L_value, K=K, kappa=float(kappa.value), margins=margins)
