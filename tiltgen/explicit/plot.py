"""A 2-D slice of a partition, as explicit-MPC users know them from MPT3 and PPOPT: the regions
cut by the plane through a point along two coordinates, coloured by active set, the parameter box
drawn, and trajectories projected on top, so that one sees where they leave the stored partition.

The slice of region ``{A theta <= b}`` through ``point`` along axes ``(i, j)`` is the polygon
``{y : A[:, (i, j)] y <= b - A point_rest}``; it is computed exactly by clipping the box's
rectangle with each row (Sutherland-Hodgman), no sampling.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np

from tiltgen.explicit.partition import Partition

_COLORS = 20  # matplotlib's tab20 palette


def slice_polygons(
    partition: Partition, axes: tuple[int, int], point: np.ndarray
) -> list[tuple[int, np.ndarray]]:
    """``(region, vertices (k, 2))`` for every region whose slice through ``point`` along
    ``axes`` has an area (the other coordinates of ``point`` are held)."""
    i, j = axes
    rest = np.array(point, dtype=np.float64)
    rest[[i, j]] = 0.0
    lo, hi = partition.theta_lb[[i, j]], partition.theta_ub[[i, j]]
    square = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    rhs = partition.b - partition.A @ rest
    out = []
    for r in range(partition.n_regions):
        polygon = square
        for row in range(partition.row_offsets[r], partition.row_offsets[r + 1]):
            polygon = _clip(polygon, partition.A[row, [i, j]], rhs[row])
            if len(polygon) < 3:
                break
        if len(polygon) >= 3 and _area(polygon) > 1e-12 * _area(square):
            out.append((r, polygon))
    return out


def _clip(polygon: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    """The part of the convex ``polygon`` (vertices in order) where ``a y <= b``."""
    values = polygon @ a - b
    kept = []
    n = len(polygon)
    for k in range(n):
        p, q, vp, vq = polygon[k], polygon[(k + 1) % n], values[k], values[(k + 1) % n]
        if vp <= 0.0:
            kept.append(p)
        if (vp < 0.0 < vq) or (vq < 0.0 < vp):
            kept.append(p + (q - p) * (vp / (vp - vq)))
    return np.array(kept).reshape(-1, 2)


def _area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def slice_figure(
    partition: Partition,
    axes: tuple[int, int],
    point: np.ndarray | None = None,
    names: Sequence[str] | None = None,
    overlays: Sequence[tuple[str, np.ndarray]] = (),
    title: str = "",
):
    """The figure (``matplotlib.figure.Figure``, not registered with pyplot) of the slice
    through ``point`` (default the origin) along ``axes``, with ``overlays`` (label, points
    (n, nth)) projected onto the plane."""
    import matplotlib
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure

    nth = partition.theta_lb.size
    point = np.zeros(nth) if point is None else np.asarray(point, dtype=np.float64)
    names = list(names) if names is not None else [f"theta[{k}]" for k in range(nth)]
    polygons = slice_polygons(partition, axes, point)
    fig = Figure(figsize=(7.0, 6.0))
    ax = fig.add_subplot()
    palette = matplotlib.colormaps["tab20"]
    colors = [palette(_active_set_color(partition.active_set(r))) for r, _ in polygons]
    ax.add_collection(
        PolyCollection(
            [p for _, p in polygons], facecolors=colors, edgecolors="0.3", linewidths=0.3
        )
    )
    i, j = axes
    lo, hi = partition.theta_lb[[i, j]], partition.theta_ub[[i, j]]
    ax.add_patch(_rectangle(lo, hi))
    for label, states in overlays:
        states = np.atleast_2d(states)
        ax.plot(states[:, i], states[:, j], linewidth=0.8, label=label)
    span = hi - lo
    extent = [lo - 0.05 * span, hi + 0.05 * span]
    for states in (s for _, s in overlays):
        states = np.atleast_2d(states)
        extent[0] = np.minimum(extent[0], states[:, [i, j]].min(axis=0))
        extent[1] = np.maximum(extent[1], states[:, [i, j]].max(axis=0))
    ax.set_xlim(extent[0][0], extent[1][0])
    ax.set_ylim(extent[0][1], extent[1][1])
    ax.set_xlabel(names[i])
    ax.set_ylabel(names[j])
    others = [f"{names[k]} = {point[k]:g}" for k in range(nth) if k not in axes and point[k]]
    where = ", ".join(others) if others else "the other coordinates at 0"
    ax.set_title(
        (title + "\n" if title else "")
        + f"{len(polygons)} of {partition.n_regions} regions meet the slice ({where}); "
        "dashed: the parameter box",
        fontsize=8,
    )
    if overlays:
        ax.legend(fontsize=7, loc="upper right")
    return fig


def _active_set_color(active: tuple[int, ...]) -> int:
    """A palette index fixed by the active set (the same set, the same colour in every slice)."""
    return zlib.crc32(repr(active).encode()) % _COLORS


def _rectangle(lo: np.ndarray, hi: np.ndarray):
    from matplotlib.patches import Rectangle

    return Rectangle(
        tuple(lo), *(hi - lo), fill=False, linestyle="--", linewidth=1.2, edgecolor="black"
    )
