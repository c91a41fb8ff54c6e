"""Chart export: the CSV of a chart group (pure; every header carries its unit) and the PNG,
drawn in the browser from the charts' own canvases (``static/chart_export.js``, injected once
per client with :func:`omniball.web.teleop.run_js`)."""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

STATIC_DIR = Path(__file__).resolve().parent / "static"
#: A header is a name ending in its unit (``_s``, ``_m``, ``_deg``, ``_mm``, ``_m_s`` ...), or a
#: duty (dimensionless, [-1, 1]) or a 0/1 flag.
_HEADER = re.compile(r"^[a-z0-9_]+_(s|m|mm|deg|m_s|deg_s|m_s2|deg_s2)$|^duty_.+$|^saturated$")


class ExportRefused(ValueError):
    """A chart table that cannot be exported (a header without a unit, ragged columns)."""


@dataclass(frozen=True, slots=True)
class ChartTable:
    """Named columns of one chart group, all of one length."""

    columns: tuple[tuple[str, FloatArray], ...]

    def __post_init__(self) -> None:
        lengths = {len(c) for _, c in self.columns}
        if len(lengths) > 1:
            raise ExportRefused(f"columns have different lengths {sorted(lengths)}")
        for name, _ in self.columns:
            if not _HEADER.match(name):
                raise ExportRefused(f"column {name!r}: the header must end in its unit")

    def csv(self) -> str:
        """Comma-separated, one header line; NaN (no value) is an empty cell."""
        names = [name for name, _ in self.columns]
        lines = [",".join(_csv_name(n) for n in names)]
        n = len(self.columns[0][1]) if self.columns else 0
        for i in range(n):
            lines.append(",".join(_cell(float(c[i])) for _, c in self.columns))
        return "\n".join(lines) + "\n"


def _csv_name(name: str) -> str:
    # Motor names come from the geometry; quote one that would break the CSV.
    return f'"{name.replace(chr(34), chr(39))}"' if any(ch in name for ch in ',"\n') else name


def _cell(value: float) -> str:
    return "" if not math.isfinite(value) else f"{value:.6g}"


@cache
def chart_export_js() -> str:
    return (STATIC_DIR / "chart_export.js").read_text(encoding="utf-8")


def export_png_source(titles: tuple[str, ...], filename: str, heading: str) -> str:
    """The script that draws the charts titled ``titles`` into one PNG and downloads it."""
    args = ", ".join(json.dumps(v) for v in (list(titles), filename, heading))
    return f"{chart_export_js()}\nwindow.__omniballCharts.exportPng({args});"
