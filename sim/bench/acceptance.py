"""The closed-loop acceptance scenarios (tests/test_closed_loop.py), printed one line each.

``python3 -m sim.bench.acceptance``: the 8 directions, the baselines under an untared bias,
the robustness cases and the nominal-calibration case, each one turn of the default
configuration with the keys the test changes; about 25 one-turn runs. The
tests assert the bounds; this prints the figures the docs quote.
"""

from align_ctrl.config import AlignConfig
from align_ctrl.configure import robot_kinematics
from align_ctrl.metrics import closed_loop_metrics
from sim.closed_loop import run_closed_loop, to_record

D = AlignConfig()
LIM = robot_kinematics(D)


def m(keys, mode="estimator"):
    run = run_closed_loop(D.overlay({"controller.mode": mode, **keys}), record_every=10)
    r = to_record(run, LIM.lower_limits, LIM.upper_limits)
    out = closed_loop_metrics(r, mode, wall_s=run.wall_s)
    out["events"] = len(run.events)
    return out


def line(label, mode, x):
    print(
        f"{label:<22} {mode:<10} initial {x['misalignment_initial_deg']:.3f}° final"
        f" {x['misalignment_final_deg']:.4f}° lateral {x['lateral_force_final_N']:.3f} N peak"
        f" {x['peak_torque_Nm']:.3f} N·m limit_violations {x['joint_limit_violations']}"
        f" events {x['events']}",
        flush=True,
    )


def direction(d, **k):
    return {"world.misalignment_direction_deg": d, **k}


def main() -> None:
    for d in range(0, 360, 45):
        line(f"direction {d}°", "estimator", m(direction(d)))
    bias = direction(30.0, **{"world.sensor.bias": [0, 0, 0, 0.05, -0.03, 0]})
    est = m(bias)
    line("bias (0.05,-0.03) N·m", "estimator", est)
    best = None
    for g in (0.01, 0.02, 0.05):
        a = m({**bias, "controller.admittance_gain": g}, "admittance")
        print(f"   admittance gain {g}: final {a['misalignment_final_deg']:.4f}°", flush=True)
        if best is None or a["misalignment_final_deg"] < best[1]["misalignment_final_deg"]:
            best = (g, a)
    line(f"bias, best gain {best[0]}", "admittance", best[1])
    ol = m(bias, "open-loop")
    line("bias (0.05,-0.03) N·m", "open-loop", ol)
    print(
        f"ratio admittance/estimator final misalignment:"
        f" {best[1]['misalignment_final_deg'] / est['misalignment_final_deg']:.1f}x; estimator peak"
        f" {est['peak_torque_Nm']:.3f} <= open-loop peak {ol['peak_torque_Nm']:.3f}:"
        f" {est['peak_torque_Nm'] <= ol['peak_torque_Nm'] + 1e-9}"
    )
    cases = [
        ("latency 2 ms", {"world.sensor.latency_s": 0.002}),
        ("bias 0.05 N·m", {"world.sensor.bias": [0, 0, 0, 0.05, 0, 0]}),
        ("k +40%", {"contact.k": 1.4e4}),
        ("k -40%", {"contact.k": 0.6e4}),
        ("sensor yaw 10°", {"world.sensor.mount_rpy_deg": [0, 0, -10.0]}),
        ("bearing friction 0.02", {"world.valve.coulomb_Nm": 0.02}),
        ("F/T gain error ±3%", {"world.sensor.gain": [1.03, 0.97, 1.0, 1.02, 0.98, 1.0]}),
    ]
    for label, keys in cases:
        line(label, "estimator", m(direction(200.0, **keys)))
    nominal = {"dq": [0.0] * 7, "dl": [[0.0] * 3] * 8}
    line("calibration nominal", "estimator", m(direction(30.0, **{"robot.calibration": nominal})))


if __name__ == "__main__":
    main()
