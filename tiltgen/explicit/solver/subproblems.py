"""Subproblems of the explicit solver: the critical region of one active set, its feasibility and
minimal H-representation, and the QP at one parameter; all least-distance problems for DAQP.

For an active set ``A`` of the mp-LDP ``min 1/2|u|^2 s.t. M u <= E (t; 1)`` (Arnström & Axehill,
CDC 2024, eq. (5)-(7)): ``nu = (M_A M_A')^-1 E_A (t; 1)``, ``lambda = -nu``, ``u = M_A' nu``; the
region is ``lambda(t) >= 0`` (dual rows) and ``M_i u(t) <= E_i (t; 1)`` for ``i`` not in ``A``
(primal rows), intersected with the box and the parameter constraints.

Degeneracy is resolved by a lexicographic perturbation of the right-hand side,
``E_i -> E_i + eps^(i+1)`` (the classic lexicographic rule of Jones & Morari, 2006): rows that
vanish identically on a region (weakly active constraints, several active sets with one law)
then have a definite sign, so at most one of the candidate active sets survives at each point
and full-dimensional regions cannot overlap.
"""

from __future__ import annotations

import enum
import functools
from collections.abc import Sequence
from dataclasses import dataclass

import daqp
import numpy as np
import scipy.optimize
from scipy.linalg import lapack

from tiltgen.explicit.qp import ReferenceQP
from tiltgen.explicit.solver.ldp import LDPForm

INF = 1e30
# A row whose dual bound (see _box_dual_bound) stays this far below its right-hand side is
# redundant without an LDP. It is far above DAQP's tolerances, so that the LDP, whose margin
# and tolerances are 1e-9 and below, would have found the row redundant too.
_REDUNDANT_GAP = 1e-6
_BOUND_WORK = 20_000  # see Subproblems._dual_bound_redundant
_BATCH_ENTRIES = 1 << 20  # entries of the largest (candidates x rows x rows) array of a batch
_DAQP_OK = (1, 2)  # optimal, soft optimal
_DAQP_INFEASIBLE = -1


# What a row of a region's H-representation comes from (plain ints: compared in hot loops).
PRIMAL = 0  # a constraint not in the active set must hold
DUAL = 1  # a multiplier of the active set must stay non-negative
PARAM = 2  # a parameter constraint (constraint without z)
BOX = 3  # the parameter box


class Status(enum.Enum):
    """The outcome of testing one active set."""

    REGION = "region"  # full-dimensional critical region
    LICQ_BROKEN = "licq"  # more rows than nz or dependent rows: never a region itself
    LEX_REJECTED = "lex"  # optimal only with a weakly active row, on the wrong side of eps
    EMPTY = "empty"  # empty or lower-dimensional


@dataclass(frozen=True)
class Tolerances:
    """Tolerances in the normalised parameter box ``[-1, 1]^nf`` (unit-norm rows)."""

    lowdim: float = 1e-7  # Chebyshev-type radius below which a region is dropped
    facet: float = 1e-9  # a row is a facet if dropping it adds a point this far beyond it
    witness: float = 1e-5  # how far beyond a facet the neighbour is probed
    zero: float = 1e-10  # a row with |a| and |b| below this vanishes identically
    licq: float = 1e-6  # smallest singular value of M_A (unit rows) for LICQ
    daqp: float = 1e-11  # DAQP primal tolerance in the feasibility problems
    feasible: float = 1e-9  # largest row violation of a point accepted as feasible
    # DAQP's singularity tolerance. Its default (3.7e-11) takes a working set of rows at an angle
    # below ~1e-5 (rows that differ only through a tiny z part, as the tiltrotor's do) for
    # dependent, and then declares sets infeasible that contain points far beyond a row.
    daqp_sing: float = 1e-14


@dataclass(eq=False, slots=True)
class Candidate:
    """One tested active set (LDP row indices, sorted).

    For a REGION: ``A t <= b`` (unit rows, redundant rows still present, vanishing ones as
    ``0 t <= 1``; the LDP rows, then the parameter rows, then the box) with ``kinds`` and
    ``index`` (LDP row, or parameter/box row number), the law ``z = law (t; 1)`` and an interior
    point ``t0`` with margin. For LEX_REJECTED: the rows that vanish identically (``weak_add``
    are primal, ``weak_drop`` dual), whose toggling leads to the lexicographically right set.
    """

    active: tuple[int, ...]
    status: Status
    A: np.ndarray | None = None
    b: np.ndarray | None = None
    kinds: np.ndarray | None = None
    index: np.ndarray | None = None
    law: np.ndarray | None = None
    t0: np.ndarray | None = None
    weak_add: tuple[int, ...] = ()
    weak_drop: tuple[int, ...] = ()
    l1: np.ndarray | None = None  # per row of A, |a|_1: the largest a't over the box


class Subproblems:
    """The per-active-set computations for one mp-LDP, with its constant rows precomputed."""

    def __init__(self, ldp: LDPForm, tol: Tolerances) -> None:
        self.ldp = ldp
        self.tol = tol
        nf = ldp.nf
        eye = np.eye(nf)
        self.fixed_A = np.vstack([ldp.param_A, eye, -eye])
        self.fixed_b = np.concatenate([ldp.param_b, np.ones(2 * nf)])
        self.fixed_kinds = np.concatenate([np.full(ldp.param_b.size, PARAM), np.full(2 * nf, BOX)])
        self.fixed_index = np.concatenate([np.arange(ldp.param_b.size), np.arange(2 * nf)])
        self.eye_nf = eye
        self.eye_nz = np.eye(ldp.nz)
        self.zero_nz = np.zeros(ldp.nz)
        self._senses: dict[int, np.ndarray] = {}
        self.qp_lower = np.full(ldp.m, -INF)
        self.qp_sense = np.zeros(ldp.m, dtype=np.int32)
        self.scale = max(1.0, float(np.abs(ldp.E).max(initial=0.0)))
        # Per-candidate constants: the fixed rows' l1 norms (the box bound of a row is its l1
        # norm), whether a fixed row already fails the cheap rejection, the mask of all LDP rows,
        # the rows of the empty set and the row kinds per active-set size.
        self.fixed_l1 = np.abs(self.fixed_A).sum(axis=1)
        self.fixed_reject = bool(np.any(self.fixed_l1 < tol.lowdim - self.fixed_b))
        self.n_box = 2 * nf
        self.arange_m = np.arange(ldp.m)
        self.empty_rows = -ldp.E
        self.no_T = np.zeros((0, ldp.E.shape[1]))
        self._kinds: dict[int, np.ndarray] = {}
        # Candidates per stacked batch: the (rows x rows) arrays of facets_batch stay small.
        n_rows = ldp.m + self.fixed_b.size
        self.batch = max(1, _BATCH_ENTRIES // (n_rows * n_rows))
        self._lowers: dict[int, np.ndarray] = {}
        # Statistics: feasibility/facet problems solved, and DAQP failures that fell back to an
        # LP (feasibility) or to the reference QP solver (active set at a parameter).
        self.n_ldp = 0
        self.n_fallback = 0
        self.n_qp_fallback = 0

    # -- the region of one active set -------------------------------------------------------

    def evaluate_batch(
        self, actives: Sequence[tuple[int, ...]], hints: Sequence[np.ndarray]
    ) -> list[Candidate]:
        """Test each active set: LICQ, lexicographic optimality, full-dimensionality (one LDP).

        ``hints[i]`` is a parameter near which the region of ``actives[i]`` is expected; the
        interior point returned is the point of the region shrunk by ``lowdim`` closest to it.

        The sets are tested together, as stacked arrays per active-set size: a small problem
        spends most of its time in per-call overheads of numpy, which a batch pays once. Rows
        that vanish identically (the opposite bound of an active constraint, parallel or
        duplicated rows) stay in place as ``0 t <= 1`` (every candidate of ``m`` LDP rows then
        has ``m`` rows, which the batch of :meth:`facets_batch` needs): an infeasible one
        empties the set, and a zero one decides lexicographic optimality.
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
        ldp, tol = self.ldp, self.tol
        m, nB = ldp.m, len(actives)
        act = np.array(actives, dtype=np.intp).reshape(nB, k)
        status: list[Status | None] = [None] * nB
        if k:
            MMA = ldp.MM[act[:, :, None], act[:, None, :]]
            if k > 1:
                # Cholesky pivots can stay large on a numerically singular M_A M_A', so test the
                # smallest singular value of M_A (unit rows) itself; one row has MMA = [[1]].
                for j in (np.linalg.eigvalsh(MMA)[:, 0] < tol.licq**2).nonzero()[0]:
                    status[j] = Status.LICQ_BROKEN
                MMA[[s is not None for s in status]] = self.eye_nz[:k, :k]  # keep solve defined
            T = np.linalg.solve(MMA, ldp.E[act])  # (nB, k, nf + 1)
            # primal residual M_i u - E_i (zero on A), the rows of MM being its columns
            R = np.matmul(ldp.MM[act].transpose(0, 2, 1), T) - ldp.E
            inactive = np.ones((nB, m), dtype=bool)
            inactive[np.arange(nB)[:, None], act] = False
            inact = inactive.nonzero()[1].reshape(nB, m - k)
            rows = np.empty((nB, m, T.shape[2]))
            rows[:, : m - k] = R[np.arange(nB)[:, None], inact]
            rows[:, m - k :] = T
            laws = np.matmul(ldp.LM[:, act].transpose(1, 0, 2), T) + ldp.K0
        else:
            MMA = T = laws = None
            inact = self.arange_m
            rows = np.broadcast_to(self.empty_rows, (nB, *self.empty_rows.shape))
        A_raw, b_raw = rows[..., :-1], -rows[..., -1]
        # Each candidate's rows: its LDP rows (unit, vanishing ones as 0 t <= 1), then the fixed
        # rows; filled in place, as concatenating the batch would copy it twice.
        n_fixed = self.fixed_b.size
        A_all = np.empty((nB, m + n_fixed, ldp.nf))
        b_all = np.empty((nB, m + n_fixed))
        l1_all = np.empty((nB, m + n_fixed))
        index_all = np.empty((nB, m + n_fixed), dtype=np.intp)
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
        weak_rows = vanish & (np.abs(b_vanish) <= zero_tol)
        index_raw = index_all[:, :m]
        kinds = self._row_kinds(k)
        out = []
        for j, (active, hint) in enumerate(zip(actives, hints, strict=True)):
            if status[j] is not None:
                out.append(Candidate(active, status[j]))
                continue
            if empty[j] or self.fixed_reject:
                out.append(Candidate(active, Status.EMPTY))
                continue
            t0 = self._interior_point(A_all[j], b_all[j], hint)
            if t0 is None:
                out.append(Candidate(active, Status.EMPTY))
                continue
            weak = weak_rows[j].nonzero()[0]
            if weak.size:
                lex = self._lex_rejection(
                    active, act[j], None if MMA is None else MMA[j], weak, index_raw[j]
                )
                if lex is not None:
                    out.append(lex)
                    continue
            law = ldp.K0 if laws is None else laws[j]
            out.append(
                Candidate(
                    active,
                    Status.REGION,
                    A=A_all[j],
                    b=b_all[j],
                    kinds=kinds,
                    index=index_all[j],
                    law=law,
                    t0=t0,
                    l1=l1_all[j],
                )
            )
        return out

    def _lex_rejection(
        self,
        active: tuple[int, ...],
        act: np.ndarray,
        MMA: np.ndarray | None,
        weak: np.ndarray,
        index_raw: np.ndarray,
    ) -> Candidate | None:
        """The LEX_REJECTED candidate if a row that vanishes with a zero right-hand side (raw
        row ``i`` is primal, constraint ``index_raw[i]``, for ``i < m - k``, else dual) has a
        negative slack under the perturbation ``eps^(j+1)``; None if all are lex-positive."""
        n_primal = self.ldp.m - act.size
        chol = self.no_T if MMA is None else _cholesky(MMA)
        wrong = [
            i
            for i in weak.tolist()
            if not _lex_positive(
                self._eps_coefficients(PRIMAL if i < n_primal else DUAL, index_raw[i], act, chol)
            )
        ]
        if not wrong:
            return None
        return Candidate(
            active,
            Status.LEX_REJECTED,
            weak_add=tuple(int(index_raw[i]) for i in wrong if i < n_primal),
            weak_drop=tuple(int(index_raw[i]) for i in wrong if i >= n_primal),
        )

    def _row_kinds(self, k: int) -> np.ndarray:
        """Row kinds of a candidate with ``k`` active rows (cached, read only)."""
        kinds = self._kinds.get(k)
        if kinds is None:
            m = self.ldp.m
            kinds = np.concatenate([np.full(m - k, PRIMAL), np.full(k, DUAL), self.fixed_kinds])
            kinds.setflags(write=False)
            self._kinds[k] = kinds
        return kinds

    def _eps_coefficients(
        self, kind: int, index: int, act: np.ndarray, chol: np.ndarray
    ) -> dict[int, float]:
        """Coefficients of ``eps^(j+1)`` in the slack of a vanishing row (LDP row j -> coef)."""
        if kind == PRIMAL:
            # slack_i = E_i - MM_iA (MM_AA)^-1 E_A, perturbed in E_i and E_A
            y = _cho_solve(chol, self.ldp.MM[act, index])
            coef = {int(j): -float(v) for j, v in zip(act, y, strict=True)}
            coef[int(index)] = 1.0
            return coef
        # lambda_j = -[(MM_AA)^-1 E_A]_j
        pos = int(np.flatnonzero(act == index)[0])
        e = np.zeros(act.size)
        e[pos] = 1.0
        row = _cho_solve(chol, e)
        return {int(j): -float(v) for j, v in zip(act, row, strict=True)}

    def _interior_point(self, A: np.ndarray, b: np.ndarray, hint: np.ndarray) -> np.ndarray | None:
        """A point of ``{A t <= b}`` shrunk by ``lowdim`` (the closest to ``hint``), or None.

        DAQP's verdict "empty" on thin sets depends on the target: on the 3-mass example it
        declared sets of inscribed radius 2e-8 empty from targets far away and not from near
        ones, which lost regions. So where the unshrunk set is not empty, the shrunk one is
        tested again from a point of it and, if still empty, an LP decides (counted in
        ``n_fallback``).
        """
        shrunk = b - self.tol.lowdim
        t0 = self._feasible_point(A, shrunk, hint)
        if t0 is not None:
            return t0
        near = self._feasible_point(A, b, hint)
        if near is None:
            return None
        t0 = self._feasible_point(A, shrunk, near)
        if t0 is not None:
            return t0
        self.n_fallback += 1
        return self._lp_point(A, shrunk, np.full(b.size, -INF))

    def _feasible_point(
        self, A: np.ndarray, b: np.ndarray, target: np.ndarray
    ) -> np.ndarray | None:
        """The point of ``{A t <= b}`` closest to ``target``, or None if it is empty (one LDP)."""
        return self._closest(target, A, b, self._no_lower(b.size), one_sided=True)

    def _closest(
        self,
        target: np.ndarray,
        A: np.ndarray,
        upper: np.ndarray,
        lower: np.ndarray,
        *,
        one_sided: bool = False,
        lower_row: int = -1,
        f: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """A point of ``{lower <= A t <= upper}`` (the closest to ``target``), None if empty.

        DAQP's answer is checked, not trusted: on nearly empty, badly conditioned sets it can
        report optimality at a point that violates a row by O(1), or cycle. Then the set is
        decided by an LP instead (counted in ``n_fallback``). ``one_sided`` (no finite lower
        bound) and ``lower_row`` (the only one) only shorten that check; ``f`` is ``-target``.
        """
        self.n_ldp += 1
        x, _, flag, _ = daqp.solve(
            self.eye_nf,
            -target if f is None else f,
            A,
            upper,
            lower,
            self._sense(upper.size),
            primal_tol=self.tol.daqp,
            sing_tol=self.tol.daqp_sing,
        )
        if flag == _DAQP_INFEASIBLE:
            return None
        if flag in _DAQP_OK:
            x = np.asarray(x)
            if one_sided or lower_row >= 0:
                Ax = A @ x
                short = lower[lower_row] - Ax[lower_row] if lower_row >= 0 else 0.0
                ok = max(np.subtract(Ax, upper, out=Ax).max(), short) <= self.tol.feasible
            else:
                ok = _violation(A, upper, lower, x) <= self.tol.feasible
            if ok:
                return x
        self.n_fallback += 1
        return self._lp_point(A, upper, lower)

    def _no_lower(self, m: int) -> np.ndarray:
        """``m`` lower bounds of -INF (cached, never written)."""
        lower = self._lowers.get(m)
        if lower is None:
            lower = self._lowers[m] = np.full(m, -INF)
        return lower

    def _sense(self, m: int) -> np.ndarray:
        """DAQP's constraint types for ``m`` plain inequalities (cached, never written)."""
        sense = self._senses.get(m)
        if sense is None:
            sense = self._senses[m] = np.zeros(m, dtype=np.int32)
        return sense

    def _lp_point(self, A: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> np.ndarray | None:
        """A point of ``{lower <= A t <= upper}`` from the LP ``min s  s.t.  violation <= s``
        (HiGHS dual simplex, its interior point method where that fails), or None if its least
        violation exceeds ``feasible``.

        ``t`` is bounded by twice the box: the sets here are the box (or the box without one
        of its rows, which by convexity meets the half space beyond that row near the box if at
        all), and bounded variables keep HiGHS clear of the failures it has on free ones.
        """
        has_lower = lower > -INF
        has_upper = upper < INF
        rows = np.vstack([A[has_upper], -A[has_lower]])
        rhs = np.concatenate([upper[has_upper], -lower[has_lower]])
        for method in ("highs-ds", "highs-ipm"):
            res = scipy.optimize.linprog(
                np.r_[np.zeros(A.shape[1]), 1.0],
                A_ub=np.hstack([rows, -np.ones((rows.shape[0], 1))]),
                b_ub=rhs,
                bounds=[(-2.0, 2.0)] * A.shape[1] + [(0.0, None)],
                method=method,
                options={
                    "primal_feasibility_tolerance": 1e-10,
                    "dual_feasibility_tolerance": 1e-10,
                },
            )
            if res.status == 0:
                break
        else:
            raise RuntimeError(f"HiGHS failed on a feasibility LP: {res.message}")
        x = np.asarray(res.x[:-1])
        return x if _violation(A, upper, lower, x) <= self.tol.feasible else None

    # -- minimal representation and facet witnesses ----------------------------------------

    def facets_batch(
        self, cands: Sequence[Candidate]
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """Per REGION candidate, its minimal H-representation and a witness beyond each facet.

        Returns per candidate the facet row indices (into ``cand.A``), per facet a point in the
        box just beyond it (NaN for box facets) and the point of the region's closure on it the
        witness was taken from (just beyond the facet, by ``facet``), and a central interior
        point. Rows that cannot bind anywhere in the box are dropped without an LDP, and so are
        rows that :func:`_projection_witnesses` certifies as facets. Every other row gets one
        feasibility LDP "is there a point of the region without this row that violates it by
        ``facet``?", tested in order and removed as soon as found redundant (so duplicated rows
        keep exactly one copy). The centring and the projections run on the stacked batch (all
        candidates have the same number of rows, see :meth:`evaluate_batch`).
        """
        tol = self.tol
        out = []
        for lo in range(0, len(cands), self.batch):
            chunk = cands[lo : lo + self.batch]
            A = np.stack([c.A for c in chunk])
            b = np.stack([c.b for c in chunk])
            l1 = np.stack([c.l1 for c in chunk])
            # The box rows are the last ones (they always can bind); the box bound of a row is
            # its l1 norm.
            can_bind = l1 > b
            can_bind[:, -self.n_box :] = True
            t0 = self._center(np.stack([c.t0 for c in chunk]), A, b)
            is_facet, points = _projection_witnesses(A, b, t0, tol.facet)
            is_facet &= can_bind
            open_rows = can_bind & ~is_facet
            # Rows shown redundant by the dual bound (against the certified facets only, so
            # all of them at once) would have an LDP that finds nothing.
            redundant = self._dual_bound_redundant(A, b, open_rows, is_facet)
            upper = np.where(can_bind & ~redundant, b, INF)
            lower = np.full(b.shape, -INF)
            # One LDP per row left, in order: a redundant one is dropped from ``upper`` at
            # once, so that the rows after it are tested without it.
            for i, todo in enumerate(open_rows & ~redundant):
                A_i, b_i, upper_i, lower_i, t_i = A[i], b[i], upper[i], lower[i], t0[i]
                f_i = -t_i
                for r in todo.nonzero()[0].tolist():
                    upper_i[r], lower_i[r] = INF, b_i[r] + tol.facet
                    x = self._closest(t_i, A_i, upper_i, lower_i, lower_row=r, f=f_i)
                    lower_i[r] = -INF
                    if x is not None:
                        upper_i[r] = b_i[r]
                        is_facet[i, r] = True
                        points[i, r] = x
            witnesses = points + tol.witness * A
            np.minimum(np.maximum(witnesses, -1.0, out=witnesses), 1.0, out=witnesses)  # np.clip
            witnesses[:, -self.n_box :] = np.nan
            for i in range(len(chunk)):
                rows = is_facet[i].nonzero()[0]
                out.append((rows, witnesses[i, rows], points[i, rows], t0[i]))
        return out

    def _dual_bound_redundant(
        self, A: np.ndarray, b: np.ndarray, open_rows: np.ndarray, facets: np.ndarray
    ) -> np.ndarray:
        """Per region of the stack ``A t <= b`` (rows masked by ``open_rows`` and by the
        certified ``facets``), the open rows that a dual bound over the box and the certified
        facets (not box rows) shows to stay below their bound by ``_REDUNDANT_GAP``.

        Regions with more than ``_BOUND_WORK`` (open row, facet, breakpoint, coordinate)
        combinations are left to the LDPs (many parameters: the bound is weak there and costly).
        The others are stacked, with their facets first (padding facets are zero rows, which only
        add the candidate ``y = 0`` to the bound).
        """
        redundant = np.zeros(open_rows.shape, dtype=bool)
        facets = facets.copy()
        facets[:, -self.n_box :] = False
        n_open, n_facets = open_rows.sum(axis=1), facets.sum(axis=1)
        nf = A.shape[2]
        work = n_open * n_facets * nf * nf
        use = ((n_open > 0) & (n_facets > 0) & (work <= _BOUND_WORK)).nonzero()[0]
        if not use.size:
            return redundant
        n_r, n_f = int(n_open[use].max()), int(n_facets[use].max())
        step = max(1, _BATCH_ENTRIES // (n_r * n_f * nf))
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
            below = (bound < b[region, rows] - _REDUNDANT_GAP) & open_rows[region, rows]
            hit = below.nonzero()
            redundant[part[hit[0]], rows[hit]] = True
        return redundant

    def _center(self, t: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Move each point ``t[i]`` towards the middle of its region ``A[i] t <= b[i]`` by chord
        midpoints along the axes (stacked regions).

        A central point makes the facet witnesses (closest points beyond each facet) fall in
        the middle of their facets rather than on ridges.
        """
        t = t.copy()
        # Per axis the chord's ends: the least slack / coefficient over the rows with a positive
        # coefficient (upwards) and with a negative one (downwards, as -max). Rows without the
        # axis divide by one and are masked out. Axis-major copies keep the slices contiguous.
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

    # -- the QP at one parameter -------------------------------------------------------------

    @functools.cached_property
    def reference(self) -> ReferenceQP:
        """The fallback QP solver, set up on first use (its sparse set-up costs more than a
        small problem's whole solve, and DAQP rarely fails)."""
        return ReferenceQP(self.eye_nz, self.ldp.M)

    def active_set_at(self, t: np.ndarray) -> tuple[int, ...] | None:
        """The optimal active set (positive multipliers) of the LDP at ``t``, None if infeasible.

        A DAQP failure is not read as infeasibility (that could hide a hole): the QP is solved
        again by :class:`~tiltgen.explicit.qp.ReferenceQP` (counted in ``n_qp_fallback``).
        """
        ldp = self.ldp
        # Without parameter constraints there is nothing to check (this runs once per sample).
        if ldp.param_b.size and not ldp.params_ok(t, 1e-9):
            return None
        if ldp.m == 0:
            return ()
        rhs = ldp.rhs(t)
        _, _, flag, info = daqp.solve(
            self.eye_nz,
            self.zero_nz,
            ldp.M,
            rhs,
            self.qp_lower,
            self.qp_sense,
            sing_tol=self.tol.daqp_sing,
        )
        if flag == _DAQP_INFEASIBLE:
            return None
        if flag in _DAQP_OK:
            return tuple((np.asarray(info["lam"]) > 0).nonzero()[0].tolist())
        self.n_qp_fallback += 1
        sol = self.reference.solve(self.zero_nz, rhs)
        if sol is None:
            return None
        if not sol.exact:
            raise RuntimeError("neither DAQP nor the reference solver solved an LDP exactly")
        return sol.active


def _cholesky(S: np.ndarray) -> np.ndarray:
    """The lower Cholesky factor of ``S`` (LAPACK's potrf directly: ``np.linalg.cholesky``'s
    wrapper costs five times the factorisation of these small matrices)."""
    L, info = lapack.dpotrf(S, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"potrf failed (info {info})")
    return L


def _cho_solve(chol: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``(L L')^-1 rhs`` for the lower Cholesky factor ``L``: LAPACK's potrs directly, as
    ``scipy.linalg.cho_solve`` does after input checks that cost ten times the solve here."""
    if chol.shape[0] == 0:  # empty active set; potrs rejects empty arrays
        return np.zeros_like(rhs, dtype=float)
    x, info = lapack.dpotrs(chol, rhs, lower=1)
    if info != 0:
        raise ValueError(f"potrs failed (info {info})")
    return x


def _violation(A: np.ndarray, upper: np.ndarray, lower: np.ndarray, x: np.ndarray) -> float:
    """Largest violation of ``lower <= A x <= upper`` at ``x``."""
    Ax = A @ x
    # ndarray methods rather than np.max: this runs once per LDP, where numpy's wrapper counts.
    return float(max((Ax - upper).max(initial=0.0), (lower - Ax).max(initial=0.0)))


def _projection_witnesses(
    A: np.ndarray, b: np.ndarray, t: np.ndarray, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``{A x <= b}`` (unit rows, ``t`` inside) certified as facets without an LDP.

    Row ``r`` is a facet if the projection of ``t`` onto its hyperplane, moved ``margin``
    beyond it, satisfies every other row: that point is then exactly what the facet LDP of
    :meth:`Subproblems.facets_batch` returns (the closest point to ``t`` beyond the row), so
    certified rows get the same witness as with the LDP. Returns the mask and the points (rows).
    Leading dimensions of ``A``, ``b`` and ``t`` are a batch of such sets.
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


def _lex_positive(coef: dict[int, float], tol: float = 1e-9) -> bool:
    """Whether ``sum_j coef[j] eps^(j+1)`` is positive for all small enough ``eps > 0``."""
    for j in sorted(coef):
        if abs(coef[j]) > tol:
            return coef[j] > 0
    return True
