"""ATI Net F/T (and Ethernet Axia) driver over UDP Raw Data Transfer (RDT).

Start-up (blocking, outside the control loop; ``start()`` does both steps):

1. ``configure()``: counts per unit are read from the sensor, never assumed: TCP READCALINFO
   (``tcp_port``, 49151 by default), HTTP ``GET /netftapi2.xml`` (``http_port``), or given by hand
   (``calibration_source="manual"``).
2. ``activate()``: a fresh UDP socket sends the start request (0x0002 real-time, or 0x0003
   buffered, sample count 0 = until the next command) and waits for the first datagram; the
   request is re-sent ``start_retries`` times, ``start_retry_interval_s`` apart, because UDP
   may lose it. ``deactivate()`` sends stop; ``cleanup()`` / ``close()`` release the socket.

In the loop, :meth:`NetFTUDP.read` never blocks: it drains every pending datagram, splits each
into 36-byte records (buffered mode packs several), accounts for the rdt_sequence of each
(lost, duplicate, reordered, malformed) and returns the newest record not returned before, in
SI units (N, N·m) in the sensor frame, stamped with ``clock()`` when its datagram was taken
from the socket (for a buffered datagram all its records share that time).

Status words are never hidden: a sample whose status is serious (anything but 0 and exactly
0x80010000) is still returned, with ``valid=False`` (and ``saturated=True`` when bit 17 is
set; on an Ethernet Axia, ``device="axia"``, bit 30 or 27) so that the loop and the safety
supervisor decide; with ``deliver_invalid=False`` (the default) its wrench is NaN so that it
cannot be used by accident, with ``deliver_invalid=True`` it carries the converted counts
unchanged (never clipped), e.g. for logging.

Timeouts are counted **once per silence episode**: when no new record has arrived for longer
than ``receive_timeout_s``, ``stats.timeouts`` goes up by one and stays until data flows again
(:attr:`NetFTUDP.silent` tells whether an episode is ongoing). That counts dropouts rather
than control ticks.

Every (re)start — ``activate()``, :meth:`bias`, :meth:`reset_latch` — uses a new UDP socket.
The device streams to the address and port that sent the latest command, so records of the
previous stream still in flight go to the old, closed port and cannot be mistaken for the
new stream, whose rdt_sequence starts again at 1.

Who may talk to the driver: the UDP socket is bound to the local interface that reaches the
sensor (``bind_address``, or the kernel's route to ``host`` when unset) and connected to the
sensor's (host, rdt_port), so the kernel drops every datagram from another address or port
(a forger's on another port never reaches the driver; they show in the kernel's UDP
"NoPorts" counter, not here). A record that does come from the sensor's address and port is
still checked: its rdt_sequence may run ahead of the newest only by what the sensor can have
produced since (``max_rate_hz`` × the time elapsed, plus ``sequence_slack`` records), so a
forged or corrupt jump-ahead record is dropped and counted (``stats.implausible``) and the
genuine records after it are still taken; the driver follows a new numbering only after
``resync_records`` consecutive records that continue each other. The protocol has no
authentication: a forger who can send from the sensor's address and port with a plausible
sequence number cannot be told from the sensor (docs/hardware.md, "What the Net F/T protocol
cannot protect against").

Start-up waits are bounded (the options have upper bounds: each timeout <= 30 s, at most 100
start retries, the whole start <= 60 s) and Ctrl-C during them ends the start with
:class:`StartInterrupted` (a :class:`DriverError` and a :class:`KeyboardInterrupt`).

Protocol details that the reference marks inferred or unverified, and that are therefore
options or stated here: the device is assumed to send its records from its RDT port (the
socket is connected to it); that a bias or latch-reset command ends the stream (inferred
from "a new command supersedes every earlier one") is handled by always restarting the stream
afterwards, which is harmless if it did not end; the plausibility limits for rdt_sequence
jumps (``max_rate_hz``, ``sequence_slack``, ``max_sequence_jump``, ``resync_records``) and the
sequence window (``sequence_window``) are options; so is the start code (``start_command``:
Net F/T and most drivers use 0x0002 for Axia too, one rebadged Axia manual lists 0x0001) and
the status table (``device``: the Ethernet Axia's bit 30 is "F/T out of range", a Net F/T's
a CPU/RAM error).
"""

from __future__ import annotations

import contextlib
import errno
import functools
import http.client
import ipaddress
import math
import re
import select
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import ConfigDict, Field, ValidationInfo, field_validator, model_validator

from align_ctrl.signals import WrenchReading
from hw.interfaces import (
    DriverError,
    DriverOptions,
    LifecycleState,
    SensorStats,
    WrenchSensor,
)
from hw.netft_protocol import (
    Arrival,
    Calibration,
    CalInfo,
    ProtocolError,
    RDTCommand,
    SequenceTracker,
    StartInterrupted,
    StatusClass,
    TCPCommand,
    classify_status,
    decode_calinfo_response,
    decode_rdt_records,
    encode_rdt_request,
    encode_tcp_command,
    is_saturated,
    parse_netftapi2,
    sequence_difference,
    status_reason,
)

__all__ = ["NetFTStats", "NetFTUDP", "NetFTUDPOptions", "StartInterrupted"]

_MAX_DATAGRAMS_PER_READ = 10_000  # bounds one read() under a flood; the rest waits
_RECV_BUFFER = 65_536  # larger than any UDP payload, so no datagram is ever truncated


@dataclass
class NetFTStats(SensorStats):
    """:class:`SensorStats` plus Net F/T specifics.

    ``received`` counts every record parsed (a buffered datagram holds several), including
    duplicates. ``lost`` is the number of rdt_sequence numbers skipped and not (yet) received:
    a record that arrives late, within the sequence window, is counted ``reordered`` and no
    longer lost. ``malformed``: datagrams whose length is not a whole number of records.
    ``implausible``: records whose rdt_sequence jumps further than the sensor can have
    produced in the time elapsed (or than ``max_sequence_jump``): forged, or random bytes that
    happen to be 36 long; dropped without disturbing the stream. ``resyncs``: times the driver
    followed a new numbering after ``resync_records`` consistent records.
    ``ft_sequence_backwards``: the device's internal sample counter went back (reboot);
    ``ft_sequence_stalls``: two new records with the same internal sample number (device not
    sampling); ``saturated``: saturated samples (bit 17; Axia: bit 30 or 27); ``foreign``:
    datagrams from another address or port that reached the socket anyway (the socket is
    connected to the sensor, so the kernel drops those: this stays 0 unless that fails);
    ``restarts``: streams started."""

    implausible: int = 0
    resyncs: int = 0
    ft_sequence_backwards: int = 0
    ft_sequence_stalls: int = 0
    saturated: int = 0
    foreign: int = 0
    restarts: int = 0


# Physical bounds of the options (not defaults: those are in NetFTUDPOptions alone).
_MAX_WAIT_S = 30.0  # any one start-up wait or timeout
_MAX_START_S = 60.0  # the whole start: (1 + start_retries) × start_retry_interval_s
_MAX_RETRIES = 100
_MAX_RATE_HZ = 10_000.0  # Net F/T 7000 Hz, Ethernet Axia 7812 Hz
_MAX_WINDOW = 16_384  # records; the window is a bit mask updated per record
_MAX_SLACK = 4_096
_MAX_RESYNC = 1_000
_SEQUENCE_LIMIT = (1 << 31) - 1  # a larger jump is ambiguous in 32-bit sequence arithmetic
_RESYNC_STEP = 64  # records between two consecutive records of a resync run (loss allowed)
_HOST_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


def _require_port(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= 0xFFFF:
        raise ValueError(f"{name} must be a port number in 1..65535; got {value!r}")
    return value


def _require_seconds(name: str, value: object, upper: float = _MAX_WAIT_S) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive, finite number of seconds; got {value!r}")
    if value > upper:
        raise ValueError(
            f"{name} = {value!r} s is longer than any start-up wait needs (at most {upper:g} s);"
            " a longer one only delays the error: give at most that"
        )
    return float(value)


def _require_flag(name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be True or False; got {value!r}")
    return value


def _require_int(name: str, value: object, low: int, high: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in {low}..{high} ({what}); got {value!r}")
    return value


def _require_host(value: object) -> str:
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


def _require_bind_address(value: object) -> str | None:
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
    if address.is_unspecified or address.is_multicast or address == _BROADCAST:
        raise ValueError(
            f"bind_address {value!r} is not one interface (it would listen on every interface"
            f" or a group): {fix}"
        )
    return str(address)


_BROADCAST = ipaddress.IPv4Address("255.255.255.255")


def _require_start_code(code: object) -> int | None:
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


def _manual_calibration(options: NetFTUDPOptions) -> Calibration | None:
    """The hand-given counts per unit (``calibration_source="manual"``), else None; raises
    ValueError when the calibration options do not fit the source."""
    source = options.calibration_source
    given = {"counts_per_force": options.counts_per_force}
    given |= {"counts_per_torque": options.counts_per_torque}
    given |= {"force_unit": options.force_unit, "torque_unit": options.torque_unit}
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


def _sequence_tracker(options: NetFTUDPOptions) -> SequenceTracker:
    o = options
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
    calibration_timeout_s: float = Field(
        1.0, description="s, wait for the TCP/HTTP answer (at most 30)"
    )
    receive_timeout_s: float = Field(
        0.1, description="s, silence that counts as a timeout (at most 30)"
    )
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
    sequence_slack: int = Field(
        64, description="records, plausible jump beyond max_rate_hz × the time elapsed"
    )
    sequence_window: int = Field(1024, description="records, window for late records")
    max_sequence_jump: int = Field(1 << 20, description="records, largest plausible jump")
    resync_records: int = Field(
        8, description="-, consecutive consistent records that make the driver follow a jump"
    )

    @field_validator("host", mode="before")
    @classmethod
    def _host(cls, value: object) -> str:
        return _require_host(value)

    @field_validator("rdt_port", "tcp_port", "http_port", mode="before")
    @classmethod
    def _port(cls, value: object, info: ValidationInfo) -> int:
        return _require_port(info.field_name, value)

    @field_validator("bind_address", mode="before")
    @classmethod
    def _bind(cls, value: object) -> str | None:
        return _require_bind_address(value)

    @field_validator(
        "calibration_timeout_s", "receive_timeout_s", "start_retry_interval_s", mode="before"
    )
    @classmethod
    def _seconds(cls, value: object, info: ValidationInfo) -> float:
        return _require_seconds(info.field_name, value)

    @field_validator("deliver_invalid", "buffered", mode="before")
    @classmethod
    def _flag(cls, value: object, info: ValidationInfo) -> bool:
        return _require_flag(info.field_name, value)

    @field_validator("start_retries", mode="before")
    @classmethod
    def _retries(cls, value: object) -> int:
        return _require_int("start_retries", value, 0, _MAX_RETRIES, "0 = send start once")

    @field_validator("start_command", mode="before")
    @classmethod
    def _start_code(cls, value: object) -> int | None:
        return _require_start_code(value)

    @field_validator("max_rate_hz", mode="before")
    @classmethod
    def _rate(cls, value: object) -> float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if not ok or not math.isfinite(value) or not 1.0 <= value <= _MAX_RATE_HZ:
            raise ValueError(
                f"max_rate_hz must be the sensor's highest RDT output rate, 1..{_MAX_RATE_HZ:g}"
                f" Hz (Net F/T 7000, Ethernet Axia 7812); got {value!r}"
            )
        return float(value)

    @field_validator("sequence_slack", mode="before")
    @classmethod
    def _slack(cls, value: object) -> int:
        return _require_int("sequence_slack", value, 1, _MAX_SLACK, "records")

    @field_validator("sequence_window", mode="before")
    @classmethod
    def _window(cls, value: object) -> int:
        return _require_int("sequence_window", value, 1, _MAX_WINDOW, "records")

    @field_validator("max_sequence_jump", mode="before")
    @classmethod
    def _max_jump(cls, value: object) -> int:
        return _require_int("max_sequence_jump", value, 1, _SEQUENCE_LIMIT, "records")

    @field_validator("resync_records", mode="before")
    @classmethod
    def _resync(cls, value: object) -> int:
        return _require_int("resync_records", value, 2, _MAX_RESYNC, "consistent records")

    @model_validator(mode="after")
    def _together(self) -> NetFTUDPOptions:
        _manual_calibration(self)
        _sequence_tracker(self)
        total = (1 + self.start_retries) * self.start_retry_interval_s
        if total > _MAX_START_S:
            raise ValueError(
                f"start_retries = {self.start_retries} with start_retry_interval_s = "
                f"{self.start_retry_interval_s:g} s waits {total:g} s for the first data; at "
                f"most {_MAX_START_S:g} s: lower either"
            )
        return self


class _DeviceDescribe:
    """``describe(status) -> str``: one line on a 32-bit status word, for operators and the
    supervisor's reasons, in the table of the driver's ``device`` (on the class: the default
    device's, so ``NetFTUDP.describe(word)`` works without a driver)."""

    def __get__(self, driver: NetFTUDP | None, owner: type) -> Callable[[int], str]:
        default = NetFTUDPOptions.model_fields["device"].default
        device = default if driver is None else driver.device
        return functools.partial(status_reason, device=device)


class NetFTUDP(WrenchSensor):
    """Net F/T over UDP RDT; readings in N and N·m in the sensor frame.

    Options (keyword-only; :class:`NetFTUDPOptions` holds their defaults and checks):
    ``host`` (sensor IP or name); ``rdt_port`` (UDP); ``tcp_port`` (READCALINFO);
    ``http_port``; ``bind_address`` (this computer's address on the sensor's link; none: the
    route's); ``device`` ("netft" or "axia": the status table); ``calibration_source``
    ("tcp", "http" or "manual", the latter with ``counts_per_force``, ``counts_per_torque``
    per ``force_unit`` / ``torque_unit``); ``calibration_timeout_s`` (TCP/HTTP answer, s);
    ``receive_timeout_s`` (silence that counts as a timeout, s); ``start_retries`` and
    ``start_retry_interval_s`` (start is sent 1 + retries times, waiting that long for data
    after each); ``deliver_invalid`` (keep the counts of samples with a serious status
    instead of NaN); ``buffered`` (0x0003 instead of 0x0002); ``start_command`` (override the
    start code, e.g. 0x0001 for an Axia whose manual lists it; default 0x0002 / 0x0003);
    ``max_rate_hz`` and ``sequence_slack`` (the plausible rdt_sequence jump for the time
    elapsed), ``sequence_window``, ``max_sequence_jump`` and ``resync_records`` (records).
    Not from configuration: ``clock`` (time source for ``WrenchReading.t``, s)."""

    Options = NetFTUDPOptions

    def __init__(self, *, clock: Callable[[], float] = time.monotonic, **options: Any) -> None:
        o = self._options = NetFTUDPOptions(**options)
        self.host = o.host
        self.rdt_port, self.tcp_port, self.http_port = o.rdt_port, o.tcp_port, o.http_port
        self.bind_address = o.bind_address
        self.device = o.device
        self.calibration_source = o.calibration_source
        self._manual = _manual_calibration(o)
        self.calibration_timeout_s = o.calibration_timeout_s
        self.receive_timeout_s = o.receive_timeout_s
        self.start_retries = o.start_retries
        self.start_retry_interval_s = o.start_retry_interval_s
        if not callable(clock):
            raise ValueError("clock must be a callable returning seconds, e.g. time.monotonic")
        self.clock = clock
        self.deliver_invalid = o.deliver_invalid
        self.buffered = o.buffered
        default_start = RDTCommand.BUFFERED if o.buffered else RDTCommand.REALTIME
        self.start_command = default_start if o.start_command is None else o.start_command
        self._tracker = _sequence_tracker(o)
        self._max_rate_hz = o.max_rate_hz
        self._slack = o.sequence_slack
        self.stats = NetFTStats()
        self.calibration: Calibration | None = None
        self._sock: socket.socket | None = None
        self._ip: str | None = None
        self._streaming = False
        self._buf = bytearray(_RECV_BUFFER)
        self._scale = np.zeros(6)
        self._last_ft: int | None = None
        self._last_new_t = 0.0
        self._silent = False
        # Plausibility in time: the newest record arrived after _newest_ref_t (the time the
        # socket was last seen empty before it), so it was produced no earlier than that.
        self._empty_t = 0.0  # when the socket was last drained empty
        self._newest_ref_t = 0.0
        self._refusals = 0  # 'port unreachable' reports heard during a start

    # -- lifecycle (hw.interfaces.Driver) -------------------------------------------------------

    def on_configure(self) -> None:
        """Resolve the host and read the calibration (counts per unit).

        Raises :class:`DriverError` if the host does not resolve or the sensor does not
        answer the calibration request (:class:`StartInterrupted` on Ctrl-C)."""
        with self._interruptible("resolving the host and reading the calibration"):
            self._ip = self._resolve()
            self.calibration = self._read_calibration()
        self._scale = self.calibration.si_per_count

    def on_activate(self) -> None:
        """Start streaming on a new socket and wait for the first datagram (fresh counters).

        Raises :class:`DriverError` if no RDT data arrives after all start attempts
        (:class:`StartInterrupted` on Ctrl-C)."""
        self.stats = NetFTStats()
        self._start_stream()

    def on_deactivate(self) -> None:
        """Send stop (0x0000); the device does not acknowledge it. Raises DriverError if the
        datagram cannot be sent (network down)."""
        self._streaming = False  # read() returns nothing from here on, whatever the network
        if self._sock is not None:
            self._send(RDTCommand.STOP)

    def on_cleanup(self) -> None:
        """Release the socket (the calibration read stays readable)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._streaming = False

    describe = _DeviceDescribe()

    def bias(self) -> None:
        """Software tare at the current load (0x0042), then restart the stream.

        The device has no acknowledgement; the bias shows in the samples that follow. Blocks
        until the restarted stream delivers (as ``activate()``). Do not use it to hide drift,
        saturation or a wrong calibration."""
        self._command_then_restart(RDTCommand.BIAS)

    def reset_latch(self) -> None:
        """Clear the latched monitor condition (status bit 16, 0x0041), restart the stream."""
        self._command_then_restart(RDTCommand.RESET_LATCH)

    def _command_then_restart(self, command: RDTCommand) -> None:
        # Only while active: the restart streams again, which an inactive driver must not do.
        if self.state is not LifecycleState.ACTIVE:
            raise DriverError(
                f"NetFTUDP is {self.state.value}: call activate() (or start()) before sending "
                f"{command.name} to the sensor"
            )
        try:
            self._start_stream(before=command)
        except DriverError as error:  # active without a stream: say so to whoever polls
            self._latch_fault(f"the stream did not restart after {command.name}: {error}")
            raise

    @property
    def silent(self) -> bool:
        """True while a timeout episode is ongoing (nothing new for > receive_timeout_s)."""
        return self._silent

    @contextlib.contextmanager
    def _interruptible(self, what: str) -> Iterator[None]:
        """Ctrl-C during a start-up wait: a one-line :class:`StartInterrupted`."""
        try:
            yield
        except KeyboardInterrupt:
            if isinstance(self._sock, socket.socket) and not self._streaming:
                with contextlib.suppress(OSError):
                    self._sock.close()
                self._sock = None
            raise StartInterrupted(
                f"interrupted (Ctrl-C) while {what} for the Net F/T at {self.host} "
                f"(rdt_port {self.rdt_port}); nothing was started"
            ) from None

    # -- calibration ---------------------------------------------------------------------------

    def _resolve(self) -> str:
        try:
            return socket.getaddrinfo(self.host, None, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
        except OSError as exc:
            raise DriverError(
                f"cannot resolve the Net F/T host {self.host!r} ({exc}); check host, e.g. "
                "give its IP address"
            ) from None

    def _source_address(self) -> tuple[str, int] | None:
        return None if self.bind_address is None else (self.bind_address, 0)

    def _read_calibration(self) -> Calibration:
        if self._manual is not None:
            return self._manual
        if self.calibration_source == "tcp":
            return Calibration.from_calinfo(self._read_calinfo())
        return self._read_netftapi2()

    def _read_calinfo(self) -> CalInfo:
        where = f"{self._ip}:{self.tcp_port}"
        try:
            with socket.create_connection(
                (self._ip, self.tcp_port),
                timeout=self.calibration_timeout_s,
                source_address=self._source_address(),
            ) as conn:
                conn.sendall(encode_tcp_command(TCPCommand.READCALINFO))
                reply = _recv_exactly(conn, 24)
            return decode_calinfo_response(reply)
        except (OSError, ProtocolError) as exc:
            raise DriverError(
                f"Net F/T at {where} did not answer READCALINFO ({exc}) within "
                f"{self.calibration_timeout_s:g} s; check host and that TCP port "
                f"{self.tcp_port} (tcp_port) is reachable{self._bound_hint(exc)}, or use "
                "calibration_source='http' or 'manual'"
            ) from None

    def _read_netftapi2(self) -> Calibration:
        url = f"http://{self._ip}:{self.http_port}/netftapi2.xml"
        conn = http.client.HTTPConnection(
            self._ip,
            self.http_port,
            timeout=self.calibration_timeout_s,
            source_address=self._source_address(),
        )
        try:
            conn.request("GET", "/netftapi2.xml")
            reply = conn.getresponse()
            body = reply.read()
            if reply.status != 200:
                raise ProtocolError(f"HTTP {reply.status} {reply.reason}")
            return parse_netftapi2(body)
        except (OSError, http.client.HTTPException, ProtocolError) as exc:
            raise DriverError(
                f"cannot read calibration from {url} ({exc or type(exc).__name__}); check host"
                f" and that TCP port {self.http_port} (http_port) serves the sensor's web "
                f"pages{self._bound_hint(exc)}, or use calibration_source='tcp' or 'manual'"
            ) from None
        finally:
            conn.close()

    def _bound_hint(self, exc: BaseException) -> str:
        if self.bind_address is not None and getattr(exc, "errno", None) == errno.EADDRNOTAVAIL:
            return (
                f" (bind_address {self.bind_address} is not an address of this computer: give"
                " the address of the interface on the sensor's link, or leave it out)"
            )
        return ""

    # -- streaming -----------------------------------------------------------------------------

    def _start_stream(self, before: RDTCommand | None = None) -> None:
        with self._interruptible("waiting for the first RDT data"):
            self._new_socket()
            t_sent = self.clock()  # the new socket is empty: every record comes after this
            if before is not None:
                self._send(before)
            self._streaming = False  # until the new stream is seen to flow
            refused = 0
            for _ in range(1 + self.start_retries):
                refused += not self._send(self.start_command)
                if self._wait_for_data():
                    break
                refused += self._take_refusal()
            else:
                self._send(RDTCommand.STOP)
                attempts = 1 + self.start_retries
                why = (
                    f"; the host answered 'port unreachable' {refused} times: nothing listens "
                    f"on UDP port {self.rdt_port} there (check rdt_port and that RDT is enabled)"
                    if refused
                    else ""
                )
                raise DriverError(
                    f"no RDT data from {self._ip}:{self.rdt_port} (rdt_port) after {attempts} "
                    f"start requests ({self.start_retry_interval_s:g} s apart: start_retries, "
                    f"start_retry_interval_s){why}; check that RDT is enabled, that a firewall "
                    "lets UDP from the sensor reach this host, and that no other client holds "
                    "the stream"
                )
        self._tracker.reset(0)  # a new request numbers its records from 1
        self._last_ft = None  # compare internal sample numbers within one stream only
        self._streaming = True
        self._silent = False
        self._last_new_t = self.clock()
        self._empty_t = self._newest_ref_t = t_sent
        self.stats.restarts += 1

    def _wait_for_data(self) -> bool:
        """Wait up to one retry interval for a datagram; True when one is queued (a pending
        'port unreachable' report also wakes select: it is not data)."""
        deadline = time.monotonic() + self.start_retry_interval_s
        while (left := deadline - time.monotonic()) > 0:
            readable, _, _ = select.select([self._sock], [], [], left)
            if not readable:
                return False
            try:
                self._sock.recv(1, socket.MSG_PEEK)
                return True
            except (BlockingIOError, InterruptedError):
                continue
            except ConnectionRefusedError:  # the ICMP report is consumed by this call
                self._refusals += 1
            except OSError:
                return False
        return False

    def _take_refusal(self) -> int:
        refusals, self._refusals = self._refusals, 0
        return refusals

    def _new_socket(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._refusals = 0
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.bind_address or "", 0))
            # Connected: the kernel delivers only the sensor's datagrams (its address and RDT
            # port) and, without bind_address, picks the interface of the route to it.
            sock.connect((self._ip, self.rdt_port))
        except OSError as exc:
            sock.close()
            if self.bind_address is not None and exc.errno == errno.EADDRNOTAVAIL:
                raise DriverError(
                    f"cannot bind to bind_address {self.bind_address}: not an address of this "
                    "computer; give the address of the interface on the sensor's link (ip "
                    "addr), or leave bind_address out to let the route choose"
                ) from None
            raise DriverError(
                f"cannot open a UDP socket to {self._ip}:{self.rdt_port} (rdt_port) from "
                f"{self.bind_address or 'the routed interface'}: {exc}"
            ) from None
        sock.setblocking(False)
        self._sock = sock

    def _send(self, command: int, sample_count: int = 0) -> bool:
        """Send one request; False when the sensor's host reported its RDT port unreachable
        (a connected socket hears of an earlier datagram's ICMP error on its next call)."""
        payload = encode_rdt_request(command, sample_count)
        for _ in range(2):  # a pending ICMP report fails one call; the next one sends
            try:
                self._sock.send(payload)
                return True
            except ConnectionRefusedError:
                self._refusals += 1
                continue
            except (BlockingIOError, InterruptedError):
                return True  # the send buffer is full: as lost on the wire, UDP may lose it
            except OSError as exc:
                raise DriverError(
                    f"cannot send RDT command {command:#06x} to {self._ip}:{self.rdt_port}: {exc}"
                ) from None
        return False

    # -- reading -------------------------------------------------------------------------------

    def read(self) -> WrenchReading | None:
        """The newest sample not returned before (N, N·m, sensor frame), or None. Never blocks."""
        if not self._streaming or self._sock is None:
            return None
        newest = self._drain()
        if newest is not None:
            self._silent = False
            self._last_new_t = newest.t
            return newest
        if not self._silent and self.clock() - self._last_new_t > self.receive_timeout_s:
            self.stats.timeouts += 1
            self._silent = True
        return None

    def _drain(self) -> WrenchReading | None:
        newest: WrenchReading | None = None
        view = memoryview(self._buf)
        emptied = False
        empty_before = self._empty_t
        for _ in range(_MAX_DATAGRAMS_PER_READ):
            try:
                size, (ip, port) = self._sock.recvfrom_into(self._buf)
            except (BlockingIOError, InterruptedError):
                emptied = True
                break
            except OSError:
                # ICMP errors (e.g. port unreachable) surface here on a connected socket; the
                # silence they cause is reported through the timeout counter instead.
                break
            if ip != self._ip or port != self.rdt_port:  # the kernel drops these: belt and braces
                self.stats.foreign += 1
                continue
            reading = self._parse_datagram(view[:size], self.clock(), empty_before)
            if reading is not None:
                newest = reading
        if emptied:
            self._empty_t = self.clock()
        return newest

    def _parse_datagram(
        self, data: memoryview, t: float, empty_before: float
    ) -> WrenchReading | None:
        try:
            records = decode_rdt_records(data)
        except ProtocolError:
            self.stats.malformed += 1
            return None
        newest = None
        for record in records:
            self.stats.received += 1
            if self._accept(record.rdt_sequence, t, empty_before):
                self._check_ft_sequence(record.ft_sequence)
                newest = self._reading(record, t)
        return newest

    def _plausible_ahead(self, t: float) -> int:
        """The largest rdt_sequence jump the sensor can have made by ``t``: its records since
        the newest one was produced (no earlier than the socket was last empty before it)."""
        elapsed = max(0.0, t - self._newest_ref_t)
        return self._slack + math.ceil(min(elapsed, 1e6) * self._max_rate_hz)

    def _accept(self, sequence: int, t: float, empty_before: float) -> bool:
        """Sequence accounting; True for a record newer than all seen in this stream."""
        verdict = self._tracker.observe(sequence, self._plausible_ahead(t))
        stats = self.stats
        if verdict.arrival is Arrival.NEW:
            stats.lost += verdict.gap
            stats.resyncs += verdict.resynced
            self._newest_ref_t = empty_before
            return True
        if verdict.arrival is Arrival.DUPLICATE:
            stats.duplicates += 1
        elif verdict.arrival is Arrival.REORDERED:
            stats.reordered += 1
            if verdict.recovered:
                stats.lost -= 1  # it was counted lost when the gap appeared; it arrived late
        else:
            stats.implausible += 1
        return False

    def _check_ft_sequence(self, ft_sequence: int) -> None:
        if self._last_ft is not None:
            step = sequence_difference(ft_sequence, self._last_ft)
            if step < 0:
                self.stats.ft_sequence_backwards += 1
            elif step == 0:
                self.stats.ft_sequence_stalls += 1
        self._last_ft = ft_sequence

    def _reading(self, record, t: float) -> WrenchReading:
        status = record.status
        serious = classify_status(status) is StatusClass.SERIOUS
        saturated = is_saturated(status, self.device)
        if status:
            self.stats.last_status = status
        if serious:
            self.stats.invalid += 1
        if saturated:
            self.stats.saturated += 1
        if serious and not self.deliver_invalid:
            wrench = np.full(6, np.nan)
        else:
            wrench = np.asarray(record.counts, dtype=float) * self._scale
        return WrenchReading(
            t=t,
            sequence=record.rdt_sequence,
            wrench_sensor=wrench,
            status=status,
            valid=not serious,
            saturated=saturated,
        )


def _recv_exactly(conn: socket.socket, size: int) -> bytes:
    """Read exactly ``size`` bytes from a TCP stream (which may split a reply)."""
    chunks, remaining = [], size
    while remaining:
        chunk = conn.recv(remaining)
        if not chunk:
            raise ProtocolError(f"connection closed after {size - remaining} of {size} bytes")
        chunks.append(chunk)
        remaining -= len(chunk)
    return b"".join(chunks)
