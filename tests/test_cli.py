"""The command line: exit codes, one-line errors, and the demo's summary."""

from __future__ import annotations

import json
import re

from click.testing import CliRunner

from tiltgen.cli import main


def run(*args: str):
    return CliRunner().invoke(main, list(args))


def test_bad_configuration_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "default"\n[vehicle.load]\nmass = nan\n')
    before = sorted(tmp_path.iterdir())
    result = run("equilibrium", "--config", str(bad))
    assert result.exit_code == 2
    assert result.output.strip() == "error: vehicle.load.mass: must be finite, got nan"
    assert sorted(tmp_path.iterdir()) == before  # nothing written


def test_missing_file_exits_2(tmp_path):
    result = run("config", "--config", str(tmp_path / "none.toml"))
    assert result.exit_code == 2
    assert result.output.startswith("error: ") and "cannot read" in result.output


def test_equilibrium_reports_a_tiny_residual():
    result = run("equilibrium", "--position", "0", "0", "3")
    assert result.exit_code == 0, result.output
    residual = float(re.search(r"residual \|\|f\|\|_inf = (\S+)", result.output).group(1))
    assert residual <= 1e-9
    f_r = float(re.search(r"f_r = +(\S+)", result.output).group(1))
    assert 9.5 < f_r < 10.5


def test_config_prints_hash_of_preset():
    result = run("config", "--preset", "heavy-load")
    assert result.exit_code == 0
    assert '"name": "heavy-load"' in result.output and '"mass": 0.5' in result.output


def test_demo_flies_a_short_nominal_case(tmp_path):
    out = str(tmp_path / "demo")
    result = run(
        "demo", "--case", "nominal", "--controller", "mpc", "--duration", "3", "--out", out
    )
    assert result.exit_code == 0, result.output
    assert "| output | mpc nominal |" in result.output
    mse_x = float(re.search(r"^\| x \| (\S+) \|", result.output, re.M).group(1))
    assert mse_x < 0.01
    assert run("demo", "--duration", "-1", "--out", out).exit_code == 2
    assert run("demo", "--controller", "pid", "--out", out).exit_code == 2


def test_sim_writes_metrics_report_and_figures(tmp_path):
    out = tmp_path / "sim"
    result = run(
        "sim", "--case", "heavy", "--controller", "mpc", "--duration", "2", "--out", str(out)
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["runs"]) == {"mpc"} and set(metrics["runs"]["mpc"]) == {"heavy"}
    assert "**Table 3.**" in (out / "report.md").read_text()
    assert len(list((out / "figures").glob("*.png"))) == 4
