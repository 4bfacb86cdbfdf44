"""Figures of the contact model (the paper's Fig. 3, the full-turn double loop): the curves
(:func:`torque_loops`, also as CSV) apart from their drawing, on an Agg canvas without pyplot,
so nothing here needs a display or touches pyplot's global state."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from align_ctrl.model import ValveContact, theta_star_printed

# The paper varies n2 with n1 = 0 (Fig. 3) but does not print the values; these span the
# small-misalignment range it discusses (±1.1° to ±3.4° of tilt).
FIG3_N2_VALUES = (-0.06, -0.04, -0.02, 0.02, 0.04, 0.06)
# An oblique misalignment for the full-turn panel, so the double loop is not axis-aligned.
FULL_TURN_N = (0.03, -0.04)
CSV_COLUMNS = ("curve", "n1", "n2", "alpha", "theta_star", "tau_x", "tau_y", "tau_z")
CSV_COLUMNS += ("f_x", "f_y", "f_z")


@dataclass(frozen=True)
class TorqueLoop:
    """One curve τ_V(α) at the equilibrium θ*(α); arrays in {V}, rad, N·m, N."""

    label: str
    n1: float
    n2: float
    alpha: NDArray[np.float64]
    theta_star: NDArray[np.float64]
    tau_valve: NDArray[np.float64]
    force_valve: NDArray[np.float64]


def torque_loops(
    model: ValveContact,
    n_values: Sequence[tuple[float, float]],
    alpha_range: tuple[float, float],
    samples: int,
    prefix: str = "e",
) -> list[TorqueLoop]:
    """Evaluate the model along ``alpha_range`` (rad) for each ``(n1, n2)``."""
    if samples < 3:
        raise ValueError(f"samples must be >= 3; got {samples}")
    alpha = np.linspace(alpha_range[0], alpha_range[1], samples)
    loops = []
    for i, (n1, n2) in enumerate(n_values, start=1):
        force, tau = model.wrench(alpha, n1, n2)
        theta = model.theta_star(alpha, n1, n2)
        loops.append(TorqueLoop(f"{prefix}{i}", float(n1), float(n2), alpha, theta, tau, force))
    return loops


def write_loops_csv(loops: Sequence[TorqueLoop], path: str | Path) -> None:
    """One row per sample: curve label, n, α, θ*, τ_V and f_V in {V} (rad, N·m, N)."""
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(CSV_COLUMNS)
        for loop in loops:
            table = np.column_stack([loop.alpha, loop.theta_star, loop.tau_valve, loop.force_valve])
            head = [loop.label, repr(loop.n1), repr(loop.n2)]
            writer.writerows(head + [f"{x:.12g}" for x in row] for row in table)


def new_figure(width_in: float, height_in: float):
    """A matplotlib Figure on an Agg canvas (no pyplot, no display), constrained layout."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def tau_plane(ax, title: str) -> None:
    """``ax`` as the τ_x–τ_y plane: titled, labelled, equal axes, faint zero lines."""
    ax.set(title=title, xlabel="τ_x (N·m)", ylabel="τ_y (N·m)")
    ax.axhline(0.0, color="0.8", lw=0.6, zorder=0)
    ax.axvline(0.0, color="0.8", lw=0.6, zorder=0)
    ax.set_aspect("equal", adjustable="datalim")


def draw_n_arrow(ax, n, scale: float, color, lw: float = 1.6, label: str | None = None) -> None:
    """``n`` × ``scale`` as an arrow from the origin (with a legend entry if ``label``)."""
    tip = (scale * n[0], scale * n[1])
    ax.annotate(
        "", xy=tip, xytext=(0.0, 0.0), arrowprops={"arrowstyle": "-|>", "color": color, "lw": lw}
    )
    ax.plot([0.0, tip[0]], [0.0, tip[1]], alpha=0.0)  # annotations do not extend the limits
    if label is not None:
        ax.plot([], [], color=color, lw=lw, label=label)


def draw_torque_ellipses(
    model: ValveContact, half_turn: Sequence[TorqueLoop], full_turn: TorqueLoop, path: str | Path
) -> None:
    """Draw Fig. 3 (half-turn loops e_i with their n vectors) and the full-turn double loop;
    the n arrows are scaled by 2 k r_G r_V (then as long as their loop's first-order diameter)."""
    fig = new_figure(15.0, 4.8)
    ax_fig3, ax_full, ax_time = fig.subplots(1, 3)
    _draw_fig3(ax_fig3, model, half_turn)
    _draw_full_turn(ax_full, model, full_turn)
    alpha, tau = full_turn.alpha, full_turn.tau_valve
    turns = (alpha - alpha[0]) / (2.0 * np.pi)
    ax_time.plot(turns, tau, label=["τ_x", "τ_y", "τ_z"])
    ax_time.set(xlabel="valve rotation (turns)", ylabel="torque (N·m)")
    ax_time.set_title("two torque periods per turn (frequency ratio 2);\nτ_z = −n·τ_xy is O(|n|²)")
    ax_time.legend(fontsize=8)
    ax_time.grid(alpha=0.3)
    fig.savefig(path, dpi=110)


def _draw_fig3(ax, model: ValveContact, half_turn: Sequence[TorqueLoop]) -> None:
    """The paper's Fig. 3: the half-turn loops e_i, each with its n arrow."""
    colors = [f"C{i % 10}" for i in range(len(half_turn))]
    names = [f"${lp.label[0]}_{{{lp.label[1:]}}}$" for lp in half_turn]  # e1 → e₁
    for loop, color, name in zip(half_turn, colors, names, strict=True):
        tau = loop.tau_valve
        ax.plot(tau[:, 0], tau[:, 1], color=color, lw=1.8)
        far = tau[int(np.argmax(np.hypot(tau[:, 0], tau[:, 1]))), :2]
        out = far / np.hypot(far[0], far[1])
        where = {"xytext": (12 * out[0] - 5, 12 * out[1] + 3), "textcoords": "offset points"}
        ax.annotate(name, xy=(far[0], far[1]), color=color, **where)
    # Longest arrows first so the shorter ones stay visible on top of them.
    by_length = sorted(
        zip(half_turn, colors, strict=True), key=lambda lc: -np.hypot(lc[0].n1, lc[0].n2)
    )
    for rank, (loop, color) in enumerate(by_length):
        draw_n_arrow(ax, (loop.n1, loop.n2), model.K, color, lw=1.2 + 0.4 * rank)
    tau_plane(
        ax, "Fig. 3: half turn α ∈ [−π/2, π/2], n1 = 0, n2 varied\narrows: (n1, n2) × 2k r_G r_V"
    )
    shown = [f"{name}: n2 = {lp.n2:+.3f}" for lp, name in zip(half_turn, names, strict=True)]
    ax.legend(shown, fontsize=8, loc="upper left")


def _draw_full_turn(ax, model: ValveContact, full_turn: TorqueLoop) -> None:
    """A full turn: the two half turns drawn in different styles on top of each other."""
    alpha, tau = full_turn.alpha, full_turn.tau_valve
    first = alpha < alpha[0] + np.pi
    ax.plot(tau[first, 0], tau[first, 1], color="C0", lw=5, alpha=0.35, label="1st half turn")
    ax.plot(tau[~first, 0], tau[~first, 1], "--", color="C3", lw=1.5, label="2nd half turn")
    # Checkpoints a quarter of a half turn apart; α₀ and α₀ + π land on the same point.
    marks = alpha[0] + np.array([0.0, 0.25, 0.5, 0.75]) * np.pi
    _, tau_marks = model.wrench(marks, full_turn.n1, full_turn.n2)
    for frac, point in zip(("(0, π)", "π/4", "π/2", "3π/4"), tau_marks, strict=True):
        ax.plot(point[0], point[1], "ko", ms=4)
        ax.annotate(f"α₀ + {frac}", xy=point[:2], xytext=(4, 4), textcoords="offset points")
    draw_n_arrow(ax, (full_turn.n1, full_turn.n2), model.K, "k")
    tau_plane(
        ax,
        f"full turn from α₀ = −π, n = ({full_turn.n1:+.3f}, {full_turn.n2:+.3f}): one loop per"
        "\nhalf turn, the second retraces the first exactly (τ(α+π) = τ(α))",
    )
    ax.legend(fontsize=8, loc="best")


def draw_theta_star(
    model: ValveContact, n_values: Sequence[tuple[float, float]], samples: int, path: str | Path
) -> None:
    """θ*(α) − α over a full turn: this module's equilibrium versus the paper's printed form."""
    alpha = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    fig = new_figure(11.0, 4.2)
    ax_ok, ax_err = fig.subplots(1, 2)
    for i, (n1, n2) in enumerate(n_values):
        th = model.theta_star(alpha, n1, n2)
        printed = theta_star_printed(alpha, n1, n2)
        err = np.arctan2(np.sin(printed - th), np.cos(printed - th))
        label = f"n = ({n1:+.2f}, {n2:+.2f})"
        ax_ok.plot(alpha, th - alpha, color=f"C{i}", label=label)
        ax_err.plot(alpha, np.maximum(np.abs(err), 1e-17), color=f"C{i}", label=label)
    ax_ok.set(title="equilibrium θ*(α) − α (minimiser of E)")
    ax_err.set_title("|printed eq. − θ*|: wrong branch for |α| > π/2,\noff by O(n1 n2) inside")
    ax_err.set(yscale="log", ylim=(1e-17, 10))
    for ax in (ax_ok, ax_err):
        ax.set(xlabel="α (rad)", ylabel="rad")
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
