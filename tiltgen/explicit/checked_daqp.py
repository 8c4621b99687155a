"""DAQP calls whose answers are checked, with the solvers that decide where DAQP cannot.

DAQP (the dual active-set solver of Arnström, Bemporad & Axehill, IEEE TAC 2022) is fast on the
many small problems of the explicit solver but not infallible: on nearly empty, badly conditioned
sets it can report optimality at a point that violates a row by O(1), or cycle, and its verdict
"empty" on thin sets can depend on the target. So:

* :class:`ClosestPoint`: the point of ``{lower <= A x <= upper}`` closest to a target, DAQP's
  answer checked against the rows; a HiGHS LP (:class:`FallbackLP`) decides where DAQP fails or
  its answer fails the check;
* :meth:`ClosestPoint.interior_point`: whether a set shrunk by a radius is empty, tested from the
  target, then unshrunk and from a point of it, then decided by an LP;
* :meth:`ClosestPoint.central_point`: a point strictly inside a set DAQP called empty, or a
  certificate that it is, for the callers that must not trust that verdict;
* :class:`CheckedQP`: the optimal active set of a QP at one parameter; a DAQP failure is never
  read as infeasibility but solved again by the reference solver.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, NamedTuple

import daqp
import highspy
import numpy as np
import scipy.optimize

from tiltgen.explicit.tolerances import CheckTolerances

if TYPE_CHECKING:
    from tiltgen.explicit.qp import ReferenceQP

__all__ = [
    "INF",
    "SOLVED",
    "CheckedQP",
    "ClosestPoint",
    "DAQPExit",
    "FallbackLP",
    "QPSolution",
    "SameRows",
]

INF = 1e30  # DAQP's "no bound" (its DAQP_INF); also the empty bound of the solver's reductions
_EPS = float(np.finfo(float).eps)
# Speed tuning: in fewer dimensions a Farkas certificate is sought on all rows at once (there a
# least squares costs less than the Python around it, and few rows of least slack seldom hold a
# certificate: in 6 dimensions n / 2 + 1 rows held one for 3 % of the sets it was sought for).
_FARKAS_SUBSET_PARAMETERS = 12


class DAQPExit(enum.IntEnum):
    """DAQP's exit flags."""

    SOFT_OPTIMAL = 2
    OPTIMAL = 1
    INFEASIBLE = -1
    CYCLING = -2
    UNBOUNDED = -3
    ITERATION_LIMIT = -4
    NONCONVEX = -5
    OVERDETERMINED_INITIAL = -6


SOLVED = frozenset((DAQPExit.OPTIMAL, DAQPExit.SOFT_OPTIMAL))


@dataclass(frozen=True, eq=False)
class FallbackLP:
    """The HiGHS LP that decides ``{lower <= A x <= upper}`` where DAQP's answer cannot be used.

    Its value is the least largest violation over ``x`` within ``bounds`` (per coordinate, or
    one pair for all; simple bounds of the DAQP call are intersected with them): with
    ``margin=False`` from ``min s s.t. A x - s <= upper, s >= 0`` (any feasible point), with
    ``margin=True`` as ``-r`` from ``max r s.t. A x + r <= upper, r <= 1`` (a central point). The
    point is accepted if that value (``recheck``: its own violation) is at most the call's
    tolerance. HiGHS's ``methods`` (its ``solver`` option) are tried in turn; if none solves the
    LP, ``strict`` raises, else the set counts as empty. ``presolve=False`` spares small LPs a
    presolve that costs more than it saves.
    """

    bounds: tuple[float | np.ndarray, float | np.ndarray] = (-np.inf, np.inf)
    margin: bool = False
    methods: tuple[str, ...] = ("choose",)
    presolve: bool = True
    strict: bool = False
    recheck: bool = False

    def point(
        self,
        A: np.ndarray,
        upper: np.ndarray,
        lower: np.ndarray,
        accept: float,
        tolerance: float | None,
        hint: np.ndarray | None = None,
        *,
        farkas: bool = True,
    ) -> np.ndarray | None:
        """The LP's point of ``{lower <= (x; A x) <= upper}`` (leading simple bounds as in DAQP)
        if its value is at most ``accept``, else None; ``tolerance`` is HiGHS's feasibility
        tolerance (None: its default). :meth:`shown_empty` (with ``hint``) is tried first,
        unless ``farkas`` is False (the caller tried it)."""
        if farkas and self.shown_empty(A, upper, lower, accept, hint):
            return None  # the LP's value would exceed accept: the LP is spared
        lo, hi, rows, rhs = self._inequalities(A, upper, lower)
        n, m = A.shape[1], rows.shape[0]
        sign = 1.0 if self.margin else -1.0
        extra = (-np.inf, 1.0) if self.margin else (0.0, np.inf)
        cost = np.zeros(n + 1)
        cost[n] = -sign
        # min cost'(x, s) s.t. [rows, sign] (x, s) <= rhs, row-wise, every column continuous
        model = (
            n + 1,
            m,
            m * (n + 1),
            int(highspy.MatrixFormat.kRowwise),
            int(highspy.ObjSense.kMinimize),
            0.0,
            cost,
            np.r_[lo, extra[0]],
            np.r_[hi, extra[1]],
            np.full(m, -np.inf),
            rhs,
            np.arange(0, m * (n + 1), n + 1, dtype=np.int32),
            np.tile(np.arange(n + 1, dtype=np.int32), m),
            np.hstack([rows, np.full((m, 1), sign)]).ravel(),
            np.zeros(n + 1, dtype=np.int32),
        )
        options: dict[str, object] = {"output_flag": False}
        options["presolve"] = "on" if self.presolve else "off"
        if tolerance is not None:
            options["primal_feasibility_tolerance"] = tolerance
            options["dual_feasibility_tolerance"] = tolerance
        for solver in self.methods:
            # A fresh instance per LP (0.08 ms): the answer does not depend on the LPs before.
            highs = highspy.Highs()
            for option, value in {**options, "solver": solver}.items():
                highs.setOptionValue(option, value)
            highs.passModel(*model)
            highs.run()
            if highs.getModelStatus() == highspy.HighsModelStatus.kOptimal:
                break
        else:
            if self.strict:
                status = highs.modelStatusToString(highs.getModelStatus())
                raise RuntimeError(f"HiGHS failed on a feasibility LP: {status}")
            return None
        x = np.array(highs.getSolution().col_value[:n])
        if self.recheck:
            value = violation(A, upper, lower, x)
        else:
            value = highs.getInfo().objective_function_value
        return x if value <= accept else None

    def shown_empty(
        self,
        A: np.ndarray,
        upper: np.ndarray,
        lower: np.ndarray,
        accept: float,
        hint: np.ndarray | None = None,
    ) -> bool:
        """Whether a Farkas certificate shows that :meth:`point` would find nothing (every
        ``x`` within ``bounds`` violates a row by more than twice ``accept``; see
        :func:`_farkas_empty`, guided by ``hint``, a point near the set); False where none is
        found, and for the LP with a margin (its value is a radius)."""
        if self.margin:
            return False
        lo, hi, rows, rhs = self._inequalities(A, upper, lower)
        return _farkas_empty(rows, rhs, lo, hi, accept, hint)

    def _inequalities(
        self, A: np.ndarray, upper: np.ndarray, lower: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``{lower <= (x; A x) <= upper}`` within ``bounds`` as the box ``[lo, hi]`` and the
        rows ``R x <= d``: ``(lo, hi, R, d)``."""
        n, ms = A.shape[1], upper.size - A.shape[0]
        lo = np.broadcast_to(np.asarray(self.bounds[0], dtype=float), (n,)).copy()
        hi = np.broadcast_to(np.asarray(self.bounds[1], dtype=float), (n,)).copy()
        if ms:
            lo[:ms] = np.maximum(lo[:ms], np.where(lower[:ms] <= -INF, -np.inf, lower[:ms]))
            hi[:ms] = np.minimum(hi[:ms], np.where(upper[:ms] >= INF, np.inf, upper[:ms]))
        has_upper, has_lower = upper[ms:] < INF, lower[ms:] > -INF
        rows = np.vstack([A[has_upper], -A[has_lower]])
        rhs = np.concatenate([upper[ms:][has_upper], -lower[ms:][has_lower]])
        return lo, hi, rows, rhs


def _farkas_empty(
    R: np.ndarray,
    d: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    accept: float,
    hint: np.ndarray | None = None,
) -> bool:
    """Whether every ``x`` in the box ``[lo, hi]`` violates some row of ``R x <= d`` by more
    than twice ``accept``, shown by a Farkas certificate: for ``y >= 0``,
    ``max_i (R x - d)_i >= y'(R x - d) / sum(y) >= (min_box (R'y)'x - d'y) / sum(y)``.

    ``y`` comes from the non-negative least squares ``R'y = 0``, ``d'y = -1`` (Lawson-Hanson,
    a fraction of the LP's cost); the bound is taken less its round-off. Where it holds, the
    feasibility LP's value (its largest violation, within HiGHS's tolerance far below
    ``accept``) exceeds ``accept`` too, so the verdict is the LP's; elsewhere (a set thin but
    not empty, a certificate too weak) the LP decides. The thin sets of unreduced mp-QPs
    (nearly all of their LPs) are shown empty this way.

    With a ``hint`` (a point near the set) in ``_FARKAS_SUBSET_PARAMETERS`` dimensions or more,
    ``y`` is first sought on the rows of least slack there, about ``n / 2`` and then ``3 n / 2``
    of them: a certificate (``R'y = 0``) has ``y'(d - R x) = d'y < 0`` at every ``x``, so near
    the set the rows with much slack carry little of ``y``, and a least squares on fewer columns
    costs less (on the thin candidates of the unreduced tiltrotor M = 1, 2.6x less, and it
    certifies 10 more of 986).
    """
    if not d.size or not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (lo > hi).any():
        return False  # (an empty box is the LP's to report)
    n = R.shape[1]
    subsets: list[np.ndarray | slice] = [slice(None)]
    if hint is not None and n >= _FARKAS_SUBSET_PARAMETERS:
        order = np.argsort(d - R @ hint, kind="stable")
        subsets[:0] = [order[:k] for k in (n // 2 + 1, 3 * n // 2 + 1) if k < d.size]
    return any(_farkas_bound(R[rows], d[rows], lo, hi, accept) for rows in subsets)


def _farkas_bound(
    R: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray, accept: float
) -> bool:
    """:func:`_farkas_empty` on all rows of ``R x <= d``."""
    n, m = R.shape[1], d.size
    system = np.empty((n + 1, m))
    system[:n], system[n] = R.T, d
    target = np.zeros(n + 1)
    target[n] = -1.0
    try:
        y, _ = scipy.optimize.nnls(system, target)
    except RuntimeError:  # its iteration limit: no certificate
        return False
    used = y.nonzero()[0]  # at most n + 1 rows: the bound's sums run over them alone
    if not used.size:
        return False
    y, R, d = y[used], R[used], d[used]
    g = y @ R
    lowest = np.minimum(g * lo, g * hi).sum()  # min over the box of g'x
    bound = lowest - d @ y
    size = np.abs(d) @ y + (y @ np.abs(R)) @ np.maximum(np.abs(lo), np.abs(hi))
    return bool(bound - 4.0 * (n + m) * _EPS * size > 2.0 * accept * y.sum())


def violation(
    A: np.ndarray,
    upper: np.ndarray,
    lower: np.ndarray,
    x: np.ndarray,
    lower_rows: Sequence[int] | None = None,
) -> float:
    """Largest violation of ``lower <= (x; A x) <= upper`` at ``x`` (leading simple bounds as in
    DAQP), 0 if none; only the rows ``lower_rows`` (None: all) have a finite lower bound, which
    spares the other rows' part of the check."""
    values = A @ x
    if upper.size > values.size:
        values = np.concatenate((x[: upper.size - values.size], values))
    # ndarray methods rather than np.max: this runs once per LDP, where numpy's wrapper counts.
    short = (lower - values).max(initial=0.0) if lower_rows is None else 0.0
    for i in lower_rows or ():
        short = max(short, lower[i] - values[i])
    return float(max(np.subtract(values, upper, out=values).max(initial=0.0), short))


class ClosestPoint:
    """Checked DAQP calls for the point of ``{lower <= A x <= upper}`` closest to a target, in
    ``n`` dimensions (``min 1/2 |x - target|^2``, a least-distance problem).

    ``n_daqp`` counts the DAQP calls and ``n_lp`` the LPs solved instead or after them.
    """

    def __init__(self, n: int, tol: CheckTolerances, lp: FallbackLP) -> None:
        self.eye = np.eye(n)
        self.tol = tol
        self.lp = lp
        self._central_lp = replace(lp, margin=True)
        self._settings = {
            name: value
            for name, value in (("primal_tol", tol.daqp), ("sing_tol", tol.daqp_sing))
            if value is not None
        }
        self._lowers: dict[int, np.ndarray] = {}
        self._senses: dict[int, np.ndarray] = {}
        self.n_daqp = 0
        self.n_lp = 0

    def closest(
        self,
        target: np.ndarray,
        A: np.ndarray,
        upper: np.ndarray,
        lower: np.ndarray | None = None,
        *,
        lower_rows: Sequence[int] | None = None,
    ) -> np.ndarray | None:
        """The point of ``{lower <= (x; A x) <= upper}`` closest to ``target``, None if empty.

        ``lower=None`` means no lower bounds; ``lower_rows`` names the only rows with a finite
        one (it shortens the check). DAQP's verdict "infeasible" stands; an optimal answer is
        checked against every row (within ``tol.feasible``); the LP decides the rest.
        """
        self.n_daqp += 1
        if lower is None:
            lower, lower_rows = self.no_lower(upper.size), ()
        x, _, flag, _ = daqp.solve(
            self.eye, -target, A, upper, lower, self._sense(upper.size), **self._settings
        )
        return self._checked(x, flag, A, upper, lower, lower_rows)

    def on(self, target: np.ndarray, A: np.ndarray) -> SameRows:
        """:meth:`closest` for one ``target`` and ``A`` and many bounds, in one workspace."""
        return SameRows(self, target, A)

    def _checked(
        self,
        x: np.ndarray,
        flag: int,
        A: np.ndarray,
        upper: np.ndarray,
        lower: np.ndarray,
        lower_rows: Sequence[int] | None,
    ) -> np.ndarray | None:
        """DAQP's answer ``x`` (exit ``flag``) to :meth:`closest`, checked."""
        if flag == DAQPExit.INFEASIBLE:
            return None
        if flag in SOLVED:
            x = np.asarray(x)
            if violation(A, upper, lower, x, lower_rows) <= self.tol.feasible:
                return x
        return self.lp_point(A, upper, lower)

    def interior_point(
        self,
        A: np.ndarray,
        b: np.ndarray,
        radius: float,
        target: np.ndarray,
        decide: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray | None] | None = None,
    ) -> np.ndarray | None:
        """A point of ``{A x <= b - radius}`` (unit rows: the centres of balls of ``radius`` in
        ``{A x <= b}``), the closest to ``target``, or None if it is empty.

        DAQP's verdict "empty" on thin sets depends on the target: on the 3-mass example it
        declared sets of inscribed radius 2e-8 empty from targets far away and not from near
        ones, which lost regions. So where the unshrunk set is not empty, a Farkas certificate
        that the shrunk one is empty is sought from a point of it (:meth:`FallbackLP.shown_empty`;
        on the unreduced tiltrotor M = 1 the test below never found a point where it was
        sought); without one, the shrunk set is tested again from that point and, if still
        empty, ``decide(A, b, shrunk)`` has the last word (default: the LP on the shrunk set).
        """
        shrunk = b - radius
        x = self.closest(target, A, shrunk)
        if x is not None:
            return x
        near = self.closest(target, A, b)
        if near is None:
            return None
        no_lower = self.no_lower(b.size)
        if self.lp.shown_empty(A, shrunk, no_lower, self.tol.feasible, near):
            return None  # neither the test from near nor the last word would find a point
        x = self.closest(near, A, shrunk)
        if x is not None:
            return x
        if decide is not None:
            return decide(A, b, shrunk)
        return self.lp_point(A, shrunk, no_lower, farkas=False)

    def lp_point(
        self,
        A: np.ndarray,
        upper: np.ndarray,
        lower: np.ndarray,
        *,
        lp: FallbackLP | None = None,
        accept: float | None = None,
        hint: np.ndarray | None = None,
        farkas: bool = True,
    ) -> np.ndarray | None:
        """The point of :meth:`FallbackLP.point` (by default this checker's LP, accepted within
        ``tol.feasible``; ``hint`` and ``farkas`` as there), counted in ``n_lp``."""
        self.n_lp += 1
        accept = self.tol.feasible if accept is None else accept
        return (lp or self.lp).point(A, upper, lower, accept, self.tol.highs, hint, farkas=farkas)

    def central_point(
        self, A: np.ndarray, upper: np.ndarray, lower: np.ndarray, hint: np.ndarray
    ) -> np.ndarray | None:
        """A point as far inside ``{lower <= (x; A x) <= upper}`` as this checker's LP with a
        margin finds, None if a Farkas certificate guided by ``hint`` (see
        :meth:`FallbackLP.shown_empty`) shows the set empty or the LP's point is not inside it.
        For sets so thin that a vertex, the feasibility LP's answer, violates a row by more
        than ``tol.feasible`` in round-off; and no point of an empty set is accepted within
        that tolerance."""
        if self.lp.shown_empty(A, upper, lower, self.tol.feasible, hint):
            return None
        return self.lp_point(A, upper, lower, lp=self._central_lp, accept=0.0, farkas=False)

    def no_lower(self, m: int) -> np.ndarray:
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


class SameRows:
    """:meth:`ClosestPoint.closest` for one target and one ``A`` under changing bounds: the
    facet LDPs of a region differ only in the bounds of one row, and a reused DAQP workspace
    spares each of them the setup (a fifth of the call on 77 rows in 24 dimensions). Every
    call starts cold, so that an answer does not depend on the calls before it."""

    def __init__(self, points: ClosestPoint, target: np.ndarray, A: np.ndarray) -> None:
        self._points, self._target, self._A = points, target, A
        self._model: daqp.Model | None = None

    def closest(
        self, upper: np.ndarray, lower: np.ndarray, *, lower_rows: Sequence[int] | None = None
    ) -> np.ndarray | None:
        """:meth:`ClosestPoint.closest` of this target and ``A`` with these bounds."""
        points, A = self._points, self._A
        if not self._load(upper, lower):
            # DAQP declines bounds that cross; the one-shot call reports them
            return points.closest(self._target, A, upper, lower, lower_rows=lower_rows)
        points.n_daqp += 1
        x, _, flag, _ = self._model.solve()  # type: ignore[union-attr]
        return points._checked(x, flag, A, upper, lower, lower_rows)

    def _load(self, upper: np.ndarray, lower: np.ndarray) -> bool:
        """Give the workspace these bounds (set it up on the first call); whether DAQP took
        them."""
        sense = self._points._sense(upper.size)
        if self._model is not None:
            return self._model.update(bupper=upper, blower=lower, sense=sense) >= 0
        model = daqp.Model()
        model.settings = self._points._settings
        if model.setup(self._points.eye, -self._target, self._A, upper, lower, sense)[0] < 0:
            return False
        self._model = model
        return True


class QPSolution(NamedTuple):
    """A QP's minimiser and its active set (constraints with a positive multiplier, sorted)."""

    z: np.ndarray
    active: tuple[int, ...]


class CheckedQP:
    """``min 1/2 z'Hz + f'z  s.t.  G z <= h`` for varying ``f`` and ``h`` by DAQP.

    DAQP's "infeasible" stands; where DAQP fails otherwise (it can cycle on degenerate problems)
    the reference solver, set up by ``reference()`` on first use (its sparse set-up costs more
    than a small problem's whole solve, and DAQP rarely fails), solves the QP again (counted in
    ``n_fallback``): its answer if it certifies an exact solution or infeasibility, else
    RuntimeError. ``daqp_tol`` and ``sing_tol`` are DAQP's primal and singularity tolerances
    (None: its defaults).
    """

    def __init__(
        self,
        H: np.ndarray,
        G: np.ndarray,
        reference: Callable[[], ReferenceQP],
        *,
        daqp_tol: float | None = None,
        sing_tol: float | None = None,
    ) -> None:
        self.H, self.G = H, G
        self.lower = np.full(G.shape[0], -INF)
        self.sense = np.zeros(G.shape[0], dtype=np.int32)
        self._reference = reference
        self._solver: ReferenceQP | None = None
        self._settings = {
            name: value
            for name, value in (("primal_tol", daqp_tol), ("sing_tol", sing_tol))
            if value is not None
        }
        self.n_fallback = 0

    def solve(self, f: np.ndarray, h: np.ndarray) -> QPSolution | None:
        """The minimiser and active set for ``f`` and ``h``, None if the QP is infeasible."""
        z, _, flag, info = daqp.solve(
            self.H, f, self.G, h, self.lower, self.sense, **self._settings
        )
        if flag == DAQPExit.INFEASIBLE:
            return None
        if flag in SOLVED:
            active = (np.asarray(info["lam"]) > 0).nonzero()[0].tolist()
            return QPSolution(np.asarray(z, dtype=np.float64), tuple(active))
        self.n_fallback += 1
        if self._solver is None:
            self._solver = self._reference()
        sol = self._solver.solve(f, h)
        if sol is None:
            return None
        if not sol.exact:
            raise RuntimeError(
                f"DAQP failed on a QP (exit flag {flag}) and the reference solver could not "
                "certify an exact solution"
            )
        return QPSolution(sol.z, sol.active)
