"""Tool-load identification from static poses (align_ctrl/tool_load.py) on the MuJoCo world:
the wrist sensor holding the gripper in several poses, nothing touching it (no misalignment,
no offset: the contact springs at rest), MuJoCo's own statics.

* exact readings give the world's gripper mass and centre of mass (not the defaults: the world
  is given another gripper) to machine precision;
* through the wrist sensor's noise, counts and an untared bias, averaged per pose, the fit
  lands within a few of its own standard errors, and finds the bias as its offsets;
* poses that cannot resolve the load, and readings of the wrong sign, are refused with the fix.
"""

from __future__ import annotations

import numpy as np
import pytest

from align_ctrl.build import sensor_convention
from align_ctrl.config import AlignConfig
from align_ctrl.tool_load import ToolLoadError, fit_tool_load

pytest.importorskip("mujoco")

from sim.mujoco_world import MujocoPlant
from sim.world import mujoco_settings

GRIPPER = {"world.mujoco.gripper_mass_kg": 1.1, "world.mujoco.gripper_com_m": [0.004, -0.003, 0.07]}
FREE = AlignConfig().overlay(
    {
        "world.engine": "mujoco",
        "world.misalignment_deg": 0.0,
        "world.offset": [0.0, 0.0, 0.0],
        "world.mujoco.settle_s": 1.0,
        **GRIPPER,
    }
)
POSES_DEG = [
    (0, 15, 180, -130, 0, 55, 90),
    (0, 15, 180, -130, 0, 20, 90),
    (0, 15, 180, -130, 0, 90, 0),
    (0, 15, 180, -130, 30, 55, 180),
    (0, 15, 180, -130, -30, 40, 45),
    (0, 15, 180, -100, 0, 55, 270),
]


def _poses(config: AlignConfig, samples: int = 0):
    """(R_base_sensor, reading) per pose: the exact wrist wrench, or the mean of ``samples``
    of the wrist sensor model turned into the controller's sign (the sensor reports as ATI
    documents: the load on its tool side)."""
    sign = sensor_convention(config, "wrist")["sign"]
    R, W = [], []
    for q in POSES_DEG:
        plant = MujocoPlant(mujoco_settings(config.overlay({"world.q_start_deg": list(q)})))
        body = plant.model.body("gripper").id
        R.append(plant.data.xmat[body].reshape(3, 3).copy())
        if samples == 0:
            W.append(np.concatenate(plant.wrist_wrench()))
            continue
        plant.start_wrist_sensor()
        readings = []
        for _ in range(samples):
            plant.tick()
            readings.append(plant.wrist_sample().wrench_sensor)
        W.append(sign * np.mean(readings, axis=0))
    return np.array(R), np.array(W)


def test_exact_readings_give_the_worlds_gripper():
    R, W = _poses(FREE)
    fit = fit_tool_load(R, W, FREE.world.mujoco.gravity_m_s2)
    assert fit.mass_kg == pytest.approx(1.1, abs=1e-9)
    np.testing.assert_allclose(fit.com_m, [0.004, -0.003, 0.07], atol=1e-9)
    np.testing.assert_allclose(fit.force_offset_N, 0.0, atol=1e-9)
    assert fit.poses == len(POSES_DEG)


def test_noisy_biased_readings_land_within_their_standard_errors():
    bias = [0.4, -0.3, 0.8, 0.02, -0.015, 0.01]
    config = FREE.overlay({"world.wrist_sensor.bias": bias})
    R, W = _poses(config, samples=200)
    fit = fit_tool_load(R, W, config.world.mujoco.gravity_m_s2)
    # Measured (session 8): 1.100018 ± 0.000025 kg, centre of mass within 2e-7 m (± 5e-7 to
    # 1.7e-6 m), offsets within 2 mN and 0.1 mN·m, from 200 samples per pose.
    assert abs(fit.mass_kg - 1.1) < 5.0 * fit.mass_std_kg + 1e-4
    assert abs(fit.mass_kg - 1.1) < 5e-3
    error = np.abs(np.array(fit.com_m) - [0.004, -0.003, 0.07])
    assert np.all(error < 5.0 * np.array(fit.com_std_m) + 1e-5)
    assert np.all(error < 1e-3)
    sign = sensor_convention(config, "wrist")["sign"]  # the bias is in the sensor's own sign
    np.testing.assert_allclose(fit.force_offset_N, sign * np.array(bias[:3]), atol=0.02)
    np.testing.assert_allclose(fit.torque_offset_Nm, sign * np.array(bias[3:]), atol=2e-3)


def test_poses_that_cannot_resolve_the_load_are_refused():
    R, W = _poses(FREE)
    same = np.repeat(R[:1], 4, axis=0), np.repeat(W[:1], 4, axis=0)
    with pytest.raises(ToolLoadError, match=r"fewer than 3 distinct directions.*Fix: add poses"):
        fit_tool_load(*same, FREE.world.mujoco.gravity_m_s2)
    with pytest.raises(ToolLoadError, match=r"tool mass of .* Fix: check the sensor's mounting"):
        fit_tool_load(R, -W, FREE.world.mujoco.gravity_m_s2)  # a sensor read the wrong way
    bad = W.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ToolLoadError, match="not finite"):
        fit_tool_load(R, bad, FREE.world.mujoco.gravity_m_s2)
