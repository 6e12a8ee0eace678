"""The recorder: one thread per device feeding a bounded queue, one writer draining it.

Device threads never touch the file. In as-fast-as-possible mode (simulated rigs) a full queue
blocks the device thread, so nothing is lost and the writer sets the pace; in real-time mode a
device must never wait on the disk, so a full queue drops that batch and counts it.
A device that fails is reported, reconnected with back-off, and the take goes on without it.
"""

from __future__ import annotations

import dataclasses
import queue
import signal
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from handctl import __version__
from handctl.config.rig import RigConfig, rig_to_toml
from handctl.devices.base import Device, DeviceContext, Reading
from handctl.devices.registry import create_device
from handctl.errors import ConfigError, DeviceError
from handctl.recording.clock import RecordingClock
from handctl.recording.health import DeviceHealth, Fault

#: Seconds between reconnection attempts of a failed device (doubling up to the last value).
RECONNECT_BACKOFF_S = (0.1, 0.2, 0.5, 1.0, 2.0)

ProgressFn = Callable[[float, float], None]
"""Called with (seconds recorded, seconds planned; 0 when open-ended) as the take advances."""

LogFn = Callable[[str], None]


@dataclasses.dataclass
class RecordingReport:
    """What a finished take holds."""

    path: Path | None
    duration_s: float
    wall_s: float
    messages: dict[str, int]
    devices: dict[str, dict[str, object]]
    interrupted: bool

    @property
    def realtime_factor(self) -> float:
        """Seconds of session recorded per second of wall time."""
        return self.duration_s / self.wall_s if self.wall_s > 0 else float("inf")


def check_topics(devices: dict[str, Device]) -> None:
    """Refuse a rig in which two devices would write the same topic (ConfigError naming both)."""
    owner: dict[str, str] = {}
    for name, device in devices.items():
        for topic in device.topics():
            if topic in owner:
                raise ConfigError(
                    f"devices.{owner[topic]} and devices.{name} both write {topic}; "
                    "give one of them another topic"
                )
            owner[topic] = name


class _NullWriter:
    """Stands in for the session writer when a take is not recorded (live tracking only)."""

    def open(self) -> None:
        return None

    def write(self, topic: str, sample: object, log_time_ns: int) -> None:
        return None

    def add_json_metadata(self, name: str, record: dict[str, Any]) -> None:
        return None

    def close(self) -> None:
        return None


class Recorder:
    """Records one take from the devices of a rig into a session file.

    Parameters
    ----------
    rig
        The resolved rig configuration.
    out
        Path of the MCAP file to write (parent folders are created); None writes no file (live
        tracking without recording: readings only go to ``on_batch``).
    realtime
        Pace simulated devices as a live rig would; real devices are always real time.
    extra_metadata
        More metadata records (name -> JSON-able dict), e.g. from the CLI.
    overwrite
        Replace an existing output file instead of refusing to.
    progress, log
        Called with progress (seconds recorded, seconds planned) and with device messages.
    on_batch
        Called in the writer thread with every batch of readings after it is written, in
        acquisition order per device (live tracking feeds its engine from here). It must return
        quickly: a slow consumer holds up the writer.
    on_metadata
        Called once, before the devices start, with the session's metadata records (name ->
        JSON-able dict), e.g. the rig's trunk orientation that live fusion needs.
    """

    def __init__(
        self,
        rig: RigConfig,
        out: str | Path | None,
        *,
        realtime: bool = False,
        extra_metadata: dict[str, dict[str, Any]] | None = None,
        overwrite: bool = False,
        progress: ProgressFn | None = None,
        log: LogFn | None = None,
        on_batch: Callable[[Sequence[Reading]], None] | None = None,
        on_metadata: Callable[[dict[str, dict[str, Any]]], None] | None = None,
    ) -> None:
        self.rig = rig
        self.out = None if out is None else Path(out)
        self.realtime = realtime
        self.extra_metadata = extra_metadata or {}
        self.overwrite = overwrite
        self._progress = progress
        self._log = log or (lambda msg: None)
        self._on_batch = on_batch
        self._on_metadata = on_metadata
        self._stop = threading.Event()
        self._interrupted = False
        self._crash: BaseException | None = None

    def stop(self) -> None:
        """Ask the take to end cleanly (what Ctrl-C and SIGTERM do); the file stays complete."""
        self._interrupted = True
        self._stop.set()

    # -- the take ------------------------------------------------------------------------------
    def run(self) -> RecordingReport:
        """Record until all devices ended, the duration is reached or :meth:`stop` is called."""
        from handctl.session.writer import SessionWriter

        devices_cfg = self.rig.enabled_devices()
        if not devices_cfg:
            raise ConfigError("the rig has no enabled devices")
        duration_s = self.rig.recorder.duration_s
        clock = RecordingClock()
        context = DeviceContext(
            clock=clock,
            realtime=self.realtime,
            duration_s=duration_s,
            settings={"sim": self.rig.sim},
        )
        devices = {name: create_device(name, cfg, context) for name, cfg in devices_cfg.items()}
        check_topics(devices)
        health = {name: DeviceHealth(name, cfg.kind) for name, cfg in devices_cfg.items()}
        batches: queue.Queue[Sequence[Reading]] = queue.Queue(maxsize=self.rig.recorder.queue_size)

        writer: SessionWriter | _NullWriter = (
            _NullWriter()
            if self.out is None
            else SessionWriter(
                self.out,
                chunk_size=self.rig.recorder.chunk_size_kib * 1024,
                flush_interval_s=self.rig.recorder.flush_interval_s,
                overwrite=self.overwrite,
            )
        )
        writer.open()  # an unwritable path fails here, before any device work
        try:
            # Device metadata builds shared services (the simulated world): a bad scenario or
            # subject fails here, and then leaves no half-made file behind.
            records: dict[str, dict[str, Any]] = {}
            for device in devices.values():
                records.update(device.session_metadata())
        except BaseException:
            writer.close()
            if self.out is not None:
                self.out.unlink(missing_ok=True)
            raise
        if self._on_metadata is not None:
            self._on_metadata({**records, **self.extra_metadata})
        counts: dict[str, int] = {}
        threads: list[threading.Thread] = []
        t_wall0 = time.monotonic()
        last_log_ns = clock.start_ns

        def write(batch: Sequence[Reading]) -> None:
            nonlocal last_log_ns
            for reading in batch:
                writer.write(reading.topic, reading.sample, reading.log_time_ns)
                counts[reading.topic] = counts.get(reading.topic, 0) + 1
                last_log_ns = max(last_log_ns, reading.log_time_ns)
            if self._on_batch is not None:
                self._on_batch(batch)

        restore = self._install_signal_handlers()
        try:
            writer.add_json_metadata("session", self._session_record(clock))
            for name, record in {**records, **self.extra_metadata}.items():
                writer.add_json_metadata(name, record)

            for name, device in devices.items():
                t = threading.Thread(
                    target=self._device_loop,
                    name=f"device-{name}",
                    args=(device, health[name], batches, clock),
                    daemon=True,
                )
                threads.append(t)
                t.start()

            next_progress = 0.0
            open_ended = any(not d.ends_by_itself for d in devices.values())
            while True:
                try:
                    batch = batches.get(timeout=0.05)
                except queue.Empty:
                    batch = None
                if batch:
                    write(batch)
                recorded_s = (last_log_ns - clock.start_ns) * 1e-9
                now = time.monotonic()
                if self._progress is not None and now >= next_progress:
                    self._progress(recorded_s, duration_s)
                    next_progress = now + 0.1
                if duration_s > 0 and open_ended and clock.elapsed_s() >= duration_s:
                    self._stop.set()
                if batches.empty() and not any(t.is_alive() for t in threads):
                    break
        except KeyboardInterrupt:
            self.stop()
        finally:
            self._stop.set()
            for t in threads:
                t.join(timeout=5.0)
            # Whatever the threads queued before they stopped still belongs to the take.
            while True:
                try:
                    write(batches.get_nowait())
                except queue.Empty:
                    break
            recorded_s = (last_log_ns - clock.start_ns) * 1e-9
            devices_report = {name: h.to_dict() for name, h in health.items()}
            writer.add_json_metadata(
                "recording",
                {
                    "duration_s": round(recorded_s, 6),
                    "wall_s": round(time.monotonic() - t_wall0, 3),
                    "interrupted": self._interrupted,
                    "messages": dict(sorted(counts.items())),
                    "devices": devices_report,
                },
            )
            writer.close()
            restore()
        if self._progress is not None:
            self._progress(recorded_s, duration_s)
        if self._crash is not None:
            raise self._crash
        return RecordingReport(
            path=self.out,
            duration_s=recorded_s,
            wall_s=time.monotonic() - t_wall0,
            messages=counts,
            devices=devices_report,
            interrupted=self._interrupted,
        )

    def _session_record(self, clock: RecordingClock) -> dict[str, Any]:
        record: dict[str, Any] = {
            "rig": self.rig.name,
            "handctl_version": __version__,
            "started_at_ns": clock.start_ns,
            "realtime": self.realtime,
            "planned_duration_s": self.rig.recorder.duration_s,
            "rig_config": rig_to_toml(self.rig),
        }
        if any(cfg.kind.startswith("sim_") for cfg in self.rig.enabled_devices().values()):
            sim = self.rig.sim
            record.update(subject=sim.subject, scenario=sim.scenario, seed=sim.seed)
        return record

    def _install_signal_handlers(self) -> Callable[[], None]:
        if threading.current_thread() is not threading.main_thread():
            return lambda: None
        previous = signal.getsignal(signal.SIGTERM)

        def on_term(signum: int, frame: object) -> None:
            self._log("SIGTERM: ending the take")
            self.stop()

        signal.signal(signal.SIGTERM, on_term)
        return lambda: signal.signal(signal.SIGTERM, previous)

    # -- one device ----------------------------------------------------------------------------
    def _device_loop(
        self,
        device: Device,
        health: DeviceHealth,
        batches: queue.Queue[Sequence[Reading]],
        clock: RecordingClock,
    ) -> None:
        attempt = 0
        fault: Fault | None = None
        try:
            while not self._stop.is_set():
                if not device.is_connected:
                    try:
                        device.connect()
                    except DeviceError as exc:
                        if fault is None:
                            fault = self._fault(health, clock, f"connect failed: {exc}")
                        elif attempt == 0:
                            self._log(f"{health.name}: reconnect failed: {exc} (retrying)")
                        self._stop.wait(
                            RECONNECT_BACKOFF_S[min(attempt, len(RECONNECT_BACKOFF_S) - 1)]
                        )
                        attempt += 1
                        continue
                    if fault is not None:
                        fault.gap_s = clock.elapsed_s() - fault.at_s
                        self._log(f"{health.name}: back after {fault.gap_s:.1f} s")
                        fault = None
                    attempt = 0
                try:
                    batch = device.read()
                except DeviceError as exc:
                    fault = self._fault(health, clock, str(exc))
                    device.disconnect()
                    continue
                if batch is None:
                    with health.lock:
                        health.ended = True
                    return
                if batch:
                    self._put(batches, batch, health)
        except Exception as exc:
            # Not a device fault but a bug or a bad setting: end the take cleanly, then let
            # run() raise it in the main thread.
            self._fault(health, clock, f"stopped: {exc}")
            self._crash = exc
            self._stop.set()
        finally:
            device.disconnect()

    def _put(
        self,
        batches: queue.Queue[Sequence[Reading]],
        batch: Sequence[Reading],
        health: DeviceHealth,
    ) -> None:
        if self.realtime:
            try:
                batches.put_nowait(batch)
            except queue.Full:
                with health.lock:
                    health.dropped += len(batch)
                return
        else:
            while not self._stop.is_set():
                try:
                    batches.put(batch, timeout=0.1)
                    break
                except queue.Full:
                    continue
            else:
                return
        with health.lock:
            health.readings += len(batch)

    def _fault(self, health: DeviceHealth, clock: RecordingClock, message: str) -> Fault:
        fault = Fault(at_s=clock.elapsed_s(), message=message)
        with health.lock:
            health.faults.append(fault)
        self._log(f"{health.name}: {message}")
        return fault
