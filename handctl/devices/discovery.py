"""What is plugged in: serial ports, USB devices, RealSense cameras, and the device kinds.

Behind ``handctl devices``. Every listing returns its items plus a one-line note when it could
not look (an optional package missing, no USB backend), never an exception: a user asking what
is connected should get an answer for every part that works.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

from handctl.config.fields import field_doc


@dataclasses.dataclass
class Listing:
    """One section of the discovery: what was found and, when the section could not be
    looked at (or only partly), why."""

    items: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    note: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"items": self.items, "note": self.note}


def _hex4(value: int | None) -> str | None:
    return None if value is None else f"{value:04x}"


def list_serial_ports() -> Listing:
    """Serial ports (pyserial's ``list_ports``): device, description, vid:pid, serial number."""
    try:
        from serial.tools import list_ports
    except ImportError:
        return Listing(note="serial ports: needs pyserial (pip install pyserial)")
    items = []
    for port in sorted(list_ports.comports(), key=lambda p: p.device):
        vid, pid = _hex4(port.vid), _hex4(port.pid)
        items.append(
            {
                "device": port.device,
                "description": None if port.description in ("", "n/a") else port.description,
                "vid_pid": f"{vid}:{pid}" if vid and pid else None,
                "serial_number": port.serial_number,
                "manufacturer": port.manufacturer,
                "location": port.location,
            }
        )
    return Listing(items)


def usb_backend() -> tuple[Any, str | None]:
    """The libusb backend for pyusb: ``libusb_package``'s when installed, else pyusb's default
    (None, which pyusb resolves itself); plus a note when pyusb is missing."""
    try:
        import usb.core  # noqa: F401
    except ImportError:
        return None, "USB devices: needs pyusb (pip install pyusb libusb-package)"
    try:
        import libusb_package
    except ImportError:
        return None, None
    return libusb_package.get_libusb1_backend(), None


def _usb_string(device: Any, attribute: str) -> str | None:
    # Strings need the device opened; without permission (no udev rule) pyusb raises one of
    # ValueError, USBError or NotImplementedError depending on the backend and the device.
    try:
        value = getattr(device, attribute)
    except Exception:
        return None
    return str(value) if value else None


def list_usb_devices() -> Listing:
    """USB devices (pyusb): vid:pid, manufacturer and product when readable, bus and address."""
    backend, note = usb_backend()
    if note is not None:
        return Listing(note=note)
    import usb.core

    try:
        found = list(usb.core.find(find_all=True, backend=backend))
    except usb.core.NoBackendError:
        return Listing(
            note="USB devices: no libusb backend found (pip install libusb-package, or install "
            "the system libusb-1.0)"
        )
    except (usb.core.USBError, OSError) as exc:
        return Listing(note=f"USB devices: cannot list: {exc}")
    items = []
    unreadable = 0
    for dev in found:
        manufacturer = _usb_string(dev, "manufacturer")
        product = _usb_string(dev, "product")
        if manufacturer is None and product is None:
            unreadable += 1
        items.append(
            {
                "vid_pid": f"{dev.idVendor:04x}:{dev.idProduct:04x}",
                "manufacturer": manufacturer,
                "product": product,
                "serial_number": _usb_string(dev, "serial_number"),
                "bus": getattr(dev, "bus", None),
                "address": getattr(dev, "address", None),
            }
        )
    items.sort(key=lambda d: (d["bus"] or 0, d["address"] or 0))
    note = None
    if unreadable:
        note = (
            f"{unreadable} USB device(s) without readable names (no permission to open them; "
            "see the udev rule in docs/glove_protocol.md)"
        )
    return Listing(items, note)


def list_realsense() -> Listing:
    """RealSense cameras (the ``realsense`` extra): name, serial, firmware, USB type."""
    try:
        from handctl.devices import realsense
    except ImportError:
        return Listing(note="RealSense cameras: support is not installed in this handctl")
    lister = getattr(realsense, "list_realsense_devices", None)
    if lister is None:
        return Listing(note="RealSense cameras: this handctl cannot list cameras")
    try:
        result = lister()
    except Exception as exc:  # a driver stack that fails must not hide the other sections
        return Listing(note=f"RealSense cameras: {exc}")
    items, note = result if isinstance(result, tuple) else (result, None)
    if note is None:
        note = getattr(realsense, "realsense_unavailable_reason", lambda: None)()
    return Listing([dict(d) for d in items], note)


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    text = str(tp).replace("typing.", "")
    return text


def device_kind_docs() -> list[dict[str, Any]]:
    """Every registered device kind with its class, its summary and each config field's name,
    type, default and documentation."""
    from handctl.devices.registry import device_kinds

    out = []
    for kind, cls in device_kinds().items():
        config = cls.config_class
        hints = typing.get_type_hints(config)
        fields = []
        for f in dataclasses.fields(config):
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:
                default = None
            fields.append(
                {
                    "name": f.name,
                    "type": _type_name(hints.get(f.name, f.type)),
                    "default": _jsonable(default),
                    "doc": field_doc(f),
                }
            )
        doc = (cls.__doc__ or "").strip().splitlines()
        out.append(
            {
                "kind": kind,
                "class": f"{cls.__module__}.{cls.__qualname__}",
                "summary": doc[0] if doc else "",
                "live": not _ends_by_itself(cls),
                "fields": fields,
            }
        )
    return out


def _ends_by_itself(cls: type) -> bool:
    value = getattr(cls, "ends_by_itself", False)
    return value if isinstance(value, bool) else False


def _jsonable(value: Any) -> Any:
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _jsonable(dataclasses.asdict(value))
    return str(value)


def probe_bno055_port(port: str, *, baudrate: int = 115200, timeout_s: float = 1.0) -> dict:
    """Ask the BNO055 on ``port`` who it is: chip ids, software revision, calibration status,
    self-test result, operating mode (a JSON-able dict).

    Raises
    ------
    DeviceError
        When the port cannot be opened or no BNO055 answers there (one line naming the port).
    """
    from handctl.devices.bno055 import probe_bno055

    info = probe_bno055(port, baudrate=baudrate, timeout_s=timeout_s)
    as_dict = getattr(info, "as_dict", None)
    return _jsonable(as_dict() if callable(as_dict) else info)


def discover(*, serial: bool = True, usb: bool = True, realsense: bool = True) -> dict:
    """All sections of the discovery as JSON-able dicts (``{section: {items, note}}``)."""
    out: dict[str, dict[str, Any]] = {}
    if serial:
        out["serial_ports"] = list_serial_ports().to_dict()
    if usb:
        out["usb_devices"] = list_usb_devices().to_dict()
    if realsense:
        out["realsense_cameras"] = list_realsense().to_dict()
    return out
