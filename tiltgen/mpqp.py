"""The solver-neutral multi-parametric QP (mp-QP) and its single-parameter QP.

The problem, for every parameter ``theta`` in the box ``theta_lb <= theta <= theta_ub``::

    min_z  1/2 z'Hz + (F theta)'z   s.t.   G z <= w + S theta

with ``H`` symmetric positive definite. This is the interface between the model side (which
condenses a linear MPC problem into this form) and the explicit solver (:mod:`tiltgen.solver`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import clarabel
import daqp
import numpy as np
import scipy.optimize
import scipy.sparse as sp

from tiltgen.artifacts import hash_arrays, load_npz, save_npz

__all__ = [
    "MPQP",
    "MPQPError",
    "ReferenceQP",
    "ReferenceSolution",
    "load_mpqp",
    "save_mpqp",
    "solve_qp",
]

#: The array fields of :class:`MPQP`, in the order they are stored and hashed.
ARRAY_FIELDS = ("H", "F", "G", "w", "S", "theta_lb", "theta_ub")

# Relative tolerance of the symmetry test on H (condensing produces round-off asymmetry).
_SYMMETRY_RTOL = 1e-9
_DAQP_INFEASIBLE = -1
_DAQP_OK = (1, 2)  # optimal, soft optimal


class MPQPError(ValueError):
    """Bad mp-QP input; the message is one line, fit for a command-line error."""


@dataclass(frozen=True, eq=False)
class MPQP:
    """min_z 1/2 z'Hz + (F theta)'z  s.t.  G z <= w + S theta,  theta_lb <= theta <= theta_ub.

    Arrays are stored as read-only float64 copies; ``H`` is symmetrised (its asymmetry must be
    round-off only). Construction validates the data and raises :class:`MPQPError`.
    """

    H: np.ndarray
    F: np.ndarray
    G: np.ndarray
    w: np.ndarray
    S: np.ndarray
    theta_lb: np.ndarray
    theta_ub: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ARRAY_FIELDS:
            try:
                value = np.array(getattr(self, name), dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise MPQPError(f"mp-QP field {name} is not a numeric array: {exc}") from None
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "meta", dict(self.meta))
        self.validate()
        H = 0.5 * (self.H + self.H.T)
        H.setflags(write=False)
        object.__setattr__(self, "H", H)

    @property
    def nz(self) -> int:
        """Number of decision variables."""
        return self.H.shape[0]

    @property
    def nth(self) -> int:
        """Number of parameters."""
        return self.F.shape[1]

    @property
    def nc(self) -> int:
        """Number of inequality constraints."""
        return self.G.shape[0]

    def validate(self) -> None:
        """Raise :class:`MPQPError` (one line) on NaN/Inf, bad shapes, non-convex H, empty box."""
        for name in ARRAY_FIELDS:
            if not np.all(np.isfinite(getattr(self, name))):
                raise MPQPError(f"mp-QP field {name} contains NaN or Inf")
        _check_ndim(self, {"H": 2, "F": 2, "G": 2, "w": 1, "S": 2, "theta_lb": 1, "theta_ub": 1})
        nz, nth, nc = self.H.shape[0], self.F.shape[1], self.G.shape[0]
        expected = {
            "H": (nz, nz),
            "F": (nz, nth),
            "G": (nc, nz),
            "w": (nc,),
            "S": (nc, nth),
            "theta_lb": (nth,),
            "theta_ub": (nth,),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise MPQPError(
                    f"inconsistent shapes: {name} is {getattr(self, name).shape}, expected {shape}"
                    f" for nz={nz}, nth={nth}, nc={nc}"
                )
        if nz == 0 or nth == 0:
            raise MPQPError(f"mp-QP needs nz >= 1 and nth >= 1 (got nz={nz}, nth={nth})")
        scale = max(1.0, float(np.max(np.abs(self.H))))
        if np.max(np.abs(self.H - self.H.T)) > _SYMMETRY_RTOL * scale:
            raise MPQPError("H is not symmetric")
        eig_min = float(np.linalg.eigvalsh(0.5 * (self.H + self.H.T))[0])
        if eig_min <= 1e-12 * scale:
            raise MPQPError(
                f"H is not positive definite (smallest eigenvalue {eig_min:.3g}): non-convex or "
                "singular QP"
            )
        bad = np.flatnonzero(self.theta_lb > self.theta_ub)
        if bad.size:
            i = int(bad[0])
            raise MPQPError(
                f"empty parameter box: theta_lb[{i}] = {self.theta_lb[i]:.6g} > "
                f"theta_ub[{i}] = {self.theta_ub[i]:.6g}"
            )

    def arrays(self) -> dict[str, np.ndarray]:
        """The array fields by name (the npz layout)."""
        return {name: getattr(self, name) for name in ARRAY_FIELDS}

    def content_hash(self) -> str:
        """Hash of the arrays (not of ``meta``), to tie a partition to its input."""
        return hash_arrays(*(getattr(self, name) for name in ARRAY_FIELDS))

    def replace(self, **changes: Any) -> MPQP:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def _check_ndim(p: MPQP, ndims: dict[str, int]) -> None:
    for name, ndim in ndims.items():
        if getattr(p, name).ndim != ndim:
            raise MPQPError(
                f"inconsistent shapes: {name} has {getattr(p, name).ndim} dimensions, "
                f"expected {ndim}"
            )


def save_mpqp(mpqp: MPQP, path: str | Path) -> None:
    """Write ``mpqp`` to an npz file atomically (its arrays plus ``meta`` as a JSON string)."""
    meta = dict(mpqp.meta)
    meta.setdefault("nz", mpqp.nz)
    meta.setdefault("nth", mpqp.nth)
    meta.setdefault("nc", mpqp.nc)
    meta["mpqp_hash"] = mpqp.content_hash()
    save_npz(path, mpqp.arrays(), meta)


def load_mpqp(path: str | Path) -> MPQP:
    """Read an mp-QP written by :func:`save_mpqp`; raise :class:`MPQPError` if it is unusable."""
    arrays, meta = load_npz(Path(path), ARRAY_FIELDS, "an mp-QP", MPQPError)
    return MPQP(**arrays, meta=meta)


def solve_qp(
    mpqp: MPQP, theta: np.ndarray, *, tol: float = 1e-9
) -> tuple[np.ndarray, tuple[int, ...]] | None:
    """Solve the QP at one parameter with DAQP (dual active-set, Arnström et al. 2022).

    Returns the minimiser and its active set (constraints with a positive multiplier, sorted),
    or None if the QP is infeasible at ``theta``. The parameter box is not checked. If DAQP
    fails (it can cycle on degenerate problems), :class:`ReferenceQP` solves the QP instead;
    only if that cannot certify an exact solution either is RuntimeError raised.
    """
    theta = np.asarray(theta, dtype=np.float64).reshape(mpqp.nth)
    f = mpqp.F @ theta
    bupper = mpqp.w + mpqp.S @ theta
    if mpqp.nc == 0:
        return np.linalg.solve(mpqp.H, -f), ()
    blower = np.full(mpqp.nc, -1e30)
    sense = np.zeros(mpqp.nc, dtype=np.int32)
    # DAQP wants writable buffers; the MPQP's arrays are read-only.
    z, _, exitflag, info = daqp.solve(
        np.array(mpqp.H), f, np.array(mpqp.G), bupper, blower, sense, primal_tol=tol
    )
    if exitflag == _DAQP_INFEASIBLE:
        return None
    if exitflag in _DAQP_OK:
        active = tuple(int(i) for i in np.flatnonzero(np.asarray(info["lam"]) > 0))
        return np.asarray(z, dtype=np.float64), active
    sol = ReferenceQP(mpqp.H, mpqp.G).solve(f, bupper)
    if sol is None:
        return None
    if not sol.exact:
        raise RuntimeError(
            f"DAQP failed on the QP at theta (exitflag {exitflag}) and the "
            "reference solver could not certify a solution"
        )
    return sol.z, sol.active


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

    def __init__(self, H: np.ndarray, G: np.ndarray) -> None:
        self.H = np.asarray(H, dtype=np.float64)
        self.G = np.asarray(G, dtype=np.float64).reshape(-1, self.H.shape[0])
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        self.settings.tol_gap_abs = self.settings.tol_gap_rel = 1e-10
        self.settings.tol_feas = 1e-10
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
        if np.max(self.G @ z_ip - h) > 1e-5 * np.max(scale):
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
        tol = 1e-9 * np.max(scale)
        work = set(np.flatnonzero(h - G @ z_ip <= 1e-7 * scale).tolist())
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
            if resid <= 1e-9 * max(1.0, float(np.linalg.norm(grad))):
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
