"""Euler-Lagrange model of the tiltrotor UAV with suspended load (paper section 2, eq. (1)):

    M(q) q_ddot + C(q, q_dot) q_dot + G(q) = B(q) u + F_drag + F_ext,    F_drag = -Psi q_dot.

Four rigid bodies: the main body (frame C_1), the right and left rotor groups (C_2, C_3), which tilt
about axes fixed in B, and the load (C_4), a rigid pendulum hinged at the origin of B.
q = [x y z phi theta psi alpha_r alpha_l gamma_1 gamma_2]; the state is x_s = [q; q_dot].

Kinematic conventions (see ``docs/model.md``):
  * inertial frame z up, gravity along -z; R = Rz(psi) Ry(theta) Rx(phi) maps B to the inertial
    frame;
  * rotor group i rotates relative to B by R_Bi = Rx(-+beta) Ry(alpha_i) (right: -beta, left:
    +beta), so it tilts about (0, cos beta, -+sin beta); thrust f_i acts along its z axis at the
    tilt joint, and its drag reaction torque lambda_i (k_tau / b) f_i along the same axis
    (lambda = +1 right, -1 left);
  * the load frame is R_BL = Rx(gamma_1) Ry(gamma_2), its centre of mass at R R_BL (0, 0, -l)
    from the origin of B.

The model parameter vector p = [mass_scale, F_ext (10)]: ``mass_scale`` multiplies the masses of
the tiltrotor's three bodies (body and rotor groups, not the load); F_ext is a generalized force
added to the right-hand side (disturbances).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import casadi as ca
import numpy as np

from tiltgen.design.config import VehicleParams

Q_NAMES = ("x", "y", "z", "phi", "theta", "psi", "alpha_r", "alpha_l", "gamma_1", "gamma_2")
U_NAMES = ("f_r", "f_l", "tau_r", "tau_l")
NQ, NU = len(Q_NAMES), len(U_NAMES)
NX = 2 * NQ
NP = 1 + NQ
X_NAMES = Q_NAMES + tuple(f"d{name}" for name in Q_NAMES)


def Rx(a: ca.SX) -> ca.SX:
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))


def Ry(a: ca.SX) -> ca.SX:
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))


def Rz(a: ca.SX) -> ca.SX:
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


def euler_rate_matrix(phi: ca.SX, theta: ca.SX) -> ca.SX:
    """W(eta) with omega_B = W(eta) eta_dot, the body angular velocity in B for ZYX angles."""
    cph, sph, cth, sth = ca.cos(phi), ca.sin(phi), ca.cos(theta), ca.sin(theta)
    return ca.vertcat(
        ca.horzcat(1, 0, -sth),
        ca.horzcat(0, cph, sph * cth),
        ca.horzcat(0, -sph, cph * cth),
    )


def p_nominal(mass_scale: float = 1.0, F_ext: np.ndarray | None = None) -> np.ndarray:
    """The model parameter vector p = [mass_scale, F_ext]."""
    F = np.zeros(NQ) if F_ext is None else np.asarray(F_ext, dtype=float).reshape(NQ)
    return np.concatenate(([mass_scale], F))


@dataclass(frozen=True)
class TiltrotorModel:
    """Compiled CasADi Functions of eq. (1); all accept numpy arrays.

    ``M(q)``, ``C(q, dq)``, ``G(q)``, ``B(q)`` are at the nominal mass; ``M_p(q, p)``,
    ``C_p(q, dq, p)`` and ``G_p(q, p)`` take the parameter vector; ``load_position(q)`` is the
    load's centre of mass in the inertial frame. ``f(x_s, u, p)`` is the state
    derivative, ``energy(x_s, p)`` the mechanical energy K + P, ``lagrangian(q, dq, p)`` K - P.
    """

    params: VehicleParams
    M: ca.Function
    C: ca.Function
    G: ca.Function
    B: ca.Function
    M_p: ca.Function
    C_p: ca.Function
    G_p: ca.Function
    f: ca.Function
    energy: ca.Function
    lagrangian: ca.Function
    load_position: ca.Function
    Psi: np.ndarray


class Body(NamedTuple):
    """One rigid body of eq. (1): its mass, CoM position in the inertial frame, angular velocity
    and inertia in its own frame."""

    mass: ca.SX
    r: ca.SX
    omega: ca.SX
    inertia: np.ndarray


def bodies(params: VehicleParams, q: ca.SX, dq: ca.SX, mass_scale: ca.SX) -> list[Body]:
    """The main body, the right and left rotor groups and the load (the mass cases scale the
    first three), in the paper's frames: B1 by ZYX Euler angles, B2 and B3 tilted by the cant
    angle and the servo angles, B4 the load pendulum."""
    xi = q[0:3]
    R = body_rotation(q)
    omega_B = euler_rate_matrix(q[3], q[4]) @ dq[3:6]
    e_y = ca.DM([0, 1, 0])
    R_B2, R_B3, R_B4 = rotor_frames(params, q)
    load_arm = ca.DM([0, 0, -params.load.length])
    return [
        Body(
            mass_scale * params.body.mass,
            xi + R @ ca.DM(params.body.com),
            omega_B,
            params.body.inertia,
        ),
        Body(
            mass_scale * params.rotor_right.mass,
            xi + R @ ca.DM(params.rotor_right.com),
            R_B2.T @ omega_B + e_y * dq[6],
            params.rotor_right.inertia,
        ),
        Body(
            mass_scale * params.rotor_left.mass,
            xi + R @ ca.DM(params.rotor_left.com),
            R_B3.T @ omega_B + e_y * dq[7],
            params.rotor_left.inertia,
        ),
        Body(
            params.load.mass,
            xi + R @ R_B4 @ load_arm,
            R_B4.T @ omega_B + Ry(q[9]).T @ ca.DM([1, 0, 0]) * dq[8] + e_y * dq[9],
            params.load.inertia,
        ),
    ]


def body_rotation(q: ca.SX) -> ca.SX:
    """Rotation from the body frame B1 to the inertial frame, ZYX Euler angles (phi, theta, psi)."""
    return Rz(q[5]) @ Ry(q[4]) @ Rx(q[3])


def rotor_frames(params: VehicleParams, q: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Rotations from B1 to the right rotor (B2), the left rotor (B3) and the load (B4)."""
    beta = params.cant_angle
    return Rx(-beta) @ Ry(q[6]), Rx(beta) @ Ry(q[7]), Rx(q[8]) @ Ry(q[9])


def input_matrix(
    params: VehicleParams, q: ca.SX, dq: ca.SX, u: ca.SX, right: Body, left: Body
) -> ca.SX:
    """B(q) of eq. (1) from the virtual work of the thrusts, the rotors' reaction torques
    (drag / thrust coefficient times the thrust, opposite senses) and the servo torques."""
    R = body_rotation(q)
    R_B2, R_B3, _ = rotor_frames(params, q)
    e_z = ca.DM([0, 0, 1])
    k_ratio = params.drag_coefficient / params.thrust_coefficient
    F_gen = (
        ca.jacobian(right.r, q).T @ (R @ R_B2 @ e_z) * u[0]
        + ca.jacobian(left.r, q).T @ (R @ R_B3 @ e_z) * u[1]
        + ca.jacobian(right.omega, dq).T @ e_z * (k_ratio * u[0])
        - ca.jacobian(left.omega, dq).T @ e_z * (k_ratio * u[1])
    )
    F_gen[6] += u[2]
    F_gen[7] += u[3]
    return ca.jacobian(F_gen, u)


def friction(params: VehicleParams) -> np.ndarray:
    """Psi of eq. (1): viscous friction on the servo joints and the load's joints."""
    Psi = np.zeros((NQ, NQ))
    Psi[6, 6] = Psi[7, 7] = params.friction_tilt
    Psi[8, 8] = Psi[9, 9] = params.friction_load
    return Psi


def build_model(params: VehicleParams) -> TiltrotorModel:
    """Derive eq. (1) symbolically from the kinetic and potential energy of the four bodies."""
    q = ca.SX.sym("q", NQ)
    dq = ca.SX.sym("dq", NQ)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", NP)
    mass_scale, F_ext = p[0], p[1:]
    parts = bodies(params, q, dq, mass_scale)

    # K = 1/2 dq' M dq with M = sum_i m_i Jv_i' Jv_i + Jw_i' I_i Jw_i (velocities are linear in dq).
    M = ca.SX.zeros(NQ, NQ)
    P = 0
    for m, r, omega, inertia in parts:
        Jv = ca.jacobian(r, q)
        Jw = ca.jacobian(omega, dq)
        M += m * (Jv.T @ Jv) + Jw.T @ ca.DM(inertia) @ Jw
        P += m * params.gravity * r[2]
    M = 0.5 * (M + M.T)
    K = 0.5 * dq.T @ M @ dq

    # Christoffel symbols of the first kind, C_kj = sum_i 1/2 (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k)
    # dq_i, collapse to C = 1/2 (dM/dt + J - J') with J = d(M dq)/dq at constant dq.
    J = ca.jacobian(M @ dq, q)
    M_dot = ca.jtimes(M, q, dq)
    C = 0.5 * (M_dot + J - J.T)
    G = ca.gradient(P, q)

    Bq = input_matrix(params, q, dq, u, parts[1], parts[2])
    Psi = friction(params)

    q_ddot = ca.solve(M, Bq @ u + F_ext - (C + Psi) @ dq - G)
    x_s = ca.vertcat(q, dq)
    p0 = ca.DM(p_nominal())

    def at_nominal(expr: ca.SX) -> ca.SX:
        return ca.substitute(expr, p, p0)

    return TiltrotorModel(
        params=params,
        M=ca.Function("M", [q], [at_nominal(M)], ["q"], ["M"]),
        C=ca.Function("C", [q, dq], [at_nominal(C)], ["q", "dq"], ["C"]),
        G=ca.Function("G", [q], [at_nominal(G)], ["q"], ["G"]),
        B=ca.Function("B", [q], [Bq], ["q"], ["B"]),
        M_p=ca.Function("M_p", [q, p], [M], ["q", "p"], ["M"]),
        C_p=ca.Function("C_p", [q, dq, p], [C], ["q", "dq", "p"], ["C"]),
        G_p=ca.Function("G_p", [q, p], [G], ["q", "p"], ["G"]),
        f=ca.Function("f", [x_s, u, p], [ca.vertcat(dq, q_ddot)], ["x_s", "u", "p"], ["dx_s"]),
        energy=ca.Function("energy", [x_s, p], [K + P], ["x_s", "p"], ["E"]),
        lagrangian=ca.Function("lagrangian", [q, dq, p], [K - P], ["q", "dq", "p"], ["L"]),
        load_position=ca.Function("load_position", [q], [parts[3].r], ["q"], ["r"]),
        Psi=Psi,
    )
