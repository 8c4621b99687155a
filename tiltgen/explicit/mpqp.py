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
    "FirmwareSpec",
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
class FirmwareSpec:
    """What the firmware needs beyond the QP, produced by the design: the controller's output is
    the first ``nu`` entries of z; ``u_lb <= u <= u_ub`` are the bounds every output is clamped
    to (the fallback's too); ``fallback_gain`` (nu x nth, optional) gives u = K x where the law
    cannot be certified; ``tag`` names the configuration (name and hash) in the C."""

    nu: int
    u_lb: np.ndarray
    u_ub: np.ndarray
    fallback_gain: np.ndarray | None = None
    tag: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "u_lb", _vector("firmware u_lb", self.u_lb))
        object.__setattr__(self, "u_ub", _vector("firmware u_ub", self.u_ub))
        if self.fallback_gain is not None:
            gain = _vector("firmware fallback_gain", self.fallback_gain, ndim=2)
            object.__setattr__(self, "fallback_gain", gain)

    def check(self, nz: int, nth: int) -> None:
        """Raise :class:`MPQPError` unless the spec fits an mp-QP of ``nz`` variables and ``nth``
        parameters."""
        if isinstance(self.nu, bool) or not isinstance(self.nu, int) or not 1 <= self.nu <= nz:
            raise MPQPError(f"firmware nu must be an integer in 1..{nz}, got {self.nu!r}")
        if self.u_lb.shape != (self.nu,) or self.u_ub.shape != (self.nu,):
            raise MPQPError(f"firmware u_lb and u_ub must have {self.nu} entries")
        if np.any(self.u_lb > self.u_ub):
            raise MPQPError("firmware u_lb must not exceed u_ub")
        gain = self.fallback_gain
        if gain is not None and gain.shape != (self.nu, nth):
            raise MPQPError(f"firmware fallback_gain must be {self.nu} x {nth}, got {gain.shape}")

    def to_json(self) -> dict[str, Any]:
        gain = None if self.fallback_gain is None else self.fallback_gain.tolist()
        return {
            "nu": self.nu,
            "u_lb": self.u_lb.tolist(),
            "u_ub": self.u_ub.tolist(),
            "fallback_gain": gain,
            "tag": self.tag,
        }

    @classmethod
    def from_json(cls, value: Any) -> FirmwareSpec:
        """The spec stored by :func:`save_mpqp`; MPQPError (one line) if it is malformed."""
        fields = ("nu", "u_lb", "u_ub", "fallback_gain", "tag")
        if not isinstance(value, dict) or set(value) != set(fields):
            raise MPQPError(f"meta firmware must be an object with {', '.join(fields)}")
        if not isinstance(value["tag"], str):
            raise MPQPError("meta firmware tag must be a string")
        return cls(**value)

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The numbers of the spec, for the mp-QP's content hash."""
        gain = np.zeros((0,)) if self.fallback_gain is None else self.fallback_gain
        return np.array([self.nu], dtype=np.float64), self.u_lb, self.u_ub, gain


def _vector(name: str, value: Any, ndim: int = 1) -> np.ndarray:
    """A read-only finite float64 array of ``ndim`` dimensions, or MPQPError."""
    try:
        out = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MPQPError(f"{name} is not a numeric array: {exc}") from None
    if out.ndim != ndim or not np.all(np.isfinite(out)):
        raise MPQPError(f"{name} must be a finite array of {ndim} dimension(s)")
    out.setflags(write=False)
    return out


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
    firmware: FirmwareSpec | None = None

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
        if self.firmware is not None:
            self.firmware.check(self.nz, self.nth)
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
        """Hash of the arrays and the firmware spec (not of ``meta``), to tie a partition and
        its firmware to their input."""
        spec = self.firmware.arrays() if self.firmware is not None else ()
        return hash_arrays(*(getattr(self, name) for name in ARRAY_FIELDS), *spec)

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
    if mpqp.firmware is not None:
        meta["firmware"] = mpqp.firmware.to_json()
    save_npz(path, mpqp.arrays(), meta)


def load_mpqp(path: str | Path) -> MPQP:
    """Read an mp-QP written by :func:`save_mpqp`; raise :class:`MPQPError` if it is unusable."""
    arrays, meta = load_npz(Path(path), ARRAY_FIELDS, "an mp-QP", MPQPError)
    try:
        spec = meta.pop("firmware", None)
        firmware = None if spec is None else FirmwareSpec.from_json(spec)
        return MPQP(**arrays, meta=meta, firmware=firmware)
    except MPQPError as exc:
        raise MPQPError(f"{path}: {exc}") from None
