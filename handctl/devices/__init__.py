"""Devices behind one interface (:class:`~handctl.devices.base.Device`) and one registry."""

from handctl.devices.base import Device, DeviceConfig, DeviceContext, Reading
from handctl.devices.registry import create_device, device_kinds, register_device

__all__ = [
    "Device",
    "DeviceConfig",
    "DeviceContext",
    "Reading",
    "create_device",
    "device_kinds",
    "register_device",
]
