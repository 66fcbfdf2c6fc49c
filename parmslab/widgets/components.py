"""The real components the panels use by default (forward model, FEM, inverse, device,
measurement, shapes), each replaceable by injection."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
from numpy.typing import ArrayLike

from ..geometry import ArrayGeometry
from .common import DEFAULT_URL, VIRTUAL_TIMESCALE, Surface, Voltages, _models_dir


def default_predictor(geometry: Optional[ArrayGeometry] = None, n: int = 20,
                      path: Optional[str | Path] = None):
    """The shipped forward MLP (``data/models/forward.pt``), checked against geometry and n."""
    from ..models import load_model

    p = Path(path) if path is not None else _models_dir() / "forward.pt"
    if not p.is_file():
        raise FileNotFoundError(f"no forward model at {p}; train one with `python -m parmslab.models train` "
                                "or pass predictor=... to the panel")
    return load_model(p, geometry=geometry, n=n, device="cpu")


class PlatePredictor:
    """Stand-in forward model while no trained model is shipped: the virtual device's linear plate.

    :class:`parmslab.device.PlateShape` (a Kirchhoff plate with the laminate's natural
    curvature per volt in each pixel, free edges, pinned centre) is linear in ``V``, so
    its response is tabulated once (one solve per pixel) and ``predict`` is a matrix
    product. Small-deflection physics: it overestimates large heights, where the FEM and
    the MLP trained on it are the reference. :meth:`inverse` is the matching inverse
    (least squares under the window and the neighbour limit, SLSQP).

    Parameters
    ----------
    geometry : ArrayGeometry
        The array.
    n : int
        Grid points per side.
    m : int
        Plate nodes per side (odd).

    Examples
    --------
    >>> import numpy as np
    >>> p = PlatePredictor(m=15)
    >>> z = p.predict(np.full((6, 6), 0.5))
    >>> z.shape, bool(z[0, 0] > 0)
    ((20, 20), True)
    """

    def __init__(self, geometry: Optional[ArrayGeometry] = None, n: int = 20, m: int = 25) -> None:
        from ..device import PlateShape
        from ..feedback import plate_influence
        g = self.geometry = geometry or ArrayGeometry()
        self.n = int(n)
        X, Y = g.sampling_grid(self.n)
        plate = PlateShape(m=m)
        self.base = plate(np.zeros(g.shape), g, None).z(X, Y).ravel()
        self.A = plate_influence(plate, g, X, Y) - self.base[:, None]

    def __repr__(self) -> str:
        r, c = self.geometry.shape
        return f"PlatePredictor(linear-plate stand-in for the forward MLP, {r} x {c}, n={self.n})"

    def predict(self, V: ArrayLike) -> Surface:
        """``(rows, cols)`` V -> ``(n, n)`` z, mm."""
        v = self.geometry.check_voltages(V)
        return (self.A @ v.ravel() + self.base).reshape(self.n, self.n)

    def inverse(self, target: Surface, method: str = "optimise", neighbour_limit: float = 1.0) -> Voltages:
        """Least-squares voltages for a target (mm) within [-1, 1] V and the strict neighbour limit."""
        from scipy.optimize import minimize
        from ..control import neighbour_pairs

        t = np.asarray(target, dtype=float).ravel() - self.base
        g = self.geometry
        P = neighbour_pairs(g.shape)
        D = np.zeros((len(P), g.n_pixels))
        D[np.arange(len(P)), P[:, 0]], D[np.arange(len(P)), P[:, 1]] = 1.0, -1.0
        L = neighbour_limit - 1e-3
        H, c = self.A.T @ self.A, self.A.T @ t          # 0.5 |A v - t|^2 = 0.5 v'Hv - c'v + const
        scale = float(np.trace(H)) / len(H) or 1.0
        H, c = H / scale, c / scale
        r = minimize(lambda v: 0.5 * v @ H @ v - c @ v, np.zeros(g.n_pixels),
                     jac=lambda v: H @ v - c, method="SLSQP", bounds=[(-1.0, 1.0)] * g.n_pixels,
                     constraints=[{"type": "ineq", "fun": lambda v: np.concatenate([L - D @ v, L + D @ v]),
                                   "jac": lambda v: np.vstack([-D, D])}], options={"maxiter": 200})
        return np.clip(r.x, -1.0, 1.0).reshape(g.shape)


def lab_predictor(geometry: Optional[ArrayGeometry] = None, n: int = 20):
    """The panels' default forward model: the shipped MLP, or :class:`PlatePredictor` (with a warning)
    when there is none, or none for this geometry and grid."""
    try:
        return default_predictor(geometry, n)
    except (FileNotFoundError, ValueError) as e:     # ValueError: a model of another geometry or grid
        import warnings
        warnings.warn(f"{e}; the lab uses the linear-plate stand-in (PlatePredictor) meanwhile", stacklevel=2)
        return PlatePredictor(geometry, n)


def default_fem(geometry: Optional[ArrayGeometry] = None, n: int = 20, **options: Any) -> Callable[[Voltages], Surface]:
    """FEM on request: ``V -> solve_sheet(V, geometry, **options).grid(n)[..., 2]``, z mm.

    Seconds to a minute per call at the default mesh (``options`` such as ``h``, the
    element size in mm, go to :func:`parmslab.fem.solve_sheet`).
    """
    g = geometry or ArrayGeometry()

    def fem(V: Voltages) -> Surface:
        from ..fem import solve_sheet
        sol = solve_sheet(np.asarray(V, dtype=float), geometry=g, **options)
        grid = np.asarray(sol.grid(n), dtype=float)
        return grid[..., 2] if grid.ndim == 3 else grid
    return fem


def default_inverse(target: Surface, method: str = "optimise"):
    """:func:`parmslab.control.inverse` with its shipped models."""
    from ..control import inverse
    return inverse(target, method=method)


def default_device_factory(url: str = DEFAULT_URL, geometry: Optional[ArrayGeometry] = None):
    """Open a device: ``"virtual"`` -> a :class:`parmslab.device.VirtualDevice`, else ``SerialDevice(url)``.

    Parameters
    ----------
    geometry : ArrayGeometry, optional
        The array of the virtual device (default the paper's 6 x 6).
    url : str
        ``"virtual"`` (unit 1, time scaled by ``VIRTUAL_TIMESCALE``; its shape stage
        is the FEM, or under ``PARMSLAB_FAST=1`` the device's fast linear plate), a
        virtual-device URL ``parmssim://?unit=..&timescale=..`` (through the firmware
        protocol), ``socket://127.0.0.1:PORT`` (the firmware on the simulated MCU)
        or a serial port such as ``/dev/ttyACM0``.
    """
    if not isinstance(url, str) or not url.strip():
        raise ValueError(f"device url must be a non-empty string ('virtual', parmssim://..., /dev/tty...), "
                         f"got {url!r}")
    url = url.strip()
    from .. import FAST
    from .. import device as _dev
    if url == "virtual":
        return _dev.VirtualDevice(geometry=geometry, unit=1, timescale=VIRTUAL_TIMESCALE,
                                  shape="plate" if FAST else "auto")
    return _dev.SerialDevice(url)


def default_measure(device) -> Optional[Any]:
    """The device's own measurement (its camera), or None when it has none.

    A :class:`~parmslab.device.VirtualDevice` measures with its simulated depth
    camera (also when reached through ``SerialDevice("parmssim://...")``); a real
    board has no camera of its own (pass ``measure=`` with e.g. a RealSense capture).
    """
    for obj in (device, getattr(device, "virtual", None)):
        f = getattr(obj, "measure", None)
        if callable(f):
            return f()
    return None


def default_shapes(geometry: Optional[ArrayGeometry] = None) -> dict[str, Callable[[ArrayGeometry, int], Surface]]:
    """Named target shapes of :func:`parmslab.targets.static_targets` (dome, saddle, ridge, wave, letters)."""
    from .. import targets as T
    out: dict[str, Callable[[ArrayGeometry, int], Surface]] = {}
    for name, t in T.static_targets(geometry).items():
        out[name] = lambda g, n, t=t: np.asarray(t.grid(g, n), dtype=float)
    return out


def default_sequence(k: int, geometry: Optional[ArrayGeometry] = None, n: int = 20) -> list[tuple[str, Surface]]:
    """The six-step dynamic sequence ``k`` (1 or 2) of :func:`parmslab.targets.sequence` on the grid, mm."""
    from .. import targets as T
    g = geometry or ArrayGeometry()
    return [(t.name, np.asarray(t.grid(g, n), dtype=float)) for t in T.sequence(k, g)]


def _as_predictor(obj) -> Callable[[Voltages], Surface]:
    if obj is None:
        return None  # type: ignore[return-value]
    if hasattr(obj, "predict") and callable(obj.predict):
        if hasattr(obj, "torch_module"):
            return _single_thread(lambda V: np.asarray(obj.predict(V), dtype=float))
        return lambda V: np.asarray(obj.predict(V), dtype=float)
    if callable(obj):
        return lambda V: np.asarray(obj(V), dtype=float)
    raise TypeError(f"predictor must have predict(V) or be callable V -> z (mm), got {type(obj).__name__}")


def _single_thread(fn):
    """One sample through a small MLP: torch's intra-op threads only add latency (several
    ms on a loaded 2-core machine instead of < 1 ms), so predict on one thread."""
    import torch

    def run(V):
        n = torch.get_num_threads()
        if n == 1:
            return fn(V)
        torch.set_num_threads(1)
        try:
            return fn(V)
        finally:
            torch.set_num_threads(n)
    return run
