"""Cuts of the feasible parameter set from witnesses where the QP is infeasible.

Such a witness ``w = p + s a`` lies beyond the facet ``a't = beta`` of a region ``R`` (``a``
unit, ``p`` on the facet) and outside the feasible set ``F``, which is convex and contains ``R``.
So the segment from ``p`` to ``w`` leaves ``F`` at some ``q = p + s' a``, ``s' <= s``, where ``F``
has a supporting hyperplane ``g't <= g'q`` (``g`` unit). ``R``'s facet contains the ball of radius
``rho`` about ``p`` in its hyperplane, so ``g = alpha a + h`` with ``h`` orthogonal to ``a`` and
``rho |h| <= alpha s'`` (then ``alpha > 0``). For any ``t``,
``g'(t - q) >= alpha (a'(t - p) - s' - (s' / rho) |t - p|)``, so ``t`` is outside ``F`` when
``a't - beta > s (1 + |t - p| / rho)``; twice that plus a round-off margin is required. This is
as sound as the QP verdict at ``w`` it rests on, and it saves the QPs that would show most random
samples beyond the feasible set infeasible.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from tiltgen.explicit.polytope import concatenated_ranges
from tiltgen.explicit.tolerances import CoverageTolerances


class Cuts(NamedTuple):
    """One row per cut: the facet ``a't <= beta`` (``a`` unit), the point ``p`` on it the witness
    was taken from, the witness's distance ``s`` beyond it and the radius ``rho`` of a ball about
    ``p`` within the facet."""

    a: np.ndarray
    beta: np.ndarray
    p: np.ndarray
    s: np.ndarray
    rho: np.ndarray


class InfeasibleCuts:
    """The cuts made of the witnesses found infeasible so far, in ``nf`` parameters."""

    def __init__(self, nf: int, tol: CoverageTolerances) -> None:
        self.tol = tol
        self.cuts = Cuts(
            np.zeros((0, nf)), np.zeros(0), np.zeros((0, nf)), np.zeros(0), np.zeros(0)
        )

    def beyond(self, points: np.ndarray) -> np.ndarray:
        """Per point (rows): whether a cut shows it infeasible."""
        out = np.zeros(points.shape[0], dtype=bool)
        a, beta, p, s, rho = self.cuts
        if not beta.size or not points.shape[0]:
            return out
        margin = a @ points.T - beta[:, None]  # (cuts, points)
        # The bound is at least 2 s + roundoff (|t - p| >= 0): only pairs beyond that need |t - p|.
        cut, k = (margin > 2.0 * s[:, None] + self.tol.roundoff).nonzero()
        dist = np.sqrt(((points[k] - p[cut]) ** 2).sum(axis=1))
        need = 2.0 * s[cut] * (1.0 + dist / rho[cut]) + self.tol.roundoff
        out[k[margin[cut, k] > need]] = True
        return out

    def add(
        self,
        rows: np.ndarray,
        offsets: np.ndarray,
        source: np.ndarray,
        facet: np.ndarray,
        on: np.ndarray,
        witness: np.ndarray,
    ) -> None:
        """Add the cuts of infeasible witnesses (rows of ``witness``) beyond facet ``facet[i]``
        of region ``source[i]``, taken from the point ``on[i]`` on it (all at once); regions'
        rows ``[A | -b]`` as stacked by :meth:`.region_store.RegionStore.rows`. Witnesses
        clipped to the box (off the facet's normal) or from a point without room on the facet
        make no cut."""
        nf = rows.shape[1] - 1
        facet = offsets[source] + facet
        a, beta = rows[facet, :nf], -rows[facet, nf]
        p = on - (np.einsum("ij,ij->i", a, on) - beta)[:, None] * a  # onto the facet's hyperplane
        s = np.einsum("ij,ij->i", a, witness) - beta
        keep = (s > 0.0) & (np.abs(witness - p - s[:, None] * a).max(axis=1) <= self.tol.on_normal)
        if not keep.any():
            return
        rho = self._radii(rows, offsets, source, facet, a, p)
        keep &= np.isfinite(rho) & (rho > 0.0)
        old = self.cuts
        self.cuts = Cuts(
            np.vstack((old.a, a[keep])),
            np.concatenate((old.beta, beta[keep])),
            np.vstack((old.p, p[keep])),
            np.concatenate((old.s, s[keep])),
            np.concatenate((old.rho, rho[keep])),
        )

    def _radii(
        self,
        rows: np.ndarray,
        offsets: np.ndarray,
        source: np.ndarray,
        facet: np.ndarray,
        a: np.ndarray,
        p: np.ndarray,
    ) -> np.ndarray:
        """Per cut the radius of the largest ball about ``p`` within its facet (row ``facet`` of
        the stacked rows, normal ``a``) inside the source region: per other row the slack at
        ``p`` over the length of the row's part across ``a``; NaN where ``p`` is not strictly
        inside the other rows."""
        nf = rows.shape[1] - 1
        sizes = np.diff(offsets)[source]
        row, starts = concatenated_ranges(offsets[source], sizes)
        cut = np.repeat(np.arange(source.size), sizes)
        A, own = rows[row, :nf], row == facet[cut]
        slack = -rows[row, nf] - np.einsum("ij,ij->i", A, p[cut])
        slack[own] = np.inf  # the facet's own row
        across = np.sqrt(np.maximum(1.0 - np.einsum("ij,ij->i", A, a[cut]) ** 2, 0.0))
        ratio = np.divide(
            slack, across, out=np.full(row.size, np.inf), where=across > self.tol.parallel
        )
        rho = np.minimum.reduceat(ratio, starts)
        return np.where(np.minimum.reduceat(slack, starts) > 0.0, rho, np.nan)
