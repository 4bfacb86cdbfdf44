"""The analysis drawn as the paper's Figs. 6-7: the τ_x–τ_y loops and τ, θ against time."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from align_ctrl.figures import draw_n_arrow, new_figure, tau_plane
from align_ctrl.model import ValveContact
from align_ctrl.runfile import RunRecord


def draw_analysis(
    record: RunRecord, result: dict[str, Any], path: str | Path, model: ValveContact
) -> None:
    """Two panels: the τ_x–τ_y loops with n̂ at the origin (Fig. 6), τ and θ vs t (Fig. 7).
    The n̂ arrow is scaled by ``model``'s 2 k r_G r_V: as long as the first-order loop diameter."""
    fig = new_figure(12.0, 4.8)
    ax_loop, ax_time = fig.subplots(1, 2)
    marks = [c for c in result["checkpoints"] if c["tau_xy_Nm"] is not None]
    _draw_loop(ax_loop, record.tau_valve, marks, result, model.K)
    _draw_time(ax_time, record, marks, result.get("frequency_ratio"))
    fig.savefig(path, dpi=110)


def _draw_loop(ax, tau: NDArray, marks: list[dict], result: dict[str, Any], scale: float) -> None:
    """Fig. 6: the measured τ_xy, its checkpoints and the n̂ arrows (kinematic, torque)."""
    ax.plot(tau[:, 0], tau[:, 1], color="C0", lw=0.8, label="measured τ_xy")
    _label_checkpoints(ax, marks, max(float(np.max(np.hypot(tau[:, 0], tau[:, 1]))), 1e-12))
    n_hat, n_torque = result.get("n_hat_kinematic"), result.get("n_hat_torque")
    if n_hat is not None:
        draw_n_arrow(ax, n_hat, scale, "C3", 2, "n̂ × 2k r_G r_V (kinematic)")
    if n_torque is not None:
        draw_n_arrow(ax, n_torque, scale, "C2", 1.2, "n̂ × 2k r_G r_V (torque estimator)")
    shown = "" if n_hat is None else f": n̂ = ({n_hat[0]:+.4f}, {n_hat[1]:+.4f})"
    tau_plane(ax, f"τ_x–τ_y (Fig. 6){shown}")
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


def _draw_time(ax, record: RunRecord, marks: list[dict], ratio: float | None) -> None:
    """Fig. 7: τ_x, τ_y and θ − θ0 against t, the checkpoints as vertical lines."""
    ax.plot(record.t, record.tau_valve[:, :2], lw=0.8, label=["τ_x", "τ_y"])  # C0, C1
    cycles = "" if ratio is None else f": {ratio:.3f} torque cycles per turn"
    ax.set(
        xlabel="t (s)", ylabel="torque (N·m)", title=f"τ vs t with the checkpoints (Fig. 7){cycles}"
    )
    ax_theta = ax.twinx()
    ax_theta.plot(record.t, record.theta - record.theta[0], color="0.4", lw=1.0, ls="--")
    ax_theta.set_ylabel("θ − θ0 (rad), dashed")
    where = {"xycoords": ("data", "axes fraction"), "textcoords": "offset points"}
    for c in marks:
        ax.axvline(c["t_s"], color="k", lw=0.6, ls=":")
        label = c["label"].replace("θ0 + ", "") if c["offset_rad"] else "0"
        ax.annotate(label, xy=(c["t_s"], 1.0), xytext=(2, -2), va="top", fontsize=7, **where)
    ax.legend(fontsize=8, loc="lower right", framealpha=0.9)
    ax.grid(alpha=0.3)
