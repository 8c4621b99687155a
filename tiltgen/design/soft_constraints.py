"""Soft state constraints with an exact penalty (Kerrigan & Maciejowski, "Soft constraints and
exact penalty functions in model predictive control", UKACC Control 2000).

The paper's take-off point sits on the position bound of eq. (14), and strong disturbances push
the state beyond what any input can bring back inside it within the horizon: there the hard QP
of eq. (15) is infeasible and no law exists. One slack eps >= 0 relaxes every state row of
eq. (16) (input rows stay hard: they are the actuators): with the rows scaled to unit norm in
(u_hat, x_a), row i becomes  g_i u_hat - e_i x_a - w_i <= eps.  The cost gains rho eps +
rho/2 eps^2 (the quadratic part keeps the QP strictly convex). The penalty is exact: if rho
exceeds the sum of the hard problem's multipliers of the softened rows, the soft minimiser is
the hard one wherever the hard QP is feasible, with eps = 0 there.

The mp-QP format has no constant linear cost term, so the slack is written shifted and scaled:
eps = kappa (s - 1 / kappa), which turns rho eps + rho/2 eps^2 into (rho kappa^2 / 2) s^2 up to
a constant; kappa is chosen so that the slack's curvature rho kappa^2 matches H's largest
eigenvalue (a huge rho would otherwise be a huge entry of H). The slack is the last entry of z;
the constraint eps >= 0 reads -s <= -1 / kappa.
"""

from __future__ import annotations

from dataclasses import dataclass

import daqp
import numpy as np

from tiltgen.errors import InputError
from tiltgen.explicit.checked_daqp import INF

# The sampled multiplier sums are a lower estimate of their maximum over the box: the weight
# is this many times the largest sample (the exactness is checked on the partition afterwards).
_PENALTY_FACTOR = 10.0
_SAMPLES = 2000


@dataclass(frozen=True)
class SoftConstraints:
    """The softening of the condensed QP: ``rows`` (of its G) carry the slack ``s`` (the last
    entry of z) with coefficient ``-kappa``; the penalty weight ``rho`` of eps = kappa s - 1;
    the slack's bound row is the last row."""

    rho: float
    kappa: float
    rows: np.ndarray


def exact_penalty_weight(
    H: np.ndarray,
    F: np.ndarray,
    G: np.ndarray,
    W: np.ndarray,
    E: np.ndarray,
    soft: np.ndarray,
    box: np.ndarray,
    seed: int = 0,
) -> float:
    """``rho`` for the rows ``soft`` of ``min 1/2 u'Hu + (F x)'u s.t. G u <= W + E x`` over the
    box ``|x| <= box``: ten times the largest sum of their multipliers at seeded random
    parameters where the hard QP is feasible, rounded up to one significant digit (DAQP: exact,
    and its own arithmetic, so the same on every BLAS)."""
    rng = np.random.default_rng(seed)
    lower, sense = np.full(W.size, -INF), np.zeros(W.size, dtype=np.int32)
    largest, feasible = 0.0, 0
    for x in rng.uniform(-box, box, size=(_SAMPLES, box.size)):
        _, _, flag, info = daqp.solve(np.array(H), F @ x, np.array(G), W + E @ x, lower, sense)
        if flag in (1, 2):
            feasible += 1
            largest = max(largest, float(np.asarray(info["lam"])[soft].sum()))
    if not feasible:
        raise InputError(
            "soft constraints: the hard QP is infeasible at every sampled parameter of the box; "
            "set mpc.slack_weight"
        )
    value = _PENALTY_FACTOR * max(largest, 1.0)
    exponent = np.floor(np.log10(value))
    return float(np.ceil(value / 10.0**exponent) * 10.0**exponent)


def soften(
    H: np.ndarray,
    F: np.ndarray,
    G: np.ndarray,
    W: np.ndarray,
    E: np.ndarray,
    soft: np.ndarray,
    rho: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, SoftConstraints]:
    """``(H, F, G, W, E)`` with the slack appended to z (see the module docstring); the rows of
    ``G, W, E`` must be of unit norm in (u, x), ``soft`` a boolean mask of the rows to soften.
    ``F`` is (n_u, n_x), as in the mp-QP."""
    n_u = H.shape[0]
    kappa = float(np.sqrt(np.linalg.eigvalsh(H)[-1] / rho))
    H_s = np.zeros((n_u + 1, n_u + 1))
    H_s[:n_u, :n_u] = H
    H_s[n_u, n_u] = rho * kappa**2
    F_s = np.vstack([F, np.zeros((1, F.shape[1]))])
    slack = np.where(soft, -kappa, 0.0)
    G_s = np.vstack([np.column_stack([G, slack]), np.append(np.zeros(n_u), -1.0)])
    W_s = np.append(W - soft.astype(float), -1.0 / kappa)
    E_s = np.vstack([E, np.zeros((1, E.shape[1]))])
    spec = SoftConstraints(rho=rho, kappa=kappa, rows=np.flatnonzero(soft))
    return H_s, F_s, G_s, W_s, E_s, spec
