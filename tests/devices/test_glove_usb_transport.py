"""The glove's USB bulk transport and device, against a fake with pyusb's Device interface."""

from __future__ import annotations

import errno
from array import array
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import pytest
import usb.core

from handctl.devices import glove
from handctl.devices.base import DeviceContext
from handctl.devices.glove import GloveUsb, GloveUsbConfig, UsbTransport
from handctl.devices.glove_protocol import (
    FrameDecoder,
    FrameType,
    GloveInfo,
    encode_info,
    encode_sample,
)
from handctl.errors import DeviceError
from handctl.recording.clock import RecordingClock

VID, PID = 0x1209, 0xA0C1


class FakeUsbGlove:
    """Stands in for ``usb.core.Device``: bulk IN chunks queued by the test, then a fault."""

    def __init__(
        self,
        chunks: Iterable[bytes] = (),
        *,
        serial: str = "GL-1",
        then: BaseException | None = None,
        open_error: BaseException | None = None,
        kernel_driver: bool = False,
        configured: bool = True,
    ) -> None:
        self.idVendor, self.idProduct = VID, PID
        self._serial = serial
        self.chunks = list(chunks)
        self.then = then
        self.open_error = open_error
        self.kernel_driver = kernel_driver
        self.configured = configured
        self.reads: list[tuple[int, int, int]] = []
        self.written: list[tuple[int, bytes]] = []
        self.detached = False
        self.disposed = False

    @property
    def serial_number(self) -> str:
        if self.open_error is not None:
            raise self.open_error
        return self._serial

    def is_kernel_driver_active(self, interface: int) -> bool:
        return self.kernel_driver

    def detach_kernel_driver(self, interface: int) -> None:
        self.detached = True
        self.kernel_driver = False

    def get_active_configuration(self) -> object:
        if self.open_error is not None:
            raise self.open_error
        if not self.configured:
            raise usb.core.USBError("Configuration not set", errno=None)
        return object()

    def set_configuration(self) -> None:
        self.configured = True

    def read(self, endpoint: int, size: int, timeout: int) -> array:
        self.reads.append((endpoint, size, timeout))
        if self.chunks:
            chunk = self.chunks.pop(0)
            assert len(chunk) <= size
            return array("B", chunk)
        if self.then is not None:
            raise self.then
        raise usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)

    def write(self, endpoint: int, data: bytes, timeout: int) -> int:
        self.written.append((endpoint, bytes(data)))
        return len(data)


def finder(*devices: FakeUsbGlove) -> Callable[..., list[FakeUsbGlove]]:
    def find(**match: Any) -> list[FakeUsbGlove]:
        wanted = (match["idVendor"], match["idProduct"])
        return [d for d in devices if (d.idVendor, d.idProduct) == wanted]

    return find


def transport(*devices: FakeUsbGlove, serial: str = "", **kw: Any) -> UsbTransport:
    return UsbTransport(
        "glove", VID, PID, serial_number=serial, find=finder(*devices),
        dispose=lambda d: setattr(d, "disposed", True), **kw,
    )  # fmt: skip


def packets(data: bytes, size: int = 64) -> list[bytes]:
    return [data[i : i + size] for i in range(0, len(data), size)]


def test_reads_whole_packets_and_returns_bytes() -> None:
    frame = encode_sample(5, 1234, np.arange(44, dtype=np.float32))
    fake = FakeUsbGlove(packets(frame))
    t = transport(fake, read_size=len(frame))
    t.open()
    got = b""
    while len(got) < len(frame):
        got += t.read(4096, 0.05)
    assert got == frame
    # 198 bytes rounded up to whole 64-byte packets; timeout in ms; the IN endpoint.
    assert {r[:2] for r in fake.reads} == {(0x81, 256)}
    assert fake.reads[0][2] == 50
    assert t.read(4096, 0.05) == b""  # a USB timeout is no data, not an error
    t.write(b"\x01\x02")
    assert fake.written == [(0x01, b"\x01\x02")]
    t.close()
    assert fake.disposed


def test_picks_the_glove_by_serial_number_and_configures_it() -> None:
    other = FakeUsbGlove(serial="GL-1")
    wanted = FakeUsbGlove(serial="GL-2", kernel_driver=True, configured=False)
    t = transport(other, wanted, serial="GL-2")
    t.open()
    assert wanted.detached and wanted.configured
    t.read(64, 0.01)
    assert wanted.reads and not other.reads


def test_device_not_found_names_vid_pid() -> None:
    with pytest.raises(DeviceError, match=r"glove: no USB device 1209:a0c1 found"):
        transport().open()
    with pytest.raises(DeviceError, match=r"1209:a0c1 \(serial GL-9\) found"):
        transport(FakeUsbGlove(serial="GL-1"), serial="GL-9").open()


@pytest.mark.parametrize(
    "error",
    [usb.core.USBError("Access denied (insufficient permissions)", errno=errno.EACCES),
     ValueError("The device has no langid (permission issue, no string descriptors supported)")],
)  # fmt: skip
def test_permission_denied_says_how_to_fix_it(error: BaseException) -> None:
    t = transport(FakeUsbGlove(open_error=error), serial="GL-1")
    with pytest.raises(DeviceError) as info:
        t.open()
    message = str(info.value)
    assert "\n" not in message
    assert "permission denied on USB device 1209:a0c1" in message
    assert 'ATTRS{idVendor}=="1209", ATTRS{idProduct}=="a0c1"' in message
    assert "udevadm" in message and "docs/glove_protocol.md" in message


def test_unplug_during_read_is_a_device_error() -> None:
    fake = FakeUsbGlove([b"\x00" * 8], then=usb.core.USBError("No such device", errno=errno.ENODEV))
    t = transport(fake)
    t.open()
    assert t.read(64, 0.01) == b"\x00" * 8
    with pytest.raises(DeviceError, match=r"glove on USB device 1209:a0c1 lost \(unplugged\?\)"):
        t.read(64, 0.01)


def test_other_transfer_errors_name_the_operation() -> None:
    fake = FakeUsbGlove(then=usb.core.USBError("Pipe error", errno=errno.EPIPE))
    t = transport(fake)
    t.open()
    with pytest.raises(DeviceError, match=r"bulk read failed: .*Pipe error"):
        t.read(64, 0.01)


def test_glove_usb_device_end_to_end(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(4)
    values = rng.uniform(10, 40, (6, 44)).astype(np.float32)
    info = GloveInfo((2, 0, 1), 44, 60.0, 1_000_000, 77, "GL-USB")
    wire = encode_info(0, 5_000, info) + b"".join(
        encode_sample(k, 10_000 + k * 16_667, values[k]) for k in range(6) if k != 3
    )
    fake = FakeUsbGlove(packets(wire), then=usb.core.USBError("gone", errno=errno.ENODEV))
    monkeypatch.setattr(glove, "_pyusb_find", finder(fake))
    monkeypatch.setattr(glove, "_pyusb_dispose", lambda d: setattr(d, "disposed", True))
    config = GloveUsbConfig(vendor_id=VID, product_id=PID, timeout_s=0.5)
    device = GloveUsb("glove", config, DeviceContext(clock=RecordingClock()))
    device.connect()
    # The driver asked for an INFO frame on the OUT endpoint.
    (endpoint, request), = fake.written  # fmt: skip
    assert endpoint == 0x01
    assert FrameDecoder(max_payload=0).feed(request)[0].type == FrameType.INFO_REQUEST
    samples = []
    with pytest.raises(DeviceError, match="unplugged"):
        while True:
            samples += [r.sample for r in device.read()]
    device.disconnect()
    assert fake.disposed
    assert [s.sequence for s in samples] == [0, 1, 2, 4, 5]
    assert [s.stamp_ns for s in samples] == [(10_000 + k * 16_667) * 1000 for k in (0, 1, 2, 4, 5)]
    for sample, k in zip(samples, (0, 1, 2, 4, 5), strict=True):
        np.testing.assert_array_equal(sample.channels, values[k])
    assert device.info == info
    stats = device.stats()
    assert stats["dropped"] == 1 and stats["samples"] == 5 and stats["crc_errors"] == 0
