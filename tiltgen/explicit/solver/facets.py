"""The minimal H-representation of critical regions and a witness point beyond each facet.

Rows that cannot bind anywhere in the box are dropped without an LDP, and so are rows that
:func:`_projection_witnesses` certifies as facets or :func:`_front_facet_redundant` shows
redundant (by one or two certified facets in front of the row, and the box).
Every other row gets one LDP "the point closest to the centre of the region without this row
that violates it by ``facet``", solved in closed form where its answer has a few active rows
(:func:`_small_active_set_witnesses`), else by DAQP, tested in order and removed as soon as found
redundant (so duplicated rows keep exactly one copy); DAQP's "redundant" is checked where a
nearly parallel row could leave the region reaching beyond ``lowdim`` past the row. The
centring, the projections and the closed forms run on stacks of regions with the same number
of rows.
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
# The facet LDPs whose answer has at most this many active rows are solved in closed form.
_KKT_ROWS = 4
# With fewer parameters a facet LDP costs ~10 us, and the closed form's cost per stack outweighs
# what it spares (2-3 parameter examples: 5-15 % slower with it; 4 to 24 parameters, 2-6 % faster).
_KKT_PARAMETERS = 4
_KKT_GRAM = 1e-8  # least pivot of the active rows' Gram matrix (unit rows) to solve with
_KKT_MU = 1e3  # largest multiplier of a closed-form answer (its round-off stays below 1e-11)


class Facets(NamedTuple):
    """The facets of one region: their row indices (into the candidate's ``A``), per facet the
    point of the region's closure on it that its witness is taken from (see
    :func:`.coverage.beyond_facets`), and a central interior point of the region."""

    rows: np.ndarray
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
    MM = np.matmul(A, np.swapaxes(A, 1, 2))
    twinned = _twinned(MM, tol.twin)
    is_facet, on, violated = _projection_witnesses(A, b, t0, tol.facet)
    n_violated = violated.sum(axis=-1)
    is_facet &= can_bind
    open_rows = can_bind & ~is_facet
    upper = np.where(can_bind, b, INF)
    todo = open_rows.copy()
    if A.shape[2] >= _KKT_PARAMETERS:
        # Where the projection crosses few rows the LDP's answer has few active rows (on the
        # tiltrotor three quarters of those with one crossed row are certified so, a third of
        # those with three).
        likely = todo & (n_violated < _KKT_ROWS)
        feasible = tol.checks.feasible
        certified = _small_active_set_witnesses(A, MM, b, upper, t0, likely, tol.facet, feasible)
        for i, r, x in certified:
            is_facet[i, r] = True
            on[i, r] = x
            todo[i, r] = False
    # Rows shown redundant by the dual bound (against the facets certified so far, by the
    # projections and the closed forms, so all of them at once) would have an LDP that finds
    # nothing.
    redundant = _front_facet_redundant(A, b, todo, is_facet, violated, n_box, tol.redundant)
    upper[redundant] = INF
    todo &= ~redundant
    for i, row_todo in enumerate(todo):
        for r, x in _facet_ldps(points, A[i], b[i], upper[i], t0[i], row_todo, twinned[i], tol):
            is_facet[i, r] = True
            on[i, r] = x
    out = []
    for i in range(len(chunk)):
        rows = is_facet[i].nonzero()[0]
        out.append(Facets(rows, on[i, rows], t0[i]))
    return out


def _facet_ldps(
    points: ClosestPoint,
    A: np.ndarray,
    b: np.ndarray,
    upper: np.ndarray,
    t: np.ndarray,
    todo: np.ndarray,
    twinned: np.ndarray,
    tol: Tolerances,
) -> list[tuple[int, np.ndarray]]:
    """The facets among the rows ``todo`` of the region ``A t <= b`` (central point ``t``), with
    the points they were found by: one LDP per row, in order, for the point closest to ``t`` at
    least ``tol.facet`` beyond the row within the other rows of ``upper`` (``b``, INF where
    dropped; changed). A redundant row is dropped from ``upper`` at once, so that the rows after
    it are tested without it. DAQP's "redundant" is checked by
    :meth:`~tiltgen.explicit.checked_daqp.ClosestPoint.central_point` where rows within
    ``tol.twin`` of parallel to the tested one (``twinned[r]``) would leave the region
    reaching more than ``tol.lowdim`` beyond it (:func:`_deep_twins`)."""
    lower = np.full(b.size, -INF)
    found = []
    region = points.on(t, A)
    has_twin = twinned.any(axis=1).tolist()
    for r in todo.nonzero()[0].tolist():
        upper[r], lower[r] = INF, b[r] + tol.facet
        x = region.closest(upper, lower, lower_rows=(r,))
        if x is None and has_twin[r] and _deep_twins(A, upper, r, b[r] + tol.lowdim, twinned[r]):
            # the rows of least slack where the row is tight carry a certificate, if any
            x = points.central_point(A, upper, lower, t + (lower[r] - A[r] @ t) * A[r])
        lower[r] = -INF
        if x is not None:
            upper[r] = b[r]
            found.append((r, x))
    return found


def _twinned(MM: np.ndarray, twin: float) -> np.ndarray:
    """Per region (``MM = A A'``, unit rows, stacked or one), the pairs of distinct rows within
    ``twin`` of parallel: the rows whose LDP's verdict "redundant" may need a check."""
    twinned = MM > 1.0 - twin
    diagonal = np.arange(MM.shape[-1])
    twinned[..., diagonal, diagonal] = False
    return twinned


def _deep_twins(
    A: np.ndarray, upper: np.ndarray, r: int, depth: float, twinned: np.ndarray
) -> bool:
    """Whether rows ``twinned`` (nearly parallel to row ``r``) are left in ``upper`` (finite)
    and none of them keeps ``A[r] t`` below ``depth`` over the box by itself (``A[r] t <=
    upper_j + |A_j - A[r]|_1`` there): where row ``r`` is dropped wrongly, the region then
    reaches that far beyond it."""
    twins = (twinned & (upper < INF)).nonzero()[0]
    if not twins.size:
        return False
    return bool((upper[twins] + np.abs(A[twins] - A[r]).sum(axis=1)).min() > depth)


def _small_active_set_witnesses(
    A: np.ndarray,
    MM: np.ndarray,
    b: np.ndarray,
    upper: np.ndarray,
    t: np.ndarray,
    todo: np.ndarray,
    margin: float,
    feasible: float,
) -> list[tuple[int, int, np.ndarray]]:
    """The facet LDPs of the rows ``todo`` (per region of the stack ``A t <= upper``, central
    points ``t``; ``MM`` is ``A A'``) whose answer has at most ``_KKT_ROWS`` active rows, solved
    in closed form for all of them at once: ``(region, row, point)`` per row certified.

    From the projection of ``t`` beyond row ``r`` (what :func:`_projection_witnesses` tried),
    the most violated row joins the active set and ``t`` is projected onto the active rows'
    hyperplanes again, up to ``_KKT_ROWS`` rows. Where the point then violates no row by more
    than ``feasible`` (the check of DAQP's answers) and its multipliers have the KKT signs, it
    is the LDP's unique answer, up to round-off, and row ``r`` is a facet. That holds with all
    the other rows present, so it holds too after the LDPs in order drop redundant ones.
    Elsewhere (a multiplier of the wrong sign, more rows) DAQP decides.
    """
    found: list[tuple[int, int, np.ndarray]] = []
    region, row = todo.nonzero()
    if not region.size:
        return found
    # On the rows' values: a x = (A t) + (A A') mu for x = t + A' mu, so a step costs (rows x
    # active rows) per LDP, not (rows x parameters); x itself is formed only where certified.
    At = np.matmul(A, t[:, :, None])[:, :, 0]
    step = max(1, BATCH_ENTRIES // (A.shape[1] * _KKT_ROWS))
    for lo in range(0, region.size, step):
        i, r = region[lo : lo + step], row[lo : lo + step]
        n = i.size
        bound = upper[i]
        bound[np.arange(n), r] = INF  # row r bounds from below, by value[:, 0]
        active = np.empty((n, _KKT_ROWS), dtype=np.intp)
        value = np.empty((n, _KKT_ROWS))
        rows = np.empty((n, _KKT_ROWS, A.shape[1]))  # the active rows of A A'
        L = np.zeros((n, _KKT_ROWS, _KKT_ROWS))  # Cholesky factor of their Gram matrix
        new, new_value = r, b[i, r] + margin
        for k in range(_KKT_ROWS):
            active[:, k], value[:, k], rows[:, k] = new, new_value, MM[i, new]
            # the new row of L: L[:k, :k] l = (a_j' a_new)_j, pivot a_new'a_new - |l|^2
            cross = np.take_along_axis(rows[:, :k], new[:, None, None], axis=2)[:, :, 0]
            l_new = _forward(L, k, cross)
            pivot = MM[i, new, new] - (l_new * l_new).sum(axis=1)
            ok = pivot > _KKT_GRAM  # else a dependent row would be round-off's choice
            L[:, k, :k], L[:, k, k] = l_new, np.sqrt(np.where(ok, pivot, 1.0))
            gap = value[:, : k + 1] - np.take_along_axis(At[i], active[:, : k + 1], axis=1)
            mu = _backward(L, k + 1, _forward(L, k + 1, gap))
            excess = At[i] + np.einsum("pkm,pk->pm", rows[:, : k + 1], mu) - bound
            worst = excess.argmax(axis=1)
            # KKT of min |x - t|^2 / 2 with a_r x >= value_r and a x <= value on the others:
            # x = t + mu_r a_r + sum mu_q a_q with mu_r >= 0 and mu_q <= 0. Small multipliers
            # keep the round-off of the values far below the acceptance.
            signs = ok & (mu[:, 0] >= 0.0) & (mu[:, 1:] <= 0.0).all(axis=1)
            signs &= np.abs(mu).max(axis=1) <= _KKT_MU
            done = signs & (excess[np.arange(n), worst] <= feasible)
            if done.any():
                x = t[i[done]] + np.einsum(
                    "pk,pkf->pf", mu[done], A[i[done, None], active[done, : k + 1]]
                )
                found.extend(zip(i[done].tolist(), r[done].tolist(), x, strict=True))
            keep = (signs & ~done).nonzero()[0]
            if k + 1 == _KKT_ROWS or not keep.size:
                break
            i, r, bound, active, value, rows, L = (
                i[keep],
                r[keep],
                bound[keep],
                active[keep],
                value[keep],
                rows[keep],
                L[keep],
            )
            n, new = keep.size, worst[keep]
            new_value = upper[i, new]
    return found


def _forward(L: np.ndarray, k: int, y: np.ndarray) -> np.ndarray:
    """``L[:, :k, :k]^-1 y`` for a stack of lower triangular ``L`` (``y`` of ``k`` columns)."""
    out = np.empty((y.shape[0], k))
    for j in range(k):
        out[:, j] = (y[:, j] - (L[:, j, :j] * out[:, :j]).sum(axis=1)) / L[:, j, j]
    return out


def _backward(L: np.ndarray, k: int, y: np.ndarray) -> np.ndarray:
    """``L[:, :k, :k]^-T y`` for a stack of lower triangular ``L``."""
    out = np.empty((y.shape[0], k))
    for j in reversed(range(k)):
        out[:, j] = (y[:, j] - (L[:, j + 1 : k, j] * out[:, j + 1 :]).sum(axis=1)) / L[:, j, j]
    return out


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
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows of ``{A x <= b}`` (unit rows, ``t`` inside) certified as facets without an LDP.

    Row ``r`` is a facet if the projection of ``t`` onto its hyperplane, moved ``margin`` beyond
    it, satisfies every other row: that point is then exactly what the facet LDP of
    :func:`_facet_ldps` returns (the closest point to ``t`` beyond the row), so certified rows get
    the same witness as with the LDP. Returns the mask, the points (rows) and per row the mask of
    the other rows its point violates. Leading dimensions of ``A``, ``b`` and ``t`` are a batch
    of such sets.
    """
    beyond = b - np.matmul(A, t[..., None])[..., 0] + margin
    points = t[..., None, :] + beyond[..., None] * A
    slack = b[..., None, :] - np.matmul(points, np.swapaxes(A, -1, -2))
    diagonal = np.arange(b.shape[-1])
    slack[..., diagonal, diagonal] = 0.0
    violated = slack < 0.0
    return ~violated.any(axis=-1), points, violated


def _front_facet_redundant(
    A: np.ndarray,
    b: np.ndarray,
    open_rows: np.ndarray,
    facets: np.ndarray,
    violated: np.ndarray,
    n_box: int,
    gap: float,
) -> np.ndarray:
    """Per region of the stack ``A t <= b``, the open rows ``r`` that one or two certified
    facets in front of them (violated where the central point's projection onto ``r`` lies,
    ``violated[i, r, f]``; not box rows) show to stay below their bound by ``gap``.

    Weak duality: over the box and ``{a_f t <= b_f}``, ``a_r t <= sum mu_f b_f + |a_r - sum
    mu_f a_f|_1`` for any ``mu >= 0``. With one facet ``mu = max(a_r' a_f, 0)`` (on 300 regions
    of the unreduced tiltrotor M = 1 it shows 1978 of the 1980 rows that the best ``mu`` shows,
    and facets behind a row add none); then, for the rows left, with two facets the
    least-squares ``mu`` of ``a_r`` on them where it is non-negative (an eighth of those rows
    there). Sound whatever the rounding in choosing ``mu``.
    """
    redundant = np.zeros(open_rows.shape, dtype=bool)
    facets = facets.copy()
    facets[:, -n_box:] = False
    i, r, f = np.nonzero(open_rows[:, :, None] & facets[:, None, :] & violated)
    step = max(1, BATCH_ENTRIES // A.shape[2])
    for lo in range(0, i.size, step):
        ii, rr, ff = i[lo : lo + step], r[lo : lo + step], f[lo : lo + step]
        ar, af = A[ii, rr], A[ii, ff]
        mu = np.maximum(_dots(ar, af), 0.0)
        bound = mu * b[ii, ff] + np.abs(ar - mu[:, None] * af).sum(axis=1)
        hit = bound < b[ii, rr] - gap
        redundant[ii[hit], rr[hit]] = True
    left = ~redundant[i, r]
    i, r, f = i[left], r[left], f[left]
    first, second = _pairs_within(i * A.shape[1] + r)
    for lo in range(0, first.size, step):
        p, q = first[lo : lo + step], second[lo : lo + step]
        ii, rr, ff, gg = i[p], r[p], f[p], f[q]
        ar, af, ag = A[ii, rr], A[ii, ff], A[ii, gg]
        ff_, fg, gg_ = _dots(af, af), _dots(af, ag), _dots(ag, ag)
        rf, rg = _dots(ar, af), _dots(ar, ag)
        det = ff_ * gg_ - fg * fg
        ok = det > _KKT_GRAM
        det = np.where(ok, det, 1.0)
        mu_f, mu_g = (gg_ * rf - fg * rg) / det, (ff_ * rg - fg * rf) / det
        ok &= (mu_f >= 0.0) & (mu_g >= 0.0)
        rest = ar - mu_f[:, None] * af - mu_g[:, None] * ag
        bound = mu_f * b[ii, ff] + mu_g * b[ii, gg] + np.abs(rest).sum(axis=1)
        hit = ok & (bound < b[ii, rr] - gap)
        redundant[ii[hit], rr[hit]] = True
    return redundant


def _pairs_within(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs ``(p, q)``, ``p < q``, of entries with equal ``keys`` (sorted)."""
    n = keys.size
    counts = np.searchsorted(keys, keys, side="right") - np.arange(n) - 1
    p = np.repeat(np.arange(n), counts)
    start = np.cumsum(counts) - counts
    return p, p + 1 + np.arange(p.size) - np.repeat(start, counts)


def _dots(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The dot products of the rows of ``x`` and ``y``."""
    return np.einsum("pj,pj->p", x, y)
