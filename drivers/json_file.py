"""Reading a user's JSON file (waypoints, limits, truth, camera layout) strictly and boundedly:
at most :data:`MAX_JSON_BYTES` bytes (``/dev/zero`` or a huge file is refused, never read
whole), at most :data:`MAX_JSON_DEPTH` levels of nesting, UTF-8, no NaN/Infinity. Every
error is an :class:`InputFileError` naming the input (``what``), the path and the rule.

Here rather than in ``server/`` so ``omniball.drivers.camera`` reads its layout the same way;
the text itself is parsed by :func:`omniball.planner.json_text.loads_strict`, which the page's
path import uses too."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omniball.planner.errors import InvalidParameter
from omniball.planner.json_text import MAX_JSON_DEPTH as MAX_JSON_DEPTH  # re-exported
from omniball.planner.json_text import JsonTextError, loads_strict

#: The largest JSON input file read (bytes): far above any path, limits or layout file.
MAX_JSON_BYTES = 16 * 1024 * 1024


class InputFileError(InvalidParameter):
    """A user file is missing, unreadable, too large, too deep or not valid JSON."""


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


def load_json_file(path: str | Path, what: str) -> Any:
    """Parse the JSON file at ``path``; errors name ``what`` (e.g. ``--truth``) and the path."""
    p = Path(path)
    data = _read_capped(p, what)
    try:
        return loads_strict(data)
    except JsonTextError as exc:
        raise InputFileError(what, str(p), str(exc)) from None
