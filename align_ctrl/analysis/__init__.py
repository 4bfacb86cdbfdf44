"""Analysis of a recorded valve turn (paper Sec. III-B, eqs. 12-15, Figs. 6-7; docs/analysis.md).

Input is a :class:`~align_ctrl.runfile.RunRecord` of *one contact phase* (after the grasp,
before the release); :func:`analyze_run` returns a JSON-ready dict, SI and radians except keys
ending in ``_deg``. Why ñ is the plain ratio and not eqs. (14)-(15)'s ``sgn(z_z)`` form, and how
the frequency ratio is found by order analysis in θ: docs/analysis.md.
"""

from align_ctrl.analysis.errors import AnalysisError
from align_ctrl.analysis.figure import draw_analysis
from align_ctrl.analysis.kinematic import MAX_TILT_RAD, n_tilde_from_z_gripper, n_tilde_printed
from align_ctrl.analysis.replay import JOINT_LIMIT_MARGIN_RAD, MAX_JOINT_TORQUE_NM, SensingReplay
from align_ctrl.analysis.rotation import (
    CHECKPOINT_LABELS,
    CHECKPOINT_OFFSETS_RAD,
    MIN_TURNS_FOR_FREQUENCY,
    frequency_ratio,
    torque_frequency_hz,
)
from align_ctrl.analysis.stream import REDUCED_SAMPLES, TurnAnalysis, analyze_run
from align_ctrl.analysis.units import (
    GAP_FACTOR,
    MAX_DURATION_S,
    MAX_SAMPLE_SPACING_S,
    MAX_THETA_RAD,
    MAX_WRENCH,
)

__all__ = [
    "CHECKPOINT_LABELS",
    "CHECKPOINT_OFFSETS_RAD",
    "GAP_FACTOR",
    "JOINT_LIMIT_MARGIN_RAD",
    "MAX_DURATION_S",
    "MAX_JOINT_TORQUE_NM",
    "MAX_SAMPLE_SPACING_S",
    "MAX_THETA_RAD",
    "MAX_TILT_RAD",
    "MAX_WRENCH",
    "MIN_TURNS_FOR_FREQUENCY",
    "REDUCED_SAMPLES",
    "AnalysisError",
    "SensingReplay",
    "TurnAnalysis",
    "analyze_run",
    "draw_analysis",
    "frequency_ratio",
    "n_tilde_from_z_gripper",
    "n_tilde_printed",
    "torque_frequency_hz",
]
