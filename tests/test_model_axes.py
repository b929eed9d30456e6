"""Each axis's compensator: the rotation's from `[compensation.rotation]` or the model store
(a plant file's rotation section, in degrees), activated and rolled back without a restart, the
translation's untouched; a model refused on the axis it was not made for; and, with the
example belt, the rotation's plant inversion against identity: in-process, on a running slave
whose model is swapped over `rcs model`, and in `rcs loopback` (combined steps)."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest
from processes import ENV, ROOT, rcs, rcs_loopback
from test_model_store import cmd, one_line, upload, variant

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive.sim import SimDrive
from firmware_shims.world.plant import belt_rotation_path, default_plant, load_plant
from protocol.messages import (
    AckStatus,
    Axis,
    HeartbeatAck,
    ModelAction,
    ModelCommand,
    ModelCommandAck,
    Step,
    StepAck,
    StepMode,
)
from protocol.steplog import read_steplog
from slave_daemon.compensation import (
    CompensationConfig,
    IdentityCompensator,
    RotationCompensationConfig,
    build_compensator,
)
from slave_daemon.compensation.admin import ModelAdmin
from slave_daemon.compensation.compensators import PhysicsPredictor
from slave_daemon.compensation.onnx import DEFAULT_MODEL, OnnxModel
from slave_daemon.compensation.plant_model import plant_id
from slave_daemon.compensation.store import ModelStore
from slave_daemon.compensation.watch import WatchedCompensator
from slave_daemon.executor import AxisLimits, AxisRunner
from tools.client import ScriptedMaster, Target
from tools.client.admin import upload_frames
from tools.commands.model import _artefact
from tools.inprocess import Stroke, run_strokes
from tools.procs import start_slave, stopping

BELT = belt_rotation_path()
SHIPPED = f"{OnnxModel(DEFAULT_MODEL).model_id}+fb"
R, T = Axis.ROTATION, Axis.TRANSLATION


def make_admin(store: Path, **kw) -> tuple[ModelAdmin, dict[Axis, AxisRunner]]:
    """Both axes as the slave builds them (app.py): the translation's shipped model, the
    rotation's compensator from `[compensation.rotation]`, on the example belt."""
    config = CompensationConfig(store_dir=str(store), **kw)
    clock = ScaledClock(1e6)
    belt = load_plant(BELT)
    runners = {
        T: AxisRunner(
            SimDrive(T, belt.axis("translation"), clock=clock, start_mu=15.0),
            AxisLimits(15.0, 135.0, 10.0, 0.5, 50.0),
            build_compensator(config),
        ),
        R: AxisRunner(
            SimDrive(R, belt.axis("rotation"), clock=clock),
            AxisLimits(-3600.0, 3600.0, 90.0, 1.0, 360.0),
            build_compensator(config, R),
        ),
    }
    return ModelAdmin(config, runners), runners


def upload_for(admin: ModelAdmin, data: bytes, model_id: str, axis: str):
    header, *chunks = upload_frames(data, model_id, {"label": "test", "axis": axis})
    ack = admin.upload(header)
    for frame in chunks:
        ack = admin.upload(frame)
    return ack


def on(admin: ModelAdmin, action: ModelAction, model_id: str = "", axis: Axis = R):
    return admin.command(ModelCommand(action=action, model_id=model_id, axis=axis))


def test_a_rotation_plant_is_uploaded_activated_and_rolled_back_translation_untouched(
    tmp_path: Path,
) -> None:
    store = tmp_path / "store"
    admin, runners = make_admin(store)
    assert isinstance(runners[R].compensator, WatchedCompensator)
    assert runners[R].compensator.model_id == ""  # identity: the rotation's default
    data, pid = _artefact(BELT, "rotation")
    assert pid == plant_id(load_plant(BELT).model_copy(update={"sigma_mm": 0.0, "effects": []}))
    ack = upload_for(admin, data, pid, "rotation")
    assert ack.stored, ack.detail
    assert json.loads(cmd(admin, ModelAction.SHOW, pid).detail_json)["axis"] == "rotation"
    # listed on its axis only
    assert [m["id"] for m in json.loads(on(admin, ModelAction.QUERY).detail_json)["models"]] == [
        pid
    ]
    assert json.loads(cmd(admin, ModelAction.QUERY).detail_json)["models"] == []
    ack = on(admin, ModelAction.ACTIVATE, pid)
    assert ack.ok and ack.axis is R and ack.active_model_id == pid, ack.detail
    assert "rotation" in ack.detail
    inner = runners[R].compensator.inner
    assert isinstance(inner.predictor, PhysicsPredictor) and inner.max_correction_mm == 3.0
    assert runners[T].compensator.model_id == SHIPPED  # translation untouched
    status = admin.status()
    assert status["active"] == SHIPPED and status["rotation"]["active"] == pid
    assert status["rotation"]["watch"]["axis"] == "rotation"
    assert "threshold_deg" in status["rotation"]["watch"]
    # a restart keeps each axis's model
    admin2, runners2 = make_admin(store)
    assert runners2[R].compensator.model_id == pid
    assert runners2[T].compensator.model_id == SHIPPED
    state = json.loads((store / "state.json").read_text())
    assert state["active"] == "" and state["rotation"]["active"] == pid
    ack = on(admin2, ModelAction.ROLLBACK)
    assert ack.ok and ack.active_model_id == "" and ack.previous_model_id == "configured"
    assert isinstance(runners2[R].compensator.inner, IdentityCompensator)
    assert runners2[T].compensator.model_id == SHIPPED
    ack = on(admin2, ModelAction.ROLLBACK)
    assert not ack.ok
    one_line(ack.detail, "nothing to roll back", "rotation")
    ack = cmd(admin2, ModelAction.ROLLBACK)  # the translation has its own history
    assert not ack.ok and "translation" in ack.detail


def test_a_model_is_refused_on_the_axis_it_was_not_made_for(tmp_path: Path) -> None:
    admin, runners = make_admin(tmp_path / "store")
    tdata, tid = variant(tmp_path, "axes")
    assert upload(admin, tdata, tid).stored  # no axis said: translation
    rdata, rid = _artefact(BELT, "rotation")
    assert upload_for(admin, rdata, rid, "rotation").stored
    ack = on(admin, ModelAction.ACTIVATE, tid, R)
    assert not ack.ok
    one_line(ack.detail, tid, "a translation model", "the rotation axis", "keeps running")
    ack = on(admin, ModelAction.ACTIVATE, rid, T)
    assert not ack.ok
    one_line(ack.detail, rid, "a rotation model", "the translation axis")
    assert runners[T].compensator.model_id == SHIPPED and runners[R].compensator.model_id == ""
    # a plant without a rotation section is no rotation model, from the CLI or over the link
    ref = default_plant()
    ack = upload_for(admin, ref.model_dump_json().encode(), plant_id(ref), "rotation")
    assert not ack.stored
    one_line(ack.detail, "no rotation section")
    ref_file = tmp_path / "ref.json"
    ref.dump(ref_file)
    with pytest.raises(ValueError, match="no rotation section"):
        _artefact(ref_file, "rotation")
    ack = upload_for(admin, rdata, rid, "sideways")
    assert not ack.stored and "sideways" in ack.detail
    # and the configuration's rotation plant must have one too
    bad = CompensationConfig(
        kind="none", rotation=RotationCompensationConfig(kind="model", plant_file=str(ref_file))
    )
    with pytest.raises(ValueError, match=r"ref\.json has no rotation section"):
        build_compensator(bad, R)


def test_the_axis_is_a_tail_field_a_translation_command_is_the_bytes_it_was() -> None:
    query = ModelCommand(action=ModelAction.QUERY)
    assert query.encode_payload() == b"\x00\x00\x00"  # action, empty model_id
    rotation = ModelCommand(action=ModelAction.ROLLBACK, axis=R)
    assert rotation.encode_payload() == b"\x02\x00\x00\x01"
    assert ModelCommand.decode_payload(rotation.encode_payload()) == rotation
    ack = ModelCommandAck(action=ModelAction.QUERY, ok=True, axis=R)
    assert ModelCommandAck.decode_payload(ack.encode_payload()).axis is R


def test_a_bad_rotation_model_at_start_up_leaves_the_translation_s(tmp_path: Path) -> None:
    store = tmp_path / "store"
    admin, _ = make_admin(store)
    data, rid = _artefact(BELT, "rotation")
    assert upload_for(admin, data, rid, "rotation").stored
    assert on(admin, ModelAction.ACTIVATE, rid).ok
    tdata, tid = variant(tmp_path, "kept")
    assert upload(admin, tdata, tid).stored and cmd(admin, ModelAction.ACTIVATE, tid).ok
    (store / "models" / f"{rid}.plant").write_bytes(data[:-5] + b"    }")  # damaged
    admin2, runners2 = make_admin(store)
    assert runners2[T].compensator.model_id == f"{tid}+fb"
    assert runners2[R].compensator.model_id == ""  # the configured identity
    one_line(admin2.store_error, rid, "corrupt")


def test_a_store_from_before_the_rotation_reads_as_translation_only(tmp_path: Path) -> None:
    store = ModelStore(tmp_path / "s")
    store.open()
    data, tid = variant(tmp_path, "old")
    store.add(data, tid, {"label": "old"})  # no axis recorded
    store.state_path.write_text(json.dumps({"active": tid, "history": [tid]}))
    assert store.axis_of(tid) == "translation"
    assert store.state("rotation") == {"active": "", "history": []}
    store.record_activation(tid, "rotation")  # (the admin refuses it; the store just records)
    state = json.loads(store.state_path.read_text())
    assert state["active"] == tid and state["rotation"] == {"active": tid, "history": [tid]}
    state["rotation"] = {"active": 3}
    store.state_path.write_text(json.dumps(state))
    with pytest.raises(Exception, match=r"corrupt .*of rotation"):
        store.state("rotation")


def _strokes(seed: int, runs_n: int, steps_n: int) -> list[Stroke]:
    """Twists of 2–30° at 20–200 °/s, reversing every fifth step (the belt's play taken up)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(runs_n):
        sign = np.where((np.arange(steps_n) // 5) % 2 == 0, 1.0, -1.0)
        out.append(
            Stroke(
                0.0,
                (sign * rng.uniform(2, 30, steps_n)).tolist(),
                (sign * rng.uniform(20, 200, steps_n)).tolist(),
                StepMode.VARYING,
            )
        )
    return out


def test_the_configured_rotation_plant_inversion_beats_identity_in_degrees() -> None:
    """The slave's own path (executor, SimDrive on the belt's rotation section): per-step max
    error of the rotation, identity against `[compensation.rotation] kind = "model"`."""
    plant = load_plant(BELT)
    strokes = _strokes(7, 6, 30)

    def config(feedback: bool) -> CompensationConfig:
        rot = RotationCompensationConfig(kind="model", plant_file=str(BELT), feedback=feedback)
        return CompensationConfig(kind="none", feedback=False, rotation=rot)

    def step_max_deg(make) -> float:
        traces = run_strokes(plant, make, strokes, seed=3, axis=R)
        return float(max(np.abs(t.step_error_mm).max() for t in traces))

    identity = step_max_deg(IdentityCompensator)
    inverted = step_max_deg(lambda: build_compensator(config(False), R))
    trimmed = step_max_deg(lambda: build_compensator(config(True), R))
    assert identity > 2.0  # the belt's play (1.5°) and ratio error are there to compensate
    assert inverted < 0.1 * identity and trimmed < 0.1 * identity, (identity, inverted, trimmed)


async def _rotate(master: ScriptedMaster, delta_deg: float, v_deg_s: float) -> StepAck:
    step = Step(
        axis=R,
        mode=StepMode.VARYING,
        delta_mu=delta_deg,
        target_mu=0.0,
        master_v_mu_s=v_deg_s,
        master_mu=0.0,
    )
    master.send_bytes(master.session.send_action(step))
    while True:
        msg = await master.receive((StepAck, HeartbeatAck), 30.0)
        if isinstance(msg, StepAck):
            assert msg.status is AckStatus.DONE, msg
            return msg


def _twists(port: int, steps: list[float], speeds: list[float]) -> tuple[float, str]:
    """One master session of rotation steps: the per-step max error (deg) and its model id."""

    async def main() -> tuple[float, str]:
        async with ScriptedMaster(Target("127.0.0.1", port)) as master:
            assert master.hello is not None
            errors = []
            for d, v in zip(steps, speeds, strict=True):
                ack = await _rotate(master, d, v)
                errors.append(abs(ack.slave_after_mu - ack.slave_before_mu - d))
            return max(errors), master.hello.model_id

    return asyncio.run(main())


def _model(sock: Path, *args: str) -> dict:
    proc = rcs("model", *args, "--socket", str(sock), "--json")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.mark.timeout(120)
def test_a_running_slave_swaps_the_rotation_model_and_rolls_it_back(tmp_path: Path) -> None:
    """A real slave process on the example belt: `rcs model upload/activate/rollback --axis
    rotation` over its admin socket between master sessions, the rotation's per-step error
    with each, the translation's model the same throughout."""
    sock = tmp_path / "slave.sock"
    sets = [
        "link.port=0",
        "link.plaintext=true",
        f'link.admin_socket="{sock}"',
        'drive.backend="sim"',
        f'drive.plant_file="{BELT}"',
        'force.backend="sim"',
        "time_scale=50",
        f'compensation.store_dir="{tmp_path / "store"}"',
    ]
    slave, port = start_slave(
        "slave", sets, tmp_path / "slave.jsonl", tmp_path / "port", env=ENV, cwd=ROOT
    )
    strokes = _strokes(11, 1, 20)[0]
    with stopping(slave):
        identity_deg, _ = _twists(port, list(strokes.steps_mm), list(strokes.v_mm_s))
        # the uncompensated belt is judged in degrees by the rotation's watch
        text = rcs("status", "--port", str(port)).stdout
        assert "WARNING      the rotation model does not fit this robot" in text, text
        assert "deg (limit 0.19 deg)" in text and "`rcs calibrate --axis rotation`" in text
        assert "WARNING      the model" not in text  # the translation has not moved
        up = _model(sock, "upload", str(BELT), "--axis", "rotation")
        assert up["stored"], up
        rid = _artefact(BELT, "rotation")[1]
        got = _model(sock, "activate", rid, "--axis", "rotation")
        assert got["ok"] and got["axis"] == "rotation" and got["active_model_id"] == rid
        plant_deg, hello_model = _twists(port, list(strokes.steps_mm), list(strokes.v_mm_s))
        assert hello_model == SHIPPED  # the HelloAck's (translation) model is unchanged
        status = json.loads(rcs("status", "--port", str(port), "--json").stdout)
        assert status["extra"]["compensation"]["rotation"]["active"] == rid
        assert status["extra"]["compensation"]["active"] == SHIPPED
        text = rcs("status", "--port", str(port)).stdout
        assert f"model        {SHIPPED}   rotation {rid}\n" in text, text
        back = _model(sock, "rollback", "--axis", "rotation")
        assert back["ok"] and back["active_model_id"] == ""
        listing = _model(sock, "list")
        assert listing["active_model_id"] == SHIPPED and listing["axis"] == "translation"
        assert listing["data"]["models"] == []
    # the activated model was told the session's last steps: it knows the play's side from
    # its first step on
    assert identity_deg > 1.5 and plant_deg < 0.1 * identity_deg, (identity_deg, plant_deg)
    print(f"rotation per-step max error: identity {identity_deg:.3f} deg, plant {plant_deg:.3f}")


def _loopback_step_max(tmp_path: Path, *sets: str) -> tuple[float, float]:
    """`rcs loopback --profile rotate-advance` on the example belt (the register-level AZD-KD
    simulator: 0.36° motor steps): the per-step max error of the rotation (deg) and of the
    translation (mm), every step a combined one."""
    tmp_path.mkdir()
    slave_sets = [a for s in sets for a in ("--slave-set", s)]
    rcs_loopback(tmp_path, "--profile", "rotate-advance", "--plant", str(BELT), *slave_sets)
    out = []
    for axis in ("rotation", "translation"):
        c = read_steplog(tmp_path / "steps.csv", axis=axis)
        assert len(c["cmd_mm"]) == 24 and c["combined"].all()
        out.append(float(np.abs(c["slave_after_mm"] - c["slave_before_mm"] - c["cmd_mm"]).max()))
    return out[0], out[1]


@pytest.mark.timeout(120)
def test_in_loopback_the_rotation_plant_compensator_beats_identity(tmp_path: Path) -> None:
    identity_deg, identity_mm = _loopback_step_max(tmp_path / "identity")
    plant_deg, plant_mm = _loopback_step_max(
        tmp_path / "plant",
        'compensation.rotation.kind="model"',
        f'compensation.rotation.plant_file="{BELT}"',
    )
    print(
        f"loopback rotate-advance, rotation per-step max: identity {identity_deg:.3f} deg, "
        f"plant {plant_deg:.3f} deg; translation {identity_mm:.4f} / {plant_mm:.4f} mm"
    )
    # the measurement's own floor is one 0.36° motor step (the belt's plant has no grid)
    assert identity_deg > 1.5 and plant_deg < 0.4 * identity_deg, (identity_deg, plant_deg)
    assert max(identity_mm, plant_mm) <= 0.032  # the translation as before
