"""``handctl devices``: what is plugged in (serial ports, USB, RealSense), the device kinds, and
a BNO055 probe."""

from __future__ import annotations

import json
from typing import Any

import typer


def register(app: typer.Typer) -> None:
    app.command("devices")(devices)


def devices(
    kinds: bool = typer.Option(
        False, "--kinds", help="List the device kinds a rig file can use, with their settings."
    ),
    probe: str | None = typer.Option(
        None, "--probe", help="Probe the BNO055 on this serial port (chip id, calibration)."
    ),
    baudrate: int = typer.Option(115200, "--baudrate", help="Baud rate for --probe."),
    timeout: float = typer.Option(1.0, "--timeout", help="Seconds to wait for --probe answers."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables."),
) -> None:
    """List serial ports, USB devices and RealSense cameras; or the device kinds; or probe a
    BNO055."""
    from handctl.devices import discovery

    result: dict[str, Any]
    if probe is not None:
        result = {
            "probe": {
                **discovery.probe_bno055_port(probe, baudrate=baudrate, timeout_s=timeout),
                "port": probe,
            }
        }
    elif kinds:
        result = {"kinds": discovery.device_kind_docs()}
    else:
        result = discovery.discover()
    if as_json:
        typer.echo(json.dumps(result, indent=2, sort_keys=True))
        return
    _print(result)


def _print(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    out = Console(highlight=False)
    if "probe" in result:
        info = result["probe"]
        table = Table(title=f"BNO055 on {info['port']}", show_header=False)
        table.add_column("field")
        table.add_column("value")
        for key, value in info.items():
            if key != "port":
                table.add_row(
                    key, json.dumps(value) if isinstance(value, (dict, list)) else str(value)
                )
        out.print(table)
        return
    if "kinds" in result:
        for kind in result["kinds"]:
            live = "live" if kind["live"] else "ends by itself"
            table = Table(
                title=f"{kind['kind']} — {kind['summary']} ({live})", title_justify="left"
            )
            for col in ("setting", "type", "default", "meaning"):
                table.add_column(col)
            for f in kind["fields"]:
                table.add_row(f["name"], f["type"], json.dumps(f["default"]), f["doc"])
            out.print(table)
        return
    columns = {
        "serial_ports": ("serial ports", ("device", "description", "vid_pid", "serial_number")),
        "usb_devices": (
            "USB devices",
            ("vid_pid", "manufacturer", "product", "serial_number", "bus", "address"),
        ),
        "realsense_cameras": ("RealSense cameras", None),
    }
    for section, (title, cols) in columns.items():
        listing = result.get(section)
        if listing is None:
            continue
        items = listing["items"]
        if items:
            keys = cols or tuple(items[0])
            table = Table(title=title, title_justify="left")
            for key in keys:
                table.add_column(key)
            for item in items:
                table.add_row(*("" if item.get(k) is None else str(item.get(k)) for k in keys))
            out.print(table)
        elif not listing["note"]:
            out.print(f"{title}: none found")
        if listing["note"]:
            out.print(f"[yellow]{listing['note']}[/]")
