"""Terminal cost L and terminal gain K of the MPC (paper eq. (9)-(10)).

Eq. (10) asks for L = M^-1 and K = Y M^-1 such that, at every vertex model A_i of the polytope of
reference accelerations,

    (A_i + B K)' L (A_i + B K) - L + W  <=  0,   W = Sigma_rho + K' Sigma_lambda K,   (certificate)

and minimises a bound kappa on L. The paper's kappa >= lambda_max(L) pins one eigenvalue of L and
leaves the others to the path of the interior-point solver: on two OpenBLAS kernels of one machine
the minimiser differed by 0.58 % of its largest entry, and so did the controller. Here the
terminal cost is unique by construction, a closed form:

* K is the LQR gain of the nominal model (A_bar, B) and P its Riccati matrix, the infinite-horizon
  cost-to-go of Mayne et al. (2000), which meets the certificate at the nominal model with
  equality: (A_bar + B K)' P (A_bar + B K) - P + W = 0.
* L = s P with the least s for which the certificate holds at every vertex with the stage cost
  inflated by (1 + margin): with N_i = P - (A_i + B K)' P (A_i + B K), the condition is
  s N_i >= (1 + margin) W, so s = (1 + margin) max_i lambda_max(W, N_i), a generalized symmetric
  eigenvalue. It exists iff every N_i is positive definite, i.e. P decreases along every vertex
  model.

N_i is formed as W - (D' P A_cl + A_cl' P D + D' P D) with D = A_i - A_bar, which is what
P - A_i,cl' P A_i,cl equals by the Riccati identity, without subtracting two matrices of size
|P| ~ 1e3 to get one whose smallest eigenvalue is ~1e-3 (that subtraction alone would make s
depend on the last bits of P). The margin is relative to W, so the construction does not depend
on the units of the states: L transforms with any change of state coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from tiltgen.design.error_model import ErrorModel
from tiltgen.errors import InputError


class TerminalCostError(InputError):
    """No terminal cost of the form s P satisfies eq. (10) at every vertex."""


@dataclass(frozen=True)
class TerminalCost:
    """L = scale P (24 x 24), K (4 x 24), kappa = lambda_max(L), and per vertex the certificate
    margin: the largest mu with (A_i,cl' L A_i,cl - L + W) v = mu W v, which is <= -margin."""

    L: np.ndarray
    K: np.ndarray
    P: np.ndarray
    scale: float
    kappa: float
    margins: np.ndarray


def lqr(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete LQR: (K, P) with u = K x minimising sum x'Qx + u'Ru, P the Riccati solution."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    P = 0.5 * (P + P.T)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


def decrease_matrices(
    A_bar: np.ndarray,
    vertices: np.ndarray,
    B: np.ndarray,
    K: np.ndarray,
    P: np.ndarray,
    W: np.ndarray,
) -> np.ndarray:
    """N_i = P - (A_i + B K)' P (A_i + B K) at each vertex, from the Riccati identity (see the
    module docstring); shape (vertices, n, n)."""
    A_cl = A_bar + B @ K
    out = []
    for A_i in vertices:
        D = A_i - A_bar
        X = D.T @ P @ A_cl
        N = W - (X + X.T + D.T @ P @ D)
        out.append(0.5 * (N + N.T))
    return np.array(out)


def certificate_margins(
    vertices: np.ndarray, B: np.ndarray, K: np.ndarray, L: np.ndarray, W: np.ndarray
) -> np.ndarray:
    """Per vertex, the largest generalized eigenvalue mu of (A_i,cl' L A_i,cl - L + W, W): the
    certificate of eq. (10) holds there iff mu <= 0, with the stage cost inflated by -mu."""
    margins = []
    for A_i in vertices:
        A_cl = A_i + B @ K
        X = A_cl.T @ L @ A_cl - L + W
        margins.append(scipy.linalg.eigh(0.5 * (X + X.T), W, eigvals_only=True)[-1])
    return np.array(margins)


def terminal_cost(
    error_model: ErrorModel,
    Sigma_rho: np.ndarray,
    Sigma_lambda: np.ndarray,
    margin: float = 1e-6,
) -> TerminalCost:
    """L = s P of eq. (10) over the vertex models of ``error_model`` (see the module docstring).

    ``margin``: the certificate holds with the stage cost W inflated by ``1 + margin``.

    Raises:
        TerminalCostError: if the nominal LQR cost-to-go does not decrease at some vertex.
    """
    A_bar, B = error_model.A_bar_z, error_model.B_z
    K, P = lqr(A_bar, B, Sigma_rho, Sigma_lambda)
    W = Sigma_rho + K.T @ Sigma_lambda @ K
    W = 0.5 * (W + W.T)
    scales = []
    for i, N in enumerate(decrease_matrices(A_bar, error_model.vertices, B, K, P, W)):
        least = float(np.linalg.eigvalsh(N)[0])
        if not least > 0.0:
            raise TerminalCostError(
                f"terminal cost (eq. (10)): the nominal LQR cost-to-go does not decrease along "
                f"vertex model {i} (smallest eigenvalue of P - A_cl' P A_cl is {least:.3g})"
            )
        scales.append(scipy.linalg.eigh(W, N, eigvals_only=True)[-1])
    scale = (1.0 + margin) * float(max(scales))
    L = scale * P
    margins = certificate_margins(error_model.vertices, B, K, L, W)
    kappa = float(np.linalg.eigvalsh(L)[-1])
    return TerminalCost(L=L, K=K, P=P, scale=scale, kappa=kappa, margins=margins)
