"""The run log's topics (docs/runlog.md): the closed loop's JSON Schemas, as Foxglove's reader
accepts them (one type per field: NaN is written as ``null`` but declared ``"number"``), and
its events as ``foxglove.Log`` messages (:func:`log_message`, read back as :class:`LogEvent`).
"""

from __future__ import annotations

from typing import Any

NS_PER_S = 1_000_000_000


def _vector(size: int, description: str) -> dict[str, Any]:
    vector = {"type": "array", "items": {"type": "number"}, "minItems": size, "maxItems": size}
    return vector | {"description": description}


def _object(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    """A Foxglove-compatible JSON Schema object; every listed property is required."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": True,
    }


def _typed(kind: str, description: str) -> dict[str, Any]:
    return {"type": kind, "description": description}


_T = _typed("number", "time, s (the message's log time in seconds)")
_NULL = " null where the value was NaN or infinite."
# Events are Foxglove's foxglove.Log messages (docs.foxglove.dev, "Log" message schema), so
# Foxglove's Log panel shows them: the schema name must be exactly "foxglove.Log".
EVENT_SCHEMA_NAME = "foxglove.Log"
LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
EVENT_LEVELS = ("debug", "info", "warning", "error", "fatal")  # what event() accepts
_EVENT_NAME = "align-ctrl"  # the Log's process or node name
EVENT_SCHEMA = _object(
    EVENT_SCHEMA_NAME,
    "Supervisor decisions, stop reasons and other discrete events (Foxglove Log).",
    {
        "timestamp": {
            "type": "object",
            "title": "time",
            "description": "time of the event: whole seconds and nanoseconds (the log time)",
            "properties": {
                "sec": {"type": "integer", "minimum": 0, "description": "s"},
                "nsec": _typed("integer", "ns, below one second")
                | {"minimum": 0, "maximum": NS_PER_S - 1},
            },
            "required": ["sec", "nsec"],
        },
        "level": {
            "type": "integer",
            "title": "foxglove.LogLevel",
            "description": "severity: "
            + ", ".join(f"{v} {k.upper()}" for k, v in LOG_LEVELS.items()),
            "oneOf": [{"title": k.upper(), "const": v} for k, v in LOG_LEVELS.items()],
        },
        "message": _typed("string", "human-readable event or stop reason"),
        "name": _typed("string", "process or node name"),
        "file": _typed("string", "source file ('' when not known)"),
        "line": {"type": "integer", "minimum": 0, "description": "line in the file (0: not known)"},
    },
)
# The closed loop's topics; the fields after ``t`` are, in order, the arguments of the
# ClosedLoopLogWriter method of the topic's name.
CLOSED_LOOP_TOPICS: dict[str, dict[str, Any]] = {
    "/tick": _object(
        "align_ctrl.Tick",
        "One control tick: joint state, joint reference and the QP's outcome." + _NULL,
        {
            "t": _T,
            "q": _vector(7, "measured joint positions q1..q7, rad"),
            "dq": _vector(7, "measured joint velocities, rad/s"),
            "q_ref": _vector(7, "joint position reference sent to the arm, rad"),
            "dq_ref": _vector(7, "joint velocity reference sent to the arm, rad/s"),
            "qp_ok": _typed("boolean", "the QP returned a usable solution"),
            "qp_status": _typed("string", "solver status text (e.g. 'solved')"),
            "tick_cost_us": _typed("number", "compute time of this tick, µs (wall clock)"),
        },
    ),
    "/wrench": _object(
        "align_ctrl.Wrench",
        "One force/torque sensor sample under the valve, in the sensor frame {S}." + _NULL,
        {
            "t": _T,
            "wrench_sensor": _vector(6, "(f_x, f_y, f_z) in N, then (τ_x, τ_y, τ_z) in N·m, {S}"),
            "sequence": _typed("integer", "sensor's sample counter (≥ 0)"),
            "valid": _typed("boolean", "the sample passed the driver's checks"),
        },
    ),
    "/estimate": _object(
        "align_ctrl.Estimate",
        "Output of the online misalignment estimator." + _NULL,
        {
            "t": _T,
            "n_valve": _vector(2, "estimated misalignment (n1, n2) in the valve frame {V}, 1"),
            "n_std": _vector(2, "standard deviation of n1 and n2, 1"),
            "ready": _typed("boolean", "estimate accurate enough to act on"),
            "alarm": _typed("boolean", "residual monitor or input check tripped"),
            "alarm_reason": _typed("string", "why the alarm is raised, or ''"),
            "torque_bias": _vector(2, "estimated untared sensor torque bias (τ_x, τ_y), N·m"),
            "valve_axis_base": _vector(3, "estimated valve axis, unit vector in the base frame"),
        },
    ),
    "/truth": _object(
        "align_ctrl.Truth",
        "Plant truth of the simulation, for evaluation only (never fed to the controller)." + _NULL,
        {
            "t": _T,
            "n_true": _vector(2, "true misalignment (n1, n2) in the valve frame {V}, 1"),
            "tilt_true_rad": _typed(
                "number", "true angle between gripper and valve axes, atan|n|, rad"
            ),
            "lateral_offset_m": _vector(3, "true gripper centre p_G in the valve frame {V}, m"),
            "alpha_rad": _typed("number", "valve angle α, unwrapped, rad"),
        },
    ),
    "/sensing": _object(
        "align_ctrl.Sensing",
        "What the robot itself senses, recorded for sensing away from the valve: the joint"
        " torques the arm reports and, where the world has one, the F/T between bracelet and"
        " gripper (untared)." + _NULL,
        {
            "t": _T,
            "tau_joints_Nm": _vector(7, "joint torques as the arm reports them, joints 1-7, N·m"),
            "wrist_wrench_gripper": _vector(
                6, "wrist F/T: f (N) then τ (N·m) about the gripper flange, gripper frame"
            ),
        },
    ),
    "/event": EVENT_SCHEMA,
}
CONFIG_TOPIC = "/config"
CONFIG_SCHEMA = _object(
    "align_ctrl.Config",
    "The run configuration, written once (any JSON object; SI units inside).",
    {},
)


def log_message(t_s: float, level: str, text: str) -> dict[str, Any]:
    """The ``foxglove.Log`` message of an event at ``t_s`` (s, >= 0) of ``level``."""
    if level not in LOG_LEVELS:
        raise ValueError(f"event level must be one of {tuple(LOG_LEVELS)}; got {level!r}")
    sec, nsec = divmod(round(t_s * NS_PER_S), NS_PER_S)
    return {
        "timestamp": {"sec": sec, "nsec": nsec},
        "level": LOG_LEVELS[level],
        "message": str(text),
        "name": _EVENT_NAME,
        "file": "",
        "line": 0,
    }


class LogEvent(dict):
    """A ``foxglove.Log`` message as read back, with the unstored aliases ``m["t"]`` (s),
    ``m["text"]`` and ``m["level_name"]`` for readers of the former ``align_ctrl.Event``."""

    def __missing__(self, key: str) -> Any:
        if key == "t":
            stamp = self["timestamp"]
            return stamp["sec"] + stamp["nsec"] / NS_PER_S
        if key == "text":
            return self["message"]
        if key == "level_name":
            return {v: k for k, v in LOG_LEVELS.items()}.get(self.get("level"), "unknown")
        raise KeyError(key)
