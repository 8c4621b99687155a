"""The rows of the critical regions of a stack of active sets of one size.

For an active set ``A`` of the mp-LDP ``min 1/2|u|^2 s.t. M u <= E (t; 1)`` (Arnström & Axehill,
CDC 2024, eq. (5)-(7)): ``nu = (M_A M_A')^-1 E_A (t; 1)``, ``lambda = -nu``, ``u = M_A' nu``; the
region is ``lambda(t) >= 0`` (dual rows) and ``M_i u(t) <= E_i (t; 1)`` for ``i`` not in ``A``
(primal rows), intersected with the box and the parameter constraints.

The sets are handled as stacked arrays per active-set size: a small problem spends most of its
time in per-call overheads of numpy, which a stack pays once.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from tiltgen.explicit.solver.ldp import LDPForm
from tiltgen.explicit.tolerances import Tolerances

# What a row of a region's H-representation comes from (plain ints: compared in hot loops).
PRIMAL = 0  # a constraint not in the active set must hold
DUAL = 1  # a multiplier of the active set must stay non-negative
PARAM = 2  # a parameter constraint (constraint without z)
BOX = 3  # the parameter box


class RowStack(NamedTuple):
    """The H-representations ``A[j] t <= b[j]`` of a stack of candidates with ``k`` active rows.

    Per candidate: its ``m`` LDP rows (the ``m - k`` primal rows, then the ``k`` dual ones; unit,
    vanishing ones as ``0 t <= 1``), then the fixed rows (parameter constraints, box); ``l1`` the
    rows' l1 norms (the largest ``a't`` over the box), ``index`` the LDP row, or parameter/box row
    number, of each row. ``MMA`` (None for ``k = 0``) are the ``M_A M_A'``. ``licq_broken`` marks
    candidates whose ``M_A`` is numerically rank deficient, ``empty`` those the cheap rejection
    empties, ``weak`` the rows that vanish identically with a zero right-hand side.
    """

    A: np.ndarray
    b: np.ndarray
    l1: np.ndarray
    index: np.ndarray
    MMA: np.ndarray | None
    licq_broken: np.ndarray
    empty: np.ndarray
    weak: np.ndarray


class _RawRows(NamedTuple):
    """Per candidate the rows ``[a | -b]`` of its primal then dual rows (not normalised), its
    inactive LDP rows, ``M_A M_A'`` (None for an empty active set), and whether LICQ fails."""

    rows: np.ndarray
    inact: np.ndarray
    MMA: np.ndarray | None
    licq_broken: np.ndarray


class RegionRows:
    """The rows of critical regions for one mp-LDP, its constant rows precomputed."""

    def __init__(self, ldp: LDPForm, tol: Tolerances) -> None:
        self.ldp, self.tol = ldp, tol
        nf, n_param = ldp.nf, ldp.param_b.size
        eye = np.eye(nf)
        self.fixed_A = np.vstack([ldp.param_A, eye, -eye])
        self.fixed_b = np.concatenate([ldp.param_b, np.ones(2 * nf)])
        self.fixed_kinds = np.concatenate([np.full(n_param, PARAM), np.full(2 * nf, BOX)])
        self.fixed_index = np.concatenate([np.arange(n_param), np.arange(2 * nf)])
        # The box bound of a row is its l1 norm; a fixed row may already fail the cheap rejection.
        self.fixed_l1 = np.abs(self.fixed_A).sum(axis=1)
        self.fixed_reject = bool(np.any(self.fixed_l1 < tol.lowdim - self.fixed_b))
        self.n_box = 2 * nf
        self.n_rows = ldp.m + self.fixed_b.size
        self.scale = max(1.0, float(np.abs(ldp.E).max(initial=0.0)))
        self.eye_nz = np.eye(ldp.nz)
        self.arange_m = np.arange(ldp.m)
        self.empty_rows = -ldp.E
        self._kinds: dict[int, np.ndarray] = {}

    def kinds(self, k: int) -> np.ndarray:
        """Row kinds of a candidate with ``k`` active rows (cached, read only)."""
        kinds = self._kinds.get(k)
        if kinds is None:
            m = self.ldp.m
            kinds = np.concatenate([np.full(m - k, PRIMAL), np.full(k, DUAL), self.fixed_kinds])
            kinds.setflags(write=False)
            self._kinds[k] = kinds
        return kinds

    def stack(self, act: np.ndarray) -> RowStack:
        """The rows of the candidates ``act`` (active LDP rows, one candidate per row, sorted).

        Rows that vanish identically (the opposite bound of an active constraint, parallel or
        duplicated rows) stay in place as ``0 t <= 1``, so that every candidate has the same
        number of rows (which the stacked facet tests need): an infeasible one empties the
        set, and a zero one decides lexicographic optimality.
        """
        raw, inact, MMA, broken = self._raw_rows(act)
        nB, k = act.shape
        m, tol = self.ldp.m, self.tol
        A_raw, b_raw = raw[..., :-1], -raw[..., -1]
        # Filled in place, as concatenating the batch would copy it twice.
        A_all = np.empty((nB, self.n_rows, self.ldp.nf))
        b_all = np.empty((nB, self.n_rows))
        l1_all = np.empty((nB, self.n_rows))
        index_all = np.empty((nB, self.n_rows), dtype=np.intp)
        A_all[:, m:], b_all[:, m:], l1_all[:, m:] = self.fixed_A, self.fixed_b, self.fixed_l1
        index_all[:, : m - k], index_all[:, m - k : m] = inact, act
        index_all[:, m:] = self.fixed_index
        A_rows, b_rows, l1 = A_all[:, :m], b_all[:, :m], l1_all[:, :m]
        # np.linalg.norm(A_raw, axis=2), without its wrapper
        norms = np.sqrt(np.add.reduce(A_raw * A_raw, axis=2))
        zero_tol = tol.zero * self.scale
        vanish = norms <= zero_tol
        norms[vanish] = 1.0
        np.divide(A_raw, norms[:, :, None], out=A_rows)
        np.divide(b_raw, norms, out=b_rows)
        A_rows[vanish] = 0.0
        b_vanish = np.where(vanish, b_raw, 0.0)
        b_rows[vanish] = 1.0
        # Cheap rejection before the LDP: a row that no point of the box satisfies with margin,
        # or a vanishing row that fails everywhere.
        np.add.reduce(np.abs(A_rows), axis=2, out=l1)
        empty = (l1 < tol.lowdim - b_rows).any(axis=1) | (b_vanish < -zero_tol).any(axis=1)
        weak = vanish & (np.abs(b_vanish) <= zero_tol)
        return RowStack(A_all, b_all, l1_all, index_all, MMA, broken, empty, weak)

    def _raw_rows(self, act: np.ndarray) -> _RawRows:
        """The :class:`_RawRows` of the candidates ``act``."""
        ldp = self.ldp
        (nB, k), m = act.shape, ldp.m
        broken = np.zeros(nB, dtype=bool)
        if not k:
            rows = np.broadcast_to(self.empty_rows, (nB, *self.empty_rows.shape))
            return _RawRows(rows, self.arange_m, None, broken)
        MMA = ldp.MM[act[:, :, None], act[:, None, :]]
        if k > 1:
            # Cholesky pivots can stay large on a numerically singular M_A M_A', so test the
            # smallest singular value of M_A (unit rows) itself; one row has MMA = [[1]].
            broken = np.linalg.eigvalsh(MMA)[:, 0] < self.tol.licq**2
            MMA[broken] = self.eye_nz[:k, :k]  # keep the solve defined
        T = np.linalg.solve(MMA, ldp.E[act])  # (nB, k, nf + 1)
        # primal residual M_i u - E_i (zero on A), the rows of MM being its columns
        R = np.matmul(ldp.MM[act].transpose(0, 2, 1), T) - ldp.E
        inactive = np.ones((nB, m), dtype=bool)
        inactive[np.arange(nB)[:, None], act] = False
        inact = inactive.nonzero()[1].reshape(nB, m - k)
        rows = np.empty((nB, m, T.shape[2]))
        rows[:, : m - k] = R[np.arange(nB)[:, None], inact]
        rows[:, m - k :] = T
        return _RawRows(rows, inact, MMA, broken)
