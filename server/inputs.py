"""Reading user files (JSON) with one-line errors that name the file and the problem."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from planner.errors import InvalidParameter


class InputFileError(InvalidParameter):
    """A user file is missing, unreadable or not valid JSON."""


def _reject_constant(name: str) -> float:
    # JSON has no NaN/Infinity; Python's json accepts them unless told otherwise.
    raise ValueError(f"{name} is not allowed (numbers must be finite)")


def load_json_file(path: str | Path, what: str) -> Any:
    """Parse a JSON file strictly (no NaN/Infinity); errors name ``what`` and the path."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputFileError(what, str(p), "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(what, str(p), f"cannot read: {exc}") from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise InputFileError(
            what, str(p), f"invalid JSON at line {exc.lineno} col {exc.colno}: {exc.msg}"
        ) from None
    except ValueError as exc:
        raise InputFileError(what, str(p), str(exc)) from None


def finite_float(x: float) -> float:
    if not math.isfinite(x):
        raise ValueError("not finite")
    return x
