"""Boundary checks for everything entering the storage layer; each raises InvalidRecord(field, ...).

JSON values are checked recursively so the error names the nested field
(``params.linear.accel_m_s2``) rather than failing inside ``json.dumps``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from enum import StrEnum
from typing import Any, TypeVar

from omniball.server.storage.errors import InvalidRecord

MAX_NAME_CHARS = 200
MAX_JSON_DEPTH = 64

E = TypeVar("E", bound=StrEnum)


def require_name(field: str, value: object) -> str:
    """A non-blank string of at most MAX_NAME_CHARS characters, returned unchanged."""
    if not isinstance(value, str):
        raise InvalidRecord(field, value, "must be a string")
    if not value.strip():
        raise InvalidRecord(field, value, "must not be empty or blank")
    if len(value) > MAX_NAME_CHARS:
        raise InvalidRecord(field, value, f"must be at most {MAX_NAME_CHARS} characters")
    return value


def require_id(field: str, value: object) -> int:
    """A positive integer id (bool is refused)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidRecord(field, value, "must be a positive integer")
    if value <= 0:
        raise InvalidRecord(field, value, "must be a positive integer")
    return value


def optional_id(field: str, value: object) -> int | None:
    """None or a positive integer id."""
    return None if value is None else require_id(field, value)


def require_limit(field: str, value: object, maximum: int = 100_000) -> int:
    """An integer count in 1..maximum."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= maximum:
        raise InvalidRecord(field, value, f"must be an integer in 1..{maximum}")
    return value


def require_finite(field: str, value: object) -> float:
    """A finite real number, returned as float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidRecord(field, value, "must be a number")
    v = float(value)
    if not math.isfinite(v):
        raise InvalidRecord(field, value, "must be finite")
    return v


def require_enum(field: str, value: object, enum: type[E]) -> E:
    """A member of ``enum`` given as the member or its string value."""
    if isinstance(value, enum):
        return value
    if isinstance(value, str):
        try:
            return enum(value)
        except ValueError:
            pass
    allowed = ", ".join(m.value for m in enum)
    raise InvalidRecord(field, value, f"must be one of: {allowed}")


def _check_json(field: str, value: object, depth: int) -> None:
    if depth > MAX_JSON_DEPTH:
        raise InvalidRecord(field, "...", f"must nest at most {MAX_JSON_DEPTH} levels")
    if value is None or isinstance(value, bool | str):
        return
    if isinstance(value, int | float):
        if not math.isfinite(value):
            raise InvalidRecord(field, value, "must be finite")
        return
    if isinstance(value, Mapping):
        for key, item in value.items():
            if not isinstance(key, str):
                raise InvalidRecord(f"{field}.{key!r}", key, "keys must be strings")
            _check_json(f"{field}.{key}", item, depth + 1)
        return
    if isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _check_json(f"{field}[{i}]", item, depth + 1)
        return
    raise InvalidRecord(field, value, f"must be JSON-serialisable (got {type(value).__name__})")


def json_dict_text(field: str, value: object) -> str:
    """Validate a JSON object (Mapping with str keys, finite numbers) and return its text."""
    if value is None:
        return "{}"
    if not isinstance(value, Mapping):
        raise InvalidRecord(field, value, "must be a JSON object (a dict with str keys)")
    _check_json(field, value, 0)
    return json.dumps(value, allow_nan=False, separators=(",", ":"))


def json_list_text(field: str, value: object) -> str:
    """Validate a JSON array (list or tuple, finite numbers) and return its text."""
    if not isinstance(value, list | tuple):
        raise InvalidRecord(field, value, "must be a JSON array (a list)")
    _check_json(field, value, 0)
    return json.dumps(value, allow_nan=False, separators=(",", ":"))


def column_names(field: str, value: object) -> tuple[str, ...]:
    """Distinct sample column names (each a valid name); may be empty for a run without samples."""
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise InvalidRecord(field, value, "must be a sequence of column names")
    names = tuple(require_name(f"{field}[{i}]", v) for i, v in enumerate(value))
    if len(set(names)) != len(names):
        raise InvalidRecord(field, value, "column names must be distinct")
    return names


def load_json(text: str) -> Any:
    """Parse a JSON column written by this module."""
    return json.loads(text)
