"""Closed-loop metrics on synthetic runs with known answers, and the plot."""

import json
import math

import numpy as np
import pytest

from align_ctrl.metrics import (
    TILT_TOLERANCE_RAD,
    ClosedLoopRecord,
    closed_loop_metrics,
    draw_closed_loop,
)

DT = 1e-3  # s, one tick
INF = math.inf
# Gen3-like: joints 1, 3, 5, 7 continuous, 2, 4, 6 limited.
Q_LOWER = np.array([-INF, -2.24, -INF, -2.57, -INF, -2.09, -INF])
Q_UPPER = -Q_LOWER


def synthetic_run(
    duration_s: float = 6.0,
    tilt0_rad: float = math.radians(4.0),
    rate_per_s: float = 1.5,
    valve_rate_rad_s: float = 2.0 * math.pi / 2.0,  # one turn every 2 s
    direction: float = 1.0,
    beta_rad: float = 0.7,
) -> dict:
    """Tilt decaying exponentially, torque loop ∝ |n| (two periods per turn), limits kept."""
    t = np.arange(round(duration_s / DT) + 1) * DT
    tilt = tilt0_rad * np.exp(-rate_per_s * t)
    n_true = np.tan(tilt)[:, None] * [math.cos(beta_rad), math.sin(beta_rad)]
    alpha = direction * valve_rate_rad_s * t
    amplitude = 38.7 * np.tan(tilt)  # K |n|, N·m
    tau = np.column_stack([amplitude * np.sin(2 * alpha), np.zeros_like(t), np.zeros_like(t)])
    return {
        "t": t,
        "n_true": n_true,
        "tilt_true_rad": tilt,
        "lateral_force_N": 20.0 * np.tan(tilt),
        "tau_valve": tau,
        "theta_valve": alpha,
        "q": np.zeros((t.size, 7)),
        "q_lower": Q_LOWER,
        "q_upper": Q_UPPER,
        "qp_ok": np.ones(t.size, dtype=bool),
    }


def test_exponential_decay_converges_at_the_predicted_time():
    tilt0, rate = math.radians(4.0), 1.5
    record = ClosedLoopRecord(**synthetic_run(tilt0_rad=tilt0, rate_per_s=rate))
    m = closed_loop_metrics(record, "exp", wall_s=1.25)
    expected = math.log(tilt0 / TILT_TOLERANCE_RAD) / rate  # 2.459 s
    assert m["convergence_time_s"] == pytest.approx(expected, abs=DT)
    assert m["misalignment_initial_deg"] == pytest.approx(4.0, rel=1e-12)
    assert m["misalignment_final_deg"] == pytest.approx(4.0 * math.exp(-rate * 6.0), rel=1e-9)
    assert m["lateral_force_final_N"] == pytest.approx(20.0 * math.tan(tilt0 * math.exp(-9.0)))
    assert m["turns"] == pytest.approx(3.0)
    assert m["ticks"] == 6001
    assert m["duration_s"] == pytest.approx(6.0)
    assert m["wall_s"] == 1.25
    assert m["real_time_factor"] == pytest.approx(4.8)
    assert m["controller"] == "exp"
    assert m["joint_limit_violations"] == 0
    assert m["qp_failures"] == 0
    assert m["supervisor_stops"] == 0
    json.dumps(m, allow_nan=False)  # JSON-ready


def test_never_converged_is_null():
    record = ClosedLoopRecord(**synthetic_run(rate_per_s=0.1))  # 4° → 2.2° in 6 s
    m = closed_loop_metrics(record, "slow")
    assert m["convergence_time_s"] is None
    assert m["wall_s"] is None
    assert m["real_time_factor"] is None
    json.dumps(m, allow_nan=False)


def test_already_aligned_converges_at_zero():
    record = ClosedLoopRecord(**synthetic_run(tilt0_rad=math.radians(0.05)))
    assert closed_loop_metrics(record, "ok")["convergence_time_s"] == 0.0


def test_a_transient_excursion_restarts_the_convergence_clock():
    run = synthetic_run(tilt0_rad=math.radians(4.0), rate_per_s=3.0)  # below 0.1° at 1.23 s
    run["tilt_true_rad"][4000] = math.radians(0.2)  # a kick at t = 4 s
    m = closed_loop_metrics(ClosedLoopRecord(**run), "kicked")
    assert m["convergence_time_s"] == pytest.approx(4.0 + DT)


@pytest.mark.parametrize("direction", [1.0, -1.0])
@pytest.mark.parametrize("wrapped", [False, True])
def test_half_turn_torque_rms_of_a_known_sinusoid(direction, wrapped):
    run = synthetic_run(rate_per_s=0.0, direction=direction)  # constant loop for now
    alpha = run["theta_valve"]
    progress = np.abs(alpha)
    # |τ_xy| = A |sin 2α|: A = 2 N·m in the first half turn, 0.5 N·m in the last, 1 between.
    last = progress > progress[-1] - np.pi
    amplitude = np.where(progress < np.pi, 2.0, np.where(last, 0.5, 1.0))
    run["tau_valve"] = np.column_stack(
        [amplitude * np.sin(2 * alpha), np.zeros_like(alpha), np.full_like(alpha, 0.3)]
    )
    if wrapped:  # a valve angle reported in (−π, π]
        run["theta_valve"] = np.angle(np.exp(1j * alpha))
    m = closed_loop_metrics(ClosedLoopRecord(**run), "sine")
    assert m["turns"] == pytest.approx(3.0)
    # 1000 ticks per half turn: a tick more or less at a boundary (rounding of a wrapped
    # angle) moves the RMS by 1e-3 at most.
    tol = 2e-3 if wrapped else 1e-12
    assert m["torque_rms_first_half_turn_Nm"] == pytest.approx(2.0 / math.sqrt(2), rel=tol)
    assert m["torque_rms_last_half_turn_Nm"] == pytest.approx(0.5 / math.sqrt(2), rel=tol)
    assert m["peak_torque_Nm"] == pytest.approx(2.0, rel=1e-6)  # τ_z does not count
    # last 10 % = the last 0.6 s (0.3 turn) of the 0.5 N·m amplitude
    t = run["t"]
    settled = np.abs(run["tau_valve"][t >= t[-1] - 0.1 * (t[-1] - t[0]), 0])
    assert m["settled_torque_Nm"] == pytest.approx(math.sqrt(np.mean(settled**2)), rel=1e-12)


def test_settled_torque_is_the_rms_over_the_last_tenth():
    run = synthetic_run()
    run["tau_valve"] = np.zeros_like(run["tau_valve"])
    run["tau_valve"][run["t"] >= 5.3, :2] = (0.3, 0.4)  # |τ_xy| = 0.5 N·m from 5.3 s on
    m = closed_loop_metrics(ClosedLoopRecord(**run), "step")
    assert m["settled_torque_Nm"] == pytest.approx(0.5)
    assert m["torque_rms_first_half_turn_Nm"] == 0.0


def test_less_than_half_a_turn_has_no_half_turn_rms():
    run = synthetic_run(duration_s=0.9)  # 0.45 turn
    m = closed_loop_metrics(ClosedLoopRecord(**run), "short")
    assert m["turns"] == pytest.approx(0.45)
    assert m["torque_rms_first_half_turn_Nm"] is None
    assert m["torque_rms_last_half_turn_Nm"] is None


def test_joint_limit_violations_ignore_continuous_joints():
    run = synthetic_run(duration_s=1.0)
    q = run["q"]
    q[:, [0, 2, 4, 6]] = np.linspace(-50.0, 50.0, len(q))[:, None]  # continuous: any angle
    q[100:110, 1] = 2.3  # joint 2 above its 2.24 rad limit: 10 ticks
    q[105:120, 5] = -2.2  # joint 6 below −2.09: 15 ticks, 5 of them shared with joint 2
    q[200, 3] = 2.57  # exactly at the limit: not a violation
    run["qp_ok"][[3, 500, 501]] = False
    m = closed_loop_metrics(ClosedLoopRecord(**run), "limits")
    assert m["joint_limit_violations"] == 20
    assert m["qp_failures"] == 3


def test_record_counts_qp_failures_and_supervisor_stops():
    run = synthetic_run(duration_s=2.0)
    run["qp_ok"] = np.arange(run["t"].size) % 100 != 7
    record = ClosedLoopRecord(**run, supervisor_stops=("torque limit 2.0 N·m exceeded",))
    assert record.ticks == run["t"].size
    assert record.supervisor_stops == ("torque limit 2.0 N·m exceeded",)
    m = closed_loop_metrics(record, "rec")
    assert m["qp_failures"] == 20
    assert m["supervisor_stops"] == 1


def test_record_checks_shapes():
    run = synthetic_run(duration_s=0.1)
    with pytest.raises(ValueError, match=r"tau_valve must have shape \(101, 3\)"):
        ClosedLoopRecord(**(run | {"tau_valve": run["tau_valve"][:, :2]}))
    with pytest.raises(ValueError, match="non-decreasing"):
        ClosedLoopRecord(**(run | {"t": run["t"][::-1]}))
    with pytest.raises(ValueError, match="q_lower <= q_upper"):
        ClosedLoopRecord(**(run | {"q_lower": Q_UPPER, "q_upper": Q_LOWER}))


def test_draw_closed_loop_writes_a_png(tmp_path):
    fast = ClosedLoopRecord(**synthetic_run(rate_per_s=1.5))
    slow = ClosedLoopRecord(**synthetic_run(rate_per_s=0.3, beta_rad=-1.0))
    short = ClosedLoopRecord(**synthetic_run(duration_s=1.5))  # under two turns
    path = tmp_path / "closed_loop.png"
    draw_closed_loop({"qp-admittance": fast, "baseline": slow, "short": short}, path)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 20_000
