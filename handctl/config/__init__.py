"""Typed configuration: dataclasses loaded from TOML with strict key checking.

See :mod:`handctl.config.loader` for loading and overrides and :mod:`handctl.config.dump` for
writing the resolved configuration next to outputs.
"""

from handctl.config.dump import dump_toml
from handctl.config.fields import doc_field
from handctl.config.loader import apply_overrides, from_mapping, load_toml, parse_overrides

__all__ = [
    "apply_overrides",
    "doc_field",
    "dump_toml",
    "from_mapping",
    "load_toml",
    "parse_overrides",
]
