"""Plain C99 firmware for an explicit MPC partition, rendered from the Jinja templates in
``templates/``.

:func:`emit_c` writes ``<prefix>.h`` (contract, dimensions, types), ``<prefix>.c`` (any of three
point locations: the binary search tree of Tøndel, Johansen & Bemporad 2003, the active-set search
of :mod:`tiltgen.firmware.active_set`, and the sequential search of the paper's Algorithm 1) and
``<prefix>_data.c`` (static const tables). The tree and the sequential search store the
:class:`~tiltgen.firmware.search_tree.CompactPartition` (distinct laws once, box rows dropped), the
active-set search the mp-QP and one bitmask per region. Every C construct lives in the templates,
Python only supplies numbers. Output is byte-identical for the same inputs and written atomically
(all files or none).
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from dataclasses import dataclass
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
    ActiveSetTables,
    active_set_tables,
    distance_eps,
    multiplier_rtol,
)
from tiltgen.firmware.precision import containment_eps, float_refusal
from tiltgen.firmware.search_tree import (
    CompactPartition,
    SearchTree,
    TreeTooLargeError,
    build_tree,
    compact_partition,
    default_nu,
)

__all__ = ["CodegenError", "EmitReport", "emit_c", "paper_table_bytes"]

TEMPLATES = resources.files("tiltgen.firmware") / "templates"
REALS = {"float": 4, "double": 8}
#: The point locations, in the order the fast path ``<prefix>_evaluate`` prefers them.
SEARCHES = ("bst", "activeset", "sequential")
_SEARCH_ALIASES = {"both": "bst,sequential"}
_FAST = {"bst": "tree", "activeset": "active_set", "sequential": "sequential"}
_SEARCH_NAMES = {
    "bst": "binary search tree",
    "activeset": "active-set search",
    "sequential": "sequential search",
}
_UINTS = ((0xFF, "uint8_t", 1), (0xFFFF, "uint16_t", 2), (0xFFFFFFFF, "uint32_t", 4))
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_PER_LINE = 16  # integers per line in the tables


class CodegenError(InputError):
    """Bad input to :func:`emit_c`; the message is one line, fit for a command-line error."""


@dataclass(frozen=True)
class EmitReport:
    """What :func:`emit_c` wrote and how large it is.

    ``table_bytes`` counts every table in ``<prefix>_data.c`` at its emitted type,
    ``sequential_bytes`` those a build with ``<PREFIX>_OMIT_SEQUENTIAL`` leaves out (0 if it
    cannot); ``paper_bytes`` is the paper's layout for the same partition
    (:func:`paper_table_bytes`).
    Tree fields are None when no tree was emitted, ``active_set`` (the active-set search's
    tables) when no active-set search was.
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


def paper_table_bytes(partition: Partition, nu: int) -> int:
    """Bytes of the paper's layout: per region a dense ``m_max x (nth+1)`` slice of
    ``[A_R b_R]`` (``m_max`` the most rows of any region) and ``nu x (nth+1)`` of ``[K c]``,
    in double."""
    nth = partition.theta_lb.shape[0]
    m_max = int(np.max(np.diff(partition.row_offsets)))
    return partition.n_regions * (m_max + nu) * (nth + 1) * 8


def parse_search(search: str) -> tuple[str, ...]:
    """The searches named by ``search``: a comma-separated subset of :data:`SEARCHES` (or
    ``"both"``, the tree and the sequential search), in :data:`SEARCHES` order."""
    names = [s.strip() for s in _SEARCH_ALIASES.get(search, search).split(",") if s.strip()]
    unknown = sorted(set(names) - set(SEARCHES))
    if unknown or not names:
        raise CodegenError(
            f"search must be a comma-separated subset of {', '.join(SEARCHES)} (or 'both'), "
            f"got {search!r}"
        )
    return tuple(s for s in SEARCHES if s in names)


def emit_c(
    partition: Partition,
    out_dir: str | Path,
    *,
    real: str = "double",
    prefix: str = "empc",
    search: str = "activeset",
    mpqp: MPQP | None = None,
    nu: int | None = None,
    u_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    config_hash: str | None = None,
    tree: SearchTree | None = None,
    fallback_gain: np.ndarray | None = None,
    tree_budget: int | None = None,
) -> EmitReport:
    """Write ``<prefix>.h``, ``<prefix>.c`` and ``<prefix>_data.c`` for ``partition`` into
    ``out_dir`` (all three or none).

    ``search`` (see :func:`parse_search`) picks the point locations emitted; the first of
    ``bst``, ``activeset``, ``sequential`` present is the fast path ``<prefix>_evaluate``. The
    active-set search needs ``mpqp``, the problem ``partition`` solves. ``nu`` outputs are the
    first entries of ``z`` (default :func:`~tiltgen.firmware.search_tree.default_nu`). ``u_bounds``
    (lower, upper; default ``meta["u_tilde_min"/"u_tilde_max"]`` if present) clamp the fallback
    law returned outside the partition. ``tree`` reuses a tree built by
    :func:`~tiltgen.firmware.search_tree.build_tree` for the same partition and ``nu``.
    ``fallback_gain`` (nu x nth), if given, replaces the nearest region's law outside the
    partition: u = fallback_gain x, clamped to the bounds (e.g. the MPC's terminal gain, which
    stabilises where the QP has no solution). ``tree_budget`` bounds the tree construction
    (``max_region_visits`` of :func:`~tiltgen.firmware.search_tree.build_tree`); past it, or on
    bad input, :class:`CodegenError` is raised and nothing is written.
    """
    if real not in REALS:
        raise CodegenError(f"real must be one of {', '.join(REALS)}, got {real!r}")
    searches = parse_search(search)
    if not _IDENTIFIER.match(prefix):
        raise CodegenError(f"prefix must be a C identifier, got {prefix!r}")
    if partition.n_regions == 0:
        raise CodegenError("the partition has no regions")
    for name in ("K", "c", "A", "b", "theta_lb", "theta_ub"):
        if not np.all(np.isfinite(getattr(partition, name))):
            raise CodegenError(f"partition.{name} has NaN or infinite entries")
    try:
        nu = default_nu(partition, nu)
    except ValueError as exc:
        raise CodegenError(str(exc)) from None
    bounds = _u_bounds(partition, nu, u_bounds)
    if fallback_gain is not None:
        fallback_gain = np.asarray(fallback_gain, dtype=np.float64)
        if fallback_gain.shape != (nu, partition.theta_lb.size):
            raise CodegenError(
                f"fallback gain must be {nu} x {partition.theta_lb.size}, got {fallback_gain.shape}"
            )
        if not np.all(np.isfinite(fallback_gain)):
            raise CodegenError("fallback gain has NaN or infinite entries")
        if bounds is None:
            raise CodegenError("a fallback gain needs the input bounds that clamp it")
    has_bst = "bst" in searches
    if has_bst:
        if tree is None:
            try:
                tree = build_tree(partition, nu=nu, max_region_visits=tree_budget)
            except TreeTooLargeError as exc:
                raise CodegenError(
                    f"no search tree within the budget ({exc}); use search='activeset'"
                ) from None
        if tree.tables.nu != nu or tree.tables.n_regions != partition.n_regions:
            raise CodegenError("the given tree was built for another partition or nu")
        tables = tree.tables
    else:
        tree, tables = None, compact_partition(partition, nu)
    qp = _active_set(partition, mpqp, nu) if "activeset" in searches else None
    if real == "float":
        refusal = float_refusal(tables, searches, qp, mpqp.H if mpqp is not None else None)
        if refusal is not None:
            raise CodegenError(refusal)
    if config_hash is None:
        config_hash = str(
            partition.meta.get("config_hash")
            or partition.meta.get("mpqp_hash")
            or hash_arrays(partition.K, partition.c, partition.A, partition.b)
        )
    eps = containment_eps(tables, real)
    context, table_bytes = _context(tables, tree, "sequential" in searches, qp, bounds, real, eps)
    context.update(
        prefix=prefix,
        PREFIX=prefix.upper(),
        real=real,
        version=tiltgen.__version__,
        config_hash=config_hash,
        fast=_FAST[searches[0]],
        fast_doc=f"the {_SEARCH_NAMES[searches[0]]}.",
        has_bst=has_bst,
        has_sequential="sequential" in searches,
        has_active_set=qp is not None,
        has_laws=has_bst or "sequential" in searches,
        # With a faster search present, a firmware build may leave the sequential one out.
        seq_guard="sequential" in searches and searches[0] != "sequential",
        laws_guard=not has_bst and searches[0] != "sequential",
        fast_name=_SEARCH_NAMES[searches[0]],
        seq_bytes=_sequential_bytes(tables, real, has_laws=not has_bst),
        has_u_bounds=bounds is not None,
        has_fallback=fallback_gain is not None,
    )
    if fallback_gain is not None:
        num = _float_literal if real == "float" else _double_literal
        context["fallback"] = [", ".join(num(v) for v in row) for row in fallback_gain.T]
        table_bytes += REALS[real] * fallback_gain.size
    texts = {
        f"{prefix}.h": _render("empc.h.j2", context),
        f"{prefix}.c": _render("empc.c.j2", context),
        f"{prefix}_data.c": _render("empc_data.c.j2", context),
    }
    files = _write_all(Path(out_dir), texts)
    return EmitReport(
        files=files,
        prefix=prefix,
        real=real,
        search=",".join(searches),
        nu=nu,
        config_hash=config_hash,
        eps=eps,
        n_regions=tables.n_regions,
        n_laws=tables.n_laws,
        n_rows=tables.rows.shape[0],
        table_bytes=table_bytes,
        paper_bytes=paper_table_bytes(partition, nu),
        tree_depth_max=tree.depth_max if tree else None,
        tree_depth_mean=tree.depth_mean if tree else None,
        tree_leaves=tree.n_leaves if tree else None,
        tree_build_seconds=tree.build_seconds if tree else None,
        active_set=qp,
        sequential_bytes=context["seq_bytes"] if context["seq_guard"] else 0,
    )


def _sequential_bytes(tables: CompactPartition, real: str, has_laws: bool) -> int:
    """Bytes of the sequential search's own tables (rows, offsets, region laws, and the laws
    when nothing else uses them), as :func:`_context` counts them."""
    nbytes = REALS[real] * tables.rows.size
    nbytes += _uint(tables.rows.shape[0])[1] * (tables.n_regions + 1)
    nbytes += _uint(tables.n_laws)[1] * tables.n_regions
    return nbytes + (REALS[real] * tables.laws.size if has_laws else 0)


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
    # act[] and as_S_cols hold uint8_t row and column numbers.
    if tables.nc > 255 or tables.nth > 256:
        raise CodegenError(
            "the active-set search supports up to 255 rows and 256 parameters, got "
            f"{tables.nc} and {tables.nth}"
        )
    return tables


def _u_bounds(
    partition: Partition, nu: int, u_bounds: tuple[np.ndarray, np.ndarray] | None
) -> tuple[np.ndarray, np.ndarray] | None:
    if u_bounds is None:
        if "u_tilde_min" not in partition.meta or "u_tilde_max" not in partition.meta:
            return None
        u_bounds = (partition.meta["u_tilde_min"], partition.meta["u_tilde_max"])
    lo, hi = (np.asarray(v, dtype=np.float64).reshape(-1) for v in u_bounds)
    if lo.shape != (nu,) or hi.shape != (nu,):
        raise CodegenError(f"u bounds must have {nu} entries each, got {lo.size} and {hi.size}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
        raise CodegenError("u bounds must be finite with lower <= upper")
    return lo, hi


def _uint(max_value: int) -> tuple[str, int]:
    """The smallest fixed-width unsigned C type holding ``max_value`` and its size."""
    for limit, ctype, size in _UINTS:
        if max_value <= limit:
            return ctype, size
    raise CodegenError(f"index {max_value} does not fit in 32 bits")


def _context(
    tables: CompactPartition,
    tree: SearchTree | None,
    sequential: bool,
    qp: ActiveSetTables | None,
    bounds: tuple[np.ndarray, np.ndarray] | None,
    real: str,
    eps: float,
) -> tuple[dict[str, object], int]:
    """Template variables (numbers already formatted) and the bytes of all tables emitted."""
    num = _float_literal if real == "float" else _double_literal
    nbytes = 0
    types: dict[str, str] = {}

    def reals(values: np.ndarray) -> list[str]:
        """One formatted line per row of a 2-D table (a 1-D one is a single line)."""
        nonlocal nbytes
        values = _nonempty(np.atleast_2d(values))
        nbytes += REALS[real] * values.size
        return [", ".join(num(v) for v in row) for row in values]

    def ints(kind: str, values: np.ndarray, bound: int) -> list[str]:
        nonlocal nbytes
        ctype, width = _uint(bound)
        types[kind] = ctype
        values = np.asarray(values, dtype=np.int64).ravel()
        nbytes += width * max(1, values.size)
        return _int_lines(values)

    # Region rows, splits and checks are stored as [a | -b]: one affine helper serves all.
    negate_last = np.append(np.ones(tables.nth), -1.0)
    ctx: dict[str, object] = {
        "nx": tables.nth,
        "nu": tables.nu,
        "n_regions": tables.n_regions,
        "n_laws": tables.n_laws,
        "types": types,
        "theta_lb": reals(tables.theta_lb)[0],
        "theta_ub": reals(tables.theta_ub)[0],
        "eps": num(eps),
        "eps_doc": _eps_doc(real, eps),
    }
    if sequential or tree is not None:
        ctx["laws"] = [reals(law) for law in tables.laws]
    if bounds is not None:
        ctx["u_lb"], ctx["u_ub"] = reals(bounds[0])[0], reals(bounds[1])[0]
    if sequential:
        rows = tables.rows * negate_last
        ctx.update(
            n_rows=rows.shape[0],
            rows=reals(rows),
            row_offsets=ints("row", tables.row_offsets, rows.shape[0]),
            region_law=ints("law", tables.region_law, tables.n_laws),
        )
    if tree is not None:
        hyperplanes = tree.hyperplanes * negate_last
        children = _nonempty(tree.node_children.astype(np.int64))
        n_nodes = tree.n_internal + tree.n_leaves
        types["node"], width = _uint(n_nodes)
        nbytes += width * children.size
        ctx.update(
            n_hyperplanes=hyperplanes.shape[0],
            n_internal=tree.n_internal,
            n_leaves=tree.n_leaves,
            n_outer_rows=tree.outer_rows.shape[0],
            n_leaf_checks=tree.leaf_checks.size,
            depth_max=tree.depth_max,
            hyperplanes=reals(hyperplanes),
            node_hyperplane=ints("hyperplane", tree.node_hyperplane, hyperplanes.shape[0]),
            node_hyperplane_len=max(1, tree.n_internal),
            node_children=[", ".join(str(v) for v in pair) for pair in children],
            leaf_law=ints("law", tree.leaf_law, tables.n_laws),
            outer_rows=reals(tree.outer_rows * negate_last),
            leaf_check_offsets=ints("check", tree.leaf_check_offsets, tree.leaf_checks.size),
            leaf_checks=ints("outer", tree.leaf_checks, tree.outer_rows.shape[0]),
            leaf_checks_len=max(1, tree.leaf_checks.size),
        )
    if qp is not None:
        as_eps = distance_eps(qp, real)
        s_cols = _columns(qp.S)
        param_cols = _columns(qp.param_S)
        ctx.update(
            nz=qp.nz,
            nc=qp.nc,
            n_normals=qp.n_normals,
            n_s_cols=s_cols.size,
            n_param_rows=qp.param_w.size,
            n_param_cols=param_cols.size,
            n_words=qp.n_words,
            max_steps=qp.max_steps,
            steps_doc="a bound on the steps: 4 (NC + NZ)",
            dep_rtol=num(DEPENDENCY_RTOL[real]),
            as_eps=num(as_eps),
            as_eps_doc=_as_eps_doc(real, as_eps),
            as_lam_rtol=num(multiplier_rtol(qp, real)),
            as_matrices=[  # (name, the C macro of the row length, rows)
                ("Kut", "NZ", reals(qp.Ku.T)),
                ("Gt", "N_NORMALS", reals(qp.G.T)),
                ("St", "N_NORMALS", reals(qp.S[:, s_cols].T)),
                ("M", "NC", reals(qp.M)),
                ("Hi_G", "NZ", reals(qp.HiGt.T)),
            ],
            as_w=reals(qp.w)[0],
            as_S_cols=", ".join(map(str, s_cols)),
            as_masks=[", ".join(f"{int(v)}u" for v in row) for row in qp.masks],
            as_mask_region=ints("region", qp.mask_region, qp.n_regions),
        )
        nbytes += 4 * qp.masks.size + s_cols.size
        if qp.param_w.size:
            ctx["as_matrices"].append(("param_S", "N_PARAM_COLS", reals(qp.param_S[:, param_cols])))
            ctx["as_param_w"] = reals(qp.param_w)[0]
            ctx["as_param_cols"] = ", ".join(map(str, param_cols))
            nbytes += param_cols.size
    types.setdefault("law", _uint(tables.n_laws)[0])
    return ctx, nbytes


def _columns(a: np.ndarray) -> np.ndarray:
    """The columns of ``a`` that are not zero, or column 0 if none is (C99 has no empty
    arrays; a zero column multiplies to 0)."""
    cols = np.flatnonzero(np.any(a != 0, axis=0))
    return cols if cols.size else np.zeros(1, dtype=np.int64)


def _nonempty(a: np.ndarray) -> np.ndarray:
    """``a``, or one zero row if it has none (C99 has no empty arrays)."""
    return a if a.shape[0] else np.zeros((1, *a.shape[1:]), dtype=a.dtype)


def _int_lines(values: np.ndarray) -> list[str]:
    values = values if values.size else np.zeros(1, dtype=np.int64)
    return [
        ", ".join(str(int(v)) for v in values[i : i + _PER_LINE]) + ","
        for i in range(0, values.size, _PER_LINE)
    ]


def _double_literal(v: float) -> str:
    """Shortest decimal that reads back as the same double (Python's repr)."""
    text = repr(float(v))
    return text if any(ch in text for ch in ".e") else text + ".0"


def _float_literal(v: float) -> str:
    """Nine significant digits of the nearest float (enough to read back exactly), 'f'."""
    text = f"{float(np.float32(v)):.9g}"
    return (text if any(ch in text for ch in ".e") else text + ".0") + "f"


def _as_eps_doc(real: str, eps: float) -> str:
    unit = "2^-53" if real == "double" else "2^-24"
    return (
        f"8 (NX + 1) {unit} max_i ((|G_i| |Ku| + |S_i|) |x|_box + |w_i|) (unit rows), rounded up "
        f"to one digit and at least 1e-8: the round-off of a row's violation at z_u over the box, "
        f"eight times over (here {eps:g})."
    )


def _eps_doc(real: str, eps: float) -> str:
    if real == "double":
        return "Double: 1e-8, as in the paper."
    return (
        "Float: 4 (nth + 1) 2^-24 max_r(|A_r| |x|_box + |b_r|), rounded up to one digit: the "
        f"round-off of one row over the box, four times over (here {eps:g})."
    )


def _render(name: str, context: dict[str, object]) -> str:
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
