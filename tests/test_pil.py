"""Processor in the loop: the default law on an emulated Cortex-M7 (QEMU mps2-an500) flies the
tiltrotor; every step's answer is compared with the host build's (skipped without QEMU or the
Arm cross compiler)."""

from __future__ import annotations

import dataclasses
import os
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from tiltgen.cli import main
from tiltgen.firmware.codegen import EmitOptions, emit_c
from tiltgen.firmware.pil import BOARDS, TOOLS, PILError, Target, build_image

pytestmark = pytest.mark.skipif(
    any(shutil.which(tool) is None for tool in TOOLS),
    reason="qemu-system-arm or the Arm cross compiler (arm-none-eabi-gcc) not installed",
)


@pytest.fixture(scope="module")
def firmware(design, partition, tmp_path_factory):
    """The default partition's firmware (the fast path alone) and its Cortex-M7 image."""
    c_dir = tmp_path_factory.mktemp("pil_c")
    report = emit_c(partition, design.mpqp(), c_dir, EmitOptions())
    image = build_image(c_dir, BOARDS["m7"], tmp_path_factory.mktemp("pil_m7"))
    return c_dir, report, image


def test_short_flight_on_the_cortex_m7_equals_the_host(design, partition, firmware):
    from firmware_sim.pil import fly_pil, most_steps
    from tiltgen.firmware.build import CController

    c_dir, report, image = firmware
    host = CController.build(c_dir)
    with Target(image) as target:
        worst = most_steps(report.active_set, partition.interior_points)
        flight = fly_pil(design, target, host, duration=3.0, worst_candidate=worst)
    steps = round(3.0 / design.config.mpc.period)
    assert len(flight.instructions) == len(flight.run.status) == steps
    assert not flight.run.metrics.diverged
    assert flight.u_deviation <= 1e-12 and flight.status_mismatches == 0
    assert flight.flight_deviation <= 1e-12 and flight.agrees
    assert flight.run.status.min() >= 0  # a certified law at every step, as on the host
    assert 0 < flight.stack_high_water < image.stack_size
    assert 0 < flight.median <= flight.worst
    assert flight.instructions.min() > 0
    assert 0 < image.ram < image.flash


def test_the_image_rejects_what_is_not_its_protocol(firmware):
    _, _, image = firmware
    target = Target(image, timeout=10.0)
    with pytest.raises(ValueError, match="24 entries"):
        target.call(np.zeros(3))
    target._write(b"?")  # an unknown command ends the emulation as a failure
    with pytest.raises(PILError, match="ended with code 1"):
        target.stack_high_water()
    target.close()
    with pytest.raises(PILError, match=r"ended with code 1: .*missing\.elf"):
        Target(dataclasses.replace(image, path=image.path.with_name("missing.elf")))


def test_missing_qemu_is_one_line_error(tmp_path, monkeypatch):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in TOOLS[:-1]:
        os.symlink(shutil.which(tool), bin_dir / tool)
    monkeypatch.setenv("PATH", str(bin_dir))
    result = CliRunner().invoke(main, ["pil", str(tmp_path)])
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        "error: qemu-system-arm not found on PATH (Debian: apt-get install qemu-system-arm)"
    ]


def test_unknown_board_is_one_line_error(tmp_path):
    result = CliRunner().invoke(main, ["pil", str(tmp_path), "--board", "m7,m3"])
    assert result.exit_code == 2
    assert result.output == "error: Invalid value for --board: unknown board 'm3'\n"
