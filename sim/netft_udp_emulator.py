"""An ATI Net F/T box on loopback, speaking the real RDT (UDP), TCP and HTTP protocols.

SI samples from ``source`` (e.g. ``SimWrenchSensor(plant).read``) become counts, served as the
device serves them: RDT start real-time (0x0002) / buffered (0x0003) for sample_count N (0:
until the next command), stop, bias (a software tare), reset latch (clears status bit 16), to
the sender of the start (or the extended request's address); rdt_sequence restarts at 1 per
start, ft_sequence is never reset by a request and may start near 2^32. TCP READCALINFO, and
``GET /netftapi2.xml`` when ``http_port`` is not None.

Lockstep: :meth:`NetFTUDPEmulator.publish` once per plant tick handles waiting commands and
sends one sample (loopback UDP delivers before ``sendto`` returns on Linux). A listener thread
answers commands as they arrive, since the driver's ``start()`` blocks until data flows;
``publish()`` drains them first under the same lock, so lockstep runs are deterministic.
Free-running: :meth:`run_in_background`.

Faults (:class:`sim.faults.FaultSpec`; per record, transport faults per datagram): stale
re-sends the datagram ``stale_age`` back instead (the current number is lost); saturation sets
status bit 17 (30 on an Axia) + the summary bit, counts at the limit; garbage is an extra
datagram of a length not a multiple of 36, or 36 bytes with an rdt_sequence half the number
space away; silence produces records and uses their numbers but sends nothing.

Inferred details are options: ``command_ends_stream`` (a bias or latch reset ends the stream:
"a new command supersedes the earlier ones") and ``buffer_size`` (the device's ``comrdtbsiz``).
"""

from __future__ import annotations

import http.server
import select
import socket
import socketserver
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence

import numpy as np

from align_ctrl.signals import WrenchReading
from hw import netft_protocol as proto
from hw.netft_protocol import RDT_RECORD_SIZE, SEQUENCE_MODULUS, RDTCommand, RDTRequest
from sim.faults import FaultInjector, FaultSpec

_I32_MAX = (1 << 31) - 1
# Status bits, from the manuals (docs/references.md), not from the driver's tables:
_SUMMARY_BIT = 1 << 31
_WARNING_WORD = _SUMMARY_BIT | 1 << 16  # 0x80010000: only the monitor latch
# An out-of-range load sets bit 17 on a Net F/T, bit 30 "F/T out of range" on an Ethernet
# Axia (its example word: 0xC0000000).
_SATURATION_BITS = {"netft": 1 << 17, "axia": 1 << 30}
_LISTEN_POLL_S = 0.02  # how quickly the listener thread notices close()
_HISTORY = 4096  # datagrams kept for the stale fault (a larger stale_age never fires)


class NetFTUDPEmulator:
    """A Net F/T device on ``host``; ports in ``rdt_port``, ``tcp_port``, ``http_port`` (None
    when that server is off). ``counts_per_force`` / ``counts_per_torque`` are integers, as
    READCALINFO carries them; ``range_si``: per-axis saturation limits (N, N·m; default: the
    32-bit count range); ``clock``: emulator time (s) for the silence window."""

    def __init__(
        self,
        source: Callable[[], WrenchReading | None],
        *,
        faults: FaultSpec | None = None,
        counts_per_force: int = 1_000_000,
        counts_per_torque: int = 1_000_000,
        force_unit: str = "N",
        torque_unit: str = "N-m",
        range_si: Sequence[float] | None = None,
        host: str = "127.0.0.1",
        rdt_port: int = 0,
        tcp_port: int | None = 0,
        http_port: int | None = None,
        initial_ft_sequence: int = 0,
        ft_sequence_step: int = 1,
        buffer_size: int = 1,
        command_ends_stream: bool = True,
        lose_first_commands: int = 0,
        device: str = "netft",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        counts = {"counts_per_force": counts_per_force, "counts_per_torque": counts_per_torque}
        for name, value in counts.items():
            if not isinstance(value, int) or not 0 < value < SEQUENCE_MODULUS:
                raise ValueError(f"{name} must be an integer in 1..2^32-1; got {value!r}")
        if device not in _SATURATION_BITS:
            raise ValueError(f"device must be one of {sorted(_SATURATION_BITS)}; got {device!r}")
        if not 1 <= buffer_size <= 40:
            raise ValueError(f"buffer_size is 1..40 records per datagram; got {buffer_size}")
        self.device = device
        self._saturation_bit = _SATURATION_BITS[device]
        self.source = source
        self.faults = FaultInjector(faults)
        self.counts_per_force = counts_per_force
        self.counts_per_torque = counts_per_torque
        self.force_unit = proto.unit_name("force", force_unit)
        self.torque_unit = proto.unit_name("torque", torque_unit)
        self.buffer_size = buffer_size
        self.command_ends_stream = command_ends_stream
        self.ft_sequence_step = ft_sequence_step
        self.clock = clock
        f_scale = counts_per_force / proto.unit_to_si("force", force_unit)
        t_scale = counts_per_torque / proto.unit_to_si("torque", torque_unit)
        self._counts_per_si = np.array([f_scale] * 3 + [t_scale] * 3)  # counts per N, N·m
        self._limit = np.full(6, _I32_MAX, dtype=np.int64)
        if range_si is not None:
            r = np.asarray(range_si, dtype=float)
            if r.shape != (6,) or not np.all(r > 0):
                raise ValueError(f"range_si must be 6 positive limits (N, N·m); got {range_si!r}")
            self._limit = np.minimum(np.rint(r * self._counts_per_si), _I32_MAX).astype(np.int64)

        self.injected: Counter[str] = Counter()
        self.commands: list[RDTRequest] = []  # every request handled, in order
        self.records_sent = 0
        self.datagrams_sent = 0

        self._lock = threading.RLock()
        self._t0 = clock()
        self._raw: np.ndarray | None = None  # current load in counts, before bias
        self._transducer_saturated = False  # the source's flag on the current load
        self._bias = np.zeros(6, dtype=np.int64)
        self._latched = False
        self._ft = initial_ft_sequence
        self._rdt = 0
        self._mode: RDTCommand | None = None
        self._remaining: int | None = None
        self._client: tuple[str, int] | None = None
        self._batch: list[bytes] = []
        self._held: bytes | None = None
        self._history: deque[bytes] = deque(maxlen=_HISTORY)  # sent datagrams, for stale
        self._to_lose = lose_first_commands

        self.host = host
        self._rdt_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._rdt_sock.bind((host, rdt_port))
        self._rdt_sock.setblocking(False)
        self.rdt_port: int = self._rdt_sock.getsockname()[1]
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._servers: list[socketserver.BaseServer] = []
        self._publisher: threading.Thread | None = None
        self._publisher_stop = threading.Event()
        self.tcp_port = self._serve(_CalInfoHandler, _TCPServer, tcp_port)
        self.http_port = self._serve(_XMLHandler, http.server.ThreadingHTTPServer, http_port)
        self._spawn(self._listen, "netft-emulator-commands")

    def calinfo(self) -> proto.CalInfo:
        """What READCALINFO answers."""
        return proto.CalInfo(
            proto.unit_code("force", self.force_unit),
            proto.unit_code("torque", self.torque_unit),
            self.counts_per_force,
            self.counts_per_torque,
        )

    def netftapi2_xml(self) -> str:
        """What ``GET /netftapi2.xml`` answers (the tags drivers read, not the full page)."""
        with self._lock:
            status = _WARNING_WORD if self._latched else 0
        return (
            '<?xml version="1.0" encoding="utf-8"?>\n<netft>\n'
            "<prodname>Net F/T emulator</prodname>\n"
            f"<cfgcpf>{self.counts_per_force}</cfgcpf>\n<cfgcpt>{self.counts_per_torque}</cfgcpt>\n"
            f"<scfgfu>{self.force_unit}</scfgfu>\n<scfgtu>{self.torque_unit}</scfgtu>\n"
            "<comrdte>Enabled</comrdte>\n"
            f"<runstat>0x{status:08X}</runstat>\n</netft>\n"
        )

    def _serve(self, handler, server_cls, port: int | None) -> int | None:
        if port is None:
            return None
        server = server_cls((self.host, port), handler)
        server.emulator = self  # the handlers find their device here
        self._servers.append(server)
        self._spawn(lambda: server.serve_forever(poll_interval=_LISTEN_POLL_S), "netft-emu-srv")
        return server.server_address[1]

    def _spawn(self, target: Callable[[], None], name: str) -> threading.Thread:
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)
        return thread

    def _listen(self) -> None:
        while not self._stop.is_set():
            try:
                readable, _, _ = select.select([self._rdt_sock], [], [], _LISTEN_POLL_S)
            except (OSError, ValueError):
                return  # socket closed under us: close() is running
            if readable:
                with self._lock:
                    self._poll_commands()

    def run_in_background(self, rate_hz: float) -> None:
        """Free-running mode: ``publish()`` from a thread at ``rate_hz`` until
        :meth:`stop_background` or :meth:`close`."""
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive; got {rate_hz}")
        self.stop_background()
        self._publisher_stop.clear()
        period = 1.0 / rate_hz

        def loop() -> None:
            next_t = time.monotonic()
            while not self._publisher_stop.is_set():
                self.publish()
                next_t += period
                self._publisher_stop.wait(max(0.0, next_t - time.monotonic()))

        self._publisher = self._spawn(loop, "netft-emulator-publisher")

    def stop_background(self) -> None:
        if self._publisher is not None:
            self._publisher_stop.set()
            self._publisher.join(timeout=1.0)
            self._publisher = None

    def close(self) -> None:
        """Stop every thread and server and close the sockets. Safe to call twice."""
        self.stop_background()
        self._stop.set()
        for server in self._servers:
            server.shutdown()
            server.server_close()
        self._servers.clear()
        for thread in self._threads:
            thread.join(timeout=1.0)
        self._threads.clear()
        self._rdt_sock.close()

    def __enter__(self) -> NetFTUDPEmulator:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def streaming(self) -> bool:
        return self._mode is not None

    @property
    def ft_sequence(self) -> int:
        return self._ft % SEQUENCE_MODULUS

    @property
    def bias_counts(self) -> np.ndarray:
        return self._bias.copy()

    def set_ft_sequence(self, value: int) -> None:
        """Set the internal sample counter, e.g. back to 0 to look like a reboot."""
        with self._lock:
            self._ft = value

    def latch_monitor(self) -> None:
        """Latch a monitor condition (bit 16): status 0x80010000 until a 0x0041 arrives."""
        with self._lock:
            self._latched = True

    def publish(self) -> int:
        """Lockstep step: handle pending commands, take one sample (the same load again if
        ``source`` has nothing new), send it if streaming. Returns the records produced."""
        with self._lock:
            self._poll_commands()
            return self._produce() if self._sample() else 0

    def _sample(self) -> bool:
        reading = self.source()
        if reading is not None:
            wrench = np.asarray(reading.wrench_sensor, dtype=float)
            self._raw = np.rint(wrench * self._counts_per_si).astype(np.int64)
            self._transducer_saturated = bool(reading.saturated)
        if self._raw is None:
            return False
        self._ft += self.ft_sequence_step
        return True

    def _poll_commands(self) -> None:
        while True:
            try:
                data, addr = self._rdt_sock.recvfrom(64)
            except OSError:  # nothing waiting (BlockingIOError), or closed
                return
            try:
                request = proto.decode_rdt_request(data)
            except proto.ProtocolError:
                continue  # a real box ignores what it cannot parse
            if self._to_lose > 0:
                self._to_lose -= 1
                self.injected["command_lost"] += 1
                continue
            self._handle(request, addr)

    def _handle(self, request: RDTRequest, addr: tuple[str, int]) -> None:
        self.commands.append(request)
        command = request.command
        if command in proto.STREAM_COMMANDS:
            self._begin(request, addr)
            return
        if command == RDTCommand.BIAS:
            if self._raw is not None:
                self._bias = self._raw.copy()
        elif command == RDTCommand.RESET_LATCH:
            self._latched = False
        elif command != RDTCommand.STOP:
            return  # unknown codes are ignored, as by the device
        if command == RDTCommand.STOP or self.command_ends_stream:
            self._end()

    def _begin(self, request: RDTRequest, addr: tuple[str, int]) -> None:
        self._end()
        self._mode = RDTCommand(request.command)
        self._client = (request.address, request.port) if request.address else addr
        self._remaining = request.sample_count or None
        self._rdt = 0
        self._history.clear()  # stale re-sends come from this stream only
        # Answer at once with the current sample, as the device does within a few ms; in
        # buffered mode too (a partial first datagram), so that the client sees data flow.
        if self._raw is None:
            self._sample()
        if self._raw is not None:
            self._produce()
            self._flush()

    def _end(self) -> None:
        self._flush()
        self._mode = self._client = self._held = None

    def _produce(self) -> int:
        """One record from the current load (with per-record faults) into the outgoing batch."""
        if self._mode is None:
            return 0
        self._batch.append(self._record())
        if self._remaining is not None:
            self._remaining -= 1
        batch_full = self._mode != RDTCommand.BUFFERED or len(self._batch) >= self.buffer_size
        if batch_full or self._remaining == 0:
            self._flush()
        if self._remaining == 0:
            self._end()
        return 1

    def _record(self) -> bytes:
        raw, limit = self._raw, self._limit
        status = _WARNING_WORD if self._latched else 0
        # Out of range: beyond the configured range, or the transducer (the source) says so.
        saturated = bool(np.any(np.abs(raw) > limit)) or self._transducer_saturated
        counts = np.clip(raw, -limit, limit)
        if self.faults.fires("saturation", self.injected):
            counts = np.where(raw < 0, -limit, limit)
            saturated = True
        if saturated:
            status |= _SUMMARY_BIT | self._saturation_bit
        if self.faults.fires("status_error", self.injected):
            status |= self.faults.spec.status_error_word
        counts = np.clip(counts - self._bias, -_I32_MAX - 1, _I32_MAX)
        self._rdt = (self._rdt + 1) % SEQUENCE_MODULUS
        record = proto.RDTRecord(self._rdt, self._ft, status, tuple(counts.tolist()))
        return proto.encode_rdt_record(record)

    def _flush(self) -> None:
        if self._batch:
            payload, self._batch = b"".join(self._batch), []
            self._transmit(payload)

    def _transmit(self, payload: bytes) -> None:
        """Send one datagram through the transport faults."""
        if self.faults.silent(self.clock() - self._t0):
            self.injected["silence"] += 1
            return
        if self.faults.fires("garbage", self.injected):
            self._send(self._garbage())
        if self.faults.fires("loss", self.injected):
            return
        age = self.faults.spec.stale_age
        if self.faults.happens("stale") and len(self._history) >= age:
            self.injected["stale"] += 1
            self._send(self._history[-age])
            return
        if self._held is None and self.faults.fires("reorder", self.injected):
            self._held = payload
            return
        self._send(payload)
        self._history.append(payload)
        if self.faults.fires("duplicate", self.injected):
            self._send(payload)
        if self._held is not None:
            self._send(self._held)
            self._history.append(self._held)
            self._held = None

    def _garbage(self) -> bytes:
        faults = self.faults
        if faults.randint(0, 2) == 0:
            size = faults.randint(1, 200)
            if size % RDT_RECORD_SIZE == 0:
                size += 1  # never a whole number of records: wrong length
            return faults.random_bytes(size)
        # Right length, bad content: an rdt_sequence no stream could jump to.
        far = (self._rdt + (1 << 31) + faults.randint(-(1 << 29), 1 << 29)) % SEQUENCE_MODULUS
        return far.to_bytes(4, "big") + faults.random_bytes(RDT_RECORD_SIZE - 4)

    def _send(self, payload: bytes) -> None:
        if self._client is None:
            return
        try:
            self._rdt_sock.sendto(payload, self._client)
        except OSError:
            self.injected["send_error"] += 1  # e.g. the client's port is gone
            return
        self.datagrams_sent += 1
        self.records_sent += len(payload) // RDT_RECORD_SIZE


class _TCPServer(socketserver.ThreadingTCPServer):
    allow_reuse_address = True
    daemon_threads = True


class _CalInfoHandler(socketserver.BaseRequestHandler):
    """TCP port: answers READCALINFO; other 20-byte commands are read and ignored."""

    def handle(self) -> None:
        self.request.settimeout(1.0)
        try:
            with self.request.makefile("rb") as commands:  # reads 20 bytes, EOF or timeout
                while len(data := commands.read(20)) == 20:
                    if proto.decode_tcp_command(data) == proto.READCALINFO:
                        calinfo = self.server.emulator.calinfo()
                        self.request.sendall(proto.encode_calinfo_response(calinfo))
        except OSError:
            return


class _XMLHandler(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        if self.path.split("?")[0] != "/netftapi2.xml":
            self.send_error(404)
            return
        body = self.server.emulator.netftapi2_xml().encode()
        self.send_response(200)
        self.send_header("Content-Type", "text/xml")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: object) -> None:
        pass  # keep test output clean
