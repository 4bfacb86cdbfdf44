"""Kinova Gen3 driver: Kortex API low-level servoing (BaseCyclic ``Refresh`` at 1 kHz over UDP).

Registered as the ``kortex`` arm driver; ``kortex_api`` (Kinova's wheel, not on PyPI) is
imported when a :class:`KortexArm` is constructed (:data:`INSTALL_HINT`, docs/kortex.md).
Inside the project everything is SI and radians, joint 1 first; degrees exist only at the API
boundary, in names ending ``_deg``: the API takes and reports positions in degrees in
[0, 360) and velocities in deg/s; torques are N·m on both sides. Written against Kinova's
Python examples and API reference; tested against a fake ``kortex_api``, not on a real arm.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.gen3 import JOINTS
from align_ctrl.signals import JointCommand, JointState
from hw.interfaces import Arm, DriverError, LifecycleState, read_only
from hw.kortex_options import KortexOptions

N_JOINTS = len(JOINTS)
"""Actuators of the Gen3 7-DoF; API index ``i`` (``Command.actuators[i]``,
``Feedback.actuators[i]``) is joint ``i + 1``, the same order as :class:`JointState`."""

CONTINUOUS_JOINTS: NDArray[np.bool_] = np.array([joint.continuous for joint in JOINTS])
"""True for the joints without position limits (joints 1, 3, 5, 7), in joint order."""

KORTEX_WHEEL = "kortex_api-2.6.0.post3-py3-none-any.whl"
KORTEX_WHEEL_URL = (
    "https://artifactory.kinovaapps.com/artifactory/generic-public/kortex/API/2.6.0/" + KORTEX_WHEEL
)
INSTALL_HINT = (
    "kortex_api is not on PyPI: download Kinova's wheel "
    f"{KORTEX_WHEEL} from {KORTEX_WHEEL_URL} and install it with "
    "`pip install 'protobuf>=3.20,<3.21' 'deprecated==1.2.7'` followed by "
    f"`pip install --no-deps {KORTEX_WHEEL}`. The wheel pins protobuf==3.5.1, which fails to "
    "import on Python >= 3.10 (\"module 'collections' has no attribute 'MutableMapping'\"); "
    "installing it with --no-deps next to protobuf 3.20 is Kinova's workaround (newer protobuf "
    "releases do not load the wheel's generated code either). See docs/kortex.md."
)

SEQUENCE_MASK = 0xFFFF
"""``frame_id`` and the sequence half (lower 16 bits) of ``command_id`` wrap at 65535 -> 0."""

SERVO_ENABLE = 0x1
"""``ActuatorCyclic.CommandFlags.SERVO_ENABLE``, the flag Kinova's low-level examples set."""


def wrap_deg_360(angle_deg: ArrayLike) -> NDArray[np.float64]:
    """Angle in degrees mapped into [0, 360), the range the Kortex API uses for positions
    (``np.mod`` of a tiny negative angle rounds to exactly 360.0: mapped to 0)."""
    wrapped = np.mod(np.asarray(angle_deg, dtype=np.float64), 360.0)
    return np.where(wrapped >= 360.0, 0.0, wrapped)


def wrap_rad_pi(angle_rad: ArrayLike) -> NDArray[np.float64]:
    """Angle in radians mapped into (-π, π]."""
    wrapped = math.pi - np.mod(math.pi - np.asarray(angle_rad, dtype=np.float64), math.tau)
    return np.where(wrapped <= -math.pi, wrapped + math.tau, wrapped)


def unwrap_rad(measured_rad: ArrayLike, previous_rad: ArrayLike) -> NDArray[np.float64]:
    """The angle equal to ``measured_rad`` modulo 2π that is nearest ``previous_rad`` (rad):
    continuous as long as the joint moved less than π between the two samples."""
    previous = np.asarray(previous_rad, dtype=np.float64)
    return previous + wrap_rad_pi(np.asarray(measured_rad, dtype=np.float64) - previous)


def joint_positions_rad(
    measured_deg: ArrayLike,
    previous_rad: ArrayLike | None,
    continuous: ArrayLike = CONTINUOUS_JOINTS,
) -> NDArray[np.float64]:
    """Joint positions (rad, joint order) from the API's positions ``measured_deg`` in [0, 360):
    limited joints (2, 4, 6) in (-π, π]; continuous ones (1, 3, 5, 7) unwrapped against
    ``previous_rad``, the previous result, so they stay continuous across the 0/360 seam."""
    measured_rad = wrap_rad_pi(np.deg2rad(measured_deg))
    if previous_rad is None:
        return measured_rad
    unwrapped = unwrap_rad(measured_rad, previous_rad)
    return np.where(np.asarray(continuous, dtype=bool), unwrapped, measured_rad)


def next_sequence(sequence: int) -> int:
    """The next ``frame_id`` / ``command_id`` sequence number: +1, wrapping 65535 -> 0."""
    return (sequence + 1) & SEQUENCE_MASK


def _import_kortex_api() -> Any:
    """The ``kortex_api`` names the driver uses, as attributes; any failure (missing,
    protobuf mismatch...) -> DriverError."""
    try:
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
        from kortex_api.autogen.messages import Base_pb2, BaseCyclic_pb2, Session_pb2
        from kortex_api.RouterClient import RouterClient, RouterClientSendOptions
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport
        from kortex_api.UDPTransport import UDPTransport
    except Exception as exc:  # ImportError, AttributeError (collections), TypeError (protobuf)
        raise DriverError(
            f"the kortex driver cannot import kortex_api ({type(exc).__name__}: {exc}). "
            + INSTALL_HINT
        ) from exc
    return SimpleNamespace(
        TCPTransport=TCPTransport,
        UDPTransport=UDPTransport,
        RouterClient=RouterClient,
        RouterClientSendOptions=RouterClientSendOptions,
        SessionManager=SessionManager,
        BaseClient=BaseClient,
        BaseCyclicClient=BaseCyclicClient,
        Base_pb2=Base_pb2,
        BaseCyclic_pb2=BaseCyclic_pb2,
        Session_pb2=Session_pb2,
    )


class KortexArm(Arm):
    """Kinova Gen3 7-DoF in low-level servoing, one BaseCyclic ``Refresh`` per control tick.

    Options: :class:`KortexOptions`; not from configuration: ``clock``, the time source for
    :attr:`JointState.t` and the late-reply check (s). Construction imports ``kortex_api`` (no
    network; the ``on_*`` steps say what each transition does). ``write()`` never raises for a
    communication problem: failures are counted and the watchdog latches :attr:`faulted`,
    which the loop polls every tick.
    """

    Options = KortexOptions

    def __init__(self, *, clock: Callable[[], float] = time.monotonic, **options: Any) -> None:
        self._o = KortexOptions(**options)
        if not callable(clock):
            raise ValueError(
                f"kortex option clock={clock!r} is invalid: give a callable returning seconds, "
                "e.g. time.monotonic"
            )
        self._clock = clock
        self._api = _import_kortex_api()

        self._tcp: Any = None
        self._udp = self._tcp_session = self._udp_session = None
        self._base = self._base_cyclic = self._send_options = self._command = None
        self._connected = False
        self._servoing = False  # the active state as a flag: write() and read() test it per tick
        self._q_rad: NDArray[np.float64] | None = None  # unwrapped positions, newest feedback
        self._state: JointState | None = None
        self._frame_id = self._consecutive_failures = self._refresh_timeouts = 0
        self._late_replies = self._commands_sent = 0
        self.router_errors: list[str] = []  # what the API's routers reported, newest last

    # Counters since activation; the watchdog's faults are the base class's faulted flag.
    refresh_timeouts = read_only("_refresh_timeouts", "``Refresh`` calls that raised.")
    late_replies = read_only("_late_replies", "Replies later than ``refresh_timeout_ms``.")
    commands_sent = read_only("_commands_sent", "``Refresh`` calls made, answered or not.")
    consecutive_failures = read_only("_consecutive_failures", "The watchdog's count.")
    frame_id = read_only("_frame_id", "``frame_id`` of the last command sent (16-bit sequence).")
    connected = read_only("_connected", "True while the TCP and UDP sessions are open.")
    servoing = read_only("_servoing", "True while active.")

    def connect(self) -> None:
        """``configure()`` unless already configured (idempotent; also while servoing)."""
        if self.state not in (LifecycleState.INACTIVE, LifecycleState.ACTIVE):
            self.configure()

    def on_configure(self) -> None:
        """Open the TCP (Base: sessions, servoing mode) and UDP (BaseCyclic) sessions."""
        api = self._api
        try:
            self._base = api.BaseClient(self._open("tcp", api.TCPTransport, self._o.tcp_port))
            udp_router = self._open("udp", api.UDPTransport, self._o.udp_port)
            self._base_cyclic = api.BaseCyclicClient(udp_router)
            options = api.RouterClientSendOptions()
            options.andForget = False
            options.delay_ms = 0
            options.timeout_ms = self._o.refresh_timeout_ms
            self._send_options = options
        except Exception as exc:
            self._release()
            raise DriverError(
                f"cannot connect to the Gen3 at {self._o.ip} (TCP {self._o.tcp_port}, UDP "
                f"{self._o.udp_port}) as {self._o.username!r}: "
                f"{type(exc).__name__}: {exc}. Check the cable, that this host has a static "
                "address on the arm's subnet (e.g. 192.168.1.11/24), and the credentials."
            ) from exc
        self._connected = True

    def _open(self, kind: str, transport_type: Any, port: int) -> Any:
        """Connect the ``kind`` ("tcp" or "udp") transport, open a session on it (each kept as
        soon as it exists, for the release) and return its router."""
        transport = transport_type()
        setattr(self, f"_{kind}", transport)
        router = self._api.RouterClient(transport, self._on_router_error)
        transport.connect(self._o.ip, port)
        session = self._api.SessionManager(router)
        setattr(self, f"_{kind}_session", session)
        info = self._api.Session_pb2.CreateSessionInfo()
        info.username, info.password = self._o.username, self._o.password
        info.session_inactivity_timeout = self._o.session_inactivity_timeout_ms
        info.connection_inactivity_timeout = self._o.connection_inactivity_timeout_ms
        session.CreateSession(info)
        return router

    def _on_router_error(self, *error: object) -> None:
        """RouterClient error callback: record, never raise (it runs in the API's thread)."""
        self.router_errors.append(" ".join(str(e) for e in error))

    def on_activate(self) -> None:
        """Pre-fill the command with the measured positions (the first frame commands where
        the arm is: nothing jumps), reset the counters, enter LOW_LEVEL_SERVOING and send it."""
        feedback = self._read_feedback(" before servoing")
        command = self._api.BaseCyclic_pb2.Command()
        for measured in feedback.actuators:
            actuator = command.actuators.add()
            actuator.flags = SERVO_ENABLE
            actuator.position = measured.position  # degrees, as measured: no jump
            actuator.velocity = 0.0
        self._command = command  # frame_id and command_id are set by each _refresh
        self._consecutive_failures = self._refresh_timeouts = 0
        self._late_replies = self._commands_sent = 0
        self._set_servoing_mode("LOW_LEVEL_SERVOING")
        self._servoing = True
        self._refresh()

    def on_deactivate(self) -> None:
        """Back to SINGLE_LEVEL_SERVOING: the arm's own controller holds the position (if
        refused, the driver is in the error state: the arm may still be in low level)."""
        self._servoing = False  # no write() goes out from here on, whatever the arm answers
        self._set_servoing_mode("SINGLE_LEVEL_SERVOING")

    def _set_servoing_mode(self, mode: str) -> None:
        info = self._api.Base_pb2.ServoingModeInformation()
        info.servoing_mode = getattr(self._api.Base_pb2, mode)
        try:
            self._base.SetServoingMode(info)
        except Exception as exc:
            raise DriverError(
                f"the Gen3 refused SetServoingMode({mode}): {type(exc).__name__}: {exc}"
            ) from exc

    def write(self, command: JointCommand) -> None:
        """Send this tick's references (``q`` in degrees wrapped to [0, 360), ``dq`` in deg/s)
        in one BaseCyclic ``Refresh``; its reply is kept for :meth:`read`. A non-finite
        reference is not sent: the last positions go again with zero velocity, fault latched."""
        if not self._servoing:
            raise DriverError(
                f"KortexArm.write() in state {self.state.value}: call activate() (or "
                "start_servoing()) first; writes are only sent while servoing"
            )
        q_rad, dq_rad = (np.asarray(v, dtype=np.float64) for v in (command.q, command.dq))
        if q_rad.shape != (N_JOINTS,) or dq_rad.shape != (N_JOINTS,):
            raise ValueError(
                f"JointCommand q and dq must have shape ({N_JOINTS},), got {q_rad.shape} and "
                f"{dq_rad.shape}"
            )
        actuators = self._command.actuators
        if np.all(np.isfinite(q_rad)) and np.all(np.isfinite(dq_rad)):
            position_deg = wrap_deg_360(np.rad2deg(q_rad))
            velocity_deg = np.rad2deg(dq_rad)
            for i in range(N_JOINTS):
                actuators[i].position = float(position_deg[i])
                actuators[i].velocity = float(velocity_deg[i])
        else:
            for actuator in actuators:
                actuator.velocity = 0.0
            self._latch_fault("non-finite joint reference; holding the last commanded position")
        self._refresh()

    def read(self) -> JointState:
        """The state from the newest feedback: ``q`` (rad; continuous joints unwrapped since
        start, limited ones in (-π, π]), ``dq`` (rad/s), ``tau`` (N·m, times ``torque_sign``),
        ``t`` = ``clock()`` when that feedback arrived (so a stale state shows its age).
        While not active (a dry run) each call connects if needed and reads the feedback with
        ``RefreshFeedback``, which commands nothing."""
        if not self._servoing:
            self.connect()
            self._read_feedback("")
        if self._state is None:
            raise DriverError("KortexArm.read(): no feedback yet")
        return self._state

    def _read_feedback(self, when: str) -> Any:
        """``RefreshFeedback``, checked (DriverError) and taken as the newest state."""
        try:
            feedback = self._base_cyclic.RefreshFeedback()
        except Exception as exc:
            raise DriverError(
                f"cannot read the Gen3's cyclic feedback{when}: {type(exc).__name__}: {exc}"
            ) from exc
        if len(feedback.actuators) != N_JOINTS:
            raise DriverError(
                f"the arm reports {len(feedback.actuators)} actuators, the kortex driver drives "
                f"a {N_JOINTS}-DoF Gen3"
            )
        self._receive(feedback, self._clock())
        return feedback

    def _refresh(self) -> None:
        """One ``Refresh`` with the current command; never raises."""
        self._frame_id = next_sequence(self._frame_id)
        command = self._command
        command.frame_id = self._frame_id
        for actuator in command.actuators:
            actuator.command_id = self._frame_id  # device-id half 0, as in Kinova's examples
        self._commands_sent += 1
        sent_at = self._clock()
        try:
            feedback = self._base_cyclic.Refresh(command, 0, self._send_options)
        except Exception as exc:  # the API raises on timeout; any other error is treated alike
            self._refresh_timeouts += 1
            self._count_failure(f"Refresh raised {type(exc).__name__}: {exc}")
            return
        received_at = self._clock()
        if len(feedback.actuators) != N_JOINTS:
            self._count_failure(f"Refresh returned {len(feedback.actuators)} actuators")
            return
        self._receive(feedback, received_at)
        elapsed_ms = (received_at - sent_at) * 1e3
        if elapsed_ms > self._o.refresh_timeout_ms:
            self._late_replies += 1
            self._count_failure(
                f"Refresh answered after {elapsed_ms:.1f} ms > {self._o.refresh_timeout_ms} ms"
            )
        else:
            self._consecutive_failures = 0

    def _receive(self, feedback: Any, received_at: float) -> None:
        position_deg, velocity_deg, torque_Nm = np.array(
            [(a.position, a.velocity, a.torque) for a in feedback.actuators], dtype=np.float64
        ).T
        q_rad = joint_positions_rad(position_deg, self._q_rad)
        self._q_rad = q_rad.copy()
        self._state = JointState(
            t=received_at, q=q_rad, dq=np.deg2rad(velocity_deg), tau=self._o.torque_sign * torque_Nm
        )

    def _count_failure(self, what: str) -> None:
        self._consecutive_failures += 1
        if self._consecutive_failures >= self._o.max_consecutive_timeouts:
            self._latch_fault(
                f"{self._consecutive_failures} failed or late BaseCyclic Refresh calls in a row "
                f"(max_consecutive_timeouts={self._o.max_consecutive_timeouts}); last: {what}"
            )

    def on_cleanup(self) -> None:
        """Close the sessions and disconnect the transports that exist; every step is tried,
        DriverError afterwards lists the ones that failed."""
        errors = self._release()
        if errors:
            raise DriverError("releasing the Gen3 connection: " + "; ".join(errors))

    def _release(self) -> list[str]:
        """Close sessions and transports that exist; return what failed."""
        errors: list[str] = []
        for name in ("_udp_session", "_tcp_session", "_udp", "_tcp"):  # sessions first
            handle, session = getattr(self, name), name.endswith("session")
            if handle is None:
                continue
            method = "CloseSession" if session else "disconnect"
            try:
                if session:
                    options = self._api.RouterClientSendOptions()
                    options.timeout_ms = 1000
                    handle.CloseSession(options)
                else:
                    handle.disconnect()
            except Exception as exc:
                errors.append(f"{name[1:]}.{method}: {type(exc).__name__}: {exc}")
            setattr(self, name, None)
        self._base = self._base_cyclic = None
        self._connected = False
        return errors
