"""Forward models for control without a trained surrogate: the linear plate
(:class:`PlateSurrogate`), the shipped model's choice (:func:`demo_forward_model`), and
the helpers every controller uses to call a model."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
Voltages = NDArray[np.float64]


def plate_influence(plate: Any, geometry: Any, X: Array, Y: Array) -> Array:
    """Influence matrix of a linear plate stage: column ``p`` is the surface of 1 V on pixel ``p``.

    Parameters
    ----------
    plate : PlateShape
        ``plate(V, geometry, None).z(X, Y)`` -> heights, mm (linear in ``V``).
    geometry : ArrayGeometry
        The device.
    X, Y : ndarray
        Where to sample the surface, mm.

    Returns
    -------
    ndarray
        ``(X.size, rows * cols)`` heights per volt, mm/V (row-major grid and pixels).
    """
    k = geometry.rows * geometry.cols
    G = np.zeros((np.size(X), k))
    for p in range(k):
        e = np.zeros(k)
        e[p] = 1.0
        G[:, p] = plate(e.reshape(geometry.shape), geometry, None).z(X, Y).ravel()
    return G


class PlateSurrogate:
    """The linear plate (:class:`parmslab.device.PlateShape`) as a forward model.

    A stand-in forward model with the :class:`~parmslab.models.ForwardMLP` interface
    (``predict``, ``n``, ``geometry``, ``vmin``/``vmax``) for when no trained model is
    shipped: exact for the ideal linear plate, so on a device with a non-ideal unit it
    is a model that differs from the device, as a trained surrogate does. Linear:
    ``z = G V`` with the influence matrix ``G`` (n*n, rows*cols), mm/V.

    Parameters
    ----------
    geometry : ArrayGeometry, optional
        The device (default the paper's).
    n : int
        Sampling-grid points per side.
    m : int
        Plate nodes per side (odd), see :class:`~parmslab.device.PlateShape`.
    kappa_per_volt : float, optional
        Natural curvature per volt, 1/mm/V (default the laminate's).

    Examples
    --------
    >>> import numpy as np
    >>> f = PlateSurrogate(m=23)
    >>> z = f.predict(np.full((2, 6, 6), 0.5))
    >>> z.shape, bool(z[0, 0, 0] > 0)
    ((2, 20, 20), True)
    """

    kind = "forward"
    field = "z"

    def __init__(self, geometry: Any = None, n: int = 20, m: int = 45,
                 kappa_per_volt: float | None = None) -> None:
        from ..device.stages import PlateShape
        from ..geometry import ArrayGeometry
        self.geometry = geometry or ArrayGeometry()
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise ValueError(f"n must be an int >= 2 (grid points per side), got {n!r}")
        self.n = int(n)
        self.vmin, self.vmax = -1.0, 1.0
        plate = PlateShape(m=m, kappa_per_volt=kappa_per_volt)
        X, Y = self.geometry.sampling_grid(self.n)
        self.G = plate_influence(plate, self.geometry, X, Y)

    def predict(self, V: ArrayLike) -> Array:
        """Heights, mm, (B, n, n) for (B, rows, cols) voltages, V ((n, n) for one array)."""
        a = np.asarray(V, dtype=float)
        single = a.shape == self.geometry.shape
        b = a.reshape(1, -1) if single else a.reshape(a.shape[0], -1)
        if b.shape[1] != self.G.shape[1] or not np.all(np.isfinite(b)):
            raise ValueError(f"V must be finite with shape {self.geometry.shape} or (B, "
                             f"{self.geometry.rows}, {self.geometry.cols}) volts, got {a.shape}")
        z = (b @ self.G.T).reshape(-1, self.n, self.n)
        return z[0] if single else z

    def jacobian(self, V: ArrayLike | None = None) -> Array:
        """d z / d V, (n*n, rows*cols), mm/V (constant: the plate is linear)."""
        return self.G.copy()


def demo_forward_model(path: str | None = None, geometry: Any = None, n: int = 20,
                       min_r2: float = 0.9) -> tuple[Any, str]:
    """The shipped forward model if it is good enough, else a :class:`PlateSurrogate`; and which.

    The shipped model is used when its ``metrics.json`` (next to it) reports a held-out
    forward R2 of at least ``min_r2``: a surrogate that does not predict the FEM is no
    model to control with (a provisional model trained on a handful of samples has
    R2 < 0). Otherwise the linear plate stands in, and the description says why.

    Parameters
    ----------
    path : str, optional
        Model file (default ``data/models/forward.pt`` via :data:`parmslab.control.MODELS_DIR`).
    geometry : ArrayGeometry, optional
        Device of the fallback surrogate.
    n : int
        Grid of the fallback surrogate.
    min_r2 : float
        Smallest acceptable held-out forward R2 (``-inf`` accepts any shipped model).

    Returns
    -------
    (model, description)
    """
    import json
    from pathlib import Path
    from ..control import MODELS_DIR
    p = Path(path) if path is not None else MODELS_DIR / "forward.pt"
    if not p.is_file():
        return PlateSurrogate(geometry, n), "PlateSurrogate (linear plate; no trained model shipped)"
    r2 = float("nan")
    mfile = p.parent / "metrics.json"
    if mfile.is_file():
        try:
            r2 = float(json.loads(mfile.read_text())["evaluation"]["forward_r2"])
        except (KeyError, TypeError, ValueError):
            pass
    if not (r2 >= min_r2) and math.isfinite(min_r2):
        return PlateSurrogate(geometry, n), (f"PlateSurrogate (linear plate): the shipped {p.name} has held-out "
                                             f"forward R2 {r2:.3g} < {min_r2}")
    from ..models import load_model
    return load_model(p, device="cpu"), f"trained ForwardMLP ({p.name}, held-out forward R2 {r2:.3g})"


def _predict(model: Any, V: Array) -> Array:
    """Forward model heights for a batch of voltages, (B, n, n) mm."""
    z = np.asarray(model.predict(np.asarray(V, dtype=float)), dtype=float)
    return z


def forward_geometry(model: Any) -> Any:
    g = getattr(model, "geometry", None)
    if g is None:
        from ..geometry import ArrayGeometry
        g = ArrayGeometry()
    return g
