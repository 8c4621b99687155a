"""Rows of an mp-LDP that cannot matter, dropped before the exploration: any mp-QP file, reduced
or not, is solved as given.

* Duplicate and scaled-duplicate rows: in the normalised form (:mod:`.ldp`, unit ``M`` rows) a
  scaled duplicate is a duplicate. Of each group the last copy is kept, the one the
  lexicographic rule of :mod:`.lex` makes active (``E_i + eps^(i+1)`` is tightest for the
  largest ``i``), so that the regions name the rows they named with every copy present.
* Rows strictly redundant over the box: one LP per row in ``(u, t)`` over the rows still kept,
  the parameter constraints and the box; a row whose largest value stays ``redundant`` below its
  bound is never active, not even weakly, at any feasible parameter, is no facet of any critical
  region and does not bind in any of the solver's least-distance problems, so dropping it changes
  nothing but the work. Rows that only touch the feasible set (a redundant row that is weakly
  active, as in :func:`tiltgen.explicit.examples.primal_degenerate`) are kept: they can name
  the active set the lexicographic rule picks.
* Rows on the parameters alone are the parameter constraints of the LDP (cuts of the feasible
  parameter set, :func:`.ldp.to_ldp`), duplicates merged and strictly redundant ones dropped in
  the same way.

The kept rows keep their original numbers in ``LDPForm.rows``: active sets, laws and the C refer
to the rows of the mp-QP as given.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import highspy
import numpy as np

from tiltgen.explicit.polytope import reverse_row_pairs
from tiltgen.explicit.solver.ldp import LDPForm
from tiltgen.explicit.tolerances import ReductionTolerances


class RowReduction(NamedTuple):
    """What :func:`reduce_rows` dropped: LDP and parameter rows, duplicates and redundant."""

    ldp_rows: int
    parameter_rows: int
    duplicates: int
    redundant: int


def reduce_rows(ldp: LDPForm, tol: ReductionTolerances) -> tuple[LDPForm, RowReduction]:
    """``ldp`` without its duplicate and strictly redundant rows (module docstring); the entries
    of every kept row, ``MM`` included, are those of ``ldp`` bit for bit."""
    m = ldp.m
    # All rows as [a | b] in (u, t): a'x <= b, the LDP rows first, then the parameter rows.
    A = np.vstack(
        [
            np.hstack([ldp.M, -ldp.E[:, :-1]]),
            np.hstack([np.zeros((ldp.param_b.size, ldp.nz)), ldp.param_A]),
        ]
    )
    b = np.concatenate([ldp.E[:, -1], ldp.param_b])
    keep = ~_earlier_duplicates(np.hstack([A, b[:, None]]), tol.duplicate)
    n_duplicates = int((~keep).sum())
    keep = _strictly_redundant_dropped(A, b, keep, ldp.nz, tol)
    n_redundant = int((~keep).sum()) - n_duplicates
    rows, params = keep[:m].nonzero()[0], keep[m:].nonzero()[0]
    reduced = dataclasses.replace(
        ldp,
        M=ldp.M[rows],
        MM=ldp.MM[rows[:, None], rows],
        E=ldp.E[rows],
        rows=ldp.rows[rows],
        param_A=ldp.param_A[params],
        param_b=ldp.param_b[params],
    )
    return reduced, RowReduction(rows.size, params.size, n_duplicates, n_redundant)


def _earlier_duplicates(rows: np.ndarray, tol: float) -> np.ndarray:
    """Per row, whether a later row equals it within ``tol`` (relative to the larger of 1 and
    the row's largest entry)."""
    scale = np.maximum(1.0, np.abs(rows).max(axis=1, initial=0.0))
    scaled = rows / scale[:, None]
    # Pairs of a row and the negative of another are pairs of equal rows.
    n = rows.shape[0]
    u, v = reverse_row_pairs(np.vstack([scaled, -scaled]), tol)
    later = (u < n) & (v - n > u)
    out = np.zeros(n, dtype=bool)
    out[u[later]] = True
    return out


def _strictly_redundant_dropped(
    A: np.ndarray, b: np.ndarray, keep: np.ndarray, nz: int, tol: ReductionTolerances
) -> np.ndarray:
    """``keep`` without the rows of ``A x <= b`` (``x = (u, t)``, ``t`` in the box) whose
    largest value over the other kept rows stays ``tol.redundant`` below their bound, tested in
    order against the rows still kept. Unchanged from the first LP without a feasible point.

    One HiGHS model for all the LPs, a row's bound and the objective changed between them: each
    LP starts from the previous one's basis (a few iterations instead of a solve from scratch).
    """
    keep = keep.copy()
    lp = _LinearProgram(A, b, keep, nz, tol.highs)
    for i in keep.nonzero()[0].tolist():
        status, value = lp.maximise_without(i)
        if status == _Status.kInfeasible:  # no feasible point: leave the verdict to the solver
            break
        # Unbounded, failed, or reaching the bound: the row may matter.
        redundant = status == _Status.kOptimal and value <= b[i] - tol.redundant
        if redundant:
            keep[i] = False
        else:
            lp.restore(i)
    return keep


_Status = highspy.HighsModelStatus


class _LinearProgram:
    """``max c'x  s.t.  A[keep] x <= b[keep]``, ``u`` free, ``t`` in the box, in one HiGHS
    model whose rows are dropped and restored in place."""

    def __init__(self, A: np.ndarray, b: np.ndarray, keep: np.ndarray, nz: int, tol: float):
        m, n = A.shape
        self.A, self.b, self.n = A, b, n
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = n, m
        lp.col_cost_ = np.zeros(n)
        lp.col_lower_ = np.r_[np.full(nz, -highspy.kHighsInf), -np.ones(n - nz)]
        lp.col_upper_ = np.r_[np.full(nz, highspy.kHighsInf), np.ones(n - nz)]
        lp.row_lower_ = np.full(m, -highspy.kHighsInf)
        lp.row_upper_ = np.where(keep, b, highspy.kHighsInf)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
        lp.a_matrix_.start_ = np.arange(0, m * n + 1, n, dtype=np.int32)
        lp.a_matrix_.index_ = np.tile(np.arange(n, dtype=np.int32), m)
        lp.a_matrix_.value_ = A.ravel()
        self.highs = highspy.Highs()
        for option, value in (
            ("output_flag", False),
            ("primal_feasibility_tolerance", tol),
            ("dual_feasibility_tolerance", tol),
        ):
            self.highs.setOptionValue(option, value)
        self.highs.passModel(lp)
        self.highs.changeObjectiveSense(highspy.ObjSense.kMaximize)
        self.columns = np.arange(n, dtype=np.int32)

    def maximise_without(self, i: int) -> tuple[highspy.HighsModelStatus, float]:
        """The LP's status and value for the objective ``A[i]`` without row ``i``."""
        self.highs.changeRowBounds(i, -highspy.kHighsInf, highspy.kHighsInf)
        self.highs.changeColsCost(self.n, self.columns, self.A[i])
        self.highs.run()
        status = self.highs.getModelStatus()
        return status, float(self.highs.getInfo().objective_function_value)

    def restore(self, i: int) -> None:
        """Row ``i`` back in the LP."""
        self.highs.changeRowBounds(i, -highspy.kHighsInf, float(self.b[i]))
