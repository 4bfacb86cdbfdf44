"""Per-tick run log of the closed loop: MCAP with JSON-Schema channels (docs/runlog.md), a
topic's JSON objects logged at ``t_s`` (s since the run's first tick); NaN is written as ``null``
and :meth:`RunLog.column` turns it back; a killed writer's file reads up to its last flush."""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.writer import CompressionType, Writer

from align_ctrl.runlog_schemas import (
    CLOSED_LOOP_TOPICS,
    CONFIG_SCHEMA,
    CONFIG_TOPIC,
    EVENT_LEVELS,
    EVENT_SCHEMA,
    EVENT_SCHEMA_NAME,
    NS_PER_S,
    LogEvent,
    log_message,
)

DEFAULT_CHUNK_SIZE = 64 * 1024  # bytes of uncompressed messages before a chunk is closed
DEFAULT_FLUSH_INTERVAL_S = 0.1  # s of log time between forced flushes
LIBRARY = "align-ctrl runlog"  # the MCAP header's library: what wrote the file
_MAGIC = b"\x89MCAP0\r\n"  # first and last 8 bytes of every finished MCAP file


def _json_default(value: Any) -> Any:
    """numpy arrays and scalars (and mappings) for the encoder."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return dict(value)
    raise TypeError(f"cannot log a {type(value).__name__} as JSON: {value!r}")


def _finite_or_none(value: Any) -> Any:
    """``value`` with numpy converted and every non-finite float replaced by None."""
    if isinstance(value, float):  # includes np.float64
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {key: _finite_or_none(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(item) for item in value]
    if isinstance(value, np.ndarray | np.generic):
        return _finite_or_none(_json_default(value))
    return value


_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=_json_default)


@dataclass(slots=True)
class _Channel:
    id: int
    sequence: int = 0
    nonfinite: int = 0


class RunLogWriter:
    """Writes one run as MCAP (``path`` overwritten); not thread-safe.

    ``chunk_size``: uncompressed bytes per (zstd) chunk; ``flush_interval_s``: log time between
    flushes to the OS, the most a killed process loses; ``fsync``: also at every flush (survives
    power loss). Only a closed file (:meth:`close`, or the context manager) has the summary and
    index that seeking readers need."""

    def __init__(
        self,
        path: str | Path,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        *,
        fsync: bool = False,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1 byte; got {chunk_size}")
        if not flush_interval_s >= 0.0:
            raise ValueError(f"flush_interval_s must be >= 0 s; got {flush_interval_s}")
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync = bool(fsync)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed by close()
        self._mcap: Writer | None = Writer(
            self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD
        )
        self._mcap.start(profile="", library=LIBRARY)
        self._channels: dict[str, _Channel] = {}
        self._schemas: dict[str, tuple[int, bytes]] = {}
        self._last_flush_t, self._last_t = -math.inf, 0.0  # log times, s
        self._config_written = False
        self.message_count = 0

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def nonfinite_messages(self) -> dict[str, int]:
        """Per topic, how many messages had a NaN/inf written as ``null``."""
        return {topic: ch.nonfinite for topic, ch in self._channels.items()}

    def _writer(self) -> Writer:
        if self._mcap is None:
            raise ValueError(f"run log {self.path} is closed")
        return self._mcap

    def register(self, topic: str, schema_name: str, json_schema: Mapping[str, Any]) -> int:
        """Declare ``topic`` with a JSON Schema object (Foxglove needs ``type`` and
        ``properties``); a schema name is stored once. Returns the MCAP channel id."""
        writer = self._writer()
        if topic in self._channels:
            raise ValueError(f"topic {topic!r} is already registered")
        properties = json_schema.get("properties")
        if json_schema.get("type") != "object" or not isinstance(properties, Mapping):
            raise ValueError(
                f"schema {schema_name!r} for {topic!r} must be a JSON Schema object with"
                ' "type": "object" and a "properties" mapping'
            )
        data = json.dumps(json_schema, allow_nan=False, ensure_ascii=False).encode()
        schema_id, known = self._schemas.get(schema_name, (None, data))
        if known != data:
            raise ValueError(f"schema {schema_name!r} is already registered with other content")
        if schema_id is None:
            schema_id = writer.register_schema(schema_name, "jsonschema", data)
            self._schemas[schema_name] = (schema_id, data)
        channel_id = writer.register_channel(topic, "json", schema_id)
        self._channels[topic] = _Channel(channel_id)
        return channel_id

    def write(self, topic: str, t_s: float, message: Mapping[str, Any]) -> None:
        """Log ``message`` (JSON-able; NaN becomes ``null``) on ``topic`` at ``t_s`` (s, ≥ 0)."""
        writer, channel = self._writer(), self._channels.get(topic)
        if channel is None:
            raise KeyError(f"topic {topic!r} is not registered; call register() first")
        log_time = round(t_s * NS_PER_S)  # ValueError/OverflowError for NaN/inf
        if log_time < 0:
            raise ValueError(f"log time must be >= 0 s; got t_s = {t_s}")
        try:
            data = _ENCODER.encode(message).encode()
        except ValueError:  # "Out of range float values are not JSON compliant"
            data = _ENCODER.encode(_finite_or_none(message)).encode()
            channel.nonfinite += 1
        writer.add_message(channel.id, log_time, data, log_time, channel.sequence)
        channel.sequence += 1
        self.message_count += 1
        self._last_t = t_s
        if t_s - self._last_flush_t >= self.flush_interval_s:
            self.flush()

    def write_config(self, config: Mapping[str, Any], t_s: float = 0.0) -> None:
        """Log the run configuration once on ``/config`` (registered on first use)."""
        if self._config_written:
            raise ValueError(f"the configuration of {self.path} is already written")
        if CONFIG_TOPIC not in self._channels:
            self.register(CONFIG_TOPIC, CONFIG_SCHEMA["title"], CONFIG_SCHEMA)
        self.write(CONFIG_TOPIC, t_s, config)
        self._config_written = True

    def flush(self) -> None:
        """Close the open chunk and hand the file to the OS (and the disk with ``fsync``)."""
        self._writer().flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        self._last_flush_t = self._last_t

    def close(self) -> None:
        """Finish the file (last chunk, summary, indexes, footer) and close it. Idempotent."""
        if self._mcap is None:
            return
        try:
            self._mcap.finish()
            self._file.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
        finally:
            self._mcap = None
            self._file.close()


def _coercion(prop: Mapping[str, Any]) -> Any:
    """How a field of schema ``prop`` is logged: a vector given as None as ``null`` s (read
    back as NaN; not counted as non-finite, and encoded once)."""
    if prop["type"] == "array":
        size = prop["maxItems"]
        return lambda value: [None] * size if value is None else value
    return {"boolean": bool, "string": str, "integer": int}.get(prop["type"])


class ClosedLoopLogWriter(RunLogWriter):
    """A :class:`RunLogWriter` with :data:`CLOSED_LOOP_TOPICS` registered and one method per
    topic: its arguments are the schema's fields in order (units: the schema's descriptions)."""

    def __init__(self, path: str | Path, **kwargs: Any) -> None:
        super().__init__(path, **kwargs)
        self._fields: dict[str, list[tuple[str, Any]]] = {}
        for topic, schema in CLOSED_LOOP_TOPICS.items():
            self.register(topic, schema["title"], schema)
            fields = list(schema["properties"].items())[1:]  # after "t"
            self._fields[topic] = [(name, _coercion(prop)) for name, prop in fields]

    def _put(self, topic: str, t_s: float, *values: Any) -> None:
        message = {"t": t_s}
        for (name, coerce), value in zip(self._fields[topic], values, strict=True):
            message[name] = value if coerce is None else coerce(value)
        self.write(topic, t_s, message)

    def tick(self, t_s, q, dq, q_ref, dq_ref, qp_ok, qp_status, tick_cost_us) -> None:
        self._put("/tick", t_s, q, dq, q_ref, dq_ref, qp_ok, qp_status, tick_cost_us)

    def wrench(self, t_s, wrench_sensor, sequence, valid) -> None:
        self._put("/wrench", t_s, wrench_sensor, sequence, valid)

    def estimate(
        self, t_s, n_valve, n_std, ready, alarm, alarm_reason, torque_bias, valve_axis_base
    ) -> None:
        fields = (n_valve, n_std, ready, alarm, alarm_reason, torque_bias, valve_axis_base)
        self._put("/estimate", t_s, *fields)

    def truth(self, t_s, n_true, tilt_true_rad, lateral_offset_m, alpha_rad) -> None:
        self._put("/truth", t_s, n_true, tilt_true_rad, lateral_offset_m, alpha_rad)

    def sensing(self, t_s, tau_joints_Nm, wrist_wrench_gripper) -> None:
        self._put("/sensing", t_s, tau_joints_Nm, wrist_wrench_gripper)

    def event(self, t_s: float, level: str, text: str) -> None:
        """``/event``: a supervisor decision or stop reason, as a ``foxglove.Log`` message."""
        if level not in EVENT_LEVELS:
            raise ValueError(f"event level must be one of {EVENT_LEVELS}; got {level!r}")
        self.write("/event", t_s, log_message(t_s, level, text))


def open_closed_loop_log(
    path: str | Path, config: Mapping[str, Any] | None = None, **kwargs: Any
) -> ClosedLoopLogWriter:
    """A :class:`ClosedLoopLogWriter` with ``config`` (JSON-able) on ``/config`` at t = 0."""
    log = ClosedLoopLogWriter(path, **kwargs)
    if config is not None:
        log.write_config(config)
    return log


class RunLog(dict[str, list[tuple[float, Any]]]):
    """Messages by topic: ``log[topic] = [(t_s, message_dict), ...]`` in file order.

    ``complete``: the file was finished and read with the seeking reader; ``stop_reason``:
    else, where and why reading stopped; ``schemas`` / ``schema_names``: each topic's JSON
    Schema and its MCAP name."""

    def __init__(self, complete: bool, stop_reason: str | None = None) -> None:
        super().__init__()
        self.complete, self.stop_reason = complete, stop_reason
        self.schemas: dict[str, dict[str, Any]] = {}
        self.schema_names: dict[str, str] = {}

    @property
    def config(self) -> dict[str, Any] | None:
        messages = self.get(CONFIG_TOPIC)
        return messages[0][1] if messages else None

    def times(self, topic: str) -> np.ndarray:
        return np.array([t for t, _ in self.get(topic, ())], dtype=float)

    def column(self, topic: str, key: str) -> np.ndarray:
        """``message[key]`` over ``topic`` as a float array (``null`` → NaN), shape (N, ...)."""
        return np.array([m[key] for _, m in self.get(topic, ())], dtype=float)

    def _add_schema(self, topic: str, schema: Any) -> None:
        self.schemas[topic] = json.loads(schema.data)
        self.schema_names[topic] = schema.name

    def _add(self, topic: str, log_time_ns: int, data: bytes) -> None:
        message = json.loads(data)
        if self.schema_names.get(topic) == EVENT_SCHEMA_NAME and isinstance(message, dict):
            message = LogEvent(message)
        self.setdefault(topic, []).append((log_time_ns / NS_PER_S, message))


def _is_json_schema(schema: Any) -> bool:
    return schema is not None and schema.encoding == "jsonschema"


def _read_seeking(handle: Any) -> RunLog:
    reader = SeekingReader(handle, validate_crcs=True)
    summary = reader.get_summary()
    if summary is None:
        raise ValueError("the file has no summary section")
    log = RunLog(complete=True)
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id)
        if _is_json_schema(schema):
            log._add_schema(channel.topic, schema)
    counts: Counter[int] = Counter()
    for _, channel, message in reader.iter_messages(log_time_order=False):
        log._add(channel.topic, message.log_time, message.data)
        counts[channel.id] += 1
    # A damaged chunk or message index can make the seeking reader skip messages silently:
    # what it read must be what the summary's statistics say was written.
    stats = summary.statistics
    for channel_id, expected in ({} if stats is None else stats.channel_message_counts).items():
        if counts[channel_id] != expected:
            topic = summary.channels[channel_id].topic
            raise ValueError(f"{topic}: {counts[channel_id]} messages readable of {expected}")
    return log


def _read_linear(handle: Any, size: int, reason: str | None) -> RunLog:
    log = RunLog(complete=False)
    handle.seek(0)
    # A record cannot be longer than the file; a garbage length then fails fast.
    reader = NonSeekingReader(handle, validate_crcs=True, record_size_limit=max(size, 1))
    try:
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic not in log.schemas and _is_json_schema(schema):
                log._add_schema(channel.topic, schema)
            log._add(channel.topic, message.log_time, message.data)
        log.stop_reason = reason or "no footer, but every record was readable"
    except Exception as exc:  # any broken record ends the scan
        detail = f"{type(exc).__name__}: {exc}".rstrip(": ")
        log.stop_reason = f"stopped at byte ~{handle.tell()} of {size}: {detail}"
    return log


def read_run_log(path: str | Path) -> RunLog:
    """Read a run log: a finished file with the seeking reader (CRCs checked), a truncated one
    (a killed writer, a full disk) by a linear scan up to its first broken record."""
    path = Path(path)
    with path.open("rb") as handle:
        size = os.fstat(handle.fileno()).st_size
        reason = None
        handle.seek(max(size - len(_MAGIC), 0))
        if size >= 2 * len(_MAGIC) and handle.read(len(_MAGIC)) == _MAGIC:
            try:
                handle.seek(0)
                return _read_seeking(handle)
            except Exception as exc:  # fall back to the linear scan
                reason = f"footer unreadable ({type(exc).__name__}: {exc})"
        return _read_linear(handle, size, reason)


def repair_run_log(source: str | Path, destination: str | Path, **kwargs: Any) -> RunLog:
    """Rewrite what :func:`read_run_log` recovers from ``source`` as a finished file (summary
    and index again), in log-time order; a repair of an incomplete file is noted on
    ``/event``. Returns the log that was read."""
    log = read_run_log(source)
    if Path(destination).resolve() == Path(source).resolve():
        raise ValueError("repair_run_log writes a new file; give a different destination")
    merged = sorted(
        ((t_s, topic, message) for topic, messages in log.items() for t_s, message in messages),
        key=lambda item: item[0],
    )
    topics = {**log.schemas, **log}
    with RunLogWriter(destination, **kwargs) as out:
        for topic in topics:
            schema = log.schemas.get(topic, {"type": "object", "properties": {}})
            out.register(topic, log.schema_names.get(topic, topic), schema)
        for t_s, topic, message in merged:
            out.write(topic, t_s, message)
        if not log.complete:
            if "/event" not in topics:
                out.register("/event", EVENT_SCHEMA_NAME, EVENT_SCHEMA)
            last = merged[-1][0] if merged else 0.0
            text = f"run log repaired by align_ctrl.runlog: {log.stop_reason}"
            if log.schema_names.get("/event", EVENT_SCHEMA_NAME) == EVENT_SCHEMA_NAME:
                out.write("/event", last, log_message(last, "warning", text))
            else:  # a log written before events were foxglove.Log: keep its format
                out.write("/event", last, {"t": last, "level": "warning", "text": text})
    return log
