"""Bias and gain of the F/T sensor (paper Appendix B, eqs. 18-20), identified from data.

Per axis, sensor frame {S}: ``raw_j = gain_j · true_j + bias_j`` (N, N·m; gains dimensionless),
one model for eqs. 18 and 19 (docs/ft_calibration.md, "Model"). A load of known magnitude puts
the raw forces on an ellipsoid, ``Σ_j ((f_ij − f_0j)/c_j)² = ‖f_true,i‖²`` (the paper's equation
as printed is wrong: "What is wrong in the paper's identification equation"). The rows' data
are :mod:`align_ctrl.ft_samples`'s, the fit :mod:`align_ctrl.ft_least_squares`'s.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import ConfigDict, Field, ValidationError, create_model

from align_ctrl.ft_least_squares import NOISE_FACTOR, axis_problems, solve_all
from align_ctrl.ft_samples import (
    AXES,
    FORCE_AXES,
    LOAD_KINDS,
    FTCalibrationError,
    FTSamples,
    check_limits,
)

# Re-exported: reading and checking the data belong to the F/T calibration's API.
from align_ctrl.ft_samples import check_physical as check_physical
from align_ctrl.ft_samples import read_ft_csv as read_ft_csv

PARAMETER_NAMES = tuple(f"bias_{axis}" for axis in AXES) + tuple(f"gain_{axis}" for axis in AXES)
_NUMERIC_LIMIT = 1e9  # N, N·m: no F/T sensor reads this (the largest ATI models: ~1e4 N)

_VECTOR_FIELDS = tuple(  # bias_force, gain_force, bias_torque, gain_torque, then their *_std
    f"{kind}_{half}{std}"
    for std in ("", "_std")
    for half in ("force", "torque")
    for kind in ("bias", "gain")
)
_ROW_FIELDS = ("rows_none", "rows_known", "rows_magnitude")
_SCALAR_FIELDS = ("residual_rms_force", "residual_rms_torque", *_ROW_FIELDS)
_TOML_HEADER = """\
# F/T sensor calibration written by align-ctrl (docs/ft_calibration.md).
# Per axis, sensor frame: raw = gain * true + bias, so true = (raw - bias) / gain.
# bias_force in N, bias_torque in N·m, gains dimensionless; *_std are standard errors in the
# same units; nan marks the parameters in not_identifiable, whose values the data did not
# determine (nominal bias 0 / gain 1, or one combination fitted): treat them as unknown.
# residual_rms_force in N, residual_rms_torque in N·m (nan: no rows); rows_* count data rows.
"""


@dataclass(frozen=True)
class FTCalibration:
    """Per-axis bias (N, N·m) and gain of the F/T sensor, ``raw = gain ⊙ true + bias``, with
    standard errors (NaN for the parameters in ``not_identifiable``), the residual rms per half
    (NaN without rows) and the rows used. Validated on construction; errors name the field."""

    bias_force: NDArray[np.float64]
    gain_force: NDArray[np.float64]
    bias_torque: NDArray[np.float64]
    gain_torque: NDArray[np.float64]
    bias_force_std: NDArray[np.float64]
    gain_force_std: NDArray[np.float64]
    bias_torque_std: NDArray[np.float64]
    gain_torque_std: NDArray[np.float64]
    residual_rms_force: float = math.nan
    residual_rms_torque: float = math.nan
    rows_none: int = 0
    rows_known: int = 0
    rows_magnitude: int = 0
    not_identifiable: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        for name in _VECTOR_FIELDS:
            try:
                value = np.array(getattr(self, name), dtype=float)
            except (TypeError, ValueError):
                raise FTCalibrationError(f"{name}: needs 3 numbers") from None
            if value.shape != (3,):
                raise FTCalibrationError(f"{name}: needs 3 values, got shape {value.shape}")
            value.flags.writeable = False
            object.__setattr__(self, name, value)
        held = tuple(str(name) for name in self.not_identifiable)
        for name in held:
            if name not in PARAMETER_NAMES:
                raise FTCalibrationError(
                    f"not_identifiable: unknown parameter {name!r}; names are "
                    f"{', '.join(PARAMETER_NAMES)}"
                )
        if len(set(held)) != len(held):
            raise FTCalibrationError("not_identifiable: a parameter is listed twice")
        object.__setattr__(self, "not_identifiable", held)

        for name in PARAMETER_NAMES:  # "gain_ty" is gain_torque[1]
            kind, axis = name.split("_")
            slot = f"{kind}_{'force' if axis in FORCE_AXES else 'torque'}"
            k = AXES.index(axis) % 3
            value, std = getattr(self, slot)[k], getattr(self, f"{slot}_std")[k]
            where = f"{slot}[{k}] ({name})"
            if not math.isfinite(value):
                raise FTCalibrationError(f"{where} = {value}: must be finite")
            if slot.startswith("gain") and value == 0.0:
                raise FTCalibrationError(
                    f"{where} = 0: a gain must be nonzero (the axis would not respond to load)"
                )
            if name in held and not math.isnan(std):
                raise FTCalibrationError(
                    f"{slot}_std[{k}] = {std}: {name} is listed in not_identifiable, so its "
                    "standard error must be nan"
                )
            if name not in held and not (math.isfinite(std) and std >= 0.0):
                raise FTCalibrationError(
                    f"{slot}_std[{k}] = {std}: must be a finite standard error >= 0, or list "
                    f"{name} in not_identifiable"
                )
        for name in _ROW_FIELDS:
            count = getattr(self, name)
            if isinstance(count, bool) or int(count) != count or count < 0:
                raise FTCalibrationError(f"{name} = {count!r}: must be a whole number >= 0")
            object.__setattr__(self, name, int(count))
        linear = self.rows_none + self.rows_known  # torques have no magnitude rows
        for half, rows in (("force", linear + self.rows_magnitude), ("torque", linear)):
            name = f"residual_rms_{half}"
            rms = float(getattr(self, name))
            if rows == 0 and not math.isnan(rms):
                raise FTCalibrationError(f"{name} = {rms}: must be nan when no rows were used")
            if rows > 0 and not (math.isfinite(rms) and rms >= 0.0):
                raise FTCalibrationError(f"{name} = {rms}: must be finite and >= 0")
            object.__setattr__(self, name, rms)

    @property
    def bias(self) -> NDArray[np.float64]:
        """All six biases (N, N·m), in ``AXES`` order."""
        return np.concatenate([self.bias_force, self.bias_torque])

    @property
    def gain(self) -> NDArray[np.float64]:
        """All six gains (-), in ``AXES`` order."""
        return np.concatenate([self.gain_force, self.gain_torque])

    def apply(self, wrench_raw: ArrayLike) -> NDArray[np.float64]:
        """Calibrated wrench ``(raw − bias) / gain``, (..., 6), {S}; NaN stays NaN (no check)."""
        raw = np.asarray(wrench_raw, dtype=float)
        if raw.shape[-1:] != (6,):
            raise ValueError(f"wrench_raw must have shape (..., 6); got {raw.shape}")
        return (raw - self.bias) / self.gain

    def torque_paper_form(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(τ_0, g)`` of the paper's eq. 19, ``τ_CAL = τ_0 + diag(g) τ_raw`` (N·m, -)."""
        g = 1.0 / self.gain_torque
        return -self.bias_torque * g, g

    def to_toml(self) -> str:
        """The ``[ft_calibration]`` table as TOML text (written with ``tomli_w``)."""
        import tomli_w

        table: dict[str, Any] = {name: getattr(self, name).tolist() for name in _VECTOR_FIELDS}
        table |= {name: getattr(self, name) for name in _SCALAR_FIELDS}
        table["not_identifiable"] = list(self.not_identifiable)
        return _TOML_HEADER + tomli_w.dumps({"ft_calibration": table})

    @classmethod
    def from_toml(cls, text: str, source: str = "<string>") -> FTCalibration:
        """Parse and validate TOML text's ``[ft_calibration]`` table (other tables are ignored)."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise FTCalibrationError(f"{source} is not valid TOML: {error}") from None
        table = data.get("ft_calibration")
        if not isinstance(table, dict):
            raise FTCalibrationError(
                f"{source}: no [ft_calibration] table. Fix: write it with "
                "`align-ctrl calibrate ft --out FILE`"
            )
        try:
            fields = _CalibrationTable.model_validate(table).model_dump()
        except ValidationError as error:
            lines = [f"invalid F/T calibration in {source}:"]
            for item in error.errors():
                loc = ".".join(str(part) for part in ("ft_calibration", *item["loc"]))
                lines.append(f"  {loc}: {item['msg']} (got {item.get('input')!r})")
            raise FTCalibrationError("\n".join(lines)) from None
        try:
            return cls(**fields)
        except FTCalibrationError as error:
            raise FTCalibrationError(
                f"invalid F/T calibration in {source}: ft_calibration.{error}"
            ) from None


# Shape and types of the ``[ft_calibration]`` table; values are checked by the dataclass.
_CalibrationTable = create_model(
    "_CalibrationTable",
    __config__=ConfigDict(extra="forbid", frozen=True, allow_inf_nan=True),
    **{name: (tuple[float, float, float], ...) for name in _VECTOR_FIELDS},
    **{name: (float, ...) for name in _SCALAR_FIELDS if name not in _ROW_FIELDS},
    **{name: (int, Field(ge=0)) for name in _ROW_FIELDS},
    not_identifiable=(tuple[str, ...], ...),
)


def load_ft_calibration(path: str | Path) -> FTCalibration:
    """Load and validate a calibration TOML file written by :meth:`FTCalibration.to_toml`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FTCalibrationError(
            f"{path} does not exist. Fix: run `align-ctrl calibrate ft --data … --out {path}`"
        ) from None
    except OSError as error:
        raise FTCalibrationError(f"cannot read {path}: {error}") from None
    return FTCalibration.from_toml(text, source=str(path))


def fit_ft_calibration(samples: FTSamples, *, noise_factor: float = NOISE_FACTOR) -> FTCalibration:
    """Identify per-axis bias and gain from ``samples``; ``noise_factor``: the identifiability
    test's threshold in noise levels per row (:mod:`align_ctrl.ft_least_squares`)."""
    if not (math.isfinite(noise_factor) and noise_factor >= 0.0):
        raise FTCalibrationError(f"noise_factor = {noise_factor}: must be finite and >= 0")
    beyond = f"beyond {_NUMERIC_LIMIT:g} (N, N·m), more than any F/T sensor reads"
    # so that no square overflows: LAPACK may never return from one
    check_limits(
        samples, np.full(6, _NUMERIC_LIMIT), f"{beyond}. Fix: check the units and the file"
    )
    problems, held = axis_problems(samples)
    p = np.array([0.0] * 6 + [1.0] * 6)  # PARAMETER_NAMES order
    std = np.full(12, np.nan)
    residuals: dict[str, list[NDArray[np.float64]]] = {"force": [], "torque": []}
    for problem, solution in zip(problems, solve_all(problems, noise_factor), strict=True):
        for name, value, error in zip(problem.names, solution.p, solution.std, strict=True):
            k = PARAMETER_NAMES.index(name)
            p[k], std[k] = value, error
        held += solution.not_identifiable
        residuals[problem.half].append(solution.residual)

    vectors = {}  # p and std in PARAMETER_NAMES order: bias force, torque, gain force, torque
    for k, name in enumerate(("bias_force", "bias_torque", "gain_force", "gain_torque")):
        vectors[name], vectors[f"{name}_std"] = p[3 * k : 3 * k + 3], std[3 * k : 3 * k + 3]
    return FTCalibration(
        **vectors,
        **{f"residual_rms_{half}": _rms(parts) for half, parts in residuals.items()},
        **{f"rows_{kind}": int(samples.rows(kind).sum()) for kind in LOAD_KINDS},
        not_identifiable=tuple(name for name in PARAMETER_NAMES if name in held),
    )


def _rms(parts: list[NDArray[np.float64]]) -> float:
    r = np.concatenate(parts) if parts else np.empty(0)
    return float(np.sqrt(np.mean(r**2))) if r.size else math.nan
