"""Properties of eq. (1)-(2) that a wrong sign or a missing term would break."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from tiltgen.design.model import NQ, p_nominal

RNG_SEEDS = range(10)


def random_state(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = np.concatenate((rng.uniform(-2, 2, 3), rng.uniform(-1.2, 1.2, 7)))
    return q, rng.uniform(-3, 3, NQ)


@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_inertia_matrix_is_symmetric_positive_definite(model, seed):
    q, _ = random_state(seed)
    M = np.array(model.M(q))
    assert np.array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0


@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_M_dot_minus_2C_is_skew_symmetric(model, seed):
    q, dq = random_state(seed)
    qs, dqs = ca.SX.sym("q", NQ), ca.SX.sym("dq", NQ)
    M_dot = ca.Function("M_dot", [qs, dqs], [ca.jtimes(model.M(qs), qs, dqs)])
    N = np.array(M_dot(q, dq)) - 2 * np.array(model.C(q, dq))
    assert abs(dq @ N @ dq) <= 1e-9
    assert np.abs(N + N.T).max() <= 1e-9


def test_hover_equilibrium(model, hover):
    residual = np.abs(np.array(model.f(hover.x_s, hover.u, p_nominal()))).max()
    assert residual <= 1e-9
    phi, theta = hover.q[3], hover.q[4]
    # The rotors stand close to vertical and the load hangs vertically (reference data).
    assert hover.q[6] == pytest.approx(-theta, abs=2e-3)
    assert hover.q[8:10] == pytest.approx([-phi, -theta], abs=1e-9)
    # Thrusts carry the weight through the cant angle; no servo torque is needed.
    v = model.params
    beta = v.cant_angle
    assert (hover.u[0] + hover.u[1]) * np.cos(beta) == pytest.approx(v.total_mass * v.gravity, 1e-3)
    assert hover.u[2:] == pytest.approx([0.0, 0.0], abs=1e-9)


@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_free_fall_accelerates_at_minus_g(model, seed):
    q, _ = random_state(seed)
    x_s = np.concatenate((q, np.zeros(NQ)))
    q_ddot = np.array(model.f(x_s, np.zeros(4), p_nominal())).ravel()[NQ:]
    expected = np.zeros(NQ)
    expected[2] = -model.params.gravity
    assert q_ddot == pytest.approx(expected, abs=1e-9)


def held_body_dynamics(model, q_star, free):
    """q_ddot of the coordinates ``free`` with every other coordinate held at q_star."""

    def q_ddot(qf, dqf, tau):
        q, dq = q_star.copy(), np.zeros(NQ)
        q[free], dq[free] = qf, dqf
        M = np.array(model.M(q))[np.ix_(free, free)]
        h = np.array(model.C(q, dq)) @ dq + model.Psi @ dq + np.array(model.G(q)).ravel()
        return np.linalg.solve(M, tau - h[free])

    return q_ddot


def test_load_swing_with_body_held_has_the_pendulum_period(frictionless_model, hover):
    load = frictionless_model.params.load
    g = frictionless_model.params.gravity
    pivot_inertia = load.mass * load.length**2 + load.inertia[0][0]
    period = 2 * np.pi * np.sqrt(pivot_inertia / (load.mass * g * load.length))
    body_level = hover.q.copy()
    body_level[3:8] = 0.0
    acc = held_body_dynamics(frictionless_model, body_level, [8])

    def rhs(s: np.ndarray) -> np.ndarray:
        return np.concatenate((s[1:], acc(s[:1], s[1:], np.zeros(1))))

    # RK4 on the single free coordinate gamma_1, small amplitude; time the upward zero crossings.
    h, state, t, crossings = 1e-3, np.array([0.02, 0.0]), 0.0, []
    while len(crossings) < 4:
        k1 = rhs(state)
        k2 = rhs(state + h / 2 * k1)
        k3 = rhs(state + h / 2 * k2)
        k4 = rhs(state + h * k3)
        new = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if state[0] < 0 <= new[0]:
            crossings.append(t + h * (-state[0]) / (new[0] - state[0]))
        state, t = new, t + h
    measured = np.diff(crossings).mean()
    assert measured == pytest.approx(period, rel=1e-3)


@pytest.mark.parametrize(("column", "joint"), [(2, 6), (3, 7)])
def test_servo_torque_acts_on_its_tilt_joint_only(model, hover, column, joint):
    for seed in RNG_SEEDS:
        q, _ = random_state(seed)
        expected = np.zeros(NQ)
        expected[joint] = 1.0
        assert np.array(model.B(q))[:, column] == pytest.approx(expected, abs=1e-12)
    # With the body held at hover, a servo torque spins up only its own rotor group at t = 0+.
    tau = 0.1
    accel = held_body_dynamics(model, hover.q, [6, 7])
    forcing = np.array(model.B(hover.q)) @ hover.u
    base = forcing[[6, 7]]
    base[joint - 6] += tau
    q_ddot = accel(hover.q[[6, 7]], np.zeros(2), base)
    M = np.array(model.M(hover.q))
    assert q_ddot[joint - 6] == pytest.approx(tau / M[joint, joint], rel=1e-9)
    assert q_ddot[1 - (joint - 6)] == pytest.approx(0.0, abs=1e-12)


def test_thrust_lifts_along_the_canted_rotor_axes(model):
    q = np.zeros(NQ)
    B = np.array(model.B(q))
    beta = model.params.cant_angle
    # Right rotor (at negative y) tilts its thrust inwards (+y), the left one towards -y.
    assert B[0:3, 0] == pytest.approx([0.0, np.sin(beta), np.cos(beta)], abs=1e-12)
    assert B[0:3, 1] == pytest.approx([0.0, -np.sin(beta), np.cos(beta)], abs=1e-12)
    # Yaw at level attitude: the thrust's moment arm plus the reaction torques (lambda = +1 right,
    # -1 left) projected on the body z axis.
    k = model.params.drag_coefficient / model.params.thrust_coefficient
    x_r, x_l = model.params.rotor_right.com[0], model.params.rotor_left.com[0]
    assert B[5, 0] == pytest.approx(x_r * np.sin(beta) + k * np.cos(beta), abs=1e-12)
    assert B[5, 1] == pytest.approx(-x_l * np.sin(beta) - k * np.cos(beta), abs=1e-12)
