"""What the recorder learns about each device during a take: counts, faults, gaps and drops."""

from __future__ import annotations

import dataclasses
import threading


@dataclasses.dataclass
class Fault:
    """One device failure: when (s after the start), what it said, how long it lasted."""

    at_s: float
    message: str
    gap_s: float | None = None

    def to_dict(self) -> dict[str, object]:
        return {
            "at_s": round(self.at_s, 3),
            "message": self.message,
            "gap_s": None if self.gap_s is None else round(self.gap_s, 3),
        }


@dataclasses.dataclass
class DeviceHealth:
    """Running statistics of one device, updated by its thread, read by the recorder."""

    name: str
    kind: str
    readings: int = 0
    dropped: int = 0
    ended: bool = False
    faults: list[Fault] = dataclasses.field(default_factory=list)
    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock, repr=False)

    def to_dict(self) -> dict[str, object]:
        with self.lock:
            return {
                "kind": self.kind,
                "readings": self.readings,
                "dropped": self.dropped,
                "ended": self.ended,
                "faults": [f.to_dict() for f in self.faults],
            }
