"""Exceptions raised by the motor drivers and the wire protocol.

Every driver failure is a :class:`DriverError`; callers that only care whether the link
works catch that. :class:`InvalidField` is a ``ValueError`` (not a DriverError): it reports
a programming or input error when building a message, not a link condition.
"""

from __future__ import annotations

from enum import IntEnum


class InvalidField(ValueError):
    """A message field or driver argument is outside its encodable range.

    Attributes: ``field`` (dotted name), ``value`` (the rejected value), ``rule`` (what is
    required).
    """

    def __init__(self, field: str, value: object, rule: str) -> None:
        super().__init__(f"{field}={value!r}: {rule}")
        self.field = field
        self.value = value
        self.rule = rule


class DriverError(Exception):
    """Base class of every error raised by a motor driver."""


class FrameError(DriverError):
    """A received frame is invalid: COBS, CRC, length, unknown type or bad version."""


class ForeignVersionError(FrameError):
    """A CRC-valid frame carries a protocol version this host does not speak.

    Attribute ``version`` is the version byte found on the wire.
    """

    def __init__(self, version: int, expected: int) -> None:
        super().__init__(f"frame protocol version {version}, expected {expected}")
        self.version = version
        self.expected = expected


class HandshakeError(DriverError):
    """HELLO answer does not match this host (version, motor count or schema hash)."""


class LinkError(DriverError):
    """The link is disconnected, timed out, or a command ran out of retries."""


class CommandRejected(DriverError):
    """The controller answered a COMMAND with NAK.

    Attributes ``code`` (the rejected ``protocol.CommandCode``) and ``reason`` (the
    ``protocol.NakReason``); typed as their base class, as the protocol imports this module.
    """

    def __init__(self, code: IntEnum, reason: IntEnum, seq: int) -> None:
        super().__init__(f"controller rejected {code.name} (seq {seq}): {reason.name}")
        self.code = code
        self.reason = reason
        self.seq = seq
