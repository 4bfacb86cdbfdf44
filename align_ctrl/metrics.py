"""Closed-loop metrics of one valve-turning run, and the side-by-side summary plot.

A run is a :class:`ClosedLoopRecord` (numpy arrays over the control ticks);
:func:`closed_loop_metrics` reduces it to a JSON-ready dict (SI units, angles in ``*_deg``
keys only). Definitions (α the valve angle, unwrapped; |τ_xy| = hypot(τ_x, τ_y) under the valve):

* misalignment = atan|n_true|; ``convergence_time_s``: the first time after which the true tilt
  stays below :data:`TILT_TOLERANCE_RAD` to the end of the run (``None`` if it never does).
* the first half turn is every tick before α first gets π from its start, the last half turn
  every tick after α was last π short of its end; torque RMS over them is ``None`` if the valve
  turned less than half a turn. ``settled_torque_Nm``: RMS of |τ_xy| over the last
  :data:`SETTLE_FRACTION` of the run's duration.
* ``joint_limit_violations``: ticks where a joint with finite limits is outside them.
* the "final" figures are those of the last control tick: the end of the turn, or of the run
  when the supervisor stopped it (``supervisor_stops`` counts those stops).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.deadlines import finite_or_none
from align_ctrl.figures import new_figure, tau_plane
from align_ctrl.observers import LoopObserver, LoopResult, TickRecord

TILT_TOLERANCE_RAD = math.radians(0.1)  # "aligned": true tilt below this, rad
SETTLE_FRACTION = 0.1  # share of the run's duration over which the settled torque is taken
# The measured lateral force at a moment is the mean of the F/T samples this long before it, s:
# long enough to average the noise out, short next to the motion the mean describes.
MEASURED_FORCE_WINDOW_S = 0.05
_PLOT_POINTS = 20_000  # most points drawn per curve (decimated by a stride above that)
# A record's float arrays over the ticks, each with the shape of one tick's value.
_TICK_SHAPES = {
    "t": (),
    "n_true": (2,),
    "tilt_true_rad": (),
    "lateral_force_N": (),
    "tau_valve": (3,),
    "theta_valve": (),
}


def _column(name: str, value: ArrayLike, n: int | None, tail: tuple[int, ...], dtype) -> NDArray:
    arr = np.asarray(value, dtype=dtype)
    if arr.ndim != 1 + len(tail) or arr.shape[1:] != tail or (n is not None and len(arr) != n):
        dims = ["N" if n is None else str(n), *map(str, tail)]
        want = f"({', '.join(dims)}{',' if len(dims) == 1 else ''})"
        raise ValueError(f"ClosedLoopRecord.{name} must have shape {want}; got {arr.shape}")
    return arr


@dataclass(frozen=True)
class ClosedLoopRecord:
    """One closed-loop run, tick by tick (SI units, frames in the names; N ticks, J joints)."""

    t: NDArray[np.float64]  # tick times, s, (N,), non-decreasing
    n_true: NDArray[np.float64]  # true misalignment (n1, n2) in the valve frame {V}, (N, 2)
    tilt_true_rad: NDArray[np.float64]  # true angle between gripper and valve axes, (N,)
    lateral_force_N: NDArray[np.float64]  # |lateral contact force| (measured or true), (N,)
    tau_valve: NDArray[np.float64]  # torque measured under the valve in {V}, N·m, (N, 3)
    theta_valve: NDArray[np.float64]  # valve angle α, rad, (N,) (unwrapped here if wrapped)
    q: NDArray[np.float64]  # joint positions, rad, (N, J)
    q_lower: NDArray[np.float64]  # joint limits, rad, (J,); ±inf for continuous joints
    q_upper: NDArray[np.float64]
    qp_ok: NDArray[np.bool_]  # the QP gave a usable solution at that tick, (N,)
    supervisor_stops: tuple[str, ...] = ()  # reasons of the supervisor's stops, in order

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        t = _column("t", self.t, None, (), float)
        if t.size == 0:
            raise ValueError("ClosedLoopRecord needs at least one tick")
        if np.any(np.diff(t) < 0):
            raise ValueError("ClosedLoopRecord.t must be non-decreasing")
        n = t.size
        for name, tail in _TICK_SHAPES.items():
            set_(self, name, _column(name, getattr(self, name), n, tail, float))
        q = np.asarray(self.q, dtype=float)
        if q.ndim != 2 or len(q) != n:
            raise ValueError(f"ClosedLoopRecord.q must have shape ({n}, J); got {q.shape}")
        set_(self, "q", q)
        lower = _column("q_lower", self.q_lower, q.shape[1], (), float)
        upper = _column("q_upper", self.q_upper, q.shape[1], (), float)
        if not np.all(lower <= upper):  # NaN too
            raise ValueError("joint limits must satisfy q_lower <= q_upper (±inf if continuous)")
        set_(self, "q_lower", lower)
        set_(self, "q_upper", upper)
        set_(self, "qp_ok", _column("qp_ok", self.qp_ok, n, (), bool))
        set_(self, "supervisor_stops", tuple(str(s) for s in self.supervisor_stops))

    @property
    def ticks(self) -> int:
        return int(self.t.size)

    @property
    def torque_xy_Nm(self) -> NDArray[np.float64]:
        return np.hypot(self.tau_valve[:, 0], self.tau_valve[:, 1])

    @property
    def misalignment_deg(self) -> NDArray[np.float64]:
        return np.degrees(np.arctan(np.hypot(self.n_true[:, 0], self.n_true[:, 1])))

    def valve_progress_rad(self) -> NDArray[np.float64]:
        """Valve rotation from the start, rad, positive in the net turning direction, (N,)."""
        alpha = np.unwrap(self.theta_valve)
        direction = 1.0 if alpha[-1] >= alpha[0] else -1.0
        return direction * (alpha - alpha[0])


def _rms(values: NDArray) -> float | None:
    return finite_or_none(np.sqrt(np.mean(np.square(values)))) if values.size else None


def _first_and_last(progress: NDArray, span: float) -> tuple[slice, slice] | None:
    """Ticks before ``progress`` (rad) first reaches ``span`` and after it was last ``span``
    short of its end; None if it never reaches ``span``."""
    end = progress[-1]
    if not end >= span:
        return None
    first = int(np.argmax(progress >= span))
    last = int(np.flatnonzero(progress <= end - span)[-1]) + 1  # progress[0] = 0 is among them
    return slice(0, first), slice(last, progress.size)


def convergence_time(t: NDArray, tilt_rad: NDArray) -> float | None:
    """First time (s from the start) after which ``tilt_rad`` stays below the tolerance."""
    above = ~(tilt_rad < TILT_TOLERANCE_RAD)  # NaN counts as not converged
    if above[-1]:
        return None
    idx = int(np.flatnonzero(above)[-1]) + 1 if above.any() else 0
    return float(t[idx] - t[0])


def closed_loop_metrics(
    record: ClosedLoopRecord, controller_name: str, wall_s: float | None = None
) -> dict[str, Any]:
    """JSON-ready metrics of one run (module docstring); ``wall_s``: the run's wall-clock
    time, s. Undefined values are ``None``, never NaN."""
    t, torque_xy, misalignment = record.t, record.torque_xy_Nm, record.misalignment_deg
    progress = record.valve_progress_rad()
    masks = _first_and_last(progress, math.pi)
    duration = float(t[-1] - t[0])
    settled = t >= t[-1] - SETTLE_FRACTION * duration
    outside = (record.q < record.q_lower) | (record.q > record.q_upper)  # never for ±inf limits
    wall = None if wall_s is None else finite_or_none(wall_s)
    return {
        "controller": str(controller_name),
        "ticks": record.ticks,
        "duration_s": duration,
        "wall_s": wall,
        "real_time_factor": (duration / wall) if wall else None,
        "turns": float(progress[-1] / (2.0 * math.pi)),
        "misalignment_initial_deg": finite_or_none(misalignment[0]),
        "misalignment_final_deg": finite_or_none(misalignment[-1]),
        "convergence_time_s": convergence_time(t, record.tilt_true_rad),
        "tilt_tolerance_deg": math.degrees(TILT_TOLERANCE_RAD),
        "lateral_force_final_N": finite_or_none(record.lateral_force_N[-1]),
        "lateral_force_peak_N": finite_or_none(np.nanmax(record.lateral_force_N)),
        "peak_torque_Nm": finite_or_none(np.nanmax(torque_xy)),
        "torque_rms_first_half_turn_Nm": None if masks is None else _rms(torque_xy[masks[0]]),
        "torque_rms_last_half_turn_Nm": None if masks is None else _rms(torque_xy[masks[1]]),
        "settled_torque_Nm": _rms(torque_xy[settled]),
        "joint_limit_violations": int(np.count_nonzero(outside.any(axis=1))),
        "qp_failures": int(np.count_nonzero(~record.qp_ok)),
        "supervisor_stops": len(record.supervisor_stops),
    }


def measured_lateral_force(wrench_sensor: ArrayLike) -> float:
    """hypot(f_x, f_y) of a reading (or a mean): the force ⊥ the believed valve axis, N."""
    fx, fy = np.asarray(wrench_sensor, dtype=float)[:2].tolist()
    return math.hypot(fx, fy)


def truth_figures(misalignment_deg: float, lateral_force_N: float) -> dict[str, float | None]:
    """The world's truth at a moment, as the reports name it (units in the keys)."""
    return {
        "misalignment_deg": finite_or_none(misalignment_deg),
        "lateral_force_N": finite_or_none(lateral_force_N),
    }


def _truth_of(truth) -> dict[str, float | None]:
    """:func:`truth_figures` of a world's ``truth()``."""
    lateral = measured_lateral_force(truth.force_valve_N)
    return truth_figures(math.degrees(truth.tilt_rad), lateral)


class TurnMoments(LoopObserver):
    """What was measured and, where the world knows it, the truth, at the run's two named moments
    (the same in ``sim`` and ``run``; docs/closed_loop.md, "Reports"): ``end_of_turn``, the last
    control tick before the smooth stop began, and ``at_rest``, the last tick; each
    ``{t_s, tick, measured, truth}`` (:meth:`report`). The estimate is the newest of a control
    tick (at rest still the end of the turn's).
    ``dt``: the control period, s. ``truth``: the world's ``truth()`` (None with a real arm),
    called at every control tick (the end of the turn is known only once the stop has begun)
    unless ``truth_each_control_tick`` is False: :meth:`report` then takes it from the caller."""

    name = "moments"

    def __init__(
        self,
        dt: float,
        truth: Callable[[], Any] | None = None,
        *,
        truth_each_control_tick: bool = True,
    ) -> None:
        self.truth = truth
        self.truth_each_control_tick = truth_each_control_tick and truth is not None
        size = max(1, round(MEASURED_FORCE_WINDOW_S / dt))
        self._fxy = np.zeros((size, 2))  # per tick of the window: its sample's f_x, f_y
        self._valid = np.zeros(size, dtype=bool)
        self._slot = self._count = 0
        self._sum = np.zeros(2)
        self._t0 = math.nan
        self._estimate = None  # the newest of a control tick
        self._last: TickRecord | None = None
        self._last_lateral: float | None = None
        self.end_of_turn: dict[str, Any] | None = None
        self.at_rest: dict[str, Any] | None = None

    def _window_mean(self, reading) -> float | None:
        """The lateral force of the window's mean f_x, f_y (running sums), after this tick's."""
        i = self._slot
        if self._valid[i]:
            self._sum -= self._fxy[i]
            self._count -= 1
        fxy = None if reading is None or not reading.valid else reading.wrench_sensor[:2]
        self._valid[i] = fxy is not None and bool(np.isfinite(fxy).all())
        if self._valid[i]:
            self._fxy[i] = fxy
            self._sum += fxy
            self._count += 1
        self._slot = (i + 1) % len(self._valid)
        return measured_lateral_force(self._sum / self._count) if self._count else None

    def _moment(self, record: TickRecord, lateral: float | None) -> dict[str, Any]:
        estimate, n_deg, ready = self._estimate, None, None
        if estimate is not None:
            n_deg = finite_or_none(math.degrees(math.atan(float(np.hypot(*estimate.n_valve)))))
            ready = bool(estimate.ready)
        t_s = record.t - self._t0 if math.isfinite(self._t0) else math.nan
        return {
            "t_s": finite_or_none(t_s),
            "tick": record.k,
            "measured": {
                "lateral_force_N": None if lateral is None else finite_or_none(lateral),
                "misalignment_estimate_deg": n_deg,
                "estimate_ready": ready,
            },
            "truth": None,
        }

    def on_tick(self, record: TickRecord) -> None:
        if math.isnan(self._t0) and math.isfinite(record.t):
            self._t0 = record.t
        lateral = self._window_mean(record.reading)
        self._last, self._last_lateral = record, lateral
        control = record.result is not None and not record.stopping
        if control:
            self._estimate = record.result.estimate
        if control or (record.stopping and self.end_of_turn is None):  # (stopped before any)
            moment = self._moment(record, lateral)
            if self.truth_each_control_tick:
                moment["truth"] = _truth_of(self.truth())
            self.end_of_turn = moment

    def on_end(self, result: LoopResult) -> None:
        if self._last is not None:
            self.at_rest = self._moment(self._last, self._last_lateral)
            if self.truth is not None:
                self.at_rest["truth"] = _truth_of(self.truth())

    def report(self, end_of_turn_truth: dict[str, Any] | None = None) -> dict[str, Any]:
        """``{"end_of_turn": …, "at_rest": …}`` (None where the run had no such tick);
        ``end_of_turn_truth`` (:func:`truth_figures`) replaces the end of the turn's truth."""
        end = None if self.end_of_turn is None else dict(self.end_of_turn)
        if end is not None and end_of_turn_truth is not None:
            end["truth"] = end_of_turn_truth
        return {"end_of_turn": end, "at_rest": self.at_rest}


def fmt_or_na(value: Any, spec: str) -> str:
    """``value`` formatted with ``spec`` for the reports' text, "n/a" when None."""
    return "n/a" if value is None else format(value, spec)


def timing_line(timing: dict[str, Any]) -> str:
    """One line of a run's ``timing`` (the summary's JSON field), for ``sim`` and ``run``."""

    def us(stats: dict[str, Any] | None) -> str:
        keys = ("median_us", "p99_us", "max_us")
        return "n/a" if stats is None else "/".join(fmt_or_na(stats[k], ".0f") for k in keys)

    cost = f"compute median/p99/max {us(timing['compute_us'])} µs"
    if timing["clock"] == "lockstep":
        return f"lockstep (no deadlines), {cost}"
    fraction = 100 * (timing["deadline_miss_fraction"] or 0.0)
    return (
        f"real time at {timing['rate_hz']:g} Hz: deadline misses {timing['deadline_misses']} of"
        f" {timing['deadlines']} ({fraction:.2f} %), longest run {timing['longest_miss_run']},"
        f" lateness median/p99/max {us(timing['lateness_us'])} µs, {cost}"
    )


def _stride(n: int) -> int:
    return max(1, -(-n // _PLOT_POINTS))


def draw_closed_loop(records: Mapping[str, ClosedLoopRecord], path: str | Path) -> None:
    """Side-by-side summary of controllers: misalignment (deg, log), lateral force and |τ_xy|
    vs time, and the τ_x–τ_y loops of the first and the last turn. A supervisor stop ends its
    run in a cross, labelled with the stop's time and reason."""
    if not records:
        raise ValueError("draw_closed_loop needs at least one record")
    fig = new_figure(13.0, 9.0)
    (ax_mis, ax_force), (ax_tau, ax_loop) = axes = fig.subplots(2, 2)
    for i, (name, rec) in enumerate(records.items()):
        _draw_run(axes, name, rec, f"C{i % 10}")
    tolerance_deg = math.degrees(TILT_TOLERANCE_RAD)
    ax_mis.axhline(tolerance_deg, color="0.4", ls=":", lw=1.0)
    where = {"xy": (0.99, tolerance_deg), "xycoords": ("axes fraction", "data")}
    ax_mis.annotate(
        f"{tolerance_deg:g}° (converged)", **where, ha="right", va="bottom", fontsize=8, color="0.4"
    )
    ax_mis.set(title="true misalignment atan|n|", ylabel="misalignment (deg)", yscale="log")
    ax_force.set(title="lateral contact force", ylabel="|f_lateral| (N)")
    ax_tau.set(title="torque under the valve", ylabel="|τ_xy| (N·m)")
    for ax in (ax_mis, ax_force, ax_tau):
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    tau_plane(ax_loop, "τ_x–τ_y loops: first turn (faint) vs last turn (bold)")
    ax_loop.legend(fontsize=7, loc="best")
    fig.savefig(path, dpi=110)


def _draw_run(axes, name: str, rec: ClosedLoopRecord, color: str) -> None:
    """One controller's curves on the four panels of :func:`draw_closed_loop`."""
    (ax_mis, ax_force), (ax_tau, ax_loop) = axes
    panels = (ax_mis, ax_force, ax_tau)
    series = (np.maximum(rec.misalignment_deg, 1e-6), rec.lateral_force_N, rec.torque_xy_Nm)
    s = _stride(rec.ticks)
    for ax, values, lw in zip(panels, series, (1.5, 1.5, 0.8), strict=True):
        ax.plot(rec.t[::s] - rec.t[0], values[::s], color=color, lw=lw, label=name)
    progress = rec.valve_progress_rad()
    first, last = _first_and_last(progress, 2.0 * math.pi) or (slice(0, rec.ticks), None)
    if not progress[-1] >= 4.0 * math.pi:  # the first and the last turn would overlap
        last = None
    tau = rec.tau_valve
    whole = "first turn" if last is not None else "whole run (< 2 turns)"
    for turn, style, label in (
        (first, {"lw": 0.9, "alpha": 0.45}, whole),
        (last, {"lw": 1.8}, "last turn"),
    ):
        if turn is not None:
            ss = _stride(turn.stop - turn.start)
            xy = tau[turn, 0][::ss], tau[turn, 1][::ss]
            ax_loop.plot(*xy, color=color, **style, label=f"{name}: {label}")
    if rec.supervisor_stops:
        reason = rec.supervisor_stops[0]
        reason = reason if len(reason) <= 60 else reason[:57] + "..."
        t_stop = float(rec.t[-1] - rec.t[0])
        stop = {"color": color, "marker": "X", "ms": 9, "ls": "none"}
        label = f"{name} stopped at t = {t_stop:.3f} s: {reason}"
        for ax, values in zip(panels, series, strict=True):
            ax.plot(t_stop, values[-1], label=label if ax is ax_mis else "_nolegend_", **stop)
        ax_loop.plot(tau[-1, 0], tau[-1, 1], **stop)
