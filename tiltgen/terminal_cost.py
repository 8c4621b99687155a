"""Terminal cost and terminal gain of the MPC (paper eq. (9)-(10)).

``lqr`` is the unconstrained discrete LQR on the nominal model; the robust LMI of eq. (10) over the
vertex models lands in this module too.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg


def lqr(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete LQR: (K, L) with u = K x minimising sum x'Qx + u'Ru, L the Riccati solution."""
    L = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ L @ B, B.T @ L @ A)
    return K, L
