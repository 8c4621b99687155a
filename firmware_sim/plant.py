"""The nonlinear plant: the full 20-state model of eq. (1) integrated with fixed-step RK4.

One control period T is ``substeps`` RK4 steps with the input held (zero-order hold) and
saturated at the actuator limits. The state derivative f(x_s, u, p) is compiled to machine code
once (CasADi C code generation + the system C compiler, cached by the hash of the generated source),
so a step costs tens of microseconds and no Python symbolics run per step.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from tiltgen.design.model import NP, NU, NX, TiltrotorModel


def cache_dir() -> Path:
    """Where compiled CasADi functions are kept: $TILTGEN_CACHE or ~/.cache/tiltgen."""
    return Path(os.environ.get("TILTGEN_CACHE", Path.home() / ".cache" / "tiltgen"))


def compile_function(fn: ca.Function) -> ca.Function:
    """``fn`` as compiled C, or ``fn`` itself if no C compiler is available."""
    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        return fn
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / f"{fn.name()}.c"
        generator = ca.CodeGenerator(source.name)
        generator.add(fn)
        generator.generate(f"{tmp}/")
        code = source.read_bytes()
        library = cache_dir() / f"{fn.name()}_{hashlib.sha256(code).hexdigest()[:16]}.so"
        if not library.exists():
            library.parent.mkdir(parents=True, exist_ok=True)
            partial = library.with_suffix(f".{os.getpid()}.tmp")
            subprocess.run(
                [cc, "-O1", "-fPIC", "-shared", str(source), "-o", str(partial)], check=True
            )
            os.replace(partial, library)
    return ca.external(fn.name(), str(library))


@dataclass(frozen=True)
class Plant:
    """RK4 over one control period: ``step(x_s, u, p)`` returns x_s one period later."""

    model: TiltrotorModel
    period: float
    substeps: int
    step_function: ca.Function

    @property
    def u_min(self) -> np.ndarray:
        return np.array(self.model.params.u_min)

    @property
    def u_max(self) -> np.ndarray:
        return np.array(self.model.params.u_max)

    def saturate(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.u_min, self.u_max)

    def step(self, x_s: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Advance one control period with u saturated and held."""
        return np.array(self.step_function(x_s, self.saturate(u), p)).ravel()


def build_plant(
    model: TiltrotorModel, period: float, substeps: int, compiled: bool = True
) -> Plant:
    """A Plant whose step is ``substeps`` RK4 steps of f over ``period``."""
    f = model.f
    if compiled:
        x, u, p = ca.SX.sym("x_s", NX), ca.SX.sym("u", NU), ca.SX.sym("p", NP)
        f = compile_function(ca.Function("tiltgen_f", [x, u, p], [f(x, u, p)], {"cse": True}))
    x, u, p = ca.MX.sym("x_s", NX), ca.MX.sym("u", NU), ca.MX.sym("p", NP)
    h = period / substeps
    x_next = x
    for _ in range(substeps):
        k1 = f(x_next, u, p)
        k2 = f(x_next + h / 2 * k1, u, p)
        k3 = f(x_next + h / 2 * k2, u, p)
        k4 = f(x_next + h * k3, u, p)
        x_next = x_next + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function("rk4_step", [x, u, p], [x_next], ["x_s", "u", "p"], ["x_next"])
    return Plant(model=model, period=period, substeps=substeps, step_function=step)
