"""``align-ctrl bench sensing``: the closed loop from each sensing source, on the MuJoCo world.

Three tables (docs/sensing.md): the configuration's scenario in every direction once per
``[sensing]`` source (``valve``; ``wrist`` with the tool load wrong by ``wrist_mass_error`` and
``wrist_com_error_m``; ``joints`` for ``joint_turns``); the wrist baselines, the torque
admittance and the adaptive peer (Karayiannidis et al. 2016, β = 0), each at the gains
:func:`bracket_search` picks by :func:`tuning_score`, run for ``baseline_turns`` beside the
estimator; and a joint-torque noise σ × drift factor sweep. Every run is one closed loop of
the overlaid configuration on a process pool.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from align_ctrl.cli.common import usable_cpus
from align_ctrl.config import AlignConfig
from align_ctrl.metrics import convergence_time
from align_ctrl.metrics import fmt_or_na as num
from sim.bench.envelope import run_point
from sim.bench.report import machine_info
from sim.closed_loop import run_closed_loop
from sim.study.runner import open_executor

ADMITTANCE_GAINS = tuple(0.005 * 2.0**i for i in range(6))  # 0.005 .. 0.16 rad/s per N·m
# The adaptive peer's doubling grid: α (rad/s per N·m) and γ (s/rad²); β = 0 (docs/controller.md).
ADAPTIVE_ALPHAS = tuple(2.0**i for i in range(-5, 4))  # 1/32 .. 8
ADAPTIVE_GAMMAS = tuple(2.0**i for i in range(-2, 6))  # 1/4 .. 32
# Where each baseline's search starts (grid indices): the basins a coarse look found.
ADMITTANCE_PROBES = ((3,),)  # 0.04
ADAPTIVE_PROBES = ((6, 3), (3, 3))  # (α 2, γ 2), (α 1/4, γ 2)
# The runs that score one grid point: (direction °, world.seed), one turn each.
TUNING_CASES = ((0.0, 0), (90.0, 1))
_ADAPTIVE_KEYS = ("controller.adaptive_torque_gain", "controller.adaptive_axis_gain")


def bracket_search(
    axes: tuple[tuple[float, ...], ...],
    probes: tuple[tuple[int, ...], ...],
    score: Callable[[tuple[float, ...]], float],
) -> tuple[tuple[int, ...], dict[tuple[int, ...], float]]:
    """The best grid point (indices into ``axes``) and every score taken (by indices): from
    the best probe, move to a better neighbour one step along an axis until none is, so the
    best point's neighbours are all scored and no better. ``score``: of values, lower wins."""
    scores: dict[tuple[int, ...], float] = {}

    def scored(point: tuple[int, ...]) -> float:
        if point not in scores:
            scores[point] = score(tuple(axis[i] for axis, i in zip(axes, point, strict=True)))
        return scores[point]

    best = min(probes, key=scored)
    while True:
        neighbours = [
            (*best[:k], best[k] + step, *best[k + 1 :])
            for k in range(len(axes))
            for step in (-1, 1)
            if 0 <= best[k] + step < len(axes[k])
        ]
        better = min(neighbours, key=scored, default=best)
        if not scored(better) < scored(best):
            return best, scores
        best = better


def turn_figures(base: AlignConfig, overrides: dict[str, Any]) -> dict[str, Any]:
    """One run: ``{"status", "reason", "wall_s", "turns"}``, per whole turn its final and
    last-half-turn maximum misalignment and the convergence time of the run cut there. Never
    raises an ``Exception``: a run that cannot run has no turns."""
    start = time.perf_counter()
    out: dict[str, Any] = {"status": "error", "reason": None, "turns": []}
    try:
        run = run_closed_loop(base.overlay(overrides))
    except Exception as error:
        out["reason"], out["wall_s"] = f"{type(error).__name__}: {error}", 0.0
        return out
    out["status"] = "completed" if run.stop_reason is None else "stopped"
    out["reason"] = run.stop_reason
    alpha = np.unwrap(run.alpha)
    reached = np.maximum.accumulate(np.abs(alpha - alpha[0])) / (2.0 * math.pi)  # turns
    tilt_deg = np.degrees(run.tilt_true_rad)
    n_turns = round(float(reached[-1]))  # a run of k turns ends a hair short of k
    for k in range(1, n_turns + 1):
        end = reached.size if k == n_turns else int(np.searchsorted(reached, k)) + 1
        last_half = reached[:end] > k - 0.5
        turn = {
            "final_deg": float(tilt_deg[end - 1]),
            "max_last_half_deg": float(np.max(tilt_deg[:end][last_half])),
            "convergence_time_s": convergence_time(run.t[:end], run.tilt_true_rad[:end]),
        }
        out["turns"].append(turn)
    out["wall_s"] = time.perf_counter() - start
    return out


def tuning_score(runs: list[dict[str, Any]]) -> float:
    """Mean over the tuning cases of the maximum misalignment over the first turn's last
    half, °; a run that did not complete scores infinity."""
    if any(r["status"] != "completed" or not r["turns"] for r in runs):
        return math.inf
    return float(np.mean([r["turns"][0]["max_last_half_deg"] for r in runs]))


@dataclass(frozen=True)
class Baseline:
    """A wrist baseline: its controller mode, its tuned keys with one grid axis each, the
    search's start points (grid indices) and the keys it fixes."""

    name: str  # the controller.mode it runs
    title: str
    unit: str
    keys: tuple[str, ...]
    axes: tuple[tuple[float, ...], ...]
    probes: tuple[tuple[int, ...], ...]
    fixed: tuple[tuple[str, float], ...] = ()

    def overrides(self, values: tuple[float, ...]) -> dict[str, Any]:
        tuned = dict(zip(self.keys, values, strict=True))
        return {"controller.mode": self.name, **dict(self.fixed), **tuned}


BASELINES = (
    Baseline(
        "admittance",
        "torque admittance",
        "rad/s per N·m",
        ("controller.admittance_gain",),
        (ADMITTANCE_GAINS,),
        ADMITTANCE_PROBES,
    ),
    Baseline(
        "adaptive",
        "adaptive axis estimation (Karayiannidis et al. 2016)",
        "α rad/s per N·m, γ s/rad²",
        _ADAPTIVE_KEYS,
        (ADAPTIVE_ALPHAS, ADAPTIVE_GAMMAS),
        ADAPTIVE_PROBES,
        (("controller.adaptive_torque_integral_gain", 0.0),),
    ),
)


@dataclass(frozen=True)
class SensingBenchConfig:
    """The grid; ``base``: what every run overlays (on MuJoCo: the world with gravity)."""

    base: AlignConfig
    directions_deg: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)
    noises_Nm: tuple[float, ...] = (0.01, 0.03, 0.05, 0.1, 0.3)
    drift_factors: tuple[float, ...] = (0.0, 1.0, 5.0)
    wrist_mass_error: float = 0.05
    wrist_com_error_m: float = 0.005
    joint_turns: float = 2.0
    baselines: tuple[Baseline, ...] = BASELINES
    tuning_cases: tuple[tuple[float, int], ...] = TUNING_CASES
    baseline_turns: float = 3.0
    workers: int | None = None


def source_overrides(config: SensingBenchConfig, source: str) -> dict[str, Any]:
    """The overrides of a ``[sensing]`` source's runs (the wrist's with its tool-load error)."""
    s = config.base.sensing
    if source == "wrist":
        com = list(s.tool_com_m)
        com[0] += config.wrist_com_error_m
        mass = (1.0 + config.wrist_mass_error) * s.tool_mass_kg
        return {"sensing.source": "wrist", "sensing.tool_mass_kg": mass, "sensing.tool_com_m": com}
    if source == "joints":
        return {"sensing.source": "joints", "runner.turns": config.joint_turns}
    return {"sensing.source": "valve"}


def _tasks(config: SensingBenchConfig) -> list[tuple[str, dict[str, Any], dict[str, Any]]]:
    """(table, labels, overrides) of every run."""
    out = []
    for source in ("valve", "wrist", "joints"):
        for d in config.directions_deg:
            overrides = {**source_overrides(config, source), "world.misalignment_direction_deg": d}
            out.append(("sources", {"source": source, "direction_deg": d}, overrides))
    drift = config.base.world.joint_torque.drift_Nm_per_s
    for sigma in config.noises_Nm:
        for factor in config.drift_factors:
            overrides = {
                **source_overrides(config, "joints"),
                "world.misalignment_direction_deg": config.directions_deg[0],
                "world.joint_torque.noise_Nm": sigma,
                "world.joint_torque.drift_Nm_per_s": [factor * v for v in drift],
            }
            out.append(("sweep", {"noise_Nm": sigma, "drift_factor": factor}, overrides))
    return out


def run_sensing_benchmark(
    config: SensingBenchConfig, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Every run of the grid, JSON-ready."""
    start = time.perf_counter()
    say = progress or (lambda text: None)
    base = config.base.overlay({"world.engine": "mujoco"})
    tasks = _tasks(config)
    results: dict[str, list] = {"sources": [], "sweep": []}
    workers = min(config.workers if config.workers is not None else usable_cpus(), usable_cpus())
    with open_executor(workers, None, len(tasks)) as (pool, where):
        say(f"bench sensing: {len(tasks)} runs, then the baselines' searches, on {where}")
        futures = [(table, labels, pool.submit(run_point, base, o)) for table, labels, o in tasks]
        for i, (table, labels, future) in enumerate(futures, start=1):
            outcome = future.result()
            results[table].append({**labels, **outcome})
            final = _metric(outcome, "misalignment_final_deg")
            text = "n/a" if final is None else f"{final:.5f}°"
            say(f"[{i}] {table} {labels}: {outcome['status']}, final {text}")
        baselines = [_tune_and_run(pool, base, config, b, say) for b in config.baselines]
    return {
        "machine": machine_info(),
        "grid": {
            "directions_deg": list(config.directions_deg),
            "noises_Nm": list(config.noises_Nm),
            "drift_factors": list(config.drift_factors),
            "wrist_mass_error": config.wrist_mass_error,
            "wrist_com_error_m": config.wrist_com_error_m,
            "joint_turns": config.joint_turns,
            "tuning_cases": [list(c) for c in config.tuning_cases],
            "baseline_turns": config.baseline_turns,
            "joint_torque_default": base.world.joint_torque.model_dump(mode="json"),
        },
        **results,
        "baselines": baselines,
        "wall_s": time.perf_counter() - start,
    }


def _tune_and_run(
    pool, base: AlignConfig, config: SensingBenchConfig, b: Baseline, say: Callable[[str], None]
) -> dict[str, Any]:
    """One baseline: its gains by :func:`bracket_search`, then in every direction."""
    wrist = source_overrides(config, "wrist")

    def submit(values: tuple[float, ...], d: float, **keys: Any):
        keys = {**wrist, **b.overrides(values), "world.misalignment_direction_deg": d, **keys}
        return pool.submit(turn_figures, base, keys)

    def score(values: tuple[float, ...]) -> float:
        futures = [submit(values, d, **{"world.seed": seed}) for d, seed in config.tuning_cases]
        value = tuning_score([f.result() for f in futures])
        say(f"{b.name} tuning {list(values)}: score {value:.4f}°")
        return value

    best, scores = bracket_search(b.axes, b.probes, score)
    gains = tuple(axis[i] for axis, i in zip(b.axes, best, strict=True))
    turns = {"runner.turns": config.baseline_turns}
    futures = [(d, submit(gains, d, **turns)) for d in config.directions_deg]
    directions = []
    for d, future in futures:
        directions.append({"direction_deg": d, **future.result()})
        say(f"{b.name} (wrist, gains {list(gains)}) {d:g}°: {directions[-1]['status']}")
    return {
        "name": b.name,
        "title": b.title,
        "unit": b.unit,
        "axes": [list(axis) for axis in b.axes],
        "gains": list(gains),
        "interior": all(0 < i < len(axis) - 1 for axis, i in zip(b.axes, best, strict=True)),
        "scores": [
            [*(axis[i] for axis, i in zip(b.axes, point, strict=True)), value]
            for point, value in sorted(scores.items())
        ],
        "directions": directions,
    }


def _metric(row: dict[str, Any], key: str) -> float | None:
    return (row.get("metrics") or {}).get(key)


def format_report(result: dict[str, Any]) -> str:
    g = result["grid"]
    jt = g["joint_torque_default"]
    lines = [
        "sensing benchmark (MuJoCo world, gravity on): the configuration's scenario per"
        " direction, per [sensing] source",
        f"machine: {result['machine'].get('cpu')}, python {result['machine'].get('python')}",
        f"wrist: tool load believed {100 * g['wrist_mass_error']:+.0f} % in mass and"
        f" {1e3 * g['wrist_com_error_m']:+.0f} mm along x in its centre of mass, 1 turn; joints:"
        f" {g['joint_turns']:g} turns, [world.joint_torque] noise {jt['noise_Nm']} N·m, offsets"
        f" {jt['offset_Nm']} N·m, drift {jt['drift_Nm_per_s']} N·m/s",
        "",
        f"  {'source':8s} {'dir °':>6s} {'final °':>9s} {'lateral N':>10s} {'conv s':>7s}"
        f" {'turns':>6s}  stop",
    ]
    lines += [_source_line(row) for row in result["sources"]]
    lines += ["", baseline_report(result["baselines"], g["tuning_cases"], result["sources"])]
    lines += ["", "  worst final per source:"]
    for source in ("valve", "wrist", "joints"):
        rows = [r for r in result["sources"] if r["source"] == source]
        finals = [f for r in rows if (f := _metric(r, "misalignment_final_deg")) is not None]
        worst = num(max(finals) if finals else None, ".5f")
        lines.append(f"    {source}: {worst}° over {len(finals)} completed runs")
    lines += [
        "",
        f"joint-torque sweep: final misalignment (°) after {g['joint_turns']:g} turns at"
        f" {g['directions_deg'][0]:g}°, noise σ × drift factor (× the default drift)",
        "  σ N·m   " + "".join(f"{'drift ×' + format(f, 'g'):>13s}" for f in g["drift_factors"]),
    ]
    sweep = {(r["noise_Nm"], r["drift_factor"]): r for r in reversed(result["sweep"])}
    for sigma in g["noises_Nm"]:
        cells = ""
        for row in (sweep[sigma, factor] for factor in g["drift_factors"]):
            value = _metric(row, "misalignment_final_deg")
            cells += f"{num(value, '.5f') if row['status'] == 'completed' else row['status']:>13s}"
        lines.append(f"  {sigma:<8g}{cells}")
    lines += ["", f"benchmark wall time {result['wall_s']:.1f} s"]
    return "\n".join(lines)


def _source_line(row: dict[str, Any]) -> str:
    stop = "" if row["status"] == "completed" else f"{row['status']}: {row.get('reason')}"
    return (
        f"  {row['source']:8s} {row['direction_deg']:6.0f}"
        f" {num(_metric(row, 'misalignment_final_deg'), '.5f'):>9s}"
        f" {num(_metric(row, 'lateral_force_final_N'), '.4f'):>10s}"
        f" {num(_metric(row, 'convergence_time_s'), '.2f'):>7s}"
        f" {num(_metric(row, 'turns'), '.3f'):>6s}  {stop}"
    )


def _turn(row: dict[str, Any] | None, k: int) -> dict[str, Any]:
    """Figures at the end of turn ``k`` (1-based; -1 the last) of a :func:`turn_figures` row."""
    turns = (row or {}).get("turns") or []
    return turns[k - 1 if k > 0 else k] if len(turns) >= abs(k) else {}


_VERDICT = "est ≥ 2× faster than the better, no worse"


def baseline_report(
    baselines: list[dict[str, Any]],
    cases: list[list[float]],
    sources: list[dict[str, Any]] | None = None,
) -> str:
    """The baselines' searches, then each per direction at turn 1 and its last turn beside the
    wrist estimator of ``sources`` (if given), with the verdict against the better one."""
    where = ", ".join(f"{d:g}° seed {seed:g}" for d, seed in cases)
    lines = [
        "  the baselines from the wrist, each at the point of its doubling grid with the lowest"
        f" score: the mean over ({where}) of the maximum misalignment (°) over the last half"
        " of the first turn (inf: a run stopped)",
    ]
    for b in baselines:
        edge = "interior" if b["interior"] else "ON THE GRID'S EDGE"
        lines.append(f"  {b['title']}: gains {b['gains']} ({b['unit']}), {edge} of {b['axes']}")
        lines += [f"    {point[:-1]}: {point[-1]:.4f}" for point in b["scores"]]
    estimator = {r["direction_deg"]: r for r in sources or [] if r["source"] == "wrist"}
    header = f"  {'dir °':>6s}"
    for b in baselines:
        n = max(len(r.get("turns") or []) for r in b["directions"])
        for label in (f"{b['name'][:3]} t1 final°", f"t{n} final°"):
            header += f" | {label:>13s} {'conv s':>6s} {'max½°':>7s}"
    lines.append(f"{header} | {'est final°':>10s} {'conv s':>6s} | {_VERDICT}")
    for i, d in enumerate(row["direction_deg"] for row in baselines[0]["directions"]):
        lines.append(_direction_line(d, [b["directions"][i] for b in baselines], estimator.get(d)))
    for b in baselines:
        done = [r for r in b["directions"] if r.get("turns")]
        by = {
            k: sum(_turn(r, k).get("convergence_time_s") is not None for r in done) for k in (1, -1)
        }
        lines.append(
            f"  {b['title']}: converged (0.1°, to the end of the turn) in {by[1]} of the"
            f" {len(done)} directions run by turn 1, {by[-1]} by its last turn"
        )
    return "\n".join(lines)


def _direction_line(d: float, rows: list[dict[str, Any]], e: dict[str, Any] | None) -> str:
    """One direction: the baselines at turn 1 and their last turn, the estimator, the verdict."""
    cells, finals, convs, ran = f"  {d:6.0f}", [], [], True
    for row in rows:
        for k in (1, -1):
            t = _turn(row, k)
            cells += (
                f" | {num(t.get('final_deg'), '.4f'):>13s}"
                f" {num(t.get('convergence_time_s'), '.2f'):>6s}"
                f" {num(t.get('max_last_half_deg'), '.4f'):>7s}"
            )
        first = _turn(row, 1)
        ran = ran and row["status"] == "completed" and bool(first)
        finals += [first["final_deg"]] if first else []
        convs += [first["convergence_time_s"]] if first.get("convergence_time_s") else []
    e_final = _metric(e or {}, "misalignment_final_deg")
    e_conv = _metric(e or {}, "convergence_time_s")
    ok = None
    if ran and finals and None not in (e_final, e_conv):
        faster = not convs or 2.0 * e_conv <= min(convs)  # neither converged: faster
        ok = faster and e_final <= min(finals)
    verdict = "n/a" if ok is None else ("yes" if ok else "NO")
    return f"{cells} | {num(e_final, '.5f'):>10s} {num(e_conv, '.2f'):>6s} | {verdict}"
