"""Documented dataclass fields: the documentation travels with the field into dumped TOML."""

from __future__ import annotations

import copy
import dataclasses
from typing import Any


def doc_field(default: Any = dataclasses.MISSING, doc: str = "", **kwargs: Any) -> Any:
    """A dataclass field with a one-line documentation string.

    Mutable defaults (lists, dicts, dataclass instances) are copied per instance.

    Parameters
    ----------
    default
        The default value; omit for a required field.
    doc
        One line that says what the field means, with its unit.
    """
    metadata = {"doc": doc}
    mutable = isinstance(default, (list, dict)) or (
        dataclasses.is_dataclass(default) and not isinstance(default, type)
    )
    if mutable:
        proto = default
        return dataclasses.field(
            default_factory=lambda: copy.deepcopy(proto), metadata=metadata, **kwargs
        )
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def field_doc(f: dataclasses.Field) -> str:
    """The documentation string of a dataclass field ('' when it has none)."""
    return str(f.metadata.get("doc", ""))
