"""Kinova Gen3 7-DoF kinematic description: the published numbers, in one place.

Joint origins, axes and limits of Kinova's ROS 2 description
(``kortex_description/arms/gen3/7dof/urdf/gen3_macro.xacro``; docs/references.md), as in URDF:
child origin ``xyz`` (m) and fixed-axis ``rpy`` (rad) in the parent, ``T = T_origin · Rz(q)``,
with the exact π and π/2 its 3.1416 and 1.5708 stand for. :mod:`align_ctrl.kinematics` builds
the Pinocchio model from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

_PI, _HALF_PI, _INF = math.pi, math.pi / 2, math.inf


@dataclass(frozen=True)
class OriginSpec:
    """A fixed transform: child origin ``xyz`` (m) and ``rpy`` (rad) in the parent frame."""

    name: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]


@dataclass(frozen=True)
class JointSpec(OriginSpec):
    """A revolute joint about its local z axis: limits in rad (±inf: continuous), rad/s, N·m."""

    lower: float = -math.inf
    upper: float = math.inf
    velocity: float = 0.0
    effort: float = 0.0

    @property
    def continuous(self) -> bool:
        return math.isinf(self.lower) and math.isinf(self.upper)


_BIG_V, _SMALL_V = 1.3963, 1.2218  # rad/s: 80°/s (joints 1-4) and 70°/s (joints 5-7)
_BIG_E, _SMALL_E = 39.0, 9.0  # N·m, URDF effort limits

# Joints 1..7: origin xyz (m) and rpy (rad), lower and upper limit (rad), velocity, effort.
_JOINT_TABLE = (
    ((0.0, 0.0, 0.15643), (_PI, 0.0, 0.0), -_INF, _INF, _BIG_V, _BIG_E),
    ((0.0, 0.005375, -0.12838), (_HALF_PI, 0.0, 0.0), -2.24, 2.24, _BIG_V, _BIG_E),
    ((0.0, -0.21038, -0.006375), (-_HALF_PI, 0.0, 0.0), -_INF, _INF, _BIG_V, _BIG_E),
    ((0.0, 0.006375, -0.21038), (_HALF_PI, 0.0, 0.0), -2.57, 2.57, _BIG_V, _BIG_E),
    ((0.0, -0.20843, -0.006375), (-_HALF_PI, 0.0, 0.0), -_INF, _INF, _SMALL_V, _SMALL_E),
    ((0.0, 0.00017505, -0.10593), (_HALF_PI, 0.0, 0.0), -2.09, 2.09, _SMALL_V, _SMALL_E),
    ((0.0, -0.10593, -0.00017505), (-_HALF_PI, 0.0, 0.0), -_INF, _INF, _SMALL_V, _SMALL_E),
)
JOINTS: tuple[JointSpec, ...] = tuple(
    JointSpec(f"joint_{i}", *row) for i, row in enumerate(_JOINT_TABLE, 1)
)

# bracelet_link -> end_effector_link (the tool flange / interface module), fixed.
END_EFFECTOR = OriginSpec("end_effector_link", (0.0, 0.0, -0.061525), (_PI, 0.0, 0.0))

# end_effector_link -> tool frame at the centre between the fingers (ros_kortex gripper macros).
TOOL_OFFSET_2F85 = (0.0, 0.0, 0.120)

# Named poses (rad), from the MoveIt SRDF: Home = (0, 15, 180, -130, 0, 55, 90) deg.
HOME_Q = tuple(math.radians(d) for d in (0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0))
RETRACT_Q = tuple(math.radians(d) for d in (0.0, -20.0, 180.0, -146.0, 0.0, -50.0, 90.0))

# Kinova's published inertials of the Gen3 7-DoF links (ros2_kortex gen3_macro.xacro): mass kg,
# centre of mass in the link frame (m), inertia about it (ixx, iyy, izz, ixy, ixz, iyz; kg·m²). The
# bracelet is the vision module's.
# fmt: off
GEN3_INERTIALS: dict[str, tuple[float, tuple, tuple]] = {
    "base_link": (1.697, (-0.000648, -0.000166, 0.084487),
                  (0.004622, 0.004495, 0.002079, 9e-6, 6e-5, 9e-6)),
    "shoulder_link": (1.3773, (-2.3e-5, -0.010364, -0.07336),
                      (0.00457, 0.004831, 0.001409, 1e-6, 2e-6, 0.000448)),
    "half_arm_1_link": (1.1636, (-4.4e-5, -0.09958, -0.013278),
                        (0.011088, 0.001072, 0.011255, 5e-6, 0.0, -0.000691)),
    "half_arm_2_link": (1.1636, (-4.4e-5, -0.006641, -0.117892),
                        (0.010932, 0.011127, 0.001043, 0.0, -7e-6, 0.000606)),
    "forearm_link": (0.9302, (-1.8e-5, -0.075478, -0.015006),
                     (0.008147, 0.000631, 0.008316, -1e-6, 0.0, -0.0005)),
    "spherical_wrist_1_link": (0.6781, (1e-6, -0.009432, -0.063883),
                               (0.001596, 0.001607, 0.000399, 0.0, 0.0, 0.000256)),
    "spherical_wrist_2_link": (0.6781, (1e-6, -0.045483, -0.00965),
                               (0.001641, 0.00041, 0.001641, 0.0, 0.0, -0.000278)),
    "bracelet_link": (0.5, (0.000281, 0.011402, -0.029798),
                      (0.000587, 0.000369, 0.000609, 3e-6, 3e-6, -0.000118)),
}
# fmt: on
