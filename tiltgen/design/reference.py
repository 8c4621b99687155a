"""Reference trajectory and feed-forward input (paper section 3).

x_sr(t) = [x_r y_r z_r phi* theta* psi_r alpha_r* alpha_l* gamma_1* gamma_2* x_r' y_r' z_r' 0 .. 0]
and u_r(t) = B(q_r)^# (M(q_r) q_r'' + (C(q_r, q_r') + Psi) q_r' + G(q_r)), with the tracked
outputs (x, y, z, psi) on the circle of the configuration and the other angles at the hover
equilibrium of eq. (2).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from tiltgen.design.config import CircleReference
from tiltgen.design.equilibrium import Equilibrium
from tiltgen.design.model import NQ, TiltrotorModel


def circle(ref: CircleReference, t: ca.SX) -> tuple[tuple, tuple, tuple]:
    """Tracked outputs (x_r, y_r, z_r) of the circle and their first two time derivatives."""
    w, c, s = ref.omega, ca.cos(ref.omega * t), ca.sin(ref.omega * t)
    pos = (
        ref.center[0] + ref.radius * c,
        ref.center[1] + ref.radius * s,
        ref.z0 - ref.z_amplitude * c,
    )
    vel = (-ref.radius * w * s, ref.radius * w * c, ref.z_amplitude * w * s)
    acc = (-ref.radius * w**2 * c, -ref.radius * w**2 * s, ref.z_amplitude * w**2 * c)
    return pos, vel, acc


@dataclass(frozen=True)
class Reference:
    """The reference of section 3 as a CasADi Function of time, vectorised over a time grid."""

    spec: CircleReference
    equilibrium: Equilibrium
    function: ca.Function  # t -> (x_sr (20), u_r (4), q_r'' (10))

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x_sr and u_r at ``t``: shapes (20,), (4,) for a scalar t, else (n, 20), (n, 4)."""
        if np.ndim(t) == 0:  # once per control period: no mapped Function to build
            x_sr, u_r, _ = self.function(t)
            return np.array(x_sr).ravel(), np.array(u_r).ravel()
        t_arr = np.asarray(t, dtype=float).ravel()
        x_sr, u_r, _ = self.function.map(t_arr.size)(t_arr[None, :])
        return np.array(x_sr).T, np.array(u_r).T

    def acceleration_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Extreme reference accelerations (x_r'', y_r'', z_r'') over one lap (paper section 4)."""
        w2 = self.spec.omega**2
        peak = np.array([self.spec.radius * w2, self.spec.radius * w2, self.spec.z_amplitude * w2])
        return -peak, peak


def _reference_motion(
    spec: CircleReference, equilibrium: Equilibrium, t: ca.SX
) -> tuple[ca.SX, ca.SX, ca.SX]:
    """q_r, q_r', q_r'' at ``t``: the circle, the free angles at ``equilibrium``."""
    pos, vel, acc = circle(spec, t)
    q_r = ca.DM(equilibrium.q)
    q_r = ca.vertcat(*pos, q_r[3:5], spec.psi, q_r[6:])
    dq_r = ca.vertcat(*vel, ca.DM.zeros(NQ - 3))
    ddq_r = ca.vertcat(*acc, ca.DM.zeros(NQ - 3))
    return q_r, dq_r, ddq_r


def _feedforward(
    model: TiltrotorModel, q: ca.SX, dq: ca.SX, ddq: ca.SX, p: ca.SX | None = None
) -> ca.SX:
    """u = B(q)^# (M q'' + (C + Psi) q' + G - F_ext): the input that makes eq. (1) follow the
    motion (the least-squares pseudo-inverse); nominal parameters, or ``p`` = [mass scale,
    F_ext (10)]."""
    Bq = model.B(q)
    if p is None:
        tau = model.M(q) @ ddq + (model.C(q, dq) + model.Psi) @ dq + model.G(q)
    else:
        tau = model.M_p(q, p) @ ddq + (model.C_p(q, dq, p) + model.Psi) @ dq + model.G_p(q, p)
        tau -= p[1:]
    return ca.solve(Bq.T @ Bq, Bq.T @ tau)


def build_reference(
    model: TiltrotorModel, spec: CircleReference, equilibrium: Equilibrium
) -> Reference:
    """The circle of ``spec`` with the free angles at ``equilibrium`` and the feed-forward u_r."""
    t = ca.SX.sym("t")
    q_r, dq_r, ddq_r = _reference_motion(spec, equilibrium, t)
    u_r = _feedforward(model, q_r, dq_r, ddq_r)
    function = ca.Function(
        "reference", [t], [ca.vertcat(q_r, dq_r), u_r, ddq_r], ["t"], ["x_sr", "u_r", "ddq_r"]
    )
    return Reference(spec=spec, equilibrium=equilibrium, function=function)


def required_input(
    model: TiltrotorModel, reference: Reference, t: np.ndarray, p: np.ndarray
) -> np.ndarray:
    """The input (n, 4) that holds the vehicle with parameters ``p[k]`` (n, 11: mass scale and
    generalized disturbance force at ``t[k]``) on the reference at the times ``t`` (n,)."""
    ts, ps = ca.SX.sym("t"), ca.SX.sym("p", p.shape[1])
    q_r, dq_r, ddq_r = _reference_motion(reference.spec, reference.equilibrium, ts)
    u = ca.Function("required_input", [ts, ps], [_feedforward(model, q_r, dq_r, ddq_r, ps)])
    return np.array(u.map(len(t))(np.asarray(t)[None, :], np.asarray(p).T)).T
