"""Error model of eq. (3)-(7): Jacobians, augmentation, discretisation, stabilisability."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from tiltgen.design.error_model import (
    NA,
    TRACKED,
    StabilizabilityError,
    augment,
    build_error_model,
    discretize,
    linearize,
    ltv_model,
    uncontrollable_modes,
)
from tiltgen.design.model import NU, NX, p_nominal


def test_jacobians_match_finite_differences(model, hover):
    rng = np.random.default_rng(0)
    x = hover.x_s + rng.normal(scale=0.1, size=NX)
    u = hover.u + rng.normal(scale=0.5, size=NU)
    A, B = linearize(model, x, u)

    def f(xx, uu):
        return np.array(model.f(xx, uu, p_nominal())).ravel()

    h = 1e-6
    A_fd = np.column_stack([(f(x + h * e, u) - f(x - h * e, u)) / (2 * h) for e in np.eye(NX)])
    B_fd = np.column_stack([(f(x, u + h * e) - f(x, u - h * e)) / (2 * h) for e in np.eye(NU)])
    assert np.abs(A - A_fd).max() <= 1e-5 * max(1.0, np.abs(A).max())
    assert np.abs(B - B_fd).max() <= 1e-5 * max(1.0, np.abs(B).max())


def test_augmentation_and_euler_discretisation(model, hover):
    A, B = linearize(model, hover.x_s, hover.u)
    A_a, B_a = augment(A, B)
    assert A_a.shape == (NA, NA) and B_a.shape == (NA, NU)
    # The integral states integrate the x, y, z, psi errors (eq. (4)-(5)) and nothing else.
    expected = np.zeros((4, NA))
    expected[np.arange(4), TRACKED] = 1.0
    assert np.array_equal(A_a[NX:], expected)
    assert not B_a[NX:].any()
    T = 0.01
    A_z, B_z = discretize(A_a, B_a, T)
    assert np.allclose(A_z, np.eye(NA) + T * A_a) and np.allclose(B_z, T * B_a)


def test_default_error_model_is_stabilisable_with_vertex_models(design):
    em = design.error_model
    assert em.uncontrollable_modes.size == 0
    assert em.vertices.shape == (8, NA, NA)
    # The vertices differ from the nominal model only through the thrust needed for the
    # reference acceleration, so they are close to it, yet not equal.
    spread = np.abs(em.vertices - em.A_bar_z).max()
    assert 0 < spread < 0.05


def test_ltv_model_at_hover_point_of_reference_matches_linearisation(design):
    """At t = 0 the LTV model is the Jacobian at (x_sr(0), u_r(0)), augmented and discretised."""
    d = design
    A_z = np.array(ltv_model(d.model, d.reference, d.config.mpc.period)(0.0))
    x_sr, u_r = d.reference(0.0)
    expected, _ = discretize(*augment(*linearize(d.model, x_sr, u_r)), d.config.mpc.period)
    assert np.allclose(A_z, expected, atol=1e-12)


def test_uncontrollable_unstable_mode_is_reported():
    A = np.diag([1.2, 0.5])
    B = np.array([[0.0], [1.0]])
    assert uncontrollable_modes(A, B) == pytest.approx([1.2])
    assert uncontrollable_modes(A, np.array([[1.0], [0.0]])) == pytest.approx([0.5])


def test_model_without_servo_torques_is_rejected(model, design):
    """Without servo torques the tilt angles are uncontrollable integrators: not stabilisable."""
    x, u, p = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", 11)
    no_servo = ca.Function("f", [x, u, p], [model.f(x, u * ca.DM([1, 1, 0, 0]), p)])
    broken = dataclasses.replace(model, f=no_servo)
    with pytest.raises(StabilizabilityError, match="not stabilisable"):
        build_error_model(broken, design.reference, design.config.mpc.period)
