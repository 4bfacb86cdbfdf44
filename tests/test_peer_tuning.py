"""The baselines' tuning in ``bench sensing`` (sim/bench/sensing.py): the search brackets its
best point, the criterion is the one docs/benchmarks.md states, and each run's figures are
read per turn."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from sim.bench import sensing
from sim.bench.sensing import bracket_search, tuning_score, turn_figures


def _table_search(table: np.ndarray, probes):
    axes = tuple(tuple(float(i) for i in range(n)) for n in table.shape)
    return bracket_search(axes, probes, lambda v: float(table[tuple(int(x) for x in v)]))


def test_the_search_ends_at_an_interior_best_with_every_neighbour_scored_and_worse():
    """A bowl with its floor at (5, 2) of a 7 × 5 grid, the search probed from (1, 1) and a
    corner: it walks to (5, 2), has scored its four neighbours (each worse) and not the whole
    grid. A search that stopped at the first probe, or never looked past one step, fails."""
    i, j = np.meshgrid(np.arange(7), np.arange(5), indexing="ij")
    table = (i - 5.0) ** 2 + 2.0 * (j - 2.0) ** 2
    best, scores = _table_search(table, ((1, 1), (0, 4)))
    assert best == (5, 2)
    for neighbour in ((4, 2), (6, 2), (5, 1), (5, 3)):
        assert scores[neighbour] > scores[best]
    assert len(scores) < table.size


def test_the_search_starts_from_the_best_probe_not_the_first():
    """Two basins: the first probe is the floor of a shallow one (1.0 at index 1), the second
    (0.5 at index 7) on the side of the deeper one (0.0 at index 6): the search ends at 6."""
    table = np.array([3.0, 1.0, 2.0, 4.0, 2.0, 1.5, 0.0, 0.5, 2.0])
    best, scores = _table_search(table, ((1,), (7,)))
    assert best == (6,)
    assert scores[(5,)] > 0.0 < scores[(7,)]


def test_a_best_on_the_grid_edge_is_returned_as_such():
    table = np.array([0.0, 1.0, 2.0, 3.0])
    best, _ = _table_search(table, ((2,),))
    assert best == (0,)


def _row(status: str, *maxima: float) -> dict:
    return {"status": status, "turns": [{"max_last_half_deg": m} for m in maxima]}


def test_the_score_is_the_mean_first_turn_last_half_maximum_and_a_stop_is_infinite():
    assert tuning_score([_row("completed", 0.2, 9.0), _row("completed", 0.4)]) == pytest.approx(0.3)
    assert tuning_score([_row("completed", 0.2), _row("stopped", 0.1)]) == math.inf
    assert tuning_score([_row("completed", 0.2), {"status": "completed", "turns": []}]) == math.inf


def test_turn_figures_reads_each_turn_of_the_run(monkeypatch):
    """A stand-in run of 3 turns (ending a hair short, as a run does), its tilt 3° at the start
    falling linearly to 0 at 1.5 turns, then 0.05°: turn 1 ends at 1°, its last half peaks at
    2° (at 0.5 turn), it has not converged; turn 3 ends at 0.05°, below 0.1° from 1.45 turns."""
    t = np.linspace(0.0, 30.0, 30001)
    turns = 2.9995 * t / t[-1]
    tilt_deg = np.where(turns < 1.5, 3.0 * (1.0 - turns / 1.5), 0.05)
    run = SimpleNamespace(
        alpha=-2.0 * math.pi * turns,  # the sign of the turn does not matter
        t=t,
        tilt_true_rad=np.radians(tilt_deg),
        stop_reason=None,
    )
    monkeypatch.setattr(sensing, "run_closed_loop", lambda config: run)
    base = SimpleNamespace(overlay=lambda overrides: None)
    out = turn_figures(base, {})
    assert out["status"] == "completed"
    assert len(out["turns"]) == 3
    first, _, last = out["turns"]
    assert first["final_deg"] == pytest.approx(1.0, abs=1e-3)
    assert first["max_last_half_deg"] == pytest.approx(2.0, abs=1e-3)
    assert first["convergence_time_s"] is None
    assert last["final_deg"] == pytest.approx(0.05)
    assert last["max_last_half_deg"] == pytest.approx(0.05)
    assert last["convergence_time_s"] == pytest.approx(30.0 * 1.45 / 2.9995, abs=0.002)


def test_the_adaptive_peer_at_its_default_gains_wanders_as_documented():
    """The schema's default gains are the ones the bench's search picked (docs/benchmarks.md,
    "The baselines tuned"), and its first tuning case there (wrist F/T with the tool-load
    error, MuJoCo, 0°, seed 0, one turn) reproduces within 2×: the maximum misalignment over
    the last half of the turn 2.40°, never below 0.1° to the end. A peer that converged, or
    one that diverged, fails; so do defaults other than the selected ones."""
    pytest.importorskip("mujoco")
    from align_ctrl.config import AlignConfig

    config = sensing.SensingBenchConfig(base=AlignConfig().overlay({"world.engine": "mujoco"}))
    c = config.base.controller
    selected = (4.0, 0.0, 2.0)
    assert (
        c.adaptive_torque_gain,
        c.adaptive_torque_integral_gain,
        c.adaptive_axis_gain,
    ) == selected
    direction, seed = sensing.TUNING_CASES[0]
    out = turn_figures(
        config.base,
        {
            **sensing.source_overrides(config, "wrist"),
            "controller.mode": "adaptive",
            "world.misalignment_direction_deg": direction,
            "world.seed": seed,
        },
    )
    assert out["status"] == "completed"
    (turn,) = out["turns"]
    assert 2.40 / 2.0 <= turn["max_last_half_deg"] <= 2.0 * 2.40
    assert turn["convergence_time_s"] is None
