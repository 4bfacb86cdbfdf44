"""Analysis of a recorded valve turn, one contact phase (after the grasp, before the release):
paper Sec. III-B, eqs. 12-15, Figs. 6-7; method and keys: docs/analysis.md."""

from align_ctrl.analysis.errors import AnalysisError
from align_ctrl.analysis.figure import draw_analysis
from align_ctrl.analysis.kinematic import n_tilde_from_z_gripper, n_tilde_printed
from align_ctrl.analysis.replay import SensingReplay
from align_ctrl.analysis.rotation import frequency_ratio, torque_frequency_hz
from align_ctrl.analysis.stream import TurnAnalysis, analyze_run

__all__ = [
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
