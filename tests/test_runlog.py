"""Run log (MCAP): schemas, round trip, NaN → null, and what survives a killed writer."""

import inspect
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from align_ctrl.runlog import (
    ClosedLoopLogWriter,
    RunLogWriter,
    open_closed_loop_log,
    read_run_log,
    repair_run_log,
)
from align_ctrl.runlog_schemas import CLOSED_LOOP_TOPICS, CONFIG_SCHEMA, CONFIG_TOPIC, EVENT_SCHEMA

REPO = Path(__file__).resolve().parents[1]
PERIOD_S = 1e-3  # the closed loop's tick
FLUSH_S = 0.1  # RunLogWriter's default flush interval

# ---------------------------------------------------------------------------------------------
# A small JSON Schema checker (jsonschema may not be installed): the subset our schemas use.

_JSON_TYPES = {"object", "array", "number", "integer", "string", "boolean", "null"}


def _type_ok(value, kind: str) -> bool:
    if kind == "number":
        return isinstance(value, int | float) and not isinstance(value, bool)
    if kind == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, {"string": str, "boolean": bool, "array": list, "object": dict}[kind])


def schema_errors(schema: dict, value, where: str = "$") -> list[str]:
    errors = []
    kind = schema["type"]
    if not _type_ok(value, kind):
        return [f"{where}: expected {kind}, got {type(value).__name__} {value!r}"]
    if "enum" in schema and value not in schema["enum"]:
        errors.append(f"{where}: {value!r} not in {schema['enum']}")
    if kind == "array":
        if not schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", math.inf):
            errors.append(f"{where}: {len(value)} items")
        for i, item in enumerate(value):
            errors += schema_errors(schema["items"], item, f"{where}[{i}]")
    if kind == "object":
        errors += [f"{where}: missing {k!r}" for k in schema.get("required", []) if k not in value]
        for key, sub in schema["properties"].items():
            if key in value:
                errors += schema_errors(sub, value[key], f"{where}.{key}")
    return errors


_UNIT_HINTS = ("rad", " N", "N·m", ", s", "µs", ", m", ", 1", "unit vector", "counter", "bool")


def _check_property(topic: str, name: str, prop: dict) -> None:
    # Foxglove's JSON Schema reader wants one string type per field, typed array items.
    assert isinstance(prop.get("type"), str), (topic, name)
    assert prop["type"] in _JSON_TYPES - {"null"}, (topic, name)
    assert prop.get("description"), f"{topic}.{name} has no description"
    if prop["type"] == "array":
        assert prop["items"]["type"] in ("number", "integer", "string", "boolean"), (topic, name)
    if prop["type"] in ("number", "array"):
        assert any(h in prop["description"] for h in _UNIT_HINTS), f"{topic}.{name}: no unit"


@pytest.mark.parametrize("topic", sorted(CLOSED_LOOP_TOPICS))
def test_predefined_schemas_are_json_schema_objects(topic):
    schema = CLOSED_LOOP_TOPICS[topic]
    json.dumps(schema, allow_nan=False)  # serialisable as is
    assert schema["type"] == "object"
    assert isinstance(schema["properties"], dict)
    assert set(schema["required"]) <= set(schema["properties"])
    if topic == "/event":  # Foxglove's Log schema, tested below
        assert schema["title"] == "foxglove.Log"
        return
    assert schema["title"].startswith("align_ctrl.")
    assert "t" in schema["properties"]
    assert set(schema["required"]) <= set(schema["properties"])
    for name, prop in schema["properties"].items():
        _check_property(topic, name, prop)
    assert CONFIG_SCHEMA["type"] == "object"
    assert CONFIG_SCHEMA["properties"] == {}


@pytest.mark.parametrize("topic", sorted(set(CLOSED_LOOP_TOPICS) - {"/event"}))
def test_each_topic_method_takes_its_schema_fields_in_order(topic):
    """The writer's method of a topic fills the schema's fields in order: the names of its
    arguments are those fields, so a reordered schema cannot mislabel a value."""
    method = getattr(ClosedLoopLogWriter, topic.strip("/"))
    arguments = list(inspect.signature(method).parameters)[2:]  # after self, t_s
    assert arguments == list(CLOSED_LOOP_TOPICS[topic]["properties"])[1:]  # after t


def _write_one_of_each(log, t: float) -> None:
    rng = np.random.default_rng(int(t * 1e3))
    log.tick(t, rng.normal(size=7), rng.normal(size=7), np.zeros(7), [0.0] * 7, True, "solved", 41)
    log.wrench(t, rng.normal(size=6), np.int64(12), np.bool_(True))
    axis = np.array([0.0, 0.0, 1.0])
    log.estimate(t, (0.01, -0.02), np.array([1e-3, 2e-3]), True, False, "", np.zeros(2), axis)
    log.truth(t, np.array([0.01, -0.02]), np.float32(0.022), [0.005] * 3, 2.5)
    log.sensing(t, rng.normal(size=7), np.arange(6.0))
    log.event(t, "warning", "supervisor: torque limit")


def test_helper_messages_validate_against_their_schemas(tmp_path):
    path = tmp_path / "run.mcap"
    config = {"contact": {"k": 1.0e4, "offset": [0.005, 0.005, 0.005]}, "seed": 3}
    with open_closed_loop_log(path, config=config) as log:
        _write_one_of_each(log, 0.001)
    run = read_run_log(path)
    assert run.complete
    assert run.stop_reason is None
    assert run.config == config
    assert set(run) == {*CLOSED_LOOP_TOPICS, CONFIG_TOPIC}
    for topic, schema in CLOSED_LOOP_TOPICS.items():
        assert run.schemas[topic] == schema
        ((t_s, message),) = run[topic]
        assert t_s == pytest.approx(0.001, abs=1e-12)
        assert schema_errors(schema, message) == [], topic


def test_round_trip_of_a_finished_file(tmp_path):
    path = tmp_path / "run.mcap"
    rng = np.random.default_rng(7)
    sent = {"/a": [], "/b": []}
    with RunLogWriter(path, chunk_size=4096) as log:
        schema = {"type": "object", "properties": {"x": {"type": "number", "description": "m"}}}
        log.register("/a", "test.A", schema)
        log.register("/b", "test.A", schema)  # shared schema
        for k in range(3000):
            t = k * PERIOD_S
            message = {"t": t, "x": float(rng.normal()), "v": rng.normal(size=3).tolist(), "k": k}
            topic = "/a" if k % 3 else "/b"
            log.write(topic, t, message)
            sent[topic].append((t, message))
        assert log.message_count == 3000
    run = read_run_log(path)
    assert run.complete
    assert {topic: [m for _, m in msgs] for topic, msgs in run.items()} == {
        topic: [m for _, m in msgs] for topic, msgs in sent.items()
    }  # exact: JSON keeps the shortest round-trip repr of every float
    for topic, msgs in sent.items():
        np.testing.assert_allclose(run.times(topic), [t for t, _ in msgs], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(run.column("/b", "v"), [m["v"] for _, m in sent["/b"]])


def test_nan_and_inf_become_null(tmp_path):
    path = tmp_path / "run.mcap"
    with RunLogWriter(path) as log:
        schema = {"type": "object", "properties": {}}
        log.register("/x", "test.X", schema)
        log.write("/x", 0.0, {"a": math.nan, "v": np.array([1.0, np.nan, -np.inf]), "n": 3})
        log.write("/x", 0.001, {"a": 2.0, "v": [1.0, 2.0, 3.0], "n": 4})
        assert log.nonfinite_messages == {"/x": 1}
    run = read_run_log(path)
    assert [m for _, m in run["/x"]] == [
        {"a": None, "v": [1.0, None, None], "n": 3},
        {"a": 2.0, "v": [1.0, 2.0, 3.0], "n": 4},
    ]
    np.testing.assert_array_equal(run.column("/x", "a"), [np.nan, 2.0])  # null → NaN


def test_unknown_vectors_are_logged_as_nulls(tmp_path):
    with open_closed_loop_log(tmp_path / "run.mcap") as log:
        log.estimate(0.0, [0.0, 0.0], None, False, True, "no z_G input", [0.0, 0.0], None)
        assert log.nonfinite_messages["/estimate"] == 0  # unknown, not a measured NaN
        log.estimate(0.001, [math.nan, 0.0], None, False, True, "", [0.0, 0.0], None)
        assert log.nonfinite_messages["/estimate"] == 1
    (_, message), _ = read_run_log(tmp_path / "run.mcap")["/estimate"]
    assert message["valve_axis_base"] == [None, None, None]
    assert message["n_std"] == [None, None]
    assert message["alarm_reason"] == "no z_G input"


def test_writer_rejects_misuse(tmp_path):
    log = RunLogWriter(tmp_path / "run.mcap")
    with pytest.raises(ValueError, match="JSON Schema object"):
        log.register("/x", "bad", {"type": "array"})
    log.register("/x", "test.X", {"type": "object", "properties": {}})
    with pytest.raises(ValueError, match="already registered"):
        log.register("/x", "test.X", {"type": "object", "properties": {}})
    with pytest.raises(ValueError, match="other content"):
        log.register("/z", "test.X", {"type": "object", "properties": {}, "title": "other"})
    with pytest.raises(KeyError, match="not registered"):
        log.write("/y", 0.0, {})
    with pytest.raises(ValueError, match=">= 0"):
        log.write("/x", -1.0, {})
    with pytest.raises(ValueError, match="NaN"):
        log.write("/x", math.nan, {})
    with pytest.raises(TypeError, match="cannot log"):
        log.write("/x", 0.0, {"obj": object()})
    log.write_config({"a": 1})
    with pytest.raises(ValueError, match="already written"):
        log.write_config({"a": 2})
    log.close()
    log.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        log.write("/x", 1.0, {})
    assert read_run_log(tmp_path / "run.mcap").config == {"a": 1}


def _messages(run, topic="/tick"):
    return [m["t"] for _, m in run.get(topic, [])]


def test_unfinished_file_holds_everything_up_to_the_last_flush(tmp_path):
    """While the writer is open, the file on disk is readable up to ≤ flush_interval_s ago."""
    path = tmp_path / "open.mcap"
    log = open_closed_loop_log(path, config={"run": 1})
    q = np.zeros(7)
    for k in range(1234):
        t = k * PERIOD_S
        log.tick(t, q, q, q, q, True, "solved", 10.0)
        log.wrench(t, np.zeros(6), k, True)
        run = read_run_log(path) if k in (0, 57, 400, 1233) else None
        if run is not None:
            assert not run.complete
            assert run.stop_reason
            ticks = _messages(run)
            assert ticks == [i * PERIOD_S for i in range(len(ticks))]  # a clean prefix
            lost_s = t - (ticks[-1] if ticks else 0.0)
            assert lost_s <= FLUSH_S + 1e-9, (k, lost_s)
    log.close()
    assert len(read_run_log(path)["/tick"]) == 1234


def test_truncated_or_corrupted_file_reads_a_clean_prefix(tmp_path):
    path = tmp_path / "run.mcap"
    with open_closed_loop_log(path, config={"run": 1}, chunk_size=8192) as log:
        q = np.zeros(7)
        for k in range(800):
            log.tick(k * PERIOD_S, q + k, q, q, q, True, "solved", 10.0)
    data = path.read_bytes()
    previous = -1
    for frac in (0.0, 0.01, 0.2, 0.5, 0.77, 0.9, 0.99, 0.999):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[: int(frac * len(data))])
        run = read_run_log(cut)
        assert not run.complete
        ticks = _messages(run)
        assert ticks == [i * PERIOD_S for i in range(len(ticks))]
        assert len(ticks) >= previous
        previous = len(ticks)
    assert previous == 800  # the cut at 99.9 % only hits the summary/footer
    # Zeros in the compressed records of the middle chunk (found from the summary's chunk
    # index: the byte middle of the file may fall between chunks, on an index record).
    with path.open("rb") as handle:
        chunks = sorted(
            make_reader(handle).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset
        )
    middle = chunks[len(chunks) // 2]
    at = middle.chunk_start_offset + middle.chunk_length // 2
    broken = bytearray(data)
    broken[at : at + 64] = bytes(64)
    (tmp_path / "broken.mcap").write_bytes(bytes(broken))
    run = read_run_log(tmp_path / "broken.mcap")
    ticks = _messages(run)
    assert not run.complete
    assert 0 < len(ticks) < 800
    assert ticks == [i * PERIOD_S for i in range(len(ticks))]


def test_repair_rewrites_a_truncated_file_as_a_finished_one(tmp_path):
    path = tmp_path / "run.mcap"
    with open_closed_loop_log(path, config={"run": 2}) as log:
        q = np.zeros(7)
        for k in range(500):
            log.tick(k * PERIOD_S, q, q, q, q, True, "solved", 10.0)
            log.wrench(k * PERIOD_S, np.full(6, k), k, True)
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])
    cut = read_run_log(tmp_path / "cut.mcap")
    repaired = tmp_path / "repaired.mcap"
    assert repair_run_log(tmp_path / "cut.mcap", repaired) == cut
    again = read_run_log(repaired)
    assert again.complete
    assert cut.schemas.items() <= again.schemas.items()  # plus /event for the note
    assert again.schema_names["/tick"] == "align_ctrl.Tick"
    for topic in ("/tick", "/wrench", CONFIG_TOPIC):
        assert again[topic] == cut[topic]
    ((_, event),) = again["/event"]
    assert event["level"] == 3  # foxglove.Log WARNING
    assert "repaired" in event["message"]
    assert event["text"] == event["message"]  # the former field name still reads
    assert set(event) == {"timestamp", "level", "message", "name", "file", "line"}
    with pytest.raises(ValueError, match="different destination"):
        repair_run_log(repaired, repaired)


# ---------------------------------------------------------------------------------------------
# A real process, killed: writes a closed-loop log at 1 kHz of log time.

_CHILD = textwrap.dedent(
    """
    import os, sys, time
    import numpy as np
    from align_ctrl.runlog import open_closed_loop_log

    path, n_ticks, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    log = open_closed_loop_log(path, config={"mode": mode})
    q = np.linspace(0.0, 1.0, 7)
    start = time.perf_counter()
    k = 0
    def tick(k):
        t = k * 1e-3
        log.tick(t, q + t, q, q, q, True, "solved", 12.5)
        log.wrench(t, np.full(6, t), k, True)
        log.truth(t, [0.01, 0.02], 0.022, [0.0, 0.0, 0.0], 0.5 * t)
        if mode == "paced":  # real time: sleep to the next 1 ms deadline
            time.sleep(max(0.0, start + (k + 1) * 1e-3 - time.perf_counter()))
    for k in range(n_ticks):
        tick(k)
    if mode == "exit":
        os._exit(0)
    print(n_ticks, flush=True)
    k = n_ticks
    while mode == "paced":  # keeps logging until killed
        tick(k)
        k += 1
    time.sleep(60)
    """
)


def _run_child(path: Path, n_ticks: int, mode: str) -> int:
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path), str(n_ticks), mode],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        if mode == "exit":
            return proc.wait(timeout=30)
        assert proc.stdout.readline().strip() == str(n_ticks)
        os.kill(proc.pid, signal.SIGKILL)
        return proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()


@pytest.mark.parametrize(("mode", "n_ticks"), [("sigkill", 2000), ("exit", 2000), ("paced", 1500)])
def test_killed_writer_loses_at_most_one_flush_interval(tmp_path, mode, n_ticks):
    path = tmp_path / f"{mode}.mcap"
    code = _run_child(path, n_ticks, mode)
    assert code == (0 if mode == "exit" else -signal.SIGKILL)
    run = read_run_log(path)
    assert not run.complete
    assert run.stop_reason
    assert run.config == {"mode": mode}
    last_written_s = (n_ticks - 1) * PERIOD_S  # at least this much had been written
    for topic in ("/tick", "/wrench", "/truth"):
        ticks = _messages(run, topic)
        assert ticks == [i * PERIOD_S for i in range(len(ticks))], topic  # clean prefix
        lost_s = last_written_s - ticks[-1]
        if mode == "paced":  # killed while writing: maybe inside a flush, one tick more
            assert lost_s <= FLUSH_S + PERIOD_S + 1e-9, (topic, lost_s)
        else:  # killed (or exited) between writes: exactly the unflushed tail is gone
            assert 0.0 <= lost_s < FLUSH_S, (topic, lost_s)
    sequences = [m["sequence"] for _, m in run["/wrench"]]
    assert sequences == list(range(len(sequences)))


# ---------------------------------------------------------------------------------------------
# Events in Foxglove's Log schema (docs.foxglove.dev: message schemas, "Log"), so that the Log
# panel lists them: schema name foxglove.Log; timestamp {sec, nsec}; level UNKNOWN 0, DEBUG 1,
# INFO 2, WARNING 3, ERROR 4, FATAL 5; message, name, file (strings); line (uint32).

FOXGLOVE_LOG_FIELDS = {"timestamp", "level", "message", "name", "file", "line"}
FOXGLOVE_LEVELS = {"UNKNOWN": 0, "DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}


def test_event_schema_is_foxglove_log():
    assert EVENT_SCHEMA["title"] == "foxglove.Log"
    assert set(EVENT_SCHEMA["properties"]) == FOXGLOVE_LOG_FIELDS
    assert set(EVENT_SCHEMA["required"]) == FOXGLOVE_LOG_FIELDS
    stamp = EVENT_SCHEMA["properties"]["timestamp"]
    assert stamp["type"] == "object"
    assert set(stamp["properties"]) == {"sec", "nsec"}
    assert {p["type"] for p in stamp["properties"].values()} == {"integer"}
    level = EVENT_SCHEMA["properties"]["level"]
    assert level["type"] == "integer"
    assert {c["title"]: c["const"] for c in level["oneOf"]} == FOXGLOVE_LEVELS
    for name in ("message", "name", "file"):
        assert EVENT_SCHEMA["properties"][name]["type"] == "string"
    assert EVENT_SCHEMA["properties"]["line"]["type"] == "integer"


@pytest.mark.parametrize(
    ("level", "number"),
    [("debug", 1), ("info", 2), ("warning", 3), ("error", 4), ("fatal", 5)],
    ids=["debug", "info", "warning", "error", "fatal"],
)
def test_events_are_written_as_foxglove_log_messages(tmp_path, level, number):
    path = tmp_path / "run.mcap"
    with open_closed_loop_log(path) as log:
        log.event(12.000000345, level, "supervisor: torque limit")
    run = read_run_log(path)
    assert run.schema_names["/event"] == "foxglove.Log"
    ((t_s, message),) = run["/event"]
    assert t_s == pytest.approx(12.000000345, abs=1e-9)
    assert json.loads(json.dumps(message)) == {
        "timestamp": {"sec": 12, "nsec": 345},
        "level": number,
        "message": "supervisor: torque limit",
        "name": "align-ctrl",
        "file": "",
        "line": 0,
    }
    assert schema_errors(EVENT_SCHEMA, message) == []
    # readers of the former align_ctrl.Event keep working
    assert message["text"] == "supervisor: torque limit"
    assert message["t"] == pytest.approx(12.000000345, abs=1e-9)
    assert message["level_name"] == level


def test_unknown_event_level_is_refused(tmp_path):
    with (
        open_closed_loop_log(tmp_path / "run.mcap") as log,
        pytest.raises(ValueError, match="level"),
    ):
        log.event(0.0, "loud", "x")
