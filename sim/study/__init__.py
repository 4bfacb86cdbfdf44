"""Controller gain studies: many closed-loop episodes over gains × scenarios.

A study file (:mod:`~sim.study.spec`, over the parameters of :mod:`~sim.study.params`) is run
in chunks (:mod:`~sim.study.runner`) into an output folder (:mod:`~sim.study.output`) on the
full stack or the vectorised reduced loop (:mod:`~sim.study.reduced`, standing on
:mod:`~sim.study.compliance`), then reported (:mod:`~sim.study.report`) or tuned with Optuna
(:mod:`~sim.study.tune`).
"""
