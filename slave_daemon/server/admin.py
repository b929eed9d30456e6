"""The admin's requests (the session table admits them from the admin role only): `Reset`
(`rcs reset`), `DriveCommand` (home or zero a drive) and the model store's `ModelCommand` /
`ModelUpload` (`rcs model`, `rcs calibrate`). Never while a master is in control or an action
runs; the server says why not (`Refusal`), this desk answers in each request's own ack type."""

from __future__ import annotations

import math
from collections.abc import Callable

import structlog

from firmware_shims.drive import DriveFault
from protocol.messages import (
    Axis,
    DriveAction,
    DriveCommand,
    DriveCommandAck,
    ModelAction,
    ModelCommand,
    ModelCommandAck,
    ModelUpload,
    ModelUploadAck,
    Reset,
    ResetAck,
)
from protocol.session import StepLedger
from slave_daemon.compensation.admin import ModelAdmin
from slave_daemon.executor import ReferenceRefused, StepExecutor

AdminRequest = Reset | ModelCommand | ModelUpload | DriveCommand
AdminAck = ResetAck | ModelCommandAck | ModelUploadAck | DriveCommandAck
#: why the admin may not act now ("" if it may); `sessions`: a master session that may still
#: resume counts too (for moving or re-referencing a drive)
Refusal = Callable[[bool], str]


class AdminDesk:
    """Answers the admin's requests against the executor and the model store."""

    def __init__(
        self,
        executor: StepExecutor,
        ledger: StepLedger,
        models: ModelAdmin | None,
        refusal: Refusal,
    ) -> None:
        self.executor = executor
        self.ledger = ledger
        self.models = models  # the model store and activation (rcs model, rcs calibrate)
        self.refusal = refusal

    async def answer(
        self, msg: AdminRequest, log: structlog.typing.FilteringBoundLogger
    ) -> AdminAck:
        if isinstance(msg, Reset):
            return await self._on_reset()
        if isinstance(msg, DriveCommand):
            return await self._on_drive_command(msg, log)
        return self._on_model(msg, log)

    async def _on_reset(self) -> ResetAck:
        if self.ledger.running is not None:
            return ResetAck(ok=False, detail="an action is running")
        ok, detail = await self.executor.reset()
        return ResetAck(ok=ok, detail=detail)

    async def _on_drive_command(
        self, msg: DriveCommand, log: structlog.typing.FilteringBoundLogger
    ) -> DriveCommandAck:
        """Home or zero a drive; never while a master is in control, a master session may
        resume or an action runs (the master's frame would jump under it)."""
        refuse = self.refusal(True)
        if refuse:
            return DriveCommandAck(action=msg.action, ok=False, detail=refuse)
        past = msg.action is DriveAction.HOME_PAST_LIMITS
        home = msg.action is DriveAction.HOME or past
        try:
            before, after = await self.executor.drive_reference(
                msg.axis, home, msg.position_mu, past_limits=past
            )
        except (DriveFault, NotImplementedError, ReferenceRefused) as exc:
            log.warning("drive_command_failed", action=msg.action.name, error=str(exc))
            return DriveCommandAck(action=msg.action, ok=False, detail=str(exc)[:500])
        log.info(
            "drive_command",
            action=msg.action.name,
            axis=msg.axis.name,
            before_mu=before,
            after_mu=after,
        )
        return DriveCommandAck(
            action=msg.action, ok=True, before_mu=_finite(before), after_mu=_finite(after)
        )

    def _on_model(
        self, msg: ModelCommand | ModelUpload, log: structlog.typing.FilteringBoundLogger
    ) -> ModelCommandAck | ModelUploadAck:
        """Model store requests: never while a master is in control, and never while an
        action runs (the compensator is swapped between steps); a query always."""
        busy = self.refusal(False)
        if not busy and self.models is None:
            busy = "refused: this slave has no model administration"
        if isinstance(msg, ModelCommand):
            if busy and not (msg.action is ModelAction.QUERY and self.models is not None):
                return self._refused_command(msg, busy)
            assert self.models is not None
            ack = self.models.command(msg)
            log.info(
                "model_command",
                action=msg.action.name,
                model_id=msg.model_id,
                ok=ack.ok,
                active=ack.active_model_id,
                detail=ack.detail,
            )
            return ack
        if busy:
            return ModelUploadAck(ok=False, detail=busy)
        assert self.models is not None
        return self.models.upload(msg)

    def refused(self, msg: AdminRequest, detail: str) -> AdminAck:
        """The refusal of an admin request, in its own ack type."""
        if isinstance(msg, Reset):
            return ResetAck(ok=False, detail=detail)
        if isinstance(msg, ModelCommand):
            return self._refused_command(msg, detail)
        if isinstance(msg, ModelUpload):
            return ModelUploadAck(ok=False, detail=detail)
        return DriveCommandAck(action=msg.action, ok=False, detail=detail)

    def _refused_command(self, msg: ModelCommand, detail: str) -> ModelCommandAck:
        return ModelCommandAck(
            action=msg.action,
            ok=False,
            detail=detail,
            active_model_id=self.executor.axes[Axis.TRANSLATION].compensator.model_id[:500],
        )


def _finite(x: float) -> float:
    return x if math.isfinite(x) else 0.0
