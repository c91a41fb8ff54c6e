"""The ``omniball`` command line: one subcommand per module in ``server/commands``.

Every user error prints one line on stderr and exits with code 2; an internal error (a bug)
prints one line too and exits 1 (``OMNIBALL_DEBUG=1`` shows its traceback). Nothing else prints
a traceback: :func:`main` is the one place exceptions become that line.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from omniball.server.errors import (
    EXIT_INTERNAL_ERROR,
    EXIT_USER_ERROR,
    UsageError,
    debug_tracebacks,
    internal_error_line,
    user_error_line,
)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are :class:`UsageError`; a subcommand's parser adds its
    arguments (``configure``) the first time it parses or formats its help, so the top level
    imports no command module."""

    def __init__(
        self, *args: Any, configure: Callable[[argparse.ArgumentParser], None] | None = None, **kwargs: Any
    ) -> None:
        super().__init__(*args, **kwargs)
        self._configure = configure

    def _configured(self) -> None:
        configure, self._configure = self._configure, None
        if configure is not None:
            configure(self)

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        self._configured()
        return super().parse_known_args(args, namespace)

    def format_usage(self) -> str:
        self._configured()
        return super().format_usage()

    def format_help(self) -> str:
        self._configured()
        return super().format_help()

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: {message}")


Handler = Callable[[argparse.Namespace], int]


def build_parser() -> argparse.ArgumentParser:
    from omniball.server.commands import registry

    parser = _Parser(prog="omniball", description="Operator console for ball-drive robots.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for command in registry.COMMANDS:
        sub.add_parser(command.name, help=command.help, configure=command.add_arguments)
    return parser


#: OpenBLAS starts one thread per core when numpy loads (about 50 ms of a CLI start on a busy
#: 2-core host) and keeps them; the console's matrices are 3x4, so one thread is all it uses.
#: Set before any numpy import (the commands import it lazily); the user's value wins.
BLAS_THREADS_ENV = ("OPENBLAS_NUM_THREADS", "1")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    os.environ.setdefault(*BLAS_THREADS_ENV)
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
