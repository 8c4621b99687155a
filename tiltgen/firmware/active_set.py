"""Point location by the active set: the explicit law computed from the QP data.

For the mp-QP ``min 1/2 z'Hz + (F theta)'z  s.t.  G z <= w + S theta`` the law of the critical
region with active set ``A`` is (eq. (17) written through its KKT system)::

    z_u = -H^-1 F theta,   r = w + S theta,   M = G H^-1 G',
    lambda_A = M_AA^-1 (G_A z_u - r_A),   z = z_u - H^-1 G_A' lambda_A,

and ``theta`` lies in that region if and only if ``lambda_A >= 0`` and ``G z <= r``: the region's
inequalities *are* the KKT conditions. So neither the regions' rows nor their laws need storing:
the firmware keeps the QP data (``O(nc (nth + nc))`` numbers) and one active-set bitmask per
region, and finds the region of ``theta`` with the dual active-set method of Goldfarb & Idnani,
"A numerically stable dual method for solving strictly convex quadratic programs", Math. Prog.
27 (1983). It starts from ``z_u`` and adds the most violated constraint (by its distance in the
``H`` metric) or drops the multiplier that reaches zero first (among those whose ratio exceeds
the dependency tolerance), one step at a time, and stops
where the KKT conditions hold. After each constraint joins, the multipliers and ``z`` are
recomputed from the KKT system of the new set (steps reach 1e8 on the nearly dependent
constraints of real MPC problems, and accumulated round-off would otherwise decide the next
step), so the answer is the region's law evaluated from its active set. A step that cannot be
taken (a violated constraint with no dual step direction left) proves the QP infeasible: ``theta``
is outside the partition. The answer is returned only if it passes the KKT check (active rows
tight, multipliers non-negative): in float, an ill-conditioned active set can fail it, and the
firmware then says so (``UNCERTIFIED``) instead of returning a wrong law.

MPC constraints come in two-sided pairs (``lb <= g <= ub`` gives rows ``(G_i, S_i)`` and
``-(G_i, S_i)``), so the tables store each pair's normal once: ``g = G z - S theta`` is computed
for the normals, and a row's violation is ``g_n - w_i`` or ``-g_n - w_i``. Every row is scaled to
unit length in the ``H^-1`` metric, so a violation is the distance from ``z`` in the ``H``
metric. Rows with no ``z`` bound the parameter alone; they are a separate check on ``theta``
before the search.

The partition is used for what it certifies: the regions' active sets (bitmasks, sorted, so the
firmware returns the region index by binary search) and the parameter box. The step count is
bounded by ``max_steps``; the method is finite, so the bound only guards against cycling on
degenerate ties and round-off, and :func:`step_statistics` measures how far below it the
partition's regions stay.

:func:`locate` is the double-precision model of the C in ``templates/empc_active_set.c.j2``
(same steps, same tie-breaking), used to size the tables and to test the firmware against.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from tiltgen.explicit.mpqp import MPQP
from tiltgen.explicit.partition import Partition
from tiltgen.firmware.status import FirmwareStatus

__all__ = [
    "ActiveSetTables",
    "Located",
    "active_set_tables",
    "distance_eps",
    "dual_rtol",
    "locate",
    "multiplier_rtol",
    "round_up",
    "step_statistics",
]

#: A constraint joins the active set only if the part of its normal (in the ``H^-1`` metric)
#: independent of the active ones is at least this fraction of the whole (relative Schur
#: complement); below it, the step is a pure dual step that drops a constraint instead.
DEPENDENCY_RTOL = {"double": 1e-12, "float": 1e-4}
#: The unit round-off of each firmware type.
UNIT_ROUNDOFF = {"double": 2.0**-53, "float": 2.0**-24}
#: Beyond the box the tolerance grows with the state (:func:`outside_eps`); past this many times
#: the box's, a "certified" answer would say little, and the firmware gives none.
OUTSIDE_EPS_FACTOR = 1e3
# Rows equal after scaling to unit norm and rounding to this many decimals are one row.
_DUPLICATE_DECIMALS = 12
# Rows whose normal in z is this small relative to the largest act on theta alone.
_PARAMETER_ROW_RTOL = 1e-14
_WORD = 32  # bits per mask word (uint32_t in C)


@dataclass(frozen=True, eq=False)
class ActiveSetTables:
    """The QP data and region bitmasks the active-set point location needs.

    The search rows are the mp-QP's distinct rows with a ``z`` part, each scaled to unit length
    in the ``H^-1`` metric (``diag(M) = 1``): row ``k`` is the mp-QP's row ``row_index[k]``.
    Rows ``0 .. n_normals - 1`` are the normals ``(G, S)``; row ``n_normals + j`` is the
    negation of normal ``j`` for ``j < n_pairs``. So the violation of row ``i`` is
    ``g_i - w_i`` (or ``-g_j - w_i``) with ``g = G z - S theta``. ``z_u = Ku @ theta``;
    ``M = G_r H^-1 G_r'`` and ``HiGt = H^-1 G_r'`` over all search rows ``G_r`` (see
    :attr:`G_rows`). The rows acting on ``theta`` alone, ``param_w + param_S theta >= 0``
    (unscaled), are checked once before the search. ``masks[k]`` (``n_words`` little-endian
    32-bit words, sorted lexicographically from the last word) is the active set of region
    ``mask_region[k]``. ``max_steps`` bounds the steps.
    """

    nu: int
    theta_lb: np.ndarray
    theta_ub: np.ndarray
    Ku: np.ndarray
    G: np.ndarray
    S: np.ndarray
    n_pairs: int
    w: np.ndarray
    row_index: np.ndarray
    M: np.ndarray
    HiGt: np.ndarray
    param_S: np.ndarray
    param_w: np.ndarray
    masks: np.ndarray
    mask_region: np.ndarray
    max_steps: int

    @property
    def nz(self) -> int:
        return self.G.shape[1]

    @property
    def n_normals(self) -> int:
        return self.G.shape[0]

    @property
    def nc(self) -> int:
        """Search rows: the normals and the negations."""
        return self.w.shape[0]

    @property
    def nth(self) -> int:
        return self.S.shape[1]

    @property
    def n_regions(self) -> int:
        return self.mask_region.shape[0]

    @property
    def n_words(self) -> int:
        return self.masks.shape[1]

    @functools.cached_property
    def largest_condition(self) -> float:
        """The largest 2-norm condition number of ``M_AA`` over the regions' active sets (1 if
        none is active anywhere)."""
        bits = np.unpackbits(self.masks.astype("<u4").view(np.uint8), axis=1, bitorder="little")
        kappa = 1.0
        for size in range(1, self.nz + 1):
            sets = bits[bits.sum(axis=1) == size]
            if sets.size:
                rows = np.nonzero(sets)[1].reshape(-1, size)
                block = self.M[rows[:, :, None], rows[:, None]]
                kappa = max(kappa, float(np.max(np.linalg.cond(block))))
        return kappa

    @property
    def G_rows(self) -> np.ndarray:
        """``G`` of every search row (the negations spelled out)."""
        return np.vstack([self.G, -self.G[: self.n_pairs]])

    @property
    def S_rows(self) -> np.ndarray:
        """``S`` of every search row (the negations spelled out)."""
        return np.vstack([self.S, -self.S[: self.n_pairs]])

    def violations(self, z: np.ndarray, s: np.ndarray) -> np.ndarray:
        """``G_r z - w - S_r theta`` of every search row, with ``s = S theta`` (the normals),
        in the firmware's order of operations."""
        g = self.G @ z - s
        return np.concatenate([g, -g[: self.n_pairs]]) - self.w


@dataclass(frozen=True)
class Located:
    """What :func:`locate` found, as the firmware returns it: ``status`` (OK, OUTSIDE or
    UNCERTIFIED), the ``region`` (``n_regions``, the firmware's NO_REGION, unless the status is
    OK and the optimal active set is a stored region's), the minimiser ``z`` (None unless OK),
    its active set (the mp-QP's rows), the steps and their trace (``row + 1`` where search row
    ``row`` joined, ``-(row + 1)`` where it dropped; for OUTSIDE the row that could not join
    last), as :mod:`tiltgen.firmware.certify` names its cells."""

    status: FirmwareStatus
    region: int
    z: np.ndarray | None
    active: tuple[int, ...]
    steps: int
    trace: tuple[int, ...] = ()


def active_set_tables(mpqp: MPQP, partition: Partition, nu: int | None = None) -> ActiveSetTables:
    """The tables of the active-set point location for ``partition``, the explicit solution of
    ``mpqp`` (same constraint numbering; raises ValueError if they cannot belong together)."""
    nz, nc = mpqp.nz, mpqp.nc
    nu = nz if nu is None else int(nu)
    if not 1 <= nu <= nz:
        raise ValueError(f"nu must be in 1..{nz}, got {nu}")
    if partition.K.shape[1:] != (nz, mpqp.nth) or not (
        np.array_equal(partition.theta_lb, mpqp.theta_lb)
        and np.array_equal(partition.theta_ub, mpqp.theta_ub)
    ):
        raise ValueError("the partition was not computed from this mp-QP (sizes or box differ)")
    if partition.active_sets.size and partition.active_sets.max() >= nc:
        raise ValueError("the partition's active sets name constraints the mp-QP does not have")
    # Duplicated rows are stored once (the first), so the search cannot pick a twin of the row
    # the partition names: the region's active set is mapped onto the representatives.
    rows = np.column_stack([mpqp.G, mpqp.S, mpqp.w])
    norms = np.maximum(np.linalg.norm(rows, axis=1), 1e-300)
    _, first, representative = np.unique(
        np.round(rows / norms[:, None], _DUPLICATE_DECIMALS),
        axis=0,
        return_index=True,
        return_inverse=True,
    )
    representative = first[representative.ravel()]  # original row -> the first of its twins
    kept = np.sort(first)
    Hi = np.linalg.inv(mpqp.H)
    size = np.einsum("ij,jk,ik->i", mpqp.G, Hi, mpqp.G)  # diag(G H^-1 G')
    on_z = size > _PARAMETER_ROW_RTOL * max(float(size.max(initial=0.0)), 1e-300)
    normals, negations = _pair_rows(mpqp, kept[on_z[kept]])
    row_index = np.concatenate([normals, negations]).astype(np.int64)
    position = np.full(nc, -1, dtype=np.int64)
    position[row_index] = np.arange(row_index.size)
    param = kept[~on_z[kept]]
    # Unit rows in the H^-1 metric; a negation takes its normal's factor, so it stays exact.
    scale = 1.0 / np.sqrt(size[normals])
    scale = np.concatenate([scale, scale[: negations.size]])
    G_rows = mpqp.G[row_index] * scale[:, None]
    HiGt = Hi @ G_rows.T
    M = G_rows @ HiGt
    M = 0.5 * (M + M.T)
    S = mpqp.S[normals] * scale[: normals.size, None]
    n_words = max(1, -(-len(row_index) // _WORD))
    # A row on theta alone carries no multiplier: it is not part of the search's active set.
    raw = np.array(
        [
            _mask(_search_rows(position[representative[list(partition.active_set(i))]]), n_words)
            for i in range(partition.n_regions)
        ],
        dtype=np.uint64,
    ).reshape(partition.n_regions, n_words)
    order = np.lexsort(raw.T)  # last word is the primary key, as the C compares
    masks = raw[order].astype(np.uint32)
    if n_words and len(masks) > 1 and np.any(np.all(masks[1:] == masks[:-1], axis=1)):
        raise ValueError("two regions of the partition have the same active set")
    return ActiveSetTables(
        nu=nu,
        theta_lb=partition.theta_lb,
        theta_ub=partition.theta_ub,
        Ku=-Hi @ mpqp.F,
        G=G_rows[: normals.size],
        S=S,
        n_pairs=negations.size,
        w=mpqp.w[row_index] * scale,
        row_index=row_index,
        M=M,
        HiGt=HiGt,
        param_S=mpqp.S[param],
        param_w=mpqp.w[param],
        masks=masks,
        mask_region=order.astype(np.int64),
        max_steps=4 * (len(row_index) + nz),
    )


def _pair_rows(mpqp: MPQP, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Order ``rows`` (mp-QP row numbers, increasing) as normals, then negations: rows exactly
    the negation of a normal in ``(G, S)``. The normals with a negation come first, in the
    order of their negations, so that negation ``j`` negates normal ``j``."""
    GS = np.column_stack([mpqp.G, mpqp.S]) + 0.0  # + 0.0: -0.0 and 0.0 are one key
    unpaired: dict[bytes, int] = {}  # normal's key -> the normal, while it has no negation
    normals: list[int] = []
    pairs: list[tuple[int, int]] = []
    for i in rows:
        partner = unpaired.pop((-GS[i] + 0.0).tobytes(), None)
        if partner is not None:
            pairs.append((partner, int(i)))
            continue
        unpaired.setdefault(GS[i].tobytes(), int(i))
        normals.append(int(i))
    paired = {n for n, _ in pairs}
    ordered = [n for n, _ in pairs] + [n for n in normals if n not in paired]
    return np.array(ordered, dtype=np.int64), np.array([i for _, i in pairs], dtype=np.int64)


def _search_rows(rows: np.ndarray) -> np.ndarray:
    """The search rows among ``rows`` (table positions; -1 marks a row on theta alone)."""
    return rows[rows >= 0]


def distance_eps(tables: ActiveSetTables, real: str) -> float:
    """The violation (distance in the ``H`` metric) the firmware of type ``real`` accepts: the
    round-off of a row's violation ``G_i z_u - w_i - S_i theta`` over the box, twice over (the
    dot-product bound ``(nz + nth + 1) u max_i (|G_i| |Ku| + |S_i|) |theta| + |w_i|`` of its
    terms, unit rows, ``u`` the unit round-off), rounded up to one significant digit, and at
    least the paper's 1e-8."""
    theta_abs = np.maximum(np.abs(tables.theta_lb), np.abs(tables.theta_ub))
    size = (np.abs(tables.G_rows) @ np.abs(tables.Ku) + np.abs(tables.S_rows)) @ theta_abs
    size = float(np.max(size + np.abs(tables.w), initial=0.0))
    terms = tables.nz + tables.nth + 1
    return max(1e-8, round_up(2.0 * terms * UNIT_ROUNDOFF[real] * max(size, 1e-30)))


def distance_eps_growth(tables: ActiveSetTables, real: str) -> np.ndarray:
    """Per parameter j, how much :func:`distance_eps` grows per unit of |theta_j| beyond the box:
    the same dot-product bound with ``max_i (|G_i| |Ku| + |S_i|)_j``, so that for any theta
    ``distance_eps + growth . max(0, |theta| - |theta|_box)`` bounds the round-off at theta."""
    size = np.abs(tables.G_rows) @ np.abs(tables.Ku) + np.abs(tables.S_rows)
    terms = tables.nz + tables.nth + 1
    return 2.0 * terms * UNIT_ROUNDOFF[real] * size.max(axis=0, initial=0.0)


def outside_eps(tables: ActiveSetTables, theta: np.ndarray, eps: float, real: str) -> float:
    """The tolerance at ``theta`` beyond the box (see :func:`distance_eps_growth`), in the
    firmware's order of operations; infinite past :data:`OUTSIDE_EPS_FACTOR` times ``eps``, where
    no certificate is given."""
    reach = np.maximum(np.abs(tables.theta_lb), np.abs(tables.theta_ub))
    beyond = np.abs(theta) - reach
    growth = distance_eps_growth(tables, real)
    grown = eps
    for j in np.flatnonzero(beyond > 0.0):
        grown += growth[j] * beyond[j]
    return grown if grown <= OUTSIDE_EPS_FACTOR * eps else np.inf


def evaluate(tables: ActiveSetTables, theta: np.ndarray, eps: float, real: str) -> Located:
    """The firmware's evaluate function in double: :func:`locate` at ``theta`` in the box (with
    the firmware's ``AS_EPS``, :func:`distance_eps`); beyond it at ``theta`` itself with the
    tolerance of :func:`outside_eps`, an answer then being ``CERTIFIED_OUTSIDE`` with no region
    (the caller checks the entries are finite)."""
    theta = np.asarray(theta, dtype=np.float64)
    if np.all((theta >= tables.theta_lb - eps) & (theta <= tables.theta_ub + eps)):
        box = np.clip(theta, tables.theta_lb, tables.theta_ub)
        return locate(tables, box, eps, distance_eps(tables, real), real)
    tol = outside_eps(tables, theta, distance_eps(tables, real), real)
    if not np.isfinite(tol):  # too far out for a certificate
        return Located(FirmwareStatus.OUTSIDE, tables.n_regions, None, (), 0)
    found = locate(tables, theta, eps, tol, real)
    if found.status != FirmwareStatus.OK:
        return found
    return dataclasses.replace(
        found, status=FirmwareStatus.CERTIFIED_OUTSIDE, region=tables.n_regions
    )


def multiplier_rtol(tables: ActiveSetTables, real: str) -> float:
    """How much the certificate's tightness tolerance grows per unit of the multipliers: the
    round-off of ``z = z_u - H^-1 G_A' lambda`` and of the KKT solve's residual, ``4 (nz + 1) u``
    per unit of ``|lambda|_1`` (unit rows), rounded up to one significant digit."""
    return round_up(4.0 * (tables.nz + 1) * UNIT_ROUNDOFF[real])


def dual_rtol(tables: ActiveSetTables, real: str) -> float:
    """How negative a multiplier may be, per unit of ``|lambda|_1``: the forward error of the KKT
    solve, :func:`multiplier_rtol` times the largest condition number of a region's ``M_AA``
    (on a facet where a multiplier vanishes, a nearly dependent active set computes it as
    ``-1e-7`` in double)."""
    return round_up(4.0 * (tables.nz + 1) * UNIT_ROUNDOFF[real] * tables.largest_condition)


def round_up(value: float) -> float:
    """``value`` (> 0) rounded up to one significant digit: a tolerance a header can print (the
    double nearest that decimal, so that it prints as one digit)."""
    exponent = int(np.floor(np.log10(value)))
    return float(f"{int(np.ceil(value / 10.0**exponent))}e{exponent}")


def locate(
    tables: ActiveSetTables,
    theta: np.ndarray,
    eps: float = 1e-8,
    distance_eps: float = 1e-8,
    real: str = "double",
) -> Located:
    """The dual active-set point location at ``theta`` (in the box), in double precision.

    A constraint may stay violated by ``distance_eps`` in the ``H`` metric of ``z`` (a row
    acting on ``theta`` alone by ``eps`` in its own units); ``real`` selects the dependency
    tolerance and the certificate's :func:`multiplier_rtol` and :func:`dual_rtol` of the firmware
    of that type.
    """
    t = tables
    theta = np.asarray(theta, dtype=np.float64)
    if np.any(t.param_w + t.param_S @ theta < -eps):
        return Located(FirmwareStatus.OUTSIDE, t.n_regions, None, (), 0)
    s = t.S @ theta
    z_u = t.Ku @ theta
    z = z_u.copy()
    v_u = t.violations(z_u, s)
    active: list[int] = []
    lam = np.zeros(0)
    dep_rtol = DEPENDENCY_RTOL[real]
    steps = 0
    trace: list[int] = []

    def stopped(status: FirmwareStatus) -> Located:
        return Located(status, t.n_regions, None, _original(t, active), steps, tuple(trace))

    while True:
        # Unit rows: the distance in the H metric; at the set's KKT point G z - s - w is
        # v_u - M_A lam, as the C computes it.
        distance = v_u - t.M[:, active] @ lam
        distance[active] = 0.0
        if distance.max(initial=0.0) <= distance_eps:
            break
        p = int(np.argmax(distance))  # the farthest; the lowest index among equals, as in C
        while True:
            steps += 1
            if steps > t.max_steps:
                return stopped(FirmwareStatus.UNCERTIFIED)
            ratios = _solve(t.M[np.ix_(active, active)], t.M[active, p])
            curvature = t.M[p, p] - t.M[p, active] @ ratios
            dependent = len(active) >= t.nz or curvature <= dep_rtol * t.M[p, p]
            # The first multiplier to reach zero, compared cross-multiplied as in C; a ratio
            # limits the step only beyond the dependency tolerance (a structural zero computes
            # as +-1e-18, and its step of 1e17 would be round-off's choice).
            k = -1
            for q, rq in enumerate(ratios):
                if rq > dep_rtol and (k < 0 or lam[q] * ratios[k] < lam[k] * rq):
                    k = q
            partial = lam[k] / ratios[k] if k >= 0 else np.inf
            full = np.inf if dependent else t.violations(z, s)[p] / curvature
            step = min(partial, full)
            if not np.isfinite(step):
                trace.append(p + 1)
                return stopped(FirmwareStatus.OUTSIDE)
            if not dependent:
                z = z - step * (t.HiGt[:, p] - t.HiGt[:, active] @ ratios)
            lam = lam - step * ratios
            if full <= partial:
                trace.append(p + 1)
                active.append(p)
                # Restart from the exact KKT point of the new set: steps reach 1e8 on nearly
                # dependent constraints, and their round-off would decide the next ones.
                lam = _solve(t.M[np.ix_(active, active)], v_u[active])
                z = z_u - t.HiGt[:, active] @ lam
                break
            trace.append(-(active[k] + 1))
            del active[k]
            lam = np.delete(lam, k)
    if active and not _certified(t, z, s, active, lam, distance_eps, real):
        return stopped(FirmwareStatus.UNCERTIFIED)
    return Located(
        FirmwareStatus.OK, _region_of(t, active), z, _original(t, active), steps, tuple(trace)
    )


def _certified(
    t: ActiveSetTables,
    z: np.ndarray,
    s: np.ndarray,
    active: list[int],
    lam: np.ndarray,
    distance_eps: float,
    real: str,
) -> bool:
    """The KKT certificate, as the firmware checks it: active rows tight, multipliers >= 0, up
    to the tolerance and the round-off that grows with the multipliers (``lam`` and ``z`` are
    those of the last join's KKT system)."""
    size = float(np.sum(np.abs(lam)))
    tight = np.abs(t.violations(z, s)[active])
    return bool(
        np.all(tight <= distance_eps + multiplier_rtol(t, real) * size)
        and np.all(lam >= -(distance_eps + dual_rtol(t, real) * size))
    )


def _solve(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``M^-1 b`` by Cholesky (``M`` symmetric positive definite, possibly 0 x 0)."""
    if M.shape[0] == 0:
        return np.zeros(0)
    L = np.linalg.cholesky(M)
    return np.linalg.solve(L.T, np.linalg.solve(L, b))


def _mask(rows: Iterable[int], n_words: int) -> np.ndarray:
    """The bitmask of ``rows``: bit ``j % 32`` of word ``j // 32`` for row ``j``."""
    mask = np.zeros(n_words, dtype=np.uint64)
    for j in rows:
        mask[j // _WORD] |= np.uint64(1) << np.uint64(j % _WORD)
    return mask


def _original(t: ActiveSetTables, active: list[int]) -> tuple[int, ...]:
    """An active set of table rows in the mp-QP's row numbering, sorted."""
    return tuple(sorted(int(t.row_index[k]) for k in active))


def _region_of(t: ActiveSetTables, active: list[int]) -> int:
    """The region with this active set (binary search over the sorted masks), or n_regions."""
    lo, hi = 0, t.n_regions
    key = tuple(int(v) for v in _mask(active, t.n_words)[::-1])
    while lo < hi:
        mid = (lo + hi) // 2
        here = tuple(int(v) for v in t.masks[mid, ::-1])
        if here == key:
            return int(t.mask_region[mid])
        lo, hi = (mid + 1, hi) if here < key else (lo, mid)
    return t.n_regions


def step_statistics(
    tables: ActiveSetTables,
    points: np.ndarray,
    eps: float = 1e-8,
    distance_eps: float = 1e-8,
    real: str = "double",
) -> dict[str, int]:
    """Steps :func:`locate` takes over ``points`` (rows): their maximum, how many points were
    inside, outside or uncertified, and how many found an active set of no region."""
    counts = {"points": len(points), "max_steps": 0, "inside": 0, "outside": 0, "uncertified": 0}
    counts["unmatched"] = 0
    for theta in points:
        found = locate(tables, theta, eps, distance_eps, real)
        counts["max_steps"] = max(counts["max_steps"], found.steps)
        if found.status == FirmwareStatus.OUTSIDE:
            counts["outside"] += 1
        elif found.status == FirmwareStatus.UNCERTIFIED:
            counts["uncertified"] += 1
        else:
            counts["inside"] += 1
            counts["unmatched"] += found.region == tables.n_regions
    return counts
