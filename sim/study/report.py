"""The report of a gain study: best gains, Pareto fronts, heatmaps and gain effects.

Computed from ``results.csv`` alone, so it can be redrawn at any time, also mid-study. A gain
set is one combination of the gain columns, its points its scenarios; a point is good with no
error, converged (the tilt stayed below 0.1° to the end) and no supervisor stop. A gain set's
value is the median over its good points, its worst the maximum. Gain sets are compared in
the robust tier, those with the highest share of good points, so fast-but-fragile never wins.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from align_ctrl.cli.common import write_atomic
from align_ctrl.figures import new_figure
from align_ctrl.metrics import fmt_or_na
from sim.study.output import STUDY_NAME, csv_bytes, read_manifest, read_results
from sim.study.params import GAINS
from sim.study.spec import GAIN_NAMES, SCENARIO_NAMES

# (metric, label, file stem) of each Pareto front against the convergence time.
FRONTS = (
    ("peak_torque_Nm", "peak torque", "pareto_front"),
    ("torque_rms_first_half_turn_Nm", "torque RMS over the first half turn", "pareto_front_rms"),
)

# (title, metric column, unit): each is minimised.
OBJECTIVES: tuple[tuple[str, str, str], ...] = (
    ("fastest convergence", "convergence_time_s", "s"),
    ("lowest final misalignment", "misalignment_final_deg", "deg"),
    ("lowest peak torque", "peak_torque_Nm", "N·m"),
    ("lowest settled torque", "settled_torque_Nm", "N·m"),
)
_MAX_CATEGORIES = 15  # more distinct values than this are binned (random studies)
_BINS = 8


def _good(row: dict[str, Any]) -> bool:
    failed = row.get("error") or row.get("supervisor_stops") or row.get("stop_reason")
    return not failed and row.get("convergence_time_s") is not None


def _finite(values: Sequence[Any]) -> np.ndarray:
    arr = np.array([v for v in values if v is not None], dtype=float)
    return arr[np.isfinite(arr)]


def _median(values: Sequence[Any]) -> float | None:
    arr = _finite(values)
    return float(np.median(arr)) if arr.size else None


class GainSet:
    """One gain combination and the summary of its points (see the module docstring)."""

    def __init__(self, gains: dict[str, Any], rows: list[dict[str, Any]]) -> None:
        self.gains, self.rows = gains, rows
        self.good = [r for r in rows if _good(r)]
        self.share_good = len(self.good) / len(rows)

    def median(self, metric: str) -> float | None:
        return _median([r.get(metric) for r in self.good])

    def worst(self, metric: str) -> float | None:
        arr = _finite([r.get(metric) for r in self.good])
        return float(arr.max()) if arr.size else None


def _sort_key(key: tuple) -> tuple:
    return tuple((0, v, "") if isinstance(v, int | float) else (1, 0.0, str(v)) for v in key)


def gain_sets(rows: list[dict[str, Any]]) -> list[GainSet]:
    """Rows grouped by their gain columns, sorted by the gain values (so the report, ties
    included, does not depend on the order of the rows)."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(tuple(row.get(g) for g in GAIN_NAMES), []).append(row)
    return [
        GainSet(dict(zip(GAIN_NAMES, key, strict=True)), groups[key])
        for key in sorted(groups, key=_sort_key)
    ]


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the non-dominated points, both coordinates minimised, by x (of identical
    points the first)."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1], i))
    front, best_y = [], math.inf
    for i in order:
        if points[i][1] < best_y:
            front.append(i)
            best_y = points[i][1]
    return front


def _varied(rows: list[dict[str, Any]], names: Sequence[str]) -> list[str]:
    """Names with more than one value, most distinct values first (ties: column order)."""
    counts = {n: len({r.get(n) for r in rows}) for n in names}
    return sorted((n for n in names if counts[n] > 1), key=lambda n: -counts[n])


def _fmt(value: Any) -> str:
    return fmt_or_na(value, ".4g" if isinstance(value, float) else "")


def _levels(values: list[float]) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Levels of one numeric gain: (level index of each value, labels, level positions)."""
    arr = np.asarray(values, dtype=float)
    unique = np.unique(arr)
    if unique.size <= _MAX_CATEGORIES:
        return np.searchsorted(unique, arr), [f"{u:.3g}" for u in unique], unique
    edges = np.unique(np.quantile(arr, np.linspace(0.0, 1.0, _BINS + 1)))
    index = np.clip(np.searchsorted(edges, arr, side="right") - 1, 0, edges.size - 2)
    labels = [f"{a:.3g}–{b:.3g}" for a, b in itertools.pairwise(edges)]
    members = [arr[index == k] for k in range(edges.size - 1)]
    centres = np.array([np.median(m) if m.size else np.nan for m in members])
    return index, labels, centres


def _base_line(study: dict[str, Any]) -> str:
    """The summary's line on the base configuration the points are overlays on."""
    base = study.get("base_config")
    if not isinstance(base, dict):
        return "- base configuration: not recorded (a study.json of an older version)"
    changes = base.get("changes") or {}
    shown = "; ".join(f"`{key} = {value!r}`" for key, value in sorted(changes.items()))
    where = f" ({base['file']})" if base.get("file") else ""
    but = f" but {shown}" if changes else ""
    return f"- base configuration{where}: the embedded defaults{but}"


def _gains_text(gains: dict[str, Any], names: Sequence[str]) -> str:
    return ", ".join(f"{n} = {_fmt(gains[n])}" for n in names) or "(defaults)"


def _draw_pareto(
    coords: list[tuple[float, float]], front: list[int], path: Path, title: str, label: str
) -> None:
    fig = new_figure(7.5, 5.5)
    ax = fig.subplots()
    xs, ys = [c[0] for c in coords], [c[1] for c in coords]
    ax.scatter(xs, ys, s=14, color="0.6", label="gain sets (median over scenarios)")
    fx, fy = [xs[i] for i in front], [ys[i] for i in front]
    ax.step(fx, fy, where="post", color="C3", lw=1.2)
    ax.scatter(fx, fy, s=30, color="C3", zorder=3, label="Pareto front")
    for k, (x, y) in enumerate(zip(fx, fy, strict=True), start=1):
        ax.annotate(str(k), (x, y), xytext=(4, 4), textcoords="offset points", fontsize=8)
    ylabel = f"{label} (N·m), median over scenarios"
    ax.set(xlabel="convergence time (s), median over scenarios", ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)


def _heatmap(
    used: list[dict[str, Any]], gx: str, gy: str, metric: str, good_only: bool, path: Path
) -> None:
    """Median of ``metric`` in each (gx, gy) cell of the ``used`` rows (those without an
    error), over the scenarios and the other gains."""
    ix, xlabels, _ = _levels([r[gx] for r in used])
    iy, ylabels, _ = _levels([r[gy] for r in used])
    value = np.full((len(ylabels), len(xlabels)), np.nan)
    share = np.zeros_like(value)
    for j, i in itertools.product(range(len(ylabels)), range(len(xlabels))):
        cell = [r for r, a, b in zip(used, ix, iy, strict=True) if a == i and b == j]
        if not cell:
            continue
        good = [r for r in cell if _good(r)]
        share[j, i] = len(good) / len(cell)
        m = _median([r.get(metric) for r in (good if good_only else cell)])
        value[j, i] = np.nan if m is None else m
    fig = new_figure(1.8 + 0.75 * len(xlabels), 1.6 + 0.45 * len(ylabels))
    ax = fig.subplots()
    import matplotlib
    from matplotlib.colors import LogNorm

    finite = value[np.isfinite(value)]
    decades = finite.size and finite.min() > 0 and finite.max() / finite.min() > 10
    norm = LogNorm(finite.min(), finite.max()) if decades else None  # misalignments span decades
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.85")  # grey: no data
    masked = np.ma.masked_invalid(value)
    image = ax.imshow(masked, origin="lower", aspect="auto", cmap=cmap, norm=norm)
    fig.colorbar(image, ax=ax, label=metric)
    if value.size <= 150:  # annotate: value and the share of good points
        for (j, i), v in np.ndenumerate(value):
            text = "–" if np.isnan(v) else f"{v:.3g}"
            ax.text(i, j, f"{text}\n{100 * share[j, i]:.0f}%", ha="center", va="center", fontsize=6)
    ax.set_xticks(range(len(xlabels)), xlabels, rotation=45, ha="right", fontsize=7)
    ax.set_yticks(range(len(ylabels)), ylabels, fontsize=7)
    ax.set(xlabel=gx, ylabel=gy)
    over = "good points" if good_only else "all points"
    title = f"{metric}: median over scenarios and other gains ({over});\ncell: value, % good"
    ax.set_title(title, fontsize=9)
    fig.savefig(path, dpi=110)


def _draw_effects(used: list[dict[str, Any]], gains: list[str], path: Path) -> None:
    """One row per gain: median (and 25–75 % band) of each objective against its value, over
    the ``used`` rows."""
    fig = new_figure(3.4 * len(OBJECTIVES), 2.6 * len(gains))
    axes = np.atleast_2d(fig.subplots(len(gains), len(OBJECTIVES), squeeze=False))
    for row_axes, gain in zip(axes, gains, strict=True):
        index, labels, centres = _levels([r[gain] for r in used])
        log_x = bool(np.all(centres > 0)) and centres.max() / centres.min() >= 10
        for ax, (title, metric, unit) in zip(row_axes, OBJECTIVES, strict=True):
            share, bands = [], []
            for k in range(len(labels)):
                level = [r for r, i in zip(used, index, strict=True) if i == k]
                good = [r for r in level if _good(r)]
                share.append(len(good) / len(level) if level else np.nan)
                pool = good if metric == "convergence_time_s" else level
                arr = _finite([r.get(metric) for r in pool])
                bands.append(
                    [np.median(arr), *np.quantile(arr, [0.25, 0.75])] if arr.size else [np.nan] * 3
                )
            med, lo, hi = np.array(bands).T
            ax.fill_between(centres, lo, hi, color="C0", alpha=0.2, lw=0)
            ax.plot(centres, med, "o-", color="C0", ms=3)
            if metric == "convergence_time_s":
                twin = ax.twinx()
                twin.plot(centres, np.array(share) * 100, "s--", color="C1", ms=3, lw=0.8)
                twin.set_ylim(-5, 105)
                twin.set_ylabel("good points (%)", color="C1", fontsize=7)
                twin.tick_params(labelsize=7)
            if log_x:
                ax.set_xscale("log")
                ax.minorticks_off()  # the log minor labels (2×10⁰ …) pile up on short ranges
            ticks = np.isfinite(centres)
            ax.set_xticks(centres[ticks], [f"{c:.3g}" for c in centres[ticks]])
            if len(labels) > 5:
                ax.tick_params(axis="x", labelrotation=45)
            ax.set_xlabel(gain, fontsize=8)
            ax.set_ylabel(f"{metric} ({unit})", fontsize=7)
            ax.set_title(title, fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    fig.suptitle("effect of each gain: median over scenarios and the other gains (band: 25–75 %)")
    fig.savefig(path, dpi=110)


def _csv_tail(s: GainSet) -> list[Any]:
    """The last columns of a gain set's CSV row: good and all points, then the gains."""
    return [len(s.good), len(s.rows), *(s.gains[g] for g in GAIN_NAMES)]


def _best_gains(
    tier: list[GainSet], shown: Sequence[str], out_dir: Path, written: list[Path]
) -> list[str]:
    """The summary's best gains per objective among ``tier``; writes best_gains.csv."""
    md = [
        "## Best gains per objective",
        "",
        f"Among the {len(tier)} gain set(s) with the highest share of good points"
        f" ({100 * tier[0].share_good:.0f} % of their scenarios); value = median over those"
        " scenarios, worst = maximum.",
        "",
        "| objective | gains | median | worst | good / points |",
        "| --- | --- | --- | --- | --- |",
    ]
    rows: list[list[Any]] = [
        ["objective", "metric", "median", "worst", "good", "points", *GAIN_NAMES]
    ]
    for title, metric, unit in OBJECTIVES:
        scored = [s for s in tier if s.median(metric) is not None]
        if not scored:
            md.append(f"| {title} | n/a | n/a | n/a | |")
            continue
        best = min(scored, key=lambda s: s.median(metric))
        med, worst = best.median(metric), best.worst(metric)
        md.append(
            f"| {title} | {_gains_text(best.gains, shown)} | {_fmt(med)} {unit} |"
            f" {_fmt(worst)} {unit} | {len(best.good)} / {len(best.rows)} |"
        )
        rows.append([title, metric, med, worst, *_csv_tail(best)])
    written.append(out_dir / "best_gains.csv")
    write_atomic(written[-1], csv_bytes(rows))
    return md


def _front(
    tier: list[GainSet],
    front_of: tuple[str, str, str],
    shown: Sequence[str],
    name: str,
    out_dir: Path,
    written: list[Path],
) -> list[str]:
    """The summary's Pareto front of one of :data:`FRONTS` over the tier; writes its CSV and
    figure. (The peak torque is the grasp transient, hardly moved by the gains; the first
    half turn's torque RMS is the trade-off they do move.)"""
    metric, label, stem = front_of
    pairs = [(s, (s.median("convergence_time_s"), s.median(metric))) for s in tier]
    candidates = [s for s, xy in pairs if None not in xy]
    coords = [xy for _, xy in pairs if None not in xy]
    front = pareto_front(coords)
    md = [
        "",
        f"## Pareto front: convergence time vs {label}",
        "",
        "Gain sets of the same tier that no other is both faster and gentler than"
        " (medians over scenarios), fastest first.",
        "",
        f"| # | convergence time (s) | {label} (N·m) | gains |",
        "| --- | --- | --- | --- |",
    ]
    rows = [["rank", "convergence_time_s", metric, "good", "points", *GAIN_NAMES]]
    for k, i in enumerate(front, start=1):
        (x, y), c = coords[i], candidates[i]
        md.append(f"| {k} | {_fmt(x)} | {_fmt(y)} | {_gains_text(c.gains, shown)} |")
        rows.append([k, x, y, *_csv_tail(c)])
    written += [out_dir / f"{stem}.csv", out_dir / f"{stem}.png"]
    write_atomic(written[-2], csv_bytes(rows))
    title = f"{name}: convergence time vs {label} ({len(front)} on the front)"
    _draw_pareto(coords, front, written[-1], title, label)
    return [*md, ""]


def _overview(rows: list[dict[str, Any]], study: dict[str, Any], sets: int) -> list[str]:
    """The summary's list of what the study holds."""
    varied_gains, varied_scen = _varied(rows, GAIN_NAMES), _varied(rows, SCENARIO_NAMES)
    good = sum(_good(r) for r in rows)
    errors = sum(bool(r.get("error")) for r in rows)
    stops = sum(bool(r.get("supervisor_stops") or r.get("stop_reason")) for r in rows)
    never = sum(1 for r in rows if not r.get("error") and r.get("convergence_time_s") is None)
    return [
        f"- points: {len(rows)}"
        + (f" of {study['points']}" if study.get("points") else "")
        + f" ({sets} gain sets; varied gains: {', '.join(varied_gains) or 'none'};"
        f" varied scenario parameters: {', '.join(varied_scen) or 'none'})",
        f"- path: {', '.join(sorted({str(r.get('path')) for r in rows}))}"
        + (f", {study['turns']} turn(s) per episode" if "turns" in study else ""),
        _base_line(study),
        f"- good (converged to 0.1°, no supervisor stop, no error): {good}"
        f" ({100 * good / len(rows):.1f} %); never converged: {never};"
        f" supervisor stops: {stops}; errors: {errors}",
        "",
    ]


def _figures(rows: list[dict[str, Any]], out_dir: Path, written: list[Path]) -> list[str]:
    """The heatmaps over the two most-varied numeric gains and the gain effects."""
    numeric = [g for g in _varied(rows, GAIN_NAMES) if g in GAINS]
    used = [r for r in rows if not r.get("error")]
    md = []
    if len(numeric) >= 2:
        gx, gy = numeric[0], numeric[1]
        for metric, good_only, file in (
            ("misalignment_final_deg", False, "heatmap_misalignment_final.png"),
            ("convergence_time_s", True, "heatmap_convergence_time.png"),
        ):
            written.append(out_dir / file)
            _heatmap(used, gx, gy, metric, good_only, written[-1])
        md.append(f"Heatmaps over {gx} × {gy} (the two most-varied gains).")
    else:
        md.append("Heatmaps need two varied numeric gains; this study has fewer (not drawn).")
    if numeric:
        written.append(out_dir / "gain_effects.png")
        _draw_effects(used, numeric, written[-1])
    else:
        md.append("No numeric gain varies: gain_effects.png not drawn.")
    return md


def write_report(results_csv: str | Path, out_dir: str | Path) -> list[Path]:
    """Write the study report into ``out_dir``; the files written (``summary.md`` says why
    one is missing)."""
    results_csv, out_dir = Path(results_csv), Path(out_dir)
    if not (results_csv.exists() or results_csv.is_symlink()):
        raise FileNotFoundError(f"{results_csv} does not exist; run the study first")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = read_results(results_csv)
    manifest = results_csv.parent / STUDY_NAME
    study = read_manifest(manifest) if manifest.exists() or manifest.is_symlink() else {}
    name = study.get("name", results_csv.parent.name)
    written: list[Path] = []
    md = [f"# Gain study `{name}`", ""]
    if not rows:
        md += ["results.csv has no rows yet.", ""]
    else:
        sets = gain_sets(rows)
        md += _overview(rows, study, len(sets))
        best = max(s.share_good for s in sets)  # the robust tier: the highest share of good
        tier = [s for s in sets if best > 0 and s.share_good == best]
        shown = _varied(rows, GAIN_NAMES) or list(GAIN_NAMES)
        if tier:
            md += _best_gains(tier, shown, out_dir, written)
            for front in FRONTS:
                md += _front(tier, front, shown, name, out_dir, written)
        else:
            md += [
                "No point converged without a supervisor stop: no best gains and no Pareto"
                " front (best_gains.csv, pareto_front.* not written).",
                "",
            ]
        md += _figures(rows, out_dir, written)
        md += ["", "## Files", "", *[f"- {p.name}" for p in written], "- summary.md", ""]
    written.append(out_dir / "summary.md")
    write_atomic(written[-1], "\n".join(md))
    return written
