"""The operator's control session for in-process tests of ``ConsoleService`` (test helper)."""

from __future__ import annotations

import weakref

from omniball.server.console.service import ConsoleService
from omniball.web.service import ClientInfo, ClientKind

_OPS: weakref.WeakKeyDictionary[ConsoleService, str] = weakref.WeakKeyDictionary()


def operator(svc: ConsoleService) -> str:
    """The lease secret of session ``op`` on ``svc`` (opened on first use, then holding control)."""
    if svc not in _OPS:
        _OPS[svc] = svc.open_session(ClientInfo("op", ClientKind.API, "in-process"))
        svc.take_control(_OPS[svc])
    return _OPS[svc]
