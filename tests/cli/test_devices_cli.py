"""``handctl devices``: listings with notes instead of tracebacks, kinds, the BNO055 probe."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from handctl.cli import devices as devices_cli
from handctl.devices import discovery
from handctl.errors import DeviceError


def app() -> typer.Typer:
    application = typer.Typer()
    devices_cli.register(application)

    @application.callback()
    def root() -> None:
        """handctl (test app)."""

    return application


def invoke(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(app(), ["devices", *args])
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result.exit_code, result.output


def test_listing_has_every_section_as_json() -> None:
    code, out = invoke("--json")
    assert code == 0
    data = json.loads(out)
    assert set(data) == {"serial_ports", "usb_devices", "realsense_cameras"}
    for section in data.values():
        assert isinstance(section["items"], list)
        assert section["note"] is None or "\n" not in section["note"]
    for port in data["serial_ports"]["items"]:
        assert {"device", "description", "vid_pid", "serial_number"} <= set(port)
    for dev in data["usb_devices"]["items"]:
        assert len(dev["vid_pid"]) == 9 and {"bus", "address", "product"} <= set(dev)


def test_missing_optional_parts_say_so_in_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "usb", None)
    monkeypatch.setitem(sys.modules, "usb.core", None)
    monkeypatch.setitem(sys.modules, "serial", None)
    monkeypatch.setitem(sys.modules, "serial.tools", None)
    code, out = invoke()
    assert code == 0
    assert "needs pyusb" in out and "needs pyserial" in out
    assert "Traceback" not in out
    usb = discovery.list_usb_devices()
    assert usb.items == [] and usb.note is not None and "pip install pyusb" in usb.note


def test_kinds_lists_every_registered_kind_with_documented_settings() -> None:
    code, out = invoke("--kinds", "--json")
    assert code == 0
    kinds = {k["kind"]: k for k in json.loads(out)["kinds"]}
    assert {"bno055", "glove_serial", "glove_usb", "sim_imu", "sim_depth_camera"} <= set(kinds)
    assert kinds["bno055"]["live"] and not kinds["sim_imu"]["live"]
    fields = {f["name"]: f for f in kinds["bno055"]["fields"]}
    assert fields["baudrate"]["default"] == 115200 and fields["baudrate"]["type"] == "int"
    # The built-in kinds (other tests register kinds of their own in this process).
    for kind in (k for k in kinds.values() if k["class"].startswith("handctl.")):
        for f in kind["fields"]:
            assert f["doc"], f"{kind['kind']}.{f['name']} has no documentation"
    code, table = invoke("--kinds")
    assert code == 0 and "bno055" in table and "baudrate" in table


def test_probe_reads_the_chip_id_and_calibration_of_an_emulated_bno055(tmp_path: Path) -> None:
    from handctl.emulators.bno055 import Bno055Emulator

    port = tmp_path / "ttyBNO"
    with Bno055Emulator(port) as emulator:
        emulator.wait_until_booted()
        code, out = invoke("--probe", str(port), "--json")
    assert code == 0, out
    info = json.loads(out)["probe"]
    assert info["port"] == str(port)
    assert info["chip_id"] == "0xA0"
    assert "calibration" in info


def test_probe_of_a_missing_port_is_a_one_line_device_error(tmp_path: Path) -> None:
    missing = tmp_path / "ttyNONE"
    with pytest.raises(DeviceError) as err:
        invoke("--probe", str(missing))
    message = str(err.value)
    assert str(missing) in message and "\n" not in message
    from handctl.cli.main import app as main_app

    if "devices" in {c.name for c in main_app.registered_commands}:
        from handctl.cli.main import main

        assert main(["devices", "--probe", str(missing)]) != 0
