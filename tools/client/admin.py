"""An admin-role connection to the slave: the model store's messages (`ModelCommand`,
`ModelUpload`) and the drive's reference (`DriveCommand`: home, zero), on the slave's local
admin socket or with an admin certificate; the slave refuses them while a master is in
control."""

from __future__ import annotations

import base64
import hashlib
import json
from typing import Any

from protocol import messages as m
from tools.client.connection import Connection, Target


class AdminLink(Connection):
    def __init__(self, target: Target) -> None:
        target.require_admin()
        super().__init__(target, m.Role.ADMIN)

    async def __aenter__(self) -> AdminLink:
        await self.open()
        return self

    async def command(
        self, action: m.ModelAction, model_id: str = "", axis: m.Axis = m.Axis.TRANSLATION
    ) -> m.ModelCommandAck:
        """A model-store command on `axis`'s compensator (each axis has its own)."""
        msg = m.ModelCommand(action=action, model_id=model_id, axis=axis)
        ack = await self.request(msg, m.ModelCommandAck)
        assert isinstance(ack, m.ModelCommandAck)
        return ack

    async def drive(
        self, axis: m.Axis, action: m.DriveAction, position_mu: float = 0.0, timeout_s: float = 60.0
    ) -> m.DriveCommandAck:
        """Home or zero one axis through the slave (`rcs home`, `rcs zero`)."""
        command = m.DriveCommand(axis=axis, action=action, position_mu=position_mu)
        ack = await self.request(command, m.DriveCommandAck, timeout_s)
        assert isinstance(ack, m.DriveCommandAck)
        return ack

    async def upload(self, data: bytes, model_id: str, meta: dict[str, Any]) -> m.ModelUploadAck:
        """Send the artefact in chunks; returns the last ack (stored=True when it is in)."""
        ack: m.ModelUploadAck | None = None
        for msg in upload_frames(data, model_id, meta):
            got = await self.request(msg, m.ModelUploadAck)
            assert isinstance(got, m.ModelUploadAck)
            ack = got
            if not ack.ok:
                return ack
        assert ack is not None
        return ack


def upload_frames(data: bytes, model_id: str, meta: dict[str, Any]) -> list[m.ModelUpload]:
    """An artefact as the store takes it: a header (size, hash, metadata), then its chunks."""
    sha = hashlib.sha256(data).hexdigest()
    frames = [
        m.ModelUpload(
            offset=0,
            total_bytes=len(data),
            model_id=model_id,
            sha256=sha,
            chunk_b64="",
            meta_json=json.dumps(meta, separators=(",", ":"), default=str)[:1400],
        )
    ]
    for off in range(0, len(data), m.UPLOAD_CHUNK_BYTES):
        chunk = base64.b64encode(data[off : off + m.UPLOAD_CHUNK_BYTES]).decode()
        frames.append(
            m.ModelUpload(
                offset=off, total_bytes=len(data), model_id=model_id, sha256=sha, chunk_b64=chunk
            )
        )
    return frames
