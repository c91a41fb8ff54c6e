"""Reading user files (JSON) with one-line errors that name the file and the problem: the
strict, size- and depth-capped reader of ``omniball.drivers.json_file``."""

from __future__ import annotations

import math

from omniball.drivers.json_file import MAX_JSON_BYTES, MAX_JSON_DEPTH, InputFileError, load_json_file

__all__ = ["MAX_JSON_BYTES", "MAX_JSON_DEPTH", "InputFileError", "finite_float", "load_json_file"]


def finite_float(x: float) -> float:
    if not math.isfinite(x):
        raise ValueError("not finite")
    return x
