"""Benchmarks of align-ctrl: accuracy against bounds and cost per call, each run into a
JSON-ready dict, reported by its module (or its ``*_report``) on :mod:`sim.bench.report`'s
helpers and run by ``align-ctrl bench <name>``. They live in ``sim`` to use the simulated world."""
