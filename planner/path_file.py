"""Path files: the waypoint JSON the CLI reads (``{"waypoints": [{x_m, y_m, heading_deg}, …]}``)
and CSV with the header ``x_m,y_m,heading_deg``, both ways, from bytes (pure: no file I/O).

JSON text is read by :func:`omniball.planner.json_text.loads_strict`, as
``omniball.drivers.json_file`` reads the CLI's files, and each
waypoint is checked by :func:`~planner.waypoints.waypoints_from_json`, so the page refuses
exactly what the CLI refuses. Every error is a :class:`PathFileError` naming the file, the
row (CSV) and the field.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass

from omniball.planner.errors import InvalidParameter
from omniball.planner.json_text import JsonTextError, loads_strict, utf8_text
from omniball.planner.waypoints import Waypoint, waypoint_from_json, waypoints_from_json

#: The largest path file accepted from the page (bytes): far above any hand-made path.
MAX_PATH_FILE_BYTES = 1024 * 1024
CSV_HEADER = ("x_m", "y_m", "heading_deg")


class PathFileError(InvalidParameter):
    """A path file is refused; the message names the file, the row (CSV) and the field."""


def _csv_number(text: str) -> object:
    """A CSV cell as a float if it is a number, else the text (refused by the field check)."""
    try:
        return float(text)
    except ValueError:
        return text.strip()


@dataclass(frozen=True, slots=True)
class PathFile:
    """A parsed path file: its waypoints and, for CSV, the file row (1-based) of each."""

    name: str
    waypoints: tuple[Waypoint, ...]
    rows: tuple[int, ...] | None = None

    def where(self, index: int) -> str:
        """Where waypoint ``index`` came from: ``p.csv row 4 waypoints[2]`` / ``p.json waypoints[2]``."""
        row = f" row {self.rows[index]}" if self.rows is not None else ""
        return f"{self.name}{row} waypoints[{index}]"


def waypoints_from_csv(data: bytes, name: str = "path.csv") -> tuple[Waypoint, ...]:
    """Parse CSV with the header ``x_m,y_m,heading_deg`` (then one waypoint per row)."""
    return read_csv(data, name).waypoints


def read_csv(data: bytes, name: str = "path.csv") -> PathFile:
    """:func:`waypoints_from_csv` keeping the row of each waypoint."""
    try:
        text = utf8_text(data)
    except JsonTextError as exc:
        raise PathFileError(name, "…", str(exc)) from None
    reader = csv.reader(io.StringIO(text.lstrip("\ufeff")))
    rows = [(n, r) for n, r in enumerate(reader, start=1) if any(c.strip() for c in r)]
    if not rows:
        raise PathFileError(name, "", f"is empty: the first row must be the header {','.join(CSV_HEADER)}")
    line, header = rows[0]
    if tuple(c.strip() for c in header) != CSV_HEADER:
        want = ",".join(CSV_HEADER)
        raise PathFileError(f"{name} row {line} (header)", ",".join(header), f"must be {want}")
    body = rows[1:]
    if len(body) < 2:
        raise PathFileError(f"{name} waypoints", len(body), "needs at least 2 rows after the header")
    out = []
    for k, (line, row) in enumerate(body):
        if len(row) != len(CSV_HEADER):
            raise PathFileError(f"{name} row {line}", ",".join(row), f"must have {len(CSV_HEADER)} fields")
        item = {key: _csv_number(cell) for key, cell in zip(CSV_HEADER, row, strict=True)}
        try:
            out.append(waypoint_from_json(item, k))
        except InvalidParameter as exc:
            raise PathFileError(f"{name} row {line} {exc.field}", exc.value, exc.rule) from None
    return PathFile(name, tuple(out), tuple(n for n, _ in body))


def waypoints_from_json_bytes(data: bytes, name: str = "path.json") -> tuple[Waypoint, ...]:
    """Parse the CLI's waypoint JSON (``{"waypoints": [...]}`` or a bare list)."""
    try:
        value = loads_strict(data)
    except JsonTextError as exc:
        raise PathFileError(name, "…", str(exc)) from None
    try:
        return waypoints_from_json(value)
    except InvalidParameter as exc:
        raise PathFileError(f"{name} {exc.field}", exc.value, exc.rule) from None


def parse_path_file(name: str, data: bytes) -> tuple[Waypoint, ...]:
    """A path file by its name's extension: ``.json`` or ``.csv``."""
    return read_path_file(name, data).waypoints


def read_path_file(name: str, data: bytes) -> PathFile:
    """:func:`parse_path_file` keeping where each waypoint came from."""
    if len(data) > MAX_PATH_FILE_BYTES:
        raise PathFileError(name, f"{len(data)} bytes", f"must be at most {MAX_PATH_FILE_BYTES} bytes")
    lower = name.lower()
    if lower.endswith(".csv"):
        return read_csv(data, name)
    if lower.endswith(".json"):
        return PathFile(name, waypoints_from_json_bytes(data, name))
    raise PathFileError("file name", name, "must end in .json or .csv")


def _deg(w: Waypoint) -> float:
    return round(math.degrees(w.heading_rad), 9) + 0.0


def waypoints_to_json(waypoints: Sequence[Waypoint]) -> str:
    """The CLI's waypoint JSON, one waypoint per line (headings in degrees, rounded to 1e-9)."""
    lines = [
        json.dumps({"x_m": w.x_m, "y_m": w.y_m, "heading_deg": _deg(w)}) for w in waypoints
    ]
    return '{"waypoints": [\n  ' + ",\n  ".join(lines) + "\n]}\n"


def waypoints_to_csv(waypoints: Sequence[Waypoint]) -> str:
    """CSV with the header ``x_m,y_m,heading_deg`` (numbers as Python's shortest repr)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_HEADER)
    for p in waypoints:
        w.writerow([repr(p.x_m), repr(p.y_m), repr(_deg(p))])
    return buf.getvalue()
