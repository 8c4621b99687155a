"""Equilibrium of the tiltrotor with suspended load (paper eq. (2)).

With q_dot* = 0, eq. (2) reduces to B(q*) u* = G(q*): ten equations in the six free angles
(phi, theta, alpha_r, alpha_l, gamma_1, gamma_2) and the four inputs, for a given position and yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from tiltgen.design.model import NQ, NU, TiltrotorModel, p_nominal
from tiltgen.errors import InputError

FREE = (3, 4, 6, 7, 8, 9)
"""Indices in q of the coordinates that settle at the equilibrium: phi, theta, alpha, gamma."""


class EquilibriumError(InputError):
    """The equilibrium solve did not converge to the required residual."""


@dataclass(frozen=True)
class Equilibrium:
    """(q*, u*) of eq. (2); ``residual`` is ||f(x_s*, u*, p)||_inf with q_dot* = 0."""

    q: np.ndarray
    u: np.ndarray
    residual: float

    @property
    def x_s(self) -> np.ndarray:
        return np.concatenate((self.q, np.zeros(NQ)))


def solve_equilibrium(
    model: TiltrotorModel,
    position: tuple[float, float, float] = (0.0, 0.0, 0.0),
    psi: float = 0.0,
    p: np.ndarray | None = None,
    tol: float = 1e-9,
) -> Equilibrium:
    """Solve eq. (2) for q* and u* with a Newton rootfinder on B(q) u - G(q) = 0.

    Raises:
        EquilibriumError: if ||f(x_s*, u*)||_inf > ``tol``.
    """
    p = p_nominal() if p is None else np.asarray(p, dtype=float)
    w = ca.SX.sym("w", len(FREE) + NU)
    q = ca.SX(NQ, 1)
    q[0:3] = ca.DM(position)
    q[5] = psi
    for k, i in enumerate(FREE):
        q[i] = w[k]
    u = w[len(FREE) :]
    residual = model.B(q) @ u + ca.DM(p[1:]) - model.G_p(q, ca.DM(p))
    solver = ca.rootfinder(
        "equilibrium",
        "newton",
        ca.Function("r", [w], [residual]),
        {"abstol": 1e-13, "max_iter": 50, "error_on_fail": False},
    )
    hover = 0.5 * model.params.total_mass * model.params.gravity
    w0 = np.zeros(len(FREE) + NU)
    w0[len(FREE) : len(FREE) + 2] = hover
    w_star = np.array(solver(w0)).ravel()
    q_star = np.array(ca.Function("q", [w], [q])(w_star)).ravel()
    u_star = w_star[len(FREE) :]
    x_s = np.concatenate((q_star, np.zeros(NQ)))
    res = float(np.abs(np.array(model.f(x_s, u_star, p))).max())
    if not res <= tol:
        raise EquilibriumError(f"equilibrium residual {res:.2e} exceeds {tol:.0e}")
    return Equilibrium(q=q_star, u=u_star, residual=res)
