"""`rcs model list | show ID | activate ID | rollback | upload FILE [--axis rotation]`: the
slave's model store, over the link (an admin connection: the slave's local admin socket or an
admin certificate; refused while a master is in control). Models are named by their content id;
`activate` and `rollback` swap the axis's compensator without a restart. Each axis has its own
active model and history (`--axis`, default translation); a model is uploaded for one axis and
refused on the other.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path

from protocol.messages import Axis, ModelAction, ModelCommand, ModelCommandAck, ModelUploadAck
from tools.client import AdminLink, ClientError, add_target_options, args_target
from tools.commands import add_json_options, emit_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "model", help="list, show, upload, activate or roll back slave models", description=__doc__
    )
    msub = p.add_subparsers(dest="model_command", metavar="ACTION", required=True)
    for name, helptext in (
        ("list", "the active model and the stored ones"),
        ("show", "one stored model's metadata"),
        ("activate", "make a stored model active (no restart)"),
        ("rollback", "go back to the model active before the last one"),
        ("upload", "store an artefact made by rcs train (not activated)"),
    ):
        q = msub.add_parser(name, help=helptext)
        add_target_options(q)
        add_json_options(q, "the slave's answer")
        if name != "show":
            q.add_argument(
                "--axis",
                choices=("translation", "rotation"),
                default="translation",
                help="the axis whose compensator (default translation); upload: the axis the "
                "model is for (a plant file's rotation section for rotation)",
            )
        if name in ("show", "activate"):
            q.add_argument("model_id", metavar="ID", help="the model's content id (rcs model list)")
        if name == "upload":
            q.add_argument(
                "file",
                metavar="MODEL",
                help="an artefact made by rcs train (.onnx) or a plant file (.plant or .json, "
                "e.g. rcs analyze's extended plant: the slave inverts it, kind model; with "
                "--axis rotation its rotation section)",
            )
        q.set_defaults(func=run)


def _artefact(path: Path, axis: str = "translation") -> tuple[bytes, str]:
    """The bytes the store keeps and their content id; a bad file is refused here, before it
    is sent. A plant file is sent in its canonical form, which its id is the hash of; for the
    rotation, its rotation section beside an ideal translation (`rotation_plant`)."""
    if path.suffix in (".plant", ".json"):
        from firmware_shims.world.plant import load_plant
        from slave_daemon.compensation import rotation_plant
        from slave_daemon.compensation.plant_model import plant_id

        plant = load_plant(path)
        if axis == "rotation":
            plant = rotation_plant(plant, path)
        return plant.model_dump_json().encode(), plant_id(plant)
    from slave_daemon.compensation.onnx import OnnxModel

    model = OnnxModel(path)
    return path.read_bytes(), model.model_id


async def _call(args: argparse.Namespace) -> ModelCommandAck | ModelUploadAck:
    cmd = args.model_command
    axis = getattr(args, "axis", "translation")
    if cmd == "upload":
        data, model_id = _artefact(Path(args.file), axis)  # refused before any connection
    async with AdminLink(args_target(args)) as admin:
        if cmd == "upload":
            meta = {"label": f"rcs model upload {Path(args.file).name}", "axis": axis}
            return await admin.upload(data, model_id, meta)
        action = {
            "list": ModelAction.QUERY,
            "show": ModelAction.SHOW,
            "activate": ModelAction.ACTIVATE,
            "rollback": ModelAction.ROLLBACK,
        }[cmd]
        msg = ModelCommand(
            action=action, model_id=getattr(args, "model_id", ""), axis=Axis[axis.upper()]
        )
        ack = await admin.request(msg, ModelCommandAck)
        assert isinstance(ack, ModelCommandAck)
        return ack


def run(args: argparse.Namespace) -> int:
    try:
        ack = asyncio.run(_call(args))
    except (ClientError, ValueError, OSError) as exc:
        print(f"rcs model: {exc}", file=sys.stderr)
        return 1
    data = ack.model_dump(mode="json")
    if isinstance(ack, ModelCommandAck):
        data["axis"] = ack.axis.name.lower()
    if "detail_json" in data:
        data["detail"] = data["detail"]
        data["data"] = json.loads(data.pop("detail_json") or "{}")
    if emit_json(args, data, f"rcs model {args.model_command}"):
        return 0 if ack.ok else 1
    if not ack.ok:
        print(f"rcs model {args.model_command}: {ack.detail}", file=sys.stderr)
        return 1
    if args.model_command == "upload":
        print(ack.detail)
        return 0
    if args.model_command == "list":
        assert isinstance(ack, ModelCommandAck)
        listing = data["data"]
        print(
            f"active    {ack.active_model_id or '(none)'}  ({ack.axis.name.lower()}, from "
            f"{listing.get('source')}; rollback goes to {ack.previous_model_id})"
        )
        if not ack.compensation_on:
            print("compensation off for the next master session (calibration)")
        if listing.get("store_error") or ack.detail:
            print(f"store     {listing.get('store_error') or ack.detail}")
        for m in listing.get("models", []):
            print(
                f"  {m.get('id')}  stored {m.get('stored_at')}  {m.get('label', '')}"
                f"{'  CORRUPT' if m.get('corrupt') else ''}"
            )
        return 0
    if args.model_command == "show":
        print(json.dumps(data["data"], indent=2))
        return 0
    print(ack.detail)
    return 0
