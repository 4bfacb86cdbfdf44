"""Benchmarks of align-ctrl: accuracy against bounds and cost per call, run side by side.

Each module exposes a ``run_benchmark(config)`` that returns a JSON-ready dict, plus helpers to
print and save it; ``align-ctrl bench <name>`` is the command-line entry point. Benchmarks may
import the simulated world: they live in ``sim``, above ``align_ctrl`` in the dependency order.
"""
