"""Controller gain studies: many closed-loop episodes over gains × scenarios.

* :mod:`sim.study.params` — the parameters a study varies, each a key of the configuration;
* :mod:`sim.study.spec` — a study file, expanded into points;
* :mod:`sim.study.runner` — points in chunks on local processes or Dask, the full-stack path;
* :mod:`sim.study.output` — the output folder: manifest, base configuration, results.csv;
* :mod:`sim.study.reduced` and :mod:`sim.study.compliance` — the vectorised reduced path;
* :mod:`sim.study.report` and :mod:`sim.study.tune` — the report; Optuna tuning.
"""
