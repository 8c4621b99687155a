"""Configuration loading: presets, inheritance, and one clear error per bad field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tiltgen.design.config import ConfigError, load_config


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "vehicle.toml"
    path.write_text(text)
    return path


def test_default_matches_reference_data(config):
    v = config.vehicle
    assert v.total_mass == pytest.approx(2.03195, abs=1e-5)
    assert v.load.mass == 0.05
    assert v.drag_coefficient / v.thrust_coefficient == pytest.approx(0.0178947, rel=1e-5)
    assert config.mpc.horizon == 5 and config.mpc.control_horizon == 1
    assert config.mpc.Sigma_rho.shape == (24, 24)


def test_heavy_load_preset_changes_only_the_load():
    default, heavy = load_config(), load_config(preset="heavy-load")
    assert heavy.vehicle.load.mass == 0.5
    assert heavy.vehicle.body == default.vehicle.body
    assert heavy.name == "heavy-load" and heavy.hash != default.hash


def test_file_inherits_from_base(tmp_path):
    path = write(tmp_path, 'base = "default"\n[vehicle.load]\nlength = 0.8\n')
    config = load_config(path)
    assert config.vehicle.load.length == 0.8
    assert config.vehicle.body.mass == load_config().vehicle.body.mass
    assert config.name == "vehicle"


def test_hash_is_stable_and_content_based(tmp_path):
    path = write(tmp_path, 'base = "default"\n')
    assert load_config(path).hash == load_config().hash


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("[vehicle.body]\nmass = -1.0", r"^vehicle\.body\.mass: must be > 0"),
        ("[vehicle.body]\nmass = nan", r"^vehicle\.body\.mass: must be finite"),
        ("[vehicle.body]\ncom = [0.0, 0.0]", r"^vehicle\.body\.com: expected 3 entries, got 2"),
        ("[vehicle.body]\nmasss = 1.0", r"^vehicle\.body\.masss: unknown key"),
        ("[vehicle]\ngravity = 'high'", r"^vehicle\.gravity: expected a number"),
        (
            "[vehicle.load]\ninertia = [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
            r"^vehicle\.load\.inertia: inertia tensor must be symmetric",
        ),
        (
            "[vehicle.load]\ninertia = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]",
            r"^vehicle\.load\.inertia: inertia tensor must be positive definite",
        ),
        ("[vehicle]\nu_max = [15.0, 15.0, 2.0, -3.0]", r"^vehicle\.u_min: must be < u_max"),
        ("[mpc]\nstate_weights = [1.0, 2.0]", r"^mpc\.state_weights: expected 20 entries, got 2"),
        ("[mpc]\ncontrol_horizon = 9", r"^mpc\.control_horizon: must be <= horizon"),
        ("[mpc]\nhorizon = 2.5", r"^mpc\.horizon: expected an integer"),
        ("[simulation]\nq0 = [0.0]", r"^simulation\.q0: expected 10 entries, got 1"),
        ("[vehicle]\ncolor = 'red'", r"^vehicle\.color: unknown key"),
    ],
)
def test_bad_field_is_named(tmp_path, override, message):
    path = write(tmp_path, f'base = "default"\n{override}\n')
    with pytest.raises(ConfigError, match=message) as info:
        load_config(path)
    assert "\n" not in str(info.value)


def test_missing_field_and_bad_syntax(tmp_path):
    with pytest.raises(ConfigError, match=r"^vehicle: missing"):
        load_config(write(tmp_path, "[reference]\nradius = 1.0\n"))
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "[vehicle\n"))
    with pytest.raises(ConfigError, match="unknown preset 'nope'"):
        load_config(write(tmp_path, 'base = "nope"\n'))


def test_inertia_is_returned_as_given(config):
    inertia = np.array(config.vehicle.rotor_right.inertia)
    assert inertia[1, 2] == pytest.approx(-1.07e-6)
    assert np.array(config.vehicle.rotor_left.inertia)[1, 2] == pytest.approx(1.07e-6)
