"""align-ctrl: self-aligning valve turning from reaction torques.

``align_ctrl`` holds the science and the controller (contact model, estimator, QP admittance
controller). It never imports the hardware drivers (``hw``) or the simulated plant (``sim``);
the command-line interface wires them together.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("align-ctrl")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
