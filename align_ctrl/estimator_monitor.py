"""The estimator's residual monitor: the alarm on samples the fitted model does not explain
(docs/estimator.md, "Residual monitor"). Torques in the sensor/valve frame {V}, N·m."""

from __future__ import annotations

import math

from align_ctrl.estimator_settings import EstimatorSettings
from align_ctrl.estimator_statistics import TiltTracker

Pair = tuple[float, float]


class ResidualMonitor:
    """The moving window of residuals, the loop's peak hold, and the alarm's limit."""

    def __init__(self, settings: EstimatorSettings) -> None:
        self.settings = settings
        self.size = int(settings.residual_window)
        self.reset()

    def reset(self) -> None:
        self._squares = [0.0] * self.size  # ½ |r|² per slot
        self._sum, self.filled = 0.0, 0
        # Per slot: residual (rx, ry), the model's loop (px − bx, py − by), τ_z.
        self._samples = [(0.0, 0.0, 0.0, 0.0, 0.0)] * self.size
        self._tz_sum = 0.0
        self._tz_block_mean = math.nan  # τ_z's mean over the last complete window
        self._held_limit, self._held_until = 0.0, 0
        self.loop_peak = 0.0  # decaying peak of |τ_xy − b|
        self.set_noise(self.settings.torque_noise_Nm)

    def set_noise(self, noise_Nm: float) -> None:
        """The noise the limit scales with (a refit's estimate)."""
        s = self.settings
        self._noise_limit = max(s.residual_alarm_sigma * noise_Nm, s.residual_floor_Nm)

    def hold_peak(self, size: float, t: float, t_prev: float) -> None:
        """Peak hold of the loop's size |τ_xy − b|, decaying with the forgetting time."""
        tau = self.settings.forgetting_time_s
        if math.isfinite(tau) and math.isfinite(t_prev):
            self.loop_peak *= math.exp(-max(t - t_prev, 0.0) / tau)
        if size > self.loop_peak:
            self.loop_peak = size

    def limit(self, count: int, k_std: float, tilt: TiltTracker) -> float:
        """The limit now, N·m: the noise, the floor or a fraction of the loop, plus 3 σ_K × 0.5
        (a K off by δK mispredicts a tilt Δn by δK |∂S/∂n| |Δn|, |∂S/∂n| ≤ 0.5) × the RMS
        distance of the current tilt from the tilts the fit was made of."""
        limit = (
            max(self._noise_limit, self.settings.residual_loop_fraction * self.loop_peak)
            + 1.5 * k_std * tilt.distance()
        )
        if count < self._held_until:  # the window still holds the previous model's
            limit = max(limit, self._held_limit)
        return limit

    def hold(self, count: int, k_std: float, tilt: TiltTracker) -> None:
        """A new model replaces the window's: keep the current limit until the window has turned
        over (it still shows the old model's misfit)."""
        if self.filled:
            self._held_limit = self.limit(count, k_std, tilt)
            self._held_until = count + self.size

    def check(
        self, count: int, residual: Pair, loop: Pair, tz: float, k_std: float, tilt: TiltTracker
    ) -> tuple[float, float, float] | None:
        """Add a sample's residual, loop and τ_z; (RMS, limit, τ_z step) on alarm, else None."""
        rx, ry = residual
        slot = count % self.size
        square = 0.5 * (rx * rx + ry * ry)
        self._sum += square - self._squares[slot]
        self._squares[slot] = square
        if slot == 0 and self.filled == self.size:  # a block of τ_z is done
            self._tz_block_mean = self._tz_sum / self.size
        self._tz_sum += tz - self._samples[slot][4]
        self._samples[slot] = (rx, ry, loop[0], loop[1], tz)
        self.filled = min(self.filled + 1, self.size)
        if self.filled < self.size:
            return None
        rms = math.sqrt(max(self._sum, 0.0) / self.size)
        limit = self.limit(count, k_std, tilt)
        # Against the previous block: τ_z follows the loop slowly; a slip is a step.
        tz_step = self._tz_sum / self.size - self._tz_block_mean
        if rms > limit or abs(tz_step) > limit:
            return rms, limit, tz_step
        return None

    def diagnose(self, elapsed_s: float, rms: float, limit: float, tz_step: float) -> str:
        """The alarm's reason, with its numbers: finger slip, contact loss, a steady offset, or
        scatter."""
        n = self.size
        head = (
            f"model mismatch {elapsed_s:.3f} s after the estimator's first sample:"
            f" residual RMS {rms:.4f} N·m over {n} samples (limit {limit:.4f} N·m)"
        )
        if abs(tz_step) > limit:
            return (
                f"{head}; finger slip: the torque about the valve axis τ_z stepped by"
                f" {tz_step:+.4f} N·m within {n} samples"
            )
        # The samples that carry the mismatch (all of the window when none stands out).
        outliers = [s for s in self._samples if math.hypot(s[0], s[1]) > limit] or self._samples
        k = len(outliers)
        measured = math.sqrt(
            sum((px + rx) ** 2 + (py + ry) ** 2 for rx, ry, px, py, _ in outliers) / k
        )
        model = math.sqrt(sum(px * px + py * py for _, _, px, py, _ in outliers) / k)
        if model > 2.0 * limit and measured < 0.25 * model:
            return (
                f"{head}; contact loss: the loop torque |τ_xy − b| fell to {measured:.4f} N·m"
                f" RMS where the model expects {model:.4f} N·m ({k} samples)"
            )
        mean_rx, mean_ry = (sum(s[i] for s in outliers) / k for i in (0, 1))
        steady = math.hypot(mean_rx, mean_ry)
        spread = math.sqrt(max(sum(s[0] ** 2 + s[1] ** 2 for s in outliers) / k - steady**2, 0.0))
        if steady > 2.0 * spread:
            return (
                f"{head}; a steady offset ({mean_rx:+.4f}, {mean_ry:+.4f}) N·m in τ_xy over {k}"
                " samples that the loop does not explain (a jump of the sensor's bias, or a"
                " slip without a step in τ_z)"
            )
        return (
            f"{head}; scatter about the model (mean {steady:.4f} N·m, spread {spread:.4f} N·m"
            f" over {k} samples): vibration or noise above the estimate's, or a sensor fault"
        )
