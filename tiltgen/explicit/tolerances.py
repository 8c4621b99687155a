"""Every tolerance of the explicit solver, its subproblems, the adjacency, the mp-LDP form, the
reference QP solver and the point-location tree, as one tree of frozen dataclasses.

The solver records the tree in ``Partition.meta["settings"]["tolerances"]``. Values of the solver
are in the parameter box normalised to ``[-1, 1]^nf`` with unit-norm rows (so they are relative);
the tree's are relative to the box scale of the partition. Constants that only tune speed (batch
sizes, thresholds that choose between equivalent strategies) are not here: they stay named
constants next to the code they tune.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = [
    "AdjacencyTolerances",
    "CheckTolerances",
    "CoverageTolerances",
    "LDPTolerances",
    "ReductionTolerances",
    "ReferenceTolerances",
    "Tolerances",
    "TreeTolerances",
]


@dataclass(frozen=True)
class CheckTolerances:
    """One kind of checked DAQP call (:mod:`tiltgen.explicit.checked_daqp`): DAQP's own
    tolerances, the check of its answer and the HiGHS LP that decides where the check fails.

    None leaves the solver's default. The QP at one parameter of the solver uses ``daqp_sing``
    and DAQP's default primal tolerance.
    """

    daqp: float | None = 1e-11  # DAQP's primal tolerance in the feasibility problems
    # DAQP's singularity tolerance. Its default (3.7e-11) takes a working set of rows at an angle
    # below ~1e-5 (rows that differ only through a tiny z part, as the tiltrotor's do) for
    # dependent, and then declares sets infeasible that contain points far beyond a row.
    daqp_sing: float | None = 1e-14
    feasible: float = 1e-9  # largest row violation of a point accepted as feasible
    # HiGHS's primal and dual feasibility tolerances in the fallback LPs: well below the margins
    # the verdicts turn on.
    highs: float | None = 1e-10


# The lifted LDP for a start point keeps DAQP's defaults; its answer must meet DAQP's own default
# primal tolerance.
_START = CheckTolerances(daqp=None, daqp_sing=None, feasible=1e-6)


@dataclass(frozen=True)
class CoverageTolerances:
    """The coverage checks of the exploration (witnesses beyond the feasible set as cuts, see
    :mod:`tiltgen.explicit.solver.cuts`): ``roundoff`` is added to the bound of a cut against
    round-off; a witness within ``on_normal`` of the normal through its point on the facet was not
    clipped to the box, so the cut's geometry holds; a row whose part across the facet's normal
    is below ``parallel`` is parallel to the facet."""

    roundoff: float = 1e-9
    on_normal: float = 1e-12
    parallel: float = 1e-9


@dataclass(frozen=True)
class AdjacencyTolerances:
    """The exact adjacency (:mod:`tiltgen.explicit.solver.adjacency`); the radius of a shared
    piece of facet is the solver's ``lowdim``."""

    match: float = 1e-6  # facet rows [a | b] within this of each other's negative are candidates
    # Laws that differ by more than this (relative to the largest |z| over the box) somewhere on a
    # common hyperplane cannot belong to adjacent regions of a continuous solution.
    law_rtol: float = 1e-6
    parallel: float = 1e-9  # a row whose part within the hyperplane is shorter is parallel to it
    # The radius from the LP of the last resort may fall short of ``lowdim`` by this (relative).
    radius_rtol: float = 1e-6
    # A row is a box face if a coefficient is this close to +-1 and its offset to 1 within
    # ``box_offset``.
    box_normal: float = 1e-12
    box_offset: float = 1e-9


@dataclass(frozen=True)
class LDPTolerances:
    """The mp-LDP form of an mp-QP (:mod:`tiltgen.explicit.solver.ldp`)."""

    # A row of M with norm below this (relative to the largest) does not involve z.
    zero_row: float = 1e-10
    # A parameter constraint with a normal below this (relative to its largest offset) is a
    # constant, which fails for every parameter if it is below -``flat_violation`` (relative).
    flat_row: float = 1e-12
    flat_violation: float = 1e-9


@dataclass(frozen=True)
class ReductionTolerances:
    """The rows dropped before the exploration (:mod:`tiltgen.explicit.solver.reduction`), in the
    normalised mp-LDP (unit ``M`` rows, ``t`` in ``[-1, 1]^nf``)."""

    # Rows [M_i | E_i] this close (relative to their largest entry) are one row: as close as the
    # solver's ``zero``, below which a row's difference vanishes for the solver anyway.
    duplicate: float = 1e-10
    # A row whose largest value over the feasible (u, t) stays this far below its bound is dropped
    # (far above the LP's tolerances, so that it is never active).
    redundant: float = 1e-6
    highs: float = 1e-10  # HiGHS's primal and dual feasibility tolerances in those LPs


@dataclass(frozen=True)
class ReferenceTolerances:
    """:class:`~tiltgen.explicit.qp.ReferenceQP`: Clarabel's interior point and its polish; the
    violations are relative to ``1 + |h|``."""

    clarabel: float = 1e-10  # Clarabel's absolute and relative gap and feasibility tolerances
    infeasible: float = 1e-5  # Clarabel's point violating a row by more means infeasible
    active: float = 1e-7  # rows this close to active at Clarabel's point start the working set
    violation: float = 1e-9  # largest row violation of the polished solution
    stationarity: float = 1e-9  # largest KKT residual (relative to 1 + |gradient|)


@dataclass(frozen=True)
class TreeTolerances:
    """The point-location tree (:mod:`tiltgen.firmware.search_tree`), relative to the box scale
    ``max(1, |theta_lb|, |theta_ub|)``."""

    # Laws whose first moves differ by at most this (relative to the largest move over the box)
    # anywhere in the box are one law: the solver's round-off between active sets, not a
    # difference.
    law_rtol: float = 1e-10
    # A region goes to a side of a split only if it reaches this far beyond the hyperplane:
    # thinner slivers lie within the firmware's containment tolerance anyway.
    side_rtol: float = 1e-9
    match: float = 1e-6  # two rows closer than this (unit normals) are the same facet
    hyperplane_decimals: int = 9  # hyperplanes are deduplicated after rounding to these decimals
    sign: float = 1e-9  # the first coefficient above this fixes a hyperplane's sign
    box_face: float = 1e-12  # a row this close to a face of the box is that face
    ray: float = 1e-12  # a ray leaves a region only through rows it climbs faster than this
    daqp: float = 1e-11  # DAQP's primal tolerance in the split LPs (the rest at defaults)


@dataclass(frozen=True)
class Tolerances:
    """Every tolerance of the solver; its own in the normalised parameter box ``[-1, 1]^nf``
    (unit-norm rows), the other concerns nested."""

    # Chebyshev-type radius below which a region is dropped; also the radius of the ball a shared
    # piece of facet must contain for two regions to be adjacent (slivers thinner than a region
    # can be are no shared facet either).
    lowdim: float = 1e-7
    facet: float = 1e-9  # a row is a facet if dropping it adds a point this far beyond it
    witness: float = 1e-5  # how far beyond a facet the neighbour is probed
    # DAQP's verdict "redundant" on a facet LDP is checked (a Farkas certificate, else an LP with
    # a margin) where other rows are within this of parallel to the tested one (1 - cos) and
    # none keeps the region within `lowdim` of it over the box: the LDP's set is then a slab
    # between nearly parallel rows, which makes DAQP's working set nearly singular, and it
    # called such facets redundant (unreduced tiltrotor M = 1: 95 facets lost, the regions
    # reaching up to 4.1e-5 beyond them).
    twin: float = 1e-6
    zero: float = 1e-10  # a row with |a| and |b| below this vanishes identically
    licq: float = 1e-6  # smallest singular value of M_A (unit rows) for LICQ
    # A row whose dual bound over the box and the certified facets stays this far below its
    # right-hand side is redundant without an LDP. It is far above DAQP's tolerances, so that the
    # LDP, whose margin and tolerances are 1e-9 and below, would have found the row redundant too.
    redundant: float = 1e-6
    lex: float = 1e-9  # a coefficient of the lexicographic perturbation below this is zero
    params: float = 1e-9  # largest parameter-constraint violation of a feasible sample
    checks: CheckTolerances = field(default_factory=CheckTolerances)
    start: CheckTolerances = _START  # the LDP that finds a start point off the box centre
    coverage: CoverageTolerances = field(default_factory=CoverageTolerances)
    adjacency: AdjacencyTolerances = field(default_factory=AdjacencyTolerances)
    ldp: LDPTolerances = field(default_factory=LDPTolerances)
    reduction: ReductionTolerances = field(default_factory=ReductionTolerances)
    reference: ReferenceTolerances = field(default_factory=ReferenceTolerances)
    tree: TreeTolerances = field(default_factory=TreeTolerances)
