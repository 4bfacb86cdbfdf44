"""ATI Net F/T (and Ethernet Axia) driver over UDP Raw Data Transfer (RDT); docs/hardware.md.

Every (re)start uses a new socket, connected to the sensor's (host, rdt_port): the device
streams to whoever sent the latest command, so records of an old stream go to a closed port,
and the kernel drops other senders. :meth:`NetFTUDP.read` never blocks.

Inferred, hence options or stated here: records come from the RDT port; a bias or latch
reset may end the stream (always restarted afterwards); the rdt_sequence plausibility limits;
the start code (``start_command``: one rebadged Axia manual lists 0x0001); the status table
(``device``: the Ethernet Axia's bit 30 is "F/T out of range", a Net F/T's a CPU/RAM error).
"""

from __future__ import annotations

import contextlib
import errno
import http.client
import math
import select
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from align_ctrl.signals import WrenchReading
from hw import netft_protocol as proto
from hw.interfaces import DriverError, LifecycleState
from hw.netft_common import NetFTCounters, NetFTSensor
from hw.netft_protocol import Calibration, RDTCommand
from hw.netft_sequence import Arrival, sequence_difference
from hw.netft_udp_options import NetFTUDPOptions, manual_calibration, sequence_tracker

_MAX_DATAGRAMS_PER_READ = 10_000  # bounds one read() under a flood; the rest waits
_RECV_BUFFER = 65_536  # larger than any UDP payload, so no datagram is ever truncated
# A record that is not new: the counter it goes to.
_DROPPED = {
    Arrival.DUPLICATE: "duplicates",
    Arrival.REORDERED: "reordered",
    Arrival.IMPLAUSIBLE: "implausible",
}


@dataclass
class NetFTStats(NetFTCounters):
    """:class:`NetFTCounters` plus the RDT specifics. ``received`` counts every record,
    duplicates included; ``implausible``: records further ahead than the sensor can have
    produced (dropped); ``resyncs``: new numberings followed; ``ft_sequence_backwards`` /
    ``ft_sequence_stalls``: the internal sample counter went back (reboot) / stood still;
    ``restarts``: streams started."""

    implausible: int = 0
    resyncs: int = 0
    ft_sequence_backwards: int = 0
    ft_sequence_stalls: int = 0
    restarts: int = 0


class NetFTUDP(NetFTSensor):
    """Net F/T over UDP RDT; readings in N and N·m in the sensor frame, stamped with ``clock``
    (s, not from configuration) when their datagram was taken."""

    Options = NetFTUDPOptions

    def __init__(self, *, clock: Callable[[], float] = time.monotonic, **options: Any) -> None:
        o = self._o = NetFTUDPOptions(**options)
        self.host, self.rdt_port = o.host, o.rdt_port
        self.tcp_port, self.http_port = o.tcp_port, o.http_port
        self.device = o.device
        self._manual = manual_calibration(o)
        super().__init__(clock, o.receive_timeout_s, o.deliver_invalid)
        mode_start = RDTCommand.BUFFERED if o.buffered else RDTCommand.REALTIME
        self.start_command = mode_start if o.start_command is None else o.start_command
        self._tracker = sequence_tracker(o)
        self.stats = NetFTStats()
        self.calibration: Calibration | None = None
        self._sock: socket.socket | None = None
        self._ip: str | None = None
        self._streaming = False
        self._buf = bytearray(_RECV_BUFFER)
        self.si_per_count = np.zeros(6)
        self._last_ft: int | None = None
        # The newest record was produced no earlier than _newest_ref_t: the last time the
        # socket was drained empty (_empty_t) before it arrived.
        self._empty_t = self._newest_ref_t = 0.0
        self._refusals = 0  # 'port unreachable' reports heard during a start

    def on_configure(self) -> None:
        with self._waiting("resolving the host and reading the calibration"):
            try:
                address = socket.getaddrinfo(self.host, None, socket.AF_INET, socket.SOCK_DGRAM)
            except OSError as exc:
                raise DriverError(
                    f"cannot resolve the Net F/T host {self.host!r} ({exc}); check host, e.g. "
                    "give its IP address"
                ) from None
            self._ip = address[0][4][0]
            self.calibration = self._read_calibration()
        self.si_per_count = self.calibration.si_per_count

    def on_activate(self) -> None:
        self.stats = NetFTStats()
        self._start_stream()

    def on_deactivate(self) -> None:
        """Send stop (0x0000, not acknowledged)."""
        self._streaming = False  # read() returns nothing from here on, whatever the network
        if self._sock is not None:
            self._send(RDTCommand.STOP)

    def on_cleanup(self) -> None:
        """Release the socket (the calibration stays readable)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._streaming = False

    def bias(self) -> None:
        """Software tare at the current load (0x0042, not acknowledged), then restart the
        stream. Not a way to hide drift, saturation or a wrong calibration."""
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

    def _abandon(self) -> None:
        if isinstance(self._sock, socket.socket) and not self._streaming:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None

    def _waiting(self, what: str) -> contextlib.AbstractContextManager[None]:
        return self._interruptible(
            f"{what} for the Net F/T at {self.host} (rdt_port {self.rdt_port})"
        )

    def _connection(self) -> dict[str, Any]:
        """How the calibration reads connect: their timeout, from ``bind_address`` if given."""
        bind = self._o.bind_address
        return {"timeout": self._o.calibration_timeout_s, "source_address": bind and (bind, 0)}

    def _read_calibration(self) -> Calibration:
        if self._manual is not None:
            return self._manual
        if self._o.calibration_source == "tcp":
            return Calibration.from_calinfo(self._read_calinfo())
        return self._read_netftapi2()

    def _read_calinfo(self) -> proto.CalInfo:
        try:
            with socket.create_connection((self._ip, self.tcp_port), **self._connection()) as conn:
                conn.sendall(proto.encode_tcp_command(proto.READCALINFO))
                with conn.makefile("rb") as stream:  # reads until 24 bytes, EOF or timeout
                    reply = stream.read(24)
            return proto.decode_calinfo_response(reply)
        except (OSError, proto.ProtocolError) as exc:
            raise DriverError(
                f"Net F/T at {self._ip}:{self.tcp_port} did not answer READCALINFO ({exc}) within "
                f"{self._o.calibration_timeout_s:g} s; check host and that TCP port "
                f"{self.tcp_port} (tcp_port) is reachable{self._bound_hint(exc)}, or use "
                "calibration_source='http' or 'manual'"
            ) from None

    def _read_netftapi2(self) -> Calibration:
        url = f"http://{self._ip}:{self.http_port}/netftapi2.xml"
        conn = http.client.HTTPConnection(self._ip, self.http_port, **self._connection())
        try:
            conn.request("GET", "/netftapi2.xml")
            reply = conn.getresponse()
            body = reply.read()
            if reply.status != 200:
                raise proto.ProtocolError(f"HTTP {reply.status} {reply.reason}")
            return proto.parse_netftapi2(body)
        except (OSError, http.client.HTTPException, proto.ProtocolError) as exc:
            raise DriverError(
                f"cannot read calibration from {url} ({exc or type(exc).__name__}); check host"
                f" and that TCP port {self.http_port} (http_port) serves the sensor's web "
                f"pages{self._bound_hint(exc)}, or use calibration_source='tcp' or 'manual'"
            ) from None
        finally:
            conn.close()

    def _bound_hint(self, exc: BaseException) -> str:
        if self._o.bind_address is not None and getattr(exc, "errno", None) == errno.EADDRNOTAVAIL:
            return (
                f" (bind_address {self._o.bind_address} is not an address of this computer: give"
                " the address of the interface on the sensor's link, or leave it out)"
            )
        return ""

    def _start_stream(self, before: RDTCommand | None = None) -> None:
        with self._waiting("waiting for the first RDT data"):
            self._new_socket()
            t_sent = self.clock()  # the new socket is empty: every record comes after this
            if before is not None:
                self._send(before)
            self._streaming = False  # until the new stream is seen to flow
            refused = 0
            for _ in range(1 + self._o.start_retries):
                refused += not self._send(self.start_command)
                if self._wait_for_data():
                    break
                refused, self._refusals = refused + self._refusals, 0
            else:
                self._send(RDTCommand.STOP)
                why = (
                    f"; the host answered 'port unreachable' {refused} times: nothing listens "
                    f"on UDP port {self.rdt_port} there (check rdt_port and that RDT is enabled)"
                    if refused
                    else ""
                )
                raise DriverError(
                    f"no RDT data from {self._ip}:{self.rdt_port} (rdt_port) after "
                    f"{1 + self._o.start_retries} start requests "
                    f"({self._o.start_retry_interval_s:g} s apart: start_retries, "
                    f"start_retry_interval_s){why}; check that RDT is enabled, that a firewall "
                    "lets UDP from the sensor reach this host, and that no other client holds "
                    "the stream"
                )
        self._tracker.reset(0)  # a new request numbers its records from 1
        self._last_ft = None  # compare internal sample numbers within one stream only
        self._streaming = True
        self._heard(self.clock())
        self._empty_t = self._newest_ref_t = t_sent
        self.stats.restarts += 1

    def _wait_for_data(self) -> bool:
        """Wait up to one retry interval for a datagram; True when one is queued (a pending
        'port unreachable' report also wakes select: it is not data)."""
        deadline = time.monotonic() + self._o.start_retry_interval_s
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

    def _new_socket(self) -> None:
        self.on_cleanup()  # the previous socket
        self._refusals = 0
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self._o.bind_address or "", 0))
            # Connected: the kernel delivers only the sensor's datagrams (its address and RDT
            # port) and, without bind_address, picks the interface of the route to it.
            sock.connect((self._ip, self.rdt_port))
        except OSError as exc:
            sock.close()
            raise DriverError(
                f"cannot open a UDP socket to {self._ip}:{self.rdt_port} (rdt_port) from "
                f"{self._o.bind_address or 'the routed interface'}: {exc}{self._bound_hint(exc)}"
            ) from None
        sock.setblocking(False)
        self._sock = sock

    def _send(self, command: int, sample_count: int = 0) -> bool:
        """Send one request; False when the sensor's host reported its RDT port unreachable
        (a connected socket hears of an earlier datagram's ICMP error on its next call)."""
        payload = proto.encode_rdt_request(command, sample_count)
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

    def read(self) -> WrenchReading | None:
        if not self._streaming or self._sock is None:
            return None
        newest = self._drain()
        if newest is not None:
            self._heard(newest.t)
            return newest
        self._nothing_new(self.clock())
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
            except OSError:  # an ICMP error (port unreachable): shows as silence, timeouts
                break
            if ip != self._ip or port != self.rdt_port:  # the kernel drops these: belt and braces
                self.stats.foreign += 1
                continue
            t = self.clock()
            try:
                records = proto.decode_rdt_records(view[:size])
            except proto.ProtocolError:
                self.stats.malformed += 1
                continue
            for record in records:
                self.stats.received += 1
                if self._accept(record.rdt_sequence, t, empty_before):
                    self._check_ft_sequence(record.ft_sequence)
                    newest = self._reading(record.counts, record.status, t, record.rdt_sequence)
        if emptied:
            self._empty_t = self.clock()
        return newest

    def _plausible_ahead(self, t: float) -> int:
        """The largest rdt_sequence jump the sensor can have made by ``t``: its records since
        the newest one was produced (no earlier than the socket was last empty before it)."""
        elapsed = max(0.0, t - self._newest_ref_t)
        return self._o.sequence_slack + math.ceil(min(elapsed, 1e6) * self._o.max_rate_hz)

    def _accept(self, sequence: int, t: float, empty_before: float) -> bool:
        """Sequence accounting; True for a record newer than all seen in this stream."""
        verdict = self._tracker.observe(sequence, self._plausible_ahead(t))
        stats = self.stats
        if verdict.arrival is Arrival.NEW:
            stats.lost += verdict.gap
            stats.resyncs += verdict.resynced
            self._newest_ref_t = empty_before
            return True
        counter = _DROPPED[verdict.arrival]
        setattr(stats, counter, getattr(stats, counter) + 1)
        stats.lost -= verdict.recovered  # counted lost when the gap appeared; it arrived late
        return False

    def _check_ft_sequence(self, ft_sequence: int) -> None:
        if self._last_ft is not None:
            step = sequence_difference(ft_sequence, self._last_ft)
            self.stats.ft_sequence_backwards += step < 0
            self.stats.ft_sequence_stalls += step == 0
        self._last_ft = ft_sequence
