"""Write a configuration dataclass as TOML, each field followed by its documentation line."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from handctl.config.fields import field_doc


def _scalar(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, Path):
        value = str(value)
    if isinstance(value, str):
        # JSON string escapes are valid TOML basic-string escapes.
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_scalar(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _is_table(value: Any) -> bool:
    return dataclasses.is_dataclass(value) or isinstance(value, dict)


def _items(obj: Any) -> list[tuple[str, Any, str]]:
    if dataclasses.is_dataclass(obj):
        return [(f.name, getattr(obj, f.name), field_doc(f)) for f in dataclasses.fields(obj)]
    return [(str(k), v, "") for k, v in obj.items()]


def _emit(obj: Any, prefix: str, lines: list[str]) -> None:
    items = _items(obj)
    for name, value, doc in items:
        if value is None or _is_table(value):
            continue
        lines.append(f"{name} = {_scalar(value)}")
        if doc:
            lines.append(f"# {doc}")
    for name, value, doc in items:
        if not _is_table(value):
            continue
        key = f"{prefix}.{name}" if prefix else name
        lines.append("")
        lines.append(f"[{key}]")
        if doc:
            lines.append(f"# {doc}")
        _emit(value, key, lines)


def dump_toml(obj: Any, header: str = "") -> str:
    """Render a dataclass (or nested dicts) as TOML text.

    ``None`` values are omitted (TOML has no null); each documented field is followed by a
    comment line with its documentation, as the configs in ``configs/`` are written.
    """
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    _emit(obj, "", lines)
    return "\n".join(lines).strip("\n") + "\n"
