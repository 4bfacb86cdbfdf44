"""Simulated worlds, device emulators, closed loop, gain studies and synthetic data, built on
:mod:`align_ctrl`'s models and behind :mod:`hw`'s interfaces. ``align_ctrl`` never imports
this package (it finds the worlds and commands by name, :mod:`align_ctrl.registry`).
"""
