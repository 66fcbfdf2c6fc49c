"""Figures mirroring the paper's (matplotlib; pyvista for 3-D views).

Each area keeps its ``plot_*`` functions in a submodule of this package
(``parmslab.plot.actuator``, ``parmslab.plot.circuit``, ...); all public
``plot_*`` names are re-exported here, so ``from parmslab.plot import plot_x``
works for every area. Compute and plot stay apart: these functions only draw
results that the compute modules return.
"""

from __future__ import annotations

import importlib
import pkgutil

__all__: list[str] = []

for _m in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
    if _m.name.startswith("_"):
        continue
    _mod = importlib.import_module(f"{__name__}.{_m.name}")
    for _name in getattr(_mod, "__all__", [n for n in dir(_mod) if n.startswith("plot_")]):
        globals()[_name] = getattr(_mod, _name)
        __all__.append(_name)

del importlib, pkgutil
