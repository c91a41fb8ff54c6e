"""Printable markers: one SVG per marker of a layout, drawn at its true size in millimetres, so
printing at 100 % (no "fit to page") gives a black square of exactly ``size_m``.

Each sheet has the black square, a white quiet zone of one cell around it (the detector needs
white around the border) and, below, the marker id and its side in mm. Cells are ``rect``s
with no anti-aliasing issues; the pattern comes from ``cv2.aruco`` so it matches the detector.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
from omniball.drivers.camera.layout import MarkerLayout
from omniball.drivers.camera.opencv import cv2_module

QUIET_CELLS = 1  # the white margin, in cells: enough for the detector, and A4 takes a 15 cm marker
LABEL_MM = 8.0


def marker_bits(dictionary: str, marker_id: int) -> npt.NDArray[np.uint8]:
    """The marker's cells, border included, as a 0/1 array (1 = white), row 0 at the top."""
    cv2 = cv2_module()
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    n = int(d.markerSize) + 2
    img = np.asarray(cv2.aruco.generateImageMarker(d, marker_id, n, borderBits=1), dtype=np.uint8)
    out: npt.NDArray[np.uint8] = (img > 127).astype(np.uint8)
    return out


def marker_svg(dictionary: str, marker_id: int, size_m: float, label: str) -> str:
    """An SVG sheet of one marker whose black square is ``size_m`` wide."""
    bits = marker_bits(dictionary, marker_id)
    n = bits.shape[0]
    cell = size_m * 1000.0 / n
    quiet = QUIET_CELLS * cell
    side = size_m * 1000.0 + 2.0 * quiet
    height = side + LABEL_MM + 4.0
    w = f"{cell:.4f}"
    rects = [
        f'<rect x="{quiet + c * cell:.4f}" y="{quiet + r * cell:.4f}" width="{w}" height="{w}"/>'
        for r in range(n)
        for c in range(n)
        if bits[r, c] == 0
    ]
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{side:.4f}mm" height="{height:.4f}mm" '
        f'viewBox="0 0 {side:.4f} {height:.4f}">\n'
        f'<rect width="{side:.4f}" height="{height:.4f}" fill="white"/>\n'
        f'<g fill="black" shape-rendering="crispEdges">{"".join(rects)}</g>\n'
        f'<text x="{side / 2:.4f}" y="{side + LABEL_MM:.4f}" font-family="sans-serif" '
        f'font-size="{LABEL_MM * 0.7:.2f}" text-anchor="middle">{label}</text>\n</svg>\n'
    )


def write_marker_sheets(layout: MarkerLayout, out: Path) -> list[Path]:
    """Write ``<role>-<id>.svg`` for every marker of the layout into ``out``; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    items = [("ground", m.id, m.size_m) for m in layout.ground_markers]
    items.append(("robot", layout.robot_marker.id, layout.robot_marker.size_m))
    for role, mid, size in items:
        label = f"{layout.dictionary} id {mid} ({role}) - black square {size * 1000:.1f} mm - print at 100 %"
        path = out / f"{role}-{mid}.svg"
        path.write_text(marker_svg(layout.dictionary, mid, size, label), encoding="utf-8")
        written.append(path)
    return written
