"""The analysis of one valve turn: chunk by chunk (:class:`TurnAnalysis`) or whole, with the
torque-based misalignment of the controller's estimator run over the turn (:class:`TorqueFeed`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

import align_ctrl.analysis.rotation as rotation
import align_ctrl.analysis.units as units
from align_ctrl.analysis.errors import AnalysisError, where_sample
from align_ctrl.analysis.kinematic import n_tilde_from_z_gripper
from align_ctrl.estimator import EstimatorSettings, TangencyEstimator, WrenchSample
from align_ctrl.model import ValveContact
from align_ctrl.runfile import RunRecord

# The frequency analysis and the figure use at most 2x this many samples (block means of a
# longer run): the order in θ needs a few samples per torque cycle, not every sample.
REDUCED_SAMPLES = 2**15


class BlockMeans:
    """Means of consecutive blocks of rows, at most ``2 cap`` of them: when full, adjacent
    pairs merge and the block doubles. Up to ``2 cap`` rows are kept exactly."""

    def __init__(self, width: int, cap: int) -> None:
        self.cap, self.block = cap, 1
        self.kept, self.partial = np.empty((2 * cap, width)), np.zeros(width)
        self.count = self.partial_n = 0

    def add(self, rows: NDArray) -> None:
        i, m = 0, rows.shape[0]
        while i < m:
            if self.count == 2 * self.cap:  # full: adjacent pairs merge, the block doubles
                self.kept[: self.cap] = 0.5 * (self.kept[0::2] + self.kept[1::2])
                self.count, self.block = self.cap, 2 * self.block
            if self.partial_n or m - i < self.block:
                take = min(self.block - self.partial_n, m - i)
                self.partial += rows[i : i + take].sum(axis=0)
                self.partial_n += take
                i += take
                if self.partial_n == self.block:
                    self.kept[self.count] = self.partial / self.block
                    self.count += 1
                    self.partial[:], self.partial_n = 0.0, 0
                continue
            blocks = min((m - i) // self.block, 2 * self.cap - self.count)
            piece = rows[i : i + blocks * self.block]
            if self.block > 1:
                piece = piece.reshape(blocks, self.block, -1).mean(axis=1)
            self.kept[self.count : self.count + blocks] = piece
            self.count += blocks
            i += blocks * self.block

    def values(self) -> NDArray:
        out = self.kept[: self.count]
        if self.partial_n:
            out = np.vstack([out, self.partial[None, :] / self.partial_n])
        return out.copy()


def floats(values: ArrayLike) -> list[float]:
    """``values`` flattened to a JSON-ready list of floats."""
    return [float(v) for v in np.asarray(values, dtype=float).ravel()]


class TorqueFeed:
    """The online :class:`~align_ctrl.estimator.TangencyEstimator` fed chunk after chunk (the
    recording's frame stands in for the base frame); ``turns_to_ready``: the rotation, turns,
    after which a refit first reported ``ready``."""

    def __init__(self, model: ValveContact, settings: EstimatorSettings) -> None:
        self.estimator = TangencyEstimator(settings, model=model)
        self.every = self.estimator.settings.solve_interval
        self.turns_to_ready: float | None = None
        self.theta0: float | None = None

    def add(self, start, t, theta, force, tau, z) -> None:
        """Samples ``start``, ``start + 1``, … (``z`` may be None)."""
        estimator, every = self.estimator, self.every
        if self.theta0 is None and len(theta):
            self.theta0 = float(theta[0])
        wrench = np.hstack([force, tau]).tolist()
        times, thetas = t.tolist(), theta.tolist()
        zs = [None] * len(times) if z is None else z.tolist()
        for i, (ti, wi, thi, zi) in enumerate(zip(times, wrench, thetas, zs, strict=True)):
            estimator.update(WrenchSample(ti, wi, thi, zi))
            due = self.turns_to_ready is None and (start + i + 1) % every == 0  # a refit
            if due and estimator.estimate().ready:
                self.turns_to_ready = abs(thi - self.theta0) / (2.0 * math.pi)

    def result(self) -> dict[str, Any]:
        """The ``*_torque*`` keys of the analysis (docs/analysis.md)."""
        e = self.estimator.estimate()
        std = np.sqrt(np.diag(e.n_cov))
        return {
            "n_hat_torque": floats(e.n_valve),
            "n_hat_torque_std": floats(std),
            "n_hat_torque_cov": [floats(row) for row in e.n_cov],
            "misalignment_torque_deg": {
                "magnitude": math.degrees(e.tilt_rad),
                "direction": math.degrees(e.direction_rad),
                "direction_std": math.degrees(e.direction_std_rad),
            },
            "torque_bias_Nm": floats(e.bias_torque_xy_Nm),
            "torque_bias_std_Nm": floats(e.bias_torque_xy_std_Nm),
            "torque_scale_Nm": e.torque_scale_Nm,
            "torque_scale_std_Nm": e.torque_scale_std_Nm,
            "k_observable": e.k_observable,
            "torque_noise_std_Nm": e.noise_std_Nm,
            "torque_estimate_ready": e.ready,
            "turns_to_ready": self.turns_to_ready,
            "residual_alarm": e.alarm,
            "residual_alarm_reason": e.alarm_reason or None,
        }


class TurnAnalysis:
    """:func:`analyze_run` chunk by chunk (:meth:`add`, then :meth:`result`), in memory bounded
    by the analysis: sums, checkpoints and the torque estimator see every sample, the frequency
    analysis and the figure at most ``2 × REDUCED_SAMPLES`` block means."""

    def __init__(
        self,
        model: ValveContact,
        settings: EstimatorSettings,
        *,
        kinematic: bool = True,
        torque_columns: tuple[str, ...] = ("tx", "ty", "tz"),
    ) -> None:
        """``kinematic``: z_G is in the valve frame, so it gives the misalignment (False: in
        the sensing frame, z_G reaches the torque estimator only). ``torque_columns``: the
        file's columns the torque came from, for the unit messages."""
        self.model, self.settings = model, settings
        self.kinematic, self.torque_columns = kinematic, tuple(torque_columns)
        self.samples = 0
        self._feed = TorqueFeed(model, settings)
        self._reduced = BlockMeans(8, REDUCED_SAMPLES)
        self._direction: int | None = None
        self._first: tuple[float, float] | None = None  # t0, θ0
        self._last: NDArray | None = None  # the last sample's t, θ, τx, τy
        self._last_n: NDArray | None = None
        self._has_z: bool | None = None
        self._n_weighted = np.zeros(2)
        self._n_shift: NDArray | None = None
        self._n_sum, self._n_square = np.zeros(2), np.zeros(2)
        self._tau_square = 0.0
        self._tau_max = (-math.inf, 0, None)  # largest |τ_xy|, its sample, file line
        self._force_sum, self._tau_sum = np.zeros(3), np.zeros(3)
        self._spacing: list[tuple[float, int]] = []  # (median Δt of a chunk, its steps)
        self._gap = (-math.inf, 0, None)  # largest Δt, its sample, file line
        self._marks: list[dict[str, Any] | None] = [None] * len(rotation.CHECKPOINT_OFFSETS_RAD)

    def add(
        self,
        chunk: Any = None,
        *,
        t: ArrayLike | None = None,
        theta: ArrayLike | None = None,
        force_valve: ArrayLike | None = None,
        tau_valve: ArrayLike | None = None,
        z_gripper_valve: ArrayLike | None = None,
        lines: ArrayLike | None = None,
    ) -> None:
        """Add the next samples: a chunk (``RunChunk`` or ``RunRecord``) or the arrays."""
        if chunk is not None:
            t, theta = chunk.t, chunk.theta
            force_valve, tau_valve = chunk.force_valve, chunk.tau_valve
            z_gripper_valve, lines = chunk.z_gripper_valve, getattr(chunk, "lines", None)
        t, theta = np.asarray(t, dtype=float), np.asarray(theta, dtype=float)
        force = np.asarray(force_valve, dtype=float).reshape(-1, 3)
        tau = np.asarray(tau_valve, dtype=float).reshape(-1, 3)
        z = None if z_gripper_valve is None else np.asarray(z_gripper_valve, dtype=float)
        m, start = t.size, self.samples
        if m == 0:
            return
        if self._has_z is None:
            self._has_z = z is not None
        elif self._has_z != (z is not None):
            raise AnalysisError(f"sample {start}: z_G appears or disappears within the run")

        def line_of(k: int) -> int | None:
            return None if lines is None else int(lines[k - start])

        t0 = self._first[0] if self._first is not None else float(t[0])
        units.check_magnitudes(start, t0, t, theta, force, tau, line_of)
        rows, base = np.column_stack([t, theta, tau[:, :2]]), start  # base: rows[0]'s number
        if self._last is not None:  # from the previous chunk's last sample on
            rows, base = np.vstack([self._last, rows]), start - 1
        t_all, th_all = rows[:, 0], rows[:, 1]
        dt = np.diff(t_all)
        self._check_order(t_all, th_all, dt, base, line_of)
        if self._first is None:
            self._first = (float(t[0]), float(theta[0]))
        self._add_spacing(dt, base, line_of)
        if z is not None and self.kinematic:
            self._add_n_tilde(z, start, dt)
        self._add_wrench(force, tau, start, line_of)
        if self._direction is not None:
            self._add_marks(rows, base)
        self._last = rows[-1].copy()
        self._reduced.add(np.column_stack([t, theta, force, tau]))
        self._feed.add(start, t, theta, force, tau, z)
        self.samples += m

    def _check_order(self, t_all, th_all, dt, base: int, line_of) -> None:
        """t strictly increasing, θ strictly monotonic (the run's first step sets the sense)."""
        back = np.flatnonzero(~(dt > 0.0))
        if back.size:
            k = base + int(back[0]) + 1
            raise AnalysisError(
                f"{where_sample(k, line=line_of(k))}, column 't': t must be strictly increasing"
            )
        steps = np.diff(th_all)
        if not steps.size:
            return
        if self._direction is None:
            self._direction = 1 if steps[0] >= 0.0 else -1
        bad = np.flatnonzero(~(self._direction * steps > 0.0))
        if bad.size:
            j = int(bad[0])
            k = base + j + 1
            raise AnalysisError(
                f"{where_sample(k, float(t_all[j + 1]), line_of(k))}, column 'theta': θ is"
                " not strictly monotonic, it"
                f" {'goes back' if self._direction * steps[j] < 0 else 'stands still'}"
                f" (Δθ = {steps[j]:.3g} rad) during a turn of the other sense; trim the"
                " file to one direction of rotation"
            )

    def _add_spacing(self, dt: NDArray, base: int, line_of) -> None:
        """The chunk's median sample spacing and the run's largest step (for the unit checks)."""
        if not dt.size:
            return
        self._spacing.append((float(np.median(dt)), int(dt.size)))
        j = int(np.argmax(dt))
        if dt[j] > self._gap[0]:
            k = base + j + 1
            self._gap = (float(dt[j]), k, line_of(k))

    def _add_n_tilde(self, z: NDArray, start: int, dt: NDArray) -> None:
        """Trapezoidal time integral and (shifted) moments of the kinematic ñ."""
        n_tilde = n_tilde_from_z_gripper(z, start).reshape(-1, 2)
        if self._n_shift is None:
            self._n_shift = n_tilde[0].copy()
        shifted = n_tilde - self._n_shift
        self._n_sum += shifted.sum(axis=0)
        self._n_square += (shifted**2).sum(axis=0)
        n_all = n_tilde if self._last_n is None else np.vstack([self._last_n, n_tilde])
        if n_all.shape[0] > 1:
            self._n_weighted += 0.5 * (dt[:, None] * (n_all[:-1] + n_all[1:])).sum(axis=0)
        self._last_n = n_tilde[-1:].copy()

    def _add_wrench(self, force: NDArray, tau: NDArray, start: int, line_of) -> None:
        """Sums of the wrench and of |τ_xy|², and the largest |τ_xy| with where it is."""
        norm = np.hypot(tau[:, 0], tau[:, 1])
        with np.errstate(over="ignore", invalid="ignore"):
            self._tau_square += float(np.sum(norm**2))
            self._force_sum += force.sum(axis=0)
            self._tau_sum += tau.sum(axis=0)
        j = int(np.argmax(norm))
        if norm[j] > self._tau_max[0]:
            self._tau_max = (float(norm[j]), start + j, line_of(start + j))

    def _add_marks(self, rows: NDArray, base: int) -> None:
        """Checkpoints (Fig. 7) reached in ``rows`` (t, θ, τx, τy), interpolated between them."""
        progress = self._direction * (rows[:, 1] - self._first[1])
        for i, offset in enumerate(rotation.CHECKPOINT_OFFSETS_RAD):
            if self._marks[i] is not None or not offset <= progress[-1]:
                continue
            j = int(np.searchsorted(progress, offset, side="left"))
            around = slice(max(j - 1, 0), j + 1)
            self._marks[i] = {
                "index": base + j,
                "t_s": float(np.interp(offset, progress[around], rows[around, 0])),
                "tau_xy_Nm": [
                    float(np.interp(offset, progress[around], rows[around, c])) for c in (2, 3)
                ],
            }

    def reduced_record(self) -> RunRecord:
        """The run as at most ``2 × REDUCED_SAMPLES`` block means (for the figure)."""
        rows = self._reduced.values()
        return RunRecord(rows[:, 0], rows[:, 1], rows[:, 2:5], rows[:, 5:8])  # t, θ, f, τ

    def result(self) -> dict[str, Any]:
        """The analysis of everything added (keys in docs/analysis.md)."""
        n = self.samples
        if n < 8:
            raise AnalysisError(f"a run needs at least 8 samples; this one has {n}")
        warnings: list[str] = []
        t0, theta0 = self._first
        duration = float(self._last[0]) - t0
        n_turns = (float(self._last[1]) - theta0) / (2.0 * math.pi)
        rotation_hz = abs(n_turns) / duration
        rows = self._reduced.values()
        ratio, torque_hz = self._frequencies(n_turns, rows, warnings)
        n_hat, n_std, misalignment, predicted_max = self._kinematic(duration, warnings)
        with np.errstate(over="ignore", invalid="ignore"):
            rms = math.sqrt(self._tau_square / n)
            force_mean, tau_mean = self._force_sum / n, self._tau_sum / n
        result = {
            "samples": n,
            "duration_s": duration,
            "theta_start_rad": theta0,
            "theta_end_rad": float(self._last[1]),
            "turns": n_turns,
            "rotation_frequency_hz": rotation_hz,
            "torque_frequency_hz": torque_hz,
            "frequency_ratio": ratio,
            "frequency_ratio_time": None if torque_hz is None else torque_hz / rotation_hz,
            "n_hat_kinematic": n_hat,
            "n_hat_kinematic_std": n_std,
            "misalignment_kinematic_deg": misalignment,
            "tau_xy_rms_Nm": rms,
            "tau_xy_max_Nm": self._tau_max[0],
            "tau_xy_max_predicted_Nm": predicted_max,
            "force_valve_mean_N": floats(force_mean),
            "tau_valve_mean_Nm": floats(tau_mean),
            "checkpoints": self._checkpoints(theta0),
            **self._feed.result(),
            "warnings": warnings,
        }
        result["data_warnings"] = self._data_warnings(result, ratio, rows)
        return result

    def _frequencies(self, n_turns: float, rows: NDArray, warnings: list[str]) -> tuple:
        """The torque's order in θ and its frequency in time (None, warned, if too few turns)."""
        if abs(n_turns) < rotation.MIN_TURNS_FOR_FREQUENCY:
            warnings.append(
                f"only {abs(n_turns):.3f} turns: frequency_ratio and torque_frequency_hz need at"
                f" least {rotation.MIN_TURNS_FOR_FREQUENCY:g}"
            )
            return None, None
        return self._order(rows), rotation.torque_frequency_hz(rows[:, 0], rows[:, 5:7])

    def _order(self, rows: NDArray) -> float:
        """The torque's order in θ over the reduced ``rows``."""
        return rotation.order_in_theta(self._direction * (rows[:, 1] - rows[0, 1]), rows[:, 5:7])

    def _kinematic(self, duration: float, warnings: list[str]) -> tuple:
        """n̂ (time average of ñ), its spread, the tilt in degrees and the model's loop size at
        n̂; all None, with a warning, without valve-frame z_G."""
        if self._has_z and self.kinematic:
            n = self.samples
            variance = np.maximum(self._n_square / n - (self._n_sum / n) ** 2, 0.0)  # shifted
            n_hat, n_std = floats(self._n_weighted / duration), floats(np.sqrt(variance))
            misalignment = {
                "magnitude": math.degrees(math.atan(math.hypot(*n_hat))),
                "direction": math.degrees(math.atan2(n_hat[1], n_hat[0])),
            }
            alpha = np.linspace(0.0, math.pi, 721)
            _, tau_model = self.model.wrench(alpha, n_hat[0], n_hat[1])
            predicted_max = float(np.max(np.hypot(tau_model[:, 0], tau_model[:, 1])))
            return n_hat, n_std, misalignment, predicted_max
        if self._has_z:
            warnings.append(
                "no kinematic misalignment: z_G is in the sensing frame (the tool frame at the"
                " start), where eqs. (14)-(15) give the gripper's tilt from its start, not from"
                " the valve axis"
            )
        else:
            warnings.append("no z_G columns (zgx, zgy, zgz): no kinematic misalignment")
        return None, None, None, None

    def _checkpoints(self, theta0: float) -> list[dict[str, Any]]:
        """Where θ reaches θ0 + {0, π/4, π/2, 3π/4, π}; None entries for targets not reached."""
        unreached = dict.fromkeys(("index", "t_s", "tau_xy_Nm"))
        marks = zip(
            rotation.CHECKPOINT_LABELS, rotation.CHECKPOINT_OFFSETS_RAD, self._marks, strict=True
        )
        sense = self._direction
        return [
            {"label": label, "offset_rad": offset, "theta_rad": theta0 + sense * offset}
            | (mark or unreached)
            for label, offset, mark in marks
        ]

    def _data_warnings(self, result: dict[str, Any], ratio: float | None, rows) -> list[str]:
        """Likely unit mistakes and joined recordings; non-finite results set to None, warned."""
        probe = ratio
        if probe is None and rows.shape[0] >= 8:  # θ in turns spans < 1/(2π) of the turns
            try:
                probe = self._order(rows)
            except AnalysisError:
                probe = None
        predicted, noise = result["tau_xy_max_predicted_Nm"], self.settings.torque_noise_Nm
        found = [
            *units.time_warnings(self._spacing_median(), self._gap),
            *units.theta_warnings(probe, result["turns"]),
            *units.torque_warnings(
                self._tau_max, self.torque_columns, self.model.K, predicted, noise
            ),
        ]
        nonfinite = units.replace_nonfinite(result)
        if nonfinite:
            found.append(
                f"{', '.join(nonfinite)} not finite (null in the result): the run has values"
                " too large to compute with (e.g. 1e308); check the columns for corrupt samples"
            )
        return found

    def _spacing_median(self) -> float:
        """The chunks' median sample spacings' median, weighted by their steps."""
        if not self._spacing:
            return math.nan
        values, counts = np.array(sorted(self._spacing)).T
        return float(values[np.searchsorted(2 * np.cumsum(counts), counts.sum())])


def analyze_run(
    record: RunRecord, model: ValveContact, settings: EstimatorSettings
) -> dict[str, Any]:
    """Analyse one valve turn: a JSON-ready dict (keys: docs/analysis.md); uncomputable keys
    are None with a line in ``warnings``, likely unit mistakes in ``data_warnings``."""
    analysis = TurnAnalysis(model, settings)
    analysis.add(record)
    return analysis.result()
