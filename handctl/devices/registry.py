"""The single registry of device kinds: kind name -> device class (which names its config class).

Built-in kinds live in modules listed in :data:`_BUILTIN_MODULES` and are imported on first
use, so that importing the registry (and ``handctl --help``) stays fast.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from handctl.devices.base import Device, DeviceConfig, DeviceContext
from handctl.errors import ConfigError

_REGISTRY: dict[str, type[Device]] = {}
#: Each imports without its optional dependency (pyserial, pyusb, pyrealsense2 are imported
#: when a device connects), so every kind is listed whatever is installed.
_BUILTIN_MODULES = (
    "handctl.sim.devices",
    "handctl.devices.bno055",
    "handctl.devices.glove",
    "handctl.devices.realsense",
)
_loaded = False

D = TypeVar("D", bound=type[Device])


def register_device(kind: str) -> Callable[[D], D]:
    """Class decorator that registers a :class:`Device` subclass under ``kind``."""

    def decorate(cls: D) -> D:
        if kind in _REGISTRY and _REGISTRY[kind] is not cls:
            raise ValueError(f"device kind {kind!r} is registered twice")
        _REGISTRY[kind] = cls
        return cls

    return decorate


def _ensure_builtins() -> None:
    global _loaded
    if not _loaded:
        for module in _BUILTIN_MODULES:
            importlib.import_module(module)
        _loaded = True


def device_kinds() -> dict[str, type[Device]]:
    """All registered kinds, built-ins included."""
    _ensure_builtins()
    return dict(sorted(_REGISTRY.items()))


def device_class(kind: str, *, key: str = "kind") -> type[Device]:
    """The device class for ``kind``; ConfigError naming ``key`` when the kind is unknown."""
    kinds = device_kinds()
    if kind not in kinds:
        raise ConfigError(f"{key}: unknown device kind {kind!r}; known kinds: {', '.join(kinds)}")
    return kinds[kind]


def config_class_for(key: str, table: Mapping[str, Any]) -> type[DeviceConfig]:
    """Resolver for the config loader: pick a device table's config class from its ``kind``."""
    kind = table.get("kind")
    if not isinstance(kind, str) or not kind:
        raise ConfigError(f"{key}.kind: required key is missing (the device kind)")
    return device_class(kind, key=f"{key}.kind").config_class


def create_device(name: str, config: DeviceConfig, context: DeviceContext) -> Device:
    """Build (not connect) the device ``name`` from its config."""
    return device_class(config.kind, key=f"devices.{name}.kind")(name, config, context)
