"""``align-ctrl bench sensing``: the closed loop from each sensing source, on the MuJoCo world.

Two tables (issue 16, docs/sensing.md):

* **sources**: the README scenario (the configuration's world: 5° at each direction, its grasp
  offset) in every direction, once per source of ``[sensing]``: ``valve`` (the F/T under the
  valve, one turn), ``wrist`` (the F/T at the wrist with the controller's tool load wrong by
  ``wrist_mass_error`` in mass and ``wrist_com_error_m`` along the tool's x axis, one turn),
  ``joints`` (the seven joint torques with ``[world.joint_torque]``'s noise, offsets and
  drift, ``joint_turns`` turns). Per row: final misalignment, final lateral force,
  convergence time (0.1°), stopped or not and why.
* **the torque admittance from the wrist**: the same wrist runs with ``controller.mode =
  "admittance"``, its gain the best of ``admittance_gains`` (smallest final misalignment at
  the first direction), beside the estimator: the issue asks the estimator to converge at least
  twice as fast as it and to end no worse.
* **joint-torque sweep**: the ``joints`` source at the first direction, final misalignment
  after ``joint_turns`` turns for every joint-torque noise σ × drift factor (× the
  configuration's ``drift_Nm_per_s``), so a user can read what their arm's sensors allow.

Every run is :func:`sim.bench.envelope.run_point` (one :func:`sim.closed_loop.run_closed_loop`
of the overlaid configuration) on a process pool. What the issue also asks beside these rows,
the adaptive axis-estimation peer of Karayiannidis et al. with the wrist F/T, is not
implemented yet: the report says so instead of a column.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from align_ctrl.config import AlignConfig
from sim.bench.envelope import run_point, usable_cpus
from sim.bench.estimator import machine_info
from sim.study.runner import _executor

DIRECTIONS_DEG = (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)
NOISES_NM = (0.01, 0.03, 0.05, 0.1, 0.3)
DRIFT_FACTORS = (0.0, 1.0, 5.0)
ADMITTANCE_GAINS = (0.005, 0.01, 0.02, 0.04, 0.08)


@dataclass(frozen=True)
class SensingBenchConfig:
    """The grid (module docstring); ``base`` is the configuration every run overlays (its world
    engine is set to MuJoCo: the only world with a wrist sensor and gravity)."""

    base: AlignConfig
    directions_deg: tuple[float, ...] = DIRECTIONS_DEG
    noises_Nm: tuple[float, ...] = NOISES_NM
    drift_factors: tuple[float, ...] = DRIFT_FACTORS
    wrist_mass_error: float = 0.05
    wrist_com_error_m: float = 0.005
    joint_turns: float = 2.0
    admittance_gains: tuple[float, ...] = ADMITTANCE_GAINS
    workers: int | None = None


def _source_overrides(config: SensingBenchConfig, source: str) -> dict[str, Any]:
    s = config.base.sensing
    if source == "wrist":
        com = list(s.tool_com_m)
        com[0] += config.wrist_com_error_m
        return {
            "sensing.source": "wrist",
            "sensing.tool_mass_kg": (1.0 + config.wrist_mass_error) * s.tool_mass_kg,
            "sensing.tool_com_m": com,
        }
    if source == "joints":
        return {"sensing.source": "joints", "runner.turns": config.joint_turns}
    return {"sensing.source": "valve"}


def _tasks(config: SensingBenchConfig) -> list[tuple[str, dict[str, Any], dict[str, Any]]]:
    """(table, labels, overrides) of every run."""
    out = []
    for source in ("valve", "wrist", "joints"):
        for d in config.directions_deg:
            labels = {"source": source, "direction_deg": d}
            overrides = {**_source_overrides(config, source), "world.misalignment_direction_deg": d}
            out.append(("sources", labels, overrides))
    drift = config.base.world.joint_torque.drift_Nm_per_s
    for sigma in config.noises_Nm:
        for factor in config.drift_factors:
            labels = {"noise_Nm": sigma, "drift_factor": factor}
            overrides = {
                **_source_overrides(config, "joints"),
                "world.misalignment_direction_deg": config.directions_deg[0],
                "world.joint_torque.noise_Nm": sigma,
                "world.joint_torque.drift_Nm_per_s": [factor * v for v in drift],
            }
            out.append(("sweep", labels, overrides))
    return out


def run_sensing_benchmark(
    config: SensingBenchConfig, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Every run of the grid; returns ``{"machine", "grid", "sources", "sweep", "wall_s"}``."""
    start = time.perf_counter()
    base = config.base.overlay({"world.engine": "mujoco"})
    tasks = _tasks(config)
    results: dict[str, list] = {"sources": [], "sweep": []}
    workers = min(config.workers if config.workers is not None else usable_cpus(), usable_cpus())
    wrist = {**_source_overrides(config, "wrist"), "controller.mode": "admittance"}
    tuning = [
        {
            **wrist,
            "controller.admittance_gain": gain,
            "world.misalignment_direction_deg": config.directions_deg[0],
        }
        for gain in config.admittance_gains
    ]
    results["admittance_tuning"], results["admittance"] = [], []
    with _executor(workers, None, len(tasks) + 2 * len(tuning)) as (pool, where):
        if progress:
            progress(
                f"bench sensing: {len(tasks)} + {len(tuning)} + {len(config.directions_deg)}"
                f" runs on {where}"
            )
        futures = [(table, labels, pool.submit(run_point, base, o)) for table, labels, o in tasks]
        futures += [
            (
                "admittance_tuning",
                {"gain": o["controller.admittance_gain"]},
                pool.submit(run_point, base, o),
            )
            for o in tuning
        ]
        for i, (table, labels, future) in enumerate(futures, start=1):
            outcome = future.result()
            results[table].append({**labels, **outcome})
            if progress:
                final = (outcome.get("metrics") or {}).get("misalignment_final_deg")
                text = "n/a" if final is None else f"{final:.5f}°"
                progress(f"[{i}] {table} {labels}: {outcome['status']}, final {text}")
        completed = [
            r
            for r in results["admittance_tuning"]
            if r["status"] == "completed" and r.get("metrics")
        ]
        best = min(completed, key=lambda r: r["metrics"]["misalignment_final_deg"], default=None)
        gain = None if best is None else best["gain"]
        if gain is not None:
            later = [
                (
                    d,
                    pool.submit(
                        run_point,
                        base,
                        {
                            **wrist,
                            "controller.admittance_gain": gain,
                            "world.misalignment_direction_deg": d,
                        },
                    ),
                )
                for d in config.directions_deg
            ]
            for d, future in later:
                outcome = future.result()
                results["admittance"].append({"direction_deg": d, "gain": gain, **outcome})
                if progress:
                    progress(f"admittance (wrist, gain {gain}) {d}°: {outcome['status']}")
    return {
        "machine": machine_info(),
        "grid": {
            "directions_deg": list(config.directions_deg),
            "noises_Nm": list(config.noises_Nm),
            "drift_factors": list(config.drift_factors),
            "wrist_mass_error": config.wrist_mass_error,
            "wrist_com_error_m": config.wrist_com_error_m,
            "joint_turns": config.joint_turns,
            "admittance_gains": list(config.admittance_gains),
            "joint_torque_default": base.world.joint_torque.model_dump(mode="json"),
        },
        **results,
        "wall_s": time.perf_counter() - start,
    }


def _cell(value: float | None, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def _metric(row: dict[str, Any], key: str) -> float | None:
    return (row.get("metrics") or {}).get(key)


def format_report(result: dict[str, Any]) -> str:
    g = result["grid"]
    lines = [
        "sensing benchmark (MuJoCo world, gravity on): the configuration's scenario per"
        " direction, per [sensing] source",
        f"machine: {result['machine'].get('cpu')}, python {result['machine'].get('python')}",
        f"wrist: tool load believed {100 * g['wrist_mass_error']:+.0f} % in mass and"
        f" {1e3 * g['wrist_com_error_m']:+.0f} mm along x in its centre of mass, 1 turn; joints:"
        f" {g['joint_turns']:g} turns, [world.joint_torque] noise"
        f" {g['joint_torque_default']['noise_Nm']} N·m, offsets"
        f" {g['joint_torque_default']['offset_Nm']} N·m, drift"
        f" {g['joint_torque_default']['drift_Nm_per_s']} N·m/s",
        "",
        f"  {'source':8s} {'dir °':>6s} {'final °':>9s} {'lateral N':>10s} {'conv s':>7s}"
        f" {'turns':>6s}  stop",
    ]
    for row in result["sources"]:
        lines.append(_source_line(row))
    lines += ["", _admittance_lines(result)]
    lines += ["", "  worst final per source:"]
    for source in ("valve", "wrist", "joints"):
        finals = [
            _metric(r, "misalignment_final_deg") for r in result["sources"] if r["source"] == source
        ]
        finals = [f for f in finals if f is not None]
        worst = _cell(max(finals) if finals else None, ".5f")
        lines.append(f"    {source}: {worst}° over {len(finals)} completed runs")
    lines += [
        "",
        f"joint-torque sweep: final misalignment (°) after {g['joint_turns']:g} turns at"
        f" {g['directions_deg'][0]:g}°, noise σ × drift factor (× the default drift)",
        "  σ N·m   " + "".join(f"{'drift ×' + format(f, 'g'):>13s}" for f in g["drift_factors"]),
    ]
    for sigma in g["noises_Nm"]:
        cells = []
        for factor in g["drift_factors"]:
            row = next(
                r for r in result["sweep"] if r["noise_Nm"] == sigma and r["drift_factor"] == factor
            )
            value = _metric(row, "misalignment_final_deg")
            text = _cell(value, ".5f") if row["status"] == "completed" else row["status"]
            cells.append(f"{text:>13s}")
        lines.append(f"  {sigma:<8g}" + "".join(cells))
    lines += [
        "",
        "not in these tables yet (issue 16): the adaptive axis-estimation controller of"
        " Karayiannidis et al. with the wrist F/T",
        f"benchmark wall time {result['wall_s']:.1f} s",
    ]
    return "\n".join(lines)


def _source_line(row: dict[str, Any]) -> str:
    stop = "" if row["status"] == "completed" else f"{row['status']}: {row.get('reason')}"
    return (
        f"  {row['source']:8s} {row['direction_deg']:6.0f}"
        f" {_cell(_metric(row, 'misalignment_final_deg'), '.5f'):>9s}"
        f" {_cell(_metric(row, 'lateral_force_final_N'), '.4f'):>10s}"
        f" {_cell(_metric(row, 'convergence_time_s'), '.2f'):>7s}"
        f" {_cell(_metric(row, 'turns'), '.3f'):>6s}  {stop}"
    )


def _admittance_lines(result: dict[str, Any]) -> str:
    """The wrist admittance (best gain) against the wrist estimator, per direction."""
    rows = result.get("admittance") or []
    if not rows:
        return "  torque admittance from the wrist: no tuned gain completed a turn"
    gain = rows[0]["gain"]
    estimator = {r["direction_deg"]: r for r in result["sources"] if r["source"] == "wrist"}
    lines = [
        f"  torque admittance from the wrist (gain {gain} rad/s per N·m, the best of"
        f" {result['grid']['admittance_gains']} at {rows[0]['direction_deg']:g}°) beside the"
        " wrist estimator:",
        f"  {'dir °':>6s} {'adm final °':>12s} {'adm conv s':>11s} {'est final °':>12s}"
        f" {'est conv s':>11s}  est ≥ 2× faster, no worse",
    ]
    for r in rows:
        e = estimator.get(r["direction_deg"], {})
        a_final, a_conv = _metric(r, "misalignment_final_deg"), _metric(r, "convergence_time_s")
        e_final, e_conv = _metric(e, "misalignment_final_deg"), _metric(e, "convergence_time_s")
        ok = None
        if None not in (e_final, e_conv, a_final):
            faster = a_conv is None or e_conv * 2.0 <= a_conv
            ok = faster and e_final <= a_final
        verdict = "n/a" if ok is None else ("yes" if ok else "NO")
        lines.append(
            f"  {r['direction_deg']:6.0f} {_cell(a_final, '.5f'):>12s} {_cell(a_conv, '.2f'):>11s}"
            f" {_cell(e_final, '.5f'):>12s} {_cell(e_conv, '.2f'):>11s}  {verdict}"
        )
    return "\n".join(lines)
