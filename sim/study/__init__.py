"""Controller gain studies: many closed-loop episodes over gains × scenarios (issue 7).

* :mod:`sim.study.params` — the study's parameters (gains and scenario knobs), their units and
  defaults, and :func:`full_point_metrics`: one point on the full-stack simulation;
* :mod:`sim.reduced` — the vectorised reduced path (many points at once in numpy).
"""
