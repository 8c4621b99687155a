"""The minimal H-representation of critical regions and a witness point beyond each facet.

Rows that cannot bind anywhere in the box are dropped without an LDP, and so are rows that
:func:`_projection_witnesses` certifies as facets or :func:`_box_dual_bound` shows redundant.
Every other row gets one feasibility LDP "is there a point of the region without this row that
violates it by ``facet``?", tested in order and removed as soon as found redundant (so duplicated
rows keep exactly one copy). The centring and the projections run on stacks of regions with the
same number of rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from tiltgen.explicit.checked_daqp import INF, ClosestPoint
from tiltgen.explicit.tolerances import Tolerances

if TYPE_CHECKING:
    from tiltgen.explicit.solver.subproblems import Candidate

# Speed tuning, not tolerances:
BATCH_ENTRIES = 1 << 20  # entries of the largest (candidates x rows x rows) array of a batch
# Regions with more (open row, facet, breakpoint, coordinate) combinations than this are left to
# the LDPs: with many parameters the dual bound is weak there and costly.
_BOUND_WORK = 20_000


class Facets(NamedTuple):
    """The facets of one region: their row indices (into the candidate's ``A``), per facet a point
    in the box just beyond it (NaN for box facets) and the point of the region's closure on it
    that witness was taken from, and a central interior point of the region."""

    rows: np.ndarray
    witnesses: np.ndarray
    on: np.ndarray
    center: np.ndarray


def facets_batch(
    cands: Sequence[Candidate], points: ClosestPoint, tol: Tolerances, n_box: int, batch: int
) -> list[Facets]:
    """The :class:`Facets` of each REGION candidate (all with the same number of rows, the box
    rows last), in stacks of at most ``batch``; ``points`` solves the facet LDPs."""
    out: list[Facets] = []
    for lo in range(0, len(cands), batch):
        out.extend(_stack_facets(cands[lo : lo + batch], points, tol, n_box))
    return out


def _stack_facets(
    chunk: Sequence[Candidate], points: ClosestPoint, tol: Tolerances, n_box: int
) -> list[Facets]:
    """:func:`facets_batch` for one stack of candidates."""
    A = np.stack([c.A for c in chunk])
    b = np.stack([c.b for c in chunk])
    l1 = np.stack([c.l1 for c in chunk])
    # The box rows are the last ones (they always can bind); the box bound of a row is its l1
    # norm.
    can_bind = l1 > b
    can_bind[:, -n_box:] = True
    t0 = _center(np.stack([c.t0 for c in chunk]), A, b)
    is_facet, on = _projection_witnesses(A, b, t0, tol.facet)
    is_facet &= can_bind
    open_rows = can_bind & ~is_facet
    # Rows shown redundant by the dual bound (against the certified facets only, so all of them
    # at once) would have an LDP that finds nothing.
    redundant = _dual_bound_redundant(A, b, open_rows, is_facet, n_box, tol.redundant)
    upper = np.where(can_bind & ~redundant, b, INF)
    for i, todo in enumerate(open_rows & ~redundant):
        for r, x in _facet_ldps(points, A[i], b[i], upper[i], t0[i], todo, tol.facet):
            is_facet[i, r] = True
            on[i, r] = x
    witnesses = on + tol.witness * A
    np.minimum(np.maximum(witnesses, -1.0, out=witnesses), 1.0, out=witnesses)  # np.clip
    witnesses[:, -n_box:] = np.nan
    out = []
    for i in range(len(chunk)):
        rows = is_facet[i].nonzero()[0]
        out.append(Facets(rows, witnesses[i, rows], on[i, rows], t0[i]))
    return out


def _facet_ldps(
    points: ClosestPoint,
    A: np.ndarray,
    b: np.ndarray,
    upper: np.ndarray,
    t: np.ndarray,
    todo: np.ndarray,
    margin: float,
) -> list[tuple[int, np.ndarray]]:
    """The facets among the rows ``todo`` of the region ``A t <= b`` (central point ``t``), with
    the points they were found by: one LDP per row, in order, for the point closest to ``t`` at
    least ``margin`` beyond the row within the other rows of ``upper`` (``b``, INF where
    dropped; changed). A redundant row is dropped from ``upper`` at once, so that the rows after
    it are tested without it."""
    lower = np.full(b.size, -INF)
    found = []
    for r in todo.nonzero()[0].tolist():
        upper[r], lower[r] = INF, b[r] + margin
        x = points.closest(t, A, upper, lower, lower_rows=(r,))
        lower[r] = -INF
        if x is not None:
            upper[r] = b[r]
            found.append((r, x))
    return found


def _dual_bound_redundant(
    A: np.ndarray,
    b: np.ndarray,
    open_rows: np.ndarray,
    facets: np.ndarray,
    n_box: int,
    gap: float,
) -> np.ndarray:
    """Per region of the stack ``A t <= b`` (rows masked by ``open_rows`` and by the certified
    ``facets``), the open rows that a dual bound over the box and the certified facets (not the
    last ``n_box`` rows, the box) shows to stay below their bound by ``gap``.

    Regions with more than ``_BOUND_WORK`` combinations are left to the LDPs. The others are
    stacked, with their facets first (padding facets are zero rows, which only add the candidate
    ``y = 0`` to the bound).
    """
    redundant = np.zeros(open_rows.shape, dtype=bool)
    facets = facets.copy()
    facets[:, -n_box:] = False
    n_open, n_facets = open_rows.sum(axis=1), facets.sum(axis=1)
    nf = A.shape[2]
    work = n_open * n_facets * nf * nf
    use = ((n_open > 0) & (n_facets > 0) & (work <= _BOUND_WORK)).nonzero()[0]
    if not use.size:
        return redundant
    n_r, n_f = int(n_open[use].max()), int(n_facets[use].max())
    step = max(1, BATCH_ENTRIES // (n_r * n_f * nf))
    for part in (use[lo : lo + step] for lo in range(0, use.size, step)):
        # the open rows and the facets first, in row order; padding facets are zero rows
        region = part[:, None]
        rows = np.argsort(~open_rows[part], axis=1, kind="stable")[:, :n_r]
        frows = np.argsort(~facets[part], axis=1, kind="stable")[:, :n_f]
        AF, bF = A[region, frows], b[region, frows]
        padding = ~facets[region, frows]
        AF[padding] = 0.0
        bF[padding] = 0.0
        bound = _box_dual_bound(A[region, rows], AF, bF)
        below = (bound < b[region, rows] - gap) & open_rows[region, rows]
        hit = below.nonzero()
        redundant[part[hit[0]], rows[hit]] = True
    return redundant


def _center(t: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Move each point ``t[i]`` towards the middle of its region ``A[i] t <= b[i]`` by chord
    midpoints along the axes (stacked regions).

    A central point makes the facet witnesses (closest points beyond each facet) fall in the
    middle of their facets rather than on ridges.
    """
    t = t.copy()
    # Per axis the chord's ends: the least slack / coefficient over the rows with a positive
    # coefficient (upwards) and with a negative one (downwards, as -max). Rows without the axis
    # divide by one and are masked out. Axis-major copies keep the slices contiguous.
    cols = np.ascontiguousarray(A.transpose(2, 0, 1))
    up_rows, down_rows = cols > 0, cols < 0
    safe = np.where(up_rows | down_rows, cols, 1.0)
    least, most = np.minimum.reduce, np.maximum.reduce
    for _ in range(2):
        for j in range(t.shape[1]):
            ratio = (b - np.matmul(A, t[:, :, None])[:, :, 0]) / safe[j]
            up = least(ratio, axis=1, where=up_rows[j], initial=INF)
            down = -most(ratio, axis=1, where=down_rows[j], initial=-INF)
            t[:, j] += 0.5 * (up - down)
    return t


def _projection_witnesses(
    A: np.ndarray, b: np.ndarray, t: np.ndarray, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``{A x <= b}`` (unit rows, ``t`` inside) certified as facets without an LDP.

    Row ``r`` is a facet if the projection of ``t`` onto its hyperplane, moved ``margin`` beyond
    it, satisfies every other row: that point is then exactly what the facet LDP of
    :func:`_facet_ldps` returns (the closest point to ``t`` beyond the row), so certified rows get
    the same witness as with the LDP. Returns the mask and the points (rows). Leading dimensions
    of ``A``, ``b`` and ``t`` are a batch of such sets.
    """
    beyond = b - np.matmul(A, t[..., None])[..., 0] + margin
    points = t[..., None, :] + beyond[..., None] * A
    slack = b[..., None, :] - np.matmul(points, np.swapaxes(A, -1, -2))
    diagonal = np.arange(b.shape[-1])
    slack[..., diagonal, diagonal] = 0.0
    return (slack >= 0.0).all(axis=-1), points


def _box_dual_bound(Ar: np.ndarray, AF: np.ndarray, bF: np.ndarray) -> np.ndarray:
    """Per problem ``i`` and row ``a`` of ``Ar[i]``, an upper bound of ``a't`` over
    ``{AF[i] t <= bF[i]} ∩ [-1, 1]^nf``.

    Weak duality: for ``y >= 0`` and ``t`` in the set, ``a't = y'AF t + (a - AF'y)'t <=
    y'bF + |a - AF'y|_1``. The bound is the least of these over the ``y`` on one row ``p`` of
    ``AF`` at the breakpoints ``y_p = a_j / AF_pj >= 0`` of this piecewise-linear function (the
    exact maximum wherever it is attained on the box and at most one row of ``AF``). It is
    sound for any ``y >= 0`` whatever the rounding in choosing it, so it only ever errs towards
    "not shown redundant".
    """
    n, n_rows, nf = Ar.shape
    n_facets = AF.shape[1]
    # Every (problem, row, facet) triple along one long last axis, coordinates first: numpy's
    # broadcasting over short trailing axes costs more than the arithmetic here.
    shape = (nf, n, n_rows, n_facets)
    a, f, b = np.empty(shape), np.empty(shape), np.empty(shape[1:])
    a[...] = Ar.transpose(2, 0, 1)[..., None]
    f[...] = AF.transpose(2, 0, 1)[:, :, None, :]
    b[...] = bF[:, None, :]
    a, f = a.reshape(nf, -1), f.reshape(nf, -1)
    # mu[j] = y_p = a_j / AF_pj, the breakpoints; 0 where AF_pj = 0 (that candidate is y = 0,
    # the l1 bound itself)
    mu = np.divide(a, f, out=np.zeros(a.shape), where=f != 0.0)
    value = mu * b.reshape(-1)
    for row_a, row_f in zip(a, f, strict=True):
        value += np.abs(row_a - mu * row_f)
    value[mu < 0.0] = np.inf
    return np.minimum.reduce(value).reshape(shape[1:]).min(axis=-1)
