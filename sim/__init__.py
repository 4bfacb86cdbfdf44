"""Simulated plant and synthetic data, built on :mod:`align_ctrl`'s models.

* :mod:`sim.runfile` — a recorded valve turn (run-file format of :mod:`align_ctrl.runfile`)
  from the contact model, with F/T noise and bias;
* :mod:`sim.poses` — tool-pose measurements of a Gen3 with known calibration offsets.

The closed-loop plant behind the ``hw`` interfaces comes with issue 5. ``align_ctrl`` never
imports this package (only its CLI wiring layer does).
"""
