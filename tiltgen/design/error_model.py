"""Linear error model around the reference (paper section 3, eq. (3)-(7)).

A(t) = df/dx_s and B = df/du at (x_sr(t), u_r(t)) (eq. (3)); the state is augmented with the
integrals of the x, y, z and psi errors (eq. (4)-(5)) and Euler-discretised,
A_z = I + A_a T and B_z = B_a T (eq. (6); the paper's "I - A T" is a sign typo).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from tiltgen.design.model import NQ, NU, NX, TiltrotorModel, p_nominal
from tiltgen.design.reference import Reference
from tiltgen.errors import InputError

TRACKED = (0, 1, 2, 5)
"""Indices in x_s of the tracked outputs x, y, z, psi (the rows of the paper's output matrix C)."""
NA = NX + len(TRACKED)
XA_NAMES_INTEGRAL = ("int_x", "int_y", "int_z", "int_psi")


class StabilizabilityError(InputError):
    """(A_bar_z, B_z) has an unstable mode that the inputs cannot reach."""


@dataclass(frozen=True)
class ErrorModel:
    """Discrete augmented error model of eq. (6)-(7) with the vertex models of section 4.

    ``A_bar_z``: nominal model at hover (zero reference acceleration), (24, 24);
    ``B_z``: (24, 4); ``vertices``: A_z at the extreme reference accelerations, (n_v, 24, 24).
    """

    T: float
    A_bar_z: np.ndarray
    B_z: np.ndarray
    vertices: np.ndarray
    uncontrollable_modes: np.ndarray  # eigenvalues of A_bar_z that B_z cannot move (PBH test)


def output_matrix() -> np.ndarray:
    """The paper's C of eq. (3): the tracked outputs x, y, z, psi of x_s."""
    C = np.zeros((len(TRACKED), NX))
    C[np.arange(len(TRACKED)), TRACKED] = 1.0
    return C


def linearize(
    model: TiltrotorModel, x_s: np.ndarray, u: np.ndarray, p: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (3): the Jacobians A = df/dx_s, B = df/du at (x_s, u), (20, 20) and (20, 4)."""
    x, uu, pp = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", len(p_nominal()))
    f = model.f(x, uu, pp)
    jacobians = ca.Function("jacobians", [x, uu, pp], [ca.jacobian(f, x), ca.jacobian(f, uu)])
    A, B = jacobians(x_s, u, p_nominal() if p is None else p)
    return np.array(A), np.array(B)


def augment(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (4)-(5): A_a = [[A, 0], [C, 0]], B_a = [[B], [0]] with the integral states last."""
    n_i = len(TRACKED)
    A_a = np.block([[A, np.zeros((NX, n_i))], [output_matrix(), np.zeros((n_i, n_i))]])
    B_a = np.vstack([B, np.zeros((n_i, B.shape[1]))])
    return A_a, B_a


def discretize(A_a: np.ndarray, B_a: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (6): forward Euler, A_z = I + A_a T, B_z = B_a T."""
    return np.eye(A_a.shape[0]) + A_a * T, B_a * T


def uncontrollable_modes(A: np.ndarray, B: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Eigenvalues lambda of A with rank [A - lambda I, B] < n (Popov-Belevitch-Hautus)."""
    n = A.shape[0]
    modes = []
    for lam in np.linalg.eigvals(A):
        s = np.linalg.svd(np.hstack([A - lam * np.eye(n), B]), compute_uv=False)
        if s[-1] <= tol * s[0]:
            modes.append(lam)
    return np.array(modes)


def _hover_input(model: TiltrotorModel, q: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """u_r of section 3 with zero velocity and reference acceleration ``acc`` on (x, y, z)."""
    ddq = np.zeros(NQ)
    ddq[:3] = acc
    Bq = np.array(model.B(q))
    tau = np.array(model.M(q)) @ ddq + np.array(model.G(q)).ravel()
    return np.linalg.lstsq(Bq, tau, rcond=None)[0]


def ltv_model(model: TiltrotorModel, reference: Reference, T: float) -> ca.Function:
    """t -> A_z(t) of eq. (6): the augmented, discretised Jacobian at (x_sr(t), u_r(t)).

    This is the time-varying model of the LTV MPC of Andrade et al. (2016); B_z does not vary.
    """
    t = ca.SX.sym("t")
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    A = ca.Function("A", [x, u], [ca.jacobian(model.f(x, u, ca.DM(p_nominal())), x)])
    x_sr, u_r, _ = reference.function(t)
    A_t = A(x_sr, u_r)
    n_i = len(TRACKED)
    A_a = ca.vertcat(
        ca.horzcat(A_t, ca.DM.zeros(NX, n_i)), ca.horzcat(output_matrix(), ca.DM.zeros(n_i, n_i))
    )
    return ca.Function("A_z", [t], [ca.DM.eye(NA) + A_a * T], ["t"], ["A_z"])


def build_error_model(model: TiltrotorModel, reference: Reference, T: float) -> ErrorModel:
    """Nominal A_bar_z at hover and the vertex models over the box of reference accelerations.

    Raises:
        StabilizabilityError: if (A_bar_z, B_z) is not stabilisable.
    """
    q_star = reference.equilibrium.q
    x_star = np.concatenate((q_star, np.zeros(NQ)))

    def discrete_at(acc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        A, B = linearize(model, x_star, _hover_input(model, q_star, acc))
        return discretize(*augment(A, B), T)

    A_bar_z, B_z = discrete_at(np.zeros(3))
    acc_lo, acc_hi = reference.acceleration_bounds()
    vertices = np.array(
        [discrete_at(np.array(v))[0] for v in itertools.product(*zip(acc_lo, acc_hi, strict=True))]
    )
    modes = uncontrollable_modes(A_bar_z, B_z)
    unstable = modes[np.abs(modes) >= 1.0 - 1e-12]
    if unstable.size:
        raise StabilizabilityError(
            f"(A_bar_z, B_z) is not stabilisable: uncontrollable modes {np.round(unstable, 6)}"
        )
    return ErrorModel(T=T, A_bar_z=A_bar_z, B_z=B_z, vertices=vertices, uncontrollable_modes=modes)
