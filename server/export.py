"""Run export: CSV (one column per stored quantity), the column-major JSON of the samples, and
MCAP on the console's Foxglove channels (written by ``omniball.server.foxglove.export``)."""

from __future__ import annotations

import csv
import io
import math
from typing import Any

import numpy as np
from omniball.server.foxglove.export import run_mcap
from omniball.server.storage import SampleTable

__all__ = ["columns_dict", "run_csv", "run_mcap"]


def run_csv(table: SampleTable) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(table.columns)
    for row in table.data:
        w.writerow(["" if not math.isfinite(v) else repr(float(v)) for v in row])
    return buf.getvalue()


def columns_dict(table: SampleTable) -> dict[str, Any]:
    """Column-major JSON form: ``{"columns": [...], "data": {name: [values, NaN → null]}}``."""
    out: dict[str, Any] = {}
    for i, c in enumerate(table.columns):
        col = table.data[:, i] if table.data.size else np.zeros(0)
        out[c] = [None if not math.isfinite(v) else float(v) for v in col]
    return {"columns": list(table.columns), "count": int(table.data.shape[0]), "data": out}
