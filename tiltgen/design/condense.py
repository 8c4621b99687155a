"""The condensed MPC of paper section 4 as a multi-parametric QP in the error state x_a.

Predictions x_hat = P u_hat + Q x_a(k) (eq. (8)) over N steps with M free moves; after the M-th
move the input error is zero (u = u_r), which is the paper's P. The cost of eq. (9), in the matrix
form of eq. (11) with W_y = blkdiag(Sigma_rho, ..., Sigma_rho, L) and W_u = blkdiag(Sigma_lambda),
is  u_hat' H u_hat + 2 x_a' F u_hat + x_a' Y x_a  with H = P'W_y P + W_u, F = Q'W_y P, Y = Q'W_y Q
(eq. (15), halved). The constraints of eq. (16), G u_hat <= W + E x_a, bound the input errors by
eq. (13) (actuator limits minus the reference's extremes) and the predicted state errors by
eq. (14) (environment limits minus the reference's extremes); the integral states are not bounded.

Rows that no (u_hat, x_a) with x_a in the parameter box can make active are removed before
anything downstream sees them (one LP each), and the rest are scaled to unit norm in (u_hat, x_a).
With ``mpc.soft_constraints`` the state rows are then softened with an exact penalty
(:mod:`tiltgen.design.soft_constraints`): the penalty is exact for the reduced rows, which bound
the same hard feasible set as all rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize

from tiltgen.design.config import Config
from tiltgen.design.error_model import XA_NAMES_INTEGRAL, ErrorModel
from tiltgen.design.model import NU, U_NAMES, X_NAMES
from tiltgen.design.reference import Reference
from tiltgen.design.soft_constraints import SoftConstraints, exact_penalty_weight, soften
from tiltgen.design.terminal_cost import TerminalCost
from tiltgen.errors import InputError
from tiltgen.explicit.mpqp import MPQP

XA_NAMES = X_NAMES + XA_NAMES_INTEGRAL


@dataclass(frozen=True)
class CondensedMPC:
    """The condensed MPC as the mp-QP  min 1/2 z'Hz + (F x_a)'z  s.t.  G z <= W + E x_a  over the
    box theta_lb <= x_a <= theta_ub, after redundancy removal over the box.

    ``qp`` is the full hard QP of eq. (11)-(16) (z = u_hat), ``rows`` the indices of its rows
    that survive the redundancy removal (G, W, E hold them scaled). With ``soft`` (see
    :mod:`tiltgen.design.soft_constraints`) z = (u_hat, s) and the state rows carry the slack;
    without, z = u_hat and ``H``, ``F`` are those of ``qp``. ``F`` is (nz, 24).
    """

    qp: CondensedQP
    rows: np.ndarray
    H: np.ndarray
    F: np.ndarray
    G: np.ndarray
    W: np.ndarray
    E: np.ndarray
    theta_lb: np.ndarray
    theta_ub: np.ndarray
    bounds: ErrorBounds
    soft: SoftConstraints | None

    def mpqp(self, meta: dict | None = None) -> MPQP:
        """The solver-neutral form: min 1/2 z'Hz + (F theta)'z s.t. G z <= W + E theta."""
        moves = self.qp.H.shape[0] // NU
        z_names = [f"{n}[{j}]" for j in range(moves) for n in U_NAMES]
        soft = {}
        if self.soft is not None:
            z_names.append("s (slack)")
            soft = {
                "soft": {
                    "slack": len(z_names) - 1,
                    "rho": self.soft.rho,
                    "kappa": self.soft.kappa,
                    "rows": self.soft.rows.tolist(),
                }
            }
        return MPQP(
            H=self.H,
            F=self.F,
            G=self.G,
            w=self.W,
            S=self.E,
            theta_lb=self.theta_lb,
            theta_ub=self.theta_ub,
            meta={
                "theta_names": list(XA_NAMES),
                "z_names": z_names,
                "constraints_before_reduction": len(self.qp.W),
                **soft,
                **(meta or {}),
            },
        )


def prediction_matrices(
    A: np.ndarray, B: np.ndarray, N: int, M: int
) -> tuple[np.ndarray, np.ndarray]:
    """P and Q of eq. (8): block (i, j) of P is A^(i-j) B for i >= j (x(k+i+1) from u(k+j))."""
    n, m = B.shape
    powers = [np.eye(n)]
    for _ in range(N):
        powers.append(A @ powers[-1])
    P = np.zeros((N * n, M * m))
    for i in range(N):
        for j in range(min(i + 1, M)):
            P[i * n : (i + 1) * n, j * m : (j + 1) * m] = powers[i - j] @ B
    Q = np.vstack(powers[1:])
    return P, Q


class InfeasibleDesignError(InputError):
    """The reference itself leaves a bound of eq. (13) or (14): no error state is feasible."""


def lap_times(reference: Reference, samples: int = 4001) -> np.ndarray:
    """A grid over one lap of the periodic reference."""
    return np.linspace(0.0, 2 * np.pi / reference.spec.omega, samples)


def first_excursion(
    values: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> tuple[int, int, str] | None:
    """The first sample ``(k, j)`` of ``values`` (samples x entries) not strictly inside
    ``(lower[j], upper[j])`` and which side it leaves by ("below" or "above"); None if none."""
    low = values <= lower
    bad = low | (values >= upper)
    if not bad.any():
        return None
    k, j = (int(v) for v in np.argwhere(bad)[0])
    return k, j, "below" if low[k, j] else "above"


def error_bounds(config: Config, reference: Reference) -> ErrorBounds:
    """Eq. (13)-(14): the limits minus the reference's extremes over one lap.

    Raises:
        InfeasibleDesignError: the reference's own input u_r(t) or state x_sr(t) is not strictly
            inside the actuator or state bounds at some instant (then u_tilde = 0 is not
            feasible there and the explicit law has nothing to work with), naming the bound and
            the instant.
    """
    t = lap_times(reference)
    x_sr, u_r = reference(t)
    limits = (
        (u_r, config.vehicle.u_min, config.vehicle.u_max, U_NAMES, "vehicle.u_min/u_max", "needs"),
        (x_sr, config.mpc.state_min, config.mpc.state_max, X_NAMES, "mpc.state_min/max", "puts"),
    )
    for values, lower, upper, names, where, verb in limits:
        found = first_excursion(values, np.asarray(lower), np.asarray(upper))
        if found is not None:
            k, j, side = found
            bound = lower[j] if side == "below" else upper[j]
            raise InfeasibleDesignError(
                f"design infeasible: the reference {verb} {names[j]} = {values[k, j]:.6g} at "
                f"t = {t[k]:.3g} s, {side} its bound {bound:.6g} ({where}[{j}])"
            )
    return ErrorBounds(
        u_tilde_min=np.asarray(config.vehicle.u_min) - u_r.min(axis=0),
        u_tilde_max=np.asarray(config.vehicle.u_max) - u_r.max(axis=0),
        x_tilde_min=np.asarray(config.mpc.state_min) - x_sr.min(axis=0),
        x_tilde_max=np.asarray(config.mpc.state_max) - x_sr.max(axis=0),
    )


def remove_redundant(
    G: np.ndarray,
    W: np.ndarray,
    E: np.ndarray,
    theta_lb: np.ndarray,
    theta_ub: np.ndarray,
    tol: float = 1e-9,
) -> np.ndarray:
    """Indices of the rows of G u <= W + E x that are not implied by the others and the box.

    A row is redundant if max g_i'u - e_i'x over the remaining rows and the box does not exceed
    w_i; rows are tested one at a time against those still kept, so duplicates keep one copy.
    """
    n_u = G.shape[1]
    A = np.hstack([G, -E])  # in (u, x) space
    bounds = [(None, None)] * n_u + list(zip(theta_lb, theta_ub, strict=True))
    keep = np.ones(len(W), dtype=bool)
    for i in range(len(W)):
        keep[i] = False
        others = np.flatnonzero(keep)
        result = scipy.optimize.linprog(
            -A[i], A_ub=A[others], b_ub=W[others], bounds=bounds, method="highs"
        )
        # Unbounded or larger than w_i: the row cuts the set, keep it.
        keep[i] = result.status == 3 or (
            result.status == 0 and -result.fun > W[i] + tol * (1 + abs(W[i]))
        )
    return np.flatnonzero(keep)


@dataclass(frozen=True)
class ErrorBounds:
    """Bounds on the input errors (eq. (13)) and on the state errors x_s - x_sr (eq. (14))."""

    u_tilde_min: np.ndarray
    u_tilde_max: np.ndarray
    x_tilde_min: np.ndarray
    x_tilde_max: np.ndarray


@dataclass(frozen=True)
class CondensedQP:
    """Eq. (11)-(16) for one model (A_z, B_z): cost and all constraints, before any reduction."""

    P: np.ndarray
    Q: np.ndarray
    W_y: np.ndarray
    W_u: np.ndarray
    H: np.ndarray
    F: np.ndarray
    Y: np.ndarray
    G: np.ndarray
    W: np.ndarray
    E: np.ndarray

    def cost(self, u_hat: np.ndarray, x_a: np.ndarray) -> float:
        """J of eq. (11) for an input-error sequence and an initial error."""
        return float(u_hat @ self.H @ u_hat + 2 * x_a @ self.F @ u_hat + x_a @ self.Y @ x_a)


def condensed_qp(
    A_z: np.ndarray,
    B_z: np.ndarray,
    N: int,
    M: int,
    Sigma_rho: np.ndarray,
    Sigma_lambda: np.ndarray,
    L: np.ndarray,
    bounds: ErrorBounds,
) -> CondensedQP:
    """The condensed QP of eq. (8)-(16) for the model (A_z, B_z) and terminal cost L."""
    P, Q = prediction_matrices(A_z, B_z, N, M)
    n = A_z.shape[0]
    W_y = np.kron(np.eye(N), Sigma_rho)
    W_y[-n:, -n:] = L
    W_u = np.kron(np.eye(M), Sigma_lambda)
    H = P.T @ W_y @ P + W_u
    n_s = len(bounds.x_tilde_max)  # the integral states are not bounded
    bounded = np.concatenate([np.arange(k * n, k * n + n_s) for k in range(N)])
    P_s, Q_s = P[bounded], Q[bounded]
    I_u = np.eye(P.shape[1])
    m = P.shape[1] // len(bounds.u_tilde_max)
    return CondensedQP(
        P=P,
        Q=Q,
        W_y=W_y,
        W_u=W_u,
        H=0.5 * (H + H.T),
        F=Q.T @ W_y @ P,
        Y=Q.T @ W_y @ Q,
        G=np.vstack([I_u, -I_u, P_s, -P_s]),
        W=np.concatenate(
            [
                np.tile(bounds.u_tilde_max, m),
                -np.tile(bounds.u_tilde_min, m),
                np.tile(bounds.x_tilde_max, N),
                -np.tile(bounds.x_tilde_min, N),
            ]
        ),
        E=np.vstack([np.zeros((2 * P.shape[1], n)), -Q_s, Q_s]),
    )


def condense(
    config: Config, error_model: ErrorModel, terminal: TerminalCost, reference: Reference
) -> CondensedMPC:
    """Build eq. (8)-(16) for the nominal model A_bar_z (eq. (7)) and reduce the constraints."""
    mpc = config.mpc
    bounds = error_bounds(config, reference)
    qp = condensed_qp(
        error_model.A_bar_z,
        error_model.B_z,
        mpc.horizon,
        mpc.control_horizon,
        mpc.Sigma_rho,
        mpc.Sigma_lambda,
        terminal.L,
        bounds,
    )
    half = np.asarray(mpc.parameter_box)
    keep = remove_redundant(qp.G, qp.W, qp.E, -half, half)
    G, W, E = unit_rows(qp.G[keep], qp.W[keep], qp.E[keep])
    H, F, soft = qp.H, qp.F.T, None
    if mpc.soft_constraints:
        state_rows = keep >= 2 * qp.H.shape[0]  # below them: the input rows of eq. (13)
        rho = mpc.slack_weight or exact_penalty_weight(H, F, G, W, E, state_rows, half)
        H, F, G, W, E, soft = soften(H, F, G, W, E, state_rows, rho)
    return CondensedMPC(
        qp=qp,
        rows=keep,
        H=H,
        F=F,
        G=G,
        W=W,
        E=E,
        theta_lb=-half,
        theta_ub=half,
        bounds=bounds,
        soft=soft,
    )


def unit_rows(
    G: np.ndarray, W: np.ndarray, E: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows of G u <= W + E x scaled to unit norm in (u, x): the predicted-state rows span
    eight orders of magnitude, and a softened row's slack is then a distance."""
    scale = 1.0 / np.linalg.norm(np.hstack([G, E]), axis=1)
    return G * scale[:, None], W * scale, E * scale[:, None]
