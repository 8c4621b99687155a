"""Refereeing a partition against its mp-QP with a solver independent of the one synthesis uses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltgen.explicit.mpqp import MPQP, MPQPError
from tiltgen.explicit.partition import Partition
from tiltgen.explicit.polytope import contains_matrix
from tiltgen.explicit.qp import ReferenceQP

__all__ = ["VerifyReport", "verify"]


@dataclass(frozen=True)
class VerifyReport:
    """What :func:`verify` found on random parameters.

    ``max_abs_error`` is the largest ``|z_partition - z_referee|_inf`` over points that are
    feasible and located; ``unpolished`` counts points where the referee could not certify an
    exact active-set solution (their error is still measured against the interior point).
    """

    samples: int
    feasible: int
    max_abs_error: float
    holes: int
    overlaps_with_different_laws: int
    infeasible_but_claimed: int
    unpolished: int
    passed: bool


def verify(
    partition: Partition,
    mpqp: MPQP,
    samples: int = 10000,
    seed: int = 0,
    tol: float = 1e-6,
    locate_tol: float = 1e-9,
) -> VerifyReport:
    """Referee ``partition`` on ``samples`` uniform random parameters in the box.

    Each QP is solved by :class:`~tiltgen.explicit.qp.ReferenceQP` (Clarabel's interior point, not
    DAQP, which synthesis uses, polished to the exact active-set solution). A sample belongs to the
    regions containing it within ``locate_tol`` (round-off: neighbours share their facets); if
    there are none, to those within ``tol`` (slivers left by dropped lower-dimensional regions),
    and if there are none either it is a hole. A wider ``locate_tol`` would be wrong: beside a
    facet the neighbour's law differs by ``|K_i - K_j|`` times the distance, which is far above
    ``tol`` for steep laws. Counts holes (QP feasible, no region), points in two regions whose
    laws differ by more than ``tol``, and infeasible points inside a region; ``passed`` if all
    are zero and the law error of every region a point belongs to is at most
    ``tol * max(1, |z|_inf)``.
    """
    if partition.theta_lb.shape != mpqp.theta_lb.shape or partition.K.shape[1:] != (
        mpqp.nz,
        mpqp.nth,
    ):
        raise MPQPError("partition and mp-QP have different sizes")
    rng = np.random.default_rng(seed)
    thetas = rng.uniform(mpqp.theta_lb, mpqp.theta_ub, size=(samples, mpqp.nth))
    offsets = partition.row_offsets
    inside = contains_matrix(partition.A, partition.b, offsets, thetas, locate_tol)
    outside = np.flatnonzero(~inside.any(axis=0))
    near = dict(
        zip(
            outside.tolist(),
            contains_matrix(partition.A, partition.b, offsets, thetas[outside], tol).T,
            strict=True,
        )
    )
    referee = ReferenceQP(mpqp.H, mpqp.G)
    max_err, holes, overlaps, claimed, unpolished, feasible, passed_err = 0.0, 0, 0, 0, 0, 0, True
    for j in range(samples):
        theta = thetas[j]
        regions = np.flatnonzero(inside[:, j])
        ref = referee.solve(mpqp.F @ theta, mpqp.w + mpqp.S @ theta)
        if ref is None:
            claimed += int(regions.size > 0)
            continue
        z_ref = ref.z
        feasible += 1
        unpolished += int(not ref.exact)
        if regions.size == 0:
            regions = np.flatnonzero(near[j])
        if regions.size == 0:
            holes += 1
            continue
        laws = partition.K[regions] @ theta + partition.c[regions]
        if np.max(np.abs(laws - laws[0])) > tol * max(1.0, float(np.max(np.abs(laws[0])))):
            overlaps += 1
        err = float(np.max(np.abs(laws - z_ref)))
        max_err = max(max_err, err)
        passed_err &= err <= tol * max(1.0, float(np.max(np.abs(z_ref))))
    passed = passed_err and holes == 0 and overlaps == 0 and claimed == 0
    return VerifyReport(samples, feasible, max_err, holes, overlaps, claimed, unpolished, passed)
