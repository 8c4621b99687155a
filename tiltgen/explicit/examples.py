"""Classic MPC mp-QPs and small hand-checkable or deliberately degenerate ones.

The MPC problems are condensed linear MPC with the initial state as parameter (Bemporad,
Morari, Dua & Pistikopoulos, Automatica 2002): for ``x+ = A x + B u`` with stage cost
``x'Qx + u'Ru``, terminal cost ``x'Px`` (the LQR Riccati solution unless given) and bounds on
inputs and predicted states, ``X = Phi x0 + Gamma U`` gives
``H = 2 (Gamma' Qbar Gamma + Rbar)`` and ``F = 2 Gamma' Qbar Phi``.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from tiltgen.explicit.mpqp import MPQP

__all__ = [
    "double_integrator",
    "dual_degenerate",
    "duplicated_constraints",
    "hand_1d",
    "hand_2d",
    "infeasible_everywhere",
    "lower_dimensional",
    "mpc_mpqp",
    "near_parameter_rows",
    "oscillating_masses",
    "primal_degenerate",
    "random_system",
    "weakly_active",
]


def mpc_mpqp(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    N: int,
    *,
    u_max: np.ndarray | float,
    x_max: np.ndarray | float | None,
    x0_box: np.ndarray | float,
    P: np.ndarray | None = None,
    name: str = "mpc",
) -> MPQP:
    """Condensed MPC over ``N`` steps, parameters ``x0``: ``|u| <= u_max``, ``|x_k| <= x_max``
    for ``k = 1..N`` (no state bounds if None), over the box ``|x0| <= x0_box``."""
    A, B = np.atleast_2d(A).astype(float), np.atleast_2d(B).astype(float)
    nx, nu = B.shape
    if P is None:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    Phi = np.vstack([np.linalg.matrix_power(A, k) for k in range(1, N + 1)])
    Gamma = np.zeros((N * nx, N * nu))
    for k in range(N):
        for j in range(k + 1):
            Gamma[k * nx : (k + 1) * nx, j * nu : (j + 1) * nu] = (
                np.linalg.matrix_power(A, k - j) @ B
            )
    Qbar = scipy.linalg.block_diag(*([Q] * (N - 1) + [P]))
    Rbar = scipy.linalg.block_diag(*([R] * N))
    H = 2.0 * (Gamma.T @ Qbar @ Gamma + Rbar)
    F = 2.0 * Gamma.T @ Qbar @ Phi
    u_max = np.broadcast_to(np.asarray(u_max, dtype=float), (nu,))
    eye_u = np.eye(N * nu)
    G = [eye_u, -eye_u]
    w = [np.tile(u_max, N)] * 2
    S = [np.zeros((N * nu, nx))] * 2
    if x_max is not None:
        x_max = np.broadcast_to(np.asarray(x_max, dtype=float), (nx,))
        G += [Gamma, -Gamma]
        w += [np.tile(x_max, N)] * 2
        S += [-Phi, Phi]
    box = np.broadcast_to(np.asarray(x0_box, dtype=float), (nx,))
    return MPQP(
        H=H,
        F=F,
        G=np.vstack(G),
        w=np.concatenate(w),
        S=np.vstack(S),
        theta_lb=-box,
        theta_ub=box.copy(),
        meta={"name": name, "N": N, "nx": nx, "nu": nu},
    )


def double_integrator(N: int = 5, *, x_max: float = 10.0, u_max: float = 1.0) -> MPQP:
    """The double integrator ``x+ = [[1, 1], [0, 1]] x + [[0.5], [1]] u``, Q = I, R = 0.1."""
    A = np.array([[1.0, 1.0], [0.0, 1.0]])
    B = np.array([[0.5], [1.0]])
    return mpc_mpqp(
        A,
        B,
        np.eye(2),
        np.array([[0.1]]),
        N,
        u_max=u_max,
        x_max=x_max,
        x0_box=x_max,
        name=f"double_integrator_N{N}",
    )


def oscillating_masses(n_masses: int = 2, N: int = 4, *, dt: float = 0.5) -> MPQP:
    """A chain of unit masses and springs between two walls (Wang & Boyd's benchmark), force on
    the first and last mass; nth = 2 n_masses, |u| <= 0.5, |position| <= 4 over |x0| <= 4."""
    n = n_masses
    K = 2.0 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
    Ac = np.block([[np.zeros((n, n)), np.eye(n)], [-K, -0.1 * np.eye(n)]])
    inputs = [0, n - 1] if n > 1 else [0]
    Bc = np.zeros((2 * n, len(inputs)))
    for j, mass in enumerate(inputs):
        Bc[n + mass, j] = 1.0
    # Zero-order hold discretisation through the augmented matrix exponential.
    nx, nu = Bc.shape
    aug = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((nu, nx + nu))]]) * dt)
    A, B = aug[:nx, :nx], aug[:nx, nx:]
    x_max = np.concatenate([np.full(n, 4.0), np.full(n, 10.0)])
    return mpc_mpqp(
        A,
        B,
        np.eye(nx),
        np.eye(nu),
        N,
        u_max=0.5,
        x_max=x_max,
        x0_box=np.concatenate([np.full(n, 4.0), np.full(n, 4.0)]),
        name=f"oscillating_masses_{n}_N{N}",
    )


def random_system(nx: int = 3, nu: int = 1, N: int = 3, *, seed: int = 0, unstable: bool = False):
    """A seeded random system with spectral radius 0.95 (or 1.2 if ``unstable``), Q = I,
    R = I, |u| <= 1, |x| <= 5, |x0| <= 3."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((nx, nx))
    A *= (1.2 if unstable else 0.95) / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((nx, nu))
    return mpc_mpqp(
        A,
        B,
        np.eye(nx),
        np.eye(nu),
        N,
        u_max=1.0,
        x_max=5.0,
        x0_box=3.0,
        name=f"random_nx{nx}_nu{nu}_N{N}_s{seed}{'_unstable' if unstable else ''}",
    )


def hand_1d() -> MPQP:
    """``min 1/2 z^2 + theta z  s.t.  -1 <= z <= 1``, ``theta in [-2, 2]``.

    Three regions: ``theta <= -1`` (z = 1, constraint 0 active), ``|theta| <= 1`` (z = -theta),
    ``theta >= 1`` (z = -1, constraint 1 active).
    """
    return MPQP(
        H=[[1.0]],
        F=[[1.0]],
        G=[[1.0], [-1.0]],
        w=[1.0, 1.0],
        S=[[0.0], [0.0]],
        theta_lb=[-2.0],
        theta_ub=[2.0],
        meta={"name": "hand_1d"},
    )


def hand_2d() -> MPQP:
    """Projection of ``theta`` onto ``{z1 <= 1, z2 <= 1, z1 + z2 <= 1.5}``, ``theta in [-3, 3]^2``.

    Six regions, one per face of the polygon (face + normal cone): interior (z = theta); edge 0
    ``{theta1 >= 1, theta2 <= 0.5}``; edge 1 (mirror); edge 2 ``{theta1 + theta2 >= 1.5,
    |theta1 - theta2| <= 0.5}``; vertex (1, 0.5) with active set {0, 2}:
    ``{theta2 >= 0.5, theta1 - theta2 >= 0.5}``; vertex (0.5, 1) with {1, 2} (mirror).
    """
    return _projection([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], [1.0, 1.0, 1.5], 3.0, "hand_2d")


def _projection(G, w, box: float, name: str) -> MPQP:
    """Euclidean projection of ``theta`` onto ``{G z <= w}``: ``min 1/2|z|^2 - theta'z``."""
    G = np.asarray(G, dtype=float)
    n = G.shape[1]
    return MPQP(
        H=np.eye(n),
        F=-np.eye(n),
        G=G,
        w=np.asarray(w, dtype=float),
        S=np.zeros((G.shape[0], n)),
        theta_lb=np.full(n, -box),
        theta_ub=np.full(n, box),
        meta={"name": name},
    )


def duplicated_constraints() -> MPQP:
    """:func:`hand_1d` with each bound repeated: exactly, scaled by 2 and perturbed by 1e-13.

    The partition must be the same three regions.
    """
    return MPQP(
        H=[[1.0]],
        F=[[1.0]],
        G=[[1.0], [1.0], [2.0], [-1.0], [-1.0], [-3.0]],
        w=[1.0, 1.0, 2.0, 1.0, 1.0 + 1e-13, 3.0],
        S=np.zeros((6, 1)),
        theta_lb=[-2.0],
        theta_ub=[2.0],
        meta={"name": "duplicated_constraints"},
    )


def primal_degenerate() -> MPQP:
    """Projection onto the square ``|z| <= 1`` cut by ``z1 + z2 <= 2``, ``2 z1 + z2 <= 3`` and
    ``z1 + 2 z2 <= 3``: five constraints meet at the vertex (1, 1) with nz = 2 (LICQ fails on a
    full-dimensional cone of parameters, where several active sets give the same law)."""
    G = [[1, 0], [0, 1], [-1, 0], [0, -1], [1, 1], [2, 1], [1, 2]]
    return _projection(G, [1, 1, 1, 1, 2, 3, 3], 3.0, "primal_degenerate")


def lower_dimensional() -> MPQP:
    """Projection onto the square ``|z| <= 1`` with ``z1 + z2 <= 2`` touching its corner only:
    the critical region of that constraint alone is a ray (lower-dimensional, to be dropped),
    and MPC-style coupling through ``theta``: the square moves with ``theta3``."""
    G = np.array([[1.0, 0], [0, 1], [-1, 0], [0, -1], [1, 1]])
    S = np.zeros((5, 3))
    S[:4, 2] = 0.25  # the square's size varies with theta3 in [-1, 1]
    S[4, 2] = 0.5  # and the cut keeps touching the corner (1 + t/4, 1 + t/4)
    return MPQP(
        H=np.eye(2),
        F=np.hstack([-np.eye(2), np.zeros((2, 1))]),
        G=G,
        w=np.array([1.0, 1, 1, 1, 2]),
        S=S,
        theta_lb=np.array([-3.0, -3.0, -1.0]),
        theta_ub=np.array([3.0, 3.0, 1.0]),
        meta={"name": "lower_dimensional"},
    )


def weakly_active() -> MPQP:
    """``z1`` tracks ``theta1`` under ``z1 <= 1`` and ``z1 + z2 <= 0.5 + theta2``, while ``z2 = 0``
    is both the unconstrained optimum and forced by ``z2 <= 0`` and ``-z2 <= 0``: those two rows are
    active with zero multiplier on the whole box (weakly active, and dependent together)."""
    return MPQP(
        H=np.eye(2),
        F=np.array([[-1.0, 0.0], [0.0, 0.0]]),
        G=np.array([[1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [1.0, 1.0]]),
        w=np.array([1.0, 0.0, 0.0, 0.5]),
        S=np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 1.0]]),
        theta_lb=np.array([-2.0, -1.0]),
        theta_ub=np.array([2.0, 1.0]),
        meta={"name": "weakly_active"},
    )


def dual_degenerate() -> MPQP:
    """A nearly singular Hessian (condition number ~4e4) whose flat direction is cut by two
    constraints at a shallow angle, plus a duplicated row: many active sets are almost optimal
    together and the regions are long and thin."""
    H = np.array([[1.0, 1.0], [1.0, 1.0001]])
    G = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [1.0, 1.001], [1.0, 1.001]])
    S = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.3, -0.2], [0.3, -0.2]])
    return MPQP(
        H=H,
        F=np.array([[1.0, 0.0], [0.0, 1.0]]),
        G=G,
        w=np.array([1.0, 1.0, 1.0, 1.0, 0.5, 0.5]),
        S=S,
        theta_lb=np.array([-2.0, -2.0]),
        theta_ub=np.array([2.0, 2.0]),
        meta={"name": "dual_degenerate"},
    )


def infeasible_everywhere() -> MPQP:
    """``z <= -1 + theta/10`` and ``z >= 1 - theta/10``: feasible only for theta >= 10, outside
    the box ``[-1, 1]``."""
    return MPQP(
        H=[[1.0]],
        F=[[0.0]],
        G=[[1.0], [-1.0]],
        w=[-1.0, -1.0],
        S=[[0.1], [0.1]],
        theta_lb=[-1.0],
        theta_ub=[1.0],
        meta={"name": "infeasible_everywhere"},
    )


def near_parameter_rows(seed: int = 1) -> MPQP:
    """:func:`random_system` (3 states, N = 4) with the row structure of the tiltrotor's mp-QP:
    two constraints on the parameters only (``G_i = 0``), three pairs of constraints whose ``z``
    part is tiny (``|G_i|`` = 5e-5, 3e-4, 3e-3: almost parameter constraints) and every row of
    ``[G S]`` scaled to unit norm. The near-parameter rows make thin, badly conditioned regions.
    """
    base = random_system(3, 1, 4, seed=seed)
    rng = np.random.default_rng(seed)
    G, S, w = [base.G, np.zeros((2, base.nz))], [base.S], [base.w, [2.5, 2.0]]
    S.append(np.array([[-1.0, -0.5, 0.0], [0.0, 0.3, -1.0]]))
    for size in (5e-5, 3e-4, 3e-3):
        g = rng.standard_normal(base.nz)
        g *= size / np.linalg.norm(g)
        G.append(np.vstack([g, -g]))
        S.append(np.array([[0.0, -1.0, 0.2], [0.0, 1.0, -0.2]]))
        w.append([2.0, 2.2])
    G, S, w = np.vstack(G), np.vstack(S), np.concatenate(w)
    norms = np.linalg.norm(np.hstack([G, S]), axis=1)
    return MPQP(
        H=base.H,
        F=base.F,
        G=G / norms[:, None],
        w=w / norms,
        S=S / norms[:, None],
        theta_lb=base.theta_lb,
        theta_ub=base.theta_ub,
        meta={"name": f"near_parameter_rows_s{seed}"},
    )
