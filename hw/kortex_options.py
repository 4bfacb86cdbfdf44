"""The options of :class:`hw.kortex.KortexArm` (``[hardware] arm_options`` with ``kortex``):
their defaults, bounds and checks; a ``ValueError`` names the option and the fix."""

from __future__ import annotations

import ipaddress

from pydantic import ConfigDict, Field, model_validator

from hw.interfaces import DriverOptions, checks


def _check_ip(name: str, ip: object) -> str:
    try:
        if not isinstance(ip, str):
            raise ValueError(ip)
        ipaddress.ip_address(ip)
    except ValueError:
        raise ValueError(
            f"kortex option ip={ip!r} is invalid: give the arm's IP address as a string, "
            "e.g. '192.168.1.10' (the Gen3 default)"
        ) from None
    return str(ip)


_PORTS = "an integer port in 1..65535"
_MS = "a positive integer number of milliseconds"
_REFRESH = f"{_MS} up to 1000 (one Refresh per 1 ms tick; Kinova's example uses 3)"
_IN_A_ROW = "a positive integer count of failed Refresh calls in a row"
# option -> (lowest, highest, what to give): the integer options and their fixes.
_INT_RANGES = {
    "tcp_port": (1, 65535, f"{_PORTS} (default 10000)"),
    "udp_port": (1, 65535, f"{_PORTS} (default 10001)"),
    "session_inactivity_timeout_ms": (1, 2**31 - 1, _MS),
    "connection_inactivity_timeout_ms": (1, 2**31 - 1, _MS),
    "refresh_timeout_ms": (1, 1000, _REFRESH),
    "max_consecutive_timeouts": (1, 1_000_000, _IN_A_ROW),
}


def _check_in_range(name: str, value: object) -> int:
    lo, hi, fix = _INT_RANGES[name]
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"kortex option {name}={value!r} is invalid: {fix}")
    return value


def _check_username(name: str, value: object) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(
            f"kortex option username={value!r} is invalid: give the arm's user name "
            "as a non-empty string (factory default 'admin')"
        )
    return value


def _check_password(name: str, value: object) -> str:
    if not isinstance(value, str):
        raise ValueError("kortex option password is invalid: give it as a string")
    return value


def _check_torque_sign(name: str, value: object) -> float:
    if isinstance(value, bool) or value not in (1, -1):
        raise ValueError(f"kortex option torque_sign={value!r} is invalid: use +1 or -1")
    return float(value)


# option -> its check (name, value) -> value.
_CHECKS = {
    "ip": _check_ip,
    "username": _check_username,
    "password": _check_password,
    **dict.fromkeys(_INT_RANGES, _check_in_range),
    "torque_sign": _check_torque_sign,
}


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

    _checked = checks(_CHECKS)

    @model_validator(mode="after")
    def _distinct_ports(self) -> KortexOptions:
        if self.tcp_port == self.udp_port:
            raise ValueError(
                f"kortex options tcp_port and udp_port are both {self.tcp_port}: the Gen3 "
                "serves TCP on 10000 and UDP (BaseCyclic) on 10001"
            )
        return self
