"""The options of :class:`hw.netft_udp.NetFTUDP` (``[hardware] sensor_options`` with
``netft-udp``): defaults, bounds, checks, and the calibration and tracker built from them."""

from __future__ import annotations

import functools
import ipaddress
import math
import re
from typing import Literal

from pydantic import ConfigDict, Field, model_validator

from hw.interfaces import DriverOptions, checks
from hw.netft_common import require_flag, require_int, require_seconds
from hw.netft_protocol import Calibration, RDTCommand
from hw.netft_sequence import SequenceTracker

# Physical bounds of the options (not defaults: those are in NetFTUDPOptions alone).
_MAX_WAIT_S = 30.0  # any one start-up wait or timeout
_MAX_START_S = 60.0  # the whole start: (1 + start_retries) × start_retry_interval_s
_MAX_RATE_HZ = 10_000.0  # Net F/T 7000 Hz, Ethernet Axia 7812 Hz
_RESYNC_STEP = 64  # records between two consecutive records of a resync run (loss allowed)
# option -> (lowest, highest, what it counts), checked by one validator.
_INTEGERS = {
    "start_retries": (0, 100, "0 = send start once"),
    "sequence_slack": (1, 4_096, "records"),
    # The window is a bit mask updated per record.
    "sequence_window": (1, 16_384, "records"),
    # A larger jump is ambiguous in 32-bit sequence arithmetic.
    "max_sequence_jump": (1, (1 << 31) - 1, "records"),
    "resync_records": (2, 1_000, "consistent records"),
}
_HOST_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


def _require_port(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= 0xFFFF:
        raise ValueError(f"{name} must be a port number in 1..65535; got {value!r}")
    return value


def _require_host(name: str, value: object) -> str:
    """An IPv4 address or a host name (letters, digits, hyphens, dots): a name with a space
    or a slash is a typo, better said now than as a resolver error at start-up."""
    if not isinstance(value, str) or not value.strip():
        raise ValueError(
            f"host must be the sensor's IP address or name (e.g. 192.168.1.1); got {value!r}"
        )
    host = value.strip()
    try:
        ipaddress.IPv4Address(host)
        return host
    except ValueError:
        pass
    labels = host.rstrip(".").split(".")
    if len(host) > 253 or not all(_HOST_LABEL.match(label) for label in labels):
        raise ValueError(
            f"host {value!r} is neither an IPv4 address nor a host name (letters, digits, "
            "hyphens, dots); give the sensor's address, e.g. 192.168.1.1"
        )
    if all(label.isdigit() for label in labels):
        raise ValueError(f"host {value!r} is not a valid IPv4 address (e.g. 192.168.1.1)")
    return host


def _require_bind_address(name: str, value: object) -> str | None:
    """None (the kernel's route to the sensor picks the interface) or this host's IPv4
    address on the link to the sensor; never the wildcard, which listens everywhere."""
    if value is None:
        return None
    fix = (
        "give the IPv4 address of this computer's interface on the sensor's link (e.g. "
        "192.168.1.100), or leave bind_address out to let the route to the sensor choose"
    )
    try:
        address = ipaddress.IPv4Address(value.strip() if isinstance(value, str) else value)
    except (ValueError, TypeError):
        raise ValueError(f"bind_address {value!r} is not an IPv4 address: {fix}") from None
    if not isinstance(value, str):
        raise ValueError(f"bind_address must be a string such as '192.168.1.100': {fix}")
    if address.is_unspecified or address.is_multicast or str(address) == "255.255.255.255":
        raise ValueError(
            f"bind_address {value!r} is not one interface (it would listen on every interface"
            f" or a group): {fix}"
        )
    return str(address)


def _require_start_code(name: str, code: object) -> int | None:
    """The ``start_command`` option alone: None (the mode's own code) or a start code."""
    if code is None:
        return None
    not_a_start = {RDTCommand.STOP, RDTCommand.RESET_LATCH, RDTCommand.BIAS}
    if isinstance(code, bool) or not isinstance(code, int) or not 0 < code < 0x8000:
        raise ValueError(f"start_command must be an RDT command code, e.g. 0x0002; got {code!r}")
    if code in not_a_start:
        raise ValueError(
            f"start_command {code:#06x} does not start a stream; use 0x0002 (real-time) or "
            "0x0003 (buffered), or 0x0001 for an Axia documented that way"
        )
    return int(code)


def _require_rate(name: str, value: object) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or not 1.0 <= value <= _MAX_RATE_HZ:
        raise ValueError(
            f"max_rate_hz must be the sensor's highest RDT output rate, 1..{_MAX_RATE_HZ:g}"
            f" Hz (Net F/T 7000, Ethernet Axia 7812); got {value!r}"
        )
    return float(value)


def _require_integer(name: str, value: object) -> int:
    return require_int(name, value, *_INTEGERS[name])


_WAITS = ("calibration_timeout_s", "receive_timeout_s", "start_retry_interval_s")
# option -> its check (name, value) -> value.
_CHECKS = {
    "host": _require_host,
    **dict.fromkeys(("rdt_port", "tcp_port", "http_port"), _require_port),
    "bind_address": _require_bind_address,
    **dict.fromkeys(_WAITS, functools.partial(require_seconds, upper=_MAX_WAIT_S)),
    **dict.fromkeys(("deliver_invalid", "buffered"), require_flag),
    "start_command": _require_start_code,
    "max_rate_hz": _require_rate,
    **dict.fromkeys(_INTEGERS, _require_integer),
}


def manual_calibration(options: NetFTUDPOptions) -> Calibration | None:
    """The hand-given counts per unit (``calibration_source="manual"``), else None; raises
    ValueError when the calibration options do not fit the source."""
    source = options.calibration_source
    names = ("counts_per_force", "counts_per_torque", "force_unit", "torque_unit")
    given = {name: getattr(options, name) for name in names}
    if source != "manual":
        extra = [k for k, v in given.items() if v is not None]
        if extra:
            raise ValueError(
                f"{', '.join(extra)} only apply with calibration_source='manual'; with "
                f"{source!r} they are read from the sensor (remove them or switch to manual)"
            )
        return None
    missing = [k for k, v in given.items() if v is None]
    if missing:
        raise ValueError(
            f"calibration_source='manual' needs {', '.join(missing)} (counts per force and "
            "torque unit, and those units, e.g. force_unit='N', torque_unit='N-m')"
        )
    try:
        return Calibration(**given, source="manual")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"manual calibration: {exc}") from None


def sequence_tracker(o: NetFTUDPOptions) -> SequenceTracker:
    """The rdt_sequence tracker the options describe; raises ValueError when they do not fit."""
    if o.max_sequence_jump < o.sequence_window:
        raise ValueError(
            f"max_sequence_jump ({o.max_sequence_jump}) must be >= sequence_window "
            f"({o.sequence_window}): raise it or lower the window"
        )
    return SequenceTracker(
        window=o.sequence_window,
        max_jump=o.max_sequence_jump,
        resync_records=o.resync_records,
        resync_step=_RESYNC_STEP,
    )


class NetFTUDPOptions(DriverOptions):
    """The options of :class:`NetFTUDP` (``[hardware] sensor_options`` with ``netft-udp``)."""

    model_config = ConfigDict(title="netft-udp options")

    host: str = Field(description="-, the sensor's IP address or name, e.g. 192.168.1.1")
    rdt_port: int = Field(49152, description="-, UDP port of RDT")
    tcp_port: int = Field(49151, description="-, TCP port of READCALINFO")
    http_port: int = Field(80, description="-, HTTP port of /netftapi2.xml")
    bind_address: str | None = Field(
        None,
        description="-, this computer's IPv4 address on the sensor's link (none: the route to"
        " the sensor picks it); never 0.0.0.0",
    )
    device: Literal["netft", "axia"] = Field(
        "netft", description="-, status table: netft, or axia (Ethernet Axia: bit 30 saturated)"
    )
    calibration_source: Literal["tcp", "http", "manual"] = Field(
        "tcp", description="-, where the counts per unit come from"
    )
    counts_per_force: float | None = Field(None, description="counts per force_unit (manual)")
    counts_per_torque: float | None = Field(None, description="counts per torque_unit (manual)")
    force_unit: str | None = Field(None, description="-, e.g. N or lbf (manual)")
    torque_unit: str | None = Field(None, description="-, e.g. N-m or lbf-in (manual)")
    calibration_timeout_s: float = Field(1.0, description="s, TCP/HTTP answer wait (at most 30)")
    receive_timeout_s: float = Field(0.1, description="s, silence taken as a timeout (at most 30)")
    start_retries: int = Field(10, description="-, start requests re-sent if no data (0..100)")
    start_retry_interval_s: float = Field(
        0.1, description="s, wait for data after each (at most 30; the whole start 60)"
    )
    deliver_invalid: bool = Field(False, description="-, keep the counts of invalid samples")
    buffered: bool = Field(False, description="-, buffered stream (0x0003) for 0x0002")
    start_command: int | None = Field(None, description="-, start code (none: the mode's)")
    max_rate_hz: float = Field(
        8000.0,
        description="Hz, the sensor's highest RDT rate (Net F/T 7000, Axia 7812): bounds the"
        " plausible rdt_sequence jump for the time elapsed",
    )
    sequence_slack: int = Field(64, description="records, plausible jump beyond max_rate_hz × time")
    sequence_window: int = Field(1024, description="records, window for late records")
    max_sequence_jump: int = Field(1 << 20, description="records, largest plausible jump")
    resync_records: int = Field(8, description="-, consistent records in a row to follow a jump")

    _checked = checks(_CHECKS)

    @model_validator(mode="after")
    def _together(self) -> NetFTUDPOptions:
        manual_calibration(self)
        sequence_tracker(self)
        total = (1 + self.start_retries) * self.start_retry_interval_s
        if total > _MAX_START_S:
            raise ValueError(
                f"start_retries = {self.start_retries} with start_retry_interval_s = "
                f"{self.start_retry_interval_s:g} s waits {total:g} s for the first data; at "
                f"most {_MAX_START_S:g} s: lower either"
            )
        return self
