"""The estimator benchmark's report: the tables, the figure and the files."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from align_ctrl.figures import new_figure
from sim.bench.report import bench_files, report_header, write_csv, write_json

_TABLE = (
    ("turn", "fraction_of_turn", "{:>5.2f}"),
    ("(a) est", "a_dir_err_median_deg", "{:>9.2e}"),
    ("(b) circle", "b_dir_err_median_deg", "{:>10.2e}"),
    ("(c) kin ñ", "c_dir_err_median_deg", "{:>9.2e}"),
    ("CRLB std", "crlb_dir_std_rms_deg", "{:>9.2e}"),
    ("(a) rms", "a_dir_err_rms_deg", "{:>9.2e}"),
    ("rms/CRLB", "a_rms_over_crlb", "{:>8.2f}"),
    ("(a) rep std", "a_dir_std_reported_median_deg", "{:>11.2e}"),
    ("(a) |mag| %", "a_mag_err_median_pct", "{:>11.2e}"),
)
_TABLE_2 = (
    ("turn", "fraction_of_turn", "{:>5.2f}"),
    ("rep mag std %", "a_mag_std_reported_median_pct", "{:>13.3g}"),
    ("k? |mag| %", "a_default_mag_err_median_pct", "{:>10.2e}"),
    ("k? mag std %", "a_default_mag_std_reported_median_pct", "{:>12.3g}"),
    ("k? rep std", "a_default_dir_std_reported_median_deg", "{:>10.2e}"),
    ("z rms", "a_z_rms", "{:>6.3f}"),
    ("k~ rms", "a_drawn_dir_err_rms_deg", "{:>9.2e}"),
    ("k~ rep std", "a_drawn_dir_std_reported_median_deg", "{:>10.2e}"),
    ("k~ z rms", "a_drawn_z_rms", "{:>8.2f}"),
    ("k~ |z|≤2", "a_drawn_z_within_2", "{:>8.2f}"),
    ("(b) |mag| %", "b_mag_err_median_pct", "{:>11.3g}"),
    ("(c) |mag| %", "c_mag_err_median_pct", "{:>11.3g}"),
)


def _table(rows: Sequence[dict[str, Any]], columns) -> list[str]:
    widths = [max(len(title), len(fmt.format(0.0))) for title, _, fmt in columns]
    cols = list(zip(columns, widths, strict=True))
    header = "  ".join(title.rjust(w) for (title, _, _), w in cols)
    body = ["  ".join(fmt.format(row[k]).rjust(w) for (_, k, fmt), w in cols) for row in rows]
    return [header, *body]


def _timing_line(name: str, stats: dict[str, float] | None) -> str:
    if stats is None:
        return f"  {name}: (no calls)"
    return (
        f"  {name}: median {stats['median_us']:.1f} µs, p90 {stats['p90_us']:.1f} µs,"
        f" p99 {stats['p99_us']:.1f} µs, max {stats['max_us']:.1f} µs ({stats['calls']} calls)"
    )


def format_report(result: dict[str, Any]) -> str:
    """The human-readable report: machine, the two tables, the z_G sweep, the timing lines."""
    cfg = result["config"]
    lines = [
        *report_header(
            f"estimator benchmark: {result['trials']} trials ({cfg['seeds']} seeds ×"
            f" {cfg['directions']} directions), |n| = tan {cfg['tilt_deg']:g}°,"
            f" K = {result['torque_scale_Nm']:.2f} N·m, noise {cfg['torque_noise_Nm']:g} N·m,"
            f" untared bias {cfg['torque_bias_Nm']:g} N·m, {cfg['rate_hz']:g} Hz,"
            f" {cfg['turn_period_s']:g} s per turn",
            result["machine"],
        ),
        "",
        "direction error |Δβ| in deg (median over trials unless 'rms'); (a) with k known"
        f" (torque_scale_rel_std = {cfg['k_known_rel_std']:g})",
        *_table(result["summary"], _TABLE),
        "",
        "magnitude and honesty: 'k?' = default settings (k ±50 %), 'k~' = true k drawn from the"
        " ±1 % prior; z = error / reported std",
        *_table(result["summary"], _TABLE_2),
    ]
    if result["z_noise_sweep"]:
        lines += [
            "",
            f"(a) fed z_G with white noise (plus the {cfg['calibration_error_deg']:g}° calibration"
            f" error), at {cfg['fractions'][-1]:g} turn:",
            "  z noise deg  settings   trials  |Δβ| median deg  |mag| median %  K̂/K median"
            "  alarmed  raised",
        ]
        medians = ("dir_err_median_deg", "mag_err_median_pct", "torque_scale_ratio_median")
        for row in result["z_noise_sweep"]:
            d, m, k = ("—" if row[key] is None else format(row[key], ".3g") for key in medians)
            lines.append(
                f"  {row['z_noise_deg']:>11.1e}  {row['settings']:<9}  {row['trials']:>6d}"
                f"  {d:>15}  {m:>14}  {k:>11}"
                f"  {row['alarm_fraction']:>7.2f}  {row['raised_fraction']:>6.2f}"
            )
        raised = sorted({m for row in result["z_noise_sweep"] for m in row["raised"]})
        lines += [f"  update() raised: {m}" for m in raised]
    timing = result["timing"]
    refit = f"(a) update() with refit (every {timing['solve_interval']}th)"
    circle = f"(b) circle fit of {timing['circle_fit_batch']['points']} points (batch)"
    lines += [
        "",
        f"cost ({timing['input']}; gc enabled: {timing['gc_enabled']}):",
        _timing_line("(a) update(), every call", timing["update_all"]),
        _timing_line("(a) update() without refit", timing["update_without_refit"]),
        _timing_line(refit, timing["update_with_refit"]),
        _timing_line("(a) estimate() refit", timing["estimate_refit"]),
        _timing_line(circle, timing["circle_fit_batch"]),
        f"benchmark wall time {result['wall_time_s']:.1f} s",
    ]
    return "\n".join(lines)


def _draw(result: dict[str, Any], path: Path) -> None:
    rows = result["summary"]
    x = [r["fraction_of_turn"] for r in rows]
    fig = new_figure(11.0, 4.2)
    ax_dir, ax_mag = fig.subplots(1, 2)
    direction = (
        ("a_dir_err_rms_deg", "(a) estimator, rms error", "C0", "-o"),
        ("a_dir_err_median_deg", "(a) estimator, median |error|", "C0", "--."),
        ("a_dir_std_reported_median_deg", "(a) estimator, reported std", "C0", ":"),
        ("b_dir_err_median_deg", "(b) circle fit (θ-blind)", "C1", "-s"),
        ("c_dir_err_median_deg", "(c) mean ñ(z_G), kinematic", "C2", "-^"),
        ("crlb_dir_std_rms_deg", "(d) Cramér–Rao bound (rms std)", "k", "--"),
    )
    magnitude = (
        ("a_mag_err_median_pct", "(a) k known, median |error|", "C0", "-o"),
        ("a_mag_std_reported_median_pct", "(a) k known, reported std", "C0", ":"),
        ("a_default_mag_std_reported_median_pct", "(a) default k prior, reported std", "C3", ":"),
        ("b_mag_err_median_pct", "(b) circle fit", "C1", "-s"),
        ("c_mag_err_median_pct", "(c) mean ñ(z_G)", "C2", "-^"),
    )
    for ax, series, floor, title, ylabel in (
        (ax_dir, direction, 0.0, "direction of n", "direction error (deg)"),
        (ax_mag, magnitude, 1e-12, "magnitude |n|", "relative magnitude error (%)"),
    ):
        for key, label, color, style in series:
            ax.plot(x, [max(r[key], floor) for r in rows], style, color=color, label=label)
        ax.set(title=title, xlabel="fraction of a turn seen", ylabel=ylabel)
        ax.set(xscale="log", yscale="log")
        ax.set_xticks(x, [f"{v:g}" for v in x])
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="best")
    cfg = result["config"]
    fig.suptitle(
        f"estimator benchmark: {result['trials']} trials, |n| = tan {cfg['tilt_deg']:g}°,"
        f" noise {cfg['torque_noise_Nm']:g} N·m, bias {cfg['torque_bias_Nm']:g} N·m"
    )
    fig.savefig(path, dpi=110)


output_paths = bench_files("estimator_benchmark", (".json", ".csv", ".png"))


def write_outputs(result: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """Write ``estimator_benchmark.{json,csv,png}`` into ``out_dir`` (created); their paths."""
    json_path, csv_path, png_path = output_paths(out_dir)
    write_json(json_path, result)
    write_csv(csv_path, result["summary"])
    _draw(result, png_path)
    return [json_path, csv_path, png_path]
