"""align-ctrl: self-aligning valve turning from reaction torques (the science and the controller;
never the drivers in ``hw`` or the simulated plant in ``sim``)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("align-ctrl")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
