"""Configuration: a TOML file (or a named preset) loaded into frozen, validated dataclasses.

A file may start from a preset with ``base = "<preset>"`` and override only what it changes.
Every field is checked on load (finite, positive where physical, inertia tensors symmetric positive
definite, shapes); the first bad field raises :class:`ConfigError` with a one-line message that
names it, e.g. ``vehicle.body.mass: must be > 0, got -1.0``.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from tiltgen.errors import InputError

Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]
Vec10 = tuple[float, float, float, float, float, float, float, float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

PRESETS = ("default", "heavy-load", "strong-disturbances")
"""Built-in configurations shipped in ``tiltgen/design/configs/<name>.toml``."""


class ConfigError(InputError):
    """A configuration is malformed or inconsistent; the message names the field."""


def _positive(name: str, value: float) -> None:
    if not value > 0:
        raise ConfigError(f"{name}: must be > 0, got {value!r}")


def _nonnegative(name: str, value: float) -> None:
    if not value >= 0:
        raise ConfigError(f"{name}: must be >= 0, got {value!r}")


def _spd(name: str, value: Mat3) -> None:
    inertia = np.array(value)
    if not np.allclose(inertia, inertia.T, rtol=0.0, atol=1e-12 * np.abs(inertia).max()):
        raise ConfigError(f"{name}: inertia tensor must be symmetric")
    if np.linalg.eigvalsh(inertia).min() <= 0:
        raise ConfigError(f"{name}: inertia tensor must be positive definite")


def _positive_each(name: str, value: tuple[float, ...]) -> None:
    if not all(v > 0 for v in value):
        raise ConfigError(f"{name}: every entry must be > 0, got {list(value)}")


def _nonnegative_each(name: str, value: tuple[float, ...]) -> None:
    if not all(v >= 0 for v in value):
        raise ConfigError(f"{name}: every entry must be >= 0, got {list(value)}")


def _check(fn: typing.Callable[[str, Any], None], doc: str = "") -> Any:
    return field(metadata={"check": fn, "doc": doc})


@dataclass(frozen=True)
class RigidBody:
    """Mass properties of one rigid body, expressed in the body's own frame C_i."""

    mass: float = _check(_positive, "kg")
    com: Vec3 = field(metadata={"doc": "centre of mass in frame B, m (rotors: the tilt joint)"})
    inertia: Mat3 = _check(_spd, "about the centre of mass, kg m^2")


@dataclass(frozen=True)
class Load:
    """The suspended load: a rigid pendulum hinged at the origin of B."""

    mass: float = _check(_positive, "kg")
    inertia: Mat3 = _check(_spd, "about the centre of mass, kg m^2")
    length: float = _check(_positive, "hinge to centre of mass, m")


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of the tiltrotor with suspended load (paper section 2)."""

    gravity: float = _check(_positive, "m/s^2")
    body: RigidBody
    rotor_right: RigidBody
    rotor_left: RigidBody
    load: Load
    thrust_coefficient: float = _check(_positive, "b, N s^2")
    drag_coefficient: float = _check(_positive, "k_tau, N m s^2")
    cant_angle_deg: float = field(metadata={"doc": "beta, deg"})
    friction_tilt: float = _check(_nonnegative, "tilt joints, N m s/rad")
    friction_load: float = _check(_nonnegative, "load joint, N m s/rad")
    tilt_limit: float = _check(_positive, "|alpha| bound, rad")
    load_limit: float = _check(_positive, "|gamma| bound, rad")
    u_min: Vec4 = field(metadata={"doc": "actuator lower bounds [f_r f_l tau_r tau_l]"})
    u_max: Vec4 = field(metadata={"doc": "actuator upper bounds [f_r f_l tau_r tau_l]"})

    @property
    def cant_angle(self) -> float:
        """beta in rad."""
        return math.radians(self.cant_angle_deg)

    @property
    def total_mass(self) -> float:
        return self.body.mass + self.rotor_right.mass + self.rotor_left.mass + self.load.mass

    def _validate(self, path: str) -> None:
        if not all(lo < hi for lo, hi in zip(self.u_min, self.u_max, strict=True)):
            raise ConfigError(f"{path}.u_min: must be < u_max entry by entry")
        if not 0 <= self.cant_angle_deg < 90:
            raise ConfigError(
                f"{path}.cant_angle_deg: must be in [0, 90), got {self.cant_angle_deg}"
            )


@dataclass(frozen=True)
class CircleReference:
    """Reference of paper section 6: x = c_x + r cos(w t), y = c_y + r sin(w t),
    z = z0 - a_z cos(w t), psi = 0."""

    radius: float = _check(_nonnegative, "m")
    center: tuple[float, float] = field(metadata={"doc": "(c_x, c_y), m"})
    z0: float = field(metadata={"doc": "m"})
    z_amplitude: float = field(metadata={"doc": "a_z, m"})
    omega: float = field(metadata={"doc": "w, rad/s"})
    psi: float = field(metadata={"doc": "yaw reference, rad"})


@dataclass(frozen=True)
class Disturbance:
    """A constant generalized force on the 10 DOF, switched on at ``time`` and kept on."""

    time: float = _check(_nonnegative, "s")
    force: Vec10 = field(metadata={"doc": "N on x, y, z; N m on the 7 angles"})


@dataclass(frozen=True)
class Simulation:
    """Nonlinear simulation at the control period ``mpc.period``: RK4 sub-steps per period,
    take-off configuration, disturbance schedule."""

    substeps: int = _check(_positive, "RK4 steps per control period")
    duration: float = _check(_positive, "s")
    q0: Vec10 = field(metadata={"doc": "take-off configuration"})
    disturbances: tuple[Disturbance, ...] = ()


@dataclass(frozen=True)
class MPCSettings:
    """Tuning of the MPC of paper section 4 (weights of eq. (9), horizons of eq. (8))."""

    period: float = _check(_positive, "T, s")
    horizon: int = _check(_positive, "N, prediction steps")
    control_horizon: int = _check(_positive, "M, free moves")
    state_weights: tuple[float, ...] = _check(_nonnegative_each, "Sigma_rho diagonal, x_s order")
    integral_weights: Vec4 = _check(_nonnegative_each, "Sigma_rho diagonal, integral states")
    input_weights: Vec4 = _check(_positive_each, "Sigma_lambda diagonal")
    state_min: tuple[float, ...] = field(metadata={"doc": "x_s lower bounds (eq. (14))"})
    state_max: tuple[float, ...] = field(metadata={"doc": "x_s upper bounds (eq. (14))"})
    parameter_box: tuple[float, ...] = _check(_positive_each, "half-widths of the x_a box")
    soft_constraints: bool = field(
        default=False, metadata={"doc": "state bounds of eq. (14) softened with an exact penalty"}
    )
    slack_weight: float = field(
        default=0.0,
        metadata={
            "check": _nonnegative,
            "doc": "exact-penalty weight rho; 0: chosen automatically",
        },
    )

    def _validate(self, path: str) -> None:
        lengths = {"state_weights": 20, "state_min": 20, "state_max": 20, "parameter_box": 24}
        for name, length in lengths.items():
            if len(getattr(self, name)) != length:
                got = len(getattr(self, name))
                raise ConfigError(f"{path}.{name}: expected {length} entries, got {got}")
        if self.control_horizon > self.horizon:
            raise ConfigError(f"{path}.control_horizon: must be <= horizon ({self.horizon})")
        if not all(lo < hi for lo, hi in zip(self.state_min, self.state_max, strict=True)):
            raise ConfigError(f"{path}.state_min: must be < state_max entry by entry")

    @property
    def Sigma_rho(self) -> np.ndarray:
        """State weight of eq. (9) over the 24 augmented states x_a."""
        return np.diag(self.state_weights + self.integral_weights)

    @property
    def Sigma_lambda(self) -> np.ndarray:
        return np.diag(self.input_weights)


@dataclass(frozen=True)
class Config:
    """Everything a run needs. ``name`` is the preset or file it came from."""

    vehicle: VehicleParams
    reference: CircleReference
    mpc: MPCSettings
    simulation: Simulation
    name: str = "custom"

    @property
    def hash(self) -> str:
        """SHA-256 (first 16 hex digits) of the canonical content, carried by every artifact."""
        content = asdict(self)
        content.pop("name")
        blob = json.dumps(content, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _coerce(tp: Any, value: Any, path: str) -> Any:
    """Convert a TOML value to the annotated type, or raise ConfigError naming ``path``."""
    if is_dataclass(tp):
        return _build(tp, value, path)
    origin = typing.get_origin(tp)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{path}: must be finite, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} entries, got {len(value)}")
        return tuple(
            _coerce(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    raise TypeError(f"unsupported field type {tp!r} at {path}")  # a bug in this module, not input


def _build(cls: type, table: Any, path: str) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: expected a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls) if f.init}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"{path}.{unknown[0]}: unknown key")
    kwargs = {}
    for f in fields(cls):
        if not f.init:
            continue
        name = f"{path}.{f.name}" if path else f.name
        if f.name not in table:
            if f.default is not MISSING or f.default_factory is not MISSING:
                continue
            raise ConfigError(f"{name}: missing")
        value = _coerce(hints[f.name], table[f.name], name)
        if "check" in f.metadata:
            f.metadata["check"](name, value)
        kwargs[f.name] = value
    obj = cls(**kwargs)
    if hasattr(obj, "_validate"):
        obj._validate(path)
    return obj


def _merge(base: dict, override: dict) -> dict:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _read_toml(path: Path | None, preset: str | None, seen: tuple[str, ...] = ()) -> dict:
    if path is not None:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None
        where = str(path)
    else:
        if preset not in PRESETS:
            raise ConfigError(f"base: unknown preset {preset!r} (known: {', '.join(PRESETS)})")
        text = resources.files("tiltgen.design.configs").joinpath(f"{preset}.toml").read_text()
        where = f"preset {preset}"
    if where in seen:
        raise ConfigError(f"base: circular reference through {where}")
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from None
    base = table.pop("base", None)
    if base is None:
        return table
    if not isinstance(base, str):
        raise ConfigError(f"base: expected a preset name, got {base!r}")
    return _merge(_read_toml(None, base, (*seen, where)), table)


def load_config(path: str | Path | None = None, preset: str = "default") -> Config:
    """Load a configuration from ``path`` (TOML) or, if ``path`` is None, the named preset.

    Raises:
        ConfigError: one line naming the first offending field.
    """
    table = _read_toml(Path(path) if path is not None else None, preset)
    config = _build(Config, {**table, "name": table.get("name", "")}, "")
    name = config.name or (Path(path).stem if path is not None else preset)
    return replace(config, name=name)
