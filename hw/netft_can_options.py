"""The options of :class:`hw.netft_can.NetFTCAN` (``[hardware] sensor_options`` with
``netft-can``): their defaults, bounds and checks."""

from __future__ import annotations

from typing import Any, Literal

import can
from pydantic import ConfigDict, Field, ValidationInfo, field_validator, model_validator
from pydantic_core import PydanticCustomError

from hw.interfaces import DriverOptions, checks
from hw.netft_can_protocol import (
    DEFAULT_BASE_ID,
    LONG_REPLY_OFFSETS,
    MAX_STANDARD_ID,
    OPCODE_BIAS,
    OPCODE_CLEAR_LATCH,
    OPCODE_REQUEST_LONG,
    OPCODE_REQUEST_SHORT,
    SHORT_REPLY_OFFSETS,
)
from hw.netft_common import require_flag, require_int, require_positive, require_seconds

# Physical bounds of the options (not defaults: those are in NetFTCANOptions alone).
_MAX_REPLY_S = 1.0  # a reply set takes well under a millisecond on the wire, even at 125 kbit/s
_MAX_WAIT_S = 30.0  # any other timeout or start-up wait
# option -> (lowest, highest, what it is), checked by one validator.
_INTEGERS = {
    "bitrate": (1, 1_000_000, "bit/s matching the box's DIP switches; none: the interface's"),
    "base_id": (0, MAX_STANDARD_ID, "an 11-bit CAN ID"),
    **dict.fromkeys(("long_opcode", "bias_opcode", "clear_latch_opcode"), (0, 0xFF, "one byte")),
    "start_attempts": (1, 100, "requests"),
}
# Where the counts per unit are, for the messages: the CAN protocol does not carry them.
_CPF_WHERE = (
    "; the CAN protocol does not report it: read cfgcpf/cfgcpt from the box's "
    "/netftapi2.xml page or TCP READCALINFO (counts per N and per N·m)"
)


def _check_interface(name: str, interface: Any) -> str | None:
    if interface is not None and interface not in can.interfaces.VALID_INTERFACES:
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        raise ValueError(
            f"interface {interface!r} is not a python-can interface; use one of: {known}"
        )
    return interface


def _check_integer(name: str, value: Any) -> int | None:
    if name == "bitrate" and value is None:
        return None
    return require_int(name, value, *_INTEGERS[name])


def _check_reply_offsets(name: str, value: Any) -> tuple[int, ...]:
    offsets = tuple(value) if isinstance(value, list | tuple) else ()
    ids = all(isinstance(o, int) and 1 <= o <= MAX_STANDARD_ID for o in offsets)
    if len(set(offsets)) != 4 or len(offsets) != 4 or not ids:
        raise ValueError(
            f"long_reply_offsets must be 4 distinct ID offsets in 1..0x7FF "
            f"(default (1, 2, 3, 4)); got {value!r}"
        )
    return offsets


def _check_scale_factors(name: str, value: Any) -> tuple[float, ...]:
    factors = tuple(value) if isinstance(value, list | tuple) else (value,)
    if len(factors) != 6:
        raise ValueError(
            f"short_scale_factors must be 6 numbers (READCALINFO scaleFactors, Fx..Tz); "
            f"got {len(factors)}"
        )
    return tuple(
        require_positive(f"short_scale_factors[{i}]", f, "dimensionless")
        for i, f in enumerate(factors)
    )


def _check_counts(name: str, value: Any) -> float:
    if value is None:
        message = f"{name} is required{_CPF_WHERE}"
        raise PydanticCustomError("missing", "{message}", {"message": message})
    unit = "counts/N" if name == "counts_per_force" else "counts/(N·m)"
    return require_positive(name, value, unit, _CPF_WHERE)


def _check_seconds(name: str, value: Any) -> float:
    return require_seconds(name, value, _MAX_REPLY_S if name == "reply_timeout_s" else _MAX_WAIT_S)


# option -> its check (name, value) -> value.
_CHECKS = {
    "interface": _check_interface,
    **dict.fromkeys(_INTEGERS, _check_integer),
    "long_reply_offsets": _check_reply_offsets,
    **dict.fromkeys(("counts_per_force", "counts_per_torque"), _check_counts),
    "short_scale_factors": _check_scale_factors,
    **dict.fromkeys(("status_is_upper_half", "deliver_invalid"), require_flag),
    **dict.fromkeys(("reply_timeout_s", "receive_timeout_s", "start_timeout_s"), _check_seconds),
}

# What a missing transport option is, for the messages (both optional when a bus is given).
_NEEDED = {
    "interface": "interface is required when no bus is given (a python-can interface name such "
    "as 'socketcan', 'pcan', 'kvaser' or 'virtual')",
    "channel": "channel is required with interface=... (e.g. 'can0' for socketcan, "
    "'PCAN_USBBUS1' for pcan, any name for virtual)",
}


class NetFTCANOptions(DriverOptions):
    """The options of :class:`NetFTCAN` (``[hardware] sensor_options`` with ``netft-can``).

    ``interface`` and ``channel`` (required unless a bus is given to the driver: validate with
    ``context={"bus": True}`` then) and the counts per unit (always required) have no default:
    a simulated world's emulator gives its own bus and counts, so behind one the
    configuration lets them be left out."""

    model_config = ConfigDict(title="netft-can options")

    interface: str | None = Field(
        None,
        validate_default=True,
        description="-, python-can interface: socketcan, pcan, kvaser, virtual... (required)",
    )
    channel: str | int | None = Field(
        None, validate_default=True, description="-, python-can channel: can0... (required)"
    )
    bitrate: int | None = Field(None, description="bit/s, none: the interface's setting")
    base_id: int = Field(DEFAULT_BASE_ID, description="-, 11-bit base ID (DIP switches) [U]")
    mode: Literal["short", "long"] = Field("short", description="-, 16- or 32-bit replies")
    long_opcode: int = Field(OPCODE_REQUEST_LONG, description="-, REQUEST LONG opcode [I]")
    long_reply_offsets: tuple[int, ...] = Field(
        LONG_REPLY_OFFSETS, description="-, the 4 REQUEST LONG reply ID offsets [I]"
    )
    bias_opcode: int = Field(OPCODE_BIAS, description="-, BIAS opcode")
    clear_latch_opcode: int = Field(OPCODE_CLEAR_LATCH, description="-, CLEAR LATCH opcode [U]")
    counts_per_force: float | None = Field(
        None,
        validate_default=True,
        description="counts/N, required: cfgcpf of the box's /netftapi2.xml or TCP READCALINFO",
    )
    counts_per_torque: float | None = Field(
        None,
        validate_default=True,
        description="counts/(N·m), required: cfgcpt of /netftapi2.xml or TCP READCALINFO",
    )
    short_scale_factors: tuple[float, ...] = Field(
        (1.0,) * 6, description="-, six factors of the 16-bit values, Fx..Tz [I]"
    )
    status_is_upper_half: bool = Field(True, description="-, short status half [U]")
    reply_timeout_s: float = Field(0.005, description="s, answer wait, then re-sent (at most 1)")
    receive_timeout_s: float = Field(0.1, description="s, silence taken as a timeout (at most 30)")
    start_timeout_s: float = Field(0.5, description="s, real time of the link check (at most 30)")
    start_attempts: int = Field(3, description="-, requests of the link check (1..100)")
    deliver_invalid: bool = Field(False, description="-, keep the counts of invalid samples")

    @field_validator("interface", "channel", mode="after")
    @classmethod
    def _transport_given(cls, value: Any, info: ValidationInfo) -> Any:
        if value is None and not (info.context or {}).get("bus"):
            raise PydanticCustomError("missing", "{message}", {"message": _NEEDED[info.field_name]})
        return value

    _checked = checks(_CHECKS)

    @model_validator(mode="after")
    def _together(self) -> NetFTCANOptions:
        names = ("long_opcode", "bias_opcode", "clear_latch_opcode")
        opcodes = {name: getattr(self, name) for name in names}
        if len(set(opcodes.values()) | {OPCODE_REQUEST_SHORT}) != len(opcodes) + 1:
            raise ValueError(
                f"long_opcode, bias_opcode and clear_latch_opcode must differ from each other "
                f"and from REQUEST SHORT 0x02; got {opcodes}"
            )
        highest = max(self.reply_offsets)
        if self.base_id + highest > MAX_STANDARD_ID:
            raise ValueError(
                f"base_id 0x{self.base_id:X} + reply offset {highest} leaves the 11-bit "
                f"ID range; use a base_id <= 0x{MAX_STANDARD_ID - highest:X} "
                f"(set by the box's DIP switches)"
            )
        return self

    @property
    def reply_offsets(self) -> tuple[int, ...]:
        """The reply ID offsets of this mode's request."""
        return SHORT_REPLY_OFFSETS if self.mode == "short" else self.long_reply_offsets
