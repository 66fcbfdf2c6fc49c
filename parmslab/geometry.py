"""Geometry of a PARMS array: pixels, gaps, margin and the centre pin patch.

Conventions (see ``DESIGN.md``): millimetres; the origin is the sheet centre;
``V[i, j]`` has ``i`` = row = scan line (along y) and ``j`` = column = data line
(along x); grids are ``(ny, nx)`` arrays.

The default is the paper's device: 6 x 6 pixels of 7.5 mm with 1.5 mm gaps (9 mm
pitch, 54 mm active area), cut to a 66 mm sample (6 mm margin beyond the active
area on each side), pinned at the centre by a 2 x 2 mm magnet patch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def _check_positive(name: str, value: float, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number (mm), got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        rng = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {rng} mm, got {value!r}")
    return v


@dataclass(frozen=True)
class ArrayGeometry:
    """A rows x cols passive-matrix array of square bending pixels.

    Parameters
    ----------
    rows, cols : int
        Number of scan lines (rows, along y) and data lines (columns, along x), >= 1.
    pixel : float
        Side of a square pixel (the electrode overlap), mm, > 0.
    gap : float
        Gap between neighbouring electrode strips, mm, 0 <= gap <= pixel.
    margin : float
        Passive sheet beyond the active area on each side, mm, >= 0.
    pin : float
        Side of the square clamped patch at the sheet centre, mm,
        0 < pin <= the active area.

    The pitch is ``pixel + gap``; the active area is ``cols * pitch`` by
    ``rows * pitch`` (half a gap beyond the outer pixels on each side), the
    sample is the active area plus ``2 * margin``.

    Examples
    --------
    >>> g = ArrayGeometry()
    >>> g.shape, g.pitch, g.active_size, g.sample_size
    ((6, 6), 9.0, (54.0, 54.0), (66.0, 66.0))
    >>> X, Y = g.sampling_grid(20)
    >>> X.shape, float(X[0, 0]), float(X[0, -1])
    ((20, 20), -27.0, 27.0)
    """

    rows: int = 6
    cols: int = 6
    pixel: float = 7.5
    gap: float = 1.5
    margin: float = 6.0
    pin: float = 2.0

    def __post_init__(self) -> None:
        for name in ("rows", "cols"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"{name} must be an integer >= 1, got {v!r}")
            if v < 1 or v > 256:
                raise ValueError(f"{name} must be in [1, 256], got {v!r}")
        object.__setattr__(self, "rows", int(self.rows))
        object.__setattr__(self, "cols", int(self.cols))
        object.__setattr__(self, "pixel", _check_positive("pixel", self.pixel))
        object.__setattr__(self, "gap", _check_positive("gap", self.gap, allow_zero=True))
        object.__setattr__(self, "margin", _check_positive("margin", self.margin, allow_zero=True))
        object.__setattr__(self, "pin", _check_positive("pin", self.pin))
        if self.gap > self.pixel:
            raise ValueError(f"gap must be in [0, {self.pixel}] mm (at most the pixel size), got {self.gap!r}")
        w, h = self.active_size
        if self.pin > min(w, h):
            raise ValueError(f"pin must be in (0, {min(w, h)}] mm (the active area), got {self.pin!r}")

    # ------------------------------------------------------------------ sizes
    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols): the shape of a voltage array ``V``."""
        return (self.rows, self.cols)

    @property
    def n_pixels(self) -> int:
        return self.rows * self.cols

    @property
    def pitch(self) -> float:
        """Centre-to-centre pixel distance, mm."""
        return self.pixel + self.gap

    @property
    def active_size(self) -> tuple[float, float]:
        """(width along x, height along y) of the active area, mm."""
        return (self.cols * self.pitch, self.rows * self.pitch)

    @property
    def sample_size(self) -> tuple[float, float]:
        """(width, height) of the whole sheet including margins, mm."""
        w, h = self.active_size
        return (w + 2 * self.margin, h + 2 * self.margin)

    @property
    def half_extent(self) -> tuple[float, float]:
        """Half width and half height of the whole sheet, mm."""
        w, h = self.sample_size
        return (w / 2, h / 2)

    # ---------------------------------------------------------------- centres
    def pixel_centres(self) -> tuple[Array, Array]:
        """Pixel centre coordinates: ``(xc, yc)``, each ``(rows, cols)``, mm."""
        xs = (np.arange(self.cols) - (self.cols - 1) / 2) * self.pitch
        ys = (np.arange(self.rows) - (self.rows - 1) / 2) * self.pitch
        xc, yc = np.meshgrid(xs, ys)
        return xc, yc

    def column_x(self) -> Array:
        """x of the data-line (column) centres, mm, shape (cols,)."""
        return (np.arange(self.cols) - (self.cols - 1) / 2) * self.pitch

    def row_y(self) -> Array:
        """y of the scan-line (row) centres, mm, shape (rows,)."""
        return (np.arange(self.rows) - (self.rows - 1) / 2) * self.pitch

    # ------------------------------------------------------------------ grids
    def sampling_grid(self, n: int = 20) -> tuple[Array, Array]:
        """The n x n measurement/learning grid uniformly over the active area.

        Parameters
        ----------
        n : int
            Points per side, >= 2.

        Returns
        -------
        X, Y : ndarray
            Two ``(n, n)`` arrays of x and y, mm (``X`` varies along axis 1).
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise ValueError(f"n must be an integer >= 2, got {n!r}")
        w, h = self.active_size
        xs = np.linspace(-w / 2, w / 2, int(n))
        ys = np.linspace(-h / 2, h / 2, int(n))
        X, Y = np.meshgrid(xs, ys)
        return X, Y

    def pixel_index(self, x: Array, y: Array) -> NDArray[np.int64]:
        """Flat pixel index (``i * cols + j``) at points (x, y), or -1 off pixels.

        Parameters
        ----------
        x, y : array_like
            Coordinates, mm, any matching shape.
        """
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        if x.shape != y.shape:
            raise ValueError(f"x and y must have the same shape, got {x.shape} and {y.shape}")
        p = self.pitch
        w, h = self.active_size
        # column index of the pitch cell and offset from its centre
        fj = (x + w / 2) / p
        fi = (y + h / 2) / p
        j = np.floor(fj).astype(np.int64)
        i = np.floor(fi).astype(np.int64)
        dx = (fj - j - 0.5) * p
        dy = (fi - i - 0.5) * p
        half = self.pixel / 2 + 1e-9
        inside = (
            (j >= 0) & (j < self.cols) & (i >= 0) & (i < self.rows)
            & (np.abs(dx) <= half) & (np.abs(dy) <= half)
        )
        return np.where(inside, i * self.cols + j, -1)

    def pixel_masks(self, x: Array, y: Array) -> NDArray[np.bool_]:
        """Boolean masks of each pixel at points (x, y).

        Returns an array of shape ``(rows, cols) + x.shape``.
        """
        idx = self.pixel_index(x, y)
        k = np.arange(self.n_pixels).reshape(self.rows, self.cols)
        return idx[None, None, ...] == k[(...,) + (None,) * idx.ndim]

    def in_pin(self, x: Array, y: Array) -> NDArray[np.bool_]:
        """True where (x, y) lies in the clamped centre patch."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        half = self.pin / 2 + 1e-9
        return (np.abs(x) <= half) & (np.abs(y) <= half)

    def in_sheet(self, x: Array, y: Array) -> NDArray[np.bool_]:
        """True where (x, y) lies on the sheet (active area plus margin)."""
        hx, hy = self.half_extent
        return (np.abs(np.asarray(x)) <= hx + 1e-9) & (np.abs(np.asarray(y)) <= hy + 1e-9)

    # --------------------------------------------------------------- voltages
    def check_voltages(self, V, vmin: float = -1.0, vmax: float = 1.0, name: str = "V") -> Array:
        """Validate a pixel-voltage array and return it as float ``(rows, cols)``.

        Parameters
        ----------
        V : array_like
            Pixel voltages, V, shape ``(rows, cols)`` or flat ``rows * cols``.
        vmin, vmax : float
            Allowed window, V.
        """
        try:
            a0 = np.asarray(V)
        except (ValueError, TypeError):
            a0 = None
        if a0 is not None and a0.dtype.kind == "c":      # NumPy would drop the imaginary part
            raise TypeError(f"{name} must be real pixel voltages in [{vmin}, {vmax}] V, got complex values")
        try:
            a = np.asarray(a0 if a0 is not None else V, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(f"{name} must be an array of numbers (volts) in [{vmin}, {vmax}] V") from None
        if a.shape == (self.n_pixels,):
            a = a.reshape(self.shape)
        if a.shape != self.shape:
            raise ValueError(f"{name} must have shape {self.shape} (rows, cols), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or inf; allowed range [{vmin}, {vmax}] V")
        lo, hi = float(a.min()), float(a.max())
        if lo < vmin - 1e-12 or hi > vmax + 1e-12:
            # enough digits that a value just outside the window does not print as its edge
            raise ValueError(f"{name} must lie in [{vmin}, {vmax}] V, got values in [{lo:.10g}, {hi:.10g}]")
        return a
