"""The recording clock: host monotonic time, anchored to the wall clock at the start of the take.

Log times must never jump backwards (monotonic), yet a take opened in Foxglove should show the
date it was recorded, so ``now_ns`` is ``wall_at_start + (monotonic - monotonic_at_start)``.
"""

from __future__ import annotations

import time


class RecordingClock:
    """Monotonic nanosecond clock anchored to the wall-clock time of its creation."""

    def __init__(self, start_wall_ns: int | None = None) -> None:
        self._mono0 = time.monotonic_ns()
        self.start_ns = time.time_ns() if start_wall_ns is None else int(start_wall_ns)

    def restart(self, start_wall_ns: int | None = None) -> None:
        """Anchor the clock again at now: the take starts here (after the rig's set-up).

        Call it before any device reads the clock; log times already handed out keep the old
        origin.
        """
        self._mono0 = time.monotonic_ns()
        self.start_ns = time.time_ns() if start_wall_ns is None else int(start_wall_ns)

    def now_ns(self) -> int:
        """Current log time in ns (monotonic, epoch-anchored)."""
        return self.start_ns + (time.monotonic_ns() - self._mono0)

    def elapsed_s(self) -> float:
        """Seconds since the clock was created."""
        return (time.monotonic_ns() - self._mono0) * 1e-9

    def sleep_until(self, log_time_ns: int) -> None:
        """Block until :meth:`now_ns` reaches ``log_time_ns`` (returns at once if it has)."""
        delay = (log_time_ns - self.now_ns()) * 1e-9
        if delay > 0:
            time.sleep(delay)
