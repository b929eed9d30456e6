"""The rotation axis: the step log's axis columns, the plant file's rotation section (degrees,
the rotation's own bounds), both simulated drives following it, the in-process recording of a
rotation, and `rcs analyze --axis rotation` naming a belt's physics in degrees."""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import started_executor
from drive_twins import expected_positions

from firmware_shims.world.plant import (
    PlantSpec,
    belt_rotation_path,
    default_plant,
    load_plant,
    make_effect,
)
from firmware_shims.world.plant.generate import ROTATION_MOTION, generate_steplog
from protocol.messages import Axis
from protocol.steplog import (
    REQUIRED_COLUMNS,
    StepLogError,
    StepLogWriter,
    read_steplog,
    write_steplog,
)

#: the belt of the analysis test, in degrees (the rotation section spells its names in deg)
BELT = {
    "sigma_deg": 0.03,
    "effects": [
        {"name": "backlash", "gap_deg": 1.5},
        {"name": "scale", "ratio": -0.02},
        {"name": "periodic", "amplitude_deg": 0.3, "period_deg": 360.0, "phase_rad": 1.0},
    ],
}


def row(run: int, step: int, cmd: float, **extra: Any) -> dict[str, Any]:
    return {
        "run": run,
        "step": step,
        "t_s": 0.1 * step,
        "master_mm": cmd,
        "cmd_mm": cmd,
        "master_v_mm_s": 10.0,
        "sent_mm": cmd,
        "slave_before_mm": 0.0,
        "slave_after_mm": cmd,
        "status": "DONE",
        **extra,
    }


# -- the step log ---------------------------------------------------------------------------------


def test_every_row_names_its_axis_and_a_reader_gets_one_axis(tmp_path: Path) -> None:
    path = tmp_path / "mixed.csv"
    with StepLogWriter(path) as w:
        w.write(row(0, 0, 2.0, seq=1))  # says nothing: translation
        w.write(row(0, 1, 3.0, seq=2, axis="translation", combined=1))
        w.write(row(0, 0, 15.0, seq=2, axis="rotation", combined=1))  # the same combined step
        w.write(row(0, 1, -5.0, seq=3, axis="rotation", unit="deg"))
    header = path.read_text(encoding="utf-8").splitlines()[0].split(",")
    assert header[-3:] == ["axis", "unit", "combined"]
    t = read_steplog(path)
    assert t["cmd_mm"].tolist() == [2.0, 3.0]
    assert t["unit"].tolist() == ["mm", "mm"] and t["combined"].tolist() == [0, 1]
    r = read_steplog(path, axis="rotation")
    assert r["cmd_mm"].tolist() == [15.0, -5.0] and r["unit"].tolist() == ["deg", "deg"]
    assert r["seq"][0] == t["seq"][1]  # one combined step, two rows
    every = read_steplog(path, axis=None)
    assert every["run"].size == 4 and every["combined"].tolist() == [0, 1, 1, 0]
    write_steplog(tmp_path / "again.csv", every)  # a merge (loopback's) keeps every row as it was
    again = read_steplog(tmp_path / "again.csv", axis=None)
    for k in ("run", "seq", "cmd_mm", "axis", "unit", "combined"):
        assert again[k].tolist() == every[k].tolist()


def test_a_log_without_axis_columns_is_translation(tmp_path: Path) -> None:
    path = tmp_path / "old.csv"
    cols = {c: [row(0, i, 1.0)[c] for i in range(3)] for c in REQUIRED_COLUMNS}
    write_steplog(path, cols)
    assert read_steplog(path)["run"].size == 3
    assert read_steplog(path, axis="rotation")["run"].size == 0


@pytest.mark.parametrize(
    ("cells", "column"),
    [
        ({"axis": "yaw"}, "axis"),
        ({"axis": "rotation", "unit": "mm"}, "unit"),
        ({"combined": "2"}, "combined"),
    ],
)
def test_a_bad_axis_cell_is_one_line(tmp_path: Path, cells: dict[str, str], column: str) -> None:
    path = tmp_path / "bad.csv"
    base = {**row(0, 0, 1.0), "axis": "translation", "unit": "mm", "combined": "0", **cells}
    path.write_text(",".join(base) + "\n" + ",".join(str(v) for v in base.values()) + "\n")
    with pytest.raises(StepLogError) as err:
        read_steplog(path, axis=None)
    msg = str(err.value)
    assert "\n" not in msg and f"row 1 (line 2), column {column}" in msg


def test_the_writer_refuses_a_unit_that_is_not_the_axis_s(tmp_path: Path) -> None:
    with StepLogWriter(tmp_path / "w.csv") as w, pytest.raises(ValueError, match="unit 'mm'"):
        w.write(row(0, 0, 1.0, axis="rotation", unit="mm"))


# -- the plant file's rotation section ------------------------------------------------------------


def test_the_rotation_section_is_in_degrees_and_round_trips(tmp_path: Path) -> None:
    spec = PlantSpec.model_validate({"rotation": BELT})
    rot = spec.axis("rotation")
    assert rot.sigma_mm == 0.03 and rot.effect("backlash").gap_mm == 1.5  # type: ignore[union-attr]
    spec.dump(tmp_path / "p.json")
    text = (tmp_path / "p.json").read_text(encoding="utf-8")
    section = json.loads(text)["rotation"]
    assert "sigma_deg" in section and {"name": "backlash", "gap_deg": 1.5} in section["effects"]
    assert load_plant(tmp_path / "p.json") == spec
    assert spec.axis("translation").rotation is None
    # no section: the rotation is ideal, and a translation-only file is written as before
    assert default_plant().axis("rotation").effects == []
    assert "rotation" not in default_plant().model_dump_json()
    assert load_plant(belt_rotation_path()).axis("rotation").effect("backlash") is not None
    # world-only physics in the section too, its names in degrees as well
    world = {"kind": "accel_slip", "knee_deg_s2": 500.0, "loss_deg_per_deg_s2": 0.001}
    spun = PlantSpec.model_validate({"rotation": {"world": [world]}})
    assert spun.axis("rotation").world == [
        {"kind": "accel_slip", "knee_mm_s2": 500.0, "loss_mm_per_mm_s2": 0.001}
    ]
    assert json.loads(spun.model_dump_json())["rotation"]["world"] == [world]


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ({"sigma_mm": 0.1}, "sigma_mm: this section is in deg: sigma_deg"),
        ({"effects": [{"name": "backlash", "gap_mm": 1.0}]}, "in deg: gap_deg"),
        ({"effects": [{"name": "backlash", "gap_deg": 8.0}]}, "backlash.gap_deg = 8"),
        (
            {"effects": [{"name": "periodic", "amplitude_deg": 0.2, "period_deg": 720.0}]},
            "periodic.period_deg = 720 is outside the rotation axis's [1, 400] deg",
        ),
    ],
)
def test_a_rotation_section_out_of_its_axis_is_one_line(
    tmp_path: Path, section: dict[str, Any], message: str
) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"rotation": section}), encoding="utf-8")
    with pytest.raises(ValueError) as err:
        load_plant(path)
    assert message in str(err.value) and "\n" not in str(err.value)
    # the same values are fine on the translation axis (mm)
    mm = {k.replace("_deg", "_mm"): v for k, v in section.items()}
    effects = [{k.replace("_deg", "_mm"): v for k, v in e.items()} for e in mm.get("effects", [])]
    PlantSpec.model_validate({**mm, "effects": effects})


def test_a_bad_rotation_field_is_named_as_the_file_spells_it(tmp_path: Path) -> None:
    """The section is read in the library's names (`gap_mm`); its error says `gap_deg`."""
    path = tmp_path / "bad.json"
    bad = {"effects": [{"name": "backlash", "gap_deg": "wide"}]}
    path.write_text(json.dumps({"rotation": bad}), encoding="utf-8")
    with pytest.raises(ValueError) as err:
        load_plant(path)
    assert "rotation.effects.0.backlash.gap_deg: " in str(err.value), err.value
    assert "_mm" not in str(err.value)


# -- both simulated drives ------------------------------------------------------------------------


def test_both_simulated_drives_move_the_rotation_by_its_section() -> None:
    """SimDrive and the register-level AZD-KD simulator (id 2 beside id 1 on one emulated
    line, the line's turnaround between them) follow the plant file's rotation section: the
    same motion as its simulator fed the same steps (the AZD-KD's to its 0.36° motor steps),
    far from the ideal rotation."""
    from firmware_shims.daemon.clock import ScaledClock
    from firmware_shims.drive.azd_kd.config import AzdKdSimConfig
    from firmware_shims.drive.config import SimDriveConfig
    from protocol.messages import Step
    from slave_daemon.executor import AxisLimits

    moves = [(20.0, 60.0), (25.0, 150.0), (-12.0, -40.0), (30.0, 200.0), (-18.0, -120.0)]

    async def drive(cfg: Any) -> tuple[list[float], list[float]]:
        clock = ScaledClock(5.0)  # slow enough that a loaded machine's pause is no timeout
        limits = {
            Axis.TRANSLATION: AxisLimits(15.0, 135.0, 10.0, 0.5, 50.0),
            Axis.ROTATION: AxisLimits(-720.0, 720.0, 90.0, 1.0, 720.0),
        }
        ex, _ = await started_executor(cfg, clock, limits)
        target, after, translation = 0.0, [], []
        try:
            for d, v in moves:
                target += d
                ack = await ex.execute_step(
                    Step(axis=Axis.ROTATION, delta_mu=d, target_mu=target, master_v_mu_s=v)
                )
                after.append(ack.slave_after_mu)
                t = await ex.execute_step(  # the other id on the same line, between them
                    Step(axis=Axis.TRANSLATION, delta_mu=1.0, target_mu=15.0 + len(after))
                )
                translation.append(t.slave_after_mu)
        finally:
            await ex.close()
        return after, translation

    cfg = {"plant_file": str(belt_rotation_path()), "seed": 4, "start_mm": 15.0}
    sim_after, sim_t = asyncio.run(drive(SimDriveConfig(**cfg)))
    # on the emulated 115200-baud line: character times and t3.5 before each answer
    azd_after, azd_t = asyncio.run(drive(AzdKdSimConfig(**cfg, byte_timing=True)))
    rot = load_plant(belt_rotation_path()).axis("rotation")
    q = 0.36  # one motor step of the rotation's AZD-KD (1000 steps a 360° turn)
    expect, expect_grid = expected_positions(rot, 5, 0.0, moves, q)  # the rotation's seed + 1
    assert sim_after == pytest.approx(expect, abs=1e-9)
    assert azd_after == pytest.approx(expect_grid, abs=q + 1e-9)
    assert max(abs(a - b) for a, b in zip(sim_after, azd_after, strict=True)) <= q + 1e-9
    ideal = np.cumsum([d for d, _ in moves])
    assert np.abs(np.asarray(sim_after) - ideal).max() > 3 * q
    assert azd_t == pytest.approx(sim_t, abs=0.1)  # the translation still moves on its id


# -- the in-process recording ----------------------------------------------------------------------


def test_inprocess_records_the_rotation_in_degrees(tmp_path: Path) -> None:
    from slave_daemon.compensation import IdentityCompensator
    from tools.inprocess import Stroke, run_strokes, write_traces

    plant = load_plant(belt_rotation_path())
    strokes = [Stroke(0.0, [20.0, 30.0, -15.0], [60.0, 150.0, -90.0]) for _ in range(2)]
    traces = run_strokes(plant, IdentityCompensator, strokes, seed=3, axis=Axis.ROTATION)
    log = tmp_path / "rot.csv"
    assert write_traces(log, traces, Axis.ROTATION) == 6
    assert read_steplog(log)["run"].size == 0  # nothing for a translation reader
    cols = read_steplog(log, axis="rotation")
    assert set(cols["unit"]) == {"deg"}
    sim = plant.axis("rotation").simulator(3)
    sim.reset(0.0)
    moved = [sim.step(u, v) for u, v in zip(strokes[0].steps_mm, strokes[0].v_mm_s, strict=True)]
    got = cols["slave_after_mm"][:3] - cols["slave_before_mm"][:3]
    assert got == pytest.approx(moved, abs=1e-9)


# -- rcs analyze --axis ----------------------------------------------------------------------------


def mixed_log(path: Path, rotation: PlantSpec | None, seed: int) -> None:
    """Translation rows (a small backlash) as the master writes them; with `rotation`, a
    rotation run beside each, some steps combined (one seq, two rows); without, the
    translation rows alone, in a log with no axis columns."""
    spec = PlantSpec(sigma_mm=0.02, effects=[make_effect("backlash", gap_mm=0.3)])
    t = generate_steplog(spec, 12, 25, seed=seed)
    t["seq"] = np.arange(t["run"].size)
    if rotation is None:
        write_steplog(path, t)
        return
    r = generate_steplog(rotation, 20, 30, seed=seed + 1, motion=ROTATION_MOTION, axis="rotation")
    t |= {"axis": np.full(t["run"].size, "translation"), "unit": np.full(t["run"].size, "mm")}
    t["combined"] = np.zeros(t["run"].size, dtype=int)
    t["combined"][::5] = 1
    r["seq"] = np.arange(r["run"].size) + 1000
    r["seq"][: t["run"].size : 5] = t["seq"][::5]
    r["combined"][: t["run"].size : 5] = 1
    write_steplog(path, {k: np.concatenate([t[k], r[k]]) for k in t})


@pytest.mark.timeout(120)
def test_analyze_rotation_names_the_belt_in_degrees(tmp_path: Path) -> None:
    from tools.commands.analyze import analyze_steplog, print_summary

    belt = PlantSpec.model_validate({"rotation": BELT}).axis("rotation")
    log = tmp_path / "mixed.csv"
    mixed_log(log, belt, seed=3)
    out = analyze_steplog(
        log,
        axis="rotation",
        json_out=tmp_path / "out.json",
        plant_out=tmp_path / "plant.json",
        bootstrap=4,
        progress=False,
    )
    found = {e.name: e.params for e in out.effects}
    assert set(found) == {"backlash", "scale", "periodic"}, out.effects
    assert found["backlash"]["gap_deg"] == pytest.approx(1.5, abs=0.1)
    assert found["scale"]["ratio"] == pytest.approx(-0.02, abs=0.003)
    assert found["periodic"]["amplitude_deg"] == pytest.approx(0.3, abs=0.03)
    assert found["periodic"]["period_deg"] == pytest.approx(360.0, rel=0.03)
    assert not out.unexplained and out.n_runs == 20
    assert json.loads((tmp_path / "out.json").read_text())["settings"]["unit"] == "deg"
    plant = load_plant(tmp_path / "plant.json")  # the result is the file's rotation section
    assert plant.effects == [] and plant.axis("rotation").effect("backlash") is not None
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        print_summary(out, unit="deg")
    summary = text.getvalue()
    assert "backlash gap 1.5 deg [" in summary and "sigma 0.0" in summary, summary
    assert "mm" not in summary


@pytest.mark.timeout(120)
def test_a_translation_analysis_of_a_mixed_log_is_unchanged(tmp_path: Path) -> None:
    from tools.commands.analyze import analyze_steplog

    belt = PlantSpec.model_validate({"rotation": BELT}).axis("rotation")
    outs = []
    for name, rotation in (("alone.csv", None), ("mixed.csv", belt)):
        mixed_log(tmp_path / name, rotation, seed=7)
        out = analyze_steplog(tmp_path / name, bootstrap=0, progress=False)
        outs.append(out.model_dump(exclude={"steplog"}))
    assert outs[0] == outs[1]
    assert [e["name"] for e in outs[0]["effects"]] == ["backlash"]


def test_analyze_axis_on_a_log_without_that_axis_is_one_line(tmp_path: Path, capsys) -> None:
    from tools.cli import main

    log = tmp_path / "t.csv"
    mixed_log(log, None, seed=1)
    assert main(["analyze", str(log), "--axis", "rotation", "--json", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"rcs analyze: {log}: no rotation steps in the log"
    assert main(["analyze", "--paper", "--axis", "rotation", "--json"]) == 2
    assert "no rotation" in capsys.readouterr().err


def test_a_rotation_fit_beyond_the_rotation_s_bounds_is_one_line() -> None:
    from tools.commands.analyze import _as_axis

    fit = PlantSpec(effects=[make_effect("periodic", amplitude_mm=0.3, period_mm=700.0)])
    with pytest.raises(ValueError) as err:
        _as_axis(fit, "rotation", None)
    assert str(err.value) == (
        "the rotation fit is no rotation plant: rotation: periodic.period_deg = 700 is outside "
        "the rotation axis's [1, 400] deg"
    )


def test_loopback_s_merge_keeps_every_axis_s_rows(tmp_path: Path) -> None:
    """The merged step log keeps the rotation's rows; the summary is the translation's."""
    from tools.loopback import _merge

    part = tmp_path / "part.csv"
    with StepLogWriter(part) as w:
        w.write(row(0, 0, 2.0, seq=1))
        w.write(row(0, 0, 15.0, seq=1, axis="rotation", combined=1))
        w.write(row(0, 1, 3.0, seq=2))
    steps, events = _merge([part], tmp_path / "merged.csv")
    assert steps["cmd_mm"].tolist() == [2.0, 3.0] and not events["run"].size
    assert read_steplog(tmp_path / "merged.csv", axis="rotation")["cmd_mm"].tolist() == [15.0]


def test_a_refused_rotation_fit_is_still_reported(tmp_path: Path, monkeypatch) -> None:
    """A fit that is no plant of its axis: OUT.json says what was found and why no plant file
    was written, and the call fails with one line naming both."""
    import tools.commands.analyze as cmd

    def refuse(*_: object) -> PlantSpec:
        raise ValueError("the rotation fit is no rotation plant: (as refused)")

    monkeypatch.setattr(cmd, "_as_axis", refuse)
    log = tmp_path / "r.csv"
    plain = PlantSpec.model_validate({"rotation": {"sigma_deg": 0.05}}).axis("rotation")
    write_steplog(
        log, generate_steplog(plain, 8, 20, seed=2, motion=ROTATION_MOTION, axis="rotation")
    )
    out_json, plant = tmp_path / "out.json", tmp_path / "plant.json"
    with pytest.raises(ValueError) as err:
        cmd.analyze_steplog(
            log, axis="rotation", json_out=out_json, plant_out=plant, bootstrap=0, progress=False
        )
    assert str(err.value) == (
        "the rotation fit is no rotation plant: (as refused) (no plant file written; what was "
        f"found: {out_json})"
    )
    found = json.loads(out_json.read_text())
    assert found["plant_file"] is None and "as refused" in found["settings"]["plant_refused"]
    assert not plant.exists()
