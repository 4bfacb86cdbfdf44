"""A Net F/T box on a python-can bus: answers the CAN protocol of :mod:`hw.netft_can`.

On its own bus object (e.g. ``can.Bus(interface="virtual", channel=...)``) the emulator takes
one-byte commands on ``base_id``: REQUEST SHORT (0x02) → frames ``base+5`` (Fx, Tx, Fy, Ty)
and ``base+6`` (Fz, Tz, status, sample number), 16-bit little-endian, DLC 8; REQUEST LONG
(``long_opcode``, [I] 0x01) → four frames on ``base + long_reply_offsets``, (Fx, Tx), (Fy, Ty),
(Fz, Tz) as i32 and (status, sample) as u32; BIAS (0x04) → a software tare at the newest
sample; CLEAR LATCH (``clear_latch_opcode``, [U] 0x08) → the monitor-latch bit cleared.

The frames are packed here with :mod:`struct`, independently of the driver's decoder, so the
tests compare two implementations of the byte layout. Each non-None sample of ``source()``
advances the sample number; a value that does not fit its field is clamped and flagged
saturated (status bits 31 and 17), never wrapped.

Lockstep: :meth:`NetFTCANEmulator.service` pulls the newest sample and answers every waiting
request; threaded: :meth:`~NetFTCANEmulator.start` / :meth:`~NetFTCANEmulator.stop`. Since the
driver's ``start()`` blocks until one request is answered, a *start-up responder* thread
answers until it has sent one complete reply set, and stops at the first ``service()`` /
``start()`` / ``close()``; its answers are exempt from the random faults (not from silence),
so a seeded run is reproducible.

Faults (:class:`sim.faults.FaultSpec`, per request answered): ``loss`` drops the answer or one
frame (``loss_mode``), ``reorder`` sends the set reversed after the next one, ``stale`` the
sample ``stale_age`` back with its old number, ``garbage`` 1-2 frames of random bytes with a
wrong DLC (a DLC-8 frame would pass for data, and CAN's CRC makes it unlikely), ``bus_error``
an error frame; in the silence window every command is ignored.
"""

from __future__ import annotations

import struct
import threading
from collections import Counter, deque
from collections.abc import Callable, Sequence

import can
import numpy as np
from numpy.typing import NDArray

from align_ctrl.signals import WrenchReading
from sim.faults import FaultInjector, FaultSpec

# The box's CAN protocol as the Net F/T manual (section 15; docs/references.md) gives it, written
# here and not imported from the driver (hw/netft_can.py), so a wrong guess on either side shows.
# [V] read in the manual, [I] inferred (Table 15.1 was not retrieved), [U] a guess.
OPCODE_REQUEST_SHORT = 0x02  # [V] Table 15.2: one byte to ID base
OPCODE_BIAS = 0x04  # [V] zeros F/T at the current load
OPCODE_REQUEST_LONG = 0x01  # [I]
OPCODE_CLEAR_LATCH = 0x08  # [U] the opcode byte was cut off in the source
SHORT_REPLY_OFFSETS = (5, 6)  # [V] base+5: Fx Tx Fy Ty; base+6: Fz Tz status sample
LONG_REPLY_OFFSETS = (1, 2, 3, 4)  # [I] base+1..+4: (Fx,Tx) (Fy,Ty) (Fz,Tz) (status,sample)
BASE_ID = 0x000  # the manual does not give the factory base address: the emulator's own choice
MAX_STANDARD_ID = 0x7FF  # 11-bit identifiers
# Status word bits (ati_ft.md §5): summary, saturation, latched monitor condition.
SUMMARY_ERROR_BIT = 1 << 31
SATURATION_BIT = 1 << 17
MONITOR_LATCHED_BIT = 1 << 16

_I16 = (-(1 << 15), (1 << 15) - 1)
_I32 = (-(1 << 31), (1 << 31) - 1)
_LOSS_MODES = ("either", "set", "frame")


def _frame(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, is_extended_id=False, data=data)


class NetFTCANEmulator:
    """Emulated Net F/T CAN interface on ``bus`` (the emulator's own bus object).

    ``source``: newest SI sample (N, N·m, sensor frame) since the last call, or None.
    ``short_scale_factors``: 16-bit values are 32-bit counts / these (Fx..Tz); the default 1
    leaves only a tiny range at 1e6 counts/N: pass real factors. ``loss_mode``: "set", "frame"
    or "either" at random. ``clock``: emulator time (s) for the silence window (default: ``t``
    of the newest sample). ``startup_responder``: False for tests that drive every frame."""

    def __init__(
        self,
        bus: can.BusABC,
        source: Callable[[], WrenchReading | None],
        *,
        base_id: int = BASE_ID,
        counts_per_force: float = 1_000_000.0,
        counts_per_torque: float = 1_000_000.0,
        short_scale_factors: Sequence[float] = (1.0,) * 6,
        status_is_upper_half: bool = True,
        long_opcode: int = OPCODE_REQUEST_LONG,
        long_reply_offsets: Sequence[int] = LONG_REPLY_OFFSETS,
        bias_opcode: int = OPCODE_BIAS,
        clear_latch_opcode: int = OPCODE_CLEAR_LATCH,
        faults: FaultSpec | None = None,
        loss_mode: str = "either",
        initial_sample_number: int = 0,
        clock: Callable[[], float] | None = None,
        startup_responder: bool = True,
    ) -> None:
        if loss_mode not in _LOSS_MODES:
            raise ValueError(f"loss_mode must be one of {_LOSS_MODES}; got {loss_mode!r}")
        if len(tuple(short_scale_factors)) != 6 or min(short_scale_factors) <= 0:
            raise ValueError("short_scale_factors must be 6 positive numbers (Fx..Tz)")
        if len(tuple(long_reply_offsets)) != 4:
            raise ValueError("long_reply_offsets must be 4 ID offsets")
        if not 0 <= base_id <= MAX_STANDARD_ID - max(*SHORT_REPLY_OFFSETS, *long_reply_offsets):
            raise ValueError(f"base_id 0x{base_id:X} leaves no room for the reply IDs")
        self.bus = bus
        self.source = source
        self.base_id = base_id
        counts_per_unit = np.array([counts_per_force] * 3 + [counts_per_torque] * 3, float)
        # mode -> (reply IDs, counts per N or N·m, the range of one value)
        self._modes = {
            "short": (
                tuple(base_id + o for o in SHORT_REPLY_OFFSETS),
                counts_per_unit / np.asarray(short_scale_factors, float),
                _I16,
            ),
            "long": (tuple(base_id + o for o in long_reply_offsets), counts_per_unit, _I32),
        }
        self.status_is_upper_half = status_is_upper_half
        self._opcodes = {  # later entries win a clash: short, then long, bias, clear latch
            clear_latch_opcode: "clear_latch",
            bias_opcode: "bias",
            long_opcode: "long",
            OPCODE_REQUEST_SHORT: "short",
        }
        self.loss_mode = loss_mode
        self.injector = FaultInjector(faults)
        self._no_faults = FaultInjector(None)
        self._newest_t = 0.0
        self._clock = clock if clock is not None else (lambda: self._newest_t)

        self.status = 0  # persistent 32-bit status word (faults add bits per reply)
        self.bias_si = np.zeros(6)  # tare subtracted from every sample (N, N·m), set by BIAS
        self.sample_number = initial_sample_number
        self._newest: NDArray[np.float64] = np.zeros(6)
        self._newest_saturated = False  # the source's flag: the transducer beyond its range
        self._history: deque[tuple[int, NDArray[np.float64]]] = deque(
            [(self.sample_number, self._newest)], maxlen=self.injector.spec.stale_age + 1
        )
        self._held: list[can.Message] | None = None
        self.counts: Counter[str] = Counter()  # requests, sets, bias, clear_latch, ignored...
        self.injected: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._startup = False
        if startup_responder:
            self._spawn(startup=True)

    def set_faults(self, faults: FaultSpec | None) -> None:
        """Replace the fault spec (e.g. none, to let a test settle); reseeds the draws."""
        with self._lock:
            self.injector = FaultInjector(faults)
            self._history = deque(self._history, maxlen=self.injector.spec.stale_age + 1)

    def service(self) -> int:
        """Lockstep: pull the newest sample, answer every waiting command; the frames read."""
        if self.running and not self._startup:
            raise RuntimeError("service() is for lockstep use; stop() the emulator thread first")
        self.stop()  # the start-up responder, if still waiting
        handled = 0
        with self._lock:
            self._pull()
            while (msg := self.bus.recv(timeout=0.0)) is not None:
                handled += 1
                self._handle(msg)
        return handled

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Threaded mode: answer each command as it arrives (pulling the source first)."""
        if self.running and not self._startup:
            return
        self.stop()
        self._spawn(startup=False)

    def _spawn(self, startup: bool) -> None:
        self._startup = startup
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, args=(startup,), name="netft-can-emulator", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (unread frames stay queued for :meth:`service`)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    close = stop  # the bus belongs to the caller: it is not shut down

    def __enter__(self) -> NetFTCANEmulator:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _run(self, startup: bool) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.005)  # stop() is noticed quickly
            except can.CanError:
                return  # bus shut down under us
            if msg is None:
                continue
            with self._lock:
                self._pull()
                answered = self._handle(msg, faults=not startup)
            if startup and answered:
                return  # the driver's start-up check is done: lockstep from here on

    def _pull(self) -> None:
        reading = self.source()
        if reading is None:
            return
        self.sample_number += 1
        self._newest = np.array(reading.wrench_sensor, dtype=float)
        self._newest_t = float(reading.t)
        self._newest_saturated = bool(reading.saturated)
        self._history.append((self.sample_number, self._newest))

    def _handle(self, msg: can.Message, faults: bool = True) -> bool:
        """Act on one frame; True when it was a request answered with a whole reply set."""
        not_a_command = msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame
        if not_a_command or msg.arbitration_id != self.base_id or not msg.data:
            self.counts["ignored"] += 1
            return False
        if self.injector.silent(self._clock()):
            self.injected["silenced"] += 1
            return False
        command = self._opcodes.get(msg.data[0], "ignored")
        if command in self._modes:
            return self._answer(command, self.injector if faults else self._no_faults)
        self.counts[command] += 1
        if command == "bias":
            self.bias_si = self._newest.copy()
        elif command == "clear_latch":
            self.status &= ~MONITOR_LATCHED_BIT
            if self.status == SUMMARY_ERROR_BIT:
                self.status = 0  # the latch was the only reason for the summary bit
        return False

    def _answer(self, mode: str, inj: FaultInjector) -> bool:
        """Send the reply set (with faults drawn from ``inj``); True if it went out whole."""
        self.counts["requests"] += 1
        ids = self._modes[mode][0]
        if inj.fires("bus_error", self.injected):
            self._send([can.Message(is_error_frame=True, is_extended_id=False)])
            return False
        if inj.fires("garbage", self.injected):
            frames = [  # DLC 0..7: never 8
                _frame(ids[inj.randint(0, len(ids))], inj.random_bytes(inj.randint(0, 8)))
                for _ in range(inj.randint(1, 3))
            ]
            self.injected["garbage_frames"] += len(frames)
            self._send(frames)
            return False
        number, wrench = self.sample_number, self._newest
        if inj.happens("stale") and len(self._history) > inj.spec.stale_age:
            self.injected["stale"] += 1
            number, wrench = self._history[-1 - inj.spec.stale_age]
        status = self.status
        if inj.fires("status_error", self.injected):
            status |= inj.spec.status_error_word
        saturate = inj.fires("saturation", self.injected) or self._newest_saturated
        frames = self._frames(mode, wrench - self.bias_si, status, number, saturate)
        whole = True
        if inj.happens("loss"):
            lose_set = self.loss_mode == "set" or (
                self.loss_mode == "either" and inj.randint(0, 2) == 0
            )
            if lose_set:
                self.injected["loss_set"] += 1
                frames = []
            else:
                self.injected["loss_frame"] += 1
                del frames[inj.randint(0, len(frames))]
            whole = False
        if frames and inj.fires("duplicate", self.injected):
            frames = frames + frames
        if frames and inj.happens("reorder") and self._held is None:
            self.injected["reorder"] += 1
            self._held, frames = frames, []
        elif frames and self._held is not None:
            frames = frames + self._held[::-1]
            self._held = None
        if frames:
            self.counts["sets"] += 1
        self._send(frames)
        return whole and bool(frames)

    def _frames(
        self, mode: str, wrench: NDArray, status: int, number: int, saturate: bool
    ) -> list[can.Message]:
        """The reply set for SI ``wrench`` (Fx..Tz), 32-bit ``status`` and sample ``number``."""
        ids, per_si, (low, high) = self._modes[mode]
        exact = np.round(wrench * per_si)
        if saturate:
            # The transducer is at its range: counts pinned at the limit, with their sign.
            exact = np.where(exact < 0, float(low), float(high))
        counts = [int(c) for c in np.clip(exact, low, high)]
        if saturate or np.any((exact < low) | (exact > high)):
            status |= SUMMARY_ERROR_BIT | SATURATION_BIT
        fx, fy, fz, tx, ty, tz = counts
        if mode == "short":
            half = (status >> 16) if self.status_is_upper_half else status
            payloads = [
                struct.pack("<4h", fx, tx, fy, ty),
                struct.pack("<2h2H", fz, tz, half & 0xFFFF, number & 0xFFFF),
            ]
        else:
            payloads = [struct.pack("<2i", *pair) for pair in ((fx, tx), (fy, ty), (fz, tz))]
            payloads.append(struct.pack("<2I", status & 0xFFFFFFFF, number & 0xFFFFFFFF))
        return [_frame(can_id, payload) for can_id, payload in zip(ids, payloads, strict=True)]

    def _send(self, frames: list[can.Message]) -> None:
        for msg in frames:
            try:
                self.bus.send(msg)
            except can.CanError:
                self.counts["send_errors"] += 1
