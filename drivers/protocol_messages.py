"""omniball wire protocol, the schema: constants, enums, byte layouts, ``SCHEMA_HASH`` and the
message types, each validating its fields where a program builds it (``InvalidField`` names
the field, the value and the rule). Framing, encoding and decoding are
``omniball.drivers.protocol``, which re-exports every name here. See docs/protocol.md.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Final

from omniball.drivers.errors import InvalidField

PROTOCOL_VERSION: Final[int] = 1
MAX_MOTORS: Final[int] = 8
DUTY_FULL_SCALE: Final[int] = 32767
# Largest COBS body any valid frame can have (8-motor telemetry is 62 B before COBS).
MAX_BODY_BYTES: Final[int] = 128


class MsgType(IntEnum):
    SETPOINT = 1
    TELEMETRY = 2
    COMMAND = 3
    ACK = 4
    NAK = 5


class CommandCode(IntEnum):
    HELLO = 1
    ARM = 2
    DISARM = 3
    CLEAR_FAULT = 4
    SET_WATCHDOG = 5
    ESTOP = 6


class ControllerState(IntEnum):
    DISARMED = 0
    ARMED = 1
    FAULT = 2
    ESTOP = 3


class Fault(IntFlag):
    NONE = 0
    LINK = 1  # setpoint watchdog tripped
    ESTOP = 2
    OVERCURRENT = 4
    UNDERVOLTAGE = 8
    RESET = 16  # controller rebooted since the last CLEAR_FAULT


class NakReason(IntEnum):
    BAD_STATE = 1
    BAD_ARGUMENT = 2
    UNKNOWN_COMMAND = 3
    LATCHED = 4


FAULT_MASK: Final[int] = int(
    Fault.LINK | Fault.ESTOP | Fault.OVERCURRENT | Fault.UNDERVOLTAGE | Fault.RESET
)

# struct layouts after the 2-byte header; "{n}" is the motor count of the frame.
HEADER_FMT: Final[str] = "<BB"
SETPOINT_FMT: Final[str] = "<HBB{n}h"  # seq, flags, n, duty[n]
TELEMETRY_FMT: Final[str] = "<HIB{n}i{n}hHB"  # last_seq, time_us, n, enc[n], duty[n], faults, state
COMMAND_FMT: Final[str] = "<HBI"  # seq, code, arg
ACK_FMT: Final[str] = "<HBBHBBI"  # seq, code, state, faults, version, motor_count, schema_hash
NAK_FMT: Final[str] = "<HBB"  # seq, code, reason
SETPOINT_FLAG_ENABLE: Final[int] = 0x01


def _enum_text(enum: type[IntEnum] | type[IntFlag]) -> str:
    # __members__ (not iteration) so NONE=0 and aliases are included on every Python.
    members = ",".join(f"{name}={m.value}" for name, m in enum.__members__.items())
    return f"{enum.__name__}:{members}"


def schema_text() -> str:
    """Canonical description of every layout and enum; SCHEMA_HASH is its CRC-32."""
    lines = [
        f"omniball protocol v{PROTOCOL_VERSION} max_motors={MAX_MOTORS}",
        "frame=00|cobs(payload|crc16_xmodem_le)|00",
        f"header={HEADER_FMT} version,type",
        f"SETPOINT={MsgType.SETPOINT.value}:{SETPOINT_FMT} flags.enable={SETPOINT_FLAG_ENABLE}",
        f"TELEMETRY={MsgType.TELEMETRY.value}:{TELEMETRY_FMT}",
        f"COMMAND={MsgType.COMMAND.value}:{COMMAND_FMT}",
        f"ACK={MsgType.ACK.value}:{ACK_FMT}",
        f"NAK={MsgType.NAK.value}:{NAK_FMT}",
        f"duty_full_scale={DUTY_FULL_SCALE}",
    ]
    lines += [_enum_text(e) for e in (CommandCode, ControllerState, Fault, NakReason)]
    return "\n".join(lines) + "\n"


SCHEMA_HASH: Final[int] = zlib.crc32(schema_text().encode("ascii")) & 0xFFFFFFFF


# ---------------------------------------------------------------- validation helpers
def _check_int(field: str, value: object, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise InvalidField(field, value, f"must be an int in [{lo}, {hi}]")


def _check_enum(field: str, value: object, enum: type[IntEnum]) -> None:
    if not isinstance(value, enum):
        raise InvalidField(field, value, f"must be a {enum.__name__} member")


def _check_faults(field: str, value: object) -> None:
    if not isinstance(value, Fault) or int(value) & ~FAULT_MASK:
        raise InvalidField(field, value, f"must be a Fault with only bits {FAULT_MASK:#x}")


def _check_vector(field: str, value: object, lo: int, hi: int) -> None:
    if not isinstance(value, tuple) or not 1 <= len(value) <= MAX_MOTORS:
        raise InvalidField(field, value, f"must be a tuple of 1..{MAX_MOTORS} ints")
    for i, item in enumerate(value):
        _check_int(f"{field}[{i}]", item, lo, hi)


U16: Final[int] = 0xFFFF
U32: Final[int] = 0xFFFFFFFF
I32_MIN: Final[int] = -(2**31)
I32_MAX: Final[int] = 2**31 - 1


# ---------------------------------------------------------------- messages
@dataclass(frozen=True, slots=True)
class Setpoint:
    """Host → controller duty stream. duty in counts, ±DUTY_FULL_SCALE = ±100 %."""

    seq: int
    enable: bool
    duty: tuple[int, ...]

    def __post_init__(self) -> None:
        _check_int("Setpoint.seq", self.seq, 0, U16)
        if not isinstance(self.enable, bool):
            raise InvalidField("Setpoint.enable", self.enable, "must be a bool")
        _check_vector("Setpoint.duty", self.duty, -DUTY_FULL_SCALE, DUTY_FULL_SCALE)


@dataclass(frozen=True, slots=True)
class Telemetry:
    """Controller → host status. last_seq = seq of the last APPLIED setpoint."""

    last_seq: int
    time_us: int
    encoders: tuple[int, ...]
    duty: tuple[int, ...]
    faults: Fault
    state: ControllerState

    def __post_init__(self) -> None:
        _check_int("Telemetry.last_seq", self.last_seq, 0, U16)
        _check_int("Telemetry.time_us", self.time_us, 0, U32)
        _check_vector("Telemetry.encoders", self.encoders, I32_MIN, I32_MAX)
        _check_vector("Telemetry.duty", self.duty, -DUTY_FULL_SCALE, DUTY_FULL_SCALE)
        if len(self.duty) != len(self.encoders):
            raise InvalidField(
                "Telemetry.duty", self.duty, f"must have len(encoders)={len(self.encoders)} items"
            )
        _check_faults("Telemetry.faults", self.faults)
        _check_enum("Telemetry.state", self.state, ControllerState)


@dataclass(frozen=True, slots=True)
class Command:
    """Reliable host → controller command; arg is the SET_WATCHDOG timeout in ms."""

    seq: int
    code: CommandCode
    arg: int = 0

    def __post_init__(self) -> None:
        _check_int("Command.seq", self.seq, 0, U16)
        _check_enum("Command.code", self.code, CommandCode)
        _check_int("Command.arg", self.arg, 0, U32)


@dataclass(frozen=True, slots=True)
class Ack:
    """Positive answer to a Command; version/motor_count/schema_hash are filled for HELLO."""

    seq: int
    code: CommandCode
    state: ControllerState
    faults: Fault
    version: int = 0
    motor_count: int = 0
    schema_hash: int = 0

    def __post_init__(self) -> None:
        _check_int("Ack.seq", self.seq, 0, U16)
        _check_enum("Ack.code", self.code, CommandCode)
        _check_enum("Ack.state", self.state, ControllerState)
        _check_faults("Ack.faults", self.faults)
        _check_int("Ack.version", self.version, 0, 0xFF)
        _check_int("Ack.motor_count", self.motor_count, 0, MAX_MOTORS)
        _check_int("Ack.schema_hash", self.schema_hash, 0, U32)


@dataclass(frozen=True, slots=True)
class Nak:
    """Negative answer to a Command."""

    seq: int
    code: CommandCode
    reason: NakReason

    def __post_init__(self) -> None:
        _check_int("Nak.seq", self.seq, 0, U16)
        _check_enum("Nak.code", self.code, CommandCode)
        _check_enum("Nak.reason", self.reason, NakReason)


Message = Setpoint | Telemetry | Command | Ack | Nak
