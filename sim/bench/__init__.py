"""Benchmarks of align-ctrl: accuracy against bounds and cost per call, run side by side.

Each benchmark module runs its benchmark into a JSON-ready dict; its report and files are in
the module itself or its ``*_report`` companion, on :mod:`sim.bench.report`'s machine, header,
timing and file helpers; ``align-ctrl bench <name>`` (:mod:`sim.commands.bench`) runs them.
They may import the simulated world: they live in ``sim``, above ``align_ctrl``.
"""
