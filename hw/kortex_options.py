"""The options of :class:`hw.kortex.KortexArm` (``[hardware] arm_options`` with ``kortex``):
their defaults, bounds and checks; a ``ValueError`` names the option and the fix."""

from __future__ import annotations

import ipaddress
from collections.abc import Callable

from pydantic import ConfigDict, Field, model_validator

from hw.interfaces import DriverOptions, checks


def _is_ip(value: object) -> bool:
    try:
        return isinstance(value, str) and ipaddress.ip_address(value) is not None
    except ValueError:
        return False


def _int_in(lo: int, hi: int) -> Callable[[object], bool]:
    return lambda v: not isinstance(v, bool) and isinstance(v, int) and lo <= v <= hi


_PORTS = "an integer port in 1..65535"
_MS = "a positive integer number of milliseconds"
_IP = "give the arm's IP address as a string, e.g. '192.168.1.10' (the Gen3 default)"
_USER = "give the arm's user name as a non-empty string (factory default 'admin')"
_REFRESH = f"{_MS} up to 1000 (one Refresh per 1 ms tick; Kinova's example uses 3)"
_IN_A_ROW = "a positive integer count of failed Refresh calls in a row"
# option -> (is the value valid, what to give instead)
_RULES: dict[str, tuple[Callable[[object], bool], str]] = {
    "ip": (_is_ip, _IP),
    "username": (lambda v: isinstance(v, str) and bool(v), _USER),
    "password": (lambda v: isinstance(v, str), "give it as a string"),
    "tcp_port": (_int_in(1, 65535), f"{_PORTS} (default 10000)"),
    "udp_port": (_int_in(1, 65535), f"{_PORTS} (default 10001)"),
    "session_inactivity_timeout_ms": (_int_in(1, 2**31 - 1), _MS),
    "connection_inactivity_timeout_ms": (_int_in(1, 2**31 - 1), _MS),
    "refresh_timeout_ms": (_int_in(1, 1000), _REFRESH),
    "max_consecutive_timeouts": (_int_in(1, 1_000_000), _IN_A_ROW),
    "torque_sign": (lambda v: not isinstance(v, bool) and v in (1, -1), "use +1 or -1"),
}


def _check(name: str, value: object) -> object:
    valid, fix = _RULES[name]
    if not valid(value):
        shown = "" if name == "password" else f"={value!r}"  # a password is never echoed
        raise ValueError(f"kortex option {name}{shown} is invalid: {fix}")
    return float(value) if name == "torque_sign" else value


class KortexOptions(DriverOptions):
    """The options of :class:`KortexArm` (``[hardware] arm_options`` with ``kortex``)."""

    model_config = ConfigDict(title="kortex options")

    ip: str = Field("192.168.1.10", description="-, the arm's IP address (Gen3 default)")
    username: str = Field("admin", description="-, session user (factory default)")
    password: str = Field("admin", description="-, session password (factory default)")
    tcp_port: int = Field(10000, description="-, TCP port of the Base service")
    udp_port: int = Field(10001, description="-, UDP port of BaseCyclic (1 kHz)")
    session_inactivity_timeout_ms: int = Field(10_000, description="ms, CreateSessionInfo")
    connection_inactivity_timeout_ms: int = Field(2_000, description="ms, CreateSessionInfo")
    refresh_timeout_ms: int = Field(3, description="ms, one Refresh call; longer is late")
    max_consecutive_timeouts: int = Field(5, description="-, failed Refresh in a row: fault")
    torque_sign: float = Field(1.0, description="-, +1 or -1 on ActuatorFeedback.torque")

    _checked = checks(dict.fromkeys(_RULES, _check))

    @model_validator(mode="after")
    def _distinct_ports(self) -> KortexOptions:
        if self.tcp_port == self.udp_port:
            raise ValueError(
                f"kortex options tcp_port and udp_port are both {self.tcp_port}: the Gen3 "
                "serves TCP on 10000 and UDP (BaseCyclic) on 10001"
            )
        return self
