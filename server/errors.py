"""Errors a user can cause at the command line or at start-up, and the one place that turns
any exception into the one line the CLI prints.

Kept apart from ``omniball.server.cli`` so ``python -m server.cli`` and the installed ``omniball``
script share one class (running a module as ``__main__`` would otherwise create a second
``UsageError``)."""

from __future__ import annotations

import os


class UserError(Exception):
    """A bad input from the user (a flag, a setting, a file, a device, a port). Its message is
    one line naming the input, its value and the rule; the CLI prints it and exits 2."""


class UsageError(UserError):
    """A bad command-line input; printed as one line, exit code 2."""


class StartupError(UserError):
    """``omniball serve`` cannot start with these settings (a file, the device, a port);
    the message names the setting."""


#: Exit codes: 2 for every user error, 1 for an internal error (a bug).
EXIT_USER_ERROR = 2
EXIT_INTERNAL_ERROR = 1
#: Set to 1 to get the traceback of an internal error instead of its one line.
DEBUG_ENV = "OMNIBALL_DEBUG"


def one_line(text: str, limit: int = 400) -> str:
    """``text`` on one line (newlines folded), at most ``limit`` characters."""
    flat = " ".join(str(text).split())
    return flat if len(flat) <= limit else flat[: limit - 1] + "…"


def user_error_line(exc: BaseException) -> str | None:
    """The one line of a user error, or None when ``exc`` is not one (a bug).

    User errors are :class:`UserError` (which :class:`omniball.server.settings.SettingsError` is) and
    the planner's errors (every one names its field, value and rule)."""
    from omniball.planner.errors import PlannerError

    if isinstance(exc, UserError | PlannerError):
        return one_line(str(exc))
    return None


def internal_error_line(exc: BaseException) -> str:
    """The one line printed for an unexpected exception, with how to see its traceback."""
    return one_line(
        f"internal error: {type(exc).__name__}: {exc} (a bug; {DEBUG_ENV}=1 prints the traceback)"
    )


def debug_tracebacks() -> bool:
    return os.environ.get(DEBUG_ENV, "") not in ("", "0")


def setting_error(field: str, value: object, exc: BaseException) -> str:
    """``field = value: rule`` for an error about one setting's value: the rule is the
    error's own ``rule`` when it has one (it then does not repeat the value), else its text."""
    rule = getattr(exc, "rule", None)
    return one_line(f"{field} = {value!r}: {rule if isinstance(rule, str) else exc}")
