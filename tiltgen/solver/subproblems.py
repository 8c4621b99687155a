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
from dataclasses import dataclass

import daqp
import numpy as np
import scipy.optimize
from scipy.linalg import lapack

from tiltgen.mpqp import ReferenceQP
from tiltgen.solver.ldp import LDPForm

INF = 1e30
# A row whose dual bound (see _box_dual_bound) stays this far below its right-hand side is
# redundant without an LDP. It is far above DAQP's tolerances, so that the LDP, whose margin
# and tolerances are 1e-9 and below, would have found the row redundant too.
_REDUNDANT_GAP = 1e-6
_BOUND_WORK = 20_000  # at most this many entries in the dual-bound arrays of one region
_BOUND_MIN_ROWS = 6  # rows left for LDPs from which the dual bound is tried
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


@dataclass(frozen=True, eq=False)
class Candidate:
    """One tested active set (LDP row indices, sorted).

    For a REGION: ``A t <= b`` (unit rows, redundant rows still present) with ``kinds`` and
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
        self.all_rows = np.ones(ldp.m, dtype=bool)
        self.arange_m = np.arange(ldp.m)
        self.empty_rows = -ldp.E
        self.no_T = np.zeros((0, ldp.E.shape[1]))
        self._kinds: dict[int, np.ndarray] = {}
        self._lowers: dict[int, np.ndarray] = {}
        # Statistics: feasibility/facet problems solved, and DAQP failures that fell back to an
        # LP (feasibility) or to the reference QP solver (active set at a parameter).
        self.n_ldp = 0
        self.n_fallback = 0
        self.n_qp_fallback = 0

    # -- the region of one active set -------------------------------------------------------

    def evaluate(self, active: tuple[int, ...], hint: np.ndarray) -> Candidate:
        """Test ``active``: LICQ, lexicographic optimality, full-dimensionality (one LDP).

        ``hint`` is a parameter near which the region is expected; the interior point returned
        is the point of the region shrunk by ``lowdim`` closest to it.

        This runs once per candidate: written for few numpy calls (a small problem spends most
        of its time here and in :meth:`facets`), with the arithmetic of every value that ends up
        in a region kept as is (matrix products of the same shapes).
        """
        ldp, tol = self.ldp, self.tol
        k = len(active)
        if k > ldp.nz:
            return Candidate(active, Status.LICQ_BROKEN)
        act = np.array(active, dtype=np.intp)
        chol = self.no_T
        if k:
            MMA = ldp.MM[act[:, None], act]
            # Cholesky pivots can stay large on a numerically singular M_A M_A', so test the
            # smallest singular value of M_A (unit rows) itself; one row has MMA = [[1]].
            if k > 1 and lapack.dsyevd(MMA, compute_v=0)[0][0] < tol.licq**2:
                return Candidate(active, Status.LICQ_BROKEN)
            chol = np.linalg.cholesky(MMA)
            T = _cho_solve(chol, ldp.E[act])
            R = ldp.MM[:, act] @ T - ldp.E  # primal residual M_i u - E_i, zero on A
            inactive = self.all_rows.copy()
            inactive[act] = False
            inact = inactive.nonzero()[0]
            rows = np.concatenate((R[inact], T))
        else:
            T, inact, rows = self.no_T, self.arange_m, self.empty_rows
        A_raw, b_raw = rows[:, :-1], -rows[:, -1]
        # np.linalg.norm(A_raw, axis=1), without its wrapper
        norms = np.sqrt(np.add.reduce(A_raw * A_raw, axis=1))
        zero_tol = tol.zero * self.scale
        vanish = norms <= zero_tol
        if vanish.any():
            return self._evaluate_vanishing(
                active, hint, act, chol, T, inact, A_raw, b_raw, norms, vanish
            )
        A = np.concatenate((A_raw / norms[:, None], self.fixed_A))
        b = np.concatenate((b_raw / norms, self.fixed_b))
        # Cheap rejection before the LDP: a row that no point of the box satisfies with margin.
        l1 = np.abs(A[: ldp.m]).sum(axis=1)
        if self.fixed_reject or (l1 < tol.lowdim - b[: ldp.m]).any():
            return Candidate(active, Status.EMPTY)
        t0 = self._interior_point(A, b, hint)
        if t0 is None:
            return Candidate(active, Status.EMPTY)
        law = ldp.LM[:, act] @ T + ldp.K0
        return Candidate(
            active,
            Status.REGION,
            A=A,
            b=b,
            kinds=self._row_kinds(k),
            index=np.concatenate((inact, act, self.fixed_index)),
            law=law,
            t0=t0,
            l1=np.concatenate((l1, self.fixed_l1)),
        )

    def _evaluate_vanishing(
        self,
        active: tuple[int, ...],
        hint: np.ndarray,
        act: np.ndarray,
        chol: np.ndarray,
        T: np.ndarray,
        inact: np.ndarray,
        A_raw: np.ndarray,
        b_raw: np.ndarray,
        norms: np.ndarray,
        vanish: np.ndarray,
    ) -> Candidate:
        """:meth:`evaluate` for a set with rows that vanish identically (the opposite bound of an
        active constraint, parallel or duplicated rows): they are dropped, an infeasible one
        empties the set, and a zero one decides lexicographic optimality."""
        ldp, tol = self.ldp, self.tol
        k = act.size
        zero_tol = tol.zero * self.scale
        b_vanish = b_raw[vanish]
        if (b_vanish < -zero_tol).any():
            return Candidate(active, Status.EMPTY)
        kept = (~vanish).nonzero()[0]
        n_kept = kept.size
        kept_norms = norms[kept]
        A = np.concatenate((A_raw[kept] / kept_norms[:, None], self.fixed_A))
        b = np.concatenate((b_raw[kept] / kept_norms, self.fixed_b))
        l1 = np.abs(A[:n_kept]).sum(axis=1)
        if self.fixed_reject or (l1 < tol.lowdim - b[:n_kept]).any():
            return Candidate(active, Status.EMPTY)
        t0 = self._interior_point(A, b, hint)
        if t0 is None:
            return Candidate(active, Status.EMPTY)

        # Raw row i is primal (constraint inact[i]) for i < m - k, else dual (act[i - m + k]).
        index_raw = np.concatenate((inact, act))
        n_primal = ldp.m - k
        weak = vanish.nonzero()[0][np.abs(b_vanish) <= zero_tol].tolist()
        if weak:
            wrong = [
                i
                for i in weak
                if not _lex_positive(
                    self._eps_coefficients(
                        PRIMAL if i < n_primal else DUAL, index_raw[i], act, chol
                    )
                )
            ]
            if wrong:
                return Candidate(
                    active,
                    Status.LEX_REJECTED,
                    weak_add=tuple(int(index_raw[i]) for i in wrong if i < n_primal),
                    weak_drop=tuple(int(index_raw[i]) for i in wrong if i >= n_primal),
                )
        law = ldp.LM[:, act] @ T + ldp.K0
        kept_primal = int(np.searchsorted(kept, n_primal))
        kinds = np.concatenate(
            (
                np.full(kept_primal, PRIMAL),
                np.full(n_kept - kept_primal, DUAL),
                self.fixed_kinds,
            )
        )
        return Candidate(
            active,
            Status.REGION,
            A=A,
            b=b,
            kinds=kinds,
            index=np.concatenate((index_raw[kept], self.fixed_index)),
            law=law,
            t0=t0,
            l1=np.concatenate((l1, self.fixed_l1)),
        )

    def _row_kinds(self, k: int) -> np.ndarray:
        """Row kinds of a candidate with ``k`` active rows and none vanishing (cached, read
        only)."""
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
                excess = (Ax - upper).max(initial=0.0)
                if lower_row >= 0:
                    excess = max(excess, lower[lower_row] - Ax[lower_row])
                ok = excess <= self.tol.feasible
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

    def facets(self, cand: Candidate) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Minimal H-representation of a REGION candidate and a witness beyond each facet.

        Returns the facet row indices (into ``cand.A``), per facet a point in the box just beyond
        it (NaN for box facets) and the point of the region's closure on it the witness was
        taken from (just beyond the facet, by ``facet``), and a central interior point. Rows
        that cannot bind anywhere in the box are dropped without an LDP, and so are rows that
        :func:`_projection_witnesses` certifies as facets. Every other row gets one feasibility
        LDP "is there a point of the region without this row that violates it by ``facet``?",
        tested in order and removed as soon as found redundant (so duplicated rows keep exactly
        one copy).
        """
        tol = self.tol
        A, b = cand.A, cand.b
        n = b.size
        n_box = self.n_box
        # The box rows are the last ones; the box bound of a row is its l1 norm.
        can_bind = np.empty(n, dtype=bool)
        np.greater(cand.l1[: n - n_box], b[: n - n_box], out=can_bind[: n - n_box])
        can_bind[n - n_box :] = True
        t0 = self._center(cand.t0, A, b)
        binding = can_bind.nonzero()[0]
        certified, beyond = _projection_witnesses(A[binding], b[binding], t0, tol.facet)
        facet_rows = binding[certified]
        open_rows = binding[~certified]
        points = np.full(A.shape, np.nan)
        points[facet_rows] = beyond[certified]
        is_facet = np.zeros(n, dtype=bool)
        is_facet[facet_rows] = True
        upper = np.where(can_bind, b, INF)
        # Rows that a dual bound over the box and the certified facets shows to stay below their
        # bound by ``_REDUNDANT_GAP`` on the region are redundant: their LDP would find nothing
        # (see _box_dual_bound), so it is skipped, and they are dropped when their turn comes, as
        # the LDP would drop them (the rows tested before them are tested with them, as always).
        # The bound costs about two LDPs, so it is tried where it can save more.
        skip: set[int] = set()
        inner = open_rows[open_rows < n - n_box]
        inner_facets = facet_rows[facet_rows < n - n_box]
        if (
            inner.size >= _BOUND_MIN_ROWS
            and inner_facets.size
            and inner.size * inner_facets.size * A.shape[1] ** 2 <= _BOUND_WORK
        ):
            bound = _box_dual_bound(A[inner], A[inner_facets], b[inner_facets])
            skip = set(inner[bound < b[inner] - _REDUNDANT_GAP].tolist())
        if open_rows.size:
            lower = np.full(n, -INF)
            f, margin = -t0, tol.facet
            for r in open_rows.tolist():
                if r in skip:
                    upper[r] = INF
                    continue
                br = b[r]
                upper[r], lower[r] = INF, br + margin
                x = self._closest(t0, A, upper, lower, lower_row=r, f=f)
                lower[r] = -INF
                if x is not None:
                    upper[r] = br
                    is_facet[r] = True
                    points[r] = x
        rows = is_facet.nonzero()[0]
        on = points[rows]
        witnesses = on + tol.witness * A[rows]
        np.minimum(np.maximum(witnesses, -1.0, out=witnesses), 1.0, out=witnesses)  # np.clip
        witnesses[rows >= n - n_box] = np.nan
        return rows, witnesses, on, t0

    def _center(self, t: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Move ``t`` towards the middle of the region by chord midpoints along the axes.

        A central point makes the facet witnesses (closest points beyond each facet) fall in
        the middle of their facets rather than on ridges.
        """
        t = t.copy()
        # Per axis the chord's ends: the least slack / coefficient over the rows with a positive
        # coefficient (upwards) and with a negative one (downwards, as -max). Rows without the
        # axis divide by one and are masked out.
        cols = A.T
        up_rows, down_rows = cols > 0, cols < 0
        safe = np.where(up_rows | down_rows, cols, 1.0)
        least, most = np.minimum.reduce, np.maximum.reduce
        for _ in range(2):
            for j in range(t.size):
                ratio = (b - A @ t) / safe[j]
                up = least(ratio, where=up_rows[j], initial=INF)
                down = -most(ratio, where=down_rows[j], initial=-INF)
                t[j] += 0.5 * (up - down)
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
        again by :class:`~tiltgen.mpqp.ReferenceQP` (counted in ``n_qp_fallback``).
        """
        if not self.ldp.params_ok(t, 1e-9):
            return None
        if self.ldp.m == 0:
            return ()
        rhs = self.ldp.rhs(t)
        _, _, flag, info = daqp.solve(
            self.eye_nz,
            self.zero_nz,
            self.ldp.M,
            rhs,
            self.qp_lower,
            self.qp_sense,
            sing_tol=self.tol.daqp_sing,
        )
        if flag == _DAQP_INFEASIBLE:
            return None
        if flag in _DAQP_OK:
            return tuple(int(i) for i in np.flatnonzero(np.asarray(info["lam"]) > 0))
        self.n_qp_fallback += 1
        sol = self.reference.solve(self.zero_nz, rhs)
        if sol is None:
            return None
        if not sol.exact:
            raise RuntimeError("neither DAQP nor the reference solver solved an LDP exactly")
        return sol.active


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
    :meth:`Subproblems.facets` returns (the closest point to ``t`` beyond the row), so certified
    rows get the same witness as with the LDP. Returns the mask and the points (rows).
    """
    points = t + (b - A @ t + margin)[:, None] * A
    slack = b[None, :] - points @ A.T
    slack.ravel()[:: b.size + 1] = 0.0  # the diagonal (np.fill_diagonal without its wrapper)
    return (slack >= 0.0).all(axis=1), points


def _box_dual_bound(Ar: np.ndarray, AF: np.ndarray, bF: np.ndarray) -> np.ndarray:
    """Per row ``a`` of ``Ar``, an upper bound of ``a't`` over ``{AF t <= bF} ∩ [-1, 1]^nf``.

    Weak duality: for ``y >= 0`` and ``t`` in the set, ``a't = y'AF t + (a - AF'y)'t <=
    y'bF + |a - AF'y|_1``. The bound is the least of these over the ``y`` on one row ``p`` of
    ``AF`` at the breakpoints ``y_p = a_j / AF_pj >= 0`` of this piecewise-linear function (the
    exact maximum wherever it is attained on the box and at most one row of ``AF``). It is
    sound for any ``y >= 0`` whatever the rounding in choosing it, so it only ever errs towards
    "not shown redundant".
    """
    nu = Ar.shape[0]
    # y_p = a_j / AF_pj: 0 where AF_pj = 0 (that candidate is y = 0, the l1 bound itself)
    mu = Ar[:, None, :] / np.where(AF == 0.0, np.inf, AF)
    value = np.abs(Ar[:, None, None, :] - mu[..., None] * AF[:, None, :]).sum(axis=3)
    value += mu * bF[:, None]
    return np.where(mu >= 0.0, value, np.inf).reshape(nu, -1).min(axis=1)


def _lex_positive(coef: dict[int, float], tol: float = 1e-9) -> bool:
    """Whether ``sum_j coef[j] eps^(j+1)`` is positive for all small enough ``eps > 0``."""
    for j in sorted(coef):
        if abs(coef[j]) > tol:
            return coef[j] > 0
    return True
