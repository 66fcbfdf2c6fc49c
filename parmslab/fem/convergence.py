"""Mesh convergence of the sheet: one voltage pattern on a sequence of meshes.

Two measures, because they converge differently (measured, docs/benchmarks.md, FEM):

* the **height range** (max - min z over all nodes: the issue's "maximum height"), an
  extreme of a free corner, which converges slowly (observed order about 0.9 at full
  amplitude on the 6 x 6 sheet);
* the **surface on the sampling grid** (what the dataset and the models use), which
  converges fast (its max error against the finest mesh falls about 9x on halving h).

:func:`observed_order` turns three meshes into an observed order and a Richardson limit.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..geometry import ArrayGeometry
from .sheet import solve_sheet

#: The default study: the default mesh (h = 1.5 mm, 1 element per half gap) and three finer ones,
#: the elements in the gaps refined with h (before 2026-12-24: ((1.5, 2), (1.0, 2), (0.75, 4), (0.5, 6))).
DEFAULT_LEVELS: tuple[tuple[float, int], ...] = ((1.5, 1), (1.0, 1), (0.75, 2), (0.5, 3))


def observed_order(h: Sequence[float], q: Sequence[float]) -> tuple[float, float]:
    """Observed order ``p`` and Richardson limit ``q_inf`` of ``q(h) = q_inf + C h^p`` from three meshes.

    ``h`` decreasing (any ratios); ``p`` solves
    ``(h0^p - h1^p) / (h1^p - h2^p) = (q0 - q1) / (q1 - q2)`` by bisection on (0.001, 8).
    Returns (nan, nan) when the differences are not monotone (no asymptotic range).

    Examples
    --------
    >>> p, q = observed_order((1.5, 0.75, 0.5), [10 + 2 * h ** 1.3 for h in (1.5, 0.75, 0.5)])
    >>> round(p, 6), round(q, 6)
    (1.3, 10.0)
    """
    h = [float(v) for v in h]
    q = [float(v) for v in q]
    if len(h) != 3 or len(q) != 3:
        raise ValueError(f"observed_order needs three element sizes and three values, got {len(h)} and {len(q)}")
    if not all(math.isfinite(v) for v in h + q) or not h[0] > h[1] > h[2] > 0:
        raise ValueError(f"h must be three finite, strictly decreasing sizes > 0 mm, got {h}")
    d1, d2 = q[0] - q[1], q[1] - q[2]
    if d2 == 0 or d1 / d2 <= 0:
        return float("nan"), float("nan")
    target = d1 / d2

    def ratio(p: float) -> float:
        return (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p)

    lo, hi = 1e-3, 8.0
    if not (ratio(lo) - target) * (ratio(hi) - target) < 0:
        return float("nan"), float("nan")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if (ratio(lo) - target) * (ratio(mid) - target) <= 0:
            hi = mid
        else:
            lo = mid
    p = 0.5 * (lo + hi)
    C = d2 / (h[1] ** p - h[2] ** p)
    return p, q[2] - C * h[2] ** p


@dataclass
class MeshStudy:
    """One pattern on a sequence of meshes (coarse to fine); the last is the reference.

    Attributes
    ----------
    h, gap_elements, nodes : per mesh: element size (mm), elements per half gap, node count (control points
        for the spline element).
    height_range : per mesh, mm (max - min z over the nodes).
    grid_max, grid_rms : per mesh, the (n, n) sampling-grid z against the finest mesh's, mm.
    seconds, iterations, branch : per mesh (wall time, Newton iterations, load path).
    order, limit : observed order and Richardson limit (mm) of the height range from the
        first mesh and the two that halve and third its size when present, else the last three.
    """

    h: tuple[float, ...]
    gap_elements: tuple[int, ...]
    nodes: tuple[int, ...]
    height_range: tuple[float, ...]
    grid_max: tuple[float, ...]
    grid_rms: tuple[float, ...]
    seconds: tuple[float, ...]
    iterations: tuple[int, ...]
    branch: tuple[str, ...]
    order: float
    limit: float

    def halving_change(self, h: float) -> float | None:
        """Relative change of the height range from ``h`` to ``h / 2`` (None if either is missing)."""
        i, j = self._index(h), self._index(h / 2)
        if i is None or j is None:
            return None
        return abs(self.height_range[i] - self.height_range[j]) / self.height_range[j]

    def _index(self, h: float) -> int | None:
        for k, v in enumerate(self.h):
            if abs(v - h) < 1e-9:
                return k
        return None

    def halving_size(self, change: float = 0.01) -> float:
        """Element size, mm, below which halving changes the height range by less than ``change``
        (from ``q(h) = limit + C h^order``; nan without an observed order)."""
        if not (math.isfinite(self.order) and math.isfinite(self.limit)):
            return float("nan")
        C = (self.height_range[0] - self.limit) / self.h[0] ** self.order
        if C == 0:
            return float("inf")
        return (change * abs(self.limit) / (abs(C) * (1 - 2.0 ** -self.order))) ** (1 / self.order)

    def table(self) -> str:
        """Markdown table, one row per mesh."""
        rows = ["| h [mm] | elements per half gap | nodes | height range [mm] | change on halving h | "
                "grid z against the finest: max abs [mm] | rms [mm] | time [s] | iterations | branch |",
                "|---|---|---|---|---|---|---|---|---|---|"]
        last = len(self.h) - 1
        for k in range(len(self.h)):
            ch = self.halving_change(self.h[k])
            err = "(reference) | " if k == last else f"{self.grid_max[k]:.3f} | {self.grid_rms[k]:.3f}"
            rows.append(f"| {self.h[k]:g} | {self.gap_elements[k]} | {self.nodes[k]} | {self.height_range[k]:.3f} | "
                        f"{'' if ch is None else f'{ch:.2%}'} | {err} | {self.seconds[k]:.1f} | "
                        f"{self.iterations[k]} | {self.branch[k]} |")
        return "\n".join(rows)


def mesh_convergence(V, geometry: ArrayGeometry = ArrayGeometry(), levels: Sequence[tuple[float, int]] = DEFAULT_LEVELS,
                     *, n: int = 20, solutions: dict | None = None, **solve_kwargs) -> MeshStudy:
    """Solve ``V`` on each mesh of ``levels`` (coarse to fine) and compare.

    Parameters
    ----------
    V : array_like
        Pixel voltages, V, shape ``geometry.shape``.
    geometry : ArrayGeometry
    levels : sequence of (h mm, gap elements)
        At least two meshes with strictly decreasing ``h`` (default :data:`DEFAULT_LEVELS`:
        the default mesh and three finer ones; about 2 min on 2 cores at full amplitude).
    n : int
        Sampling grid of the comparison (``geometry.sampling_grid(n)``).
    solutions : dict, optional
        ``{(h, gap elements): SheetSolution}`` already solved (reused, e.g. the default mesh's).
    **solve_kwargs
        Passed to :func:`solve_sheet` (``stability`` defaults to False here).

    Returns
    -------
    MeshStudy
    """
    lv = [(float(h), int(ge)) for h, ge in levels]
    if len(lv) < 2:
        raise ValueError(f"levels must hold at least two (h, gap_elements) meshes, got {len(lv)}")
    hs = [h for h, _ in lv]
    if not all(a > b for a, b in zip(hs[:-1], hs[1:])):
        raise ValueError(f"levels must go from coarse to fine (strictly decreasing h, mm), got h = {hs}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 2 <= n <= 200:
        raise ValueError(f"n must be an int in 2..200 grid points, got {n!r}")
    solve_kwargs.setdefault("stability", False)
    sols, secs = [], []
    for h, ge in lv:
        s = (solutions or {}).get((h, ge))
        t = time.perf_counter()
        if s is None:
            s = solve_sheet(V, geometry=geometry, h=h, gap_elements=ge, **solve_kwargs)
            secs.append(time.perf_counter() - t)
        else:
            secs.append(float(s.seconds))
        sols.append(s)
    zs = [s.grid(n)[..., 2] for s in sols]
    dz = [z - zs[-1] for z in zs]
    hr = [s.height_range() for s in sols]
    # the order from h0, h0/2, h0/3 when all present (the default study), else the last three
    idx = None
    for k, h in enumerate(hs):
        if abs(h - hs[0] / 2) < 1e-9:
            for j, h2 in enumerate(hs):
                if abs(h2 - hs[0] / 3) < 1e-9:
                    idx = (0, k, j)
    if idx is None and len(hs) >= 3:
        idx = (len(hs) - 3, len(hs) - 2, len(hs) - 1)
    p, lim = (observed_order([hs[i] for i in idx], [hr[i] for i in idx]) if idx else (float("nan"), float("nan")))
    return MeshStudy(h=tuple(hs), gap_elements=tuple(ge for _, ge in lv), nodes=tuple(s.mesh.n_nodes if s.state is None else len(s.state) for s in sols),
                     height_range=tuple(hr), grid_max=tuple(float(np.abs(d).max()) for d in dz),
                     grid_rms=tuple(float(np.sqrt(np.mean(d ** 2))) for d in dz), seconds=tuple(secs),
                     iterations=tuple(s.iterations for s in sols), branch=tuple(s.branch for s in sols),
                     order=p, limit=lim)
