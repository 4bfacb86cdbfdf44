"""The envelope benchmark's report: the gain tuning, the table, the FAIL lines, the summary, and
its files (``envelope_benchmark.json``, the whole result; ``.csv``, one row per point)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from align_ctrl.metrics import fmt_or_na as num
from sim.bench.envelope import (
    KEPT_METRICS,
    TARGET_FINAL_DEG,
    TARGET_LATERAL_N,
    TARGET_SPEEDUP,
    VERDICTS,
    figure,
    point_text,
)
from sim.bench.report import bench_files, report_header, write_csv, write_json


def _stop_cell(o: dict[str, Any], width: int) -> str:
    status = o["status"]
    if status == "completed":
        return "no"
    prefix = {"stopped": "yes: ", "refused": "refused: ", "error": "error: "}.get(status, "")
    text = prefix + (o.get("reason") or status)
    return text if len(text) <= width else text[: width - 1] + "…"


# How the table marks a verdict.
_MARKS = {True: "ok", False: "FAIL", None: "n/a"}
_STOP_WIDTH = 30


def _run_cells(o: dict[str, Any]) -> str:
    return (
        f"{num(figure(o), '.5f'):>9} {num(figure(o, 'lateral_force_final_N'), '.4f'):>7}"
        f" {num(figure(o, 'convergence_time_s'), '.2f'):>6}"
        f"  {_stop_cell(o, _STOP_WIDTH):<{_STOP_WIDTH}}"
    )


def format_report(result: dict[str, Any]) -> str:
    """Header (scenario, machine, versions), the gain tuning, the table, FAIL lines, summary."""
    cfg = result["config"]
    rows = result["rows"]
    n = (len(cfg["misalignments_deg"]), len(cfg["directions_deg"]), len(cfg["offsets_mm"]))
    changes = cfg["base_changes"]
    changed = ", ".join(f"{k} = {v!r}" for k, v in changes.items()) if changes else "none"
    lines = report_header(
        f"envelope benchmark: {n[0]} misalignment(s) × {n[1]} direction(s) ×"
        f" {n[2]} offset(s) × {len(cfg['k_factors'])} k factor(s) = {len(rows)} points;"
        f" estimator vs best admittance (gain tuned per misalignment over"
        f" {len(cfg['admittance_gains'])} gains); {cfg['turns']:g} turn(s) per run,"
        f" seed {cfg['seed']}",
        result["machine"],
    )
    lines += [
        f"base configuration: changes from the embedded defaults: {changed}",
        f"k factor: contact.k = factor × world.contact.k ({cfg['world_contact_k']:g} N/m);"
        f" {result['runs']} runs on {result['executor']}",
    ]
    lines += ["", *_tuning_lines(result["tuning"]), "", *_table_lines(rows)]
    fails = _fail_lines(rows)
    notes = [
        f"note {point_text(r)}: {mode} {o['status']}: {o.get('reason')}"
        for r in rows
        for mode, o in (("estimator", r["estimator"]), ("admittance", r["admittance"]))
        if o["status"] in ("refused", "error")
    ]
    if fails or notes:
        lines += ["", *fails, *notes]
    lines += ["", *_summary_lines(result["summary"])]
    lines.append(f"benchmark wall time {result['wall_time_s']:.1f} s")
    return "\n".join(lines)


def _tuning_lines(tuning: list[dict[str, Any]]) -> list[str]:
    lines = ["admittance gain per misalignment (rad/s per N·m), final misalignment per gain"]
    for t in tuning:
        runs = ", ".join(
            f"{r['gain']:g}: {'' if r['status'] == 'completed' else r['status'] + ' '}"
            f"{num(r['final_deg'], '.5f')}°"
            for r in t["runs"]
        )
        lines.append(
            f"  {t['misalignment_deg']:>5g}° (at {point_text(t['point'])}): {runs}"
            f" → {t['chosen_gain']:g} ({t['why']})"
        )
    return lines


def _table_lines(rows: list[dict[str, Any]]) -> list[str]:
    run_head = f"{'final°':>9} {'lat N':>7} {'t0.1 s':>6}  {'stopped':<{_STOP_WIDTH}}"
    width = len(run_head)
    checks = (
        f"≤{TARGET_FINAL_DEG:g}°",
        f"≤{TARGET_LATERAL_N:g}N",
        "≤adm",
        f"{TARGET_SPEEDUP:g}×fast",
        "done",
    )
    lines = [
        f"{'':<35} | {'estimator':<{width}} | {'admittance (best gain)':<{width + 7}} |"
        " verdicts (estimator row)",
        f"{'mis°':>5} {'dir°':>5} {'offset mm':<18} {'k×':>4} | {run_head} |"
        f" {'gain':>6} {run_head} | " + " ".join(f"{c:>7}" for c in checks),
    ]
    for r in rows:
        offset = "(" + ", ".join(f"{v:g}" for v in r["offset_mm"]) + ")"
        v = r["verdicts"]
        marks = " ".join(f"{_MARKS[v[key]]:>7}" for key in VERDICTS)
        lines.append(
            f"{r['misalignment_deg']:>5g} {r['direction_deg']:>5g} {offset:<18}"
            f" {r['k_factor']:>4g} | {_run_cells(r['estimator'])} |"
            f" {r['admittance']['gain']:>6g} {_run_cells(r['admittance'])} | {marks}"
        )
    return lines


def _fail_lines(rows: list[dict[str, Any]]) -> list[str]:
    """One line per row that fails a verdict, with the reasons."""
    fails = []
    for r in rows:
        v, e, a = r["verdicts"], r["estimator"], r["admittance"]
        why = []
        if v["completed"] is False:
            why.append(f"estimator did not complete ({e['status']}: {e.get('reason')})")
        if v["final"] is False:
            why.append(f"final {num(figure(e), '.5f')}° > {TARGET_FINAL_DEG:g}°")
        if v["lateral"] is False:
            lat = figure(e, "lateral_force_final_N")
            why.append(f"lateral {num(lat, '.4f')} N > {TARGET_LATERAL_N:g} N")
        completed = e["status"] == "completed"
        if v["not_worse"] is False and completed:
            why.append(
                f"final {num(figure(e), '.5f')}° worse than admittance"
                f" {num(figure(a), '.5f')}° ({a['status']})"
            )
        t_est = figure(e, "convergence_time_s")
        t_adm = num(figure(a, "convergence_time_s"), ".2f")
        if v["faster"] is False and completed and t_est is None:
            why.append(f"did not converge (0.1°); admittance {t_adm} s ({a['status']})")
        elif v["faster"] is False and completed:
            why.append(
                f"converged at {t_est:.2f} s, admittance {t_adm} s ({a['status']}): not"
                f" {TARGET_SPEEDUP:g}× faster"
            )
        if not completed and e["status"] != "refused":
            why.append("not compared with the admittance (the estimator did not complete)")
        if why:
            fails.append(f"FAIL {point_text(r)}: " + "; ".join(why))
    return fails


def _summary_lines(s: dict[str, Any]) -> list[str]:
    statuses = ", ".join(f"{k} {v}" for k, v in sorted(s["estimator_status"].items()))
    lines = [f"summary: {s['rows']} estimator rows ({statuses})"]
    for key, label in VERDICTS.items():
        c = s["counts"][key]
        na = f" ({c['not_applicable']} n/a)" if c["not_applicable"] else ""
        lines.append(f"  {label}: {c['passed']}/{s['rows'] - c['not_applicable']} pass{na}")
    for key, label, spec, unit in (
        ("worst_final_deg", "worst estimator final misalignment (runs that servoed)", ".5f", "°"),
        ("worst_lateral_N", "worst estimator final lateral force (runs that servoed)", ".4f", " N"),
    ):
        w = s[key]
        text = "n/a" if w is None else f"{format(w['value'], spec)}{unit} ({point_text(w['at'])})"
        lines.append(f"  {label}: {text}")
    lines.append("  every row passes" if s["all_passed"] else "  FAIL: not every row passes")
    return lines


CSV_RUN_KEYS = ("status", "reason", *KEPT_METRICS, "wall_s")  # per run, "est_" / "adm_"


def _csv_row(r: dict[str, Any]) -> dict[str, Any]:
    row = {key: r[key] for key in ("misalignment_deg", "direction_deg")}
    row |= {f"offset_{axis}_mm": v for axis, v in zip("xyz", r["offset_mm"], strict=True)}
    row |= {"k_factor": r["k_factor"], "admittance_gain": r["admittance"]["gain"]}
    for prefix, o in (("est", r["estimator"]), ("adm", r["admittance"])):
        metrics = o.get("metrics") or {}
        for key in CSV_RUN_KEYS:
            row[f"{prefix}_{key}"] = o.get(key) if key in o else metrics.get(key)
    return row | {f"ok_{key}": "" if v is None else v for key, v in r["verdicts"].items()}


output_paths = bench_files("envelope_benchmark")


def write_outputs(result: dict[str, Any], out_dir: str | Path, force: bool = False) -> list[Path]:
    """Write the JSON and CSV into ``out_dir``; an existing file only with ``force``."""
    paths = output_paths(out_dir)
    existing = ", ".join(str(p) for p in paths if p.exists())
    if existing and not force:
        raise FileExistsError(f"{existing} exist(s); give another directory or --force")
    write_json(paths[0], result, allow_nan=False)
    write_csv(paths[1], (_csv_row(r) for r in result["rows"]))
    return paths
