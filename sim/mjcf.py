"""The MuJoCo world's model as data: the MJCF of ``[world]`` (engine mujoco), built here from the
project's Gen3 description (:mod:`align_ctrl.gen3`) and ``[world]``, nothing copied from any
other model, and the settings a :class:`sim.mujoco_world.MujocoPlant` is built from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from align_ctrl.config import AlignConfig
from align_ctrl.configure import kinematic_calibration, world_kinematics
from align_ctrl.gen3 import END_EFFECTOR, GEN3_INERTIALS, JOINTS
from sim.plant import JointTorqueSettings, SensorSettings, place_valve


@dataclass(frozen=True)
class MujocoSettings:
    """What a :class:`sim.mujoco_world.MujocoPlant` is built from (SI): ``substeps`` MuJoCo
    steps per ``dt``, ``settle_steps`` before the clock starts, ``joint_damping_ratio`` ζ of
    the servos, ``gravity_m_s2`` for the valve sensor's tare."""

    dt: float
    mjcf: str
    substeps: int
    settle_steps: int
    q_start: tuple[float, ...]
    joint_stiffness_Nm_per_rad: float
    joint_damping_ratio: float
    gravity_m_s2: tuple[float, float, float]
    sensor: SensorSettings
    wrist_sensor: SensorSettings
    joint_torque: JointTorqueSettings
    seed: int


def _mat_to_quat(R: NDArray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix (MuJoCo's order)."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    return tuple(q.tolist())


def _f(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def valve_pose(config: AlignConfig) -> tuple[NDArray, NDArray]:
    """``(R_base_valve, p_base_valve)`` of ``[world]``, as the spring plant places it."""
    w = config.world
    return place_valve(world_kinematics(w), np.radians(w.q_start_deg), w.misalignment, w.offset)


def _pad_offsets(m) -> list[tuple[float, float, float]]:
    """Per-finger spring points (radial 0, across u, along the axis w) and their share of k."""
    if m.contact_model == "springs":
        return [(0.0, 0.0, 1.0)]
    n = m.pad_points
    us = np.linspace(-m.pad_width_m / 2, m.pad_width_m / 2, n)
    ws = np.linspace(-m.pad_depth_m / 2, m.pad_depth_m / 2, n)
    return [(float(u), float(w), 1.0 / (n * n)) for u in us for w in ws]


def _sites_xml(config: AlignConfig, kind: str, indent: str, tool: NDArray | None = None):
    """The spring ends on both fingers (``kind`` finger, about the ``tool`` frame's origin in
    the body holding them) or on the valve's rim (``kind`` rim)."""
    c, pads = config.world.contact, _pad_offsets(config.world.mujoco)
    radius = c.r_gripper if kind == "finger" else c.r_valve
    out = []
    for sign, name in ((1.0, "p"), (-1.0, "m")):
        for j, (u, depth, _) in enumerate(pads):
            point = np.array([sign * radius, sign * u, depth])
            point = point if tool is None else tool + point
            out.append(f'{indent}<site name="{kind}_{name}{j}" pos="{_f(point)}" size="0.002"/>')
    return out


def _valve_xml(config: AlignConfig, R_base_valve: NDArray, p_base_valve: NDArray) -> list[str]:
    """The valve: its mount (the F/T's site) and the turning part with the rim sites."""
    w, m, c = config.world, config.world.mujoco, config.world.contact
    v, inertia = w.valve, m.valve_inertia_kgm2
    return [
        f'    <body name="valve_mount" pos="{_f(p_base_valve)}"'
        f' quat="{_f(_mat_to_quat(R_base_valve))}">',
        '      <site name="valve_ft" pos="0 0 0" size="0.004"/>',
        '      <geom type="cylinder" size="0.012 0.06" pos="0 0 -0.07" rgba="0.5 0.5 0.5 1"/>',
        '      <geom name="valve_axis" type="cylinder" size="0.0015" fromto="0 0 -0.1 0 0 0.18"'
        ' rgba="0.9 0.15 0.1 1"/>',
        '      <body name="valve">',
        f'        <joint name="valve_hinge" axis="0 0 1" damping="{v.viscous_Nms!r}"'
        f' frictionloss="{v.coulomb_Nm!r}"/>',
        f'        <inertial pos="0 0 0" mass="{m.valve_mass_kg!r}"'
        f' diaginertia="{_f((inertia / 2, inertia / 2, inertia))}"/>',
        f'        <geom type="cylinder" size="{c.r_valve!r} 0.004" rgba="0.75 0.2 0.15 0.6"/>',
        f'        <geom type="box" size="{c.r_valve!r} 0.008 0.012" rgba="0.75 0.2 0.15 1"/>',
        *_sites_xml(config, "rim", "        "),
        "      </body>",
        "    </body>",
    ]


def _tendons_xml(config: AlignConfig) -> list[str]:
    """The contact springs: zero-rest-length spatial tendons, finger site to rim site."""
    c, m = config.world.contact, config.world.mujoco
    return [
        f'    <spatial name="spring_{name}{j}" stiffness="{c.k * share!r}"'
        f' damping="{m.contact_damping_Ns_per_m * share!r}" springlength="0"'
        ' width="0.0008" rgba="0.1 0.7 0.2 1">'
        f'<site site="finger_{name}{j}"/><site site="rim_{name}{j}"/></spatial>'
        for name in ("p", "m")
        for j, (_, _, share) in enumerate(_pad_offsets(m))
    ]


def _header_xml(config: AlignConfig, model: str) -> list[str]:
    m = config.world.mujoco
    return [
        f'<mujoco model="{model}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{m.timestep_s!r}" gravity="{_f(m.gravity_m_s2)}"'
        ' integrator="implicitfast"/>',
        '  <visual><global offwidth="800" offheight="600"/></visual>',
        '  <default><geom contype="0" conaffinity="0" mass="0"/></default>',
        "  <worldbody>",
        '    <light pos="0.5 -1 2" dir="-0.3 0.6 -1" diffuse="0.8 0.8 0.8"/>',
    ]


def _ft_xml(name: str) -> list[str]:
    """The force and torque sensors of the F/T site ``{name}_ft``."""
    return [f'    <{kind} name="{name}_{kind}" site="{name}_ft"/>' for kind in ("force", "torque")]


def build_contact_mjcf(config: AlignConfig) -> str:
    """The grasp alone: the valve at the origin and a ``mocap`` gripper (the tool frame) with
    the same sites and springs, to check the contact against the paper's model."""
    lines = [
        *_header_xml(config, "align_ctrl_grasp"),
        '    <body name="gripper" mocap="true">',
        *_sites_xml(config, "finger", "      ", np.zeros(3)),
        "    </body>",
        *_valve_xml(config, np.eye(3), np.zeros(3)),
        *("  </worldbody>", "  <tendon>", *_tendons_xml(config), "  </tendon>"),
        *("  <sensor>", *_ft_xml("valve"), "  </sensor>", "</mujoco>"),
    ]
    return "\n".join(lines)


def build_mjcf(config: AlignConfig) -> str:
    """The MJCF of ``config.world`` (engine mujoco)."""
    w, m = config.world, config.world.mujoco
    cal = kinematic_calibration(w.calibration)
    dl, dq = np.asarray(cal.dl), np.asarray(cal.dq)
    kj = math.degrees(w.joint_stiffness_Nm_per_deg)  # N·m/rad
    tool = np.asarray(w.tool_offset)
    grey = 'rgba="0.55 0.58 0.62 1"'
    lines = _header_xml(config, "align_ctrl_gen3_valve")
    lines.append('    <geom name="floor" type="plane" size="1.5 1.5 0.01" rgba="0.9 0.9 0.88 1"/>')
    mass, com, inertia = GEN3_INERTIALS["base_link"]
    lines += [
        '    <body name="base_link" pos="0 0 0">',
        f'      <inertial pos="{_f(com)}" mass="{mass!r}" fullinertia="{_f(inertia)}"/>',
        f'      <geom type="cylinder" size="0.05 0.078" pos="0 0 0.078" {grey}/>',
    ]
    indent = "      "
    links = tuple(GEN3_INERTIALS)[1:]  # the child link of joint_1 … joint_7
    for i, (spec, link) in enumerate(zip(JOINTS, links, strict=True)):
        pos = np.add(spec.xyz, dl[i])
        # T_origin · Rz(δq): qpos = the reading
        R = pin.rpy.rpyToMatrix(*spec.rpy) @ pin.rpy.rpyToMatrix(0.0, 0.0, float(dq[i]))
        mass, com, inertia = GEN3_INERTIALS[link]
        lines += [
            f'{indent}<body name="{link}" pos="{_f(pos)}" quat="{_f(_mat_to_quat(R))}"'
            ' gravcomp="1">',
            f'{indent}  <joint name="{spec.name}" axis="0 0 1" actuatorgravcomp="true"/>',
            f'{indent}  <inertial pos="{_f(com)}" mass="{mass!r}" fullinertia="{_f(inertia)}"/>',
            f'{indent}  <geom type="sphere" size="0.045" pos="{_f(com)}" {grey}/>',
        ]
        indent += "  "
    # end_effector_link with the gripper welded to it: the wrist F/T sits between them.
    ee_pos = np.add(END_EFFECTOR.xyz, dl[len(JOINTS)])
    ee_R = pin.rpy.rpyToMatrix(*END_EFFECTOR.rpy)
    finger, e_z = np.array([w.contact.r_gripper, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    lines += [
        f'{indent}<body name="gripper" pos="{_f(ee_pos)}" quat="{_f(_mat_to_quat(ee_R))}"'
        ' gravcomp="1">',
        f'{indent}  <inertial pos="{_f(m.gripper_com_m)}" mass="{m.gripper_mass_kg!r}"'
        f' diaginertia="{_f(m.gripper_inertia_kgm2)}"/>',
        f'{indent}  <site name="wrist_ft" pos="0 0 0" size="0.004"/>',
        f'{indent}  <site name="tool" pos="{_f(tool)}" size="0.004" rgba="0.1 0.3 0.9 1"/>',
        f'{indent}  <geom type="box" size="0.03 0.045 0.04" pos="0 0 0.045"'
        ' rgba="0.15 0.15 0.15 1"/>',
        f'{indent}  <geom type="box" size="0.006 0.011 0.02" pos="{_f(tool + finger)}"'
        ' rgba="0.2 0.2 0.2 1"/>',
        f'{indent}  <geom type="box" size="0.006 0.011 0.02"'
        f' pos="{_f(tool - finger)}" rgba="0.2 0.2 0.2 1"/>',
        # The gripper axis z_G, drawn (visual only).
        f'{indent}  <geom name="gripper_axis" type="cylinder" size="0.0015"'
        f' fromto="{_f(tool - 0.08 * e_z)} {_f(tool + 0.10 * e_z)}" rgba="0.1 0.3 0.95 1"/>',
        *_sites_xml(config, "finger", indent + "  ", tool),
        f"{indent}</body>",
    ]
    lines += [" " * n + "</body>" for n in range(len(indent) - 2, 2, -2)]  # the links, base_link
    lines += _valve_xml(config, *valve_pose(config))
    lines += ["  </worldbody>", "  <tendon>", *_tendons_xml(config), "  </tendon>", "  <actuator>"]
    lines += [
        f'    <general name="servo_{spec.name}" joint="{spec.name}" gainprm="1"'
        f' biastype="affine" biasprm="0 {-kj!r} 0"/>'
        for spec in JOINTS
    ]
    lines += ["  </actuator>", "  <sensor>", *_ft_xml("valve"), *_ft_xml("wrist")]
    lines += [f'    <jointactuatorfrc name="tau_{j.name}" joint="{j.name}"/>' for j in JOINTS]
    lines += ["  </sensor>", "</mujoco>"]
    return "\n".join(line for line in lines if line)
