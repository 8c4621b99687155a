"""Complexity certification of the firmware's active-set search (its exact worst case offline).

The search of :mod:`tiltgen.firmware.active_set` is, for a fixed sequence of decisions, affine in
the parameter: after the constraints ``A`` joined, ``lambda`` and ``z`` are affine in ``theta``
(the KKT point of ``A``), and a partial step of length ``t = lambda_q / ratio_q`` (affine) keeps
them affine. Every decision the method takes compares two affine functions of ``theta``: which
row is violated farthest and whether it is beyond the tolerance (the selection), which
multiplier reaches zero first and whether that happens before the row becomes tight (the step),
while ``ratio``, the curvature and the dependency test depend on the active set alone. So the
parameter set splits into polyhedral *cells* on which the firmware, as generated (same pivoting,
lowest index on ties, same tolerances), takes the same steps (Cimini & Bemporad, IEEE TAC 2017;
Arnström & Axehill, IEEE TAC 2022). :func:`certify` enumerates them depth first, one LDP per
decision branch that no known point settles (the checked DAQP calls of the explicit solver), and
returns every cell's steps, its trace (the sequence of joins and drops), an operation count and
a point of it, the maximum and a state that attains it.

Round-off: a decision whose two sides differ by at most ``margin`` (in the units of the search:
distances in the ``H`` metric, which a step length shares with unit rows) is explored both ways,
so the cells of one branch are the exact ones enlarged by ``margin`` and overlap their
neighbours'; the bound holds for any firmware whose comparisons err by less than that. The
default margin is half the firmware's tolerance ``AS_EPS`` (its bound on a violation's round-off
over the box, once); constant decisions (a ratio against ``DEP_RTOL``, the dependency test) that
lie within the round-off of their solve (``8 (m + 1) u cond(M_AA)``, relative) of their threshold
are explored both ways as well. A cell is *exact* (``Certificate.interior``) if it has a point
inside its exact rows and every such constant decision on its path is the one double computes:
there the model (and the C) takes the cell's steps, which the tests check. A join that only
round-off could take (``M_AA`` singular to working precision) is not modelled: it is counted
and the certificate is then incomplete, as it is past the node budget.

Coverage: the box (the firmware clips states within its containment tolerance of the box onto
it) and, with ``enlarge > 0``, the states it answers beyond the box up to ``enlarge`` times each
half-width past each face (``CERTIFIED_OUTSIDE``: the QP at the state itself, with a tolerance
that grows with ``|x|``). That ring is covered by one slab per face that the QP depends on, on
each of which the tolerance lies within an interval; a selection is explored as "violated" from
the interval's low end and as "within tolerance" up to its high end. Rows on ``x`` alone that
fail (``OUTSIDE``, no step) are outside every cell.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from tiltgen.artifacts import load_npz, save_npz
from tiltgen.errors import InputError
from tiltgen.explicit.checked_daqp import INF, ClosestPoint, FallbackLP
from tiltgen.explicit.tolerances import CheckTolerances
from tiltgen.firmware.active_set import (
    DEPENDENCY_RTOL,
    OUTSIDE_EPS_FACTOR,
    ActiveSetTables,
    distance_eps,
    distance_eps_growth,
    evaluate,
)
from tiltgen.firmware.status import FirmwareStatus

__all__ = [
    "CERTIFICATE_FILE",
    "Certificate",
    "CertificateError",
    "CertifyOptions",
    "Piece",
    "SampleCheck",
    "SizeEstimate",
    "certify",
    "check_samples",
    "estimate",
    "load_certificate",
    "operation_count",
    "save_certificate",
]

CERTIFICATE_FILE = "certificate.npz"
# A cell's interior point lies this far (normalised box units) inside its exact rows, if it can.
_INTERIOR_RADIUS = 1e-7
# A join whose M_AA has a condition number beyond this over DEP_RTOL happens only by round-off.
_SINGULAR = 1e3


@dataclass(frozen=True)
class CertifyOptions:
    """What :func:`certify` covers and how: ``enlarge`` (fraction of each half-width beyond
    each face of the box, 0: the box alone), ``margin`` (None: :func:`default_margin`), whether
    constant decisions within their solve's round-off of their threshold are explored both ways
    (``constant_roundoff``; False: as double computes them, which certifies the double model,
    not every rounding of it), ``min_radius`` (cells with no ball of this radius, in normalised
    box units, are dropped: a certificate of the full-dimensional cells only, leaving the
    boundaries between them to ``MAX_STEPS``; 0: none dropped) and budgets of search nodes
    and seconds (None: none) past which the certificate is returned incomplete. emit-c takes
    only a certificate of the defaults (``constant_roundoff`` and no ``min_radius``)."""

    enlarge: float = 0.0
    margin: float | None = None
    constant_roundoff: bool = True
    min_radius: float = 0.0
    max_nodes: int | None = None
    max_seconds: float | None = None
    real: str = "double"


class Piece(NamedTuple):
    """A part of the covered set: the box ``[lo, hi]`` in which the firmware's tolerance lies
    in ``[eps_lo, eps_hi]``; piece 0 is the parameter box itself."""

    lo: np.ndarray
    hi: np.ndarray
    eps_lo: float
    eps_hi: float


@dataclass(frozen=True, eq=False)
class Certificate:
    """The cells of the search and their costs.

    Cell ``k`` lies in piece ``piece[k]``; the firmware takes ``steps[k]`` steps there, the joins
    and drops of ``traces[k]`` (ragged with ``trace_offsets``: ``row + 1`` for a join of search
    row ``row``, ``-(row + 1)`` for a drop), ``ops[k]`` multiply-adds (:func:`operation_count`),
    and ends with ``status[k]`` (a :class:`~tiltgen.firmware.status.FirmwareStatus` value);
    ``points[k]`` is a point of the cell, ``interior[k]`` whether the cell is exact (the point
    lies inside its exact rows rather than only in the margin, and its path's constant
    decisions are those double computes): there the firmware's model takes the cell's steps.
    ``max_steps`` is the largest step count over the cells (a bound over the pieces if
    ``complete``), ``worst_state`` a point of a cell that attains it (an exact one if one
    does); ``meta`` holds the options, sizes, counters and timings.
    """

    pieces: tuple[Piece, ...]
    piece: np.ndarray
    steps: np.ndarray
    ops: np.ndarray
    status: np.ndarray
    trace_offsets: np.ndarray
    traces: np.ndarray
    points: np.ndarray
    interior: np.ndarray
    complete: bool
    margin: float
    meta: dict

    @property
    def n_cells(self) -> int:
        return int(self.steps.size)

    @property
    def max_steps(self) -> int:
        return int(self.steps.max(initial=0))

    @property
    def worst_cell(self) -> int:
        """The cell of most steps, an exact one (``interior``) if one is, the one of most
        operations among them."""
        return int(np.lexsort((self.ops, self.interior, self.steps))[-1]) if self.n_cells else -1

    def deepest_exact(self, k: int = 1) -> np.ndarray:
        """The ``k`` exact cells (``interior``) of most steps, those of most operations first
        among equals: real states of those steps, so in an incomplete certificate they bound
        the maximum from below."""
        exact = np.flatnonzero(self.interior)
        return exact[np.lexsort((self.ops[exact], self.steps[exact]))[::-1][:k]]

    @property
    def worst_state(self) -> np.ndarray:
        return self.points[self.worst_cell]

    def trace(self, k: int) -> tuple[int, ...]:
        return tuple(int(e) for e in self.traces[self.trace_offsets[k] : self.trace_offsets[k + 1]])


def operation_count(tables: ActiveSetTables, trace: tuple[int, ...]) -> int:
    """Multiply-adds of the C's loops along ``trace``: ``S x``, ``z_u`` and the violations at
    ``z_u`` (``N_NORMALS NZ``), then per selection a pass over the rows and ``NC m`` for the
    violations at the set's KKT point, per step ``ratio`` (forward and backward, ``m^2``) and
    the step on ``z`` (``NZ (m + 1)``), per join the KKT point (``m^2`` and ``z``, ``NZ m``), per
    drop the factor of the rest (``m^3/3``)."""
    nz, nn, nc = tables.nz, tables.n_normals, tables.nc
    s_cols = int(np.count_nonzero(np.any(tables.S != 0, axis=0)))
    ops = nn * s_cols + tables.nth * nz + nn * nz + nc
    m = 0
    for event in trace:
        ops += m * m + nz * (m + 1)
        if event > 0:
            m += 1
            ops += m * m + m * nz + nc * m + nc
        else:
            m -= 1
            ops += (m * m * m) // 3 + m * m
    return int(ops)


class _Cell(NamedTuple):
    """A polyhedron in the normalised coordinates ``y`` (``theta = centre + half y``): rows
    ``A y <= b + slack`` (``b`` the exact side, ``slack`` the margin), and a point of it."""

    A: np.ndarray
    b: np.ndarray
    slack: np.ndarray
    point: np.ndarray


class _Affine(NamedTuple):
    """``A y + c``, row by row."""

    A: np.ndarray
    c: np.ndarray


class _Node(NamedTuple):
    """A state of the search: the active rows (in the firmware's order), their multipliers and
    ``z`` as affine maps, the row being added (-1 while selecting), the trace so far, the cell
    and whether every decision of round-off taken on the way is the one double computes here
    (then the cell's exact rows are where the model takes this path)."""

    act: tuple[int, ...]
    lam: _Affine
    z: _Affine
    adding: int
    trace: tuple[int, ...]
    cell: _Cell
    exact: bool


class _Step(NamedTuple):
    """What a step adding ``node.adding`` knows before its branches: ``ratio``, the ratios to
    divide the multipliers by, the curvature, the answer of the dependency test taken and
    whether the branches' constant decisions are the computed ones."""

    node: _Node
    ratio: np.ndarray
    divisors: np.ndarray
    curvature: float
    dependent: bool
    exact: bool


class _Leaf(NamedTuple):
    """A cell found: its trace and final status, a point of it (``y``) and whether that point
    is where the model takes the trace (inside the exact rows, on an exact path)."""

    trace: tuple[int, ...]
    status: int
    point: np.ndarray
    exact: bool


class _Geometry:
    """Non-emptiness of cells by the explicit solver's checked LDPs, in ``y`` within a piece's
    bounds, with counters."""

    def __init__(self, n: int, radius: float = 0.0) -> None:
        self.ldp = ClosestPoint(n, CheckTolerances(), FallbackLP())
        self.lo = -np.ones(n)
        self.hi = np.ones(n)
        self.radius = radius

    def restrict(
        self, cell: _Cell, A: np.ndarray, b: np.ndarray, slack: np.ndarray
    ) -> _Cell | None:
        """``cell`` and the rows ``A y <= b + slack`` (rows implied by the piece's bounds are
        dropped), or None if that is empty (holds no ball of the geometry's ``radius``)."""
        A, b, slack = self._unit(A, b, slack)
        reach = np.abs(A) @ np.maximum(np.abs(self.lo), np.abs(self.hi))
        keep = reach > b + slack
        A, b, slack = A[keep], b[keep], slack[keep]
        joined = _Cell(
            np.vstack([cell.A, A]),
            np.concatenate([cell.b, b]),
            np.concatenate([cell.slack, slack]),
            cell.point,
        )
        if not A.size or np.all(A @ cell.point <= b + slack - self.radius):
            return joined
        point = self.point(joined, cell.point, self.radius)
        return None if point is None else joined._replace(point=point)

    def point(self, cell: _Cell, target: np.ndarray, shrink: float = 0.0) -> np.ndarray | None:
        """The point of the cell (its rows shrunk by ``shrink``) closest to ``target``."""
        if not cell.b.size:
            return np.clip(target, self.lo + shrink, self.hi - shrink)
        upper = np.concatenate([self.hi - shrink, cell.b + cell.slack - shrink])
        lower = np.concatenate([self.lo + shrink, np.full(cell.b.size, -INF)])
        return self.ldp.closest(target, cell.A, upper, lower, lower_rows=range(self.lo.size))

    def interior(self, cell: _Cell) -> tuple[np.ndarray, bool]:
        """A point inside the cell's exact rows by ``_INTERIOR_RADIUS`` if there is one, else
        the cell's point (inside its margin only)."""
        exact = cell._replace(slack=np.zeros_like(cell.slack))
        point = self.point(exact, cell.point, _INTERIOR_RADIUS)
        return (cell.point, False) if point is None else (point, True)

    @staticmethod
    def _unit(A: np.ndarray, b: np.ndarray, slack: np.ndarray) -> tuple[np.ndarray, ...]:
        """Rows scaled to unit norm; a zero row is kept only if it fails (then as ``0 <= -1``)."""
        norm = np.linalg.norm(A, axis=1)
        zero = norm <= 1e-300
        scale = np.where(zero, 1.0, 1.0 / np.where(zero, 1.0, norm))
        b = np.where(zero & (b + slack < 0.0), -1.0, np.where(zero, 0.0, b * scale))
        return A * scale[:, None], b, np.where(zero, 0.0, slack * scale)


class _Search:
    """The firmware's search as affine maps of ``y`` (see the module docstring), on one
    piece."""

    def __init__(
        self, tables: ActiveSetTables, piece: Piece, margin: float, real: str, roundoff: bool
    ) -> None:
        self.t = tables
        centre, half = _centre_half(piece)
        self.G = tables.G_rows
        S = tables.S_rows
        self.S = _Affine(S * half, S @ centre)
        self.zu = _Affine(tables.Ku * half, tables.Ku @ centre)
        self.piece, self.margin = piece, margin
        self.dep_rtol = DEPENDENCY_RTOL[real]
        self.roundoff = roundoff
        self.roundoff_decisions = 0

    def violations(self, z: _Affine) -> _Affine:
        """Every search row's violation at ``z``: ``G z - w - S theta``."""
        return _Affine(self.G @ z.A - self.S.A, self.G @ z.c - self.t.w - self.S.c)

    def kkt(self, act: tuple[int, ...]) -> tuple[_Affine, _Affine]:
        """The multipliers and ``z`` of the active set ``act`` (its KKT point)."""
        idx = list(act)
        v = self.violations(self.zu)
        Minv = np.linalg.inv(self.t.M[np.ix_(idx, idx)])
        lam = _Affine(Minv @ v.A[idx], Minv @ v.c[idx])
        HiG = self.t.HiGt[:, idx]
        return lam, _Affine(self.zu.A - HiG @ lam.A, self.zu.c - HiG @ lam.c)

    def root(self, geometry: _Geometry) -> _Node | None:
        """The search's start (``z = z_u``, nothing active) on the piece, where the rows on x
        alone hold within the margin (the firmware's EPS is at most that; None if they hold
        nowhere)."""
        n = self.zu.A.shape[1]
        cell = _Cell(np.zeros((0, n)), np.zeros(0), np.zeros(0), np.zeros(n))
        if self.t.param_w.size:
            centre, half = _centre_half(self.piece)
            A, b = -self.t.param_S * half, self.t.param_w + self.t.param_S @ centre
            cell = geometry.restrict(cell, A, b, np.full(b.size, self.margin))
        empty = _Affine(np.zeros((0, n)), np.zeros(0))
        return None if cell is None else _Node((), empty, self.zu, -1, (), cell, True)

    def select(self, node: _Node) -> list[tuple[_Affine, float, int]]:
        """The selection's branches: (rows ``A y + c <= slack`` as ``_Affine`` and ``slack``, the
        row chosen, -1 for "none violated beyond the tolerance")."""
        v = self.violations(node.z)
        free = np.setdiff1d(np.arange(self.t.nc), node.act)
        lo, hi, m = self.piece.eps_lo, self.piece.eps_hi, self.margin
        out = [(_Affine(v.A[free], v.c[free] - hi), m, -1)]
        reach = _upper_bound(v)
        for p in free:
            if reach[p] < lo - m:
                continue
            others = free[free != p]
            A = np.vstack([-v.A[p], v.A[others] - v.A[p]])
            c = np.concatenate([[lo - v.c[p]], v.c[others] - v.c[p]])
            out.append((_Affine(A, c), m, int(p)))
        return out

    def step_data(
        self, act: tuple[int, ...], p: int
    ) -> tuple[np.ndarray, float, list[bool], float]:
        """``ratio = M_AA^-1 M_Ap``, the curvature ``M_pp - M_pA ratio``, whether ``p`` is
        dependent (the computed answer first, and the other one too if the test is within the
        solve's round-off of its threshold) and that round-off per unit
        (``8 (m + 1) u cond(M_AA)``)."""
        idx = list(act)
        M = self.t.M
        block = M[np.ix_(idx, idx)]
        ratio = np.linalg.solve(block, M[idx, p]) if idx else np.zeros(0)
        roundoff = 8.0 * (len(idx) + 1) * 2.0**-53 * (np.linalg.cond(block) if idx else 1.0)
        roundoff = roundoff if self.roundoff else 0.0
        curvature = float(M[p, p] - M[p, idx] @ ratio)
        threshold = self.dep_rtol * M[p, p]
        if len(act) >= self.t.nz:
            return ratio, curvature, [True], roundoff
        near = abs(curvature - threshold) <= roundoff * M[p, p]
        computed = bool(curvature <= threshold)
        # Near the threshold both answers, but a join needs a positive curvature.
        near = near and curvature > 0.0
        self.roundoff_decisions += int(near)
        return ratio, curvature, [computed, not computed] if near else [computed], roundoff


def _centre_half(piece: Piece) -> tuple[np.ndarray, np.ndarray]:
    """The piece's centre and half-widths: ``theta = centre + half y``."""
    return 0.5 * (piece.hi + piece.lo), 0.5 * (piece.hi - piece.lo)


def _upper_bound(f: _Affine) -> np.ndarray:
    """Each row's largest value over ``y`` in ``[-1, 1]^n``."""
    return np.abs(f.A).sum(axis=1) + f.c


def _drop_sets(
    ratio: np.ndarray, roundoff: float, tol: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows that surely can drop (``ratio > tol``, the firmware's ``DEP_RTOL``, beyond the
    solve's round-off), those that might (within it of ``tol``, but not exactly 0: a zero
    column of ``M`` solves to zeros in C too), and the ratios to divide by: such a one is taken
    as at least ``tol``, the least the firmware divides by."""
    scale = max(float(np.abs(ratio).max(initial=0.0)), 1.0) * roundoff
    unsure = (np.abs(ratio - tol) <= scale) & (ratio != 0.0)
    sure = (ratio > tol) & ~unsure
    divisors = np.where(unsure, np.maximum(ratio, tol), ratio)
    return np.flatnonzero(sure), np.flatnonzero(unsure), divisors


class _Explorer:
    """Depth-first enumeration of the search's cells on one piece, within a node budget and a
    deadline (``time.perf_counter`` seconds)."""

    def __init__(
        self, search: _Search, geometry: _Geometry, budget: int | None, deadline: float | None
    ) -> None:
        self.s, self.g = search, geometry
        self.budget, self.deadline = budget, deadline
        self.nodes = 0
        self.leaves: list[_Leaf] = []
        self.open = 0
        self.singular = 0

    def run(self, root: _Node) -> None:
        stack = [root]
        while stack:
            node = stack.pop()
            self.nodes += 1
            if self._gives_up(node):
                continue
            late = self.deadline is not None and time.perf_counter() > self.deadline
            if late or (self.budget is not None and self.nodes > self.budget):
                self.open = len(stack) + 1
                return
            stack += self._children(node)

    def _children(self, node: _Node) -> list[_Node]:
        """The nodes a node branches into (its leaves recorded on the way)."""
        return self._select(node) if node.adding < 0 else self._step(node)

    def _gives_up(self, node: _Node) -> bool:
        """Whether the firmware stops before this node (MAX_STEPS: UNCERTIFIED, a leaf)."""
        if len(node.trace) <= self.s.t.max_steps:
            return False
        self._leaf(node.trace, FirmwareStatus.UNCERTIFIED, node.cell, node.exact)
        return True

    def probe(self, root: _Node, rng: np.random.Generator) -> tuple[float, int, int]:
        """One random walk from ``root`` to a leaf, a child drawn uniformly at each node: the
        nodes it implies (1 + the running product of the branching factors, Knuth's unbiased
        estimate of the tree's size), the nodes it visited and the steps it ended at."""
        node, weight, implied, visited = root, 1.0, 1.0, 1
        while not self._gives_up(node):
            children = self._children(node)
            if not children:
                break
            weight *= len(children)
            implied += weight
            visited += 1
            node = children[int(rng.integers(len(children)))]
        self.leaves.clear()
        return implied, visited, len(node.trace)

    def _leaf(self, trace: tuple[int, ...], status: int, cell: _Cell, exact: bool) -> None:
        """Record a cell by a point of it (its rows are not kept: memory)."""
        y, inside = self.g.interior(cell)
        self.leaves.append(_Leaf(trace, status, y, inside and exact))

    def _select(self, node: _Node) -> list[_Node]:
        children = []
        for rows, slack, p in self.s.select(node):
            cell = self.g.restrict(node.cell, rows.A, -rows.c, np.full(rows.c.size, slack))
            if cell is None:
                continue
            if p < 0:
                self._leaf(node.trace, FirmwareStatus.OK, cell, node.exact)
            else:
                children.append(node._replace(adding=p, cell=cell))
        return children

    def _step(self, node: _Node) -> list[_Node]:
        """The branches of one step adding ``node.adding``: which multiplier drops, or the join
        (for rows whose ``ratio`` is within round-off of 0, only their own drops are added to
        those of the rows that surely can drop)."""
        ratio, curvature, dependents, roundoff = self.s.step_data(node.act, node.adding)
        sure, unsure, divisors = _drop_sets(ratio, roundoff, self.s.dep_rtol)
        positive = ratio[unsure] > self.s.dep_rtol  # what double computes
        out: list[_Node] = []
        for dependent in dependents:
            exact = node.exact and dependent == dependents[0]
            step = _Step(node, ratio, divisors, curvature, dependent, exact and not positive.any())
            out += self._branches(step, sure, sure, join=True)
            if unsure.size:
                step = step._replace(exact=exact and bool(positive.all()))
                out += self._branches(step, np.union1d(sure, unsure), unsure, join=False)
        return out

    def _branches(
        self, step: _Step, drops: np.ndarray, emit: np.ndarray, join: bool
    ) -> list[_Node]:
        """The step's branches where the rows ``drops`` compete to reach zero first: the drop
        of each row of ``emit`` and, if ``join``, the join (unless dependent)."""
        node, m = step.node, self.s.margin
        p = node.adding
        if drops.size == 0:
            if step.dependent:  # no dual direction: the QP is infeasible (OUTSIDE)
                self._leaf((*node.trace, p + 1), FirmwareStatus.OUTSIDE, node.cell, step.exact)
                return []
            return self._join(node, node.cell, step.exact)
        d = step.divisors[drops]
        lengths = _Affine(node.lam.A[drops] / d[:, None], node.lam.c[drops] / d)
        v = self.s.violations(node.z)
        c = step.curvature
        full = None if step.dependent else _Affine(v.A[p] / c, v.c[p] / c)
        out = []
        for k in np.flatnonzero(np.isin(drops, emit)):
            rows = _Affine(
                lengths.A[k] - np.delete(lengths.A, k, axis=0),
                lengths.c[k] - np.delete(lengths.c, k),
            )
            cell = self.g.restrict(node.cell, rows.A, -rows.c, np.full(rows.c.size, m))
            if cell is None:
                continue
            t = _Affine(lengths.A[k], lengths.c[k])
            q = int(drops[k])
            if full is None:
                out.append(self._drop(node, cell, q, step, t, moves=False))
                continue
            if join:
                joined = self.g.restrict(
                    cell, (full.A - t.A)[None], np.array([t.c - full.c]), np.array([m])
                )
                if joined is not None:
                    out += self._join(node, joined, step.exact)
            dropped = self.g.restrict(
                cell, (t.A - full.A)[None], np.array([full.c - t.c]), np.array([m])
            )
            if dropped is not None:
                out.append(self._drop(node, dropped, q, step, t, moves=True))
        return out

    def _join(self, node: _Node, cell: _Cell, exact: bool) -> list[_Node]:
        """The node after ``node.adding`` joins, none if only round-off could make it join a
        set it is dependent on (``M_AA`` singular to working precision: counted, and the
        certificate is then incomplete)."""
        act = (*node.act, node.adding)
        if np.linalg.cond(self.s.t.M[np.ix_(act, act)]) > _SINGULAR / self.s.dep_rtol:
            self.singular += 1
            return []
        lam, z = self.s.kkt(act)
        return [_Node(act, lam, z, -1, (*node.trace, node.adding + 1), cell, exact)]

    def _drop(
        self, node: _Node, cell: _Cell, q: int, step: _Step, t: _Affine, moves: bool
    ) -> _Node:
        """A partial step of length ``t`` that drops active row number ``q``."""
        p, act, ratio = node.adding, list(node.act), step.ratio
        z = node.z
        if moves:
            dz = self.s.t.HiGt[:, p] - self.s.t.HiGt[:, act] @ ratio
            z = _Affine(z.A - np.outer(dz, t.A), z.c - dz * t.c)
        lam = _Affine(node.lam.A - np.outer(ratio, t.A), node.lam.c - ratio * t.c)
        keep = [i for i in range(len(act)) if i != q]
        lam = _Affine(lam.A[keep], lam.c[keep])
        trace = (*node.trace, -(act[q] + 1))
        return _Node(tuple(act[i] for i in keep), lam, z, p, trace, cell, step.exact)


def pieces(tables: ActiveSetTables, enlarge: float, real: str = "double") -> tuple[Piece, ...]:
    """The box, then (``enlarge > 0``) one slab per face beyond it that the QP or the tolerance
    depends on, each with the interval of the firmware's tolerance over it."""
    lb, ub = tables.theta_lb, tables.theta_ub
    eps = distance_eps(tables, real)
    out = [Piece(lb, ub, eps, eps)]
    if enlarge <= 0.0:
        return tuple(out)
    half = 0.5 * (ub - lb)
    big_lb, big_ub = lb - enlarge * half, ub + enlarge * half
    growth = distance_eps_growth(tables, real)
    reach = np.maximum(np.abs(lb), np.abs(ub))
    depends = (growth > 0.0) | np.any(tables.param_S != 0.0, axis=0)
    for j in np.flatnonzero(depends):
        for lo_j, hi_j in ((big_lb[j], lb[j]), (ub[j], big_ub[j])):
            lo, hi = big_lb.copy(), big_ub.copy()
            lo[j], hi[j] = lo_j, hi_j
            far = np.maximum(np.abs(lo), np.abs(hi)) - reach
            near = np.where((lo > 0) | (hi < 0), np.minimum(np.abs(lo), np.abs(hi)), 0.0) - reach
            eps_hi = eps + float(growth @ np.maximum(far, 0.0))
            if eps_hi > OUTSIDE_EPS_FACTOR * eps:
                raise ValueError(
                    f"enlarge={enlarge}: the firmware certifies nothing that far out "
                    f"(tolerance up to {eps_hi:.3g} > {OUTSIDE_EPS_FACTOR:g} AS_EPS)"
                )
            out.append(Piece(lo, hi, eps + float(growth @ np.maximum(near, 0.0)), eps_hi))
    return tuple(out)


def default_margin(tables: ActiveSetTables, real: str = "double") -> float:
    """Half the firmware's ``AS_EPS``: its dot-product bound on a violation's round-off over the
    box, once (``AS_EPS`` is that twice over, and at least 1e-8). Not more: a decision
    explored both ways must still mean a row violated by more than zero, or the enlarged cells
    would admit the zero-length steps of cycling at degenerate points."""
    return 0.5 * distance_eps(tables, real)


def _margin(tables: ActiveSetTables, options: CertifyOptions) -> float:
    """The round-off margin of ``options`` (:func:`default_margin` if it names none)."""
    return options.margin if options.margin is not None else default_margin(tables, options.real)


def _explorer(
    tables: ActiveSetTables,
    piece: Piece,
    margin: float,
    options: CertifyOptions,
    budget: int | None,
    deadline: float | None = None,
) -> tuple[_Explorer, _Node | None]:
    """The search of one piece within ``budget`` nodes and ``deadline``, and its root (None if
    the rows on x alone hold nowhere in the piece)."""
    search = _Search(tables, piece, margin, options.real, options.constant_roundoff)
    geometry = _Geometry(tables.nth, options.min_radius)
    return _Explorer(search, geometry, budget, deadline), search.root(geometry)


def certify(tables: ActiveSetTables, options: CertifyOptions = CertifyOptions()) -> Certificate:
    """The cells of the firmware's search over the pieces of ``options`` (module docstring)."""
    start = time.perf_counter()
    deadline = None if options.max_seconds is None else start + options.max_seconds
    margin = _margin(tables, options)
    covered = pieces(tables, options.enlarge, options.real)
    cells: list[tuple[int, _Leaf, np.ndarray, bool]] = []
    counters = {"nodes": 0, "ldp": 0, "lp": 0, "open": 0, "roundoff_decisions": 0, "singular": 0}
    for index, piece in enumerate(covered):
        explorer, root = _explorer(tables, piece, margin, options, options.max_nodes, deadline)
        search, geometry = explorer.s, explorer.g
        if root is not None:
            explorer.run(root)
        centre, half = _centre_half(piece)
        for leaf in explorer.leaves:
            cells.append((index, leaf, centre + half * leaf.point, leaf.exact))
        counters["nodes"] += explorer.nodes
        counters["open"] += explorer.open
        counters["singular"] += explorer.singular
        counters["roundoff_decisions"] += search.roundoff_decisions
        counters["ldp"] += geometry.ldp.n_daqp
        counters["lp"] += geometry.ldp.n_lp
    return _certificate(
        tables, covered, cells, margin, counters, options, time.perf_counter() - start
    )


class SizeEstimate(NamedTuple):
    """What a certification would take, from :func:`estimate`: ``nodes`` the search nodes
    (Knuth's estimator averaged over ``probes`` random walks, unbiased but heavy-tailed; so
    ``stderr``, its standard error, and ``deepest``, the most steps a walk reached), and the
    rate the walks ran at (``nodes_per_second``, LDPs included), hence ``seconds``."""

    probes: int
    nodes: float
    stderr: float
    deepest: int
    nodes_per_second: float

    @property
    def seconds(self) -> float:
        return self.nodes / self.nodes_per_second


def estimate(
    tables: ActiveSetTables,
    options: CertifyOptions = CertifyOptions(),
    probes: int = 200,
    seed: int = 0,
) -> SizeEstimate:
    """The size of :func:`certify`'s search with ``options`` (its node budget aside), from
    ``probes`` random root-to-leaf walks per piece (D. E. Knuth, "Estimating the efficiency of
    backtrack programs", Math. Comp. 29, 1975): seconds, where the certification may take
    hours."""
    if probes < 2:
        raise ValueError(f"probes must be at least 2, got {probes}")
    margin = _margin(tables, options)
    rng = np.random.default_rng(seed)
    nodes, variance, deepest, visited = 0.0, 0.0, 0, 0
    start = time.perf_counter()
    for piece in pieces(tables, options.enlarge, options.real):
        explorer, root = _explorer(tables, piece, margin, options, None)
        if root is None:
            continue
        walks = [explorer.probe(root, rng) for _ in range(probes)]
        implied = np.array([w[0] for w in walks])
        nodes += float(implied.mean())
        variance += float(implied.var(ddof=1)) / probes
        visited += sum(w[1] for w in walks)
        deepest = max(deepest, max(w[2] for w in walks))
    rate = visited / max(time.perf_counter() - start, 1e-9)
    return SizeEstimate(probes, nodes, float(np.sqrt(variance)), deepest, rate)


def _certificate(
    tables: ActiveSetTables,
    covered: tuple[Piece, ...],
    cells: list[tuple[int, _Leaf, np.ndarray, bool]],
    margin: float,
    counters: dict[str, int],
    options: CertifyOptions,
    seconds: float,
) -> Certificate:
    traces = [leaf.trace for _, leaf, _, _ in cells]
    offsets = np.concatenate([[0], np.cumsum([len(t) for t in traces])]).astype(np.int64)
    meta = {
        **counters,
        "enlarge": options.enlarge,
        "constant_roundoff": options.constant_roundoff,
        "min_radius": options.min_radius,
        "max_nodes": options.max_nodes,
        "max_seconds": options.max_seconds,
        "real": options.real,
        "seconds": seconds,
        "n_pieces": len(covered),
        "nc": tables.nc,
        "nz": tables.nz,
        "nth": tables.nth,
    }
    return Certificate(
        pieces=covered,
        piece=np.array([i for i, _, _, _ in cells], dtype=np.int64),
        steps=np.array([len(t) for t in traces], dtype=np.int64),
        ops=np.array([operation_count(tables, t) for t in traces], dtype=np.int64),
        status=np.array([leaf.status for _, leaf, _, _ in cells], dtype=np.int64),
        trace_offsets=offsets,
        traces=np.array([e for t in traces for e in t], dtype=np.int64),
        points=np.array([p for _, _, p, _ in cells]).reshape(len(cells), tables.nth),
        interior=np.array([inside for _, _, _, inside in cells], dtype=bool),
        complete=counters["open"] == counters["singular"] == 0,
        margin=margin,
        meta=meta,
    )


class CertificateError(InputError):
    """A certificate that cannot be read, or is not that of the partition at hand."""


def save_certificate(
    cert: Certificate, path: str | Path, mpqp_hash: str, partition_hash: str
) -> None:
    """Write ``cert``, tagged with the hashes of the mp-QP and the partition it certifies, as
    ``.npz`` (atomically: :func:`tiltgen.artifacts.save_npz`)."""
    meta = {
        **cert.meta,
        "mpqp_hash": mpqp_hash,
        "partition_hash": partition_hash,
        "complete": cert.complete,
        "margin": cert.margin,
    }
    arrays = {f: getattr(cert, f) for f in _ARRAYS}
    for name in Piece._fields:
        arrays[f"piece_{name}"] = np.array([getattr(p, name) for p in cert.pieces])
    save_npz(path, arrays, meta)


def load_certificate(
    path: str | Path, mpqp_hash: str | None = None, partition_hash: str | None = None
) -> Certificate:
    """A certificate written by :func:`save_certificate`; refused (:class:`CertificateError`)
    if it is unreadable or, given the hashes, stale (another mp-QP's or partition's)."""
    names = (*_ARRAYS, *(f"piece_{name}" for name in Piece._fields))
    data, meta = load_npz(Path(path), names, "a certificate", CertificateError)
    for key, expected in (("mpqp_hash", mpqp_hash), ("partition_hash", partition_hash)):
        if expected is not None and meta.get(key) != expected:
            raise CertificateError(
                f"{path}: stale, certifies another {key.split('_')[0]} (run tiltgen certify again)"
            )
    columns = [data[f"piece_{name}"] for name in Piece._fields]
    covered = tuple(
        Piece(lo, hi, float(a), float(b)) for lo, hi, a, b in zip(*columns, strict=True)
    )
    return Certificate(
        pieces=covered,
        complete=bool(meta.get("complete")),
        margin=float(meta.get("margin", 0.0)),
        meta=meta,
        **{f: data[f] for f in _ARRAYS},
    )


_ARRAYS = tuple(
    f.name
    for f in dataclasses.fields(Certificate)
    if f.name not in ("pieces", "complete", "margin", "meta")
)


class SampleCheck(NamedTuple):
    """What :func:`check_samples` found: the points, the most steps the model took, how many
    points took more than the certificate's maximum or a trace that is none of its cells', and
    the first such point (None if none)."""

    points: int
    max_steps: int
    beyond: int
    unknown: int
    first_failure: np.ndarray | None

    @property
    def passed(self) -> bool:
        return self.beyond == self.unknown == 0


def check_samples(
    tables: ActiveSetTables, cert: Certificate, points: np.ndarray, eps: float = 1e-8
) -> SampleCheck:
    """Run the firmware's model (:func:`~tiltgen.firmware.active_set.evaluate`, rows on x
    alone within ``eps``) at ``points`` and check each against ``cert``: its steps at most the
    certified maximum, its trace one of a cell's (the sampling check of Cimini & Bemporad
    2017, Sec. VI)."""
    real = str(cert.meta["real"])
    traces = {cert.trace(k) for k in range(cert.n_cells)}
    most, beyond, unknown, first = 0, 0, 0, None
    for theta in np.atleast_2d(points):
        found = evaluate(tables, theta, eps, real)
        most = max(most, found.steps)
        over = found.steps > cert.max_steps
        # no search (a row on x alone failed, or too far out): outside every cell
        screened = found.status == FirmwareStatus.OUTSIDE and found.steps == 0
        strange = found.trace not in traces and not screened
        beyond, unknown = beyond + over, unknown + strange
        if first is None and (over or strange):
            first = np.array(theta, dtype=np.float64)
    return SampleCheck(len(np.atleast_2d(points)), most, beyond, unknown, first)
