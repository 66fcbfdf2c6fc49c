"""Target surfaces for inverse control: height functions on the sheet, STL files, grids.

A target is a height function ``z = f(x, y)`` over the sheet (mm, origin at the sheet
centre, x along the data lines). The sheet is pinned at its centre, so every target
is expressed **relative to the pin: z = 0 at the centre**; the functions below are
normalised that way. The paper designed its targets in Maya and exported STL; ours
are made by this module:

* static: :func:`dome`, :func:`saddle`, :func:`ridge`, :func:`wave`, the letters
  :func:`letter` ``"P"`` and ``"U"`` (the paper's Fig. S11 acronym);
* two six-step dynamic sequences, :func:`sequence` 1 (dome grows, turns into a saddle,
  the saddle turns, a ridge forms and turns) and 2 (a travelling wave), the analogues
  of the paper's Fig. 5 series (their exact shapes are not given: our choice);
* amplitudes of 3-8 mm, inside the 15-20 mm height range the sheet reaches at +/- 1 V.

``python -m parmslab.targets`` writes them all as STL (triangulated height fields over
the whole 66 mm sample, 1.5 mm spacing) to ``data/targets/``; :func:`sample` turns a
target (function, STL path or point set) into the (n, n) grid of
``geometry.sampling_grid(n)`` used by the inverse models.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from .align import LinearInterpolator, read_cloud, read_mesh, write_mesh
from .checks import cli, real
from .geometry import ArrayGeometry

Array = NDArray[np.float64]
HeightFunction = Callable[[Array, Array], Array]

__all__ = ["Target", "dome", "saddle", "ridge", "wave", "letter", "strokes", "random_target", "sequence",
           "static_targets", "all_targets", "sample", "write_stl", "read_stl", "write_all", "load_all", "main"]


def _pos(name: str, v: Any, allow_zero: bool = False, signed: bool = False) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number (mm), got {v!r}") from None
    if not math.isfinite(x) or (not signed and (x < 0 or (x == 0 and not allow_zero))):
        rng = "finite" if signed else (">= 0" if allow_zero else "> 0")
        raise ValueError(f"{name} must be {rng} mm, got {v!r}")
    return x


@dataclass(frozen=True)
class Target:
    """A target surface: a height function on the sheet, zero at the pin.

    Parameters
    ----------
    name : str
        File stem, e.g. ``"dome"`` or ``"sequence1_step3"``.
    func : callable
        ``z = func(x, y)``, mm, on arrays of x and y (mm).
    description : str
        One line for humans.

    Examples
    --------
    >>> t = dome(height=8.0)
    >>> z = t.grid(n=20)
    >>> z.shape, round(float(t(np.array(0.0), np.array(0.0))), 9)
    ((20, 20), 0.0)
    """

    name: str
    func: HeightFunction = field(repr=False)
    description: str = ""

    def __call__(self, x: Array, y: Array) -> Array:
        """Height at (x, y), mm, relative to the pin."""
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        z0 = float(np.asarray(self.func(np.zeros(1), np.zeros(1))).ravel()[0])
        return np.asarray(self.func(x, y), dtype=float) - z0

    def grid(self, geometry: ArrayGeometry | int | None = None, n: int = 20) -> Array:
        """(n, n) heights on ``geometry.sampling_grid(n)``, mm.

        ``grid(20)`` (an int first, as ``SheetSolution.grid(n)``) is the n of the default geometry.
        """
        if isinstance(geometry, (int, np.integer)) and not isinstance(geometry, bool):
            geometry, n = None, int(geometry)
        elif geometry is not None and not isinstance(geometry, ArrayGeometry):
            raise TypeError(f"geometry must be an ArrayGeometry (or the grid size n as an int), "
                            f"got {type(geometry).__name__}")
        return sample(self, geometry, n)


# =============================================================================
# shapes
# =============================================================================
def dome(height: float = 8.0, geometry: ArrayGeometry | None = None) -> Target:
    """Paraboloid cap, centre up: the active area's corners ``height`` mm below the pin.

    Parameters
    ----------
    height : float
        Drop from the pin to the active-area corners, mm (negative: a bowl).
    """
    h = _pos("height", height, signed=True)
    ax, ay = (a / 2 for a in (geometry or ArrayGeometry()).active_size)
    rd2 = ax * ax + ay * ay              # the corners' squared distance (a rectangle too)
    return Target("dome", lambda x, y: -h * (x * x + y * y) / rd2, f"paraboloid dome, {h:g} mm to the corners")


def saddle(height: float = 6.0, angle: float = 0.0, geometry: ArrayGeometry | None = None) -> Target:
    """Saddle ``h (u^2 - v^2) / a^2`` (u, v: axes turned by ``angle`` degrees).

    Parameters
    ----------
    height : float
        Largest rise (and fall) over the active area, mm.
    angle : float
        Rotation of the saddle's axes, degrees.
    """
    h = _pos("height", height, signed=True)
    angle = real("angle", angle, "degrees")
    ax, ay = (a / 2 for a in (geometry or ArrayGeometry()).active_size)
    c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
    tx, ty = np.linspace(-ax, ax, 201), np.linspace(-ay, ay, 201)   # |u^2 - v^2| peaks on the boundary
    bx = np.r_[tx, tx, np.full_like(ty, -ax), np.full_like(ty, ax)]
    by = np.r_[np.full_like(tx, -ay), np.full_like(tx, ay), ty, ty]
    peak = float(np.max(np.abs((c * bx + s * by) ** 2 - (-s * bx + c * by) ** 2)))

    def f(x, y):
        u, v = c * x + s * y, -s * x + c * y
        return h * (u * u - v * v) / peak
    return Target("saddle", f, f"saddle, +/-{h:g} mm at most on the active area, axes at {angle:g} deg")


def ridge(height: float = 6.0, width: float = 9.0, angle: float = 0.0, offset: float = 0.0) -> Target:
    """A Gaussian ridge along a line at ``angle`` degrees from x, ``offset`` mm from the pin.

    Parameters
    ----------
    height : float
        Ridge height above the surrounding valley, mm.
    width : float
        Gaussian width (standard deviation) across the ridge, mm (> 0).
    angle : float
        Direction of the ridge line, degrees from the x axis.
    offset : float
        Distance of the ridge line from the pin, mm.
    """
    h = _pos("height", height, signed=True)
    w = _pos("width", width)
    off = _pos("offset", offset, signed=True)
    angle = real("angle", angle, "degrees")
    c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))

    def f(x, y):
        d = -s * x + c * y - off
        return h * np.exp(-0.5 * (d / w) ** 2)
    return Target("ridge", f, f"ridge {h:g} mm high, width {w:g} mm, at {angle:g} deg")


def wave(amplitude: float = 3.0, wavelength: float = 36.0, angle: float = 0.0, phase: float = 0.0) -> Target:
    """Plane wave ``a cos(2 pi s / wavelength + phase)``, s along ``angle`` degrees.

    Parameters
    ----------
    amplitude : float
        Wave amplitude, mm.
    wavelength : float
        Wavelength, mm (> 0).
    angle : float
        Direction of propagation, degrees from x.
    phase : float
        Phase, degrees (a travelling wave steps it).
    """
    a = _pos("amplitude", amplitude, signed=True)
    lam = _pos("wavelength", wavelength)
    angle, phase = real("angle", angle, "degrees"), real("phase", phase, "degrees")
    c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
    ph = math.radians(phase)
    return Target("wave", lambda x, y: a * np.cos(2 * np.pi * (c * x + s * y) / lam + ph),
                  f"wave, amplitude {a:g} mm, wavelength {lam:g} mm, phase {phase:g} deg")


def _polyline(points: Sequence[tuple[float, float]], step: float = 0.25) -> Array:
    pts = np.asarray(points, float)
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * np.linspace(0, 1, k + 1)[1:, None])
    return np.vstack(out)


def _arc(cx: float, cy: float, r: float, a0: float, a1: float, k: int = 60) -> list[tuple[float, float]]:
    t = np.radians(np.linspace(a0, a1, k))
    return list(zip(cx + r * np.cos(t), cy + r * np.sin(t)))


def _skeleton(ch: str, size: float) -> Array:
    s = size / 40.0        # strokes drawn on a 40 mm letter, scaled
    if ch == "P":
        strokes = [[(-10, -20), (-10, 20)],
                   [(-10, 20), (2, 20)] + _arc(2, 10, 10, 90, -90) + [(-10, 0)]]
    elif ch == "U":
        strokes = [[(-12, 20), (-12, -6)] + _arc(0, -6, 12, 180, 360) + [(12, 20)]]
    else:
        raise ValueError(f"letter must be 'P' or 'U', got {ch!r}")
    return np.vstack([_polyline(st) for st in strokes]) * s


def letter(ch: str = "P", height: float = 6.0, stroke: float = 3.5, size: float = 40.0) -> Target:
    """A raised letter ("P" or "U"): Gaussian ridge along the letter's strokes.

    Parameters
    ----------
    ch : {"P", "U"}
        The letter (the paper's Purdue acronym).
    height : float
        Height of the strokes above the background, mm.
    stroke : float
        Gaussian half-width of a stroke, mm (> 0).
    size : float
        Letter height, mm (> 0; 40 mm fits the 54 mm active area).
    """
    from scipy.spatial import cKDTree
    h = _pos("height", height, signed=True)
    w = _pos("stroke", stroke)
    sk = _skeleton(ch, _pos("size", size))
    tree = cKDTree(sk)

    def f(x, y):
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        d, _ = tree.query(np.column_stack([x.ravel(), y.ravel()]))
        return (h * np.exp(-0.5 * (d / w) ** 2)).reshape(x.shape)
    return Target(f"letter_{ch}", f, f"letter {ch}, strokes {h:g} mm high")


def strokes(points: Sequence[Sequence[tuple[float, float]]], height: float = 6.0, stroke: float = 3.5,
            name: str = "strokes") -> Target:
    """A raised drawing: a Gaussian ridge along polylines (what a user sketches).

    Parameters
    ----------
    points : sequence of polylines
        Each a sequence of ``(x, y)`` vertices, mm, sheet coordinates (origin at the centre).
    height : float
        Height of the strokes, mm (signed: negative for grooves).
    stroke : float
        Gaussian half-width of a stroke, mm (> 0).
    """
    from scipy.spatial import cKDTree
    h = _pos("height", height, signed=True)
    w = _pos("stroke", stroke)
    lines = [np.asarray(p, float) for p in points]
    if not lines or any(p.ndim != 2 or p.shape[1] != 2 or len(p) < 1 for p in lines):
        raise ValueError("points must be a non-empty sequence of polylines of (x, y) vertices in mm")
    if not all(np.all(np.isfinite(p)) and np.all(np.abs(p) <= 1000.0) for p in lines):
        raise ValueError("points: every vertex must be finite and within +-1000 mm of the sheet's centre")
    tree = cKDTree(np.vstack([_polyline([tuple(v) for v in p]) for p in lines]))

    def f(x, y):
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        d, _ = tree.query(np.column_stack([x.ravel(), y.ravel()]))
        return (h * np.exp(-0.5 * (d / w) ** 2)).reshape(x.shape)
    return Target(name, f, f"{len(lines)} strokes, {h:g} mm high")


def random_target(rng: np.random.Generator | int | None = None, geometry: ArrayGeometry | None = None) -> Target:
    """A random design target of the kinds a user asks the sheet for (our choice of families).

    40 %: 1-3 random strokes (straight polylines of 2-3 vertices in the central 40 x 40 mm, or
    arcs of radius 5-14 mm over 90-300 degrees), 2-9 mm high (a fifth of them grooves),
    half-width 2.5-5 mm; 12 % each: a dome (+-2-12 mm), a saddle (+-2-9 mm, any angle), a ridge
    (+-2-9 mm, width 5-16 mm, any angle, offset +-12 mm); 24 %: a wave (amplitude 1-4 mm,
    wavelength 20-70 mm, any angle and phase). A quarter of them get a second such shape added,
    scaled by 0.3-0.8. Used to train the inverse on targets no voltage makes exactly (the
    optimiser's answers as labels); the library targets (:func:`static_targets`) are not drawn
    from it (the letters P and U in particular are not among the strokes' shapes).
    """
    rng = np.random.default_rng(rng)

    def one() -> Target:
        u = rng.random()
        if u < 0.4:
            lines = []
            for _ in range(int(rng.integers(1, 4))):
                if rng.random() < 0.35:
                    cx, cy = rng.uniform(-12, 12, 2)
                    r, a0 = rng.uniform(5, 14), rng.uniform(0, 360)
                    a1 = a0 + rng.uniform(90, 300) * rng.choice([-1, 1])
                    lines.append(_arc(cx, cy, r, a0, a1))
                else:
                    lines.append([tuple(p) for p in rng.uniform(-20, 20, (int(rng.integers(2, 4)), 2))])
            h = rng.uniform(2, 9) * rng.choice([-1, 1], p=[0.2, 0.8])
            return strokes(lines, h, rng.uniform(2.5, 5))
        if u < 0.52:
            return dome(rng.uniform(2, 12) * rng.choice([-1, 1]), geometry)
        if u < 0.64:
            return saddle(rng.uniform(2, 9) * rng.choice([-1, 1]), rng.uniform(0, 180), geometry)
        if u < 0.76:
            return ridge(rng.uniform(2, 9) * rng.choice([-1, 1]), rng.uniform(5, 16), rng.uniform(0, 180),
                         rng.uniform(-12, 12))
        return wave(rng.uniform(1, 4), rng.uniform(20, 70), rng.uniform(0, 180), rng.uniform(0, 360))

    a = one()
    if rng.random() >= 0.25:
        return Target("random", a.func, a.description)
    b, k = one(), rng.uniform(0.3, 0.8)
    return Target("random", lambda x, y: a.func(x, y) + k * b.func(x, y), f"{a.description} + {k:.2f} x {b.description}")


def _renamed(t: Target, name: str) -> Target:
    return Target(name, t.func, t.description)


def sequence(k: int, geometry: ArrayGeometry | None = None) -> list[Target]:
    """One of the two six-step dynamic sequences (our analogues of the paper's Fig. 5).

    Parameters
    ----------
    k : {1, 2}
        1: dome 4 mm, dome 8 mm, saddle, saddle turned 45 deg, ridge along x, ridge
        along y. 2: a travelling wave (amplitude 3 mm, wavelength 40 mm, along the
        diagonal), phase stepped by 60 deg.
    """
    if k == 1:
        steps = [dome(4.0, geometry), dome(8.0, geometry), saddle(6.0, 0.0, geometry),
                 saddle(6.0, 45.0, geometry), ridge(6.0, 9.0, 0.0), ridge(6.0, 9.0, 90.0)]
    elif k == 2:
        steps = [wave(3.0, 40.0, 45.0, 60.0 * i) for i in range(6)]
    else:
        raise ValueError(f"sequence must be 1 or 2, got {k!r}")
    return [_renamed(t, f"sequence{k}_step{i + 1}") for i, t in enumerate(steps)]


def static_targets(geometry: ArrayGeometry | None = None) -> dict[str, Target]:
    """The static demo targets by name: dome, saddle, ridge, wave, letter_P, letter_U."""
    ts = [dome(8.0, geometry), saddle(6.0, 0.0, geometry), ridge(6.0, 9.0, 30.0),
          wave(3.0, 36.0, 0.0), letter("P"), letter("U")]
    return {t.name: t for t in ts}


def all_targets(geometry: ArrayGeometry | None = None) -> dict[str, Target]:
    """Every target written to ``data/targets/`` by name (statics, then both sequences)."""
    out = static_targets(geometry)
    for k in (1, 2):
        out.update({t.name: t for t in sequence(k, geometry)})
    return out


# =============================================================================
# sampling and STL
# =============================================================================
def sample(target: Any, geometry: ArrayGeometry | None = None, n: int = 20, *,
           crop: bool = False, zero_pin: bool = True) -> Array:
    """A target on the (n, n) grid of ``geometry.sampling_grid(n)``, mm.

    Parameters
    ----------
    target : Target, callable, path or ndarray
        A height function ``z = f(x, y)``; an STL/PLY/XYZ/TXT file of the surface; or
        an (M, 3) point set (a height field; linear interpolation in x-y). mm.
    geometry : ArrayGeometry
        The device, default the paper's.
    n : int
        Grid points per side, >= 2.
    crop : bool
        Accept a point-set target larger than the sheet (the part outside is ignored);
        by default a target more than 1 mm larger than the sheet is an error.
    zero_pin : bool
        Shift the heights so that z = 0 at the pin (the sheet centre).

    Returns
    -------
    ndarray
        (n, n) heights, mm (rows along y, columns along x).
    """
    g = geometry or ArrayGeometry()
    X, Y = g.sampling_grid(n)
    if isinstance(target, (str, Path)):
        target = read_cloud(target).points
    if callable(target):
        z = np.asarray(target(X, Y), dtype=float)
        if z.shape != X.shape:
            try:
                z = np.broadcast_to(z, X.shape).astype(float)
            except ValueError:
                raise ValueError(f"the target function returned shape {z.shape}, expected {X.shape}") from None
        z0 = float(np.asarray(target(np.zeros(1), np.zeros(1)), float).ravel()[0]) if zero_pin else 0.0
    else:
        try:
            p = np.asarray(target, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(f"target must be a height function, a file path or an (M, 3) array, "
                            f"got {type(target).__name__}") from None
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
            raise ValueError(f"a point-set target must have shape (M >= 3, 3) (mm), got {p.shape}")
        p = p[np.all(np.isfinite(p), axis=1)]
        hx, hy = g.half_extent
        ex, ey = np.abs(p[:, 0]).max(), np.abs(p[:, 1]).max()
        if (ex > hx + 1.0 or ey > hy + 1.0) and not crop:
            raise ValueError(f"target is larger than the sheet: it reaches |x| = {ex:.1f}, |y| = {ey:.1f} mm, "
                             f"the sheet only {hx:g}, {hy:g} mm (centre it, scale it, or pass crop=True)")
        interp = LinearInterpolator(p[:, :2], p[:, 2])
        z = interp(X, Y)
        if not np.all(np.isfinite(z)):
            raise ValueError(f"target does not cover the active area: {int((~np.isfinite(z)).sum())} of "
                             f"{z.size} grid points lie outside its footprint")
        z0 = float(interp(np.zeros(1), np.zeros(1))[0]) if zero_pin else 0.0
        if not math.isfinite(z0):
            raise ValueError("target does not cover the pin (the sheet centre)")
    if not np.all(np.isfinite(z)):
        raise ValueError("the target has NaN or inf heights on the grid")
    z = z - z0
    reach = max(g.sample_size) / 2
    if np.ptp(z) > reach:
        raise ValueError(f"target height range {np.ptp(z):.1f} mm is more than a sheet of half-size "
                         f"{reach:g} mm can bend to; scale it down")
    return z


def _grid_triangles(ny: int, nx: int) -> NDArray[np.int64]:
    k = np.arange(ny * nx).reshape(ny, nx)
    a, b, c, d = k[:-1, :-1].ravel(), k[:-1, 1:].ravel(), k[1:, :-1].ravel(), k[1:, 1:].ravel()
    return np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])


def _stl_grid(g: ArrayGeometry, spacing: float) -> tuple[Array, Array]:
    """The x and y vertex lines of a target's STL over the whole sample, mm (at most 4e6 vertices)."""
    sp = _pos("spacing", spacing)
    hx, hy = g.half_extent
    nx, ny = (max(2, int(round(min(2 * e / sp, 1e7)))) + 1 for e in (hx, hy))
    if nx * ny > 4_000_000:
        need = math.sqrt(4 * hx * hy / 4_000_000)
        raise ValueError(f"spacing must be >= {need:.3g} mm for this {2 * hx:g} x {2 * hy:g} mm sample "
                         f"(at most 4e6 vertices), got {spacing!r}")
    return np.linspace(-hx, hx, nx), np.linspace(-hy, hy, ny)


def write_stl(target: Target | HeightFunction, path: str | Path, geometry: ArrayGeometry | None = None,
              spacing: float = 1.5) -> Path:
    """Write a target as a binary STL: a height field over the whole sample.

    Parameters
    ----------
    target : Target or callable
        Height function, mm.
    path : str or Path
        Output ``.stl``.
    geometry : ArrayGeometry
        Sets the sample footprint, default the paper's (66 x 66 mm).
    spacing : float
        Vertex spacing, mm (> 0).
    """
    g = geometry or ArrayGeometry()
    xs, ys = _stl_grid(g, spacing)
    X, Y = np.meshgrid(xs, ys)
    t = target if isinstance(target, Target) else Target("target", target)
    Z = np.asarray(t(X, Y), dtype=float)
    if Z.shape != X.shape or not np.all(np.isfinite(Z)):
        raise ValueError("the target must give finite heights of the grid's shape on the sheet")
    V = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    return write_mesh(path, V, _grid_triangles(len(ys), len(xs)), name=f"parmslab target {t.name} (mm)")


def read_stl(path: str | Path) -> Target:
    """Read a height-field STL as a :class:`Target` (linear interpolation in x-y).

    Parameters
    ----------
    path : str or Path
        ``.stl`` file, mm.
    """
    v, _ = read_mesh(path)
    xy, inv = np.unique(np.round(v[:, :2], 6), axis=0, return_inverse=True)
    if len(xy) != len(v):
        zr = np.full(len(xy), -np.inf)
        np.maximum.at(zr, inv.ravel(), v[:, 2])
        zl = np.full(len(xy), np.inf)
        np.minimum.at(zl, inv.ravel(), v[:, 2])
        if np.max(zr - zl) > 1e-6:
            raise ValueError(f"{path}: not a height field (several heights at the same x-y)")
        v = np.column_stack([xy, zr])
    interp = LinearInterpolator(v[:, :2], v[:, 2])

    def f(x, y):
        return interp(np.asarray(x, float), np.asarray(y, float))
    return Target(Path(path).stem, f, f"read from {Path(path).name}")


_README = """# Target surfaces (STL)

Made by parmslab's own code, not by hand: every file here is written by

    python -m parmslab.targets --out data/targets

(`parmslab/targets.py`). Each file is a binary STL: a height field over the whole
{w:g} x {h:g} mm sample, triangulated on a {sp:g} mm grid, coordinates in mm, origin at
the sheet centre, heights **relative to the centre pin (z = 0 there)**.

Read one with `parmslab.targets.read_stl(path)` or sample it to the 20 x 20 grid of the
inverse models with `parmslab.targets.sample(path, geometry, n=20)`.

| file | shape |
| --- | --- |
{rows}

The two six-step sequences are our analogues of the paper's Fig. 5 series (the paper
does not give its shapes): sequence 1 grows a dome, turns it into a saddle, turns the
saddle and then forms and turns a ridge; sequence 2 is a travelling wave.
"""


def write_all(out: str | Path = "data/targets", geometry: ArrayGeometry | None = None,
              spacing: float = 1.5) -> list[Path]:
    """Write every target of :func:`all_targets` as STL plus a README to ``out``."""
    g = geometry or ArrayGeometry()
    _stl_grid(g, spacing)                 # checked before the folder is made
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    rows = []
    for name, t in all_targets(g).items():
        paths.append(write_stl(t, out / f"{name}.stl", g, spacing))
        rows.append(f"| `{name}.stl` | {t.description} |")
    w, h = g.sample_size
    (out / "README.md").write_text(_README.format(w=w, h=h, sp=spacing, rows="\n".join(rows)))
    return paths


def load_all(folder: str | Path = "data/targets", geometry: ArrayGeometry | None = None,
             n: int = 20) -> dict[str, Array]:
    """Every ``*.stl`` target in ``folder`` sampled to the (n, n) grid, by file stem.

    Parameters
    ----------
    folder : str or Path
        Folder of STL height fields (default the shipped ``data/targets``).
    geometry : ArrayGeometry
        The device, default the paper's.
    n : int
        Grid points per side.
    """
    folder = Path(folder)
    files = sorted(folder.glob("*.stl"))
    if not files:
        raise ValueError(f"{folder}: no .stl targets (make them with python -m parmslab.targets)")
    return {p.stem: sample(p, geometry, n) for p in files}


@cli("python -m parmslab.targets")
def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``python -m parmslab.targets [--out DIR] [--spacing MM]``."""
    ap = argparse.ArgumentParser(prog="python -m parmslab.targets",
                                 description="Write the target surfaces as STL files (and a README).")
    ap.add_argument("--out", default="data/targets", help="output folder (default data/targets)")
    ap.add_argument("--spacing", type=float, default=1.5, help="vertex spacing, mm (default 1.5)")
    a = ap.parse_args(argv)
    paths = write_all(a.out, spacing=a.spacing)
    print(f"wrote {len(paths)} STL files and README.md to {a.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
