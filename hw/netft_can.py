"""ATI Net F/T over CAN bus (the box's basic, non-DeviceNet protocol), with python-can.

Protocol: :mod:`hw.netft_can_protocol`; what it leaves undocumented ([U], [I]) is an option.
``status_is_upper_half`` says which half of the 32-bit status word the short reply's 16 bits
are (with the lower half the summary and saturation bits are invisible).

One request is outstanding at a time, pipelined over the control ticks (a reading lags by
about one tick). A request not answered within ``reply_timeout_s`` is given up (``lost``
without any reply frame, ``malformed`` with a part missing) and re-sent, which aborts the
box's transmission. (In short mode only the second frame carries the sample number, so a set
made of two answers' halves cannot be detected.) Sample-number gaps are not loss (the box
numbers its own samples, not requests); after a silence the numbering is re-anchored.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
from numpy.typing import NDArray

from align_ctrl.signals import WrenchReading
from hw.interfaces import DriverError, read_only
from hw.netft_can_options import NetFTCANOptions
from hw.netft_can_protocol import (
    OPCODE_REQUEST_SHORT,
    RawSample,
    SampleNumberUnwrapper,
    decode_long_reply,
    decode_short_reply,
)
from hw.netft_common import NetFTCounters, NetFTSensor

_SEND_TIMEOUT_S = 0.001  # a full transmit queue is a bus error, not a wait in the tick
_MAX_FRAMES_PER_READ = 512  # so a babbling node cannot hold the loop forever


@dataclass
class NetFTCANStats(NetFTCounters):
    """:class:`NetFTCounters` (``foreign``: other nodes' frames on a shared bus) plus
    ``bus_errors`` (error frames, failed sends/receives) and ``requests`` sent."""

    bus_errors: int = 0
    requests: int = 0


class NetFTCAN(NetFTSensor):
    """Net F/T over CAN; readings in N and N·m in the sensor frame, ``sequence`` the unwrapped
    sample number. Not from configuration: ``clock`` (s) and ``bus``, a ``can.BusABC`` in place
    of interface/channel/bitrate (never shut down by the driver)."""

    Options = NetFTCANOptions

    def __init__(
        self,
        *,
        bus: can.BusABC | None = None,
        clock: Callable[[], float] = time.monotonic,
        **options: Any,
    ) -> None:
        given = {"bus": bus is not None}  # a given bus needs no interface and channel
        o = self._o = NetFTCANOptions.model_validate(options, context=given)
        if bus is not None and not isinstance(bus, can.BusABC):
            raise ValueError(f"bus must be a can.BusABC (e.g. can.Bus(...)); got {bus!r}")
        if bus is not None and (o.interface, o.channel, o.bitrate) != (None, None, None):
            raise ValueError(
                "bus was given, so interface, channel and bitrate must be left unset "
                "(configure the bus you pass in, or pass interface/channel instead)"
            )
        super().__init__(clock, o.receive_timeout_s, o.deliver_invalid)
        self._bus, self._owns_bus = bus, bus is None
        self.mode, self.base_id = o.mode, o.base_id
        self.reply_ids = tuple(o.base_id + offset for offset in o.reply_offsets)
        self._slot_of = {can_id: i for i, can_id in enumerate(self.reply_ids)}
        self._request_opcode = OPCODE_REQUEST_SHORT if o.mode == "short" else o.long_opcode
        per_count = np.array([1.0 / o.counts_per_force] * 3 + [1.0 / o.counts_per_torque] * 3)
        if o.mode == "short":  # READFT-style: value = counts × scaleFactor / CPF (CPT)
            per_count = per_count * np.asarray(o.short_scale_factors, dtype=float)
        self.si_per_count: NDArray[np.float64] = per_count
        self.stats = NetFTCANStats()
        self._unwrapper = SampleNumberUnwrapper(16 if o.mode == "short" else 32)
        self._streaming = False
        self._first: WrenchReading | None = None  # the answer the link check got, for read()
        self._slots: list[bytes | None] = [None] * len(self.reply_ids)
        self._request_sent_at: float | None = None  # clock() of the outstanding request
        self._answered_badly = False  # a malformed frame already accounted for the request

    bus = read_only("_bus", "The python-can bus in use (None while the driver has none open).")
    streaming = read_only("_streaming", "True while active (requests go out).")
    bus_errors = read_only("stats.bus_errors", "Error frames and refused sends/receives.")

    def on_configure(self) -> None:
        """Open the bus unless one was given."""
        with self._interruptible(f"opening the CAN bus {self._describe_bus()}"):
            self._open_bus()

    def on_activate(self) -> None:
        """A bounded link check whose answer is the first reading; on failure the bus stays
        open."""
        self.stats = NetFTCANStats()
        self._unwrapper.reanchor()
        self._heard(None)
        with self._interruptible(f"checking the link to the Net F/T on {self._describe_bus()}"):
            self._link_check()

    def _link_check(self) -> None:
        for _ in range(_MAX_FRAMES_PER_READ):  # drop what was received before the check
            if self._recv(0.0) is None:
                break
        self._reset_exchange()
        per_attempt = self._o.start_timeout_s / self._o.start_attempts
        for _ in range(self._o.start_attempts):
            attempt_end = time.monotonic() + per_attempt
            if not self._send(self._request_opcode):
                time.sleep(min(per_attempt, 0.01))  # bus refused the frame; do not spin
                continue
            while (remaining := attempt_end - time.monotonic()) > 0:
                msg = self._recv(remaining)
                if msg is None:
                    break
                raw = self._on_frame(msg)
                if raw is not None:
                    # The first read() returns it unless a newer one has arrived by then.
                    self._first = self._accept(raw, self.clock())
                    self._reset_exchange()
                    self._streaming = True
                    return
            self._reset_exchange()
        where = self._describe_bus()
        raise DriverError(
            f"the Net F/T did not answer on {where} (base_id 0x{self.base_id:03X}, {self.mode} "
            f"mode, {self._o.start_attempts} requests in {self._o.start_timeout_s:g} s): check "
            f"base_id and the bit rate against the DIP switches, that 'CAN Bus' is selected on "
            f"the box's Communications web page, power on the Pwr/CAN connector, and the bus "
            f"termination"
        )

    def on_deactivate(self) -> None:
        """Stop requesting samples (the bus stays open; ``activate()`` resumes)."""
        self._streaming = False
        self._first = None
        self._reset_exchange()

    def on_cleanup(self) -> None:
        """Shut the bus down if this driver opened it (a given bus is left open)."""
        self.on_deactivate()
        if self._owns_bus and self._bus is not None:
            try:
                self._bus.shutdown()
            finally:
                self._bus = None

    def read(self) -> WrenchReading | None:
        """Collect the reply set, then send the next request; bus trouble is counted
        (``bus_errors``), never raised."""
        if not self._streaming or self._bus is None:
            return None
        now = self.clock()
        newest: WrenchReading | None = None
        for _ in range(_MAX_FRAMES_PER_READ):
            msg = self._recv(0.0)
            if msg is None:
                break
            raw = self._on_frame(msg)
            if raw is not None:
                reading = self._accept(raw, now)
                if reading is not None:
                    newest = reading  # accepted samples only ever get newer
        sent = self._request_sent_at
        if sent is None or now - sent >= self._o.reply_timeout_s:
            if sent is not None and not any(self._slots) and not self._answered_badly:
                self.stats.lost += 1  # timed out without any reply frame
            self._send_request(now)  # drops (and counts) a partial set
        first, self._first = self._first, None
        if newest is None:
            newest = first
        if newest is None and self._nothing_new(now):
            self._unwrapper.reanchor()  # the box may have rebooted or moved on by half the range
        return newest

    def bias(self) -> None:
        """Send BIAS: the box zeroes F/T at the current load (a reply being sent may be
        aborted; the reply timeout then re-requests)."""
        self._command(self._o.bias_opcode, "bias")

    def clear_latch(self) -> None:
        """Send CLEAR THRESHOLD LATCH (opcode ``clear_latch_opcode``, a guess [U]): clears the
        latched monitor condition (status bit 16)."""
        self._command(self._o.clear_latch_opcode, "clear_latch")

    reset_latch = clear_latch  # the name hw.netft_udp uses for the same command

    def _on_frame(self, msg: can.Message) -> RawSample | None:
        """Account for one received frame; the decoded set when it completes one."""
        if msg.is_error_frame:
            self.stats.bus_errors += 1
            return None
        slot = self._slot_of.get(msg.arbitration_id)
        if slot is None or msg.is_extended_id or msg.is_remote_frame:
            self.stats.foreign += 1  # other traffic on a shared bus
            return None
        data = bytes(msg.data)
        if len(data) != 8:
            # Counted once here; the set in progress is broken by it and dropped uncounted.
            self.stats.malformed += 1
            self._answered_badly = True
            self._slots = [None] * len(self._slots)
            return None
        if self._slots[slot] is not None:
            # A second frame for a filled ID: the set in progress lost a part.
            self.stats.malformed += 1
            self._slots = [None] * len(self._slots)
        self._slots[slot] = data
        if any(part is None for part in self._slots):
            return None
        parts: list[bytes] = self._slots  # type: ignore[assignment]  # all filled
        self._reset_exchange()  # the request is answered
        self.stats.received += 1
        return decode_short_reply(*parts) if self.mode == "short" else decode_long_reply(parts)

    def _accept(self, raw: RawSample, now: float) -> WrenchReading | None:
        kind, sequence = self._unwrapper.classify(raw.sample)
        if kind == SampleNumberUnwrapper.DUPLICATE:
            self.stats.duplicates += 1
            return None
        if kind == SampleNumberUnwrapper.OLDER:
            self.stats.reordered += 1
            return None
        status = raw.status
        if self.mode == "short" and self._o.status_is_upper_half:
            status <<= 16
        self._heard(now)
        return self._reading(raw.counts, status, now, sequence)

    def _send_request(self, now: float) -> None:
        if any(self._slots):
            self.stats.malformed += 1  # the new request aborts the rest of this set
        self._reset_exchange()
        if self._send(self._request_opcode):
            self._request_sent_at = now

    def _reset_exchange(self) -> None:
        self._slots = [None] * len(self._slots)
        self._request_sent_at = None
        self._answered_badly = False

    _abandon = _reset_exchange  # an interrupted link check leaves no request outstanding

    def _command(self, opcode: int, what: str) -> None:
        if self._bus is None:
            raise DriverError(
                f"{what}(): the CAN bus is not open (NetFTCAN is {self.state.value}); call "
                "configure() (or start()) first"
            )
        if not self._send(opcode):
            raise DriverError(
                f"{what}(): the CAN bus refused the frame (ID 0x{self.base_id:03X}, "
                f"opcode 0x{opcode:02X}); see bus_errors and the bus state"
            )

    def _send(self, opcode: int) -> bool:
        assert self._bus is not None
        msg = can.Message(arbitration_id=self.base_id, is_extended_id=False, data=[opcode])
        try:
            self._bus.send(msg, timeout=_SEND_TIMEOUT_S)
        except (can.CanError, OSError):
            self.stats.bus_errors += 1
            return False
        if opcode == self._request_opcode:
            self.stats.requests += 1
        return True

    def _recv(self, timeout: float) -> can.Message | None:
        assert self._bus is not None
        try:
            return self._bus.recv(timeout=timeout)
        except (can.CanError, OSError):
            self.stats.bus_errors += 1
            return None

    def _open_bus(self) -> None:
        if self._bus is not None:
            return
        bitrate = {} if self._o.bitrate is None else {"bitrate": self._o.bitrate}
        try:
            self._bus = can.Bus(interface=self._o.interface, channel=self._o.channel, **bitrate)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DriverError(
                f"cannot open the CAN bus {self._describe_bus()}: {exc} (is the interface "
                f"present and up, and its python-can backend installed?)"
            ) from exc

    def _describe_bus(self) -> str:
        if self._owns_bus:
            return f"interface={self._o.interface!r} channel={self._o.channel!r}"
        return f"the given bus ({getattr(self._bus, 'channel_info', 'unknown channel')})"
