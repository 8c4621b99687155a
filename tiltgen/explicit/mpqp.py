"""The solver-neutral multi-parametric QP (mp-QP): the problem type and its npz file.

The problem, for every parameter ``theta`` in the box ``theta_lb <= theta <= theta_ub``::

    min_z  1/2 z'Hz + (F theta)'z   s.t.   G z <= w + S theta

with ``H`` symmetric positive definite. This is the interface between the design (which
condenses a linear MPC problem into this form) and the explicit solver
(:mod:`tiltgen.explicit.solver`); the QP at one parameter is solved by :mod:`tiltgen.explicit.qp`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tiltgen.artifacts import hash_arrays, load_npz, save_npz
from tiltgen.errors import InputError

__all__ = [
    "MPQP",
    "MPQPError",
    "load_mpqp",
    "save_mpqp",
]

#: The array fields of :class:`MPQP`, in the order they are stored and hashed.
ARRAY_FIELDS = ("H", "F", "G", "w", "S", "theta_lb", "theta_ub")

# Relative tolerance of the symmetry test on H (condensing produces round-off asymmetry).
_SYMMETRY_RTOL = 1e-9
#: The largest condition number of H accepted. The laws are computed through a factor of H, so
#: their error grows with it: at 3e11 a law violated |z| <= 1 by 4e-5, at 3e10 it erred by 4e-6,
#: the tolerance of the verification; 1e10 keeps the error near 1e-6 and leaves the condition of
#: real MPC problems (the tiltrotor's 3e4, a 20-step double integrator's 5e4) far inside.
H_CONDITION_MAX = 1e10


class MPQPError(InputError):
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
            if np.iscomplexobj(getattr(self, name)):
                raise MPQPError(f"mp-QP field {name} is complex: the QP must be real")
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
        eig = np.linalg.eigvalsh(0.5 * (self.H + self.H.T))
        if eig[0] <= 1e-12 * scale:
            raise MPQPError(
                f"H is not positive definite (smallest eigenvalue {eig[0]:.3g}): non-convex or "
                "singular QP"
            )
        if eig[-1] > H_CONDITION_MAX * eig[0]:
            raise MPQPError(
                f"H is ill-conditioned (condition number {eig[-1] / eig[0]:.3g} > "
                f"{H_CONDITION_MAX:.0e}): the laws cannot be computed to the tolerances in double "
                "precision; scale the decision variables or raise the smallest input weight"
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
    try:
        return MPQP(**arrays, meta=meta)
    except MPQPError as exc:
        raise MPQPError(f"{path}: {exc}") from None
