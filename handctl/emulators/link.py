"""A serial link emulated on a pseudo-terminal, reachable at a stable path.

The driver opens ``path`` (a symlink to the pty's slave side) exactly as it would open
``/dev/ttyUSB0``; the emulator reads and writes the master side. Unplugging closes both sides and
removes the symlink, so the driver sees what a pulled USB cable gives it (a read error, then a
port that does not exist); replugging makes a fresh pty behind the same path.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import tty
from pathlib import Path

from handctl.errors import DeviceError


class PtyLink:
    """The emulator's side of a serial link on a pseudo-terminal.

    Parameters
    ----------
    path : str or Path
        Where the driver finds the port (a symlink is created there; its folder must exist).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._master: int | None = None
        self._slave: int | None = None
        self._lock = threading.Lock()

    @property
    def plugged(self) -> bool:
        """Whether the port exists (between :meth:`plug` and :meth:`unplug`)."""
        return self._master is not None

    def plug(self) -> None:
        """Create the pty and the symlink at :attr:`path` (replacing a stale one)."""
        with self._lock:
            if self._master is not None:
                return
            master, slave = os.openpty()
            # Raw mode: no echo, no line discipline, bytes pass unchanged in both directions.
            tty.setraw(slave)
            tty.setraw(master)
            # The emulator keeps the slave open too, so the master never reads EIO while the
            # driver is between two opens of the port.
            self._master, self._slave = master, slave
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(os.ttyname(slave))
            tmp.replace(self.path)

    def unplug(self) -> None:
        """Remove the port: the driver's next read or write fails, reopening it fails."""
        with self._lock:
            with contextlib.suppress(FileNotFoundError):
                if self.path.is_symlink():
                    self.path.unlink()
            for fd in (self._master, self._slave):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._master = self._slave = None

    close = unplug

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        """What the driver wrote, up to ``max_bytes``; ``b""`` after ``timeout_s`` or unplugged."""
        fd = self._master
        if fd is None:
            return b""
        try:
            ready, _, _ = select.select([fd], [], [], timeout_s)
            return os.read(fd, max_bytes) if ready else b""
        except (OSError, ValueError):
            return b""

    def write(self, data: bytes) -> None:
        """Send ``data`` to the driver (dropped silently while unplugged, like a dead cable)."""
        fd = self._master
        if fd is None or not data:
            return
        view = memoryview(data)
        try:
            while view:
                n = os.write(fd, view)
                view = view[n:]
        except OSError as exc:
            if self._master is not None:
                raise DeviceError(f"emulated link {self.path}: write failed: {exc}") from exc

    def __enter__(self) -> PtyLink:
        self.plug()
        return self

    def __exit__(self, *exc: object) -> None:
        self.unplug()
