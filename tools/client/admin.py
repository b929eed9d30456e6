"""An admin-role connection to the slave: the model store's messages (`ModelCommand`,
`ModelUpload`) and the drive's reference (`DriveCommand`: home, zero), on the slave's local
admin socket or with an admin certificate; the slave refuses them while a master is in
control."""

from __future__ import annotations

import base64
import hashlib
import json
from typing import Any

from protocol.messages import (
    UPLOAD_CHUNK_BYTES,
    Axis,
    DriveAction,
    DriveCommand,
    DriveCommandAck,
    ModelAction,
    ModelCommand,
    ModelCommandAck,
    ModelUpload,
    ModelUploadAck,
    Role,
)
from tools.client.connection import Connection, Target


class AdminLink(Connection):
    def __init__(self, target: Target) -> None:
        target.require_admin()
        super().__init__(target, Role.ADMIN)

    async def __aenter__(self) -> AdminLink:
        await self.open()
        return self

    async def command(
        self, action: ModelAction, model_id: str = "", axis: Axis = Axis.TRANSLATION
    ) -> ModelCommandAck:
        """A model-store command on `axis`'s compensator (each axis has its own)."""
        msg = ModelCommand(action=action, model_id=model_id, axis=axis)
        ack = await self.request(msg, ModelCommandAck)
        assert isinstance(ack, ModelCommandAck)
        return ack

    async def drive(
        self, axis: Axis, action: DriveAction, position_mu: float = 0.0, timeout_s: float = 60.0
    ) -> DriveCommandAck:
        """Home or zero one axis through the slave (`rcs home`, `rcs zero`)."""
        command = DriveCommand(axis=axis, action=action, position_mu=position_mu)
        ack = await self.request(command, DriveCommandAck, timeout_s)
        assert isinstance(ack, DriveCommandAck)
        return ack

    async def upload(self, data: bytes, model_id: str, meta: dict[str, Any]) -> ModelUploadAck:
        """Send the artefact in chunks; returns the last ack (stored=True when it is in)."""
        ack: ModelUploadAck | None = None
        for msg in upload_frames(data, model_id, meta):
            got = await self.request(msg, ModelUploadAck)
            assert isinstance(got, ModelUploadAck)
            ack = got
            if not ack.ok:
                return ack
        assert ack is not None
        return ack


def upload_frames(data: bytes, model_id: str, meta: dict[str, Any]) -> list[ModelUpload]:
    """An artefact as the store takes it: a header (size, hash, metadata), then its chunks."""
    sha = hashlib.sha256(data).hexdigest()
    frames = [
        ModelUpload(
            offset=0,
            total_bytes=len(data),
            model_id=model_id,
            sha256=sha,
            chunk_b64="",
            meta_json=json.dumps(meta, separators=(",", ":"), default=str)[:1400],
        )
    ]
    for off in range(0, len(data), UPLOAD_CHUNK_BYTES):
        chunk = base64.b64encode(data[off : off + UPLOAD_CHUNK_BYTES]).decode()
        frames.append(
            ModelUpload(
                offset=off, total_bytes=len(data), model_id=model_id, sha256=sha, chunk_b64=chunk
            )
        )
    return frames
