"""Both panels on one page with a device selector (:class:`LabPanel`)."""

from __future__ import annotations

from typing import Optional

import numpy as np

from ..geometry import ArrayGeometry
from .common import DEFAULT_URL, _html_status, _short, _Shown
from .components import lab_predictor
from .link import DeviceLink
from .sketch import TargetSketch
from .voltage_panel import VoltagePanel


class LabPanel(_Shown):
    """Voltage sliders and target sketch on one page, with a device selector.

    Parameters
    ----------
    geometry : ArrayGeometry
        The array.
    predictor, fem, inverse, shapes, device_factory, measure :
        Injectable components (see the module docstring); defaults are the real ones.
    device_url : str
        Initial device (``"virtual"`` by default).
    view : str
        3-D backend for both panels.
    dwell : float
        Row time of the frames, s.

    Examples
    --------
    >>> import numpy as np
    >>> lab = LabPanel(predictor=lambda V: np.zeros((20, 20)), inverse=lambda t, m: np.zeros((6, 6)),
    ...                shapes={}, fem=lambda V: np.zeros((20, 20)), view="none")
    >>> lab.voltage.link is lab.sketch.link
    True
    """

    DEVICES = ("virtual", "parmssim://?unit=2&timescale=400", "socket://127.0.0.1:5555", "/dev/ttyACM0")

    def __init__(self, geometry: Optional[ArrayGeometry] = None, predictor=None, fem=None, inverse=None,
                 shapes: Optional[dict] = None, device_factory=None, measure=None,
                 device_url: str = DEFAULT_URL, n: int = 20, view: str = "auto", dwell: float = 3.0,
                 zlim: float = 15.0, cells: int = 10) -> None:
        import ipywidgets as w

        g = geometry or ArrayGeometry()
        if predictor is None:
            predictor = lab_predictor(g, n)
        self.predictor = predictor
        self.link = DeviceLink(device_factory, device_url, measure=measure, geometry=g, n=n, dwell=dwell)
        self.voltage = VoltagePanel(g, predictor=predictor, fem=fem, link=self.link, n=n, view=view, zlim=zlim)
        self.sketch = TargetSketch(g, predictor=predictor, inverse=inverse, shapes=shapes, link=self.link,
                                   n=n, view=view, zlim=zlim, cells=cells)
        self.device_box = w.Combobox(value=device_url, options=list(self.DEVICES), description="device",
                                     ensure_option=False, layout=w.Layout(width="380px"))
        self.device_box.add_class("parms-device")
        self.device_box.observe(self._on_device, names="value")
        self.ping_button = w.Button(description="Connect", icon="plug")
        self.ping_button.on_click(lambda _: self.connect())
        self.device_status = w.HTML()
        self.device_status.add_class("parms-device-status")
        self.to_sliders = w.Button(description="Sketch voltages -> sliders", icon="arrow-up")
        self.to_sliders.on_click(lambda _: self.send_to_sliders())
        header = w.HBox([self.device_box, self.ping_button, self.to_sliders, self.device_status])
        self.widget = w.VBox([header, self.voltage.widget, w.HTML("<hr>"), self.sketch.widget])
        self.widget.add_class("parms-lab")

    def _on_device(self, change) -> None:
        try:
            self.link.url = change["new"]
            self.device_status.value = _html_status(f"device: {self.link.url}")
        except ValueError as e:
            self.device_status.value = _html_status(str(e), ok=False)

    def connect(self) -> bool:
        """Open the selected device now; says what happened (True when open)."""
        try:
            dev = self.link.open()
            info = getattr(dev, "info", None)
            self.device_status.value = _html_status(f"connected to {self.link.url}"
                                                    + (f" ({info.rows} x {info.cols}, firmware {info.firmware})"
                                                       if info is not None else ""))
            return True
        except Exception as e:
            self.link.close()
            self.device_status.value = _html_status(f"cannot open {self.link.url}: {_short(e)}", ok=False)
            return False

    def send_to_sliders(self) -> None:
        """Copy the sketch's solved voltages to the sliders."""
        if self.sketch.outcome is None:
            self.device_status.value = _html_status("solve a target first", ok=False)
            return
        self.voltage.set_voltages(np.clip(self.sketch.outcome.V, self.voltage.vmin, self.voltage.vmax))
