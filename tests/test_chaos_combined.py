"""The chaos suite for the combined step (both axes at once): link cuts that each fall on a
combined step, and `kill -9` of the master while one moves. Full size: `rcs bench chaos`."""

from __future__ import annotations

from pathlib import Path

import pytest

from tools.chaos import scenarios

pytestmark = [pytest.mark.chaos, pytest.mark.timeout(300)]


def test_link_cuts_during_combined_steps_lose_nothing_on_either_axis(tmp_path: Path) -> None:
    r = scenarios.link_cuts(tmp_path, cuts=12, seed=4, distance_mm=30.0, rotate=True)
    assert r["cuts"] >= 12 and r["combined_cuts"] == r["cuts"], r  # every cut on a Move
    assert r["master_exit"] == 0, r
    assert r["executed_twice"] == 0 and r["lost_steps"] == 0, r
    assert r["steps_executed"] == r["steps_acked"] == 30, r
    assert r["combined_steps"] >= 25, r  # rotate-on-advance: nearly every step is combined
    assert r["master_travel_mm"] == pytest.approx(r["commanded_mm"], abs=1e-6), r
    assert r["travel_gap_mm"] < 0.1 and r["rotation_gap_deg"] < 0.5, r
    assert r["lost_rotation_deg"] < 0.05, r  # what the hand turned, the slave turned


def test_kill_9_of_the_master_mid_combined_step_halts_both_axes(tmp_path: Path) -> None:
    r = scenarios.kill_master(tmp_path, seed=3, rotate=True)
    assert r["combined_fraction"] > 0.9, r  # the step moving was a combined one
    assert r["kill_to_halt_s"] > 0 and r["master_connected_after"] is False, r
    assert r["moved_after_halt_mm"] == 0.0 and r["moved_after_halt_deg"] == 0.0, r
