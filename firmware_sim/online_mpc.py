"""The online MPC the paper compares against: the condensed QP of eq. (15)-(16) solved at every
control period with DAQP (a dual active-set solver, exact and built for embedded use).

Two variants: ``nominal`` solves exactly the mp-QP that the explicit solver partitions (the nominal
model A_bar_z, reduced constraints); ``ltv`` re-condenses at every step with A_z(k) linearised at
the current reference (Andrade et al. 2016), with all constraints of eq. (16).

Status codes (``OnlineMPC.status``, one per call) are the firmware's
(:class:`~tiltgen.firmware.status.FirmwareStatus`), so that the two controllers' logs compare:
  OK (0)           the QP was solved; u_tilde is its first move.
  OUTSIDE (-1)     no input meets the constraints at this state: u_tilde falls back to the
                   terminal gain, u_tilde = K x_a clamped to the input-error bounds of eq. (13).
  NONFINITE (-2)   the error state has NaN or Inf entries: u_tilde = 0 (feed-forward only).
  UNCERTIFIED (-3) the QP solver stopped without a solution (e.g. cycling): the same fallback as
                   OUTSIDE.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from tiltgen.design.condense import CondensedMPC, condensed_qp, unit_rows
from tiltgen.design.config import MPCSettings
from tiltgen.design.model import NU
from tiltgen.design.soft_constraints import soften
from tiltgen.design.terminal_cost import TerminalCost
from tiltgen.explicit.checked_daqp import CheckedQP
from tiltgen.explicit.qp import ReferenceQP
from tiltgen.firmware.status import FirmwareStatus

#: DAQP's primal tolerance here (its default, 1e-6, let the soft tiltrotor QP's nearly parallel
#: rows through with u off by up to 1.4e-2 where the exact solution is known to 1e-12).
PRIMAL_TOL = 1e-9


def checked_qp(H: np.ndarray, G: np.ndarray) -> CheckedQP:
    """min 1/2 z'Hz + f'z s.t. G z <= b by DAQP, checked as the explicit solver checks its QPs
    (the reference solver, set up on its first use, where DAQP fails)."""
    H, G = np.array(H), np.array(G)
    return CheckedQP(H, G, lambda: ReferenceQP(H, G), daqp_tol=PRIMAL_TOL)


def solve_condensed(
    qp: CheckedQP, f: np.ndarray, b: np.ndarray
) -> tuple[np.ndarray | None, FirmwareStatus]:
    """The :func:`checked_qp` ``qp`` at ``f, b``: (z, OK), (None, OUTSIDE) if the QP is
    infeasible, (None, UNCERTIFIED) if neither solver certifies a solution."""
    try:
        sol = qp.solve(f, b)
    except RuntimeError:
        return None, FirmwareStatus.UNCERTIFIED
    return (None, FirmwareStatus.OUTSIDE) if sol is None else (sol.z, FirmwareStatus.OK)


@dataclass
class OnlineMPC:
    """u_tilde(x_a, t) from the condensed QP solved online; ``ltv``: t -> A_z(t) (LTV variant)."""

    condensed: CondensedMPC
    terminal: TerminalCost
    settings: MPCSettings
    B_z: np.ndarray
    ltv: ca.Function | None = None
    status: list[FirmwareStatus] = field(default_factory=list)

    def __post_init__(self) -> None:
        # The nominal QP's H and G never change: one checked QP for the whole flight.
        self._nominal = checked_qp(self.condensed.H, self.condensed.G) if self.ltv is None else None

    def fallback(self, x_a: np.ndarray) -> np.ndarray:
        bounds = self.condensed.bounds
        return np.clip(self.terminal.K @ x_a, bounds.u_tilde_min, bounds.u_tilde_max)

    def __call__(self, x_a: np.ndarray, t: float) -> np.ndarray:
        if not np.all(np.isfinite(x_a)):
            self.status.append(FirmwareStatus.NONFINITE)
            return np.zeros(NU)
        c = self.condensed
        if self._nominal is not None:
            qp, F, W, E = self._nominal, c.F, c.W, c.E
        else:
            s = self.settings
            qp = condensed_qp(
                np.array(self.ltv(t)),
                self.B_z,
                s.horizon,
                s.control_horizon,
                s.Sigma_rho,
                s.Sigma_lambda,
                self.terminal.L,
                c.bounds,
            )
            H, F = qp.H, qp.F.T
            G, W, E = unit_rows(qp.G, qp.W, qp.E)
            if c.soft is not None:  # the nominal design's penalty, on all rows of eq. (16)
                state_rows = np.arange(W.size) >= 2 * H.shape[0]
                H, F, G, W, E, _ = soften(H, F, G, W, E, state_rows, c.soft.rho)
            qp = checked_qp(H, G)
        z, status = solve_condensed(qp, F @ x_a, W + E @ x_a)
        self.status.append(status)
        return self.fallback(x_a) if z is None else z[:NU]
