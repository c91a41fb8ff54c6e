"""Reading a user's JSON file (waypoints, limits, truth, camera layout) strictly and boundedly:
at most :data:`MAX_JSON_BYTES` bytes (``/dev/zero`` or a huge file is refused, never read
whole), at most :data:`MAX_JSON_DEPTH` levels of nesting, UTF-8, no NaN/Infinity. Every
error is an :class:`InputFileError` naming the input (``what``), the path and the rule.

Here rather than in ``server/`` so ``omniball.drivers.camera`` reads its layout the same way."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from omniball.planner.errors import InvalidParameter

#: The largest JSON input file read (bytes): far above any path, limits or layout file.
MAX_JSON_BYTES = 16 * 1024 * 1024
#: The deepest nesting of arrays and objects accepted (these files nest 3 or 4 levels).
MAX_JSON_DEPTH = 64


class InputFileError(InvalidParameter):
    """A user file is missing, unreadable, too large, too deep or not valid JSON."""


def _reject_constant(name: str) -> float:
    # JSON has no NaN/Infinity; Python's json accepts them unless told otherwise.
    raise ValueError(f"{name} is not allowed (numbers must be finite)")


def _read_capped(p: Path, what: str) -> bytes:
    try:
        with p.open("rb") as f:
            data = f.read(MAX_JSON_BYTES + 1)
    except FileNotFoundError:
        raise InputFileError(what, str(p), "file not found") from None
    except OSError as exc:
        raise InputFileError(what, str(p), f"cannot read: {exc.strerror or exc}") from None
    if len(data) > MAX_JSON_BYTES:
        raise InputFileError(
            what, str(p), f"larger than {MAX_JSON_BYTES // (1024 * 1024)} MiB, the cap of a JSON input file"
        )
    return data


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


def load_json_file(path: str | Path, what: str) -> Any:
    """Parse the JSON file at ``path``; errors name ``what`` (e.g. ``--truth``) and the path."""
    p = Path(path)
    data = _read_capped(p, what)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputFileError(
            what, str(p), f"not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})"
        ) from None
    try:
        value = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise InputFileError(
            what, str(p), f"invalid JSON at line {exc.lineno} col {exc.colno}: {exc.msg}"
        ) from None
    except RecursionError:
        raise InputFileError(what, str(p), f"nested deeper than {MAX_JSON_DEPTH} levels") from None
    except ValueError as exc:
        raise InputFileError(what, str(p), str(exc)) from None
    if _too_deep(value, MAX_JSON_DEPTH):
        raise InputFileError(what, str(p), f"nested deeper than {MAX_JSON_DEPTH} levels")
    return value
