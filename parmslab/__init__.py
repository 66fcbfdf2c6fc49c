"""parmslab: an open lab kit for passively addressed robotic morphing surfaces (PARMS).

Stable names (see DESIGN.md): ``ArrayGeometry``, ``FAST`` and the sub-packages
``geometry, laminate, actuator, fem, circuit, scan, dataset, models, control,
align, camera, device, widgets, plot``.

``FAST`` is True when the environment variable ``PARMSLAB_FAST=1`` is set; every
notebook reads it to shrink its work (CI runs the notebooks that way).
"""

from __future__ import annotations

import os

from .geometry import ArrayGeometry
from .laminate import DEFAULT_BETA, Laminate

__version__ = "0.1.0"


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


#: Shrink every notebook and demo (set ``PARMSLAB_FAST=1``).
FAST: bool = _env_flag("PARMSLAB_FAST")

__all__ = ["ArrayGeometry", "Laminate", "DEFAULT_BETA", "FAST", "__version__"]
