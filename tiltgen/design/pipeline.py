"""The stages of the method composed for one configuration: model -> equilibrium -> reference ->
error model -> terminal cost -> condensed mp-QP. Each field is the output of one stage."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from tiltgen.design.condense import CondensedMPC, condense
from tiltgen.design.config import Config
from tiltgen.design.equilibrium import Equilibrium, solve_equilibrium
from tiltgen.design.error_model import ErrorModel, build_error_model
from tiltgen.design.model import NU, TiltrotorModel, build_model
from tiltgen.design.reference import Reference, build_reference
from tiltgen.design.terminal_cost import TerminalCost, terminal_cost
from tiltgen.explicit.mpqp import MPQP, FirmwareSpec


@dataclass(frozen=True)
class Design:
    """Everything the explicit MPC is designed from, for ``config``."""

    config: Config
    model: TiltrotorModel
    equilibrium: Equilibrium
    reference: Reference
    error_model: ErrorModel
    terminal: TerminalCost
    condensed: CondensedMPC

    def mpqp(self) -> MPQP:
        """The solver-neutral mp-QP, tagged with the configuration it came from, with the
        firmware's spec: the first move u_tilde of eq. (17) clamped to the input-error bounds
        of eq. (13), the terminal gain of eq. (10) as the fallback."""
        bounds = self.condensed.bounds
        spec = FirmwareSpec(
            nu=NU,
            u_lb=bounds.u_tilde_min,
            u_ub=bounds.u_tilde_max,
            fallback_gain=self.terminal.K,
            tag=self.config.hash,
        )
        meta = {"config": self.config.name, "config_hash": self.config.hash}
        return dataclasses.replace(self.condensed.mpqp(meta), firmware=spec)


def design(config: Config) -> Design:
    """Run the design stages of paper sections 2-4 for ``config``."""
    model = build_model(config.vehicle)
    equilibrium = solve_equilibrium(model)
    reference = build_reference(model, config.reference, equilibrium)
    error_model = build_error_model(model, reference, config.mpc.period)
    terminal = terminal_cost(error_model, config.mpc.Sigma_rho, config.mpc.Sigma_lambda)
    condensed = condense(config, error_model, terminal, reference)
    return Design(config, model, equilibrium, reference, error_model, terminal, condensed)
