"""Whether the firmware may compute in float: first-order estimates of its error from the
problem's conditioning, and the containment tolerance of each real type.

A float build must give the status of the double build and a ``u`` within :data:`FLOAT_RTOL` of
it, relative to ``max(1, |u|)``, on the box states. Three mechanisms move ``u`` in float, each
estimated over the parameter box from the tables alone (``u_f = 2^-24``):

* **the laws' cancellation**: a first move ``K x + c`` whose terms are much larger than the
  result loses their round-off, ``(nth + 1) u_f max (|K| |x|_box + |c|)`` (the dot-product
  bound; the rounding of x itself is ``u_f |K| |x|``, inside it);
* **the tolerance**: a point within the float containment tolerance of a facet may be given the
  law on the other side, which differs by up to twice the largest gain times that distance
  (the laws agree on the facet); for the active-set search the tolerance is a distance in the
  ``H`` metric of ``z``, at most ``sqrt((H^-1)_kk)`` times it in ``u_k``, on the rows and on
  the multipliers;
* **the KKT solves** of the active-set search: a multiplier system of condition ``kappa``
  returns ``z`` to ``nz u_f kappa max(1, |z_u|_box)``, the unconstrained move ``z_u`` being the
  size the solve cancels down to ``u``.

The estimates are bounds to first order, not the error at a typical state: a build whose
estimate passes :data:`FLOAT_RTOL` keeps it everywhere but in the tolerance's band around the
partition's outer boundary, where a status depends on the tolerance in any precision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltgen.firmware.active_set import (
    UNIT_ROUNDOFF,
    ActiveSetTables,
    distance_eps,
    round_up,
)
from tiltgen.firmware.search_tree import CompactPartition

__all__ = ["FLOAT_RTOL", "FloatError", "containment_eps", "float_error", "float_refusal"]

#: How far from the double build a float build may be, relative to max(1, |u|).
FLOAT_RTOL = 1e-4
#: Containment tolerance in double, as in the paper.
EPS_DOUBLE = 1e-8
# Float containment: a row A_r x - b_r is good to about (nth + 1) unit round-offs of its largest
# partial sum, bounded by the box and the offsets; four times that keeps a point in its region.
_EPS_SAFETY = 4.0


@dataclass(frozen=True)
class FloatError:
    """First-order estimates of ``|u_float - u_double| / max(1, |u|)`` of one search in float
    (see the module's docstring): the ``laws``' cancellation, the ``tolerance``'s and the KKT
    solves' (``kkt``, 0 but for the active-set search); ``gain`` is the largest gain of a law,
    ``kappa`` the largest condition number of a region's multiplier system (1 without one)."""

    laws: float
    tolerance: float
    kkt: float
    gain: float
    kappa: float

    @property
    def total(self) -> float:
        return self.laws + self.tolerance + self.kkt


def containment_eps(tables: CompactPartition, real: str) -> float:
    """The containment tolerance of the region rows: the paper's 1e-8 in double; in float the
    round-off of a row ``A_r x - b_r`` over the box, four times over, rounded up to one
    significant digit."""
    if real == "double":
        return EPS_DOUBLE
    theta_abs = np.maximum(np.abs(tables.theta_lb), np.abs(tables.theta_ub))
    scale = max(1.0, float(np.max(np.abs(tables.rows[:, :-1]) @ theta_abs, initial=0.0)))
    scale = max(scale, float(np.max(np.abs(tables.rows[:, -1]), initial=0.0)))
    return round_up(_EPS_SAFETY * UNIT_ROUNDOFF["float"] * (tables.nth + 1) * scale)


def float_error(
    tables: CompactPartition, qp: ActiveSetTables | None = None, H: np.ndarray | None = None
) -> FloatError:
    """The float error estimates of the tree and the sequential search (``qp`` None) or of the
    active-set search on ``qp`` (``H`` the mp-QP's Hessian), for the partition whose laws
    ``tables`` holds."""
    u_f = UNIT_ROUNDOFF["float"]
    theta_abs = np.maximum(np.abs(tables.theta_lb), np.abs(tables.theta_ub))
    K, c = tables.laws[:, :, :-1], tables.laws[:, :, -1]
    laws = (tables.nth + 1) * u_f * float(np.max(np.abs(K) @ theta_abs + np.abs(c)))
    gain = float(np.max(np.linalg.norm(K, axis=2)))
    if qp is None or H is None:
        return FloatError(laws, 2 * gain * containment_eps(tables, "float"), 0.0, gain, 1.0)
    # A move of z by d in the H metric moves u_k by at most d sqrt((H^-1)_kk).
    to_u = float(np.sqrt(np.max(np.diag(np.linalg.inv(H))[: tables.nu])))
    tolerance = 2 * distance_eps(qp, "float") * to_u
    kappa = qp.largest_condition
    zu = float(np.max(np.abs(qp.Ku) @ theta_abs, initial=0.0))
    return FloatError(laws, tolerance, qp.nz * u_f * kappa * max(1.0, zu), gain, kappa)


def float_refusal(
    tables: CompactPartition,
    searches: tuple[str, ...],
    qp: ActiveSetTables | None = None,
    H: np.ndarray | None = None,
) -> str | None:
    """Why ``searches`` cannot be emitted in float (one line), or None if every estimate is
    within :data:`FLOAT_RTOL`."""
    names = {"bst": "tree", "activeset": "active-set", "sequential": "sequential"}
    for search in searches:
        est = float_error(tables, qp, H) if search == "activeset" else float_error(tables)
        if est.total > FLOAT_RTOL:
            kkt = f", KKT solves {est.kkt:.1e} (condition up to {est.kappa:.1e})" if est.kkt else ""
            return (
                f"float would move the {names[search]} search's u by up to {est.total:.1e} "
                f"relative (> {FLOAT_RTOL:g}): laws' cancellation {est.laws:.1e} (gains up to "
                f"{est.gain:.1e}), tolerance {est.tolerance:.1e}{kkt}; emit in double"
            )
    return None
