"""Errors of the command line. Kept apart from ``server.cli`` so ``python -m server.cli`` and
the installed ``omniball`` script share one class (running a module as ``__main__`` would
otherwise create a second ``UsageError``)."""

from __future__ import annotations


class UsageError(Exception):
    """A bad command-line input; printed as one line, exit code 2."""
