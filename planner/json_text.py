"""Strict JSON text: UTF-8, no NaN/Infinity, at most :data:`MAX_JSON_DEPTH` levels of nesting.

The one JSON reader of every user file (waypoints, limits, truth, camera layout, the page's
path import): ``omniball.drivers.json_file`` adds the file reading and its size cap,
``omniball.planner.path_file`` the path formats. Pure: bytes in, a value or
:class:`JsonTextError` out.
"""

from __future__ import annotations

import json
from typing import Any

#: The deepest nesting of arrays and objects accepted (these files nest 3 or 4 levels).
MAX_JSON_DEPTH = 64


class JsonTextError(ValueError):
    """JSON text that is not UTF-8, not valid JSON, has NaN/Infinity or nests too deep;
    ``str(exc)`` is the rule broken."""


def _reject_constant(name: str) -> float:
    # JSON has no NaN/Infinity; Python's json accepts them unless told otherwise.
    raise ValueError(f"{name} is not allowed (numbers must be finite)")


def _too_deep(value: Any, limit: int) -> bool:
    """Whether ``value`` nests more than ``limit`` arrays/objects (stops at the limit)."""
    stack = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, dict | list):
            if depth > limit:
                return True
            stack.extend((c, depth + 1) for c in (v.values() if isinstance(v, dict) else v))
    return False


def utf8_text(data: bytes) -> str:
    """``data`` decoded as UTF-8; :class:`JsonTextError` names the first bad byte and its offset."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise JsonTextError(f"not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})") from None


def loads_strict(data: bytes) -> Any:
    """Parse UTF-8 JSON text; :class:`JsonTextError` names the rule (line and column if invalid)."""
    text = utf8_text(data)
    try:
        value = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise JsonTextError(f"invalid JSON at line {exc.lineno} col {exc.colno}: {exc.msg}") from None
    except RecursionError:
        raise JsonTextError(f"nested deeper than {MAX_JSON_DEPTH} levels") from None
    except ValueError as exc:
        raise JsonTextError(str(exc)) from None
    if _too_deep(value, MAX_JSON_DEPTH):
        raise JsonTextError(f"nested deeper than {MAX_JSON_DEPTH} levels")
    return value
