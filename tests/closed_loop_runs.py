"""The closed loop as the closed-loop tests run it: one turn of the configuration with the
world's direction and keys changed, and its metrics, each run once per process
(tests/test_closed_loop.py, tests/test_closed_loop_robustness.py, tests/test_sensing.py)."""

from align_ctrl.config import AlignConfig
from align_ctrl.configure import robot_kinematics
from align_ctrl.metrics import closed_loop_metrics
from sim.closed_loop import run_closed_loop, to_record

DEFAULT = AlignConfig()
LIMITS = robot_kinematics(DEFAULT)
# The runs made so far in this process, by their whole configuration: a run is a function of
# its configuration (the seeds are in it), so two tests that need the same one share it.
_RUNS: dict[tuple[str, str | None], tuple[dict, object]] = {}


def world(direction_deg: float, **keys) -> AlignConfig:
    """The default configuration, the world's misalignment in ``direction_deg``, and ``keys``
    (dotted configuration keys) changed."""
    return DEFAULT.overlay({"world.misalignment_direction_deg": direction_deg, **keys})


def metrics(config: AlignConfig, controller: str = "estimator", transport=None, **keys):
    """The metrics and the run of ``config`` with ``controller`` and ``keys``, the F/T samples
    by ``transport`` (see :func:`sim.closed_loop.run_closed_loop`; each configuration and
    transport run once per process)."""
    config = config.overlay({"controller.mode": controller, **keys})
    key = (config.model_dump_json(), transport)
    if key not in _RUNS:
        run = run_closed_loop(config, transport=transport, record_every=10)
        record = to_record(run, LIMITS.lower_limits, LIMITS.upper_limits)
        _RUNS[key] = (closed_loop_metrics(record, controller, wall_s=run.wall_s), run)
    m, run = _RUNS[key]
    return dict(m), run
