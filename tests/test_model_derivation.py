"""Independent check of the Euler-Lagrange derivation in ``tiltgen.design.model``.

Everything here is rebuilt in numpy from the physical description of the vehicle (body poses
only), never from the model's velocity formulas: linear and angular velocities come from central
finite differences of each body's world pose along q(s) = q + s dq, and the equations of motion,
the input matrix and the mass scaling are then compared against the CasADi model. A wrong sign
in a rotation, a Jacobian or an input term makes one of these comparisons fail.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from tiltgen.design.config import PRESETS, VehicleParams, load_config
from tiltgen.design.model import NQ, NU, build_model, p_nominal

# Central-difference step along q(s) = q + s dq for velocities: truncation ~ h^2 |dq|^2 ~ 1e-8
# relative, rounding ~ 1e-16 / h ~ 1e-12, both far below the tolerances below.
H_VEL = 1e-4
N_SAMPLES = 20


@pytest.fixture(scope="module", params=PRESETS)
def params(request) -> VehicleParams:
    """Each shipped preset, so a different load mass cannot hide an error."""
    return load_config(preset=request.param).vehicle


@pytest.fixture(scope="module")
def model(params):
    return build_model(params)


def rot_x(a: float) -> np.ndarray:
    """Right-handed elementary rotation about x."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Right-handed elementary rotation about y."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Right-handed elementary rotation about z."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def vee(S: np.ndarray) -> np.ndarray:
    """The vector of the skew-symmetric part of S (inverse of the hat map)."""
    A = 0.5 * (S - S.T)
    return np.array([A[2, 1], A[0, 2], A[1, 0]])


def poses(params: VehicleParams, q: np.ndarray, mass_scale: float = 1.0) -> list[tuple]:
    """(mass, CoM world position, world rotation, inertia in own frame) of the four bodies.

    Order: main body, right rotor group, left rotor group, load.
    """
    xi = q[0:3]
    phi, theta, psi, alpha_r, alpha_l, gamma_1, gamma_2 = q[3:10]
    beta = params.cant_angle
    R = rot_z(psi) @ rot_y(theta) @ rot_x(phi)
    R_right = R @ rot_x(-beta) @ rot_y(alpha_r)
    R_left = R @ rot_x(beta) @ rot_y(alpha_l)
    R_load = R @ rot_x(gamma_1) @ rot_y(gamma_2)
    body, right, left, load = params.body, params.rotor_right, params.rotor_left, params.load
    return [
        (mass_scale * body.mass, xi + R @ np.array(body.com), R, np.array(body.inertia)),
        (mass_scale * right.mass, xi + R @ np.array(right.com), R_right, np.array(right.inertia)),
        (mass_scale * left.mass, xi + R @ np.array(left.com), R_left, np.array(left.inertia)),
        (load.mass, xi + R_load @ np.array([0, 0, -load.length]), R_load, np.array(load.inertia)),
    ]


def velocities(params: VehicleParams, q: np.ndarray, dq: np.ndarray) -> list[tuple]:
    """(world linear velocity, body-frame angular velocity) of each body, by central differences
    of its pose along q(s) = q + s dq at s = 0."""
    plus = poses(params, q + H_VEL * dq)
    minus = poses(params, q - H_VEL * dq)
    centre = poses(params, q)
    out = []
    for (_, p_p, R_p, _), (_, p_m, R_m, _), (_, _, R_0, _) in zip(plus, minus, centre, strict=True):
        v = (p_p - p_m) / (2 * H_VEL)
        omega = vee(R_0.T @ (R_p - R_m) / (2 * H_VEL))
        out.append((v, omega))
    return out


def kinetic_potential(
    params: VehicleParams, q: np.ndarray, dq: np.ndarray, mass_scale: float = 1.0
) -> tuple[float, float]:
    """K = sum 1/2 m v'v + 1/2 w' I w and P = g sum m p_z over the four bodies."""
    K = P = 0.0
    bodies = poses(params, q, mass_scale)
    for (m, p, _, inertia), (v, omega) in zip(bodies, velocities(params, q, dq), strict=True):
        K += 0.5 * m * v @ v + 0.5 * omega @ inertia @ omega
        P += params.gravity * m * p[2]
    return K, P


def lagrangian(params: VehicleParams, q: np.ndarray, dq: np.ndarray) -> float:
    """L = K - P at the nominal mass."""
    K, P = kinetic_potential(params, q, dq)
    return K - P


def random_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Positions within +-1 m, angles within +-1 rad, rates within +-2."""
    return rng.uniform(-1, 1, NQ), rng.uniform(-2, 2, NQ)


def unit(k: int) -> np.ndarray:
    """The k-th coordinate vector of R^NQ."""
    e = np.zeros(NQ)
    e[k] = 1.0
    return e


def test_lagrangian_and_energy_match_numpy_bodies(params, model):
    rng = np.random.default_rng(20240611)
    p = p_nominal()
    for _ in range(N_SAMPLES):
        q, dq = random_state(rng)
        K, P = kinetic_potential(params, q, dq)
        L_model = float(model.lagrangian(q, dq, p))
        E_model = float(model.energy(np.concatenate((q, dq)), p))
        # K and P are compared through both K - P and K + P so neither can hide in the other.
        scale = abs(K) + abs(P)
        assert abs(L_model - (K - P)) <= 1e-7 * scale, (q, dq, L_model, K - P)
        assert abs(E_model - (K + P)) <= 1e-7 * scale, (q, dq, E_model, K + P)


# Steps for the nested differences of the Euler-Lagrange residual. K is quadratic in dq (up to the
# O(H_VEL^2) velocity error), so the dq-step can be large, which keeps the rounding noise small
# before it is divided again by the time step. Observed error <~ 1e-8 of |tau| (200 samples), so
# the tolerance of 1e-6 leaves margin yet still sees the cant angle's 5 deg sign (~3e-5).
H_DQ = 0.5
H_T = 1e-4
H_Q = 1e-5


def central_gradient(fn: Callable[[np.ndarray], float], x: np.ndarray, h: float) -> np.ndarray:
    """Gradient of the scalar fn at x by central differences with step h."""
    return np.array([(fn(x + h * unit(k)) - fn(x - h * unit(k))) / (2 * h) for k in range(x.size)])


def momentum(params: VehicleParams, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """dL/d dq by central differences in each rate."""
    return central_gradient(lambda v: lagrangian(params, q, v), dq, H_DQ)


def euler_lagrange_torque(
    params: VehicleParams, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray
) -> np.ndarray:
    """d/dt(dL/d dq) - dL/dq along q(t) = q + dq t + 1/2 ddq t^2, all by central differences."""

    def momentum_at(t: float) -> np.ndarray:
        return momentum(params, q + dq * t + 0.5 * ddq * t**2, dq + ddq * t)

    dp_dt = (momentum_at(H_T) - momentum_at(-H_T)) / (2 * H_T)
    dL_dq = central_gradient(lambda x: lagrangian(params, x, dq), q, H_Q)
    return dp_dt - dL_dq


def test_equations_of_motion_match_euler_lagrange_residual(params, model):
    rng = np.random.default_rng(7)
    for _ in range(N_SAMPLES):
        q, dq = random_state(rng)
        ddq = rng.uniform(-2, 2, NQ)
        tau_fd = euler_lagrange_torque(params, q, dq, ddq)
        M, C, G = np.array(model.M(q)), np.array(model.C(q, dq)), np.array(model.G(q)).ravel()
        tau_model = M @ ddq + C @ dq + G
        err = np.linalg.norm(tau_model - tau_fd)
        assert err <= 1e-6 * np.linalg.norm(tau_fd), (q, dq, ddq, tau_model, tau_fd)


def input_matrix(params: VehicleParams, q: np.ndarray) -> np.ndarray:
    """B(q) by virtual work: thrust at each rotor joint, rotor reaction torque, servo torques."""
    # Velocities are linear in dq, so the columns of the position Jacobian J_p (wrt q) and of the
    # angular velocity Jacobian J_w (wrt dq) are the velocities at unit rates e_k.
    unit_velocities = [velocities(params, q, unit(k)) for k in range(NQ)]
    k_ratio = params.drag_coefficient / params.thrust_coefficient
    bodies = poses(params, q)
    B = np.zeros((NQ, NU))
    # (input column, body index, lambda: drag reaction sign, tilt coordinate)
    for column, i, lam, tilt in ((0, 1, +1.0, 6), (1, 2, -1.0, 7)):
        R_i = bodies[i][2]
        axis = R_i @ np.array([0.0, 0.0, 1.0])
        J_p = np.column_stack([vel[i][0] for vel in unit_velocities])
        J_w = np.column_stack([R_i @ vel[i][1] for vel in unit_velocities])  # world frame
        B[:, column] = J_p.T @ axis + J_w.T @ (lam * k_ratio * axis)
        # The servo torque acts equally and oppositely on body and rotor about the tilt axis, so
        # its virtual work is tau times the relative rotation rate: alpha_i only.
        B[tilt, column + 2] = 1.0
    return B


def test_input_matrix_matches_virtual_work(params, model):
    rng = np.random.default_rng(11)
    for _ in range(N_SAMPLES):
        q, _ = random_state(rng)
        B_fd = input_matrix(params, q)
        B_model = np.array(model.B(q))
        # Each column against its own norm: the drag-torque share of a thrust column is small
        # (k_tau/b = 0.018 m against ~0.28 m lever arms), so a wrong lambda is still ~4% of it.
        for j in range(NU):
            err = np.linalg.norm(B_model[:, j] - B_fd[:, j])
            assert err <= 1e-7 * np.linalg.norm(B_fd[:, j]), (q, j, B_model[:, j], B_fd[:, j])


def test_state_derivative_is_equation_one(model):
    rng = np.random.default_rng(3)
    for _ in range(N_SAMPLES):
        q, dq = random_state(rng)
        u = rng.uniform([0, 0, -2, -2], [15, 15, 2, 2])
        F_ext = rng.uniform(-1, 1, NQ)
        M, C, G = np.array(model.M(q)), np.array(model.C(q, dq)), np.array(model.G(q)).ravel()
        B = np.array(model.B(q))
        ddq = np.linalg.solve(M, B @ u + F_ext - (C + model.Psi) @ dq - G)
        f = np.array(model.f(np.concatenate((q, dq)), u, p_nominal(F_ext=F_ext))).ravel()
        np.testing.assert_array_equal(f[:NQ], dq)
        np.testing.assert_allclose(f[NQ:], ddq, rtol=1e-9, atol=1e-9 * np.abs(ddq).max())


def test_mass_scale_scales_tiltrotor_bodies_only(params, model):
    rng = np.random.default_rng(5)
    scale = 1.3
    for _ in range(N_SAMPLES):
        q, dq = random_state(rng)
        zero = np.zeros(NQ)
        # At rest L = -P: the change must be 0.3 of the potential of body and rotors, not the load.
        P_tiltrotor = sum(params.gravity * m * p[2] for m, p, _, _ in poses(params, q)[:3])
        L_scaled, L_nominal = (model.lagrangian(q, zero, p_nominal(k)) for k in (scale, 1.0))
        dL = float(L_scaled - L_nominal)
        assert dL == pytest.approx(-(scale - 1) * P_tiltrotor, rel=1e-9, abs=1e-12)
        # In motion the scaled masses enter K too (inertias stay as configured).
        K, P = kinetic_potential(params, q, dq, mass_scale=scale)
        L_model = float(model.lagrangian(q, dq, p_nominal(scale)))
        assert abs(L_model - (K - P)) <= 1e-7 * (abs(K) + abs(P))
