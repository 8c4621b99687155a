"""Subproblems of the explicit solver: the critical region of one active set (its rows in
:mod:`.region_rows`), its feasibility and lexicographic optimality (:mod:`.lex`), its minimal
H-representation (:mod:`.facets`), and the QP at one parameter; all least-distance problems for
DAQP, checked (:mod:`tiltgen.explicit.checked_daqp`).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tiltgen.explicit.checked_daqp import CheckedQP, ClosestPoint, FallbackLP
from tiltgen.explicit.qp import ReferenceQP
from tiltgen.explicit.solver.facets import BATCH_ENTRIES, Facets, facets_batch
from tiltgen.explicit.solver.ldp import LDPForm
from tiltgen.explicit.solver.lex import wrong_sign_rows
from tiltgen.explicit.solver.region_rows import RegionRows, RowStack
from tiltgen.explicit.tolerances import Tolerances

__all__ = ["Candidate", "Status", "Subproblems", "Tolerances"]

# The feasibility LPs behind DAQP: ``t`` is bounded by twice the box, as the sets here are the
# box (or the box without one of its rows, which by convexity meets the half space beyond that
# row near the box if at all), and bounded variables keep HiGHS clear of the failures it has on
# free ones; its interior point method where the dual simplex fails, and an error where both do.
_LP = FallbackLP(bounds=(-2.0, 2.0), methods=("simplex", "ipm"), strict=True, recheck=True)


class Status(enum.Enum):
    """The outcome of testing one active set."""

    REGION = "region"  # full-dimensional critical region
    LICQ_BROKEN = "licq"  # more rows than nz or dependent rows: never a region itself
    LEX_REJECTED = "lex"  # optimal only with a weakly active row, on the wrong side of eps
    EMPTY = "empty"  # empty or lower-dimensional


@dataclass(eq=False, slots=True)
class Candidate:
    """One tested active set (LDP row indices, sorted).

    For a REGION: ``A t <= b`` (unit rows, redundant rows still present, vanishing ones as ``0 t <=
    1``; the LDP rows, then the parameter rows, then the box) with ``kinds`` and ``index`` (LDP row,
    or parameter/box row number) and an interior point ``t0`` with margin (the law follows from the
    active set, :mod:`.laws`). For LEX_REJECTED: the rows that vanish identically (``weak_add`` are
    primal, ``weak_drop`` dual), whose toggling leads to the lexicographically right set.
    """

    active: tuple[int, ...]
    status: Status
    A: np.ndarray | None = None
    b: np.ndarray | None = None
    kinds: np.ndarray | None = None
    index: np.ndarray | None = None
    t0: np.ndarray | None = None
    weak_add: tuple[int, ...] = ()
    weak_drop: tuple[int, ...] = ()
    l1: np.ndarray | None = None  # per row of A, |a|_1: the largest a't over the box


class Subproblems:
    """The per-active-set computations for one mp-LDP.

    Statistics: ``n_ldp`` feasibility and facet problems solved, ``n_fallback`` DAQP answers
    decided by an LP instead, ``n_qp_fallback`` QPs at a parameter solved by the reference solver.
    """

    def __init__(self, ldp: LDPForm, tol: Tolerances) -> None:
        self.ldp = ldp
        self.tol = tol
        self.rows = RegionRows(ldp, tol)
        self.points = ClosestPoint(ldp.nf, tol.checks, _LP)
        eye_nz = np.eye(ldp.nz)
        self.qp = CheckedQP(
            eye_nz,
            ldp.M,
            lambda: ReferenceQP(eye_nz, ldp.M, tol.reference),
            sing_tol=tol.checks.daqp_sing,
        )
        self.zero_nz = np.zeros(ldp.nz)
        # Candidates per stacked batch: the (rows x rows) arrays of facets_batch stay small.
        self.batch = max(1, BATCH_ENTRIES // (self.rows.n_rows * self.rows.n_rows))

    @property
    def n_ldp(self) -> int:
        return self.points.n_daqp

    @property
    def n_fallback(self) -> int:
        return self.points.n_lp

    @property
    def n_qp_fallback(self) -> int:
        return self.qp.n_fallback

    def evaluate_batch(
        self, actives: Sequence[tuple[int, ...]], hints: Sequence[np.ndarray]
    ) -> list[Candidate]:
        """Test each active set: LICQ, lexicographic optimality, full-dimensionality (one LDP).

        ``hints[i]`` is a parameter near which the region of ``actives[i]`` is expected; the
        interior point returned is the point of the region shrunk by ``lowdim`` closest to it.
        The sets are tested together, as stacked arrays per active-set size (see
        :meth:`RegionRows.stack`), which gives the candidates of testing them one by one.
        """
        out: list[Candidate | None] = [None] * len(actives)
        by_size: dict[int, list[int]] = {}
        for i, active in enumerate(actives):
            if len(active) > self.ldp.nz:
                out[i] = Candidate(active, Status.LICQ_BROKEN)
            else:
                by_size.setdefault(len(active), []).append(i)
        for k, members in by_size.items():
            for lo in range(0, len(members), self.batch):
                chunk = members[lo : lo + self.batch]
                found = self._evaluate_size(
                    k, [actives[i] for i in chunk], [hints[i] for i in chunk]
                )
                for i, cand in zip(chunk, found, strict=True):
                    out[i] = cand
        return out  # type: ignore[return-value]

    def _evaluate_size(
        self, k: int, actives: list[tuple[int, ...]], hints: list[np.ndarray]
    ) -> list[Candidate]:
        """:meth:`evaluate_batch` for active sets of one size ``k``."""
        act = np.array(actives, dtype=np.intp).reshape(len(actives), k)
        stack = self.rows.stack(act)
        out = []
        for j, (active, hint) in enumerate(zip(actives, hints, strict=True)):
            if stack.licq_broken[j]:
                out.append(Candidate(active, Status.LICQ_BROKEN))
            elif stack.empty[j] or self.rows.fixed_reject:
                out.append(Candidate(active, Status.EMPTY))
            else:
                out.append(self._candidate(active, act[j], stack, j, hint))
        return out

    def _candidate(
        self, active: tuple[int, ...], act: np.ndarray, stack: RowStack, j: int, hint: np.ndarray
    ) -> Candidate:
        """The candidate ``j`` of ``stack`` (not rejected cheaply): EMPTY if its region shrunk
        by ``lowdim`` is, LEX_REJECTED if a weakly active row has the wrong sign, else REGION."""
        A, b = stack.A[j], stack.b[j]
        t0 = self.points.interior_point(A, b, self.tol.lowdim, hint)
        if t0 is None:
            return Candidate(active, Status.EMPTY)
        weak = stack.weak[j].nonzero()[0]
        if weak.size:
            MMA = None if stack.MMA is None else stack.MMA[j]
            index = stack.index[j, : self.ldp.m]
            add, drop = wrong_sign_rows(self.ldp, act, MMA, weak, index, self.tol.lex)
            if add or drop:
                return Candidate(active, Status.LEX_REJECTED, weak_add=add, weak_drop=drop)
        return Candidate(
            active,
            Status.REGION,
            A=A,
            b=b,
            kinds=self.rows.kinds(len(active)),
            index=stack.index[j],
            t0=t0,
            l1=stack.l1[j],
        )

    def facets_batch(self, cands: Sequence[Candidate]) -> list[Facets]:
        """Per REGION candidate, its :class:`~.facets.Facets` (see :func:`.facets.facets_batch`)."""
        return facets_batch(cands, self.points, self.tol, self.rows.n_box, self.batch)

    def active_set_at(self, t: np.ndarray) -> tuple[int, ...] | None:
        """The optimal active set (positive multipliers) of the LDP at ``t``, None if infeasible.

        A DAQP failure is not read as infeasibility (that could hide a hole): the QP is solved
        again by :class:`~tiltgen.explicit.qp.ReferenceQP` (counted in ``n_qp_fallback``).
        """
        ldp = self.ldp
        # Without parameter constraints there is nothing to check (this runs once per sample).
        if ldp.param_b.size and not ldp.params_ok(t, self.tol.params):
            return None
        if ldp.m == 0:
            return ()
        sol = self.qp.solve(self.zero_nz, ldp.rhs(t))
        return None if sol is None else sol.active
