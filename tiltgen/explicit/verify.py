"""Refereeing a partition against its mp-QP: the artifact, every region, and random samples.

Three layers, each independent of the solver that made the partition:

* :func:`check_artifact`: the partition belongs to this mp-QP (sizes, box, the mp-QP's hash) and
  was not changed after synthesis (its content hash), its laws and rows are finite, its active
  sets name constraints the mp-QP has.
* :func:`check_regions`: one KKT certificate per region at its interior point. The point must
  lie in its region; the QP's solution there, computed from the region's active set alone
  (``lambda_A = (G_A H^-1 G_A')^-1 (G_A z_u - w_A - S_A theta)``, ``z = z_u - H^-1 G_A' lambda_A``,
  ``z_u = -H^-1 F theta``), must satisfy every constraint with non-negative multipliers, which
  proves it optimal, and must equal the region's stored law there.
* :func:`verify`: both, plus uniform random parameters solved by :class:`~tiltgen.explicit.qp.
  ReferenceQP` (Clarabel's interior point, not the DAQP synthesis uses, polished to the exact
  active-set solution): holes, overlaps with different laws, infeasible points claimed.

:func:`require_sound` is the gate of the commands that consume a partition (emit-c, sim): the
first two layers, one line naming the first failure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from tiltgen.errors import InputError
from tiltgen.explicit.mpqp import MPQP, MPQPError
from tiltgen.explicit.partition import Partition
from tiltgen.explicit.polytope import concatenated_ranges, contains_matrix
from tiltgen.explicit.qp import ReferenceQP

__all__ = [
    "PartitionRefused",
    "PiecewiseAffine",
    "RegionCheck",
    "SampleCheck",
    "VerifyReport",
    "check_artifact",
    "check_regions",
    "check_samples",
    "require_sound",
    "verify",
]

# A region's interior point may lie outside its rows by this much (relative to 1 + |b|).
_INSIDE_RTOL = 1e-12
# Active sets whose G_A H^-1 G_A' (rows of unit length in the H^-1 metric) has a smaller
# eigenvalue violate LICQ: a hundredth of what the solver accepts (singular values >= 1e-6).
_LICQ_MIN = 1e-14
# At most this many failures are listed (their number is counted in full).
_LISTED = 10


class PartitionRefused(InputError):
    """A partition that fails its checks, for a command that would emit or fly it."""


@dataclass(frozen=True)
class RegionCheck:
    """The per-region KKT certificates of :func:`check_regions`.

    ``max_law_error`` is the largest ``|z_law - z_QP|_inf / max(1, |z_QP|_inf)`` at the interior
    points; ``failures`` lists the first failing regions, one line each, ``n_failed`` counts all.
    """

    regions: int
    n_failed: int
    max_law_error: float
    failures: tuple[str, ...]

    @property
    def passed(self) -> bool:
        return self.n_failed == 0


class PiecewiseAffine(Protocol):
    """What :func:`check_samples` referees: regions ``A[lo:hi] theta <= b[lo:hi]`` (``lo, hi``
    consecutive ``row_offsets``; unit rows, as the tolerances are distances) with the laws
    ``z = K[i] theta + c[i]``. A :class:`~tiltgen.explicit.partition.Partition` is one; so is
    another tool's solution in these arrays."""

    A: np.ndarray
    b: np.ndarray
    row_offsets: np.ndarray
    K: np.ndarray
    c: np.ndarray


@dataclass(frozen=True)
class SampleCheck:
    """What :func:`check_samples` found on uniform random parameters (fields as in
    :class:`VerifyReport`)."""

    samples: int
    feasible: int
    max_abs_error: float
    holes: int
    overlaps_with_different_laws: int
    infeasible_but_claimed: int
    unpolished: int
    passed: bool


@dataclass(frozen=True)
class VerifyReport:
    """What :func:`verify` found.

    ``artifact`` lists what :func:`check_artifact` found wrong; ``regions_failed`` and
    ``failures`` come from :func:`check_regions`. On the samples: ``max_abs_error`` is the
    largest ``|z_partition - z_referee|_inf`` over points that are feasible and located;
    ``unpolished`` counts points where the referee could not certify an exact active-set solution
    (their error is still measured against the interior point).
    """

    artifact: tuple[str, ...]
    regions_checked: int
    regions_failed: int
    max_region_law_error: float
    failures: tuple[str, ...]
    samples: int
    feasible: int
    max_abs_error: float
    holes: int
    overlaps_with_different_laws: int
    infeasible_but_claimed: int
    unpolished: int
    passed: bool


def check_artifact(partition: Partition, mpqp: MPQP) -> list[str]:
    """What is wrong with ``partition`` as the explicit solution of ``mpqp`` before any number
    is checked: one line per problem, the first offending region named; [] if nothing."""
    return [message for message, _ in _artifact_problems(partition, mpqp)]


def _artifact_problems(partition: Partition, mpqp: MPQP) -> list[tuple[str, bool]]:
    """:func:`check_artifact`'s problems, each with whether it keeps the numbers from being
    checked at all (sizes, NaN, constraints the mp-QP lacks)."""
    if partition.theta_lb.shape != mpqp.theta_lb.shape or partition.K.shape[1:] != (
        mpqp.nz,
        mpqp.nth,
    ):
        sizes = (
            f"sizes: the partition is for nz = {partition.K.shape[1]}, nth = "
            f"{partition.theta_lb.size}, the mp-QP has nz = {mpqp.nz}, nth = {mpqp.nth}"
        )
        return [(sizes, True)]
    problems: list[tuple[str, bool]] = []
    if not (
        np.array_equal(partition.theta_lb, mpqp.theta_lb)
        and np.array_equal(partition.theta_ub, mpqp.theta_ub)
    ):
        problems.append(("box: the partition's parameter box is not the mp-QP's", False))
    expected = partition.meta.get("mpqp_hash")
    if expected != mpqp.content_hash():
        problems.append((
            f"mp-QP hash: the partition was computed from {expected or 'an unknown mp-QP'}, "
            f"this mp-QP is {mpqp.content_hash()}",
            False,
        ))  # fmt: skip
    if "partition_hash" not in partition.meta:
        problems.append(("content hash: none recorded (not written by tiltgen synth)", False))
    elif not partition.unmodified:
        problems.append(("content hash: the arrays were changed after synthesis", False))
    names = (("K", True), ("c", True), ("interior_points", True), ("A", False), ("b", False))
    for name, per_region in names:
        values = getattr(partition, name)
        bad = ~np.isfinite(values.reshape(values.shape[0], -1)).all(axis=1)
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            if not per_region:
                first = int(np.searchsorted(partition.row_offsets, first, side="right") - 1)
            problems.append((f"region {first}: {name} has NaN or infinite entries", True))
    if partition.active_sets.size and partition.active_sets.max() >= mpqp.nc:
        row = int(np.argmax(partition.active_sets))
        region = int(np.searchsorted(partition.active_set_offsets, row, side="right") - 1)
        problems.append(
            (f"region {region}: its active set names constraints the mp-QP lacks", True)
        )
    return problems


def check_regions(partition: Partition, mpqp: MPQP, tol: float = 1e-6) -> RegionCheck:
    """The KKT certificate of every region at its interior point (see the module docstring),
    with relative tolerance ``tol``. Needs an artifact that :func:`check_artifact` passes."""
    nr = partition.n_regions
    failures: list[tuple[int, str]] = []
    law_error = np.zeros(nr)
    theta = partition.interior_points
    for i in np.flatnonzero(~_inside_own_region(partition)).tolist():
        failures.append((i, f"region {i}: its interior point is not inside it"))
    Hi = np.linalg.inv(mpqp.H)
    z_u = -theta @ (Hi @ mpqp.F).T  # (nr, nz)
    h = mpqp.w + theta @ mpqp.S.T  # (nr, nc)
    z_law = np.einsum("ijk,ik->ij", partition.K, theta) + partition.c
    sizes = np.diff(partition.active_set_offsets)
    for k in np.unique(sizes).tolist():
        members = np.flatnonzero(sizes == k)
        act = partition.active_sets[
            concatenated_ranges(partition.active_set_offsets[members], sizes[members])[0]
        ].reshape(members.size, k)
        z, lam, dependent = _active_set_solution(mpqp, Hi, act, z_u[members], h[members])
        z_scale = np.maximum(1.0, np.abs(z).max(axis=1))
        law_error[members] = np.abs(z_law[members] - z).max(axis=1) / z_scale
        row_scale = np.abs(mpqp.G) @ np.abs(z.T) + np.abs(h[members]).T  # (nc, n)
        violation = (z @ mpqp.G.T - h[members]) / np.maximum(1.0, row_scale.T)
        lam_scale = np.maximum(1.0, np.abs(lam).max(axis=1, initial=0.0))
        for j, region in enumerate(members.tolist()):
            verdicts = _region_failures(
                region,
                act[j],
                dependent[j],
                violation[j],
                lam[j] / lam_scale[j],
                law_error[region],
                tol,
            )
            failures.extend((region, text) for text in verdicts)
    failures.sort(key=lambda f: f[0])
    failed = {i for i, _ in failures}
    return RegionCheck(
        regions=nr,
        n_failed=len(failed),
        max_law_error=float(law_error.max(initial=0.0)),
        failures=tuple(text for _, text in failures[:_LISTED]),
    )


def _inside_own_region(partition: Partition) -> np.ndarray:
    """Per region, whether its interior point satisfies its rows and lies in the box."""
    offsets = partition.row_offsets
    sizes = np.diff(offsets)
    rows, starts = concatenated_ranges(offsets[:-1], sizes)
    owner = np.repeat(np.arange(partition.n_regions), sizes)
    excess = np.einsum("ij,ij->i", partition.A[rows], partition.interior_points[owner])
    excess -= partition.b[rows] + _INSIDE_RTOL * (1.0 + np.abs(partition.b[rows]))
    worst = np.full(partition.n_regions, -np.inf)
    nonempty = sizes > 0
    worst[nonempty] = np.maximum.reduceat(excess, starts[nonempty]) if rows.size else 0.0
    theta = partition.interior_points
    in_box = np.all((theta >= partition.theta_lb) & (theta <= partition.theta_ub), axis=1)
    return (worst <= 0.0) & in_box


def _active_set_solution(
    mpqp: MPQP, Hi: np.ndarray, act: np.ndarray, z_u: np.ndarray, h: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For regions with active sets ``act`` (n, k): the minimiser of the QP with those rows as
    equalities, their multipliers, and whether the rows are linearly dependent (LICQ fails;
    then z and the multipliers are those of an arbitrary regularisation and fail the check)."""
    n, k = act.shape
    if k == 0:
        return z_u, np.zeros((n, 0)), np.zeros(n, dtype=bool)
    G_A = mpqp.G[act]  # (n, k, nz)
    HiG = G_A @ Hi  # rows H^-1 G_i' (H symmetric)
    M = HiG @ G_A.transpose(0, 2, 1)
    M = 0.5 * (M + M.transpose(0, 2, 1))
    # LICQ on the rows scaled to unit length in the H^-1 metric: MPC rows whose z parts differ
    # by orders of magnitude are independent however small some of them are.
    unit = 1.0 / np.sqrt(np.maximum(np.einsum("ijj->ij", M), 1e-300))
    dependent = np.linalg.eigvalsh(M * unit[:, :, None] * unit[:, None, :])[:, 0] <= _LICQ_MIN
    M[dependent] += np.eye(k)  # keeps the solve defined; those regions fail anyway
    residual = np.einsum("ijk,ik->ij", G_A, z_u) - h[np.arange(n)[:, None], act]
    lam = np.linalg.solve(M, residual[..., None])[..., 0]
    z = z_u - np.einsum("ijk,ij->ik", HiG, lam)
    return z, lam, dependent


def _region_failures(
    region: int,
    act: np.ndarray,
    dependent: bool,
    violation: np.ndarray,
    lam: np.ndarray,
    law_error: float,
    tol: float,
) -> list[str]:
    """The certificate's verdicts on one region, one line per failure."""
    if dependent:
        return [f"region {region}: its active set {act.tolist()} is linearly dependent"]
    out = []
    if violation.max(initial=0.0) > tol:
        r = int(np.argmax(violation))
        out.append(
            f"region {region}: the QP solution of its active set violates constraint {r} by "
            f"{violation[r]:.2g} (relative): the active set is not optimal there"
        )
    if lam.size and lam.min() < -tol:
        q = int(np.argmin(lam))
        out.append(
            f"region {region}: the multiplier of active constraint {int(act[q])} is "
            f"{lam[q]:.2g} (relative) < 0: the active set is not optimal there"
        )
    if not law_error <= tol:
        out.append(
            f"region {region}: its law differs from the QP's solution at its interior point by "
            f"{law_error:.2g} (relative, tolerance {tol:g})"
        )
    return out


def require_sound(partition: Partition, mpqp: MPQP, tol: float = 1e-6) -> None:
    """Raise :class:`PartitionRefused` (one line, the first failure) unless ``partition`` passes
    :func:`check_artifact` and :func:`check_regions` for ``mpqp``."""
    problems = check_artifact(partition, mpqp)
    if not problems:
        regions = check_regions(partition, mpqp, tol)
        if regions.failures:
            problems = [
                f"{regions.n_failed} of {regions.regions} regions fail: {regions.failures[0]}"
            ]
    if problems:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise PartitionRefused(f"partition refused: {problems[0]}{more}; run tiltgen verify")


def verify(
    partition: Partition,
    mpqp: MPQP,
    samples: int = 10000,
    seed: int = 0,
    tol: float = 1e-6,
    locate_tol: float = 1e-9,
) -> VerifyReport:
    """Referee ``partition``: :func:`check_artifact`, :func:`check_regions` and ``samples``
    uniform random parameters in the box.

    A sample belongs to the regions containing it within ``locate_tol`` (round-off: neighbours
    share their facets); if there are none, to those within ``tol`` (slivers left by dropped
    lower-dimensional regions), and if there are none either it is a hole. A wider
    ``locate_tol`` would be wrong: beside a facet the neighbour's law differs by ``|K_i - K_j|``
    times the distance, which is far above ``tol`` for steep laws. Counts holes (QP feasible, no
    region), points in two regions whose laws differ by more than ``tol``, and infeasible points
    inside a region; ``passed`` if the artifact and every region pass, all counts are zero and
    the law error of every region a point belongs to is at most ``tol * max(1, |z|_inf)``.

    Raises:
        MPQPError: ``samples`` < 1 or ``tol`` not a positive finite number.
    """
    if not (np.isfinite(tol) and tol > 0):
        raise MPQPError(f"tol must be a positive finite number, got {tol}")
    if samples < 1:
        raise MPQPError(f"samples must be at least 1, got {samples}")
    problems = _artifact_problems(partition, mpqp)
    artifact = tuple(message for message, _ in problems)
    checkable = not any(blocking for _, blocking in problems)
    regions = (
        check_regions(partition, mpqp, tol) if checkable else RegionCheck(0, 0, float("nan"), ())
    )
    counts = (
        check_samples(partition, mpqp, samples, seed, tol, locate_tol)
        if checkable
        else SampleCheck(samples, 0, float("nan"), 0, 0, 0, 0, False)
    )
    return VerifyReport(
        artifact=artifact,
        regions_checked=regions.regions,
        regions_failed=regions.n_failed,
        max_region_law_error=regions.max_law_error,
        failures=regions.failures,
        samples=samples,
        feasible=counts.feasible,
        max_abs_error=counts.max_abs_error,
        holes=counts.holes,
        overlaps_with_different_laws=counts.overlaps_with_different_laws,
        infeasible_but_claimed=counts.infeasible_but_claimed,
        unpolished=counts.unpolished,
        passed=not artifact and regions.passed and counts.passed,
    )


def check_samples(
    partition: PiecewiseAffine,
    mpqp: MPQP,
    samples: int = 10000,
    seed: int = 0,
    tol: float = 1e-6,
    locate_tol: float = 1e-9,
) -> SampleCheck:
    """The random-sample part of :func:`verify` (see there) for any piecewise-affine law over
    ``mpqp``'s box: holes, points in two regions whose laws differ, infeasible points claimed,
    and the largest law error."""
    rng = np.random.default_rng(seed)
    thetas = rng.uniform(mpqp.theta_lb, mpqp.theta_ub, size=(samples, mpqp.nth))
    offsets = partition.row_offsets
    inside = contains_matrix(partition.A, partition.b, offsets, thetas, locate_tol)
    referee = ReferenceQP(mpqp.H, mpqp.G)
    refs = [referee.solve(mpqp.F @ theta, mpqp.w + mpqp.S @ theta) for theta in thetas]
    # The second look (within tol) only where a feasible point is in no region: on the
    # unreduced tiltrotor M = 2 most of the box is infeasible, and this look cost as much as
    # the first.
    outside = [j for j in np.flatnonzero(~inside.any(axis=0)).tolist() if refs[j] is not None]
    near = dict(
        zip(
            outside,
            contains_matrix(partition.A, partition.b, offsets, thetas[outside], tol).T,
            strict=True,
        )
    )
    max_err, holes, overlaps, claimed, unpolished, feasible, passed_err = 0.0, 0, 0, 0, 0, 0, True
    for j in range(samples):
        theta, ref = thetas[j], refs[j]
        regions = np.flatnonzero(inside[:, j])
        if ref is None:
            claimed += int(regions.size > 0)
            continue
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
        err = float(np.max(np.abs(laws - ref.z)))
        max_err = max(max_err, err)
        passed_err &= err <= tol * max(1.0, float(np.max(np.abs(ref.z))))
    ok = passed_err and holes == 0 and overlaps == 0 and claimed == 0
    return SampleCheck(samples, feasible, max_err, holes, overlaps, claimed, unpolished, ok)
