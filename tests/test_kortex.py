"""The Kinova Gen3 ``kortex`` driver against a fake ``kortex_api``.

The fake provides exactly the names ``hw/kortex.py`` imports. Its messages accept only the
fields the real ones have (a typo in the driver fails here) and its BaseCyclic client is a
simple first-order "arm" that keeps continuous joint angles internally and reports them the
way the API does: degrees wrapped to [0, 360). It can be told to time out or answer late.
Nothing here has met a real arm.
"""

from __future__ import annotations

import math
import sys
import types
from typing import ClassVar

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from align_ctrl import registry
from align_ctrl.gen3 import JOINTS
from align_ctrl.signals import JointCommand
from hw.interfaces import DriverError, LifecycleState, create_arm
from hw.kortex import (
    CONTINUOUS_JOINTS,
    KORTEX_WHEEL,
    SERVO_ENABLE,
    KortexArm,
    joint_positions_rad,
    next_sequence,
    unwrap_rad,
    wrap_deg_360,
    wrap_rad_pi,
)

LOW_LEVEL, SINGLE_LEVEL = 3, 2
DT_S = 0.001


# --------------------------------------------------------------------------- fake messages


class _Message:
    """A protobuf-like message: only its declared fields can be set (AttributeError else)."""

    FIELDS: ClassVar[dict[str, object]] = {}

    def __init__(self) -> None:
        object.__setattr__(self, "set_fields", set())
        for name, default in self.FIELDS.items():
            object.__setattr__(self, name, default)  # scalars or None: immutable

    def __setattr__(self, name: str, value: object) -> None:
        if name not in self.FIELDS:
            raise AttributeError(f"{type(self).__name__} has no field {name!r}")
        self.set_fields.add(name)
        object.__setattr__(self, name, value)


class _Repeated(list):
    def __init__(self, element: type) -> None:
        super().__init__()
        self.element = element

    def add(self):
        self.append(self.element())
        return self[-1]


class ActuatorCommand(_Message):
    FIELDS: ClassVar[dict[str, object]] = {
        "command_id": 0,
        "flags": 0,
        "position": 0.0,
        "velocity": 0.0,
        "torque_joint": 0.0,
        "current_motor": 0.0,
    }


class Command(_Message):
    FIELDS: ClassVar[dict[str, object]] = {"frame_id": 0, "actuators": None, "interconnect": None}

    def __init__(self) -> None:
        super().__init__()
        object.__setattr__(self, "actuators", _Repeated(ActuatorCommand))


class ActuatorFeedback(_Message):
    FIELDS: ClassVar[dict[str, object]] = {
        "command_id": 0,
        "position": 0.0,
        "velocity": 0.0,
        "torque": 0.0,
    }


class Feedback(_Message):
    FIELDS: ClassVar[dict[str, object]] = {"frame_id": 0, "actuators": None}

    def __init__(self) -> None:
        super().__init__()
        object.__setattr__(self, "actuators", _Repeated(ActuatorFeedback))


class ServoingModeInformation(_Message):
    FIELDS: ClassVar[dict[str, object]] = {"servoing_mode": 0}


class CreateSessionInfo(_Message):
    FIELDS: ClassVar[dict[str, object]] = {
        "username": "",
        "password": "",
        "session_inactivity_timeout": 0,
        "connection_inactivity_timeout": 0,
    }


class RouterClientSendOptions:
    def __init__(self) -> None:
        self.andForget = False
        self.delay_ms = 0
        self.timeout_ms = 10000


# --------------------------------------------------------------------------- fake device


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class FakeGen3:
    """The device behind the fake API: continuous joint angles (deg) that move a fraction
    ``alpha`` of the way to each commanded position per Refresh (1 ms), along the short way
    round, since a wrapped command says nothing about turns."""

    def __init__(self, clock: FakeClock, start_deg, alpha: float = 1.0) -> None:
        self.clock = clock
        self.angle_deg = np.array(start_deg, dtype=np.float64)  # continuous, not wrapped
        self.velocity_deg = np.zeros(7)
        self.torque_Nm = np.linspace(-3.0, 3.0, 7)
        self.alpha = alpha
        self.n_actuators = 7
        self.mode = SINGLE_LEVEL
        self.events: list[tuple] = []
        self.commands: list[dict] = []  # snapshot of every Refresh's command
        self.timeout_next = 0  # this many Refresh calls raise TimeoutError
        self.late_by_s = 0.0  # each Refresh advances the clock by this much
        self.fail_connect = False
        self.fail_mode_change = False

    def feedback(self) -> Feedback:
        fb = Feedback()
        for i in range(self.n_actuators):
            a = fb.actuators.add()
            a.position = float(np.mod(self.angle_deg[i], 360.0))
            a.velocity = float(self.velocity_deg[i])
            a.torque = float(self.torque_Nm[i])
        return fb

    def refresh(self, command: Command, device_id: int, options: RouterClientSendOptions):
        self.events.append(("Refresh", command.frame_id))
        self.commands.append(
            {
                "frame_id": command.frame_id,
                "timeout_ms": options.timeout_ms,
                "device_id": device_id,
                "command_id": [a.command_id for a in command.actuators],
                "flags": [a.flags for a in command.actuators],
                "position": np.array([a.position for a in command.actuators]),
                "velocity": np.array([a.velocity for a in command.actuators]),
            }
        )
        if self.mode != LOW_LEVEL:
            raise RuntimeError("WRONG_SERVOING_MODE")
        self.clock.now += self.late_by_s
        if self.timeout_next > 0:
            self.timeout_next -= 1
            raise TimeoutError("timeout detected: BaseCyclicClient::Refresh")
        target = np.array([a.position for a in command.actuators])
        error = (target - np.mod(self.angle_deg, 360.0) + 180.0) % 360.0 - 180.0
        step = self.alpha * error
        self.angle_deg = self.angle_deg + step
        self.velocity_deg = step / DT_S
        return self.feedback()


def fake_kortex_api(device: FakeGen3) -> dict[str, types.ModuleType]:
    """Module objects for exactly the names hw/kortex.py imports, wired to ``device``."""

    class Transport:
        kind = "?"

        def __init__(self) -> None:
            self.connected_to = None

        def connect(self, ip: str, port: int) -> None:
            device.events.append((f"{self.kind}.connect", ip, port))
            if device.fail_connect:
                raise ConnectionRefusedError("no route to host")
            self.connected_to = (ip, port)

        def disconnect(self) -> None:
            device.events.append((f"{self.kind}.disconnect",))
            self.connected_to = None

    class TCPTransport(Transport):
        kind = "tcp"

    class UDPTransport(Transport):
        kind = "udp"

    class RouterClient:
        def __init__(self, transport, error_callback) -> None:
            assert callable(error_callback)
            self.transport = transport

    class SessionManager:
        def __init__(self, router: RouterClient) -> None:
            self.router = router

        def CreateSession(self, info: CreateSessionInfo) -> None:
            fields = {name: getattr(info, name) for name in info.FIELDS}
            device.events.append(("CreateSession", self.router.transport.kind, fields))

        def CloseSession(self, options: RouterClientSendOptions) -> None:
            device.events.append(("CloseSession", self.router.transport.kind))

    class BaseClient:
        def __init__(self, router: RouterClient) -> None:
            assert router.transport.kind == "tcp", "Base must go over TCP"

        def SetServoingMode(self, info: ServoingModeInformation) -> None:
            device.events.append(("SetServoingMode", info.servoing_mode))
            if device.fail_mode_change:
                raise RuntimeError("mode change refused")
            device.mode = info.servoing_mode

    class BaseCyclicClient:
        def __init__(self, router: RouterClient) -> None:
            assert router.transport.kind == "udp", "BaseCyclic must go over UDP"

        def RefreshFeedback(self) -> Feedback:
            device.events.append(("RefreshFeedback",))
            return device.feedback()

        def Refresh(self, command, deviceId=0, options=None):
            return device.refresh(command, deviceId, options)

    def module(name: str, **attrs: object) -> types.ModuleType:
        mod = types.ModuleType(name)
        mod.__dict__.update(attrs)
        return mod

    base_pb2 = module(
        "kortex_api.autogen.messages.Base_pb2",
        ServoingModeInformation=ServoingModeInformation,
        UNSPECIFIED_SERVOING_MODE=0,
        SINGLE_LEVEL_SERVOING=SINGLE_LEVEL,
        LOW_LEVEL_SERVOING=LOW_LEVEL,
        BYPASS_SERVOING=4,
    )
    cyclic_pb2 = module("kortex_api.autogen.messages.BaseCyclic_pb2", Command=Command)
    session_pb2 = module(
        "kortex_api.autogen.messages.Session_pb2", CreateSessionInfo=CreateSessionInfo
    )
    mods = {
        "kortex_api": module("kortex_api"),
        "kortex_api.TCPTransport": module("kortex_api.TCPTransport", TCPTransport=TCPTransport),
        "kortex_api.UDPTransport": module("kortex_api.UDPTransport", UDPTransport=UDPTransport),
        "kortex_api.RouterClient": module(
            "kortex_api.RouterClient",
            RouterClient=RouterClient,
            RouterClientSendOptions=RouterClientSendOptions,
        ),
        "kortex_api.SessionManager": module(
            "kortex_api.SessionManager", SessionManager=SessionManager
        ),
        "kortex_api.autogen": module("kortex_api.autogen"),
        "kortex_api.autogen.client_stubs": module("kortex_api.autogen.client_stubs"),
        "kortex_api.autogen.client_stubs.BaseClientRpc": module(
            "kortex_api.autogen.client_stubs.BaseClientRpc", BaseClient=BaseClient
        ),
        "kortex_api.autogen.client_stubs.BaseCyclicClientRpc": module(
            "kortex_api.autogen.client_stubs.BaseCyclicClientRpc",
            BaseCyclicClient=BaseCyclicClient,
        ),
        "kortex_api.autogen.messages": module(
            "kortex_api.autogen.messages",
            Base_pb2=base_pb2,
            BaseCyclic_pb2=cyclic_pb2,
            Session_pb2=session_pb2,
        ),
        "kortex_api.autogen.messages.Base_pb2": base_pb2,
        "kortex_api.autogen.messages.BaseCyclic_pb2": cyclic_pb2,
        "kortex_api.autogen.messages.Session_pb2": session_pb2,
    }
    for name, mod in mods.items():  # packages carry their children, as after a real import
        if "." in name:
            parent, _, child = name.rpartition(".")
            setattr(mods[parent], child, mod)
    return mods


# A pose with joints on both sides of the 0/360 seam (continuous 1 at 359.5°, joint 3 at 0.2°,
# limited joint 4 at -130° = 230° as the API reports it).
START_DEG = (359.5, 15.0, 0.2, -130.0, 181.0, 55.0, 90.0)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def device(clock: FakeClock) -> FakeGen3:
    return FakeGen3(clock, START_DEG)


@pytest.fixture
def api(monkeypatch: pytest.MonkeyPatch, device: FakeGen3) -> None:
    for name, mod in fake_kortex_api(device).items():
        monkeypatch.setitem(sys.modules, name, mod)


@pytest.fixture
def arm(api: None, clock: FakeClock) -> KortexArm:
    return KortexArm(clock=clock, max_consecutive_timeouts=3)


def command(q, dq=None) -> JointCommand:
    q = np.asarray(q, dtype=np.float64)
    return JointCommand(t=0.0, q=q, dq=np.zeros(7) if dq is None else np.asarray(dq))


# --------------------------------------------------------------------------- pure functions


def test_wrap_deg_360_edges():
    got = wrap_deg_360([0.0, 360.0, -90.0, 720.5, -1e-15, 359.999, -360.0])
    np.testing.assert_allclose(got, [0.0, 0.0, 270.0, 0.5, 0.0, 359.999, 0.0], atol=1e-12)
    assert np.all((got >= 0.0) & (got < 360.0))


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_functions_stay_in_range_and_keep_the_angle(angle):
    deg = float(wrap_deg_360(angle))
    assert 0.0 <= deg < 360.0
    assert math.isclose(math.cos(math.radians(deg)), math.cos(math.radians(angle)), abs_tol=1e-9)
    rad = float(wrap_rad_pi(angle))
    assert -math.pi < rad <= math.pi
    assert math.isclose(math.sin(rad), math.sin(angle), abs_tol=1e-9)
    assert math.isclose(math.cos(rad), math.cos(angle), abs_tol=1e-9)


def test_wrap_rad_pi_keeps_pi_and_maps_minus_pi_to_pi():
    assert float(wrap_rad_pi(math.pi)) == math.pi
    assert float(wrap_rad_pi(-math.pi)) == pytest.approx(math.pi)


def test_unwrap_picks_the_turn_nearest_the_previous_angle():
    assert float(unwrap_rad(-3.1, 3.1)) == pytest.approx(2 * math.pi - 3.1)
    assert float(unwrap_rad(0.1, 4 * math.pi - 0.05)) == pytest.approx(4 * math.pi + 0.1)


def test_joint_positions_unwrap_only_continuous_joints():
    assert CONTINUOUS_JOINTS.tolist() == [j.continuous for j in JOINTS]
    assert CONTINUOUS_JOINTS.tolist() == [True, False, True, False, True, False, True]
    first = joint_positions_rad([359.0] * 7, None)
    np.testing.assert_allclose(first, np.radians(-1.0))  # (-π, π] without history
    previous = np.full(7, np.radians(179.0))
    got = joint_positions_rad([181.0] * 7, previous)
    expected = np.where(CONTINUOUS_JOINTS, np.radians(181.0), np.radians(-179.0))
    np.testing.assert_allclose(got, expected)


def test_next_sequence_wraps_at_16_bits():
    assert next_sequence(0) == 1
    assert next_sequence(65534) == 65535
    assert next_sequence(65535) == 0


# --------------------------------------------------------------------------- import & options


def test_missing_kortex_api_raises_driver_error_with_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "kortex_api", None)  # makes `import kortex_api` fail
    with pytest.raises(DriverError) as info:
        KortexArm()
    message = str(info.value)
    assert KORTEX_WHEEL in message
    assert "artifactory.kinovaapps.com" in message
    assert "--no-deps" in message
    assert "protobuf==3.5.1" in message
    assert "protobuf>=3.20,<3.21" in message
    assert "MutableMapping" in message
    assert isinstance(info.value.__cause__, ImportError)


def test_kortex_api_that_fails_to_import_raises_driver_error(monkeypatch, tmp_path):
    """The real failure on Python >= 3.10 with protobuf 3.5.1: AttributeError at import."""
    package = tmp_path / "kortex_api"
    package.mkdir()
    (package / "__init__.py").write_text("import collections\ncollections.MutableMapping\n")
    (package / "TCPTransport.py").write_text("TCPTransport = object\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in [m for m in sys.modules if m == "kortex_api" or m.startswith("kortex_api.")]:
        monkeypatch.delitem(sys.modules, name)
    with pytest.raises(DriverError, match=r"AttributeError.*MutableMapping") as info:
        KortexArm()
    assert "--no-deps" in str(info.value)
    assert isinstance(info.value.__cause__, AttributeError)


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("ip", "not-an-ip"),
        ("ip", 192),
        ("username", ""),
        ("tcp_port", 0),
        ("udp_port", 70000),
        ("udp_port", 10000),  # same as tcp_port
        ("tcp_port", True),
        ("session_inactivity_timeout_ms", 0),
        ("connection_inactivity_timeout_ms", 2.5),
        ("refresh_timeout_ms", 0),
        ("refresh_timeout_ms", 5000),
        ("max_consecutive_timeouts", 0),
        ("torque_sign", 2.0),
        ("clock", 3.0),
    ],
)
def test_invalid_option_names_itself(api, option, value):
    with pytest.raises(ValueError, match=option):
        KortexArm(**{option: value})


def test_registered_under_kortex(api):
    assert "kortex" in registry.names("arm")
    assert isinstance(create_arm("kortex", ip="10.0.0.7"), KortexArm)


def test_the_configured_arm_options_reach_the_driver(api, device):
    from align_ctrl.assembly import open_devices
    from align_ctrl.config import AlignConfig

    config = AlignConfig().overlay(
        {
            "hardware.arm": "kortex",
            "hardware.arm_options": {"ip": "10.1.2.3", "udp_port": 11001},
            "hardware.sensor": "netft-udp",
            "hardware.sensor_options": {"host": "192.0.2.1"},
            "hardware.sensor_rpy_deg": [0.0, 0.0, 0.0],
        }
    )
    devices = open_devices(config)
    try:
        assert isinstance(devices.arm, KortexArm)
        assert devices.world is None  # a real arm: no world is built
        devices.arm.connect()
        assert ("udp.connect", "10.1.2.3", 11001) in device.events
    finally:
        devices.close()


# --------------------------------------------------------------------------- connection & modes


def test_connect_opens_both_sessions_with_the_options(api, device, clock):
    arm = KortexArm(
        ip="10.1.2.3",
        username="op",
        password="pw",
        tcp_port=11000,
        udp_port=11001,
        session_inactivity_timeout_ms=60000,
        connection_inactivity_timeout_ms=1500,
        clock=clock,
    )
    assert device.events == []  # construction does not touch the network
    arm.connect()
    arm.connect()  # idempotent
    session = {
        "username": "op",
        "password": "pw",
        "session_inactivity_timeout": 60000,
        "connection_inactivity_timeout": 1500,
    }
    assert device.events == [
        ("tcp.connect", "10.1.2.3", 11000),
        ("CreateSession", "tcp", session),
        ("udp.connect", "10.1.2.3", 11001),
        ("CreateSession", "udp", session),
    ]
    assert arm.connected


def test_connect_failure_is_a_driver_error_and_cleans_up(api, device, clock):
    device.fail_connect = True
    arm = KortexArm(clock=clock)
    with pytest.raises(DriverError, match=r"192\.168\.1\.10.*ConnectionRefusedError"):
        arm.start_servoing()
    assert ("tcp.disconnect",) in device.events
    assert not arm.connected


def test_start_servoing_prefills_measured_positions_and_sets_low_level(arm, device):
    arm.start_servoing()
    names = [e[0] for e in device.events]
    assert names.index("RefreshFeedback") < names.index("SetServoingMode") < names.index("Refresh")
    assert [e for e in device.events if e[0] == "SetServoingMode"] == [
        ("SetServoingMode", LOW_LEVEL)
    ]
    first = device.commands[0]
    measured_deg = np.mod(np.array(START_DEG), 360.0)
    np.testing.assert_array_equal(first["position"], measured_deg)  # exactly: no jump
    np.testing.assert_array_equal(first["velocity"], np.zeros(7))
    assert first["flags"] == [SERVO_ENABLE] * 7
    assert first["timeout_ms"] == 3
    assert first["device_id"] == 0
    # nothing moved, and the state reads back the start pose in radians
    np.testing.assert_allclose(np.mod(device.angle_deg, 360.0), measured_deg, atol=1e-12)
    state = arm.read()
    np.testing.assert_allclose(state.q, wrap_rad_pi(np.radians(START_DEG)), atol=1e-12)
    assert state.q[0] == pytest.approx(np.radians(-0.5))  # joint 1 at 359.5° reads -0.5°
    assert state.q[3] == pytest.approx(np.radians(-130.0))  # limited joint 4 stays in (-π, π]
    assert arm.commands_sent == 1
    assert not arm.faulted


def test_start_servoing_refuses_an_arm_with_six_actuators(arm, device):
    device.n_actuators = 6
    with pytest.raises(DriverError, match="6 actuators"):
        arm.start_servoing()
    assert not any(e[0] == "SetServoingMode" for e in device.events)


def test_mode_change_refused_is_a_driver_error(arm, device):
    device.fail_mode_change = True
    with pytest.raises(DriverError, match="LOW_LEVEL_SERVOING"):
        arm.start_servoing()
    assert not arm.servoing


def test_read_before_start_reads_feedback_only_and_write_is_a_driver_error(arm, device):
    # A dry run reads the arm without servoing: RefreshFeedback, no mode change, no command.
    state = arm.read()
    assert state.q.shape == (7,)
    assert np.all(np.isfinite(state.q))
    assert not any(e[0] == "SetServoingMode" for e in device.events)
    assert arm.commands_sent == 0
    with pytest.raises(DriverError, match="start_servoing"):
        arm.write(command(np.zeros(7)))


def test_stop_servoing_returns_to_single_level(arm, device):
    arm.start_servoing()
    arm.stop_servoing()
    arm.stop_servoing()  # no-op the second time
    modes = [e[1] for e in device.events if e[0] == "SetServoingMode"]
    assert modes == [LOW_LEVEL, SINGLE_LEVEL]
    assert device.mode == SINGLE_LEVEL
    with pytest.raises(DriverError):
        arm.write(command(arm.read().q))


def test_close_is_idempotent_and_leaves_low_level_first(arm, device):
    arm.start_servoing()
    arm.close()
    arm.close()
    teardown = [e for e in device.events if e[0] in {"SetServoingMode", "CloseSession"}][1:]
    teardown += [e for e in device.events if e[0].endswith("disconnect")]
    assert teardown == [
        ("SetServoingMode", SINGLE_LEVEL),
        ("CloseSession", "udp"),
        ("CloseSession", "tcp"),
        ("udp.disconnect",),
        ("tcp.disconnect",),
    ]
    assert not arm.connected
    with pytest.raises(DriverError, match="closed"):
        arm.start_servoing()


def test_the_lifecycle_maps_onto_sessions_and_servoing_modes(arm, device):
    with pytest.raises(DriverError, match=r"unconfigured: call configure\(\) first"):
        arm.activate()
    assert device.events == []
    arm.configure()  # sessions only: no mode change, no command
    assert arm.state is LifecycleState.INACTIVE
    assert arm.connected
    assert not any(e[0] == "SetServoingMode" for e in device.events)
    arm.activate()
    assert arm.state is LifecycleState.ACTIVE
    assert device.mode == LOW_LEVEL
    arm.deactivate()
    assert arm.state is LifecycleState.INACTIVE
    assert device.mode == SINGLE_LEVEL
    arm.cleanup()
    assert arm.state is LifecycleState.UNCONFIGURED
    assert not arm.connected
    assert device.events[-1] == ("tcp.disconnect",)


def test_a_refused_return_to_single_level_is_the_error_state(arm, device):
    arm.configure()
    arm.activate()
    device.fail_mode_change = True
    with pytest.raises(DriverError, match="SINGLE_LEVEL_SERVOING"):
        arm.deactivate()
    assert arm.state is LifecycleState.ERROR  # the arm may still be in low-level servoing
    assert arm.faulted
    assert "SINGLE_LEVEL_SERVOING" in arm.fault_reason
    with pytest.raises(DriverError):
        arm.write(command(arm.read().q))  # nothing goes out any more
    with pytest.raises(DriverError, match=r"state error .*recover\(\)"):
        arm.activate()
    arm.close()  # releases the sessions all the same
    assert arm.state is LifecycleState.FINALIZED
    assert ("tcp.disconnect",) in device.events


def test_a_dry_run_read_configures_and_never_activates(arm, device):
    arm.read()
    assert arm.state is LifecycleState.INACTIVE
    arm.stop_servoing()  # what the loop's end does: nothing to leave
    assert not any(e[0] == "SetServoingMode" for e in device.events)


def test_close_without_connecting_does_nothing(arm, device):
    arm.close()
    arm.close()
    assert device.events == []


def test_context_manager_closes(api, device, clock):
    with KortexArm(clock=clock) as arm:
        arm.start_servoing()
    assert device.mode == SINGLE_LEVEL
    assert ("tcp.disconnect",) in device.events


# --------------------------------------------------------------------------- per tick


def test_write_converts_to_wrapped_degrees_and_deg_per_s(arm, device):
    arm.start_servoing()
    q0 = arm.read().q
    q = q0 + np.array([0.02, -0.01, -0.01, 0.0, 0.03, 0.0, -0.02])
    dq = np.array([0.5, -0.25, 1.0, 0.0, -1.2, 0.1, 0.3])
    arm.write(command(q, dq))
    sent = device.commands[-1]
    np.testing.assert_allclose(sent["position"], np.mod(np.degrees(q), 360.0), atol=1e-12)
    np.testing.assert_allclose(sent["velocity"], np.degrees(dq), atol=1e-12)
    assert sent["position"][0] < 1.0  # joint 1: 359.5° + 1.15° crossed the seam -> 0.65°
    assert 359.0 < sent["position"][2] < 360.0  # joint 3: 0.2° - 0.57° -> 359.63°
    np.testing.assert_allclose(arm.read().q, q, atol=1e-12)  # read back, continuous
    assert arm.read().q[0] > 0.0 > q0[0]


def test_read_converts_velocity_and_torque(api, device, clock):
    device.alpha = 0.5
    arm = KortexArm(clock=clock, torque_sign=-1)
    arm.start_servoing()
    q = arm.read().q + 0.01
    clock.now = 123.456
    arm.write(command(q))
    state = arm.read()
    np.testing.assert_allclose(state.dq, np.radians(device.velocity_deg), rtol=1e-12)
    assert np.all(np.abs(state.dq - 0.5 * 0.01 / DT_S) < 1e-9)  # moved half way in 1 ms
    np.testing.assert_allclose(state.tau, -device.torque_Nm, rtol=1e-12)
    assert state.t == 123.456


def test_frame_and_command_ids_increment(arm, device):
    arm.start_servoing()
    q = arm.read().q
    for _ in range(5):
        arm.write(command(q))
    frames = [c["frame_id"] for c in device.commands]
    assert frames == [1, 2, 3, 4, 5, 6]
    for c in device.commands:
        assert c["command_id"] == [c["frame_id"] & 0xFFFF] * 7
    assert arm.frame_id == 6
    assert arm.commands_sent == 6


def test_timeouts_are_counted_and_fault_after_the_limit(arm, device, clock):
    arm.start_servoing()
    good = arm.read()
    q = good.q
    clock.now += 1.0
    device.timeout_next = 2
    arm.write(command(q))
    arm.write(command(q))  # two in a row: below the limit of 3
    assert arm.refresh_timeouts == 2
    assert arm.consecutive_failures == 2
    assert not arm.faulted
    assert arm.read() is good  # stale state, with its old time stamp
    arm.write(command(q))  # recovers: the streak resets
    assert arm.consecutive_failures == 0
    assert arm.read().t == clock.now
    device.timeout_next = 3
    for _ in range(3):
        arm.write(command(q))  # never raises
    assert arm.faulted
    assert "3 failed or late" in arm.fault_reason
    assert "TimeoutError" in arm.fault_reason
    assert arm.refresh_timeouts == 5
    arm.write(command(q))  # latched: a good reply does not clear it
    assert arm.faulted
    assert arm.commands_sent == 1 + 7


def test_late_replies_count_towards_the_watchdog(arm, device):
    arm.start_servoing()
    q = arm.read().q
    device.late_by_s = 0.004  # 4 ms > refresh_timeout_ms = 3
    for _ in range(2):
        arm.write(command(q))
    assert arm.late_replies == 2
    assert not arm.faulted
    arm.write(command(q))
    assert arm.faulted
    assert "4.0 ms > 3 ms" in arm.fault_reason
    assert arm.refresh_timeouts == 0


def test_restart_clears_the_fault(arm, device):
    arm.start_servoing()
    device.timeout_next = 3
    for _ in range(3):
        arm.write(command(arm.read().q))
    assert arm.faulted
    arm.stop_servoing()
    arm.start_servoing()
    assert not arm.faulted
    assert arm.fault_reason == ""
    assert arm.refresh_timeouts == 0


def test_restart_continues_the_unwrapped_angle(arm, device):
    arm.start_servoing()
    q = arm.read().q.copy()
    q[0] += 2 * math.pi + 0.1  # joint 1: a turn and a bit, in small steps
    for s in np.linspace(0.0, 1.0, 50)[1:]:
        arm.write(command(arm.read().q * (1 - s) + q * s))
    arm.stop_servoing()
    device.angle_deg[0] += 20.0  # moved under the arm's own control meanwhile
    arm.start_servoing()
    assert arm.read().q[0] == pytest.approx(q[0] + math.radians(20.0), abs=1e-9)


def test_non_finite_reference_is_not_sent(arm, device):
    arm.start_servoing()
    q = arm.read().q
    arm.write(command(q + 0.01, np.full(7, 0.1)))
    held = device.commands[-1]["position"]
    bad = q.copy()
    bad[4] = np.nan
    arm.write(command(bad, np.full(7, 0.1)))  # does not raise
    assert arm.faulted
    assert "non-finite" in arm.fault_reason
    np.testing.assert_array_equal(device.commands[-1]["position"], held)
    np.testing.assert_array_equal(device.commands[-1]["velocity"], np.zeros(7))


def test_wrong_shape_is_a_value_error(arm):
    arm.start_servoing()
    with pytest.raises(ValueError, match=r"\(7,\)"):
        arm.write(command(np.zeros(6), np.zeros(6)))


# --------------------------------------------------------------------------- seam round trip


@settings(max_examples=25)
@given(
    start_deg=st.lists(st.floats(-720.0, 720.0), min_size=7, max_size=7),
    amplitude=st.floats(2 * math.pi + 0.5, 3 * 2 * math.pi),
    cycles=st.integers(2, 3),
    phase=st.floats(0.0, 2 * math.pi),
)
def test_trajectory_across_the_seam_round_trips(start_deg, amplitude, cycles, phase):
    """Continuous joints sweep several turns back and forth (each sweep crosses the 0/360
    seam at least twice); limited joints wiggle inside their limits. Every command goes out
    in [0, 360) and every reading comes back as the commanded continuous angle."""
    clock = FakeClock()
    limits = np.array([min(abs(j.lower), abs(j.upper)) for j in JOINTS])
    start = np.where(CONTINUOUS_JOINTS, start_deg, np.clip(start_deg, -90.0, 90.0))
    device = FakeGen3(clock, start)
    with pytest.MonkeyPatch.context() as monkeypatch:
        for name, mod in fake_kortex_api(device).items():
            monkeypatch.setitem(sys.modules, name, mod)
        arm = KortexArm(clock=clock)
    arm.start_servoing()
    q0 = arm.read().q
    np.testing.assert_allclose(np.cos(q0), np.cos(np.radians(start)), atol=1e-12)

    n = 300  # ≤ 1.2 rad per tick, below the π the unwrapping needs
    s = np.linspace(0.0, 2 * math.pi * cycles, n)[:, None]
    sweep = np.sin(s + phase) - math.sin(phase)  # 0 at the start
    gain = np.where(CONTINUOUS_JOINTS, amplitude, 0.2)
    trajectory = q0 + gain * sweep
    assert np.all(np.abs(trajectory[:, ~CONTINUOUS_JOINTS]) < limits[~CONTINUOUS_JOINTS])
    turns = np.floor(trajectory[:, CONTINUOUS_JOINTS] / (2 * math.pi))
    assert np.all(np.count_nonzero(np.diff(turns, axis=0), axis=0) >= 3)  # seam crossings

    worst = 0.0
    for q in trajectory:
        arm.write(command(q))
        sent = device.commands[-1]["position"]
        assert np.all((sent >= 0.0) & (sent < 360.0))
        worst = max(worst, float(np.max(np.abs(arm.read().q - q))))
    assert worst < 1e-9
    assert not arm.faulted
