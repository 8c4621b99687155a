"""The results record and report: metrics.json, report.md, figures 3-6 and the README section."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.experiments import Run, fly
from firmware_sim.plots import FIGURES
from firmware_sim.report import (
    README_BEGIN,
    README_END,
    SCHEMA,
    SCHEMA_VERSION,
    ReportError,
    constraint_violations,
    metrics_document,
    read_metrics,
    results_markdown,
    update_readme,
    write_results,
)
from tiltgen.design.model import Q_NAMES, U_NAMES
from tiltgen.design.pipeline import Design

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs(design: Design) -> list[Run]:
    """Two short online-MPC flights, plus one of them under another controller name: the report
    must not depend on which controllers exist."""
    flown = [fly(design, "mpc", case, duration=2.0) for case in ("nominal", "heavy")]
    return [*flown, dataclasses.replace(flown[0], controller="empc")]


@pytest.fixture(scope="module")
def results(design: Design, runs: list[Run], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The output folder of ``write_results``."""
    out = tmp_path_factory.mktemp("results")
    report = write_results(runs, design, out)
    assert report == out / "report.md"
    return out


def test_metrics_json_round_trips_and_matches_the_runs(
    results: Path, runs: list[Run], design: Design
) -> None:
    doc = read_metrics(results / "metrics.json")
    assert doc == metrics_document(runs, design)
    assert (doc["schema"], doc["schema_version"]) == (SCHEMA, SCHEMA_VERSION)
    assert doc["config"] == {"name": design.config.name, "hash": design.config.hash}
    assert (doc["outputs"], doc["inputs"]) == (list(Q_NAMES), list(U_NAMES))
    assert list(doc["runs"]) == ["mpc", "empc"]
    for run in runs:
        entry = doc["runs"][run.controller][run.case]
        assert entry["mse"] == run.metrics.mse
        assert entry["total_variation"] == run.metrics.total_variation
        us = run.law_seconds * 1e6
        expected = {
            "min": us.min(),
            "mean": us.mean(),
            "p99": np.percentile(us, 99),
            "max": us.max(),
        }
        assert entry["law_time_us"] == pytest.approx(expected, rel=1e-12)
        assert entry["no_solution_steps"] == int(np.sum(run.status < 0))
        assert sum(entry["negative_status"].values()) == entry["no_solution_steps"]
        assert entry["steps"] == len(run.law_seconds) == 200
        assert entry["final_position_error_m"] == run.metrics.final_position_error
        assert entry["max_load_angle_rad"] == run.metrics.max_load_angle
        assert entry["wall_seconds"] == run.wall_seconds


def test_constraint_violations_are_counted(runs: list[Run], design: Design) -> None:
    config, trajectory = design.config, runs[0].trajectory
    x_mid = (np.array(config.mpc.state_min) + np.array(config.mpc.state_max)) / 2
    u_mid = (np.array(config.vehicle.u_min) + np.array(config.vehicle.u_max)) / 2
    x = np.tile(x_mid, (len(trajectory.t), 1))
    u = np.tile(u_mid, (len(trajectory.u_cmd), 1))
    x[0, 0] = 10.0  # the take-off state is not the controller's doing: not counted
    x[3, 2] = config.mpc.state_max[2] + 1e-3  # z too high after step 2 ...
    u[2, 0] = config.vehicle.u_max[0] + 0.1  # ... and f_r too large at step 2: one step
    x[7, 0] = config.mpc.state_min[0] - 1.0  # x too low after step 6
    x[8, 1] = config.mpc.state_max[1] + 1e-10  # within the round-off tolerance
    bad = dataclasses.replace(trajectory, x=x, u_cmd=u)
    violations = constraint_violations(bad, config)
    assert (violations.steps, violations.state, violations.input) == (2, 2, 1)
    assert violations.by_state == {"x": 1, "z": 1}
    doc = metrics_document([dataclasses.replace(runs[0], trajectory=bad)], design)
    assert doc["runs"]["mpc"]["nominal"]["constraint_violations"] == {
        "steps": 2,
        "state": 2,
        "input": 1,
        "by_state": {"x": 1, "z": 1},
    }
    clean = dataclasses.replace(
        trajectory, x=np.tile(x_mid, (len(x), 1)), u_cmd=np.tile(u_mid, (len(u), 1))
    )
    assert constraint_violations(clean, config).steps == 0


def test_non_finite_values_are_stored_as_null(runs: list[Run], design: Design) -> None:
    metrics = dataclasses.replace(runs[0].metrics, max_position_error=float("nan"), diverged=True)
    doc = metrics_document([dataclasses.replace(runs[0], metrics=metrics)], design)
    entry = doc["runs"]["mpc"]["nominal"]
    assert entry["max_position_error_m"] is None and entry["diverged"] is True
    json.dumps(doc, allow_nan=False)  # strict JSON
    assert "| max position error (m) | n/a |" in results_markdown(doc)


def test_duplicate_runs_are_refused(runs: list[Run], design: Design) -> None:
    with pytest.raises(ReportError, match="two runs of mpc/nominal"):
        metrics_document([runs[0], runs[0]], design)


def test_report_has_the_three_tables_and_the_figures(results: Path) -> None:
    report = (results / "report.md").read_text()
    header = "| mpc nominal | mpc heavy | empc nominal |"
    for table, rows in (
        ("**Table 1.**", Q_NAMES),
        ("**Table 2.**", U_NAMES),
        ("**Table 3.**", ("min", "mean", "p99", "max")),
    ):
        section = report.split(table)[1].split("\n\n", 2)[1]
        lines = section.splitlines()
        assert lines[0].endswith(header)
        assert [line.split(" | ")[0].lstrip("| ") for line in lines[2:]] == list(rows)
    assert "| steps without a solution (status < 0) |" in report
    assert "| steps violating a bound |" in report
    links = [line.split("](")[1].rstrip(")") for line in report.splitlines() if "![" in line]
    assert len(links) == 2 * len(FIGURES)
    assert all((results / link).is_file() for link in links)


def test_figures_are_non_trivial_pngs(results: Path) -> None:
    names = {f"{c}_{stem}.png" for c in ("mpc", "empc") for stem in FIGURES}
    pngs = sorted((results / "figures").glob("*.png"))
    assert {p.name for p in pngs} == names
    for png in pngs:
        assert png.read_bytes()[:8] == PNG_SIGNATURE, png.name
        assert png.stat().st_size > 10_000, png.name


def test_update_readme_replaces_only_between_the_markers(results: Path, tmp_path: Path) -> None:
    doc = read_metrics(results / "metrics.json")
    head, tail = "# title\n\nintro\n", "\n## After\n\nkept\n"
    readme = tmp_path / "README.md"
    readme.write_text(f"{head}{README_BEGIN}\nstale results\n{README_END}{tail}")
    update_readme(readme, doc)
    text = readme.read_text()
    assert text == f"{head}{README_BEGIN}\n{results_markdown(doc)}{README_END}{tail}"
    assert "stale" not in text and "| mpc nominal |" in text
    update_readme(readme, doc)  # idempotent
    assert readme.read_text() == text


@pytest.mark.parametrize(
    "content",
    ["# no markers\n", f"{README_BEGIN}\nonly the start\n", f"{README_END}\nx\n{README_BEGIN}\n"],
)
def test_update_readme_fails_clearly_without_markers(
    results: Path, tmp_path: Path, content: str
) -> None:
    readme = tmp_path / "README.md"
    readme.write_text(content)
    with pytest.raises(ReportError, match=r"README\.md: .*results:") as error:
        update_readme(readme, read_metrics(results / "metrics.json"))
    assert "\n" not in str(error.value)
    assert readme.read_text() == content


def test_read_metrics_refuses_another_schema(tmp_path: Path) -> None:
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps({"schema": SCHEMA, "schema_version": SCHEMA_VERSION + 1}))
    with pytest.raises(ReportError, match=r"metrics\.json: expected"):
        read_metrics(path)
