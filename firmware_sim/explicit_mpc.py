"""The explicit MPC in the loop: the generated C, compiled with cffi, called once per period.

``u_tilde(k)`` is the first move of eq. (17) from ``<prefix>_evaluate`` (the fast path: the
search tree or the active-set search) or one named search, e.g. ``<prefix>_evaluate_sequential``
(the paper's Algorithm 1). The C status (:class:`~tiltgen.firmware.status.FirmwareStatus`) is
logged per step with the region found: OK when x_a is inside the partition, CERTIFIED_OUTSIDE
when it is beyond the box and the active-set search certified the QP's law there, OUTSIDE where
the QP has no solution (the terminal gain K x_a clamped to the input-error bounds: the online
MPC's fallback too), NONFINITE for a non-finite x_a (u_tilde = 0) or UNCERTIFIED when the
active-set search has no KKT certificate (the same fallback), as documented in the header.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_sim.online_mpc import OnlineMPC
from tiltgen.design.pipeline import Design
from tiltgen.explicit.mpqp import MPQP
from tiltgen.explicit.partition import Partition
from tiltgen.firmware.build import CController
from tiltgen.firmware.certify import Certificate
from tiltgen.firmware.codegen import EmitOptions, emit_c


@dataclass
class ExplicitMPC:
    """u_tilde(x_a, t) from the compiled firmware: its fast path, or the ``search`` named.

    With a ``referee`` (the online nominal MPC), every step also solves the QP at the same x_a
    and logs ``deviation`` = max |u_tilde_explicit - u_tilde_online| wherever both have a law
    (NaN elsewhere): the exactness check in the loop.
    """

    firmware: CController
    search: str | None = None
    referee: OnlineMPC | None = None
    status: list[int] = field(default_factory=list)
    region: list[int] = field(default_factory=list)
    deviation: list[float] = field(default_factory=list)

    def __call__(self, x_a: np.ndarray, t: float) -> np.ndarray:
        status, region, u_tilde = self.firmware.evaluate(x_a, self.search)
        self.status.append(int(status))
        self.region.append(region if region < self.firmware.info.n_regions else -1)
        if self.referee is not None:
            u_online = self.referee(x_a, t)
            solved = status >= 0 and self.referee.status[-1] >= 0
            self.deviation.append(float(np.abs(u_tilde - u_online).max()) if solved else np.nan)
        return u_tilde


def build_firmware(
    design: Design,
    partition: Partition,
    out_dir: str | Path,
    real: str = "double",
    search: str = "activeset,sequential",
    mpqp: MPQP | None = None,
    certificate: Certificate | None = None,
) -> CController:
    """Emit the C for ``partition``, the explicit solution of ``mpqp`` (default
    ``design.mpqp()``, whose firmware spec carries the input-error bounds, the terminal gain and
    the configuration; pass the one the partition was solved from when it was loaded: it equals
    the design's to 1e-9, not to the last bit) into ``out_dir``, with the active-set search's
    ``certificate`` (its maximum is then the loop bound) if given, and compile it."""
    problem = design.mpqp() if mpqp is None else mpqp
    emit_c(
        partition, problem, out_dir, EmitOptions(real=real, search=search), certificate=certificate
    )
    return CController.build(out_dir)
