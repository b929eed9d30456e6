"""`rcs watch` and `rcs status --master` on both axes: the master's status rows say which axis
and unit each is, and a combined step (both axes at once, one seq) is one step with both
parts. A real slave and master (a rotate-on-advance operator) as the watch's own tests run
them, and the grouping of rows alone, including the rows the frame's room may have cut."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from daemon_pair import daemon_pair, master_status, wait_for
from processes import rcs
from rich.console import Console

from protocol.messages import Status
from tools.watch.steps import step_views
from tools.watch.view import Seen, steps_table

pytestmark = pytest.mark.timeout(180)

#: a slow stroke that turns the tool as it advances: combined steps all the way
ROTATE_ADVANCE = [
    'motion.backend="profile"',
    'motion.profile="rotate_advance"',
    "motion.distance_mm=100.0",
    "motion.velocity_mm_s=4.0",
    "motion.turn_deg=30.0",
    "motion.turn_every_mm=10.0",
]


def row(seq: int, axis: str | None, combined: int, **kw: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"seq": seq, "status": "DONE", "reason": "NONE", "combined": combined}
    if axis is not None:
        out |= {"axis": axis, "unit": "deg" if axis == "rotation" else "mm"}
    return out | {"cmd_mm": 1.0, "slave_mm": 20.0, "err_mm": 0.001, "rtt_ms": 9.0} | kw


def test_rows_group_into_steps_a_combined_one_with_both_parts() -> None:
    rows = [
        row(2, "rotation", 1),  # the frame's room cut its translation's row: left out
        row(1, None, 0),  # a master that predates the axis columns: the translation's
        row(3, "translation", 1, lag_ms=40.0),
        row(3, "rotation", 1, cmd_mm=2.5, slave_mm=7.5, err_mm=-0.2, lag_ms=55.0),
        row(4, "rotation", 0, status="REJECTED", reason="OUT_OF_LIMITS", err_mm=None),
        row(5, "translation", 1),
        row(5, "rotation", 1, status="REJECTED", reason="OUT_OF_LIMITS"),
        row(6, "translation", 0),
        row(6, "translation", 0),  # the same seq, not combined (a replay): two steps
    ]
    steps = step_views(rows)
    assert [(s.seq, s.axis) for s in steps] == [
        (1, "translation"),
        (3, "both"),
        (4, "rotation"),
        (5, "both"),
        (6, "translation"),
        (6, "translation"),
    ]
    both = steps[1]
    assert [(p.axis, p.unit, p.cmd) for p in both.parts] == [
        ("translation", "mm", 1.0),
        ("rotation", "deg", 2.5),
    ]
    assert both.lag_ms == 55.0 and both.status == "DONE" and both.done
    assert steps[2].status == "REJECTED/OUT_OF_LIMITS" and not steps[2].done
    assert steps[3].status == "DONE / REJECTED/OUT_OF_LIMITS" and not steps[3].done
    assert step_views(rows[:1]) and not step_views(rows[:2])[0].combined
    master = Seen("127.0.0.1:5711")
    master.update(Status(translation_mm=0.0, rotation_deg=0.0))
    master.extra = {"steps": rows}  # more than one frame holds: the view's grouping alone
    console = Console(record=True, width=160)
    console.print(steps_table(master, steps_n=10))
    text = console.export_text()
    assert "last steps (both axes;" in text
    lines = text.splitlines()
    (at,) = [i for i, line in enumerate(lines) if re.search(r"│\s+3 │ DONE\s+│ translation", line)]
    assert "1.000 mm" in lines[at] and "0.0010 mm" in lines[at]
    assert "rotation" in lines[at + 1] and "2.500 deg" in lines[at + 1]
    assert "-0.2000 deg" in lines[at + 1] and "│  " in lines[at + 1]  # the same row, no seq
    assert re.search(r"│\s+4 │ REJECTED/OUT_OF_LIMITS\s+│ rotation\s+│\s+1.000 deg", text)


def test_watch_and_status_show_both_axes_steps_of_a_rotate_on_advance_run(
    tmp_path: Path,
) -> None:
    with daemon_pair(tmp_path, master_set=ROTATE_ADVANCE) as pair:

        def combined_rows() -> dict[str, Any] | None:
            now = master_status(pair)
            rows = now["extra"]["steps"]
            pairs = [r for r in rows if r.get("combined") and r["status"] == "DONE"]
            return now if len({r["seq"] for r in pairs}) >= 2 else None

        now = wait_for("combined steps in the master's status", combined_rows)
        rows = now["extra"]["steps"]
        assert {(r["axis"], r["unit"]) for r in rows} <= {
            ("translation", "mm"),
            ("rotation", "deg"),
        }
        assert {r["axis"] for r in rows if r["combined"]} == {"translation", "rotation"}
        # the slave's limits as the master heard them, both axes (the rotation's: a tail field)
        assert now["extra"]["link"]["limits"] == {
            "translation_mm": [15.0, 135.0, 10.0, 50.0],
            "rotation_deg": [-3600.0, 3600.0, 90.0, 360.0],
        }
        text = rcs("status", "--master", "--port", str(pair.master_port)).stdout
        assert "limits       translation [15, 135] mm, steps ≤ 10 mm at ≤ 50 mm/s   rotation " in (
            text
        )
        assert "[-3600, 3600] deg, steps ≤ 90 deg at ≤ 360 deg/s" in text
        assert re.search(r"step \d+\s+DONE\s+translation cmd -?\d+\.\d+ mm .* rotation cmd", text)
        out = rcs(
            "watch",
            "--once",
            "--slave-port",
            str(pair.slave_port),
            "--master-port",
            str(pair.master_port),
            COLUMNS="160",
        )
        assert out.returncode == 0, out.stderr
        lines = out.stdout.splitlines()
        heads = [
            i
            for i, line in enumerate(lines)
            if re.search(r"│\s+\d+ │ DONE\s+│ translation\s+│\s+-?\d+\.\d+ mm", line)
        ]
        combined = [i for i in heads if re.search(r"│\s+│\s+│ rotation\s+│.* deg", lines[i + 1])]
        assert combined, out.stdout
        assert "last steps (both axes;" in out.stdout
