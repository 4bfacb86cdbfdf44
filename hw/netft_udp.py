"""ATI Net F/T (and Ethernet Axia) driver over UDP Raw Data Transfer (RDT).

Start-up (blocking, outside the control loop; ``start()`` does both steps):

1. ``configure()``: counts per unit are read from the sensor, never assumed: TCP READCALINFO
   (port 49151, default), HTTP ``GET /netftapi2.xml`` (port 80), or given by hand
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
set) so that the loop and the safety supervisor decide; with ``deliver_invalid=False`` (the
default) its wrench is NaN so that it cannot be used by accident, with ``deliver_invalid=True``
it carries the converted counts unchanged (never clipped), e.g. for logging.

Timeouts are counted **once per silence episode**: when no new record has arrived for longer
than ``receive_timeout_s``, ``stats.timeouts`` goes up by one and stays until data flows again
(:attr:`NetFTUDP.silent` tells whether an episode is ongoing). That counts dropouts rather
than control ticks.

Every (re)start — ``activate()``, :meth:`bias`, :meth:`reset_latch` — uses a new UDP socket.
The device streams to the address and port that sent the latest command, so records of the
previous stream still in flight go to the old, closed port and cannot be mistaken for the
new stream, whose rdt_sequence starts again at 1.

Protocol details that the reference marks inferred or unverified, and that are therefore
options here: the device's answer port is not assumed (datagrams are accepted from the
sensor's IP on any source port); that a bias or latch-reset command ends the stream (inferred
from "a new command supersedes every earlier one") is handled by always restarting the stream
afterwards, which is harmless if it did not end; the plausibility limit for rdt_sequence jumps
(``max_sequence_jump``) and the sequence window (``sequence_window``) are options; so is the
start code (``start_command``: Net F/T and most drivers use 0x0002 for Axia too, one rebadged
Axia manual lists 0x0001).
"""

from __future__ import annotations

import math
import select
import socket
import time
import urllib.error
import urllib.request
from collections.abc import Callable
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

__all__ = ["NetFTStats", "NetFTUDP", "NetFTUDPOptions"]

_MAX_DATAGRAMS_PER_READ = 10_000  # bounds one read() under a flood; the rest waits
_RECV_BUFFER = 65_536  # larger than any UDP payload, so no datagram is ever truncated


@dataclass
class NetFTStats(SensorStats):
    """:class:`SensorStats` plus Net F/T specifics.

    ``received`` counts every record parsed (a buffered datagram holds several), including
    duplicates. ``lost`` is the number of rdt_sequence numbers skipped and not (yet) received:
    a record that arrives late, within the sequence window, is counted ``reordered`` and no
    longer lost. ``malformed`` also counts records with an implausible sequence jump (random
    bytes that happen to be 36 long). ``ft_sequence_backwards``: the device's internal sample
    counter went back (reboot); ``ft_sequence_stalls``: two new records with the same internal
    sample number (device not sampling); ``saturated``: samples with status bit 17;
    ``foreign``: datagrams from another host (ignored); ``restarts``: streams started."""

    ft_sequence_backwards: int = 0
    ft_sequence_stalls: int = 0
    saturated: int = 0
    foreign: int = 0
    restarts: int = 0


def _require_port(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= 0xFFFF:
        raise ValueError(f"{name} must be a port number in 1..65535; got {value!r}")
    return value


def _require_positive(name: str, value: object, unit: str) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive, finite number of {unit}; got {value!r}")
    return float(value)


def _require_flag(name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be True or False; got {value!r}")
    return value


def _require_retries(value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"start_retries must be an int >= 0; got {value!r}")
    if value < 0:
        raise ValueError(f"start_retries must be >= 0 (0 = send start once); got {value}")
    return value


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


def _sequence_tracker(window: int, max_jump: int) -> SequenceTracker:
    try:
        return SequenceTracker(window=window, max_jump=max_jump)
    except (TypeError, ValueError):
        raise ValueError(
            "sequence_window must be an int >= 1 and max_sequence_jump an int >= it; got "
            f"{window!r}, {max_jump!r}"
        ) from None


class NetFTUDPOptions(DriverOptions):
    """The options of :class:`NetFTUDP` (``[hardware] sensor_options`` with ``netft-udp``)."""

    model_config = ConfigDict(title="netft-udp options")

    host: str = Field(description="-, the sensor's IP address or name")
    rdt_port: int = Field(49152, description="-, UDP port of RDT")
    tcp_port: int = Field(49151, description="-, TCP port of READCALINFO")
    http_port: int = Field(80, description="-, HTTP port of /netftapi2.xml")
    calibration_source: Literal["tcp", "http", "manual"] = Field(
        "tcp", description="-, where the counts per unit come from"
    )
    counts_per_force: float | None = Field(None, description="counts per force_unit (manual)")
    counts_per_torque: float | None = Field(None, description="counts per torque_unit (manual)")
    force_unit: str | None = Field(None, description="-, e.g. N or lbf (manual)")
    torque_unit: str | None = Field(None, description="-, e.g. N-m or lbf-in (manual)")
    calibration_timeout_s: float = Field(1.0, description="s, wait for the TCP/HTTP answer")
    receive_timeout_s: float = Field(0.1, description="s, silence that counts as a timeout")
    start_retries: int = Field(10, description="-, start requests re-sent if no data")
    start_retry_interval_s: float = Field(0.1, description="s, wait for data after each")
    deliver_invalid: bool = Field(False, description="-, keep the counts of invalid samples")
    buffered: bool = Field(False, description="-, buffered stream (0x0003) for 0x0002")
    start_command: int | None = Field(None, description="-, start code (none: the mode's)")
    sequence_window: int = Field(1024, description="records, window for late records")
    max_sequence_jump: int = Field(1 << 20, description="records, plausible sequence jump")

    @field_validator("host", mode="before")
    @classmethod
    def _host(cls, value: object) -> str:
        if not isinstance(value, str) or not value.strip():
            raise ValueError(f"host must be the sensor's IP address or name; got {value!r}")
        return value.strip()

    @field_validator("rdt_port", "tcp_port", "http_port", mode="before")
    @classmethod
    def _port(cls, value: object, info: ValidationInfo) -> int:
        return _require_port(info.field_name, value)

    @field_validator(
        "calibration_timeout_s", "receive_timeout_s", "start_retry_interval_s", mode="before"
    )
    @classmethod
    def _seconds(cls, value: object, info: ValidationInfo) -> float:
        return _require_positive(info.field_name, value, "seconds")

    @field_validator("deliver_invalid", "buffered", mode="before")
    @classmethod
    def _flag(cls, value: object, info: ValidationInfo) -> bool:
        return _require_flag(info.field_name, value)

    @field_validator("start_retries", mode="before")
    @classmethod
    def _retries(cls, value: object) -> int:
        return _require_retries(value)

    @field_validator("start_command", mode="before")
    @classmethod
    def _start_code(cls, value: object) -> int | None:
        return _require_start_code(value)

    @model_validator(mode="after")
    def _together(self) -> NetFTUDPOptions:
        _manual_calibration(self)
        _sequence_tracker(self.sequence_window, self.max_sequence_jump)
        return self


class NetFTUDP(WrenchSensor):
    """Net F/T over UDP RDT; readings in N and N·m in the sensor frame.

    Options (keyword-only; :class:`NetFTUDPOptions` holds their defaults and checks):
    ``host`` (sensor IP or name); ``rdt_port`` (UDP); ``tcp_port`` (READCALINFO);
    ``http_port``; ``calibration_source`` ("tcp", "http" or "manual", the latter with
    ``counts_per_force``, ``counts_per_torque`` per ``force_unit`` / ``torque_unit``);
    ``calibration_timeout_s`` (TCP/HTTP answer, s); ``receive_timeout_s`` (silence that counts
    as a timeout, s); ``start_retries`` and ``start_retry_interval_s`` (start is sent 1 +
    retries times, waiting that long for data after each); ``deliver_invalid`` (keep the
    counts of samples with a serious status instead of NaN); ``buffered`` (0x0003 instead of
    0x0002); ``start_command`` (override the start code, e.g. 0x0001 for an Axia whose manual
    lists it; default 0x0002 / 0x0003); ``sequence_window`` and ``max_sequence_jump``
    (records). Not from configuration: ``clock`` (time source for ``WrenchReading.t``, s)."""

    Options = NetFTUDPOptions

    def __init__(self, *, clock: Callable[[], float] = time.monotonic, **options: Any) -> None:
        o = self._options = NetFTUDPOptions(**options)
        self.host = o.host
        self.rdt_port, self.tcp_port, self.http_port = o.rdt_port, o.tcp_port, o.http_port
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
        self._tracker = _sequence_tracker(o.sequence_window, o.max_sequence_jump)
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

    # -- lifecycle (hw.interfaces.Driver) -------------------------------------------------------

    def on_configure(self) -> None:
        """Resolve the host and read the calibration (counts per unit).

        Raises :class:`DriverError` if the host does not resolve or the sensor does not
        answer the calibration request."""
        self._ip = self._resolve()
        self.calibration = self._read_calibration()
        self._scale = self.calibration.si_per_count

    def on_activate(self) -> None:
        """Start streaming on a new socket and wait for the first datagram (fresh counters).

        Raises :class:`DriverError` if no RDT data arrives after all start attempts."""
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

    @staticmethod
    def describe(status: int) -> str:
        """One line on a 32-bit status word, for operators and the supervisor's reasons."""
        return status_reason(status)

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

    # -- calibration ---------------------------------------------------------------------------

    def _resolve(self) -> str:
        try:
            return socket.getaddrinfo(self.host, None, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
        except OSError as exc:
            raise DriverError(f"cannot resolve Net F/T host {self.host!r}: {exc}") from None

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
                (self._ip, self.tcp_port), timeout=self.calibration_timeout_s
            ) as conn:
                conn.sendall(encode_tcp_command(TCPCommand.READCALINFO))
                reply = _recv_exactly(conn, 24)
            return decode_calinfo_response(reply)
        except (OSError, ProtocolError) as exc:
            raise DriverError(
                f"Net F/T at {where} did not answer READCALINFO ({exc}); check the address and "
                "that TCP 49151 is reachable, or use calibration_source='http' or 'manual'"
            ) from None

    def _read_netftapi2(self) -> Calibration:
        url = f"http://{self._ip}:{self.http_port}/netftapi2.xml"
        try:
            with urllib.request.urlopen(url, timeout=self.calibration_timeout_s) as reply:
                body = reply.read()
            return parse_netftapi2(body)
        except (OSError, urllib.error.URLError, ProtocolError) as exc:
            raise DriverError(
                f"cannot read calibration from {url} ({exc}); check the address and the web "
                "server, or use calibration_source='tcp' or 'manual'"
            ) from None

    # -- streaming -----------------------------------------------------------------------------

    def _start_stream(self, before: RDTCommand | None = None) -> None:
        self._new_socket()
        if before is not None:
            self._send(before)
        self._streaming = False  # until the new stream is seen to flow
        for _ in range(1 + self.start_retries):
            self._send(self.start_command)
            readable, _, _ = select.select([self._sock], [], [], self.start_retry_interval_s)
            if readable:
                break
        else:
            self._send(RDTCommand.STOP)
            attempts = 1 + self.start_retries
            raise DriverError(
                f"no RDT data from {self._ip}:{self.rdt_port} after {attempts} start requests "
                f"({self.start_retry_interval_s:g} s apart); check that RDT is enabled, that a "
                "firewall lets UDP from the sensor reach this host, and that no other client "
                "holds the stream"
            )
        self._tracker.reset(0)  # a new request numbers its records from 1
        self._last_ft = None  # compare internal sample numbers within one stream only
        self._streaming = True
        self._silent = False
        self._last_new_t = self.clock()
        self.stats.restarts += 1

    def _new_socket(self) -> None:
        if self._sock is not None:
            self._sock.close()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("", 0))
        sock.setblocking(False)
        self._sock = sock

    def _send(self, command: int, sample_count: int = 0) -> None:
        try:
            self._sock.sendto(encode_rdt_request(command, sample_count), (self._ip, self.rdt_port))
        except OSError as exc:
            raise DriverError(
                f"cannot send RDT command {command:#06x} to {self._ip}:{self.rdt_port}: {exc}"
            ) from None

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
        for _ in range(_MAX_DATAGRAMS_PER_READ):
            try:
                size, (ip, _port) = self._sock.recvfrom_into(self._buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                # ICMP errors (e.g. port unreachable) surface here on some systems; the
                # silence they cause is reported through the timeout counter instead.
                break
            if ip != self._ip:
                self.stats.foreign += 1
                continue
            reading = self._parse_datagram(view[:size], self.clock())
            if reading is not None:
                newest = reading
        return newest

    def _parse_datagram(self, data: memoryview, t: float) -> WrenchReading | None:
        try:
            records = decode_rdt_records(data)
        except ProtocolError:
            self.stats.malformed += 1
            return None
        newest = None
        for record in records:
            self.stats.received += 1
            if self._accept(record.rdt_sequence):
                self._check_ft_sequence(record.ft_sequence)
                newest = self._reading(record, t)
        return newest

    def _accept(self, sequence: int) -> bool:
        """Sequence accounting; True for a record newer than all seen in this stream."""
        verdict = self._tracker.observe(sequence)
        stats = self.stats
        if verdict.arrival is Arrival.NEW:
            stats.lost += verdict.gap
            return True
        if verdict.arrival is Arrival.DUPLICATE:
            stats.duplicates += 1
        elif verdict.arrival is Arrival.REORDERED:
            stats.reordered += 1
            if verdict.recovered:
                stats.lost -= 1  # it was counted lost when the gap appeared; it arrived late
        else:
            stats.malformed += 1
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
        saturated = is_saturated(status)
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
