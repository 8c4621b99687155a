"""Float firmware: emitted only where the problem's conditioning lets it match the double build
(same status, u within 1e-4 relative on 99.99 % of box states and of states within 1e-6 of the
facets between regions), refused with the reason otherwise (the tiltrotor)."""

from __future__ import annotations

import numpy as np
import pytest
from fuzz_c import bounded, facet_points

from tiltgen.explicit import examples
from tiltgen.explicit.mpqp import MPQP
from tiltgen.explicit.partition import Partition
from tiltgen.explicit.solver import solve
from tiltgen.firmware.build import CController
from tiltgen.firmware.codegen import CodegenError, EmitOptions, emit_c
from tiltgen.firmware.precision import FLOAT_RTOL
from tiltgen.firmware.status import FirmwareStatus

BOX_STATES = 100_000
AGREEMENT = 0.9999
NEAR = 1e-6  # how close to a facet between regions the boundary states are
PROBLEMS = {  # input bounds +-1, the problems' own, where they have them
    "double_integrator_N3": lambda: bounded(examples.double_integrator(3), 1.0),
    "hand_2d": examples.hand_2d,
    "random_4x2_unstable": lambda: bounded(
        examples.random_system(4, 2, 3, seed=2, unstable=True), 1.0
    ),
}
# Well inside the rule (estimates 6e-5 and at most 1.1e-5 against FLOAT_RTOL = 1e-4, far from
# any rounding edge): these must be emitted.
MUST_EMIT = {
    ("double_integrator_N3", "bst"),
    ("double_integrator_N3", "sequential"),
    ("hand_2d", "bst"),
    ("hand_2d", "activeset"),
    ("hand_2d", "sequential"),
}


@pytest.fixture(scope="module", params=sorted(PROBLEMS))
def problem(request) -> tuple[str, MPQP, Partition]:
    mpqp = PROBLEMS[request.param]()
    return request.param, mpqp, solve(mpqp, progress=False)


def facet_states(partition: Partition, per_region: int, seed: int) -> np.ndarray:
    """States within NEAR of a facet shared by two regions, on either side: facet points of a
    region where the state just beyond is in another region."""
    rng = np.random.default_rng(seed)
    return np.array(
        [
            x + rng.uniform(-NEAR, NEAR) * normal
            for _, x, normal in facet_points(partition, per_region, seed)
            if partition.containing(x + 10 * NEAR * normal, 0.0).any()
        ]
    )


def agreement(single: CController, double: CController, X: np.ndarray, search: str) -> float:
    """The share of states where float gives double's status and u within FLOAT_RTOL of it
    (relative to max(1, |u|)); the region may differ, within the tolerance of a facet."""
    s32, _, u32 = single.evaluate_many(X, search)
    s64, _, u64 = double.evaluate_many(X, search)
    same = s32 == s64
    err = np.abs(u32 - u64).max(axis=1) / np.maximum(1.0, np.abs(u64).max(axis=1))
    return float(np.mean(same & (err <= FLOAT_RTOL)))


@pytest.mark.parametrize("search", ["bst", "activeset", "sequential"])
def test_float_is_right_or_refused(problem, search: str, tmp_path) -> None:
    name, mpqp, partition = problem
    emitted = "bst,sequential" if search == "sequential" else search  # beside a fast path
    try:
        emit_c(partition, mpqp, tmp_path / "float", EmitOptions(real="float", search=emitted))
    except CodegenError as exc:
        assert (name, search) not in MUST_EMIT, exc
        assert "emit in double" in str(exc) and "\n" not in str(exc)
        assert not (tmp_path / "float").exists()
        return
    emit_c(partition, mpqp, tmp_path / "double", EmitOptions(search=emitted))
    single, double = (CController.build(tmp_path / real) for real in ("float", "double"))
    rng = np.random.default_rng(5)
    box = rng.uniform(mpqp.theta_lb, mpqp.theta_ub, size=(BOX_STATES, mpqp.nth))
    near = facet_states(partition, max(1, 20_000 // partition.n_regions), seed=6)
    assert len(near) > 1000
    assert agreement(single, double, box, search) >= AGREEMENT
    assert agreement(single, double, near, search) >= AGREEMENT
    # Near a facet between regions both builds are inside: a law, not a fallback.
    assert np.all(double.evaluate_many(near, search)[0] == FirmwareStatus.OK)


def test_tiltrotor_is_refused_in_float(design, partition, tmp_path) -> None:
    """Its laws cancel terms far larger than u and its active sets are ill-conditioned: float
    cannot evaluate them, whatever the search."""
    for search in ("activeset", "activeset,sequential"):
        with pytest.raises(CodegenError, match=r"> 0\.0001\).*gains up to .*emit in double") as exc:
            emit_c(partition, design.mpqp(), tmp_path, EmitOptions(real="float", search=search))
        assert "\n" not in str(exc.value)
    assert not any(tmp_path.iterdir())
