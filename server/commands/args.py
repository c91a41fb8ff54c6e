"""Argument types and openers shared by the subcommands; each error names the flag and the rule."""

from __future__ import annotations

import argparse

from omniball.server.errors import UsageError, setting_error
from omniball.server.storage import Database, StorageError, open_database

#: Record ids are SQLite INTEGER PRIMARY KEYs: positive and below 2**63.
MAX_RECORD_ID = 2**63 - 1


def record_id(text: str) -> int:
    """argparse ``type``: a record id, an integer in [1, 2**63 - 1]."""
    try:
        value = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: must be an integer id") from None
    if not 1 <= value <= MAX_RECORD_ID:
        raise argparse.ArgumentTypeError(f"{text!r}: must be an id within [1, 2**63 - 1]")
    return value


def open_db(path: str, flag: str = "--db") -> Database:
    """``open_database(path)``; a file that is not (or cannot be) the console's database is a
    UsageError naming ``flag`` and the rule."""
    try:
        return open_database(path)
    except StorageError as exc:
        raise UsageError(setting_error(flag, path, exc)) from None
