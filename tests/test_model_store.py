"""The slave's model store and activation: content-addressed uploads over the link's messages,
activation and rollback without a restart, persistence across a restart, and a store that is
corrupt, full or unwritable — the active model keeps running and the reason is one line."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import onnx
import pytest

from firmware_shims.clamp.sim import SimClamp
from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive.sim import SimDrive
from firmware_shims.world.plant import default_plant
from protocol.messages import Axis, ModelAction, ModelCommand, ModelCommandAck, ModelUploadAck
from slave_daemon.compensation import CompensationConfig, IdentityCompensator, build_compensator
from slave_daemon.compensation.admin import ModelAdmin
from slave_daemon.compensation.onnx import DEFAULT_MODEL, OnnxModel
from slave_daemon.compensation.store import ModelStore, StoreError
from slave_daemon.compensation.watch import WatchedCompensator
from slave_daemon.executor import AxisLimits, AxisRunner, StepExecutor
from slave_daemon.server import SlaveServer
from tools.client import AdminLink, ClientError, ScriptedMaster, Target
from tools.client.admin import upload_frames
from tools.training.export import sign

SHIPPED_ID = OnnxModel(DEFAULT_MODEL).model_id


def variant(tmp_path: Path, label: str) -> tuple[bytes, str]:
    """A valid artefact other than the shipped one: the same graph, other training metadata
    (so another content id)."""
    proto = onnx.load(str(DEFAULT_MODEL))
    meta = {p.key: p.value for p in proto.metadata_props}
    training = json.loads(meta["training"])
    training["label"] = label
    meta["training"] = json.dumps(training, sort_keys=True)
    data, model_id = sign(proto, meta, "gru")
    return data, model_id


def make_admin(store_dir: Path | str | None, **kw) -> tuple[ModelAdmin, AxisRunner]:
    config = CompensationConfig(store_dir=str(store_dir) if store_dir else None, **kw)
    drive = SimDrive(Axis.TRANSLATION, default_plant(), clock=ScaledClock(1e6), start_mu=15.0)
    runner = AxisRunner(drive, AxisLimits(15.0, 135.0, 10.0, 0.5, 50.0), build_compensator(config))
    return ModelAdmin(config, runner), runner


def upload(admin: ModelAdmin, data: bytes, model_id: str) -> ModelUploadAck:
    """Through the same frames as `rcs model upload` (`upload_frames`)."""
    header, *chunks = upload_frames(data, model_id, {"label": "test"})
    ack = admin.upload(header)
    for i, frame in enumerate(chunks):
        ack = admin.upload(frame)
        if i < len(chunks) - 1:  # the last one checks the whole file
            assert ack.ok and not ack.stored, ack.detail
    return ack


def cmd(admin: ModelAdmin, action: ModelAction, model_id: str = "") -> ModelCommandAck:
    return admin.command(ModelCommand(action=action, model_id=model_id))


def one_line(text: str, *names: str) -> None:
    assert text and "\n" not in text and "Traceback" not in text
    for n in names:
        assert n in text, text


def test_upload_activate_rollback_and_restart(tmp_path: Path) -> None:
    store = tmp_path / "store"
    admin, runner = make_admin(store)
    assert runner.compensator.model_id == f"{SHIPPED_ID}+fb"
    assert isinstance(runner.compensator, WatchedCompensator)
    data, new_id = variant(tmp_path, "b")
    ack = upload(admin, data, new_id)
    assert ack.stored and ack.received_bytes == len(data)
    assert (store / "models" / f"{new_id}.onnx").read_bytes() == data  # named by content
    meta = json.loads(cmd(admin, ModelAction.SHOW, new_id).detail_json)
    assert meta["model_id"] == new_id and meta["label"] == "test" and "training" in meta
    # stored is not active
    assert runner.compensator.model_id == f"{SHIPPED_ID}+fb"
    ack = cmd(admin, ModelAction.ACTIVATE, new_id)
    assert ack.ok and ack.active_model_id == f"{new_id}+fb"
    assert runner.compensator.model_id == f"{new_id}+fb"  # swapped in the running runner
    assert ack.previous_model_id == "configured"
    # a restart keeps the activated model
    admin2, runner2 = make_admin(store)
    assert runner2.compensator.model_id == f"{new_id}+fb"
    ack = cmd(admin2, ModelAction.ROLLBACK)
    assert ack.ok and runner2.compensator.model_id == f"{SHIPPED_ID}+fb"
    ack = cmd(admin2, ModelAction.ROLLBACK)
    assert not ack.ok
    one_line(ack.detail, "nothing to roll back", "keeps running")
    listing = json.loads(cmd(admin2, ModelAction.QUERY).detail_json)
    assert [m["id"] for m in listing["models"]] == [new_id]


def test_upload_refuses_a_damaged_or_mislabelled_file(tmp_path: Path) -> None:
    admin, runner = make_admin(tmp_path / "store")
    data, new_id = variant(tmp_path, "c")
    bad = bytearray(data)
    bad[len(bad) // 2] ^= 0xFF
    ack = upload(admin, bytes(bad), new_id)
    assert not ack.stored
    one_line(ack.detail)
    ack = upload(admin, DEFAULT_MODEL.read_bytes(), new_id)  # right file, wrong name
    assert not ack.stored and "model id" in ack.detail
    assert runner.compensator.model_id == f"{SHIPPED_ID}+fb"
    assert not (tmp_path / "store" / "models" / f"{new_id}.onnx").exists()


def test_a_plant_file_is_stored_activated_and_inverted_like_a_learned_model(
    tmp_path: Path,
) -> None:
    """`rcs calibrate`'s physics candidate: the extended plant, named by its content, runs as
    kind "model" (the inversion of the plant) with the configured feedback; a mislabelled or
    invalid plant file is refused and the running model stays."""
    from slave_daemon.compensation.compensators import PhysicsPredictor
    from slave_daemon.compensation.plant_model import plant_id

    store = tmp_path / "store"
    admin, runner = make_admin(store)
    plant = default_plant().model_copy(update={"description": "extended by a test"})
    data, pid = plant.model_dump_json().encode(), plant_id(plant)
    assert pid.startswith("plant-")
    ack = upload(admin, data[:-2] + b"!}", pid)  # not JSON: refused in one line
    assert not ack.stored
    one_line(ack.detail, "not a plant file")
    other = plant.model_copy(update={"sigma_mm": 0.02})
    ack = upload(admin, other.model_dump_json().encode(), pid)  # a valid plant, another id
    assert not ack.stored and "plant id" in ack.detail
    assert runner.compensator.model_id == f"{SHIPPED_ID}+fb"
    ack = upload(admin, data, pid)
    assert ack.stored, ack.detail
    assert (store / "models" / f"{pid}.plant").read_bytes() == data
    ack = cmd(admin, ModelAction.ACTIVATE, pid)
    assert ack.ok and ack.active_model_id == f"{pid}+fb", ack.detail
    inner = runner.compensator.inner
    assert isinstance(inner.predictor, PhysicsPredictor) and inner.rule == "inverse"
    admin2, runner2 = make_admin(store)  # a restart keeps it
    assert runner2.compensator.model_id == f"{pid}+fb"
    assert cmd(admin2, ModelAction.ROLLBACK).ok
    assert runner2.compensator.model_id == f"{SHIPPED_ID}+fb"


def test_corrupt_model_file_keeps_the_active_model(tmp_path: Path) -> None:
    store = tmp_path / "store"
    admin, runner = make_admin(store)
    data, new_id = variant(tmp_path, "d")
    upload(admin, data, new_id)
    path = store / "models" / f"{new_id}.onnx"
    path.write_bytes(data[:-10] + b"0123456789")  # damaged on the SD card
    ack = cmd(admin, ModelAction.ACTIVATE, new_id)
    assert not ack.ok
    one_line(ack.detail, str(store), "corrupt", "keeps running")
    assert runner.compensator.model_id == f"{SHIPPED_ID}+fb"


def test_corrupt_state_at_start_runs_the_configured_model(tmp_path: Path, capsys) -> None:
    store = tmp_path / "store"
    (store / "models").mkdir(parents=True)
    (store / "state.json").write_text("{not json")
    admin, runner = make_admin(store)
    assert runner.compensator.model_id == f"{SHIPPED_ID}+fb"
    one_line(admin.store_error, str(store), "state.json is corrupt")
    assert admin.status()["store_error"] == admin.store_error
    ack = cmd(admin, ModelAction.ACTIVATE, SHIPPED_ID)
    assert not ack.ok
    one_line(ack.detail, "corrupt", "keeps running")
    # repaired: the store is usable again without a restart
    (store / "state.json").write_text('{"active": "", "history": []}')
    data, new_id = variant(tmp_path, "e")
    assert upload(admin, data, new_id).stored
    assert cmd(admin, ModelAction.ACTIVATE, new_id).ok


def test_full_store_refuses_the_upload_and_keeps_the_model(tmp_path: Path) -> None:
    admin, runner = make_admin(tmp_path / "store", store_max_mb=0.02)  # ~20 KB: one model
    a, a_id = variant(tmp_path, "f")
    b, b_id = variant(tmp_path, "g")
    assert upload(admin, a, a_id).stored
    assert cmd(admin, ModelAction.ACTIVATE, a_id).ok
    import base64
    import hashlib

    from protocol.messages import UPLOAD_CHUNK_BYTES, ModelUpload

    sha = hashlib.sha256(b).hexdigest()
    admin.upload(ModelUpload(offset=0, total_bytes=len(b), model_id=b_id, sha256=sha, chunk_b64=""))
    last = None
    for off in range(0, len(b), UPLOAD_CHUNK_BYTES):
        last = admin.upload(
            ModelUpload(
                offset=off,
                total_bytes=len(b),
                model_id=b_id,
                sha256=sha,
                chunk_b64=base64.b64encode(b[off : off + UPLOAD_CHUNK_BYTES]).decode(),
            )
        )
    assert last is not None and not last.ok and not last.stored
    one_line(last.detail, "full")
    assert runner.compensator.model_id == f"{a_id}+fb"
    assert not cmd(admin, ModelAction.ACTIVATE, b_id).ok


def test_unwritable_store_keeps_the_model_and_says_so(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    admin, runner = make_admin(blocker / "store")  # cannot be created (root or not)
    assert runner.compensator.model_id == f"{SHIPPED_ID}+fb"
    one_line(admin.store_error, str(blocker / "store"), "cannot create")
    data, new_id = variant(tmp_path, "h")
    import hashlib

    from protocol.messages import ModelUpload

    ack = admin.upload(
        ModelUpload(
            offset=0,
            total_bytes=len(data),
            model_id=new_id,
            sha256=hashlib.sha256(data).hexdigest(),
            chunk_b64="",
        )
    )
    assert not ack.ok
    one_line(ack.detail, "cannot create")
    q = cmd(admin, ModelAction.QUERY)
    assert q.ok and q.active_model_id == f"{SHIPPED_ID}+fb"


def test_store_writes_are_atomic_and_named_by_content(tmp_path: Path) -> None:
    store = ModelStore(tmp_path / "s")
    store.open()
    data, model_id = variant(tmp_path, "i")
    store.add(data, model_id, {"label": "x"})
    store.add(data, model_id, {"label": "x"})  # the same content: stored once
    files = sorted(p.name for p in (tmp_path / "s" / "models").iterdir())
    assert files == [f"{model_id}.json", f"{model_id}.onnx"]  # no temporary files left
    with pytest.raises(StoreError, match="not a model id"):
        store.path("../../etc/passwd")


def test_admin_refused_while_a_master_is_in_control(tmp_path: Path) -> None:
    """Over real sockets: an admin's ModelCommand is refused while a master is connected,
    answered once it has gone; COMPENSATION_OFF holds for the next master session only."""

    async def main() -> None:
        admin, runner = make_admin(tmp_path / "store")
        rot = SimDrive(Axis.ROTATION, default_plant(), clock=ScaledClock(50.0))
        executor = StepExecutor(
            {
                Axis.TRANSLATION: runner,
                Axis.ROTATION: AxisRunner(
                    rot, AxisLimits(-360, 360, 90, 1, 360), IdentityCompensator()
                ),
            },
            SimClamp(ScaledClock(50.0)),
        )
        await executor.start()
        sock = tmp_path / "slave.sock"  # the admin role's way in
        server = SlaveServer(executor, port=0, models=admin, admin_socket=str(sock))
        port = await server.start()
        target = Target("127.0.0.1", port, unix_path=str(sock))
        try:
            async with ScriptedMaster(target) as master:
                assert master.hello is not None
                assert master.hello.model_id == f"{SHIPPED_ID}+fb"
                async with AdminLink(target) as link:
                    ack = await link.command(ModelAction.ACTIVATE, SHIPPED_ID)
                    assert not ack.ok and "a master is in control" in ack.detail
                    assert (await link.command(ModelAction.QUERY)).ok  # reading is allowed
            await asyncio.sleep(0.2)  # the server sees the master go
            async with AdminLink(target) as link:
                assert (await link.command(ModelAction.COMPENSATION_OFF)).ok
            async with ScriptedMaster(target) as master:
                assert master.hello is not None and master.hello.model_id.startswith("off")
                ack = await master.step(5.0, 10.0, master.position_mm + 5.0)
                assert ack.sent_delta_mu == 5.0  # uncompensated
            await asyncio.sleep(0.2)
            async with ScriptedMaster(target) as master:  # only that session
                assert master.hello is not None
                assert master.hello.model_id == f"{SHIPPED_ID}+fb"
                ack = await master.step(5.0, 10.0, master.position_mm + 5.0)
                assert ack.sent_delta_mu != 5.0
            with pytest.raises(ClientError, match="cannot reach"):
                async with AdminLink(
                    Target("127.0.0.1", 1, timeout_s=1.0, unix_path=str(tmp_path / "absent.sock"))
                ):
                    pass
        finally:
            await server.close()

    asyncio.run(main())
