"""The calibrate tool's two connections to a running slave, both on the sans-IO `ClientSession`:

* `AdminLink` — an admin-role connection for the model store's messages (`ModelCommand`,
  `ModelUpload`), on the slave's local admin socket or with an admin certificate; the slave
  refuses them while a master is in control.
* `ScriptedMaster` — a master connection that sends exactly the steps it is given (size,
  speed, mode), one at a time, with heartbeats so the slave's deadman stays fed, and returns
  each `StepAck`. It is the excitation's and the validation's operator.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import json
import math
import secrets
import ssl
import time
from dataclasses import dataclass
from typing import Any

from protocol import ClientSession
from protocol.errors import ProtocolError
from protocol.messages import (
    UPLOAD_CHUNK_BYTES,
    DriveAction,
    DriveCommand,
    DriveCommandAck,
    Error,
    Heartbeat,
    HeartbeatAck,
    HelloAck,
    Message,
    ModelAction,
    ModelCommand,
    ModelCommandAck,
    ModelUpload,
    ModelUploadAck,
    Role,
    Step,
    StepAck,
    StepMode,
    Stop,
)
from protocol.messages import Axis as _Axis

#: positioning: within this of its goal, a step that gets no nearer ends it (see `move_to`)
STUCK_MM = 0.5


class LinkError(RuntimeError):
    """The slave cannot be reached or refused us: one line for the user."""


@dataclass(frozen=True)
class Target:
    host: str
    port: int
    ssl_context: ssl.SSLContext | None = None
    server_hostname: str | None = None
    timeout_s: float = 10.0
    unix_path: str | None = None  # the slave's admin socket: the admin connection goes there


class _Conn:
    def __init__(self, target: Target, role: Role) -> None:
        self.target = target
        self.role = role
        self.session = ClientSession(secrets.randbits(32), role=role, software="rcs calibrate")
        self.hello: HelloAck | None = None
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._inbox: asyncio.Queue[Message | None] = asyncio.Queue()  # None: link closed
        self._pump: asyncio.Task | None = None
        self._closed_why = ""

    async def open(self) -> HelloAck:
        t = self.target
        unix = t.unix_path  # the admin socket allows any role (its permissions are the credential)
        where = unix or f"{t.host}:{t.port}"
        try:
            async with asyncio.timeout(t.timeout_s):
                if unix:
                    self._reader, self._writer = await asyncio.open_unix_connection(unix)
                else:
                    self._reader, self._writer = await asyncio.open_connection(
                        t.host,
                        t.port,
                        ssl=t.ssl_context,
                        server_hostname=t.server_hostname if t.ssl_context else None,
                    )
        except (OSError, TimeoutError) as exc:
            raise LinkError(f"cannot reach the slave at {where}: {exc}") from exc
        self._writer.write(self.session.connect())
        self._pump = asyncio.create_task(self._read_loop())
        msg = await self.receive(HelloAck)
        assert isinstance(msg, HelloAck)
        self.hello = msg
        return msg

    async def _read_loop(self) -> None:
        assert self._reader is not None
        try:
            while data := await self._reader.read(65536):
                for frame in self.session.receive_data(data):
                    await self._inbox.put(frame.message)
            self._closed_why = "the slave closed the connection"
        except (OSError, ProtocolError) as exc:
            self._closed_why = f"link error: {exc}"
        await self._inbox.put(None)

    async def receive(
        self, kind: type[Message] | tuple[type[Message], ...], timeout_s: float | None = None
    ) -> Message:
        deadline = time.monotonic() + (timeout_s or self.target.timeout_s)
        while True:
            try:
                async with asyncio.timeout(max(0.0, deadline - time.monotonic())):
                    msg = await self._inbox.get()
            except TimeoutError as exc:
                raise LinkError(
                    f"no answer from the slave within {timeout_s or self.target.timeout_s:.0f} s"
                ) from exc
            if msg is None:
                self._inbox.put_nowait(None)  # stays closed for the next caller
                raise LinkError(self._closed_why)
            if isinstance(msg, Error):
                raise LinkError(f"refused: {msg.reason.name} {msg.detail}".strip())
            if isinstance(msg, kind):
                return msg

    def send(self, data: bytes) -> None:
        if self._writer is None or self._writer.is_closing():
            raise LinkError(self._closed_why or "not connected")
        self._writer.write(data)

    async def close(self) -> None:
        if self._pump is not None:
            self._pump.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._pump
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(Exception):
                await self._writer.wait_closed()


class AdminLink(_Conn):
    def __init__(self, target: Target) -> None:
        if target.unix_path is None and target.ssl_context is None:
            raise LinkError(
                "this needs the admin role: give the slave's admin socket "
                "(--socket /run/rcs/slave.sock) or a [link.tls] admin certificate"
            )
        super().__init__(target, Role.ADMIN)

    async def __aenter__(self) -> AdminLink:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def command(self, action: ModelAction, model_id: str = "") -> ModelCommandAck:
        self.send(self.session.send(ModelCommand(action=action, model_id=model_id)))
        ack = await self.receive(ModelCommandAck)
        assert isinstance(ack, ModelCommandAck)
        return ack

    async def drive(
        self, axis: _Axis, action: DriveAction, position_mu: float = 0.0, timeout_s: float = 60.0
    ) -> DriveCommandAck:
        """Home or zero one axis through the slave (`rcs home`, `rcs zero`)."""
        self.send(
            self.session.send(DriveCommand(axis=axis, action=action, position_mu=position_mu))
        )
        ack = await self.receive(DriveCommandAck, timeout_s)
        assert isinstance(ack, DriveCommandAck)
        return ack

    async def upload(self, data: bytes, model_id: str, meta: dict[str, Any]) -> ModelUploadAck:
        """Send the artefact in chunks; returns the last ack (stored=True when it is in)."""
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
                    offset=off,
                    total_bytes=len(data),
                    model_id=model_id,
                    sha256=sha,
                    chunk_b64=chunk,
                )
            )
        ack: ModelUploadAck | None = None
        for msg in frames:
            self.send(self.session.send(msg))
            got = await self.receive(ModelUploadAck)
            assert isinstance(got, ModelUploadAck)
            ack = got
            if not ack.ok:
                return ack
        assert ack is not None
        return ack


class ScriptedMaster(_Conn):
    """A master that plays given steps. `position_mm` is the last measured slave position."""

    def __init__(self, target: Target, heartbeat_s: float = 0.1) -> None:
        super().__init__(target, Role.MASTER)
        self.heartbeat_s = heartbeat_s
        self.position_mm = math.nan
        self._beat: asyncio.Task | None = None

    async def __aenter__(self) -> ScriptedMaster:
        # the slave may not yet have seen our previous master connection close: a refusal as
        # BUSY right after one is retried for a moment
        for attempt in range(40):
            try:
                hello = await self.open()
                break
            except LinkError as exc:
                await self.close()
                if "BUSY" not in str(exc) or attempt == 39:
                    raise
                self.session = ClientSession(secrets.randbits(32), software="rcs calibrate")
                self._inbox = asyncio.Queue()
                await asyncio.sleep(0.05)
        self.position_mm = hello.translation_mm
        self._beat = asyncio.create_task(self._heartbeats())
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._beat is not None:
            self._beat.cancel()
        await self.close()

    async def _heartbeats(self) -> None:
        while True:
            with contextlib.suppress(LinkError, ProtocolError):
                self.send(self.session.send(Heartbeat(sent_ns=time.monotonic_ns())))
            await asyncio.sleep(self.heartbeat_s)

    async def step(
        self,
        delta_mm: float,
        v_mm_s: float,
        target_mm: float,
        mode: StepMode = StepMode.VARYING,
        timeout_s: float = 60.0,
    ) -> StepAck:
        step = Step(
            axis=_Axis.TRANSLATION,
            mode=mode,
            delta_mu=delta_mm,
            target_mu=target_mm,
            master_v_mu_s=v_mm_s,
            master_mu=target_mm,
        )
        self.send(self.session.send_action(step))
        while True:
            msg = await self.receive((StepAck, HeartbeatAck), timeout_s)
            if isinstance(msg, StepAck):
                self.position_mm = msg.slave_after_mu
                return msg

    async def stop(self, reason: str) -> None:
        with contextlib.suppress(LinkError, ProtocolError):
            self.send(self.session.send(Stop(reason=reason)))
            if self._writer is not None:
                await self._writer.drain()

    async def move_in(self, x_mm: float, moves_n: int, v_mm_s: float, max_step_mm: float) -> None:
        """Bring the carriage towards `x_mm` in exactly `moves_n` steps (not recorded), each the
        rest of the way over the moves left, from where it was measured. The count never depends
        on how well the robot follows: two twin robots with the same noise seed then see the
        same noise draws in the run after it (the validation's common random numbers)."""
        from protocol.messages import AckStatus

        for left in range(moves_n, 0, -1):
            err = x_mm - self.position_mm
            delta = max(-max_step_mm, min(max_step_mm, err / left))
            ack = await self.step(delta, math.copysign(v_mm_s, delta), self.position_mm + delta)
            if ack.status is not AckStatus.DONE:
                raise LinkError(f"positioning step refused: {ack.reason.name} {ack.detail}")

    async def move_to(
        self,
        x_mm: float,
        v_mm_s: float,
        max_step_mm: float,
        tol_mm: float = 0.01,
        tries_n: int = 60,
    ) -> None:
        """Bring the carriage to `x_mm` (not recorded): steps towards it until within `tol_mm`.
        Each step's target is where it is meant to end, so the slave's trim adds nothing. On a
        robot whose short steps do not move (stiction, friction deep in the stroke) it stops
        where a step within `STUCK_MM` of the goal no longer gets nearer: the run then starts
        from there (a run's figures are relative to where it starts)."""
        from protocol.messages import AckStatus

        for _ in range(tries_n):
            err = x_mm - self.position_mm
            if abs(err) <= tol_mm:
                return
            delta = max(-max_step_mm, min(max_step_mm, err))
            ack = await self.step(delta, math.copysign(v_mm_s, delta), self.position_mm + delta)
            if ack.status is not AckStatus.DONE:
                raise LinkError(f"positioning step refused: {ack.reason.name} {ack.detail}")
            if abs(err) <= STUCK_MM and abs(x_mm - self.position_mm) >= abs(err) - tol_mm / 4:
                return
        raise LinkError(
            f"could not bring the carriage to {x_mm:.3f} mm "
            f"(at {self.position_mm:.3f} mm after {tries_n} steps)"
        )
