"""Shared by the MuJoCo tests: the world held at rest, and its contact springs read directly
from MuJoCo's sites and tendons (the reference the sensors and adapters are checked against)."""

from __future__ import annotations

import numpy as np

from align_ctrl.config import AlignConfig
from sim.mujoco_world import MujocoPlant
from sim.world import mujoco_settings


def held_still(config: AlignConfig, seconds: float = 1.5) -> MujocoPlant:
    """The MuJoCo world of ``config`` held at its start command until it is at rest."""
    plant = MujocoPlant(mujoco_settings(config.overlay({"world.mujoco.settle_s": seconds})))
    assert np.abs(plant.data.qvel).max() < 1e-4  # at rest: static equilibrium holds
    return plant


def springs_on_gripper(plant: MujocoPlant):
    """``(c_G, c_V, forces)`` of the contact springs, base frame: the finger and rim points and
    each spring's force on the gripper (stiffness × length + damping × its rate, along the
    spring, towards the rim)."""
    d, m, tendons = plant.data, plant.model, plant._tendons
    c_g = d.site_xpos[plant._finger_sites].copy()
    c_v = d.site_xpos[plant._rim_sites].copy()
    gap = c_v - c_g
    tension = m.tendon_stiffness[tendons] * d.ten_length[tendons] + (
        m.tendon_damping[tendons] * d.ten_velocity[tendons]
    )
    return c_g, c_v, tension[:, None] * gap / np.linalg.norm(gap, axis=1)[:, None]
