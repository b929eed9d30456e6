"""`rcs bench inference` runs every row on a short count (the figures are the benchmark's, no
timing is asserted here)."""

from __future__ import annotations

import argparse

import pytest

from tools.bench import inference


@pytest.mark.timeout(120)
def test_every_row_runs_and_names_its_targets() -> None:
    res = inference.run(argparse.Namespace(model=None, n=20, combined=None))
    assert [r["n"] for r in res.rows] == [20] * 9
    assert {t.name for t in res.targets} == {
        "inference p99",
        "plant + learned residual, one prediction p99",
        "plant + learned residual, compensate() p99",
    }
    assert res.figures["compensate_combined_p99_us"] == res.rows[5]["p99"]
    assert res.figures["torch_in_slave"] is False
    assert len(res.figures["load_average_before_after"]) == 6
