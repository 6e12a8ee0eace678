"""The recorder: one thread per device feeding a bounded queue, one writer draining it.

Device threads never touch the file. In as-fast-as-possible mode (simulated rigs) a full queue
blocks the device thread, so nothing is lost and the writer sets the pace; in real-time mode a
device must never wait on the disk, so a full queue drops that batch and counts it.
A device that fails is reported, reconnected with back-off, and the take goes on without it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from handctl import __version__
from handctl.config.rig import RigConfig, rig_to_toml
from handctl.devices.base import Device, DeviceContext, Reading
from handctl.devices.registry import create_device
from handctl.errors import ConfigError, DeviceError
from handctl.recording.clock import RecordingClock
from handctl.recording.clock_sync import ClockEstimate
from handctl.recording.health import DeviceHealth, Fault
from handctl.recording.paths import check_disk_space

if TYPE_CHECKING:
    from handctl.emulators.rig import EmulatedRig

#: The interpreter's thread switch interval during a real-time take, s (Python's default is
#: 5 ms): a device thread whose bytes arrived waits at most this long for the interpreter while
#: another thread computes (the simulated camera renders), instead of missing its deadline.
REALTIME_SWITCH_INTERVAL_S = 0.001

#: Seconds between reconnection attempts of a failed device (growing up to the last value):
#: short enough that a replugged cable is read again within a quarter of a second, long
#: enough that a missing port costs nothing (opening one that is absent fails at once).
RECONNECT_BACKOFF_S = (0.05, 0.1, 0.2, 0.25)

#: A real-time take with a duration ends this long after it, s, even if a simulated device has
#: fallen behind real time (a loaded machine): its readings still due are not recorded.
REALTIME_END_GRACE_S = 0.5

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
    realtime: bool = False
    emulators: dict[str, Any] = dataclasses.field(default_factory=dict)
    #: Most batches waiting for the writer at once during the take (of ``recorder.queue_size``).
    queue_peak: int = 0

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
        Pace simulated devices as a live rig would; a rig with a live device (real or
        emulated) always records in real time whatever this says.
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
        self._realtime = realtime
        self._health: dict[str, DeviceHealth] = {}
        self._queue_peak = 0
        self._clock: RecordingClock | None = None

    def stop(self) -> None:
        """Ask the take to end cleanly (what Ctrl-C and SIGTERM do); the file stays complete."""
        self._interrupted = True
        self._stop.set()

    # -- live state, for consumers while the take runs -----------------------------------------
    def clock_estimates(self) -> dict[str, ClockEstimate | None]:
        """The current estimate of every device clock against the host's (name -> estimate;
        None for a device without a clock or before its first reading). Thread-safe."""
        return {
            name: (h.clock.estimate() if h.clock_topic is not None else None)
            for name, h in self._health.items()
        }

    def health(self) -> dict[str, dict[str, object]]:
        """A snapshot of every device's health (readings, drops, faults, clock). Thread-safe."""
        origin = self._clock.start_ns if self._clock is not None else 0
        return {name: h.to_dict(origin) for name, h in self._health.items()}

    # -- the take ------------------------------------------------------------------------------
    def run(self) -> RecordingReport:
        """Record until all devices ended, the duration is reached or :meth:`stop` is called.

        A rig with a live device (one that does not end by itself) always records in real time,
        simulated devices included (they are paced); with ``recorder.duration_s = 0`` it records
        until :meth:`stop`, Ctrl-C or SIGTERM.
        """
        from handctl.recording.memory import pin_mmap_threshold
        from handctl.session.writer import SessionWriter

        devices_cfg = self.rig.enabled_devices()
        if not devices_cfg:
            raise ConfigError("the rig has no enabled devices")
        duration_s = self.rig.recorder.duration_s
        if self.out is not None:
            check_disk_space(self.out, duration_s)
        clock = self._clock = RecordingClock()
        context = DeviceContext(
            clock=clock,
            realtime=self.realtime,
            duration_s=duration_s,
            settings={"sim": self.rig.sim},
        )
        devices = {name: create_device(name, cfg, context) for name, cfg in devices_cfg.items()}
        check_topics(devices)
        open_ended = any(not d.ends_by_itself for d in devices.values())
        # A live device delivers at its own pace: the simulated ones beside it must keep it.
        realtime = self.realtime or open_ended
        context.realtime = self._realtime = realtime
        if realtime:
            # A live take runs for as long as the user wants: keep its memory flat (not done
            # for fast simulated takes, where mapping every large buffer afresh costs time).
            pin_mmap_threshold()
        self._health = health = {
            name: DeviceHealth(name, cfg.kind, clock_topic=devices[name].clock_topic())
            for name, cfg in devices_cfg.items()
        }
        batches: queue.Queue[Sequence[Reading]] = queue.Queue(maxsize=self.rig.recorder.queue_size)

        writer: SessionWriter | _NullWriter = (
            _NullWriter()
            if self.out is None
            else SessionWriter(
                self.out,
                chunk_size=self.rig.recorder.chunk_size_kib * 1024,
                flush_interval_s=self.rig.recorder.flush_interval_s,
                overwrite=self.overwrite,
                warn=self._log,
            )
        )
        stack = contextlib.ExitStack()
        writer.open()  # an unwritable path fails here, before any device work
        emulated: EmulatedRig | None = None
        try:
            if self.rig.enabled_emulators():
                from handctl.emulators.rig import EmulatedRig

                emulated = stack.enter_context(EmulatedRig(self.rig, context, log=self._log))
                devices = {
                    name: create_device(name, cfg, context)
                    for name, cfg in emulated.device_configs().items()
                }
            # Device metadata builds shared services (the simulated world): a bad scenario or
            # subject fails here, and then leaves no half-made file behind.
            records: dict[str, dict[str, Any]] = {}
            if emulated is not None:
                records.update(emulated.session_metadata())
            for device in devices.values():
                records.update(device.session_metadata())
        except BaseException:
            stack.close()
            writer.close()
            if self.out is not None:
                self.out.unlink(missing_ok=True)
            raise
        if self._on_metadata is not None:
            self._on_metadata({**records, **self.extra_metadata})
        counts: dict[str, int] = {}
        threads: list[threading.Thread] = []
        # The take starts now, after the set-up (world, emulators), not when it began.
        clock.restart()
        if emulated is not None:
            emulated.start(clock)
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
        switch_interval = sys.getswitchinterval()
        if realtime:
            sys.setswitchinterval(min(switch_interval, REALTIME_SWITCH_INTERVAL_S))
        try:
            writer.add_json_metadata("session", self._session_record(clock, realtime))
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

            next_progress = next_watch = 0.0
            stopping_since: float | None = None
            while True:
                self._queue_peak = max(self._queue_peak, batches.qsize())
                try:
                    batch = batches.get(timeout=0.05)
                except queue.Empty:
                    batch = None
                if batch:
                    write(batch)
                recorded_s = (last_log_ns - clock.start_ns) * 1e-9
                now = time.monotonic()
                # Once the take is stopping the devices fall silent as they should: a device
                # that delivered to the end is not stalled while the recorder waits for another.
                if realtime and now >= next_watch and not self._stop.is_set():
                    self._watch_for_stalls(clock)
                    next_watch = now + 0.25
                if self._progress is not None and now >= next_progress:
                    self._progress(recorded_s, duration_s)
                    next_progress = now + 0.1
                if duration_s > 0 and open_ended and clock.elapsed_s() >= duration_s:
                    self._stop.set()
                elif (
                    duration_s > 0
                    and realtime
                    and not self._stop.is_set()
                    and clock.elapsed_s() >= duration_s + REALTIME_END_GRACE_S
                ):
                    self._stop.set()
                    self._log_behind(clock, duration_s)
                alive = [h for t, h in zip(threads, health.values(), strict=False) if t.is_alive()]
                if batches.empty() and not alive:
                    break
                if self._stop.is_set():
                    stopping_since = stopping_since or now
                    # A thread stuck in a read that never returns must not keep the take open.
                    grace_s = 0.5 if all(h.open_fault() is not None for h in alive) else 5.0
                    if batches.empty() and now - stopping_since > grace_s:
                        break
        except KeyboardInterrupt:
            self.stop()
        finally:
            self._stop.set()
            for t, h in zip(threads, health.values(), strict=False):
                # A device reported stalled may never come back from its read: don't wait long.
                t.join(timeout=0.5 if h.open_fault() is not None else 5.0)
            # Whatever the threads queued before they stopped still belongs to the take.
            while True:
                try:
                    write(batches.get_nowait())
                except queue.Empty:
                    break
            recorded_s = (last_log_ns - clock.start_ns) * 1e-9
            for h in health.values():
                fault = h.open_fault()
                if fault is not None and fault.stall:
                    since = h.last_delivery_ns or clock.start_ns
                    silent_s = (clock.now_ns() - since) * 1e-9
                    self._log(f"{h.name}: stalled: no readings for the last {silent_s:.2f} s")
            for name, device in devices.items():
                self._collect_driver_facts(device, health[name])
                self._log_skipped(health[name])
            devices_report = {name: h.to_dict(clock.start_ns) for name, h in health.items()}
            recording: dict[str, Any] = {
                "duration_s": round(recorded_s, 6),
                "wall_s": round(time.monotonic() - t_wall0, 3),
                "interrupted": self._interrupted,
                "realtime": realtime,
                "queue_peak": self._queue_peak,
                "queue_size": self.rig.recorder.queue_size,
                "messages": dict(sorted(counts.items())),
                "devices": devices_report,
            }
            if emulated is not None:
                recording["emulators"] = emulated.report()
            writer.add_json_metadata("recording", recording)
            writer.close()
            stack.close()
            restore()
            sys.setswitchinterval(switch_interval)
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
            realtime=realtime,
            emulators=recording.get("emulators", {}),
            queue_peak=self._queue_peak,
        )

    @staticmethod
    def _collect_driver_facts(device: Device, health: DeviceHealth) -> None:
        # A driver's counters are a report, not part of the take: a bug there must not cost
        # the file, so it is recorded as text.
        try:
            stats = dict(device.stats())
        except Exception as exc:
            stats = {"error": f"stats() failed: {exc}"}
        try:
            info = dict(device.clock_info())
        except Exception as exc:
            info = {"error": f"clock_info() failed: {exc}"}
        with health.lock:
            health.stats = stats
            health.clock_info = info

    def _session_record(self, clock: RecordingClock, realtime: bool) -> dict[str, Any]:
        record: dict[str, Any] = {
            "rig": self.rig.name,
            "handctl_version": __version__,
            "started_at_ns": clock.start_ns,
            "realtime": realtime,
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
        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

        def on_signal(signum: int, frame: object) -> None:
            name = signal.Signals(signum).name
            if self._stop.is_set():
                self._log(f"{name}: still closing the take")
                return
            self._log(f"{name}: ending the take")
            self.stop()

        for sig in previous:
            signal.signal(sig, on_signal)

        def restore() -> None:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

        return restore

    # -- one device ----------------------------------------------------------------------------
    def _device_loop(
        self,
        device: Device,
        health: DeviceHealth,
        batches: queue.Queue[Sequence[Reading]],
        clock: RecordingClock,
    ) -> None:
        attempt = 0
        try:
            while not self._stop.is_set():
                if not device.is_connected:
                    try:
                        device.connect()
                    except DeviceError as exc:
                        if health.open_fault() is None:
                            self._fault(health, clock, f"connect failed: {exc}")
                        elif attempt == 0:
                            self._log(f"{health.name}: reconnect failed: {exc} (retrying)")
                        self._stop.wait(
                            RECONNECT_BACKOFF_S[min(attempt, len(RECONNECT_BACKOFF_S) - 1)]
                        )
                        attempt += 1
                        continue
                    fault = health.open_fault()
                    if fault is not None and fault.back_at_s is None:
                        fault.back_at_s = clock.elapsed_s()
                    attempt = 0
                try:
                    batch = device.read()
                except DeviceError as exc:
                    self._fault(health, clock, str(exc))
                    device.disconnect()
                    continue
                if batch is None:
                    with health.lock:
                        health.ended = True
                    return
                if batch:
                    self._arrived(batch, health, clock)
                    self._put(batches, batch, health)
        except Exception as exc:
            # Not a device fault but a bug or a bad setting: end the take cleanly, then let
            # run() raise it in the main thread.
            self._fault(health, clock, f"stopped: {exc}")
            self._crash = exc
            self._stop.set()
        finally:
            device.disconnect()

    def _log_skipped(self, health: DeviceHealth) -> None:
        """Say how many captures a device left out to keep real time (its ``captures_skipped``
        counter: a simulated camera on a machine that renders slower than its frame rate)."""
        skipped = health.stats.get("captures_skipped", 0)
        if isinstance(skipped, int) and skipped > 0:
            self._log(
                f"{health.name}: {skipped} captures left out to keep real time (this machine "
                "could not make them at the device's rate)"
            )

    def _log_behind(self, clock: RecordingClock, duration_s: float) -> None:
        """Say which devices had not delivered their whole take when its time ran out."""
        for health in self._health.values():
            with health.lock:
                if health.ended or health.last_log_ns is None:
                    continue
                last_s = (health.last_log_ns - clock.start_ns) * 1e-9
            if last_s < duration_s - 0.1:
                self._log(
                    f"{health.name}: the take's {duration_s:g} s are over but its readings had "
                    f"only reached {last_s:.2f} s (it could not keep real time on this machine)"
                )

    def _watch_for_stalls(self, clock: RecordingClock) -> None:
        """Note a device that has gone silent (its thread may be stuck in a read that never
        returns, which no timeout of ours can interrupt): a stall fault whose gap closes when
        readings come back, so the take says where the hole is. Silence is host time since the
        device last delivered (not the log time of its readings, which a simulated device that
        falls behind real time stamps in the past). The stall is logged once, with its length,
        when it ends (or when the take does)."""
        limit_s = self.rig.recorder.stall_timeout_s
        now_ns = clock.now_ns()
        for health in self._health.values():
            with health.lock:
                if health.ended:
                    continue
                since_ns = health.last_delivery_ns
            if since_ns is None:
                since_ns = clock.start_ns
            if health.open_fault() is not None:
                continue
            silent_s = (now_ns - since_ns) * 1e-9
            if silent_s > limit_s:
                self._fault(health, clock, "no readings (stalled)", stall=True)

    def _arrived(
        self, batch: Sequence[Reading], health: DeviceHealth, clock: RecordingClock
    ) -> None:
        """Book a batch that the device delivered: clock pairs, the end of an open fault."""
        if health.clock_topic is not None:
            for reading in batch:
                if reading.topic == health.clock_topic:
                    health.clock.add(reading.sample.stamp_ns, reading.log_time_ns)
        now_ns = clock.now_ns()
        with health.lock:
            silent_ns = (
                None if health.last_delivery_ns is None else now_ns - health.last_delivery_ns
            )
            health.last_delivery_ns = now_ns
        fault = health.open_fault()
        if fault is not None:
            first_s = (min(r.log_time_ns for r in batch) - clock.start_ns) * 1e-9
            with health.lock:
                fault.close(first_s)
            if fault.stall:
                silent_s = (
                    (now_ns - clock.start_ns) * 1e-9 if silent_ns is None else silent_ns * 1e-9
                )
                self._log(f"{health.name}: stalled: no readings for {silent_s:.2f} s")
            else:
                self._log(
                    f"{health.name}: back after {fault.gap_s:.2f} s without readings "
                    f"({fault.readings_before} before the fault)"
                )

    def _put(
        self,
        batches: queue.Queue[Sequence[Reading]],
        batch: Sequence[Reading],
        health: DeviceHealth,
    ) -> None:
        last = max(r.log_time_ns for r in batch)
        with health.lock:
            health.last_log_ns = (
                last if health.last_log_ns is None else max(health.last_log_ns, last)
            )
        if self._realtime:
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

    def _fault(
        self, health: DeviceHealth, clock: RecordingClock, message: str, *, stall: bool = False
    ) -> Fault:
        open_fault = health.open_fault()
        if open_fault is not None:
            # Still the same outage: the device failed again before delivering anything.
            self._log(f"{health.name}: {message} (still failing)")
            return open_fault
        with health.lock:
            last = (
                None if health.last_log_ns is None else (health.last_log_ns - clock.start_ns) * 1e-9
            )
            fault = Fault(
                at_s=clock.elapsed_s(),
                message=message,
                last_reading_s=last,
                readings_before=health.readings + health.dropped,
                stall=stall,
            )
            health.faults.append(fault)
        if not stall:  # a stall is logged once, with its length, when it ends
            self._log(f"{health.name}: {message}")
        return fault
