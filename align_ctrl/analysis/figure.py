"""The analysis drawn as the paper's Figs. 6-7: the τ_x–τ_y loops and τ, θ against time."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from align_ctrl.model import ValveContact
from align_ctrl.runfile import RunRecord


def draw_analysis(
    record: RunRecord,
    result: dict[str, Any],
    path: str | Path,
    model: ValveContact,
) -> None:
    """Two panels: the τ_x–τ_y loops with n̂ at the origin (Fig. 6), τ and θ vs t (Fig. 7).
    The n̂ arrow is scaled by ``model``'s 2 k r_G r_V: as long as the first-order loop diameter."""
    from align_ctrl.figures import new_figure

    fig = new_figure(12.0, 4.8)
    ax_loop, ax_time = fig.subplots(1, 2)
    marks = [c for c in result["checkpoints"] if c["tau_xy_Nm"] is not None]
    _draw_loop(ax_loop, record.tau_valve, marks, result, model.K)
    _draw_time(ax_time, record, marks, result.get("frequency_ratio"))
    fig.savefig(path, dpi=110)


def _draw_loop(ax, tau: NDArray, marks: list[dict], result: dict[str, Any], scale: float) -> None:
    """Fig. 6: the measured τ_xy, its checkpoints and the n̂ arrows (kinematic, torque)."""
    ax.plot(tau[:, 0], tau[:, 1], color="C0", lw=0.8, label="measured τ_xy")
    size = max(float(np.max(np.hypot(tau[:, 0], tau[:, 1]))), 1e-12)
    _label_checkpoints(ax, marks, size)
    n_hat = result.get("n_hat_kinematic")
    if n_hat is not None:
        _draw_arrow(ax, n_hat, scale, "C3", 2, "n̂ × 2k r_G r_V (kinematic)")
    n_torque = result.get("n_hat_torque")
    if n_torque is not None:
        _draw_arrow(ax, n_torque, scale, "C2", 1.2, "n̂ × 2k r_G r_V (torque estimator)")
    ax.axhline(0.0, color="0.8", lw=0.6, zorder=0)
    ax.axvline(0.0, color="0.8", lw=0.6, zorder=0)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("τ_x (N·m)")
    ax.set_ylabel("τ_y (N·m)")
    title = "τ_x–τ_y (Fig. 6)"
    if n_hat is not None:
        title += f": n̂ = ({n_hat[0]:+.4f}, {n_hat[1]:+.4f})"
    ax.set_title(title)
    ax.legend(fontsize=8, loc="best")


def _label_checkpoints(ax, marks: list[dict], size: float) -> None:
    """A dot at each checkpoint; checkpoints within 3 % of the loop size share one label."""
    labelled: list[tuple[NDArray, list[str]]] = []
    for c in marks:
        point = np.array(c["tau_xy_Nm"])
        ax.plot(*point, "ko", ms=4)
        for seen, names in labelled:
            if np.hypot(*(point - seen)) < 0.03 * size:
                names.append(c["label"])
                break
        else:
            labelled.append((point, [c["label"]]))
    for point, names in labelled:
        ax.annotate(", ".join(names), xy=tuple(point), xytext=(4, 4), textcoords="offset points")


def _draw_arrow(ax, n: list[float], scale: float, color: str, lw: float, label: str) -> None:
    """``n`` × ``scale`` as an arrow from the origin, with a legend entry."""
    tip = (scale * n[0], scale * n[1])
    ax.annotate(
        "", xy=tip, xytext=(0.0, 0.0), arrowprops={"arrowstyle": "-|>", "color": color, "lw": lw}
    )
    ax.plot([0.0, tip[0]], [0.0, tip[1]], alpha=0.0)  # annotations set no limits
    ax.plot([], [], color=color, lw=lw, label=label)


def _draw_time(ax, record: RunRecord, marks: list[dict], ratio: float | None) -> None:
    """Fig. 7: τ_x, τ_y and θ − θ0 against t, the checkpoints as vertical lines."""
    tau = record.tau_valve
    ax.plot(record.t, tau[:, 0], color="C0", lw=0.8, label="τ_x")
    ax.plot(record.t, tau[:, 1], color="C1", lw=0.8, label="τ_y")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("torque (N·m)")
    ax_theta = ax.twinx()
    ax_theta.plot(record.t, record.theta - record.theta[0], color="0.4", lw=1.0, ls="--")
    ax_theta.set_ylabel("θ − θ0 (rad), dashed")
    for c in marks:
        ax.axvline(c["t_s"], color="k", lw=0.6, ls=":")
        ax.annotate(
            c["label"].replace("θ0 + ", "") if c["offset_rad"] else "0",
            xy=(c["t_s"], 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(2, -2),
            textcoords="offset points",
            va="top",
            fontsize=7,
        )
    ax.set_title(
        "τ vs t with the checkpoints (Fig. 7)"
        + (f": {ratio:.3f} torque cycles per turn" if ratio is not None else "")
    )
    ax.legend(fontsize=8, loc="lower right", framealpha=0.9)
    ax.grid(alpha=0.3)
