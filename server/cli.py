"""The ``omniball`` command line: one subcommand per module in ``server/commands``.

Every user error prints one line on stderr and exits with code 2; an internal error (a bug)
prints one line too and exits 1 (``OMNIBALL_DEBUG=1`` shows its traceback). Nothing else prints
a traceback: :func:`main` is the one place exceptions become that line.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import NoReturn

from omniball.server.errors import (
    EXIT_INTERNAL_ERROR,
    EXIT_USER_ERROR,
    UsageError,
    debug_tracebacks,
    internal_error_line,
    user_error_line,
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: {message}")


Handler = Callable[[argparse.Namespace], int]


def build_parser() -> argparse.ArgumentParser:
    from omniball.server.commands import registry

    parser = _Parser(prog="omniball", description="Operator console for ball-drive robots.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for register in registry.COMMANDS:
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        handler: Handler = args.handler
        return handler(args)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:
        line = user_error_line(exc)
        if line is not None:
            print(f"error: {line}", file=sys.stderr)
            return EXIT_USER_ERROR
        if debug_tracebacks():
            raise
        print(f"error: {internal_error_line(exc)}", file=sys.stderr)
        return EXIT_INTERNAL_ERROR


__all__ = ["UsageError", "build_parser", "main"]

if __name__ == "__main__":
    sys.exit(main())
