"""The affine law of each critical region from its active set and the mp-QP data, refined until
its coefficients are exact to about one rounding (eq. (17)).

On region ``A`` the minimiser solves the KKT system (Bemporad et al., Automatica 2002, eq. (14))

    [ H    G_A' ] [ z      ]   [ -F theta         ]
    [ G_A  0    ] [ lambda ] = [ w_A + S_A theta  ],

so ``[K | c]`` is the first block row of its solution for the right-hand side
``[[-F, 0], [S_A, w_A]]``. In MPC problems the law is a sum of large terms that nearly cancel:
the tiltrotor's gains reach 8e6 where |z| is about 10 (thin regions, where the position bounds of
eq. (14) bind through inputs of small effect), so coefficients good to 1e-12 relative, as a
double-precision solve gives them, evaluate to z off by 2e-5, beyond a 1e-6 verification. Hence
two rounds of iterative refinement with the residual in extended precision (``np.longdouble``;
where that is plain double, as on some platforms, the refinement adds nothing and costs little).
"""

from __future__ import annotations

import numpy as np

from tiltgen.explicit.mpqp import MPQP

_REFINEMENTS = 2
# Regions whose KKT systems are solved at a time: their temporaries (extended precision among
# them) stay in cache; all of one size at once took 53,000 regions 2.6 s against 2.0 s.
_LAW_BLOCK = 256


def region_laws(
    mpqp: MPQP, active_sets: np.ndarray, offsets: np.ndarray, free: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(K, c)`` with ``z = K[i] theta + c[i]`` on region ``i``, whose active set is
    ``active_sets[offsets[i]:offsets[i+1]]`` (mp-QP row indices). Columns of parameters that are
    not ``free`` (a box of zero width) are folded into ``c`` at their fixed value, so that ``K``
    has zeros there."""
    nr, nz, nth = offsets.size - 1, mpqp.nz, mpqp.nth
    K, c = np.zeros((nr, nz, nth)), np.zeros((nr, nz))
    sizes = np.diff(offsets)
    for k in np.unique(sizes).tolist():
        same = np.flatnonzero(sizes == k)
        for members in np.split(same, range(_LAW_BLOCK, same.size, _LAW_BLOCK)):
            rows = active_sets[offsets[members][:, None] + np.arange(k)]  # (n, k)
            law = _kkt_laws(mpqp, rows)
            K[members], c[members] = law[:, :, :nth], law[:, :, nth]
    fixed = ~free
    if fixed.any():
        c += K[:, :, fixed] @ mpqp.theta_lb[fixed]
        K[:, :, fixed] = 0.0
    return K, c


def _kkt_laws(mpqp: MPQP, rows: np.ndarray) -> np.ndarray:
    """``[K | c]`` (n, nz, nth + 1) of the active sets ``rows`` (n, k), by the KKT system with
    iterative refinement."""
    n, k = rows.shape
    nz, nth = mpqp.nz, mpqp.nth
    kkt = np.zeros((n, nz + k, nz + k))
    kkt[:, :nz, :nz] = mpqp.H
    G_A = mpqp.G[rows]
    kkt[:, nz:, :nz] = G_A
    kkt[:, :nz, nz:] = G_A.transpose(0, 2, 1)
    rhs = np.zeros((n, nz + k, nth + 1))
    rhs[:, :nz, :nth] = -mpqp.F
    rhs[:, nz:, :nth] = mpqp.S[rows]
    rhs[:, nz:, nth] = mpqp.w[rows]
    # Equilibrate the rows of G_A (MPC rows span orders of magnitude in z): scaling row q of
    # the second block and column q of the first keeps the system symmetric.
    scale = np.ones((n, nz + k))
    scale[:, nz:] = 1.0 / np.maximum(np.linalg.norm(G_A, axis=2), 1e-300)
    kkt_s = kkt * scale[:, :, None] * scale[:, None, :]
    x = scale[:, :, None] * np.linalg.solve(kkt_s, scale[:, :, None] * rhs)
    kkt_x, rhs_x = kkt.astype(np.longdouble), rhs.astype(np.longdouble)
    for _ in range(_REFINEMENTS):
        residual = rhs_x - np.einsum("nij,njk->nik", kkt_x, x.astype(np.longdouble))
        step = np.linalg.solve(kkt_s, scale[:, :, None] * residual.astype(np.float64))
        x = x + scale[:, :, None] * step
    return x[:, :nz]
