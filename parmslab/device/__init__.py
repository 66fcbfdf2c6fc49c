"""Device layer: the PARMS controller protocol, host driver and virtual device.

* :class:`SerialDevice` drives the Arduino Mega firmware (``firmware/``) over any
  pyserial URL: ``/dev/ttyACM0``, ``socket://127.0.0.1:PORT`` (the firmware on a
  simulated ATmega2560, ``firmware/sim``), or ``parmssim://...``.
* :class:`VirtualDevice` is the default device: crossbar circuit -> actuators ->
  sheet shape -> camera, with a seeded unit of non-idealities and time scaling.
* Importing this package registers the ``parmssim://`` URL handler with pyserial.

Every fault is a :class:`DeviceError` that says what happened.

Examples
--------
>>> from parmslab.device import SerialDevice
>>> with SerialDevice("parmssim://?unit=3&timescale=1000&physics=0") as dev:
...     dev.status().floating
True
"""

from __future__ import annotations

import serial as _serial

from .protocol import PROTOCOL_VERSION, DeviceError, WireStep, crc16, decode, encode, frame_steps
from .serial_device import DeviceInfo, DeviceStatus, RunResult, SerialDevice
from .virtual import (IdealPixels, PlateShape, ShapeResult, SimpleCamera, Unit, VirtualDevice,
                      default_shape)

if "parmslab.device" not in _serial.protocol_handler_packages:
    _serial.protocol_handler_packages.append("parmslab.device")

__all__ = ["DeviceError", "SerialDevice", "VirtualDevice", "DeviceInfo", "DeviceStatus", "RunResult",
           "Unit", "IdealPixels", "PlateShape", "ShapeResult", "SimpleCamera", "default_shape",
           "PROTOCOL_VERSION", "WireStep", "crc16", "encode", "decode", "frame_steps"]
