"""The floor of a control tick: the compiled library calls it cannot avoid, timed alone.

Per tick of the benchmark's loop, on that tick's data: Pinocchio's forward kinematics and
tool-frame Jacobian at ``q`` (the controller's own fast path, its model and data), one warm-started
OSQP solve of the tick's QP (a second workspace of the same pattern; the buffers are loaded
before the clock starts) and one 7-DoF Ruckig update from the smoother's reference towards
the tick's velocity command (input and output objects of its own). What the tick costs above
their sum is Python around them (docs/benchmarks.md).
"""

from __future__ import annotations

import time

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Ruckig

from align_ctrl.pipeline import AlignmentPipeline
from align_ctrl.qp_backend import OsqpBackend

FLOOR_PIECES = ("floor_fk", "floor_qp", "floor_ruckig", "floor")


class LibraryFloor:
    """The compiled calls of ``pipeline``'s tick: its kinematics, a copy of its QP workspace, a
    Ruckig of the same limits."""

    def __init__(self, pipeline: AlignmentPipeline) -> None:
        smoother, controller = pipeline.smoother, pipeline.controller
        self._kinematics = controller.tool_kinematics  # its FK + Jacobian fast path
        s = controller.settings
        self._qp = controller.composer.qp  # the composer's buffers: this tick's QP after decide
        self.qp = OsqpBackend(
            self._qp, eps=s.solver_eps, max_iter=s.solver_max_iter, polishing=s.osqp_polishing
        )
        self._smoother = smoother
        n = smoother.n_dof
        self._otg = Ruckig(n, smoother.dt)
        inp, self._out = InputParameter(n), OutputParameter(n)
        self._inp = inp
        inp.control_interface = ControlInterface.Velocity
        for limit in ("max_velocity", "max_acceleration", "max_jerk"):
            setattr(inp, limit, getattr(smoother, limit).tolist())
        inp.target_acceleration = [0.0] * n
        self.q = self.jacobian = self.x = None  # the last tick's joints, Jacobian, QP solution

    def step(self, q: np.ndarray, dq_command: np.ndarray) -> tuple[int, int, int]:
        """ns of the kinematics, the QP solve and the Ruckig update for a tick at ``q`` (rad)
        whose QP the controller has just composed and whose command is ``dq_command``."""
        clock = time.perf_counter_ns
        t0 = clock()
        jacobian = self._kinematics(q)[0]
        t1 = clock()
        self.qp.load(self._qp)
        t2 = clock()
        _, x = self.qp.run()
        t3 = clock()
        inp, smoother = self._inp, self._smoother
        inp.current_position = smoother.q.tolist()
        inp.current_velocity = smoother.dq.tolist()
        inp.current_acceleration = smoother.ddq.tolist()
        inp.target_velocity = dq_command.tolist()
        t4 = clock()
        self._otg.update(inp, self._out)
        t5 = clock()
        self.q, self.jacobian, self.x = q, jacobian, x
        return t1 - t0, t3 - t2, t5 - t4
