"""ATI Net F/T wire protocol: RDT (UDP) and TCP codecs, units, netftapi2.xml, status word.

Pure functions and small value types shared by the Net F/T drivers and their emulators; no
sockets here. Every multi-byte field on the wire is big-endian with no padding.

* **RDT request** (UDP port 49152): ``>HHI`` = header 0x1234, command, sample_count (0 means
  "until the next command"). The extended form (command | 0x8000, then IPv4 address and port,
  14 bytes) sends the stream to another address, e.g. a multicast group.
* **RDT record**: ``>III6i`` = rdt_sequence, ft_sequence, status, Fx..Tz counts (36 bytes).
  A datagram carries one record in real-time mode and N in buffered mode; a length that is
  not a multiple of 36 is rejected whole (inferred: a partial record means broken framing).
* **TCP READCALINFO** (port 49151): a 20-byte command (code 1, zeros) answered by 24 bytes
  ``>HBBII6H`` = 0x1234, force unit code, torque unit code, counts per force, counts per
  torque, six scale factors (those only matter for the 16-bit TCP READFT samples).
* **Units**: TCP unit codes start at 1 (force 1 lbf, 2 N, 3 klbf, 4 kN, 5 kg(f), 6 g(f);
  torque 1 lbf-in, 2 lbf-ft, 3 N-m, 4 N-mm, 5 kg(f)-cm, 6 kN-m). The 0-based codes of the
  Serial/EtherCAT Axia are a different scheme and are deliberately not accepted here.
  Conversion factors are exact from the definitions lbf = 4.4482216152605 N, in = 0.0254 m,
  ft = 0.3048 m, g_n = 9.80665 m/s².
* **Status word** (32 bits): two tables. The Net F/T's (``device="netft"``), as decoded by
  netft-cpp's tests (ATI's own table was not available, so treat the names of the lower bits
  as indicative): bit 17 is transducer saturation / A/D error. The Ethernet Axia's
  (``device="axia"``, its manual's status table): bit 30 is "F/T out of range" (a combined
  usage beyond 105 % of the calibrated range, held for 32 samples) and bit 27 "gage out of
  range", both saturation; on a Net F/T bit 30 is a CPU/RAM error. Classification follows
  netft-cpp for both: 0 is healthy, exactly 0x80010000 (summary + latched monitor condition
  only) is a warning, anything else is serious. The bit names live in one table
  (:data:`STATUS_BITS`), to be corrected in one place.
"""

from __future__ import annotations

import enum
import ipaddress
import math
import re
import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from align_ctrl.errors import DriverError


class ProtocolError(ValueError):
    """Bytes that are not a valid message of this protocol (length, header, unit code...)."""


class StartInterrupted(DriverError, KeyboardInterrupt):
    """Ctrl-C during a Net F/T driver's start-up wait: a :class:`DriverError`, so that the
    command line reports it in one line, and a :class:`KeyboardInterrupt` for scripts."""


RDT_HEADER = 0x1234
RDT_REQUEST = struct.Struct(">HHI")
RDT_EXTENDED_TAIL = struct.Struct(">4sH")  # IPv4 address, port
RDT_RECORD = struct.Struct(">III6i")
RDT_RECORD_SIZE = RDT_RECORD.size  # 36
RDT_EXTENDED_FLAG = 0x8000
SEQUENCE_MODULUS = 1 << 32
_U32_MAX = SEQUENCE_MODULUS - 1
_I32_MIN, _I32_MAX = -(1 << 31), (1 << 31) - 1


class RDTCommand(enum.IntEnum):
    """RDT command codes (Net F/T manual Table 10.1). Only the starts are answered."""

    STOP = 0x0000
    REALTIME = 0x0002
    BUFFERED = 0x0003
    MULTI_UNIT = 0x0004
    RESET_LATCH = 0x0041
    BIAS = 0x0042


STREAM_COMMANDS = frozenset({RDTCommand.REALTIME, RDTCommand.BUFFERED, RDTCommand.MULTI_UNIT})


class RDTRequest(NamedTuple):
    """A decoded request; ``address``/``port`` are set only for the extended (14-byte) form."""

    command: int
    sample_count: int
    address: str | None = None
    port: int | None = None


class RDTRecord(NamedTuple):
    """One RDT sample: sequences and status as unsigned 32-bit, ``counts`` = Fx..Tz (i32)."""

    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, int, int, int, int, int]


def encode_rdt_request(
    command: int, sample_count: int = 0, *, address: str | None = None, port: int | None = None
) -> bytes:
    """Encode an RDT request: 8 bytes, or 14 with ``address`` and ``port`` (the extended form:
    the stream goes to that IPv4 address and port)."""
    if not 0 <= command <= 0x7FFF:
        raise ValueError(
            f"RDT command must be in 0..0x7FFF (0x8000 is the extended flag); got {command:#x}"
        )
    if not 0 <= sample_count <= _U32_MAX:
        raise ValueError(f"sample_count must fit in an unsigned 32-bit field; got {sample_count}")
    if (address is None) != (port is None):
        raise ValueError("an extended RDT request needs both address and port")
    if address is None:
        return RDT_REQUEST.pack(RDT_HEADER, command, sample_count)
    if not 0 < port <= 0xFFFF:
        raise ValueError(f"port must be in 1..65535; got {port}")
    packed_ip = ipaddress.IPv4Address(address).packed
    head = RDT_REQUEST.pack(RDT_HEADER, command | RDT_EXTENDED_FLAG, sample_count)
    return head + RDT_EXTENDED_TAIL.pack(packed_ip, port)


def decode_rdt_request(data: bytes) -> RDTRequest:
    """Decode an 8- or 14-byte RDT request (what the device receives)."""
    if len(data) not in (RDT_REQUEST.size, RDT_REQUEST.size + RDT_EXTENDED_TAIL.size):
        raise ProtocolError(f"an RDT request is 8 or 14 bytes; got {len(data)}")
    header, command, count = RDT_REQUEST.unpack_from(data)
    if header != RDT_HEADER:
        raise ProtocolError(f"RDT request header must be 0x1234; got {header:#06x}")
    extended = bool(command & RDT_EXTENDED_FLAG)
    if extended != (len(data) == 14):
        raise ProtocolError("the 0x8000 flag and the 14-byte length must come together")
    if not extended:
        return RDTRequest(command, count)
    packed_ip, port = RDT_EXTENDED_TAIL.unpack_from(data, RDT_REQUEST.size)
    address = str(ipaddress.IPv4Address(packed_ip))
    return RDTRequest(command & ~RDT_EXTENDED_FLAG, count, address, port)


def encode_rdt_record(record: RDTRecord) -> bytes:
    """Encode one 36-byte record; sequences/status wrap into u32, counts must fit i32."""
    counts = tuple(int(c) for c in record.counts)
    if len(counts) != 6 or not all(_I32_MIN <= c <= _I32_MAX for c in counts):
        raise ValueError(f"a record needs 6 counts in the signed 32-bit range; got {counts}")
    return RDT_RECORD.pack(*(field % SEQUENCE_MODULUS for field in record[:3]), *counts)


def decode_rdt_records(data: bytes | bytearray | memoryview) -> list[RDTRecord]:
    """Split a datagram into its records (:class:`ProtocolError` unless a whole number)."""
    size = len(data)
    if size == 0 or size % RDT_RECORD_SIZE:
        raise ProtocolError(f"RDT datagram length must be a positive multiple of 36; got {size}")
    return [RDTRecord(v[0], v[1], v[2], v[3:]) for v in RDT_RECORD.iter_unpack(data)]


TCP_COMMAND_SIZE = 20
CALINFO_RESPONSE = struct.Struct(">HBBII6H")  # 24 bytes


READCALINFO = 1  # TCP command code (READFT 0, WRITETRANSFORM 2, WRITETHRESHOLD 3)


class CalInfo(NamedTuple):
    """READCALINFO answer: 1-based unit codes, counts per unit, six READFT scale factors."""

    force_unit_code: int
    torque_unit_code: int
    counts_per_force: int
    counts_per_torque: int
    scale_factors: tuple[int, int, int, int, int, int] = (1,) * 6


def encode_tcp_command(command: int = READCALINFO) -> bytes:
    """A 20-byte TCP command with no arguments (code in byte 0, the rest zero)."""
    if not 0 <= command <= 0xFF:
        raise ValueError(f"TCP command code must fit in one byte; got {command}")
    return bytes([command]) + bytes(TCP_COMMAND_SIZE - 1)


def decode_tcp_command(data: bytes) -> int:
    """The command code of a 20-byte TCP command."""
    if len(data) != TCP_COMMAND_SIZE:
        raise ProtocolError(f"a TCP command is 20 bytes; got {len(data)}")
    return data[0]


def encode_calinfo_response(info: CalInfo) -> bytes:
    return CALINFO_RESPONSE.pack(RDT_HEADER, *info[:4], *info.scale_factors)  # field order


def decode_calinfo_response(data: bytes) -> CalInfo:
    """Decode the 24-byte READCALINFO answer; checks header, unit codes and counts."""
    if len(data) != CALINFO_RESPONSE.size:
        raise ProtocolError(f"a READCALINFO response is 24 bytes; got {len(data)}")
    header, fu, tu, cpf, cpt, *scale = CALINFO_RESPONSE.unpack(data)
    if header != RDT_HEADER:
        raise ProtocolError(f"READCALINFO response header must be 0x1234; got {header:#06x}")
    unit_code("force", fu)  # validates the codes
    unit_code("torque", tu)
    if cpf == 0 or cpt == 0:
        raise ProtocolError(f"counts per unit must be positive; got cpf={cpf}, cpt={cpt}")
    return CalInfo(fu, tu, cpf, cpt, tuple(scale))


_LBF_N = 4.4482216152605
_G_N = 9.80665

# 1-based TCP code -> (canonical name, SI factor per unit).
FORCE_UNITS: dict[int, tuple[str, float]] = {
    1: ("lbf", _LBF_N),
    2: ("N", 1.0),
    3: ("klbf", 1000.0 * _LBF_N),
    4: ("kN", 1000.0),
    5: ("kgf", _G_N),
    6: ("gf", _G_N / 1000.0),
}
TORQUE_UNITS: dict[int, tuple[str, float]] = {
    1: ("lbf-in", _LBF_N * 0.0254),
    2: ("lbf-ft", _LBF_N * 0.3048),
    3: ("N-m", 1.0),
    4: ("N-mm", 0.001),
    5: ("kgf-cm", _G_N * 0.01),
    6: ("kN-m", 1000.0),
}
# Spellings seen in netftapi2.xml and calibration files, without case and separators.
_FORCE_ALIASES = {"lbf": 1, "lb": 1, "n": 2, "klbf": 3, "kn": 4, "kgf": 5, "kg": 5, "g": 6, "gf": 6}
_TORQUE_ALIASES = (
    {"nm": 3, "nmm": 4, "kgcm": 5, "kgfcm": 5, "knm": 6}
    | dict.fromkeys(("lbfin", "lbin", "inlb"), 1)
    | dict.fromkeys(("lbfft", "lbft", "ftlb"), 2)
)
_UNITS = {"force": (FORCE_UNITS, _FORCE_ALIASES), "torque": (TORQUE_UNITS, _TORQUE_ALIASES)}


def unit_code(kind: str, name: str | int) -> int:
    """1-based TCP code of a ``kind`` ("force" or "torque") unit given by its name (any known
    spelling) or its code."""
    table, aliases = _UNITS[kind]
    if isinstance(name, int) and not isinstance(name, bool):
        if name not in table:
            raise ProtocolError(f"unknown {kind} unit code {name}; 1-based codes: {sorted(table)}")
        return name
    # Case and the separator vary between firmware versions (N-m, Nm, N·m, N m).
    code = aliases.get(re.sub(r"[\s·*.-]+", "", str(name)).lower())
    if code is None:
        known = ", ".join(n for n, _ in table.values())
        raise ProtocolError(f"unknown {kind} unit {name!r}; known: {known}")
    return code


def unit_name(kind: str, unit: str | int) -> str:
    """The canonical spelling of a ``kind`` unit."""
    return _UNITS[kind][0][unit_code(kind, unit)][0]


def unit_to_si(kind: str, unit: str | int) -> float:
    """N (force) or N·m (torque) per one ``unit``, e.g. 4.4482216152605 for lbf."""
    return _UNITS[kind][0][unit_code(kind, unit)][1]


@dataclass(frozen=True)
class Calibration:
    """How counts become SI: force [N] = counts / cpf × N-per-force-unit, likewise torque;
    ``counts_per_force``/``counts_per_torque`` are counts per one *device* unit (the unit the
    sensor is configured to report), which is why they must be read from the sensor."""

    counts_per_force: float
    counts_per_torque: float
    force_unit: str | int = "N"  # any spelling or TCP code: kept as the canonical name
    torque_unit: str | int = "N-m"
    source: str = "manual"

    def __post_init__(self) -> None:
        for kind in ("force", "torque"):
            value = getattr(self, f"counts_per_{kind}")
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"counts_per_{kind} must be a positive finite number; got {value}")
            # Canonical spelling, and an early error for an unknown unit.
            unit = f"{kind}_unit"
            object.__setattr__(self, unit, unit_name(kind, getattr(self, unit)))

    @property
    def si_per_count(self) -> NDArray[np.float64]:
        """(6,) multipliers: N per count for Fx..Fz, N·m per count for Tx..Tz."""
        f = unit_to_si("force", self.force_unit) / self.counts_per_force
        t = unit_to_si("torque", self.torque_unit) / self.counts_per_torque
        return np.array([f, f, f, t, t, t])

    @classmethod
    def from_calinfo(cls, info: CalInfo) -> Calibration:
        cpf, cpt = info.counts_per_force, info.counts_per_torque
        return cls(cpf, cpt, info.force_unit_code, info.torque_unit_code, source="tcp")


_NUMBER = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")


def _single_text(root: ET.Element, tag: str) -> str:
    found = [e for e in root.iter() if e.tag == tag]
    if len(found) != 1:
        raise ProtocolError(f"netftapi2.xml must contain <{tag}> exactly once; found {len(found)}")
    return (found[0].text or "").strip()


def _positive_number(root: ET.Element, tag: str) -> float:
    text = _single_text(root, tag)
    if not _NUMBER.match(text) or not float(text) > 0 or not math.isfinite(float(text)):
        raise ProtocolError(f"<{tag}> must be a positive number; got {text!r}")
    return float(text)


def parse_netftapi2(xml_text: str | bytes) -> Calibration:
    """Counts per unit and units from the sensor's ``/netftapi2.xml`` page (``cfgcpf``,
    ``cfgcpt``, ``scfgfu``, ``scfgtu`` exactly once each, anywhere in the document)."""
    try:
        root = ET.fromstring(xml_text)
    except ET.ParseError as exc:
        raise ProtocolError(f"netftapi2.xml is not well-formed XML: {exc}") from None
    counts = _positive_number(root, "cfgcpf"), _positive_number(root, "cfgcpt")
    units = _single_text(root, "scfgfu"), _single_text(root, "scfgtu")
    return Calibration(*counts, *units, source="http")


# bit -> (short name, meaning). Upper half and bit meanings as decoded by netft-cpp's tests.
STATUS_BITS: dict[int, tuple[str, str]] = {
    31: ("error", "summary: some error present"),
    30: ("cpu_ram", "CPU/RAM error"),
    29: ("digital_board", "digital board error"),
    28: ("analog_board", "analog board error"),
    27: ("serial_link", "serial link communication error"),
    26: ("program_memory", "program memory verification error"),
    25: ("config_halt", "halted on configuration errors"),
    24: ("settings_validation", "settings validation error"),
    23: ("config_calibration", "configuration incompatible with calibration"),
    22: ("network", "network communication failure"),
    21: ("can", "CAN communication error"),
    20: ("rdt", "RDT communication error"),
    19: ("ethernet_ip", "EtherNet/IP failure"),
    18: ("devicenet", "DeviceNet failure"),
    17: ("saturation", "transducer saturation or A/D error"),
    16: ("monitor_latched", "monitor condition (threshold) latched"),
    14: ("watchdog", "watchdog timeout"),
    13: ("stack_check", "stack check error"),
    12: ("eeprom", "serial EEPROM (I2C) error"),
    11: ("flash", "serial flash (SPI) error"),
    10: ("analog_watchdog", "analog-board watchdog"),
    9: ("excitation_high", "gage excitation current too high"),
    8: ("excitation_low", "gage excitation current too low"),
    7: ("analog_ground", "artificial analog ground out of range"),
    6: ("analog_supply_high", "analog supply too high"),
    5: ("analog_supply_low", "analog supply too low"),
    4: ("serial_data", "serial link data unavailable"),
    3: ("reference_voltage", "reference voltage / power monitor"),
    2: ("temperature", "internal temperature"),
    1: ("http", "HTTP failure"),
}
# bit -> (short name, meaning): the Ethernet Axia's own table (its manual, status word).
AXIA_STATUS_BITS: dict[int, tuple[str, str]] = {
    31: ("error", "summary: some error present"),
    30: ("ft_out_of_range", "F/T out of range (saturated)"),
    29: ("calibration_checksum", "calibration checksum error"),
    28: ("simulated_error", "simulated error (for testing error handling)"),
    27: ("gage_out_of_range", "gage out of range (saturated)"),
    26: ("gage_warning", "gage in its warning range"),
    16: ("monitor_latched", "monitor condition (threshold) latched"),
    7: ("calibration_access", "calibration not accessible"),
    5: ("hardware", "other / hardware error"),
    3: ("busy", "busy (NVM commit, filter, calibration or ADC-rate change, ISR overrun)"),
    2: ("broken_gage", "broken gage"),
    1: ("supply", "supply voltage out of range"),
    0: ("temperature", "temperature out of range"),
}
STATUS_WARNING_WORD = 1 << 31 | 1 << 16  # 0x80010000: summary + latched monitor condition

#: device -> (its status table, the bits that mean saturation).
DEVICES: dict[str, tuple[dict[int, tuple[str, str]], int]] = {
    "netft": (STATUS_BITS, 1 << 17),  # transducer saturation or A/D error
    "axia": (AXIA_STATUS_BITS, 1 << 30 | 1 << 27),  # F/T out of range, gage out of range
}


def _table(device: str) -> tuple[dict[int, tuple[str, str]], int]:
    try:
        return DEVICES[device]
    except KeyError:
        raise ValueError(f"device must be one of {', '.join(DEVICES)}; got {device!r}") from None


def _set_bits(status: int) -> list[int]:
    """The bits set in the 32-bit word, most significant first."""
    return [bit for bit in range(31, -1, -1) if status >> bit & 1]


class StatusClass(enum.Enum):
    HEALTHY = "healthy"
    WARNING = "warning"
    SERIOUS = "serious"


_CLASSES = {0: StatusClass.HEALTHY, STATUS_WARNING_WORD: StatusClass.WARNING}


def decode_status(status: int, device: str = "netft") -> tuple[str, ...]:
    """Short names of the set bits, most significant first (``bitN`` for undocumented ones)."""
    table, _ = _table(device)
    return tuple(table.get(bit, (f"bit{bit}", ""))[0] for bit in _set_bits(status))


def classify_status(status: int) -> StatusClass:
    """Serious includes 0x00010000 alone: a latch bit without the summary bit is abnormal."""
    return _CLASSES.get(status & _U32_MAX, StatusClass.SERIOUS)


def is_saturated(status: int, device: str = "netft") -> bool:
    """The counts are beyond the transducer's range, so not trustworthy."""
    return bool(status & _table(device)[1])


def status_reason(status: int, device: str = "netft") -> str:
    """One line for an operator: the class, the word and the meaning of each bit set."""
    table, _ = _table(device)
    status &= _U32_MAX
    kind = classify_status(status)
    if kind is StatusClass.HEALTHY:
        return "healthy (0x00000000)"
    meanings = [
        table[bit][1] if bit in table else f"undocumented bit {bit}" for bit in _set_bits(status)
    ]
    return f"{kind.value} ({status:#010x}): " + "; ".join(meanings)
