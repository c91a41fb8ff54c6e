"""Small helpers around viser GUI handles."""

from __future__ import annotations

from typing import Any


def set_value(handle: Any, value: object) -> None:
    """Assign a GUI input's value and send it to the browser.

    viser's ``value`` setter is not placed right after its getter, so mypy sees the property as
    read-only; assigning through ``Any`` keeps the rest of the code strictly typed.
    """
    handle.value = value
