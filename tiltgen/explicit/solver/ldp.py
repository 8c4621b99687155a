"""The mp-QP rewritten as a normalised multi-parametric least-distance problem (mp-LDP).

With ``H = L L'`` and ``z = L^-T u - H^-1 F theta`` the QP becomes
``min 1/2 |u|^2  s.t.  M u <= E (t; 1)`` (Arnström & Axehill, CDC 2024, Sec. III), where the
rows of ``M = G L^-T`` are scaled to unit norm and the free parameters are scaled to the box
``t in [-1, 1]^nf`` (``theta = center + scale * t``), which makes every tolerance relative.
Constraints whose ``M`` row vanishes do not involve ``z``: they are parameter constraints
``0 <= E_i (t; 1)`` and restrict the feasible parameter set directly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from scipy.linalg import lapack

from tiltgen.explicit.mpqp import MPQP, MPQPError
from tiltgen.explicit.tolerances import LDPTolerances

_DEFAULT = LDPTolerances()


@dataclass(frozen=True, eq=False)
class LDPForm:
    """A normalised mp-LDP equivalent to an :class:`~tiltgen.explicit.mpqp.MPQP`.

    ``rows[i]`` is the original constraint index of LDP row ``i``. ``param_A t <= param_b`` are
    the (non-trivial, unit-norm) parameter constraints. ``free`` marks parameters with a box of
    positive width; fixed ones are held at their bound.
    """

    M: np.ndarray  # (m, nz) unit rows
    MM: np.ndarray  # (m, m) = M M'
    E: np.ndarray  # (m, nf + 1): right-hand side E[:, :nf] t + E[:, nf]
    rows: np.ndarray  # (m,) original constraint indices
    param_A: np.ndarray  # (np, nf)
    param_b: np.ndarray  # (np,)
    center: np.ndarray  # (nth,)
    scale: np.ndarray  # (nth,), zero for fixed parameters
    free: np.ndarray  # (nth,) bool

    @property
    def m(self) -> int:
        """Number of LDP rows (constraints that involve z)."""
        return self.M.shape[0]

    @property
    def nz(self) -> int:
        """Number of decision variables."""
        return self.M.shape[1]

    @property
    def nf(self) -> int:
        """Number of free parameters."""
        return int(self.free.sum())

    def rhs(self, t: np.ndarray) -> np.ndarray:
        """``E (t; 1)`` for one normalised parameter."""
        return self.E[:, :-1] @ t + self.E[:, -1]

    def params_ok(self, t: np.ndarray, tol: float) -> bool:
        """Whether ``t`` satisfies the parameter constraints (within ``tol``)."""
        return bool((self.param_A @ t <= self.param_b + tol).all())

    def theta(self, t: np.ndarray) -> np.ndarray:
        """Parameters from normalised free parameters (points as rows or one vector)."""
        t = np.asarray(t)
        out = np.broadcast_to(self.center, (*t.shape[:-1], self.center.size)).copy()
        out[..., self.free] += t * self.scale[self.free]
        return out

    def halfspaces_to_theta(
        self, A: np.ndarray, b: np.ndarray, offsets: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Regions' rows ``A t <= b`` (stacked, region ``i`` owning ``offsets[i]:offsets[i+1]``)
        as unit-norm rows in ``theta`` (zero columns for fixed ones). The offsets ``b`` get are
        computed region by region: a product's round-off depends on its shape, and a region's
        rows must not depend on how many regions are mapped with it."""
        s, center = self.scale[self.free], self.center[self.free]
        At = A / s
        bt = np.concatenate([b[lo:hi] + At[lo:hi] @ center for lo, hi in pairwise(offsets)])
        full = np.zeros((A.shape[0], self.center.size))
        full[:, self.free] = At
        norms = np.sqrt(np.add.reduce(full * full, axis=1))  # np.linalg.norm(full, axis=1)
        return full / norms[:, None], bt / norms


def to_ldp(mpqp: MPQP, tol: LDPTolerances = _DEFAULT) -> LDPForm:
    """The normalised mp-LDP of ``mpqp`` (raises MPQPError if no parameter can be feasible)."""
    L = np.linalg.cholesky(mpqp.H)
    free = mpqp.theta_ub > mpqp.theta_lb
    center = np.where(free, 0.5 * (mpqp.theta_lb + mpqp.theta_ub), mpqp.theta_lb)
    scale = np.where(free, 0.5 * (mpqp.theta_ub - mpqp.theta_lb), 0.0)
    HF = _lapack(lapack.dpotrs, L, mpqp.F, lower=1)
    # z = L^-T u - H^-1 F theta turns the cost into 1/2 |u|^2 and the constraints into
    # M u <= w + (S + G H^-1 F) theta. L^-1 G' as L' transposed (L is C-ordered, L' Fortran).
    M = _lapack(lapack.dtrtrs, L.T, mpqp.G.T, lower=0, trans=1).T
    D = mpqp.S + mpqp.G @ HF
    E = np.hstack([D[:, free] * scale[free], (mpqp.w + D @ center)[:, None]])
    norms = np.linalg.norm(M, axis=1)
    involve = norms > tol.zero_row * max(1.0, float(norms.max(initial=0.0)))
    M = M[involve] / norms[involve, None]
    Eldp = E[involve] / norms[involve, None]
    param_A, param_b = _parameter_rows(-E[~involve, :-1], E[~involve, -1], tol)
    return LDPForm(
        M=M,
        MM=M @ M.T,
        E=Eldp,
        rows=np.flatnonzero(involve),
        param_A=param_A,
        param_b=param_b,
        center=center,
        scale=scale,
        free=free,
    )


def _lapack(
    routine: Callable[..., tuple[np.ndarray, int]], a: np.ndarray, b: np.ndarray, **options: int
) -> np.ndarray:
    """The solution from LAPACK's ``routine`` (potrs or trtrs) for the factor ``a``: the calls
    that scipy.linalg's cho_solve and solve_triangular make, without their input checks, which
    cost more than the solves here."""
    x, info = routine(a, b, **options)
    if info != 0:
        raise np.linalg.LinAlgError(f"LAPACK solve failed (info {info})")
    return x


def _parameter_rows(
    A: np.ndarray, b: np.ndarray, tol: LDPTolerances
) -> tuple[np.ndarray, np.ndarray]:
    """Unit-norm parameter constraints ``A t <= b``, without the ones the box implies."""
    norms = np.linalg.norm(A, axis=1)
    scale = max(1.0, float(np.abs(b).max(initial=0.0)))
    flat = norms <= tol.flat_row * scale
    if np.any(b[flat] < -tol.flat_violation * scale):
        raise MPQPError("the QP is infeasible for every parameter (a constraint without z fails)")
    A, b = A[~flat] / norms[~flat, None], b[~flat] / norms[~flat]
    # max over the box [-1, 1]^nf of a't is |a|_1: such a row can never bind.
    binding = np.abs(A).sum(axis=1) > b
    return A[binding], b[binding]
