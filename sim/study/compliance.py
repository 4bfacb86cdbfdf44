"""The arm's compliance M(θ) the reduced loop (:mod:`sim.study.reduced`) stands on.

``x_true = M(θ) x_cmd`` over the slopes n1, n2 and the lateral offset d1, d2 (m). M has
harmonics of θ: the contact's stiff directions turn with the fingers, the arm's stay put and
its posture moves a little with the turn; a commanded offset goes almost all into the arm.
At the plant's first solve the commanded pose jumps to ``x_cmd(0) = M_START x_geo``.

``_M_FOURIER`` and ``M_START`` are calibrated data of the embedded defaults' world, with the
keys they depend on fingerprinted in :data:`CALIBRATED_FOR`; :func:`check_reduced_config`
refuses a configuration that differs or asks for physics the reduced loop leaves out, and
:func:`calibrate_compliance` re-derives them from central differences over one turn without a
controller (a rigid-arm differential IK with the posture task holding the tool).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from align_ctrl.config import AlignConfig, load_config
from sim.study.spec import json_sha256

_HARMONICS = 4  # of θ in M(θ)

# fmt: off
# M(θ) = Σ_h _M_FOURIER[h] · basis_h(θ), basis = (1, cos θ, sin θ, …, cos 4θ, sin 4θ); rows and
# columns (n1, n2, d1 [m], d2 [m]); from calibrate_compliance().
_M_FOURIER = np.array(
    [[[0.914655, -0.000802188, -1.76839, 0.0715401],
      [-0.000735522, 0.896055, 0.016538, -1.85788],
      [-0.00151135, 1.39392e-05, 0.00516671, -0.000249326],
      [6.1301e-05, -0.00159377, -0.000253409, 0.0057192]],
     [[0.000531805, 4.64299e-06, 0.000769349, -0.0117838],
      [-0.000816566, 0.000188661, -0.0020995, 0.00268838],
      [-2.8418e-06, -1.0466e-06, 2.25319e-06, 4.85322e-05],
      [-1.62835e-05, -1.15016e-05, 4.85414e-05, 3.84045e-05]],
     [[9.32236e-07, 0.000530075, -0.00102945, -0.0206611],
      [0.000182875, -0.000615042, -0.00405777, 0.000198112],
      [-1.30052e-06, -4.08413e-06, 1.59823e-08, 5.61796e-05],
      [-1.17993e-05, -5.70464e-06, 5.61876e-05, 3.13726e-06]],
     [[-0.086949, 0.000967446, 0.167438, -0.0117311],
      [-0.00074705, 0.103836, 0.00263479, -0.214308],
      [-0.00153527, -1.25571e-05, 0.00299398, -8.3325e-05],
      [5.89199e-05, 0.0015771, -8.337e-05, -0.00328706]],
     [[-0.000670806, -0.0842201, 0.000646682, 0.163454],
      [-0.104969, -0.000708814, 0.200778, -0.00534552],
      [1.78471e-05, -0.00150898, -6.23567e-05, 0.00319195],
      [-0.00162937, 6.14508e-05, 0.00319184, -0.000276135]],
     [[-5.85199e-05, 5.00375e-05, -0.000104785, -0.000637573],
      [-8.92041e-05, 6.27367e-05, -0.00028808, -0.000835836],
      [1.51056e-06, 1.25099e-06, -6.02034e-06, 8.8174e-06],
      [-5.88628e-06, 5.27939e-06, 8.82188e-06, -2.18706e-05]],
     [[6.65333e-05, 4.64773e-05, 0.00062558, -0.00758048],
      [0.000416406, -0.000128063, -0.00276806, 0.00169697],
      [-1.10202e-06, 5.68136e-07, 1.59982e-06, 4.36355e-05],
      [-1.79215e-05, -4.35678e-06, 4.36471e-05, 6.39542e-06]],
     [[-0.00163293, -0.000140305, 0.00188315, 0.000154684],
      [8.47643e-06, 0.000320266, -7.67798e-06, -0.00249603],
      [-2.37526e-05, -1.45062e-06, 2.84206e-05, 5.45891e-06],
      [-2.2382e-06, 1.15608e-05, 5.44705e-06, -4.73954e-05]],
     [[0.000188992, -0.000318809, -5.94073e-06, -0.00376139],
      [-0.00127559, -3.22573e-05, -0.000238619, 0.000840087],
      [1.60862e-06, -7.21836e-06, -6.55203e-06, 6.5825e-05],
      [-3.85751e-05, -2.76672e-06, 6.62639e-05, -7.04167e-07]]]
)
M_START = np.array(
    [[0.828504, 0.0, -1.58374, 0.00197537],
     [0.00137904, 1, -0.000991879, -2.06928],
     [-0.00309249, 0.0, 0.00838101, -2.59834e-05],
     [3.71672e-06, 0.0, -2.60066e-05, 0.0023111]]
)
# fmt: on
# The keys the calibrated compliance depends on (the arm, the contact and how it was driven),
# with their compliance_fingerprint() in the embedded defaults _M_FOURIER and M_START fit.
CALIBRATED_FOR: dict[str, str] = {
    "world.engine": "9d53f79e7113d46c",
    "world.contact": "a53b97401b8bb496",
    "world.joint_stiffness_Nm_per_deg": "d2cbad71ff333de6",
    "world.calibration": "ddc33420d9f4bd2a",
    "world.q_start_deg": "2fd32e64d92f57d5",
    "world.tool_offset": "fd545ecd5464142d",
    "world.newton_iterations": "6b86b273ff34fce1",
    "controller.turn_rate_rad_s": "5e86a90eda5a4b2d",
    "controller.posture_gain_per_s": "d2cbad71ff333de6",
    "controller.posture_joints": "61362f7bc7c10e93",
}
COMPLIANCE_KEYS: tuple[str, ...] = tuple(CALIBRATED_FOR)


def _value_at(data: dict[str, Any], key: str) -> Any:
    for part in key.split("."):
        data = data[part]
    return data


def compliance_fingerprint(config: AlignConfig) -> dict[str, str]:
    """Digest of each of :data:`COMPLIANCE_KEYS` in ``config``."""
    data = config.model_dump(mode="json")
    return {key: json_sha256(_value_at(data, key))[:16] for key in COMPLIANCE_KEYS}


def _uncalibrated(config: AlignConfig) -> list[str]:
    """The compliance keys in which ``config`` is not the calibrated world, with the values."""
    mine, defaults = compliance_fingerprint(config), load_config()
    default_ok = compliance_fingerprint(defaults) == CALIBRATED_FOR
    data, default_data = config.model_dump(mode="json"), defaults.model_dump(mode="json")
    out = []
    for key in COMPLIANCE_KEYS:
        if mine[key] != CALIBRATED_FOR[key]:
            was = f" (calibrated: {_value_at(default_data, key)!r})" if default_ok else ""
            out.append(f"{key} = {_value_at(data, key)!r}{was}")
    return out


def _unmodelled(config: AlignConfig) -> list[str]:
    """What ``config`` asks of the physics that the reduced loop leaves out.

    Known gap: it has no torque governor or sensor saturation and the rigid-arm lateral law,
    yet does not refuse the defaults for that; config/study_base.toml matches them."""
    w, out = config.world, []
    if any(w.sensor.mount_rpy_deg):
        out.append(f"world.sensor.mount_rpy_deg = {list(w.sensor.mount_rpy_deg)} (a tilted sensor)")
    if w.sensor.latency_s != 0.0:
        out.append(f"world.sensor.latency_s = {w.sensor.latency_s} (sensor latency)")
    if w.valve.viscous_Nms != 0.0:
        out.append(f"world.valve.viscous_Nms = {w.valve.viscous_Nms} (viscous friction)")
    if w.offset[2] != 0.0:
        out.append(f"world.offset[2] = {w.offset[2]} (an offset along the valve axis)")
    if config.robot.calibration != w.calibration or config.robot.tool_offset != w.tool_offset:
        out.append(
            "robot.calibration/tool_offset differ from the world's (a kinematic model error)"
        )
    if config.hardware.sensor_rpy_deg is not None:
        out.append("hardware.sensor_rpy_deg is set (a believed sensor mounting)")
    return out


def check_reduced_config(config: AlignConfig) -> None:
    """ValueError naming the keys and the fix when the reduced loop cannot stand for the full
    stack on ``config``."""
    problems = []
    if uncalibrated := _uncalibrated(config):
        problems.append(
            "its arm compliance M(θ) is calibrated for another world and drive: "
            + "; ".join(uncalibrated)
        )
    if unmodelled := _unmodelled(config):
        problems.append("it does not model " + "; ".join(unmodelled))
    if problems:
        raise ValueError(
            "the reduced path (sim/study/reduced.py) cannot simulate this configuration: "
            + ". Also, ".join(problems)
            + '. Fix: set path = "full" in [study] (the full stack simulates every key), or'
            " keep those keys at their calibrated values."
        )


def _basis(theta: NDArray[np.float64], harmonics: int = _HARMONICS) -> NDArray[np.float64]:
    """(…, 2H+1): 1, cos θ, sin θ, …, cos Hθ, sin Hθ."""
    cols = [np.ones_like(theta)]
    for h in range(1, harmonics + 1):
        cols += [np.cos(h * theta), np.sin(h * theta)]
    return np.stack(cols, axis=-1)


def compliance_matrix(theta: NDArray[np.float64] | float) -> NDArray[np.float64]:
    """M(θ): true (n1, n2, p1, p2) = M(θ) @ commanded (n1, n2, d1, d2); shape θ.shape + (4, 4)."""
    return np.einsum("...h,hij->...ij", _basis(np.asarray(theta, dtype=float)), _M_FOURIER)


def calibrate_compliance(config: AlignConfig, harmonics: int = _HARMONICS, every: int = 10):
    """``(_M_FOURIER, M_START)`` for the world of ``config``, (2H+1, 4, 4) and (4, 4); for a
    new default world paste them and its :func:`compliance_fingerprint` here."""
    from sim.world import build_world

    a, b = math.tan(math.radians(5.0)), 0.005  # the steps on the slopes and the offsets (m)
    c, dt = config.controller, config.runner.dt
    ticks = round(2.0 * math.pi / abs(c.turn_rate_rad_s) / dt)
    posture = c.posture_gain_per_s * np.array(c.posture_joints, dtype=float)
    t = np.arange(0, ticks + 1, every) * dt  # the times of the recorded ticks

    def run(x: NDArray) -> NDArray:
        """The true (n1, n2, d1, d2) every ``every`` ticks of a turn commanded at ``x``."""
        overrides = {
            "world.misalignment_deg": math.degrees(math.atan(math.hypot(x[0], x[1]))),
            "world.misalignment_direction_deg": math.degrees(math.atan2(x[1], x[0])),
            "world.offset": [x[2], x[3], config.world.offset[2]],
        }
        world = build_world(config.overlay(overrides))
        plant = world.plant
        q_start = np.array(plant.settings.q_start)
        q = q_start.copy()
        out = []
        for k in range(ticks + 1):
            if k % every == 0:
                tr = plant.truth()
                out.append([*tr.n, *tr.offset_m[:2]])
            pose, J = plant.robot.tool_pose_and_jacobian(q)
            twist = np.concatenate([np.zeros(3), c.turn_rate_rad_s * pose.rotation[:, 2]])
            J_pinv = np.linalg.pinv(J)
            null = np.eye(7) - J_pinv @ J
            q = q + dt * (J_pinv @ twist + null @ (posture * (q_start - q)))
            plant.command(q)
            world.step()
        return np.array(out)

    steps = zip((a, a, b, b), np.eye(4), strict=True)  # central differences, one column each
    M = np.stack([(run(s * e) - run(-s * e)) / (2.0 * s) for s, e in steps], axis=-1)  # (T, 4, 4)
    theta = c.turn_rate_rad_s * t
    keep = t >= 0.1
    B = _basis(theta[keep], harmonics)
    coeffs, *_ = np.linalg.lstsq(B, M[keep].reshape(int(keep.sum()), 16), rcond=None)
    return coeffs.reshape(2 * harmonics + 1, 4, 4), M[0]
