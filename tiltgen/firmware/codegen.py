"""Plain C99 firmware for an explicit MPC partition, rendered from the Jinja templates in
``templates/``.

:func:`emit_c` writes what a firmware engineer takes: ``<prefix>.h`` (the API: sizes, the status
enum, the evaluate functions), ``<prefix>.c`` and ``<prefix>_data.c`` (the fast path, the active-set
search of :mod:`tiltgen.firmware.active_set` and/or the binary search tree of Tøndel, Johansen &
Bemporad 2003, and its static const tables), ``<prefix>_tables.h`` (the tables' layout, internal),
an example ``<prefix>_example.c``, a ``Makefile`` and a ``CMakeLists.txt``; on request also the
paper's Algorithm 1 (the sequential search) and its large tables, ``<prefix>_sequential.c`` and
``<prefix>_sequential_data.c``. The tree and the sequential search store the
:class:`~tiltgen.firmware.search_tree.CompactPartition` (distinct laws once, box rows dropped), the
active-set search the mp-QP and one bitmask per region. Every C construct lives in the templates,
Python only supplies numbers. Output is byte-identical for the same inputs and written atomically
(all files or none).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import tempfile
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import jinja2
import numpy as np

import tiltgen
from tiltgen.artifacts import hash_arrays
from tiltgen.errors import InputError
from tiltgen.explicit.mpqp import MPQP
from tiltgen.explicit.partition import Partition
from tiltgen.firmware.active_set import (
    DEPENDENCY_RTOL,
    OUTSIDE_EPS_FACTOR,
    ActiveSetTables,
    active_set_tables,
    distance_eps,
    distance_eps_growth,
    dual_rtol,
    multiplier_rtol,
)
from tiltgen.firmware.certify import Certificate
from tiltgen.firmware.precision import containment_eps, float_refusal
from tiltgen.firmware.search_tree import (
    CompactPartition,
    SearchTree,
    TreeTooLargeError,
    build_tree,
    compact_partition,
    default_nu,
)
from tiltgen.firmware.status import c_enum

__all__ = [
    "CodegenError",
    "EmitOptions",
    "EmitReport",
    "emit_c",
    "paper_table_bytes",
    "render_template",
]

TEMPLATES = resources.files("tiltgen.firmware") / "templates"
REALS = {"float": 4, "double": 8}
#: The point locations: the fast paths, in the order ``<prefix>_evaluate`` prefers them, then the
#: sequential search (opt-in files).
SEARCHES = ("bst", "activeset", "sequential")
_SEARCH_ALIASES = {"both": "bst,sequential"}
_FAST = {"bst": "tree", "activeset": "active_set"}
_SEARCH_NAMES = {"bst": "binary search tree", "activeset": "active-set search"}
# The math functions and the largest value of each type, as the templates call them.
_C_MATH = {
    "double": {"fabs": "fabs", "frexp": "frexp", "ldexp": "ldexp", "max": "DBL_MAX"},
    "float": {"fabs": "fabsf", "frexp": "frexpf", "ldexp": "ldexpf", "max": "FLT_MAX"},
}
_UINTS = ((0xFF, "uint8_t", 1), (0xFFFF, "uint16_t", 2), (0xFFFFFFFF, "uint32_t", 4))
# The macro each kind of index counts (its largest value), for the header's type checks.
_INDEX_COUNTS = {
    "law": "N_LAWS",
    "region": "N_REGIONS",
    "row": "N_ROWS",
    "hyperplane": "N_HYPERPLANES",
    "node": "N_NODES + {P}_N_LEAVES",
    "outer": "N_OUTER_ROWS",
    "check": "N_LEAF_CHECKS",
}
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_PER_LINE = 16  # integers per line in the tables
# The sums over the normals (S x, G z: the C's lane_sums) take four lanes at a time, eight where
# they can, in registers; the tables are padded with zero rows to a multiple of this. A
# Cortex-M, which has no vector unit for double, pays at most three zero multiply-adds per
# column.
VECTOR_LANES = 4


class CodegenError(InputError):
    """Bad input to :func:`emit_c`; the message is one line, fit for a command-line error."""


@dataclass(frozen=True)
class EmitOptions:
    """How :func:`emit_c` writes the firmware.

    ``real`` is the C type: ``"double"``, or ``"float"`` where the problem's conditioning allows
    it (:mod:`tiltgen.firmware.precision`; refused with the reason otherwise). ``search`` names the
    point locations, comma-separated: a fast path, ``activeset`` and/or ``bst`` (the first of the
    two present is ``<prefix>_evaluate``), and, opt-in in its own files, ``sequential``;
    ``"both"`` is ``bst,sequential``. ``prefix`` starts every C identifier and file name.
    ``tree_budget`` bounds the tree construction (``max_region_visits`` of
    :func:`~tiltgen.firmware.search_tree.build_tree`).
    """

    real: str = "double"
    search: str = "activeset"
    prefix: str = "empc"
    tree_budget: int | None = None


@dataclass(frozen=True)
class EmitReport:
    """What :func:`emit_c` wrote and how large it is.

    ``table_bytes`` counts every table emitted at its type, ``sequential_bytes`` those of
    ``<prefix>_sequential_data.c`` (0 without it); ``paper_bytes`` is the paper's layout for the
    same partition (:func:`paper_table_bytes`). Tree fields are None when no tree was emitted,
    ``active_set`` (the active-set search's tables) when no active-set search was.
    """

    files: tuple[Path, ...]
    prefix: str
    real: str
    search: str
    nu: int
    config_hash: str
    eps: float
    n_regions: int
    n_laws: int
    n_rows: int
    table_bytes: int
    paper_bytes: int
    tree_depth_max: int | None
    tree_depth_mean: float | None
    tree_leaves: int | None
    tree_build_seconds: float | None
    active_set: ActiveSetTables | None = None
    sequential_bytes: int = 0

    @property
    def active_set_max_steps(self) -> int | None:
        """The active-set search's step bound (None without one)."""
        return self.active_set.max_steps if self.active_set else None


@dataclass(frozen=True)
class _Problem:
    """What the firmware takes from the mp-QP besides its data (its
    :class:`~tiltgen.explicit.mpqp.FirmwareSpec`): the outputs ``nu``, the input bounds, the
    fallback gain and the configuration hash."""

    nu: int
    bounds: tuple[np.ndarray, np.ndarray] | None
    fallback_gain: np.ndarray | None
    config_hash: str


def paper_table_bytes(partition: Partition, nu: int) -> int:
    """Bytes of the paper's layout: per region a dense ``m_max x (nth+1)`` slice of
    ``[A_R b_R]`` (``m_max`` the most rows of any region) and ``nu x (nth+1)`` of ``[K c]``,
    in double."""
    nth = partition.theta_lb.shape[0]
    m_max = int(np.max(np.diff(partition.row_offsets)))
    return partition.n_regions * (m_max + nu) * (nth + 1) * 8


def parse_search(search: str) -> tuple[str, ...]:
    """The searches named by ``search`` (see :class:`EmitOptions`), in :data:`SEARCHES` order."""
    names = [s.strip() for s in _SEARCH_ALIASES.get(search, search).split(",") if s.strip()]
    unknown = sorted(set(names) - set(SEARCHES))
    if unknown or not names:
        raise CodegenError(
            f"search must be a comma-separated subset of {', '.join(SEARCHES)} (or 'both'), "
            f"got {search!r}"
        )
    if not set(names) & set(_FAST):
        raise CodegenError(
            "the sequential search is emitted beside a fast path: add activeset or bst"
        )
    return tuple(s for s in SEARCHES if s in names)


def emit_c(
    partition: Partition,
    mpqp: MPQP | None,
    out_dir: str | Path,
    options: EmitOptions = EmitOptions(),
    *,
    tree: SearchTree | None = None,
    certificate: Certificate | None = None,
) -> EmitReport:
    """Write the firmware of ``partition``, the explicit solution of ``mpqp``, into ``out_dir``
    (all files or none; see the module docstring and :class:`EmitOptions`).

    The active-set search needs ``mpqp``; ``None`` is enough for the tree alone. Its
    :class:`~tiltgen.explicit.mpqp.FirmwareSpec` gives the outputs (the first ``nu`` entries of
    ``z``), the bounds that clamp every u, the fallback gain (outside the partition u = K_f x,
    clamped, instead of the nearest region's law) and the configuration hash; without a spec
    every entry of ``z`` is an output, unclamped, with no fallback gain. ``tree`` reuses a tree
    built by
    :func:`~tiltgen.firmware.search_tree.build_tree` for the same partition and ``nu``. A
    ``certificate`` of the active-set search (:func:`~tiltgen.firmware.certify.certify`, saved
    for this mp-QP and partition) makes its certified maximum the header's
    ``<PREFIX>_CERTIFIED_MAX_STEPS`` and the search's loop bound. On bad input, a tree over
    ``options.tree_budget``, float on an ill-conditioned problem or a certificate that is not
    this firmware's, :class:`CodegenError` is raised and nothing is written.
    """
    searches = _checked_searches(partition, options)
    real, prefix = options.real, options.prefix
    problem = _problem(partition, mpqp)
    if "bst" in searches:
        tree = _tree(partition, problem.nu, tree, options.tree_budget)
        tables = tree.tables
    else:
        tree, tables = None, compact_partition(partition, problem.nu)
    qp = _active_set(partition, mpqp, problem.nu) if "activeset" in searches else None
    if certificate is not None:
        qp = _certified(qp, certificate, partition, mpqp, real)
    if real == "float":
        refusal = float_refusal(tables, searches, qp, mpqp.H if mpqp is not None else None)
        if refusal is not None:
            raise CodegenError(refusal)
    sequential = "sequential" in searches
    eps = containment_eps(tables, real)
    out = _Tables(real)
    context = {
        **_base_context(partition, tables, problem, out, eps),
        **(_tree_context(tree, out) if tree is not None else {}),
        **(_active_set_context(qp, out, certificate) if qp is not None else {}),
    }
    fast_bytes = out.nbytes
    if sequential:
        context.update(_sequential_context(tables, out, laws=tree is None))
    templates = _templates(prefix, sequential)
    context.update(_naming_context(options, searches, out, has_bst=tree is not None, qp=qp))
    context["sources"] = [n for n in templates if n.endswith(".c") and n != f"{prefix}_example.c"]
    written = _write_all(
        Path(out_dir), {n: render_template(t, context) for n, t in templates.items()}
    )
    return EmitReport(
        files=written,
        prefix=prefix,
        real=real,
        search=",".join(searches),
        nu=problem.nu,
        config_hash=problem.config_hash,
        eps=eps,
        n_regions=tables.n_regions,
        n_laws=tables.n_laws,
        n_rows=tables.rows.shape[0],
        table_bytes=out.nbytes,
        paper_bytes=paper_table_bytes(partition, problem.nu),
        tree_depth_max=tree.depth_max if tree else None,
        tree_depth_mean=tree.depth_mean if tree else None,
        tree_leaves=tree.n_leaves if tree else None,
        tree_build_seconds=tree.build_seconds if tree else None,
        active_set=qp,
        sequential_bytes=out.nbytes - fast_bytes,
    )


def _checked_searches(partition: Partition, options: EmitOptions) -> tuple[str, ...]:
    """The searches of ``options``, after refusing options and partitions no firmware is
    written for."""
    if options.real not in REALS:
        raise CodegenError(f"real must be one of {', '.join(REALS)}, got {options.real!r}")
    searches = parse_search(options.search)
    if not _IDENTIFIER.match(options.prefix):
        raise CodegenError(f"prefix must be a C identifier, got {options.prefix!r}")
    if partition.n_regions == 0:
        raise CodegenError("the partition has no regions")
    for name in ("K", "c", "A", "b", "theta_lb", "theta_ub"):
        if not np.all(np.isfinite(getattr(partition, name))):
            raise CodegenError(f"partition.{name} has NaN or infinite entries")
    return searches


def _templates(prefix: str, sequential: bool) -> dict[str, str]:
    """Output file name -> template, the sequential search's pair only when it is emitted."""
    names = {
        f"{prefix}.h": "empc.h.j2",
        f"{prefix}_tables.h": "empc_tables.h.j2",
        f"{prefix}.c": "empc.c.j2",
        f"{prefix}_data.c": "empc_data.c.j2",
    }
    if sequential:
        names[f"{prefix}_sequential.c"] = "empc_sequential.c.j2"
        names[f"{prefix}_sequential_data.c"] = "empc_sequential_data.c.j2"
    names[f"{prefix}_example.c"] = "empc_example.c.j2"
    names["Makefile"] = "Makefile.j2"
    names["CMakeLists.txt"] = "CMakeLists.txt.j2"
    return names


def _naming_context(
    options: EmitOptions,
    searches: tuple[str, ...],
    out: _Tables,
    *,
    has_bst: bool,
    qp: ActiveSetTables | None,
) -> dict[str, object]:
    """Identifiers, the real type's spelling and which searches the templates emit."""
    prefix, real = options.prefix, options.real
    fast = next(s for s in searches if s in _FAST)
    sequential = "sequential" in searches
    return dict(
        prefix=prefix,
        PREFIX=prefix.upper(),
        T=f"{prefix}_tables",
        S=f"{prefix}_sequential_tables",
        real=real,
        c=_C_MATH[real],
        zero=out.literal(0.0),
        one=out.literal(1.0),
        version=tiltgen.__version__,
        statuses=c_enum(prefix),
        fast=_FAST[fast],
        fast_name=_SEARCH_NAMES[fast],
        has_bst=has_bst,
        has_active_set=qp is not None,
        has_sequential=sequential,
        has_laws=has_bst or sequential,
        index_types=out.index_types(prefix.upper()),
    )


def _problem(partition: Partition, mpqp: MPQP | None) -> _Problem:
    """The firmware spec of ``mpqp`` (validated with it); without one, every entry of z is an
    output, with no bounds and no fallback gain, tagged by the mp-QP's hash."""
    spec = mpqp.firmware if mpqp is not None else None
    if spec is None:
        try:
            nu = default_nu(partition, None)
        except ValueError as exc:
            raise CodegenError(str(exc)) from None
        tag = partition.meta.get("mpqp_hash") or hash_arrays(partition.K, partition.c)
        return _Problem(nu, None, None, str(tag))
    return _Problem(spec.nu, (spec.u_lb, spec.u_ub), spec.fallback_gain, spec.tag)


def _tree(partition: Partition, nu: int, tree: SearchTree | None, budget: int | None) -> SearchTree:
    """``tree``, checked against the partition, or one built within ``budget``."""
    if tree is None:
        try:
            tree = build_tree(partition, nu=nu, max_region_visits=budget)
        except TreeTooLargeError as exc:
            raise CodegenError(
                f"no search tree within the budget ({exc}); use search='activeset'"
            ) from None
    if tree.tables.nu != nu or tree.tables.n_regions != partition.n_regions:
        raise CodegenError("the given tree was built for another partition or nu")
    return tree


def _active_set(partition: Partition, mpqp: MPQP | None, nu: int) -> ActiveSetTables:
    """The active-set search's tables, with the checks that ``mpqp`` belongs to ``partition``."""
    if mpqp is None:
        raise CodegenError(
            "the active-set search needs the mp-QP the partition solves (emit-c reads "
            "DIR/mpqp.npz, which tiltgen synth writes)"
        )
    expected = partition.meta.get("mpqp_hash")
    if expected is not None and expected != mpqp.content_hash():
        raise CodegenError("the mp-QP is not the one the partition was computed from (hash)")
    try:
        tables = active_set_tables(mpqp, partition, nu)
    except ValueError as exc:
        raise CodegenError(str(exc)) from None
    if tables.n_normals == 0:
        raise CodegenError("the active-set search needs a constraint on z; use --search bst")
    # act[] and as_S_cols hold uint8_t row and column numbers (the header checks it again).
    if tables.nc > 255 or tables.nth > 256:
        raise CodegenError(
            "the active-set search supports up to 255 rows and 256 parameters, got "
            f"{tables.nc} and {tables.nth}"
        )
    return tables


def _certified(
    qp: ActiveSetTables | None,
    certificate: Certificate,
    partition: Partition,
    mpqp: MPQP | None,
    real: str,
) -> ActiveSetTables:
    """The active-set tables with the certified maximum as their step bound, after refusing a
    certificate that is not this firmware's: stale, incomplete, of another type, or with cells
    where the search exceeds its own bound."""
    if qp is None or mpqp is None:
        raise CodegenError("a certificate is for the active-set search: add activeset to search")
    meta = certificate.meta
    if (meta.get("mpqp_hash"), meta.get("partition_hash")) != (
        mpqp.content_hash(),
        partition.content_hash(),
    ):
        raise CodegenError("the certificate is stale: it certifies another mp-QP or partition")
    if not certificate.complete:
        raise CodegenError(
            "the certificate is incomplete (its search stopped or met singular joins)"
        )
    if not meta.get("constant_roundoff", False) or meta.get("min_radius", 1.0) != 0.0:
        raise CodegenError(
            "the certificate is not the firmware's (made with constant_roundoff off or a "
            "min_radius): emit-c takes only a default one"
        )
    if meta.get("real") != real:
        raise CodegenError(f"the certificate is for {meta.get('real')}, not {real}")
    if certificate.max_steps > qp.max_steps:
        raise CodegenError(
            f"the certificate has cells of {certificate.max_steps} steps, beyond the search's "
            f"bound {qp.max_steps}"
        )
    return dataclasses.replace(qp, max_steps=certificate.max_steps)


@dataclass
class _Tables:
    """Formats the tables' numbers for the templates, counting their bytes and choosing the
    index types (the smallest unsigned type of each kind of index)."""

    real: str
    nbytes: int = 0
    types: dict[str, tuple[str, int]] = field(default_factory=dict)

    def literal(self, v: float) -> str:
        """``v`` as a C literal of the real type: the shortest decimal that reads back as the
        same double, or nine significant digits of the nearest float and an ``f``."""
        if self.real == "float":
            text = f"{float(np.float32(v)):.9g}"
            return (text if any(ch in text for ch in ".e") else text + ".0") + "f"
        text = repr(float(v))
        return text if any(ch in text for ch in ".e") else text + ".0"

    def reals(self, values: np.ndarray) -> list[str]:
        """One formatted line per row of a 2-D table (a 1-D one is a single line)."""
        values = _nonempty(np.atleast_2d(values))
        self.nbytes += REALS[self.real] * values.size
        return [", ".join(self.literal(v) for v in row) for row in values]

    def ints(self, kind: str, values: np.ndarray, bound: int) -> list[str]:
        """Lines of the integers ``values`` (at most ``bound``) as the index type of ``kind``,
        :data:`_PER_LINE` a line, each line ending in a comma."""
        values = self._index(kind, np.asarray(values, dtype=np.int64).ravel(), bound)
        return [
            ", ".join(str(int(v)) for v in values[i : i + _PER_LINE]) + ","
            for i in range(0, values.size, _PER_LINE)
        ]

    def int_rows(self, kind: str, values: np.ndarray, bound: int) -> list[str]:
        """One line per row of the 2-D integer table ``values``, as for :meth:`ints`."""
        values = self._index(kind, values, bound)
        return [", ".join(str(int(v)) for v in row) for row in values]

    def _index(self, kind: str, values: np.ndarray, bound: int) -> np.ndarray:
        """``values`` (one zero if empty), counted at the index type of ``kind``."""
        ctype, width, limit = _uint(bound)
        self.types[kind] = (ctype, limit)
        values = values if values.size else np.zeros((1, *values.shape[1:]), dtype=np.int64)
        self.nbytes += width * values.size
        return values

    def index_types(self, P: str) -> list[tuple[str, str, str, int]]:
        """``(kind, C type, the count it must hold, the type's largest value)`` per kind."""
        return [
            (kind, ctype, f"{P}_{_INDEX_COUNTS[kind].format(P=P)}", limit)
            for kind, (ctype, limit) in self.types.items()
        ]


def _base_context(
    partition: Partition, tables: CompactPartition, problem: _Problem, out: _Tables, eps: float
) -> dict[str, object]:
    """What every emission holds: sizes, box, bounds, fallback gain, tolerance, the example's
    states (the interior point deepest in its region, and one beyond the box)."""
    owner = np.repeat(np.arange(partition.n_regions), np.diff(partition.row_offsets))
    slack = partition.b - np.einsum("rj,rj->r", partition.A, partition.interior_points[owner])
    example = int(np.argmax(np.minimum.reduceat(slack, partition.row_offsets[:-1])))
    ctx: dict[str, object] = {
        "nx": tables.nth,
        "nu": tables.nu,
        "n_regions": tables.n_regions,
        "config_hash": problem.config_hash,
        "theta_lb": out.reals(tables.theta_lb)[0],
        "theta_ub": out.reals(tables.theta_ub)[0],
        "eps": out.literal(eps),
        "eps_doc": _eps_doc(out.real, eps),
        "has_u_bounds": problem.bounds is not None,
        "has_fallback": problem.fallback_gain is not None,
        "example_region": example,
        "example_inside": ", ".join(map(out.literal, partition.interior_points[example])),
        "example_beyond": ", ".join(map(out.literal, 2 * tables.theta_ub - tables.theta_lb)),
    }
    if problem.bounds is not None:
        ctx["u_lb"], ctx["u_ub"] = (out.reals(b)[0] for b in problem.bounds)
    if problem.fallback_gain is not None:
        ctx["fallback"] = out.reals(problem.fallback_gain.T)
    return ctx


def _laws_context(tables: CompactPartition, out: _Tables) -> dict[str, object]:
    """The distinct laws, in the data source of the first search that uses them."""
    return {"n_laws": tables.n_laws, "laws": [out.reals(law) for law in tables.laws]}


def _tree_context(tree: SearchTree, out: _Tables) -> dict[str, object]:
    """The search tree's tables; region rows, splits and checks are stored as ``[a | -b]``."""
    negate_last = np.append(np.ones(tree.tables.nth), -1.0)
    hyperplanes = tree.hyperplanes * negate_last
    children = _nonempty(tree.node_children.astype(np.int64))
    return {
        **_laws_context(tree.tables, out),
        "n_hyperplanes": hyperplanes.shape[0],
        "n_internal": tree.n_internal,
        "n_leaves": tree.n_leaves,
        "n_outer_rows": tree.outer_rows.shape[0],
        "n_leaf_checks": tree.leaf_checks.size,
        "depth_max": tree.depth_max,
        "hyperplanes": out.reals(hyperplanes),
        "node_hyperplane": out.ints("hyperplane", tree.node_hyperplane, hyperplanes.shape[0]),
        "node_hyperplane_len": max(1, tree.n_internal),
        "node_children": out.int_rows("node", children, tree.n_internal + tree.n_leaves),
        "leaf_law": out.ints("law", tree.leaf_law, tree.tables.n_laws),
        "outer_rows": out.reals(tree.outer_rows * negate_last),
        "leaf_check_offsets": out.ints("check", tree.leaf_check_offsets, tree.leaf_checks.size),
        "leaf_checks": out.ints("outer", tree.leaf_checks, tree.outer_rows.shape[0]),
        "leaf_checks_len": max(1, tree.leaf_checks.size),
    }


def _sequential_context(tables: CompactPartition, out: _Tables, laws: bool) -> dict[str, object]:
    """The sequential search's tables (and the laws, when no tree holds them)."""
    rows = tables.rows * np.append(np.ones(tables.nth), -1.0)
    return {
        **(_laws_context(tables, out) if laws else {}),
        "n_rows": rows.shape[0],
        "rows": out.reals(rows),
        "row_offsets": out.ints("row", tables.row_offsets, rows.shape[0]),
        "region_law": out.ints("law", tables.region_law, tables.n_laws),
    }


def _padded(rows: np.ndarray, lanes: int) -> np.ndarray:
    """``rows`` with zero columns appended up to ``lanes`` columns."""
    return np.hstack([rows, np.zeros((rows.shape[0], lanes - rows.shape[1]))])


def _active_set_context(
    qp: ActiveSetTables, out: _Tables, certificate: Certificate | None
) -> dict[str, object]:
    """The active-set search's tables: the mp-QP's data and the regions' masks, and the step
    bound (the certified maximum, given a certificate)."""
    as_eps = distance_eps(qp, out.real)
    s_cols = _columns(qp.S)
    param_cols = _columns(qp.param_S)
    lanes = -(-qp.n_normals // VECTOR_LANES) * VECTOR_LANES
    matrices = [  # (name, the C macro of the row length, rows)
        ("Ku", "NX", out.reals(qp.Ku)),
        ("Gt", "N_LANES", out.reals(_padded(qp.G.T, lanes))),
        ("St", "N_LANES", out.reals(_padded(qp.S[:, s_cols].T, lanes))),
        ("M", "NC", out.reals(qp.M)),
        ("Hi_G", "NZ", out.reals(qp.HiGt.T)),
    ]
    members = ["as_Ku", "as_Gt", "as_St", "as_S_cols", "as_w", "as_eps_growth", "as_M", "as_Hi_G"]
    ctx: dict[str, object] = {
        "nz": qp.nz,
        "nc": qp.nc,
        "n_normals": qp.n_normals,
        "n_lanes": lanes,
        "n_s_cols": s_cols.size,
        "n_param_rows": qp.param_w.size,
        "n_param_cols": param_cols.size,
        "n_words": qp.n_words,
        "max_steps": qp.max_steps,
        "steps_doc": "the certified maximum, CERTIFIED_MAX_STEPS"
        if certificate is not None
        else "a bound on the steps: 4 (NC + NZ)",
        "certified_steps": certificate.max_steps if certificate is not None else None,
        "certified_cells": certificate.n_cells if certificate is not None else None,
        "dep_rtol": out.literal(DEPENDENCY_RTOL[out.real]),
        "as_eps": out.literal(as_eps),
        "as_eps_doc": _as_eps_doc(out.real, as_eps),
        "as_lam_rtol": out.literal(multiplier_rtol(qp, out.real)),
        "as_dual_rtol": out.literal(dual_rtol(qp, out.real)),
        "as_w": out.reals(qp.w)[0],
        "as_eps_growth": out.reals(distance_eps_growth(qp, out.real))[0],
        "as_eps_outside_max": out.literal(OUTSIDE_EPS_FACTOR * as_eps),
        "as_S_cols": ", ".join(map(str, s_cols)),
        "as_masks": [", ".join(f"{int(v)}u" for v in row) for row in qp.masks],
        "as_mask_region": out.ints("region", qp.mask_region, qp.n_regions),
    }
    out.nbytes += 4 * qp.masks.size + s_cols.size
    if qp.param_w.size:
        matrices.append(("param_S", "N_PARAM_COLS", out.reals(qp.param_S[:, param_cols])))
        ctx["as_param_w"] = out.reals(qp.param_w)[0]
        ctx["as_param_cols"] = ", ".join(map(str, param_cols))
        out.nbytes += param_cols.size
        members += ["as_param_S", "as_param_w", "as_param_cols"]
    return {**ctx, "as_matrices": matrices, "as_members": [*members, "as_masks", "as_mask_region"]}


def _uint(max_value: int) -> tuple[str, int, int]:
    """The smallest fixed-width unsigned C type holding ``max_value``: its name, size and
    largest value."""
    for limit, ctype, size in _UINTS:
        if max_value <= limit:
            return ctype, size, limit
    raise CodegenError(f"index {max_value} does not fit in 32 bits")


def _columns(a: np.ndarray) -> np.ndarray:
    """The columns of ``a`` that are not zero, or column 0 if none is (C99 has no empty
    arrays; a zero column multiplies to 0)."""
    cols = np.flatnonzero(np.any(a != 0, axis=0))
    return cols if cols.size else np.zeros(1, dtype=np.int64)


def _nonempty(a: np.ndarray) -> np.ndarray:
    """``a``, or one zero row if it has none (C99 has no empty arrays)."""
    return a if a.shape[0] else np.zeros((1, *a.shape[1:]), dtype=a.dtype)


def _as_eps_doc(real: str, eps: float) -> str:
    unit = "2^-53" if real == "double" else "2^-24"
    return (
        f"2 (NZ + NX + 1) {unit} max_i ((|G_i| |Ku| + |S_i|) |x|_box + |w_i|) (unit rows),\n"
        " * rounded up to one digit and at least 1e-8: the round-off of a row's violation at z_u\n"
        f" * over the box, twice over (here {eps:g})."
    )


def _eps_doc(real: str, eps: float) -> str:
    if real == "double":
        return "Double: 1e-8, as in the paper."
    return (
        "Float: 4 (nth + 1) 2^-24 max_r(|A_r| |x|_box + |b_r|), rounded up to one digit: the "
        f"round-off of one row over the box, four times over (here {eps:g})."
    )


def render_template(name: str, context: dict[str, object]) -> str:
    """The template ``name`` (a path under ``templates/``) rendered with ``context``."""
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(TEMPLATES)),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        autoescape=False,
    )
    return env.get_template(name).render(**context)


def _write_all(out_dir: Path, texts: dict[str, str]) -> tuple[Path, ...]:
    """Write every file to a temporary beside its target (flushed to disk) and rename them only
    once all are complete: a failure while writing leaves the previous output, or none."""
    out_dir.mkdir(parents=True, exist_ok=True)
    temps: list[str] = []
    try:
        for name, text in texts.items():
            fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=f".{name}.", suffix=".tmp")
            temps.append(tmp)
            os.chmod(tmp, 0o644)  # mkstemp's 0600 would make the sources private
            with os.fdopen(fd, "wb") as fh:
                fh.write(text.encode("ascii"))
                fh.flush()
                os.fsync(fh.fileno())
        for tmp, name in zip(temps, texts, strict=True):
            os.replace(tmp, out_dir / name)
    except BaseException:
        for tmp in temps:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise
    return tuple(out_dir / name for name in texts)
