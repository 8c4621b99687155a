"""Shared fixtures: the default configuration and what is derived from it, built once."""

from __future__ import annotations

import dataclasses

import pytest

from tiltgen.design.config import Config, load_config
from tiltgen.design.equilibrium import Equilibrium, solve_equilibrium
from tiltgen.design.model import TiltrotorModel, build_model
from tiltgen.design.pipeline import Design
from tiltgen.design.pipeline import design as build_design
from tiltgen.explicit.partition import Partition
from tiltgen.explicit.solver import solve


@pytest.fixture(scope="session")
def config() -> Config:
    return load_config()


@pytest.fixture(scope="session")
def model(config: Config) -> TiltrotorModel:
    return build_model(config.vehicle)


@pytest.fixture(scope="session")
def frictionless_model(config: Config) -> TiltrotorModel:
    vehicle = dataclasses.replace(config.vehicle, friction_tilt=0.0, friction_load=0.0)
    return build_model(vehicle)


@pytest.fixture(scope="session")
def hover(model: TiltrotorModel) -> Equilibrium:
    return solve_equilibrium(model, (0.0, 0.0, 3.0))


@pytest.fixture(scope="session")
def design(config: Config) -> Design:
    return build_design(config)


@pytest.fixture(scope="session")
def partition(design: Design) -> Partition:
    """The explicit solution of the default configuration's mp-QP (about 20 s)."""
    return solve(design.mpqp(), progress=False)
