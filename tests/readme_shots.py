"""Screenshots for the README: a test calls :func:`readme_shot` where the page shows what a
README picture shows. It always writes ``test-artifacts/<name>.png``; only ``make screenshots``
(``OMNIBALL_README_SHOTS=1``) also writes the tracked ``docs/screenshots/<name>.png``, so
``make test`` never leaves a clone dirty."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "test-artifacts"
README_DIR = ROOT / "docs" / "screenshots"


def readme_shots_enabled() -> bool:
    return os.environ.get("OMNIBALL_README_SHOTS") == "1"


def readme_shot(page: Any, name: str, **kw: Any) -> Path:
    """Screenshot ``page`` to test-artifacts/<name>.png (and docs/screenshots/ when enabled)."""
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path), **kw)
    if readme_shots_enabled():
        README_DIR.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, README_DIR / f"{name}.png")
    return path
