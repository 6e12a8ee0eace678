"""The base of the serial device emulators: a thread serving a :class:`PtyLink`, with faults.

A subclass implements :meth:`SerialEmulator._serve`, one turn of the device's behaviour (answer
a request, or send the next frame), and sends bytes with :meth:`SerialEmulator.send`, which
passes them through the byte faults. The base runs the turns, and carries out the timed faults:
during a stall it serves nothing (requests are read and ignored), during an unplug the port is
gone.
"""

from __future__ import annotations

import abc
import threading
import time
from pathlib import Path

from handctl.emulators.faults import ByteFaults, FaultConfig, in_window
from handctl.emulators.link import PtyLink


class SerialEmulator(abc.ABC):
    """A device on an emulated serial port.

    Parameters
    ----------
    path : str or Path
        The port path the driver opens.
    faults : FaultConfig, optional
        Faults to inject; none by default.

    The emulator is a context manager: ``with Emulator(path) as emu:`` plugs the port and starts
    serving; leaving the block stops the thread and removes the port.
    """

    def __init__(self, path: str | Path, faults: FaultConfig | None = None) -> None:
        self.link = PtyLink(path)
        self.faults = faults or FaultConfig()
        self.byte_faults = ByteFaults(self.faults)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self.unplug_count = 0

    @property
    def path(self) -> Path:
        """The port path."""
        return self.link.path

    def elapsed_s(self) -> float:
        """Seconds since :meth:`start`."""
        return time.monotonic() - self._t0

    def start(self) -> None:
        """Plug the port and start serving in a daemon thread."""
        if self._thread is not None:
            return
        self._t0 = time.monotonic()
        self._stop.clear()
        self.link.plug()
        self._thread = threading.Thread(
            target=self._run, name=f"emulator-{self.path.name}", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop serving and remove the port."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.link.unplug()

    def __enter__(self) -> SerialEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def send(self, data: bytes) -> None:
        """Send ``data`` to the driver through the byte faults."""
        self.link.write(self.byte_faults.apply(data))

    @abc.abstractmethod
    def _serve(self, t_s: float) -> None:
        """One turn of the device at ``t_s`` seconds after start; must return within ~10 ms."""

    def _run(self) -> None:
        unplugs = self.faults.unplug_windows()
        stalls = self.faults.stall_windows()
        while not self._stop.is_set():
            t_s = self.elapsed_s()
            if in_window(unplugs, t_s):
                if self.link.plugged:
                    self.link.unplug()
                    self.unplug_count += 1
                self._stop.wait(0.005)
                continue
            if not self.link.plugged:
                self.link.plug()
                self._on_replug()
            if in_window(stalls, t_s):
                self.link.read(4096, 0.005)  # requests go unanswered
                continue
            self._serve(t_s)

    def _on_replug(self) -> None:
        """Reset device state after a power cycle (a replugged device starts from reset)."""
        return None
