"""The emulated part of a rig: the ``[emulators.NAME]`` tables brought up for one take.

:class:`EmulatedRig` is what the recorder enters when a rig has emulators. On entry it makes
the ports' folder (``port = "auto"``: a temporary folder of the take), builds each emulator's
source from the take's simulated world (the same world the ``sim_*`` devices share) and gives the
device configs with every ``port = "emulator:NAME"`` replaced by that emulator's port path.
:meth:`EmulatedRig.start` plugs the ports once the recording clock starts, so the fault windows
(seconds after the emulator's start) and the world's time both count from the start of the take.
On exit the emulators stop and the folder is removed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from handctl.config.rig import (
    EMULATOR_PORT_PREFIX,
    Bno055EmulatorConfig,
    EmulatorConfig,
    GloveEmulatorConfig,
    RigConfig,
    emulator_refs,
)
from handctl.errors import ConfigError

if TYPE_CHECKING:
    from handctl.devices.base import DeviceConfig, DeviceContext
    from handctl.emulators.emulator import SerialEmulator
    from handctl.emulators.sim_source import ShiftedSource
    from handctl.recording.clock import RecordingClock
    from handctl.sim.world import SimWorld

#: Key of the simulated world among the context's shared services (the sim devices use it too).
SIM_WORLD_KEY = "sim_world"


def take_world(context: DeviceContext) -> SimWorld:
    """The take's simulated world, shared with the ``sim_*`` devices (built on first use)."""
    from handctl.sim.world import SimWorld

    if context.duration_s <= 0:
        raise ConfigError(
            "an emulator fed by the simulated world needs recorder.duration_s > 0 "
            '(or source = "synthetic" for a take that runs until Ctrl-C)'
        )
    sim = context.settings["sim"]
    return context.shared(SIM_WORLD_KEY, lambda: SimWorld(sim, context.duration_s))


def emulator_stats(emulator: SerialEmulator) -> dict[str, Any]:
    """Counters of what an emulator did: bytes corrupted and dropped, unplugs, and its own
    public integer counters (frames sent, over-runs answered, ...)."""
    stats: dict[str, Any] = {
        "bytes_corrupted": emulator.byte_faults.corrupted,
        "bytes_dropped": emulator.byte_faults.dropped,
        "unplugs": emulator.unplug_count,
    }
    own = getattr(emulator, "stats", None)
    counts = getattr(emulator, "counts", None)
    if callable(own):
        stats.update(own())
    elif isinstance(counts, dict):
        stats.update({str(k): int(v) for k, v in sorted(counts.items())})
    else:
        for key, value in vars(emulator).items():
            if key.startswith("_") or key == "unplug_count" or isinstance(value, bool):
                continue
            if isinstance(value, int):
                stats.setdefault(key, value)
    return stats


class EmulatedRig:
    """The emulators of a rig for one take (a context manager; see the module docstring).

    Parameters
    ----------
    rig
        The rig, with ``[emulators.*]`` tables.
    context
        The take's device context (its simulated world is shared with the sim devices).
    log
        Called with one-line messages.
    """

    def __init__(
        self,
        rig: RigConfig,
        context: DeviceContext,
        *,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.rig = rig
        self.context = context
        self._log = log or (lambda msg: None)
        self._refs = emulator_refs(rig)
        self.ports: dict[str, Path] = {}
        self.emulators: dict[str, SerialEmulator] = {}
        self._sources: dict[str, ShiftedSource] = {}
        self._folder: Path | None = None
        self._world: SimWorld | None = None
        self._started: list[SerialEmulator] = []

    # -- set-up ------------------------------------------------------------------------------
    def __enter__(self) -> EmulatedRig:
        try:
            for name, cfg in self.rig.enabled_emulators().items():
                self.ports[name] = self._port_path(name, cfg)
                self.emulators[name] = self._make(name, cfg)
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _port_path(self, name: str, cfg: EmulatorConfig) -> Path:
        if cfg.port == "auto":
            if self._folder is None:
                self._folder = Path(tempfile.mkdtemp(prefix="handctl-emu-"))
            return self._folder / name
        path = Path(cfg.port).expanduser()
        if not path.parent.is_dir():
            raise ConfigError(f"emulators.{name}.port: folder {path.parent} does not exist")
        if path.exists() and not path.is_symlink():
            raise ConfigError(f"emulators.{name}.port: {path} exists and is not an emulated port")
        return path

    def _make(self, name: str, cfg: EmulatorConfig) -> SerialEmulator:
        from handctl.emulators.sim_source import ShiftedSource, glove_source, imu_source

        path = self.ports[name]
        if isinstance(cfg, Bno055EmulatorConfig):
            from handctl.emulators.bno055 import Bno055Emulator

            source = None
            if cfg.source != "synthetic":
                source = ShiftedSource(imu_source(self.world(), cfg.source))
                self._sources[name] = source
            return Bno055Emulator(
                path,
                cfg.faults,
                source=source,
                overrun_rate=cfg.overrun_rate,
                overrun_bursts=cfg.overrun_windows(),
            )
        if isinstance(cfg, GloveEmulatorConfig):
            from handctl.emulators.glove import GloveEmulator

            gsource = None
            if cfg.source != "synthetic":
                from handctl.sim.glove_model import CHANNEL_NAMES

                if cfg.channels != len(CHANNEL_NAMES):
                    raise ConfigError(
                        f"emulators.{name}.channels: the simulated glove has "
                        f"{len(CHANNEL_NAMES)} channels, not {cfg.channels}"
                    )
                gsource = ShiftedSource(glove_source(self.world(), cfg.rate_hz))
                self._sources[name] = gsource
            return GloveEmulator(
                path, cfg.faults, source=gsource, rate_hz=cfg.rate_hz, channels=cfg.channels
            )
        raise ConfigError(f"emulators.{name}.kind: unknown emulator kind {cfg.kind!r}")

    def world(self) -> SimWorld:
        """The simulated world the sources read (built on first use, shared with sim devices)."""
        if self._world is None:
            self._world = take_world(self.context)
        return self._world

    def device_configs(self) -> dict[str, DeviceConfig]:
        """The rig's enabled device configs, ``emulator:NAME`` ports replaced by real paths."""
        out: dict[str, DeviceConfig] = {}
        for name, cfg in self.rig.enabled_devices().items():
            fields = self._refs.get(name, {})
            out[name] = (
                dataclasses.replace(
                    cfg, **{f: str(self.ports[target]) for f, target in fields.items()}
                )
                if fields
                else cfg
            )
        return out

    # -- the take ----------------------------------------------------------------------------
    def start(self, clock: RecordingClock) -> None:
        """Plug every port and start serving; the sources follow the take's time from now."""
        for name, emulator in self.emulators.items():
            source = self._sources.get(name)
            if source is not None:
                # The emulator counts from its start, the world from the start of the take.
                source.offset_s = clock.elapsed_s()
            emulator.start()
            self._started.append(emulator)
            self._log(f"emulator {name}: {self.ports[name]}")

    def close(self) -> None:
        """Stop the emulators and remove the ports' temporary folder."""
        for emulator in self._started:
            with contextlib.suppress(Exception):
                emulator.stop()
        self._started.clear()
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)
            self._folder = None

    # -- records -----------------------------------------------------------------------------
    def session_metadata(self) -> dict[str, dict[str, Any]]:
        """Records for the session: the emulators (ports, sources, faults) and, when a source
        reads the simulated world, the world's records (truth, trunk, ...)."""
        records: dict[str, dict[str, Any]] = {}
        if self._world is not None:
            records.update(self._world.metadata_records())
        records["emulators"] = {
            name: {
                **dataclasses.asdict(cfg),
                "port": str(self.ports[name]),
                "devices": sorted(d for d, f in self._refs.items() if name in f.values()),
            }
            for name, cfg in self.rig.enabled_emulators().items()
        }
        return records

    def report(self) -> dict[str, dict[str, Any]]:
        """What each emulator did during the take (name -> counters)."""
        return {name: emulator_stats(emu) for name, emu in self.emulators.items()}


__all__ = ["EMULATOR_PORT_PREFIX", "EmulatedRig", "emulator_stats", "take_world"]
