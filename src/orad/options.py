"""Typed, documented config fields.

Every config in orad is a frozen dataclass whose fields carry a one-line help text. The same text is the
field's documentation and the CLI's `--help`, so the two cannot drift apart.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any


def option(default: Any, help: str) -> Any:  # noqa: A002 - `help` reads best at call sites
    """A dataclass field with a default and a help text."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable defaults are not allowed in configs; use a tuple")
    return dataclasses.field(default=default, metadata={"help": help})


def field_help(cls: type, name: str) -> str:
    return next(f.metadata.get("help", "") for f in dataclasses.fields(cls) if f.name == name)


def field_types(cls: type) -> dict[str, Any]:
    """Resolved type hints of a dataclass (the module uses `from __future__ import annotations`)."""
    return typing.get_type_hints(cls)


def config_from_json(cls: type, values: dict):
    """Rebuild a config dataclass from its JSON form (JSON has lists where configs hold tuples)."""
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
