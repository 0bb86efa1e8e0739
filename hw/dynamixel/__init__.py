"""Dynamixel X-series output: puppet files, DOF-to-tick mapping, and the bus adapter.

``dynamixel_sdk`` is imported only by :mod:`hw.dynamixel.sdk_bus`, and only when a bus opens.
"""

from hw.dynamixel.bus import BusError, BusStats, ServoBus, ServoReading, Telemetry
from hw.dynamixel.portlock import PortBusyError
from hw.dynamixel.puppet_file import Puppet, PuppetFileError, ServoSpec, load_puppet

__all__ = [
    "BusError", "BusStats", "PortBusyError", "Puppet", "PuppetFileError", "ServoBus", "ServoReading",
    "ServoSpec", "Telemetry", "load_puppet",
]
