"""The one device interface that real, emulated, simulated and replayed devices implement.

A device is built from its config without touching hardware; :meth:`Device.connect` opens it,
:meth:`Device.read` blocks until the next readings are available and :meth:`Device.disconnect`
releases it. Devices are context managers. Each device runs in its own recorder thread, so
``read`` may block.
"""

from __future__ import annotations

import abc
import dataclasses
import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from handctl.config.fields import doc_field
from handctl.errors import DeviceError

if TYPE_CHECKING:
    from handctl.recording.clock import RecordingClock


@dataclasses.dataclass(frozen=True, slots=True)
class Reading:
    """One sample as acquired: the topic it goes to, the typed sample, the host log time (ns)."""

    topic: str
    sample: Any
    log_time_ns: int


@dataclasses.dataclass
class DeviceConfig:
    """Settings every device kind shares; each kind subclasses this with its own fields."""

    kind: str = doc_field("", "device kind, a key of the device registry (handctl devices --kinds)")
    enabled: bool = doc_field(True, "record from this device; false leaves it out of the take")


@dataclasses.dataclass
class DeviceContext:
    """What the recorder hands every device.

    ``shared(key, factory)`` gives devices one instance of a service they share (the simulated
    world behind all ``sim_*`` devices), built on first use by whichever device asks first.
    """

    clock: RecordingClock
    realtime: bool = True
    duration_s: float = 0.0
    settings: dict[str, Any] = dataclasses.field(default_factory=dict)
    _services: dict[str, Any] = dataclasses.field(default_factory=dict, repr=False)
    _lock: threading.Lock = dataclasses.field(default_factory=threading.Lock, repr=False)

    def shared(self, key: str, factory: Callable[[], Any]) -> Any:
        """The shared service ``key``, created with ``factory()`` the first time it is asked for."""
        with self._lock:
            if key not in self._services:
                self._services[key] = factory()
            return self._services[key]


class Device(abc.ABC):
    """Base class of every device.

    Subclasses set :attr:`config_class` and implement :meth:`_connect`, :meth:`_read`,
    :meth:`_disconnect` and :meth:`topics`. The constructor only stores its arguments.
    """

    config_class: ClassVar[type[DeviceConfig]] = DeviceConfig
    #: True for streams that end on their own (simulation, replay); live devices run until stopped.
    ends_by_itself: ClassVar[bool] = False

    def __init__(self, name: str, config: DeviceConfig, context: DeviceContext) -> None:
        if not isinstance(config, self.config_class):
            raise TypeError(
                f"{type(self).__name__} needs a {self.config_class.__name__}, "
                f"got {type(config).__name__}"
            )
        self.name = name
        self.config = config
        self.context = context
        self._connected = False

    # -- lifecycle ---------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        """Whether :meth:`connect` succeeded and :meth:`disconnect` has not been called since."""
        return self._connected

    def connect(self) -> None:
        """Open the device; raises :class:`~handctl.errors.DeviceError` if it cannot."""
        if self._connected:
            raise DeviceError(f"{self.name}: already connected")
        self._connect()
        self._connected = True

    def read(self) -> Sequence[Reading] | None:
        """Block until the next readings arrive; ``None`` when the stream ended (sim, replay)."""
        if not self._connected:
            raise DeviceError(f"{self.name}: read() before connect()")
        return self._read()

    def disconnect(self) -> None:
        """Release the device; safe to call twice or after a failed connect."""
        if self._connected:
            self._connected = False
            self._disconnect()

    def __enter__(self) -> Device:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # -- for subclasses ----------------------------------------------------------------------
    @abc.abstractmethod
    def topics(self) -> dict[str, type]:
        """The topics this device writes, mapped to the sample class written there."""

    @abc.abstractmethod
    def _connect(self) -> None: ...

    @abc.abstractmethod
    def _read(self) -> Sequence[Reading] | None: ...

    @abc.abstractmethod
    def _disconnect(self) -> None: ...

    def session_metadata(self) -> dict[str, dict[str, Any]]:
        """Metadata records this device contributes to the session (name -> JSON-able dict)."""
        return {}

    # -- optional, for the recorder's health report and clock estimate ------------------------
    def stats(self) -> dict[str, int]:
        """Counters of what the driver survived (e.g. ``crc_errors``, ``resyncs``, ``retries``).

        Cumulative over reconnects; the recorder writes them into the session metadata.
        """
        return {}

    def clock_topic(self) -> str | None:
        """The topic whose header stamps carry this device's own clock (None: no clock).

        The recorder pairs those stamps with the host log times to estimate the clock's offset
        and drift. Default: the first topic outside ``/truth/`` (truth is stamped in take time).
        """
        return next((t for t in self.topics() if not t.startswith("/truth/")), None)

    def clock_info(self) -> dict[str, Any]:
        """Facts about the device clock for the metadata (e.g. ``{"source": "host"}`` for a
        chip without a clock whose samples carry the host time of the request)."""
        return {}
