"""The QP of an mp-QP at one parameter: DAQP (dual active-set, Arnström et al. 2022) for speed,
and :class:`ReferenceQP`, independent of DAQP, to referee partitions and where DAQP fails."""

from __future__ import annotations

from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.optimize
import scipy.sparse as sp

from tiltgen.explicit.checked_daqp import CheckedQP
from tiltgen.explicit.mpqp import MPQP
from tiltgen.explicit.tolerances import ReferenceTolerances

__all__ = ["ReferenceQP", "ReferenceSolution", "solve_qp"]

_REFERENCE = ReferenceTolerances()


def solve_qp(
    mpqp: MPQP, theta: np.ndarray, *, tol: float = 1e-9
) -> tuple[np.ndarray, tuple[int, ...]] | None:
    """Solve the QP at one parameter with DAQP (dual active-set, Arnström et al. 2022).

    Returns the minimiser and its active set (constraints with a positive multiplier, sorted),
    or None if the QP is infeasible at ``theta``. The parameter box is not checked. ``tol`` is
    DAQP's primal tolerance. If DAQP fails (it can cycle on degenerate problems),
    :class:`ReferenceQP` solves the QP instead (see
    :class:`~tiltgen.explicit.checked_daqp.CheckedQP`); only if that cannot certify an exact
    solution either is RuntimeError raised.
    """
    theta = np.asarray(theta, dtype=np.float64).reshape(mpqp.nth)
    f = mpqp.F @ theta
    if mpqp.nc == 0:
        return np.linalg.solve(mpqp.H, -f), ()
    # DAQP wants writable buffers; the MPQP's arrays are read-only.
    qp = CheckedQP(
        np.array(mpqp.H), np.array(mpqp.G), lambda: ReferenceQP(mpqp.H, mpqp.G), daqp_tol=tol
    )
    sol = qp.solve(f, mpqp.w + mpqp.S @ theta)
    return None if sol is None else (sol.z, sol.active)


@dataclass(frozen=True, eq=False)
class ReferenceSolution:
    """A QP solution from :class:`ReferenceQP`.

    ``active`` are the constraints with a positive multiplier (sorted); ``exact`` is False if
    the active-set polish did not converge (then ``z`` is Clarabel's interior-point solution).
    """

    z: np.ndarray
    lam: np.ndarray
    active: tuple[int, ...]
    exact: bool


class ReferenceQP:
    """``min 1/2 z'Hz + q'z  s.t.  G z <= h`` solved independently of DAQP.

    Clarabel's interior point (Goulart & Chen, 2024) gives a guess of the active set, which a
    primal active-set method on the KKT system polishes to the exact vertex solution (the
    "polishing" step of OSQP, Stellato et al. 2020, iterated until the KKT conditions hold).
    Used to referee partitions and as the fallback when DAQP cycles.
    """

    def __init__(self, H: np.ndarray, G: np.ndarray, tol: ReferenceTolerances = _REFERENCE) -> None:
        self.tol = tol
        self.H = np.asarray(H, dtype=np.float64)
        self.G = np.asarray(G, dtype=np.float64).reshape(-1, self.H.shape[0])
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        self.settings.tol_gap_abs = self.settings.tol_gap_rel = tol.clarabel
        self.settings.tol_feas = tol.clarabel
        self.P = sp.csc_matrix(np.triu(self.H))
        self.A = sp.csc_matrix(self.G)

    def solve(self, q: np.ndarray, h: np.ndarray) -> ReferenceSolution | None:
        """The solution for linear cost ``q`` and right-hand side ``h``, None if infeasible."""
        nc = self.G.shape[0]
        if nc == 0:
            return ReferenceSolution(np.linalg.solve(self.H, -q), np.zeros(0), (), True)
        cones = [clarabel.NonnegativeConeT(nc)]
        sol = clarabel.DefaultSolver(self.P, q, self.A, h, cones, self.settings).solve()
        if "Infeasible" in str(sol.status):
            return None
        z_ip = np.asarray(sol.x, dtype=np.float64)
        scale = 1.0 + np.abs(h)
        if np.max(self.G @ z_ip - h) > self.tol.infeasible * np.max(scale):
            return None
        polished = self._polish(z_ip, q, h, scale)
        if polished is None:
            lam = np.maximum(np.asarray(sol.z, dtype=np.float64), 0.0)
            return ReferenceSolution(z_ip, lam, (), False)
        z, lam = polished
        return ReferenceSolution(z, lam, tuple(int(i) for i in np.flatnonzero(lam > 0)), True)

    def _polish(
        self, z_ip: np.ndarray, q: np.ndarray, h: np.ndarray, scale: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Exact minimiser and multipliers by active-set iterations from Clarabel's guess.

        Starting from the constraints nearly active at ``z_ip``: solve the equality-constrained
        QP, add the most violated constraint, or drop the one with the most negative multiplier,
        until the KKT conditions hold (multipliers by NNLS, which copes with dependent rows).
        """
        H, G = self.H, self.G
        tol = self.tol.violation * np.max(scale)
        work = set(np.flatnonzero(h - G @ z_ip <= self.tol.active * scale).tolist())
        for _ in range(2 * G.shape[0] + 10):
            act = np.array(sorted(work), dtype=np.intp)
            z = self._equality_qp(q, h, act)
            viol = G @ z - h
            worst = int(np.argmax(viol))
            if viol[worst] > tol:
                work.add(worst)
                continue
            grad = H @ z + q
            lam = np.zeros(G.shape[0])
            if act.size == 0:
                return z, lam
            lam_act, resid = scipy.optimize.nnls(G[act].T, -grad)
            if resid <= self.tol.stationarity * max(1.0, float(np.linalg.norm(grad))):
                lam[act] = lam_act
                return z, lam
            lsq = np.linalg.lstsq(G[act].T, -grad, rcond=None)[0]
            work.discard(int(act[np.argmin(lsq)]))
        return None

    def _equality_qp(self, q: np.ndarray, h: np.ndarray, act: np.ndarray) -> np.ndarray:
        """``argmin 1/2 z'Hz + q'z  s.t.  G_act z = h_act`` (least squares if inconsistent)."""
        if act.size == 0:
            return np.linalg.solve(self.H, -q)
        Ga = self.G[act]
        n = self.H.shape[0]
        kkt = np.block([[self.H, Ga.T], [Ga, np.zeros((act.size, act.size))]])
        return np.linalg.lstsq(kkt, np.concatenate([-q, h[act]]), rcond=None)[0][:n]
