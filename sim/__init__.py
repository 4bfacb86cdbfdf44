"""Simulated plant: the spring-model valve and arm behind the ``hw`` interfaces.

Planned (issues 3 and 5): a run-file writer driven by :class:`align_ctrl.model.ValveContact`,
then the closed-loop plant (true kinematics, joint compliance, valve bearing, F/T sensor model).
Nothing in here is implemented yet; ``align_ctrl`` never imports this package.
"""
