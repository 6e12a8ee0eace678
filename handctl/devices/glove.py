"""Drivers of the 44-channel stretch-sensing glove, over a serial port or USB bulk transfers.

Both speak the framed protocol of :mod:`handctl.devices.glove_protocol` (``docs/glove_protocol.md``)
and share one device implementation, :class:`GloveDevice`, over a small transport interface
(:class:`GloveTransport`: open, close, read with a timeout, write). :class:`SerialTransport` uses
pyserial, :class:`UsbTransport` pyusb (with libusb from ``libusb_package`` when installed).

Timestamps: a sample's ``stamp_ns`` is the glove's own clock (µs since it powered up, times
1000); the reading's ``log_time_ns`` is the host clock read right after the transport returned
the bytes that completed the frame. Frames completed by the same read share that time, so host
minus device time is the transport latency plus a positive delay: the lower envelope of
``log_time_ns - stamp_ns`` over a take estimates the clock offset, and a restart of the glove
(``clock_info()["epoch"]`` changes) starts a new device epoch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any, ClassVar, Protocol

from handctl.config.fields import doc_field
from handctl.devices.base import Device, DeviceConfig, Reading
from handctl.devices.glove_protocol import (
    CRC_SIZE,
    HEADER_SIZE,
    INFO_PAYLOAD_SIZE,
    FrameDecoder,
    FrameType,
    GloveInfo,
    SequenceTracker,
    encode_info_request,
)
from handctl.devices.registry import register_device
from handctl.errors import ConfigError, DeviceError

#: Longest a single read() of the device blocks without data before it hands back control.
POLL_S = 0.1
#: Bytes asked of the transport per read.
READ_SIZE = 4096

UDEV_RULE = (
    'SUBSYSTEM=="usb", ATTRS{{idVendor}}=="{vid:04x}", ATTRS{{idProduct}}=="{pid:04x}", '
    'MODE="0660", TAG+="uaccess"'
)
"""The udev rule that gives the logged-in user access to the glove (docs/glove_protocol.md)."""


# -- configuration ---------------------------------------------------------------------------
@dataclasses.dataclass
class GloveConfig(DeviceConfig):
    """Settings both glove transports share."""

    rate_hz: float = doc_field(60.0, "nominal sample rate, Hz; checked against the glove's INFO")
    channels: int = doc_field(44, "channels per sample; checked against every frame")
    topic: str = doc_field("/glove/raw", "topic of the glove readings")
    frame_id: str = doc_field("glove", "frame id in the message headers")
    timeout_s: float = doc_field(1.0, "seconds without a valid frame before the glove is lost")

    def __post_init__(self) -> None:
        if not 0 < self.rate_hz <= 2000:
            raise ConfigError(f"rate_hz must be in (0, 2000], got {self.rate_hz}")
        if not 1 <= self.channels <= 256:
            raise ConfigError(f"channels must be in [1, 256], got {self.channels}")
        if not 0 < self.timeout_s <= 60:
            raise ConfigError(f"timeout_s must be in (0, 60], got {self.timeout_s}")
        if self.timeout_s * self.rate_hz < 3:
            raise ConfigError(
                f"timeout_s={self.timeout_s} is shorter than 3 sample periods at {self.rate_hz} Hz"
            )


@dataclasses.dataclass
class GloveSerialConfig(GloveConfig):
    """The glove on a serial port (a USB CDC-ACM or FTDI adapter, or a UART)."""

    kind: str = doc_field("glove_serial", "device kind (a key of the device registry)")
    port: str = doc_field("/dev/ttyACM0", "serial port path (handctl devices lists them)")
    baudrate: int = doc_field(921600, "baud rate; >= 230400 for 44 channels at 60 Hz")

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.port:
            raise ConfigError("port: the serial port path is required")
        if self.baudrate <= 0:
            raise ConfigError(f"baudrate must be > 0, got {self.baudrate}")


@dataclasses.dataclass
class GloveUsbConfig(GloveConfig):
    """The glove as a vendor-class USB device with a bulk IN endpoint."""

    kind: str = doc_field("glove_usb", "device kind (a key of the device registry)")
    vendor_id: int = doc_field(0x1209, "USB vendor id (0x1209 is pid.codes; set your glove's)")
    product_id: int = doc_field(0x0001, "USB product id")
    serial_number: str = doc_field("", "USB serial number to pick one glove; empty: the first")
    interface: int = doc_field(0, "USB interface number of the glove's bulk endpoints")
    endpoint_in: int = doc_field(0x81, "address of the bulk IN endpoint (frames from the glove)")
    endpoint_out: int = doc_field(0x01, "address of the bulk OUT endpoint (requests); 0: none")
    packet_size: int = doc_field(64, "max packet size of the IN endpoint, bytes (64 full speed)")
    usb_timeout_s: float = doc_field(0.1, "timeout of one bulk transfer, s")

    def __post_init__(self) -> None:
        super().__post_init__()
        for key, top in (("vendor_id", 0xFFFF), ("product_id", 0xFFFF)):
            if not 0 <= getattr(self, key) <= top:
                raise ConfigError(f"{key} must be in [0, 0xffff], got {getattr(self, key)}")
        if not 0x81 <= self.endpoint_in <= 0x8F:
            raise ConfigError(
                f"endpoint_in must be an IN address 0x81..0x8f, got {self.endpoint_in:#x}"
            )
        if self.endpoint_out and not 0x01 <= self.endpoint_out <= 0x0F:
            raise ConfigError(
                f"endpoint_out must be an OUT address 0x01..0x0f or 0, got {self.endpoint_out}"
            )
        if self.packet_size not in (8, 16, 32, 64, 512, 1024):
            raise ConfigError(f"packet_size must be a USB bulk packet size, got {self.packet_size}")
        if not 0 < self.usb_timeout_s <= 1.0:
            raise ConfigError(f"usb_timeout_s must be in (0, 1], got {self.usb_timeout_s}")


# -- transports ------------------------------------------------------------------------------
class GloveTransport(Protocol):
    """A byte pipe to the glove. Every failure raises DeviceError with a one-line message."""

    description: str

    def open(self) -> None:
        """Open the link."""

    def close(self) -> None:
        """Close the link; safe to call twice."""

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        """Up to ``max_bytes`` received bytes; ``b""`` when none came within ``timeout_s``."""

    def write(self, data: bytes) -> None:
        """Send ``data`` to the glove (a no-op on a link that cannot send)."""


class SerialTransport:
    """The glove on a serial port, through pyserial.

    Parameters
    ----------
    name : str
        Device name, for messages.
    port : str
        Port path.
    baudrate : int
        Baud rate (ignored by USB CDC-ACM adapters and pseudo-terminals).
    """

    #: pyserial's own read timeout; reads loop on it up to the timeout they are given.
    POLL_S = 0.02

    def __init__(self, name: str, port: str, baudrate: int) -> None:
        self.name = name
        self.port = port
        self.baudrate = baudrate
        self.description = f"serial port {port}"
        self._serial: Any = None

    def open(self) -> None:
        import serial

        try:
            self._serial = serial.Serial(
                self.port, self.baudrate, timeout=self.POLL_S, write_timeout=1.0, exclusive=True
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceError(self._open_message(exc)) from None

    def _open_message(self, exc: BaseException) -> str:
        code = getattr(exc, "errno", None)
        where = f"{self.name}: cannot open glove on serial port {self.port}"
        if code == errno.ENOENT:
            return f"{where}: no such port (is the glove plugged in? `handctl devices` lists ports)"
        if code == errno.EACCES:
            return (
                f"{where}: permission denied (add your user to the 'dialout' group: "
                "sudo usermod -aG dialout $USER, then log in again)"
            )
        if code in (errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK):
            return f"{where}: port busy (another program has it open)"
        return f"{where}: {exc}"

    def close(self) -> None:
        ser, self._serial = self._serial, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def _lost(self, exc: BaseException) -> DeviceError:
        return DeviceError(
            f"{self.name}: glove on serial port {self.port} lost (unplugged?): {exc}"
        )

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        import serial

        ser = self._serial
        if ser is None:
            raise DeviceError(f"{self.name}: serial port {self.port} is not open")
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                waiting = ser.in_waiting
                if waiting:
                    return bytes(ser.read(min(waiting, max_bytes)))
                first = ser.read(1)
                if first:
                    rest = min(ser.in_waiting, max_bytes - 1)
                    return bytes(first) + (bytes(ser.read(rest)) if rest > 0 else b"")
                if time.monotonic() >= deadline:
                    return b""
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            # TypeError/AttributeError: pyserial's fd went away under it (closed by unplug).
            raise self._lost(exc) from None

    def write(self, data: bytes) -> None:
        import serial

        if self._serial is None:
            raise DeviceError(f"{self.name}: serial port {self.port} is not open")
        try:
            self._serial.write(data)
        except (serial.SerialException, OSError) as exc:
            raise self._lost(exc) from None


def _libusb_backend() -> Any:
    try:
        import libusb_package
    except ImportError:
        return None  # pyusb's own search for a system libusb
    return libusb_package.get_libusb1_backend()


def _pyusb_find(**kwargs: Any) -> Iterable[Any]:
    """``usb.core.find(find_all=True, ...)`` with the libusb backend of ``libusb_package``."""
    import usb.core

    return usb.core.find(find_all=True, backend=_libusb_backend(), **kwargs)


def _pyusb_dispose(device: Any) -> None:
    import usb.util

    usb.util.dispose_resources(device)


class UsbTransport:
    """The glove as a USB device with bulk endpoints, through pyusb.

    Parameters
    ----------
    name : str
        Device name, for messages.
    vendor_id, product_id : int
        USB ids.
    serial_number : str
        Serial number to match; empty matches any.
    interface : int
        Interface holding the endpoints (claimed by pyusb on the first transfer).
    endpoint_in, endpoint_out : int
        Bulk endpoint addresses; ``endpoint_out`` 0 means the glove takes no requests.
    packet_size : int
        Max packet size of the IN endpoint; reads ask for whole packets.
    transfer_timeout_s : float
        Timeout of one bulk transfer, s.
    read_size : int
        Bytes asked for per transfer, rounded up to whole packets: about one frame, because
        pyusb discards what a transfer received when it times out.
    find : callable, optional
        ``find(idVendor=, idProduct=) -> iterable of devices``; default pyusb's ``find``.
    dispose : callable, optional
        Releases a device on close; default ``usb.util.dispose_resources``.
    """

    def __init__(
        self,
        name: str,
        vendor_id: int,
        product_id: int,
        *,
        serial_number: str = "",
        interface: int = 0,
        endpoint_in: int = 0x81,
        endpoint_out: int = 0x01,
        packet_size: int = 64,
        transfer_timeout_s: float = 0.1,
        read_size: int = 256,
        find: Callable[..., Iterable[Any]] | None = None,
        dispose: Callable[[Any], None] | None = None,
    ) -> None:
        self.name = name
        self.vendor_id, self.product_id = vendor_id, product_id
        self.serial_number = serial_number
        self.interface = interface
        self.endpoint_in, self.endpoint_out = endpoint_in, endpoint_out
        self.packet_size = packet_size
        self.read_size = read_size
        self.transfer_timeout_s = transfer_timeout_s
        self._find = find or _pyusb_find
        self._dispose = dispose or _pyusb_dispose
        ids = f"{vendor_id:04x}:{product_id:04x}"
        self.ids = ids + (f" (serial {serial_number})" if serial_number else "")
        self.description = f"USB device {self.ids}"
        self._device: Any = None

    # -- messages ----------------------------------------------------------------------------
    def _permission(self) -> DeviceError:
        rule = UDEV_RULE.format(vid=self.vendor_id, pid=self.product_id)
        return DeviceError(
            f"{self.name}: permission denied on USB device {self.ids}; add the udev rule "
            f"'{rule}' to /etc/udev/rules.d/99-handctl-glove.rules, run "
            "'sudo udevadm control --reload-rules && sudo udevadm trigger' and replug the glove "
            "(docs/glove_protocol.md, USB permissions)"
        )

    def _error(self, exc: BaseException, doing: str) -> DeviceError:
        code = getattr(exc, "errno", None)
        if code == errno.EACCES:
            return self._permission()
        if code == errno.ENODEV:
            return DeviceError(f"{self.name}: glove on USB device {self.ids} lost (unplugged?)")
        return DeviceError(f"{self.name}: USB device {self.ids}: {doing} failed: {exc}")

    # -- transport ---------------------------------------------------------------------------
    def open(self) -> None:
        import usb.core

        try:
            found = list(self._find(idVendor=self.vendor_id, idProduct=self.product_id))
        except usb.core.NoBackendError:
            raise DeviceError(
                f"{self.name}: no libusb backend for pyusb; install libusb-package "
                "(pip install libusb-package) or the system's libusb-1.0"
            ) from None
        except usb.core.USBError as exc:
            raise self._error(exc, "enumeration") from None
        device = None
        for candidate in found:
            if not self.serial_number or self._serial_of(candidate) == self.serial_number:
                device = candidate
                break
        if device is None:
            raise DeviceError(
                f"{self.name}: no USB device {self.ids} found "
                "(is the glove plugged in? `handctl devices` lists USB devices)"
            )
        try:
            with contextlib.suppress(NotImplementedError):
                if device.is_kernel_driver_active(self.interface):
                    device.detach_kernel_driver(self.interface)
            try:
                device.get_active_configuration()
            except usb.core.USBError as exc:
                if getattr(exc, "errno", None) in (errno.EACCES, errno.ENODEV):
                    raise
                device.set_configuration()  # not configured yet
        except usb.core.USBError as exc:
            raise self._error(exc, "configuration") from None
        self._device = device

    def _serial_of(self, device: Any) -> str | None:
        import usb.core

        try:
            return device.serial_number
        except usb.core.USBError as exc:
            raise self._error(exc, "reading the serial number") from None
        except ValueError:
            # pyusb: "The device has no langid (permission issue, ...)": strings are unreadable
            # without access to the device, which is nearly always the reason.
            raise self._permission() from None

    def close(self) -> None:
        device, self._device = self._device, None
        if device is not None:
            with contextlib.suppress(Exception):
                self._dispose(device)

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        import usb.core

        device = self._device
        if device is None:
            raise DeviceError(f"{self.name}: USB device {self.ids} is not open")
        packets = max(1, -(-min(max_bytes, self.read_size) // self.packet_size))
        timeout_ms = max(1, round(min(timeout_s, self.transfer_timeout_s) * 1000))
        try:
            data = device.read(self.endpoint_in, packets * self.packet_size, timeout_ms)
        except usb.core.USBTimeoutError:
            return b""
        except usb.core.USBError as exc:
            raise self._error(exc, "bulk read") from None
        return bytes(data)

    def write(self, data: bytes) -> None:
        import usb.core

        if self._device is None:
            raise DeviceError(f"{self.name}: USB device {self.ids} is not open")
        if not self.endpoint_out:
            return
        try:
            timeout_ms = max(1, round(self.transfer_timeout_s * 1000))
            self._device.write(self.endpoint_out, data, timeout_ms)
        except usb.core.USBError as exc:
            raise self._error(exc, "bulk write") from None


# -- the device --------------------------------------------------------------------------------
class GloveDevice(Device):
    """The glove over any :class:`GloveTransport`; subclasses say which transport.

    ``connect`` opens the transport, asks for an INFO frame and waits up to ``timeout_s`` for the
    first valid frame; ``read`` returns the samples of every frame completed by the bytes that
    arrived (an empty list after :data:`POLL_S` without one, so a recorder can stop), and raises
    DeviceError once ``timeout_s`` has passed without a valid frame, or when the link is lost.
    Counters survive reconnects (:meth:`stats`).
    """

    config_class: ClassVar[type[DeviceConfig]] = GloveConfig

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        cfg: GloveConfig = self.config  # type: ignore[assignment]
        self._decoder = FrameDecoder(max_payload=max(4 * cfg.channels, INFO_PAYLOAD_SIZE))
        self._sequence = SequenceTracker()
        self._transport: GloveTransport | None = None
        self._info: GloveInfo | None = None
        self._pending: list[Reading] = []
        self._sample_class: Any = None
        self._last_frame_s = 0.0
        self._counts = {"samples": 0, "info_frames": 0, "other_frames": 0, "connects": 0}

    # -- for subclasses ----------------------------------------------------------------------
    def _make_transport(self) -> GloveTransport:
        raise NotImplementedError

    # -- Device ------------------------------------------------------------------------------
    def topics(self) -> dict[str, type]:
        from handctl.session.samples import GloveSample

        cfg: GloveConfig = self.config  # type: ignore[assignment]
        return {cfg.topic: GloveSample}

    def _connect(self) -> None:
        # Imported here, not on the first frame, so that the import's delay is not charged to
        # the acquisition time of the first samples.
        from handctl.session.samples import GloveSample

        self._sample_class = GloveSample
        cfg: GloveConfig = self.config  # type: ignore[assignment]
        transport = self._make_transport()
        transport.open()
        self._transport = transport
        self._decoder.reset()
        self._pending = []
        self._counts["connects"] += 1
        try:
            transport.write(encode_info_request())
            start = self._last_frame_s = time.monotonic()
            frames_before = self._decoder.frames
            info_before = self._counts["info_frames"]
            # Connected once the glove has answered the INFO request (its channels and rate are
            # checked against the config then); samples already in flight may come first.
            while self._counts["info_frames"] == info_before:
                if time.monotonic() - start > cfg.timeout_s:
                    if self._decoder.frames == frames_before:
                        raise DeviceError(
                            f"{self.name}: no valid glove frame on {transport.description} "
                            f"within {cfg.timeout_s:g} s of opening it (wrong port or baud rate, "
                            "or not a handctl glove? see docs/glove_protocol.md)"
                        )
                    raise DeviceError(
                        f"{self.name}: the glove on {transport.description} sends samples but "
                        f"did not answer the INFO request within {cfg.timeout_s:g} s (see "
                        "docs/glove_protocol.md)"
                    )
                self._pending.extend(self._receive(transport, POLL_S))
        except BaseException:
            self._transport = None
            transport.close()
            raise

    def _read(self) -> Sequence[Reading]:
        if self._pending:
            out, self._pending = self._pending, []
            return out
        transport = self._transport
        assert transport is not None
        cfg: GloveConfig = self.config  # type: ignore[assignment]
        poll_end = time.monotonic() + POLL_S
        while True:
            readings = self._receive(transport, POLL_S)
            if readings:
                return readings
            now = time.monotonic()
            if now - self._last_frame_s > cfg.timeout_s:
                d = self._decoder
                raise DeviceError(
                    f"{self.name}: no valid frame from the glove on {transport.description} for "
                    f"{cfg.timeout_s:g} s (crc errors {d.crc_errors}, bytes skipped "
                    f"{d.bytes_skipped})"
                )
            if now >= poll_end:
                return []

    def _disconnect(self) -> None:
        transport, self._transport = self._transport, None
        self._pending = []
        if transport is not None:
            transport.close()

    # -- frames to readings ------------------------------------------------------------------
    def _receive(self, transport: GloveTransport, timeout_s: float) -> list[Reading]:
        """Read once and turn the frames it completes into readings."""
        chunk = transport.read(READ_SIZE, timeout_s)
        arrived_ns = self.context.clock.now_ns()
        if not chunk:
            return []
        frames = self._decoder.feed(chunk)
        if not frames:
            return []
        cfg: GloveConfig = self.config  # type: ignore[assignment]
        self._last_frame_s = time.monotonic()
        out: list[Reading] = []
        for frame in frames:
            if frame.type == FrameType.SAMPLE:
                channels = frame.channels()
                if channels.size != cfg.channels:
                    raise DeviceError(
                        f"{self.name}: the glove on {transport.description} sends "
                        f"{channels.size} channels, the config says channels = {cfg.channels}"
                    )
                if self._sequence.update(frame.sequence, frame.device_time_us) == "duplicate":
                    continue
                self._counts["samples"] += 1
                sample = self._sample_class(
                    stamp_ns=frame.device_time_us * 1000,
                    frame_id=cfg.frame_id,
                    sequence=frame.sequence,
                    channels=channels,
                )
                out.append(Reading(cfg.topic, sample, arrived_ns))
            elif frame.type == FrameType.INFO:
                self._on_info(frame.info(), transport)
            else:
                self._counts["other_frames"] += 1
        return out

    def _on_info(self, info: GloveInfo, transport: GloveTransport) -> None:
        cfg: GloveConfig = self.config  # type: ignore[assignment]
        self._counts["info_frames"] += 1
        if info.channels != cfg.channels:
            raise DeviceError(
                f"{self.name}: the glove on {transport.description} has {info.channels} "
                f"channels, the config says channels = {cfg.channels}"
            )
        if abs(info.rate_hz - cfg.rate_hz) > 0.01 * cfg.rate_hz:
            raise DeviceError(
                f"{self.name}: the glove on {transport.description} samples at "
                f"{info.rate_hz:g} Hz, the config says rate_hz = {cfg.rate_hz:g}"
            )
        if self._info is not None and info.boot_id != self._info.boot_id:
            self._sequence.restart()  # power cycle: clock and sequence start again
        self._info = info

    # -- what the recorder reads -------------------------------------------------------------
    @property
    def info(self) -> GloveInfo | None:
        """What the glove last said about itself (None before its first INFO frame)."""
        return self._info

    def stats(self) -> dict[str, int]:
        """Counters since the device was built: frames, errors survived, samples lost."""
        seq = self._sequence
        return {
            **self._decoder.stats(),
            **self._counts,
            "dropped": seq.dropped,
            "duplicates": seq.duplicates,
            "restarts": seq.restarts,
        }

    def clock_info(self) -> dict[str, Any]:
        """How to read ``stamp_ns``: the glove's clock, µs since power-up, one epoch per boot."""
        return {
            "source": "device",
            "clock": "glove clock since power-up",
            "tick_hz": self._info.clock_hz if self._info else 1_000_000,
            "epoch": self._sequence.restarts,
            "boot_id": self._info.boot_id if self._info else None,
        }

    def session_metadata(self) -> dict[str, dict[str, Any]]:
        """The glove's INFO (firmware, serial number, rates) once it has sent one."""
        if self._info is None:
            return {}
        return {f"glove_info/{self.name}": self._info.as_dict()}


@register_device("glove_serial")
class GloveSerial(GloveDevice):
    """The glove on a serial port."""

    config_class = GloveSerialConfig

    def _make_transport(self) -> GloveTransport:
        cfg: GloveSerialConfig = self.config  # type: ignore[assignment]
        return SerialTransport(self.name, cfg.port, cfg.baudrate)


@register_device("glove_usb")
class GloveUsb(GloveDevice):
    """The glove as a USB bulk device."""

    config_class = GloveUsbConfig

    def _make_transport(self) -> GloveTransport:
        cfg: GloveUsbConfig = self.config  # type: ignore[assignment]
        return UsbTransport(
            self.name,
            cfg.vendor_id,
            cfg.product_id,
            serial_number=cfg.serial_number,
            interface=cfg.interface,
            endpoint_in=cfg.endpoint_in,
            endpoint_out=cfg.endpoint_out,
            packet_size=cfg.packet_size,
            transfer_timeout_s=cfg.usb_timeout_s,
            read_size=HEADER_SIZE + 4 * cfg.channels + CRC_SIZE,
            find=_pyusb_find,
            dispose=_pyusb_dispose,
        )
