"""Hostile and broken inputs to every command: each gets exit code 2 (bad input) or 1 (a check
failed), one ``error:`` line on stderr naming the problem, and nothing written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from tiltgen.cli import MPQP_FILE, main
from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP, MPQPError, save_mpqp
from tiltgen.explicit.partition import PARTITION_FILE, Partition, load_partition, save_partition


def run(*args: str):
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_refused(result, code: int, *needles: str) -> None:
    """Exit ``code`` with exactly one line on stderr, ``error: ...`` containing ``needles``."""
    assert result.exit_code == code, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory) -> Path:
    """A synth output of the 5-step double integrator (51 regions), written by the CLI."""
    root = tmp_path_factory.mktemp("synth")
    save_mpqp(examples.double_integrator(5), root / "di5.npz")
    result = run("synth", "--mpqp", root / "di5.npz", "--out", root / "di5")
    assert result.exit_code == 0, result.output
    return root / "di5"


def tampered(source: Path, dest: Path, rehash: bool = False, **change) -> Path:
    """A copy of the synth output ``source`` whose partition arrays are changed by ``change``
    (name -> function of the array), its meta kept (so its content hash is stale) unless
    ``rehash``, as a forger would do."""
    shutil.copytree(source, dest)
    with np.load(source / PARTITION_FILE) as npz:
        arrays = {name: npz[name] for name in npz.files}
    for name, fn in change.items():
        arrays[name] = fn(arrays[name].copy())
    if rehash:
        meta = json.loads(str(arrays.pop("meta")))
        save_partition(Partition(**arrays, meta=meta), dest)
    else:
        np.savez(dest / PARTITION_FILE, **arrays)
    return dest


# -- the mp-QP: what cannot be solved right is refused -----------------------------------------


def test_ill_conditioned_h_is_refused_naming_its_condition_number(tmp_path):
    # save_mpqp validates too: write the arrays as another tool would
    p = examples.hand_2d()
    Q = np.linalg.qr(np.random.default_rng(0).standard_normal((2, 2)))[0]
    H = Q @ np.diag([30.0, 1e-10]) @ Q.T
    arrays = {**p.arrays(), "H": H}
    np.savez(tmp_path / "ill.npz", **arrays, meta=np.array("{}"))
    result = run("synth", "--mpqp", tmp_path / "ill.npz", "--out", tmp_path / "out")
    assert_refused(result, 2, "ill-conditioned", "condition number 3e+11")
    assert not (tmp_path / "out").exists()


def test_complex_h_is_refused(tmp_path):
    p = examples.hand_2d()
    np.savez(tmp_path / "c.npz", **{**p.arrays(), "H": p.H + 1e-3j}, meta=np.array("{}"))
    result = run("synth", "--mpqp", tmp_path / "c.npz", "--out", tmp_path / "out")
    assert_refused(result, 2, "H is complex")
    with pytest.raises(MPQPError, match="complex"):
        MPQP(**{**p.arrays(), "H": p.H.astype(complex)})


# -- verify: every kind of wrong partition fails, naming what ----------------------------------


def test_verify_passes_the_synth_output(synth_dir):
    result = run("verify", synth_dir, "--samples", "300")
    assert result.exit_code == 0 and "passed: True" in result.output


@pytest.mark.parametrize(
    ("change", "rehash", "needle"),
    [
        ({"theta_lb": lambda a: a / 2, "theta_ub": lambda a: a / 2}, False, "box:"),
        ({"theta_lb": lambda a: a / 2, "theta_ub": lambda a: a / 2}, True, "box:"),
        ({"c": lambda a: a + np.eye(a.shape[0], 1)[:, :1] * 1e-3}, True, "region 0: its law"),
        ({"K": lambda a: a + 1e-3}, False, "content hash"),
        ({"K": lambda a: np.where(np.arange(a.shape[0])[:, None, None] == 7, np.nan, a)}, False,
         "region 7: K has NaN"),
        ({"active_sets": lambda a: a + 1000}, True, "constraints the mp-QP lacks"),
    ],
)  # fmt: skip
def test_verify_fails_a_tampered_partition(synth_dir, tmp_path, change, rehash, needle):
    bad = tampered(synth_dir, tmp_path / "bad", rehash=rehash, **change)
    result = run("verify", bad, "--samples", "1000")
    assert result.exit_code == 1 and "passed: False" in result.output
    assert needle in result.output


def test_verify_needs_a_finite_positive_tolerance_and_a_seed(synth_dir):
    for option, value in (("--tol", "inf"), ("--tol", "0"), ("--tol", "nan"), ("--seed", "-1")):
        assert_refused(run("verify", synth_dir, option, value), 2, option)


def test_verify_refuses_a_partition_of_another_mpqp(synth_dir, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(synth_dir, other)
    save_mpqp(examples.double_integrator(5, u_max=0.9), other / MPQP_FILE)
    result = run("verify", other, "--samples", "100")
    assert result.exit_code == 1 and "mp-QP hash" in result.output


# -- emit-c and sim refuse what verify would fail ----------------------------------------------


@pytest.mark.parametrize(
    ("change", "rehash", "needle"),
    [
        ({"K": lambda a: a + 1e-3}, False, "content hash"),
        ({"c": lambda a: a + 0.5}, True, "its law differs"),
        ({"b": lambda a: a - 10.0}, True, "interior point is not inside"),
    ],
)
def test_emit_c_refuses_a_tampered_partition(synth_dir, tmp_path, change, rehash, needle):
    bad = tampered(synth_dir, tmp_path / "bad", rehash=rehash, **change)
    result = run("emit-c", bad, "--out", tmp_path / "c")
    assert_refused(result, 2, "partition refused", needle)
    assert not (tmp_path / "c").exists()


def test_emit_c_refuses_a_deleted_region(synth_dir, tmp_path):
    part = load_partition(synth_dir)
    keep = np.arange(1, part.n_regions)
    rows = np.concatenate([np.arange(*part.row_offsets[i : i + 2]) for i in keep])
    acts = np.concatenate([np.arange(*part.active_set_offsets[i : i + 2]) for i in keep])
    sizes = np.diff(part.row_offsets)[keep]
    a_sizes = np.diff(part.active_set_offsets)[keep]
    bad = tmp_path / "bad"
    shutil.copytree(synth_dir, bad)
    arrays = {
        "theta_lb": part.theta_lb, "theta_ub": part.theta_ub, "K": part.K[keep],
        "c": part.c[keep], "A": part.A[rows], "b": part.b[rows],
        "row_offsets": np.concatenate([[0], np.cumsum(sizes)]),
        "active_sets": part.active_sets[acts],
        "active_set_offsets": np.concatenate([[0], np.cumsum(a_sizes)]),
        "adjacency": np.zeros(0), "adjacency_offsets": np.zeros(keep.size + 1),
        "interior_points": part.interior_points[keep],
    }  # fmt: skip
    np.savez(bad / PARTITION_FILE, **arrays, meta=np.array(json.dumps(part.meta)))
    assert_refused(run("emit-c", bad, "--out", tmp_path / "c"), 2, "content hash")
    assert run("verify", bad, "--samples", "2000").exit_code == 1


def test_sim_refuses_a_tampered_partition(design, partition, tmp_path):
    good = tmp_path / "good"
    save_partition(partition, good)
    save_mpqp(design.mpqp(), good / MPQP_FILE)
    bad = tampered(good, tmp_path / "bad", rehash=True, c=lambda a: a + 0.5)
    result = run("sim", "--partition", bad, "--controller", "empc-seq", "--duration", "0.1",
                 "--out", tmp_path / "sim")  # fmt: skip
    assert_refused(result, 2, "partition refused")
    assert not (tmp_path / "sim").exists()


# -- designs and flights that cannot work -------------------------------------------------------


@pytest.mark.parametrize(
    ("toml", "needle"),
    [
        ("[vehicle]\nu_max = [5.0, 5.0, 2.0, 2.0]\n", "needs f_r"),
        ("[reference]\ncenter = [2.0, 0.0]\n", "puts x"),
    ],
)
def test_mpqp_refuses_an_infeasible_design(tmp_path, toml, needle):
    config = tmp_path / "bad.toml"
    config.write_text('base = "default"\n' + toml)
    result = run("mpqp", "--config", config, "--out", tmp_path / "m.npz")
    assert_refused(result, 2, "design infeasible", needle, "at t =")
    assert not (tmp_path / "m.npz").exists()


def test_sim_refuses_a_case_the_actuators_cannot_fly(tmp_path):
    result = run("sim", "--preset", "heavy-load", "--case", "heavy", "--controller", "mpc",
                 "--out", tmp_path / "sim")  # fmt: skip
    assert_refused(result, 2, "case heavy", "f_r = 15.2", "above its actuator bound 15")
    assert not (tmp_path / "sim").exists()


def test_sim_all_cases_reports_the_refused_one(tmp_path):
    result = run("sim", "--preset", "heavy-load", "--controller", "mpc", "--duration", "0.2",
                 "--out", tmp_path / "sim")  # fmt: skip
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    assert list(metrics["refused_cases"]) == ["heavy"]
    assert sorted(metrics["runs"]["mpc"]) == ["light", "nominal"]
    assert "Refused before flying" in (tmp_path / "sim" / "report.md").read_text()


def test_sim_duration_shorter_than_a_period(tmp_path):
    result = run("sim", "--controller", "mpc", "--duration", "0.001", "--out", tmp_path / "s")
    assert_refused(result, 2, "--duration", "one control period")


# -- damaged files --------------------------------------------------------------------------------


def _damaged(tmp_path: Path, good: Path) -> dict[str, Path]:
    data = good.read_bytes()
    half = len(data) // 2
    files = {
        "empty": b"",
        "truncated": data[: len(data) // 3],
        "bad CRC": data[:half] + bytes([data[half] ^ 0xFF]) + data[half + 1 :],
    }
    out = {}
    for name, content in files.items():
        path = tmp_path / f"{name.replace(' ', '_')}.npz"
        path.write_bytes(content)
        out[name] = path
    np.save(tmp_path / "array.npy", np.zeros(3))
    out["npy"] = tmp_path / "array.npz"
    (tmp_path / "array.npy").rename(out["npy"])
    return out


def test_damaged_mpqp_files(synth_dir, tmp_path):
    for name, path in _damaged(tmp_path, synth_dir / MPQP_FILE).items():
        result = run("synth", "--mpqp", path, "--out", tmp_path / "out")
        assert_refused(result, 2, str(path))
        assert not (tmp_path / "out").exists(), name


def test_damaged_partition_files(synth_dir, tmp_path):
    for name, path in _damaged(tmp_path, synth_dir / PARTITION_FILE).items():
        target = tmp_path / f"dir-{path.stem}"
        shutil.copytree(synth_dir, target)
        path.replace(target / PARTITION_FILE)
        for command in (("verify", target), ("emit-c", target, "--out", tmp_path / "c")):
            assert_refused(run(*command), 2, "partition.npz")
        assert not (tmp_path / "c").exists(), name


@pytest.mark.parametrize("meta", ["[1, 2]", "3", "not json"])
def test_partition_meta_that_is_not_an_object(synth_dir, tmp_path, meta):
    bad = tampered(synth_dir, tmp_path / "bad", meta=lambda _: np.array(meta))
    assert_refused(run("verify", bad), 2, "meta")


@pytest.mark.parametrize(
    "change",
    [
        {"row_offsets": lambda a: np.where(np.arange(a.size) == 3, -5, a)},
        {"row_offsets": lambda a: a + 10_000},
        {"active_set_offsets": lambda a: a[::-1]},
        {"adjacency": lambda a: a + 10_000},
        {"row_offsets": lambda a: a + 0.5},
    ],
)
def test_partition_layout_that_cannot_be_indexed(synth_dir, tmp_path, change):
    bad = tampered(synth_dir, tmp_path / "bad", **change)
    assert_refused(run("verify", bad), 2, "partition")


def test_configuration_that_is_not_utf8(tmp_path):
    config = tmp_path / "latin1.toml"
    config.write_bytes('base = "default"\n# caf\xe9\n'.encode("latin-1"))
    assert_refused(run("config", "--config", config), 2, "not UTF-8")


# -- outputs that cannot be written, and outputs that appear whole or not at all --------------


def test_unwritable_outputs(synth_dir, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("in the way")
    mpqp_file = synth_dir / MPQP_FILE
    for args in (
        ("synth", "--mpqp", mpqp_file, "--out", blocker / "sub"),
        ("synth", "--mpqp", mpqp_file, "--out", blocker),
        ("emit-c", synth_dir, "--out", blocker / "c"),
        ("mpqp", "--out", blocker / "m.npz"),
    ):
        assert_refused(run(*args), 2, str(blocker))
    assert blocker.read_text() == "in the way"


def test_failed_synth_leaves_the_previous_output(synth_dir, tmp_path, monkeypatch):
    out = tmp_path / "out"
    shutil.copytree(synth_dir, out)
    (out / "notes.txt").write_text("mine")
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def failing_save(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("tiltgen.explicit.partition.save_partition", failing_save)
    result = run("synth", "--mpqp", examples_mpqp(tmp_path), "--out", out)
    assert result.exit_code != 0
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]


def examples_mpqp(tmp_path: Path) -> Path:
    path = tmp_path / "hand_2d.npz"
    save_mpqp(examples.hand_2d(), path)
    return path


def test_synth_replaces_its_own_files_and_keeps_others(synth_dir, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(synth_dir, out)
    (out / "notes.txt").write_text("mine")
    assert run("synth", "--mpqp", examples_mpqp(tmp_path), "--out", out).exit_code == 0
    assert sorted(p.name for p in out.iterdir()) == [MPQP_FILE, "notes.txt", PARTITION_FILE]
    assert load_partition(out).n_regions == 6  # hand_2d's, not the double integrator's


def test_click_usage_errors_are_one_line(synth_dir):
    assert_refused(run("synth"), 2, "--out")
    assert_refused(run("verify"), 2, "DIRECTORY")
    assert_refused(run("emit-c", synth_dir, "--out", "x", "--real", "half"), 2, "--real")
    assert_refused(run("no-such-command"), 2, "no-such-command")
