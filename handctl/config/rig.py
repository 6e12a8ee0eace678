"""The rig configuration: which devices a take records from, the recorder and the simulated world.

A rig file is TOML (``configs/rig/*.toml``). ``[devices.NAME]`` tables choose their config class
through their ``kind`` (see :mod:`handctl.devices.registry`); everything else is fixed here.
The simulated rig is also built in (:func:`sim_rig`), so ``handctl record`` works from any folder;
``configs/rig/sim.toml`` is that same rig written out, and a test keeps the two identical.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from handctl.config.dump import dump_toml
from handctl.config.fields import doc_field
from handctl.config.loader import apply_overrides, from_mapping, load_toml
from handctl.errors import ConfigError


@dataclasses.dataclass
class SimConfig:
    """The simulated world behind the ``sim_*`` devices."""

    subject: str = doc_field(
        "sim-subject", "simulated subject's name; body and hand derive from it"
    )
    scenario: str = doc_field(
        "protocol", "motion script: npose, free, occlusion, apriltag or protocol"
    )
    seed: int = doc_field(0, "seed of the motion and the sensor noise (same name+seed, same take)")
    icvl_dir: str = doc_field(
        "auto",
        "ICVL label folder driving the fingers; auto: ../shared/data/icvl beside the "
        "checkout if present; empty: synthetic finger motion",
    )


@dataclasses.dataclass
class RecorderConfig:
    """How takes are recorded and written."""

    duration_s: float = doc_field(
        60.0, "length of the take in s; 0 records until Ctrl-C (real rigs only)"
    )
    queue_size: int = doc_field(
        512, "batches of readings buffered between the device threads and the writer"
    )
    chunk_size_kib: int = doc_field(256, "MCAP chunk size in KiB (zstd-compressed)")
    flush_interval_s: float = doc_field(
        1.0, "close a chunk and flush the file at least this often, in s (bounds loss on a kill)"
    )

    def __post_init__(self) -> None:
        if self.duration_s < 0:
            raise ConfigError(f"recorder.duration_s must be >= 0, got {self.duration_s}")
        if self.queue_size < 1:
            raise ConfigError(f"recorder.queue_size must be >= 1, got {self.queue_size}")
        if self.chunk_size_kib < 1:
            raise ConfigError(f"recorder.chunk_size_kib must be >= 1, got {self.chunk_size_kib}")
        if not 0 < self.flush_interval_s <= 60:
            raise ConfigError(
                f"recorder.flush_interval_s must be in (0, 60], got {self.flush_interval_s}"
            )


@dataclasses.dataclass
class RigConfig:
    """A whole rig: devices, recorder settings and (for simulated devices) the simulated world."""

    name: str = doc_field("sim", "name of the rig, stored in each take's metadata")
    description: str = doc_field("", "free text about the rig")
    recorder: RecorderConfig = doc_field(RecorderConfig(), "recording settings")
    sim: SimConfig = doc_field(SimConfig(), "simulated world (used by sim_* devices)")
    devices: dict[str, Any] = doc_field({}, "devices by name; each table needs a kind")

    def enabled_devices(self) -> dict[str, Any]:
        """The devices that record, by name."""
        return {name: cfg for name, cfg in self.devices.items() if cfg.enabled}


def rig_from_mapping(data: dict[str, Any], *, source: str = "rig") -> RigConfig:
    """Build a :class:`RigConfig` from a parsed TOML mapping (strict keys and types)."""
    from handctl.devices.base import DeviceConfig
    from handctl.devices.registry import config_class_for

    devices = data.get("devices", {})
    if not isinstance(devices, dict):
        raise ConfigError(f"{source}: devices must be a table of device tables")
    rest = {k: v for k, v in data.items() if k != "devices"}
    rig = from_mapping(RigConfig, rest)
    rig.devices = {
        name: from_mapping(
            DeviceConfig,
            table,
            prefix=f"devices.{name}",
            resolvers={DeviceConfig: config_class_for},
        )
        for name, table in devices.items()
    }
    return rig


def load_rig(path: str | Path | None = None, overrides: list[str] | None = None) -> RigConfig:
    """Load a rig file (``None``: the built-in simulated rig) and apply ``a.b=c`` overrides.

    Raises
    ------
    ConfigError
        For a missing file, invalid TOML, an unknown key (named by its dotted path), a bad value.
    """
    data = rig_to_mapping(sim_rig()) if path is None else load_toml(path)
    data = apply_overrides(data, overrides or [])
    try:
        return rig_from_mapping(data, source=str(path or "built-in sim rig"))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}" if path else str(exc)) from None


def rig_to_mapping(rig: RigConfig) -> dict[str, Any]:
    """The rig as plain nested dicts (the inverse of :func:`rig_from_mapping`)."""
    return dataclasses.asdict(rig)


def rig_to_toml(rig: RigConfig, header: str = "") -> str:
    """The rig as documented TOML (what ``configs/rig/sim.toml`` holds)."""
    return dump_toml(rig, header=header)


SIM_RIG_HEADER = """The simulated rig (what `handctl record` uses without --rig).

Generated from handctl.config.rig.sim_rig(); tests/config/test_rig.py keeps the two identical.
Copy this file to make a rig of your own; each setting is documented on the line below it."""


def sim_rig() -> RigConfig:
    """The simulated rig: three BNO055-like IMUs, the 44-channel glove, a D435-like depth camera."""
    from handctl.sim.devices import default_sim_devices

    return RigConfig(
        name="sim",
        description="Simulated rig: head/upper-arm/forearm IMUs at 100 Hz, glove at 60 Hz, "
        "depth camera at 30 Hz, plus ground truth.",
        devices=default_sim_devices(),
    )
