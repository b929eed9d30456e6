"""The slave's side of `rcs model` and `rcs calibrate`: uploads into the model store, activation
and rollback of each axis's compensator without a restart, and the calibration excitation's
"compensation off for the next master session" (both axes).

Each axis has its own slot: its configured compensator, its active stored model and history
(store.py keeps them per axis), its compensation watch. A model records the axis it was made
for (the upload's `axis` metadata, translation by default) and is checked on that axis's
validation set; activating it on the other axis is refused in one line naming both.

Activation builds the new compensator completely (the ONNX file is loaded and checked) before
the running one is replaced, between steps; anything that fails leaves the running model in
place and answers with one line. A store that is corrupt, full or unwritable is reported the
same way (and logged once at start-up): the slave runs on with what it has.

Why upload over the link rather than a path on the slave: `rcs calibrate` runs on a laptop or
the master Pi, not on the bedside Pi, and the link is already authenticated (mutual TLS off
loopback); a chunked upload needs no second channel (scp, shared disk) and no second set of
credentials. A 20 KB GRU is 18 frames.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import tempfile
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from protocol.messages import (
    UPLOAD_CHUNK_BYTES,
    Axis,
    ModelAction,
    ModelCommand,
    ModelCommandAck,
    ModelUpload,
    ModelUploadAck,
)
from slave_daemon.compensation import (
    CompensationConfig,
    Compensator,
    IdentityCompensator,
    build_compensator,
    build_with_model,
    build_with_plant,
)
from slave_daemon.compensation.store import AXES, TRANSLATION, ModelStore, StoreError, is_plant_id
from slave_daemon.compensation.watch import RECENT_N, Executed, WatchedCompensator, replay

log = structlog.get_logger("slave.models")

DETAIL_JSON_MAX = 1400
#: COMPENSATION_OFF lapses if no master session starts within this time
OFF_PENDING_S = 30.0
OFF_MODEL_ID = "off (calibration)"


class OffCompensator(IdentityCompensator):
    """The calibration excitation: the drive is sent exactly the command."""

    model_id = OFF_MODEL_ID


def fit_json(value: Any, limit: int = DETAIL_JSON_MAX) -> str:
    """Compact JSON within `limit` characters: long lists are cut, the cut is said."""
    text = json.dumps(value, separators=(",", ":"), default=str)
    if len(text) <= limit:
        return text
    if isinstance(value, list):
        for n in range(len(value) - 1, -1, -1):
            text = json.dumps(
                {"items": value[-n:] if n else [], "omitted_n": len(value) - n},
                separators=(",", ":"),
                default=str,
            )
            if len(text) <= limit:
                return text
    if isinstance(value, dict):
        small = {k: v for k, v in value.items() if len(json.dumps(v, default=str)) < limit // 4}
        small["omitted"] = sorted(set(value) - set(small))
        text = json.dumps(small, separators=(",", ":"), default=str)
        if len(text) <= limit:
            return text
    return json.dumps({"omitted": "too long for one frame"})


@dataclass(frozen=True, slots=True)
class ValidationSet:
    """The fixed inputs every model of an axis is run on before it may move anything:
    commanded steps of both signs from a fresh history, at a slow, a typical and a fast master
    speed (machine units); `large_mu` is where "a large step" starts (the stall and doubling
    checks)."""

    steps_mu: tuple[float, ...]
    speeds_mu_s: tuple[float, ...]
    at_position_mu: float
    large_mu: float


VALIDATION_SETS = {
    Axis.TRANSLATION: ValidationSet(
        (-5.0, -2.0, -1.0, -0.5, -0.2, 0.2, 0.5, 1.0, 2.0, 5.0), (1.0, 5.0, 20.0), 50.0, 1.0
    ),
    # the rotation's twists (2–30°, 20–200 °/s); large from 5°: a belt's play (≤ 5°) may eat
    # most of a smaller first step from a fresh history
    Axis.ROTATION: ValidationSet(
        (-30.0, -10.0, -5.0, -2.0, -1.0, 1.0, 2.0, 5.0, 10.0, 30.0), (20.0, 90.0, 200.0), 0.0, 5.0
    ),
}
#: a model that asks for the whole bound on more than this share of the set is refused
AT_BOUND_MAX_SHARE = 0.25


def validate_compensator(comp: Compensator, model_id: str, axis: Axis = Axis.TRANSLATION) -> None:
    """Run the model on its axis's fixed validation set before it is stored or activated:
    every correction it asks for (before the bound is applied) must be finite; it must not ask
    for the full `max_correction_mm` (or more) on more than `AT_BOUND_MAX_SHARE` of the set, nor
    for twice the command on that share of the large steps, and its predictions must be finite
    and move the carriage at least half the command on the large steps — a model that does not
    is broken or hostile, and the bound would only hide it. Raises ValueError in one line; the
    compensator's state is reset afterwards."""
    solve = getattr(comp, "solve", None)
    bound = getattr(comp, "max_correction_mm", None)
    if solve is None or bound is None:
        return  # no model (identity, feedback only): nothing to run

    from slave_daemon.compensation import StepContext

    vset = VALIDATION_SETS[axis]
    unit = "mm" if axis is Axis.TRANSLATION else "deg"
    large = f"{vset.large_mu:g} {unit} or more"
    predictor = getattr(comp, "predictor", None)
    at = vset.at_position_mu
    corrections: list[float] = []
    commands: list[float] = []
    # the model's own predictions too: the solver's fallbacks can turn a broken prediction into
    # a harmless-looking step, which must not hide the model
    predicted: list[float] = []
    try:
        for cmd in vset.steps_mu:
            for speed in vset.speeds_mu_s:
                v = math.copysign(speed, cmd)
                ctx = StepContext(axis, cmd, at + cmd, v, at, at)
                if predictor is not None:
                    predicted.append(float(predictor.predict_one(ctx, cmd)))
                corrections.append(float(solve(ctx, cmd)) - cmd)
                commands.append(cmd)
    except Exception as exc:  # a model that cannot even run is refused, not crashed on
        raise ValueError(f"model {model_id} fails on the validation set: {exc}") from exc
    finally:
        comp.reset()
    n = len(corrections)
    bad = sum(not math.isfinite(c) for c in [*corrections, *predicted])
    if bad:
        raise ValueError(
            f"model {model_id} gives a non-finite correction on {bad} of {n} validation inputs"
        )
    at_bound = sum(abs(c) >= bound * (1 - 1e-6) for c in corrections) if bound > 0 else 0
    if at_bound > AT_BOUND_MAX_SHARE * n:
        worst = max(corrections, key=abs)
        raise ValueError(
            f"model {model_id} asks for the full max_correction_{unit} ({bound:g} {unit}) or "
            f"more on {at_bound} of {n} validation inputs (up to {worst:+.3g} {unit}): refused"
        )
    stalled = sum(
        p * cmd <= 0.0 or abs(p) < 0.5 * abs(cmd)
        for p, cmd in zip(predicted, commands, strict=True)
        if abs(cmd) >= vset.large_mu
    )
    large_n = sum(abs(c) >= vset.large_mu for c in commands)
    if predicted and stalled > AT_BOUND_MAX_SHARE * large_n:
        raise ValueError(
            f"model {model_id} predicts the carriage moves less than half the command, or the "
            f"other way, on {stalled} of {large_n} validation inputs of {large}: refused"
        )
    big = [
        (c, cmd) for c, cmd in zip(corrections, commands, strict=True) if abs(cmd) >= vset.large_mu
    ]
    doubled = sum(abs(c) >= abs(cmd) for c, cmd in big)
    if doubled > AT_BOUND_MAX_SHARE * len(big):
        raise ValueError(
            f"model {model_id} asks for at least twice the command on {doubled} of "
            f"{len(big)} validation steps of {large} (it predicts the carriage barely "
            "moves): refused"
        )


def axis_name(axis: Axis) -> str:
    return axis.name.lower()


class AxisSlot:
    """One axis's compensator as the admin manages it: the executor's runner, what the store
    has active on it ("" = the configured compensator) and what the calibration set aside."""

    def __init__(self, axis: Axis, runner: Any) -> None:
        self.axis = axis
        self.name = axis_name(axis)
        self.runner = runner
        self.active_stored = ""
        self.saved: Compensator | None = None
        self.recent: deque[Executed] = deque(maxlen=RECENT_N)  # the axis's last steps

    @property
    def active_id(self) -> str:
        return str(self.runner.compensator.model_id)

    def install(self, comp: Compensator) -> None:
        """Swap `comp` in, watched, after it has been told the axis's last steps."""
        if not isinstance(comp, WatchedCompensator | OffCompensator):
            replay(comp, self.recent)
            comp = WatchedCompensator(comp, self.axis, self.recent)
        self.runner.swap_compensator(comp)


class ModelAdmin:
    """Owns each axis's compensator. `runners` is the executor's AxisRunner of each axis (one
    runner alone: the translation's)."""

    def __init__(
        self,
        config: CompensationConfig,
        runners: Mapping[Axis, Any] | Any,
        clock: Any = time.monotonic,
    ) -> None:
        self.config = config
        if not isinstance(runners, Mapping):
            runners = {Axis.TRANSLATION: runners}
        self.slots = {axis: AxisSlot(axis, runner) for axis, runner in runners.items()}
        self.clock = clock
        self.off_pending_since: float | None = None
        self.off_active = False
        self._upload: dict[str, Any] | None = None
        self.store: ModelStore | None = None
        self.store_error = ""
        for slot in self.slots.values():
            slot.install(slot.runner.compensator)
        if config.store_dir:
            self.store = ModelStore(config.store_dir, int(config.store_max_mb * 2**20))
            try:
                self.store.open()
            except StoreError as exc:
                self._store_failed(exc, action="running the configured models")
            else:
                for slot in self.slots.values():  # one axis's bad model leaves the other's
                    try:
                        self._restore_active(slot)
                    except StoreError as exc:
                        self._store_failed(exc, action=f"running the configured {slot.name} model")

    # -- the axes' slots -----------------------------------------------------------------------
    def _slot(self, axis: Axis) -> AxisSlot:
        slot = self.slots.get(axis)
        if slot is None:
            raise StoreError(f"this slave has no {axis_name(axis)} axis to compensate")
        return slot

    def _store_failed(self, exc: StoreError, action: str) -> None:
        self.store_error = str(exc)
        log.error("model_store_unusable", error=str(exc), action=action)

    def _restore_active(self, slot: AxisSlot) -> None:
        assert self.store is not None
        active = self.store.state(slot.name)["active"]
        if not active:
            return
        comp = self._build_stored(active, slot.axis)
        slot.install(comp)
        slot.active_stored = active
        log.info(
            "model_activated",
            axis=slot.name,
            model_id=comp.model_id,
            source="store",
            at="start-up",
        )

    def _build_stored(self, model_id: str, axis: Axis) -> Compensator:
        assert self.store is not None
        made_for = self.store.axis_of(model_id)
        if made_for != axis_name(axis):
            raise StoreError(
                f"{model_id} is a {made_for} model: refused on the {axis_name(axis)} axis"
            )
        path = self.store.verified_path(model_id)
        build = build_with_plant if is_plant_id(model_id) else build_with_model
        try:
            comp = build(self.config, str(path), axis)
            validate_compensator(comp, model_id, axis)
        except ValueError as exc:
            raise StoreError(str(exc)) from exc
        return comp

    def _build(self, stored_id: str, axis: Axis) -> Compensator:
        if stored_id:
            return self._build_stored(stored_id, axis)
        return build_compensator(self.config, axis)

    # -- master sessions (excitation with compensation off) -------------------------------------
    def master_joined(self) -> None:
        pending = self.off_pending_since
        self.off_pending_since = None
        if pending is None or self.clock() - pending > OFF_PENDING_S:
            return
        for slot in self.slots.values():
            slot.saved = slot.runner.compensator
            slot.runner.swap_compensator(OffCompensator())
        self.off_active = True
        log.warning("compensation_off", why="calibration excitation (this master session only)")

    def master_left(self) -> None:
        if not self.off_active:
            return
        for slot in self.slots.values():
            assert slot.saved is not None
            slot.runner.swap_compensator(slot.saved)
            slot.saved = None
        self.off_active = False
        log.info(
            "compensation_restored",
            **{f"{slot.name}_model_id": slot.active_id for slot in self.slots.values()},
        )

    # -- requests ------------------------------------------------------------------------------
    def _ack(
        self,
        action: ModelAction,
        ok: bool,
        detail: str = "",
        detail_json: Any = None,
        axis: Axis = Axis.TRANSLATION,
    ) -> ModelCommandAck:
        previous = ""
        if self.store is not None and not self.store_error:
            try:
                previous = self.store.previous(axis_name(axis))
            except StoreError:
                previous = ""
        slot = self.slots.get(axis)
        return ModelCommandAck(
            action=action,
            ok=ok,
            compensation_on=not (self.off_active or self.off_pending),
            active_model_id=slot.active_id[:500] if slot is not None else "",
            previous_model_id=previous or "configured",
            detail=detail[:500],
            detail_json=fit_json(detail_json if detail_json is not None else {}),
            axis=axis,
        )

    @property
    def off_pending(self) -> bool:
        return (
            self.off_pending_since is not None
            and self.clock() - self.off_pending_since <= OFF_PENDING_S
        )

    def command(self, msg: ModelCommand) -> ModelCommandAck:
        action, axis = msg.action, msg.axis
        try:
            if action is ModelAction.QUERY:
                return self._ack(action, True, self.store_error, self.listing(axis), axis)
            if action is ModelAction.COMPENSATION_OFF:
                self.off_pending_since = self.clock()
                detail = "the next master session runs uncompensated (both axes)"
                return self._ack(action, True, detail, axis=axis)
            if action is ModelAction.COMPENSATION_ON:
                self.off_pending_since = None
                return self._ack(action, True, "compensation on", axis=axis)
            store = self._usable_store()
            if action is ModelAction.SHOW:
                return self._ack(action, True, "", store.meta(msg.model_id), axis)
            if action is ModelAction.ACTIVATE:
                return self._activate(msg.model_id, self._slot(axis))
            if action is ModelAction.ROLLBACK:
                return self._rollback(self._slot(axis))
        except StoreError as exc:
            slot = self.slots.get(axis)
            log.warning(
                "model_command_failed",
                action=action.name,
                axis=axis_name(axis),
                error=str(exc),
                active=slot.active_id if slot is not None else "",
            )
            return self._ack(action, False, f"{exc}; the active model keeps running", axis=axis)
        return self._ack(action, False, f"unknown action {action}", axis=axis)

    def _usable_store(self) -> ModelStore:
        if self.store is None:
            raise StoreError("the slave has no model store (set compensation.store_dir)")
        if self.store_error:
            self.store.open()  # it may have been repaired; raises if still unusable
            self.store_error = ""
        return self.store

    def _activate(self, model_id: str, slot: AxisSlot) -> ModelCommandAck:
        store = self._usable_store()
        if self.off_active:
            raise StoreError("compensation is off for a calibration session")
        comp = self._build_stored(model_id, slot.axis)  # checked before anything changes
        store.record_activation(model_id, slot.name)  # persisted first: a restart keeps it
        old = slot.active_id
        slot.install(comp)
        slot.active_stored = model_id
        log.info(
            "model_activated", axis=slot.name, model_id=comp.model_id, previous=old, source="store"
        )
        detail = f"{slot.name}: {comp.model_id} active (was {old or 'none'})"
        return self._ack(ModelAction.ACTIVATE, True, detail, axis=slot.axis)

    def _rollback(self, slot: AxisSlot) -> ModelCommandAck:
        store = self._usable_store()
        if self.off_active:
            raise StoreError("compensation is off for a calibration session")
        if not store.state(slot.name)["history"]:
            raise StoreError(f"nothing to roll back to on {slot.name} (no model was activated)")
        target = store.previous(slot.name)
        comp = self._build(target, slot.axis)
        store.record_rollback(slot.name)
        old = slot.active_id
        slot.install(comp)
        slot.active_stored = target
        log.info("model_rolled_back", axis=slot.name, model_id=comp.model_id, previous=old)
        detail = f"{slot.name}: {comp.model_id or 'none'} active (was {old or 'none'})"
        return self._ack(ModelAction.ROLLBACK, True, detail, axis=slot.axis)

    def upload(self, msg: ModelUpload) -> ModelUploadAck:
        """Chunks in order from offset 0; the last one stores the model (nothing activates)."""
        try:
            store = self._usable_store()
        except StoreError as exc:
            return ModelUploadAck(ok=False, detail=str(exc)[:500])
        try:
            store.check_id(msg.model_id)
        except StoreError as exc:
            self._upload = None
            log.warning("model_upload_refused", error=str(exc))
            return ModelUploadAck(ok=False, detail=f"{exc}; nothing written"[:500])
        up = self._upload
        fresh = up is None or up["id"] != msg.model_id or bool(up["data"])
        if msg.offset == 0 and (not msg.chunk_b64 or fresh):
            # a frame with no chunk announces an upload and carries its metadata
            try:
                meta = json.loads(msg.meta_json or "{}")
            except json.JSONDecodeError:
                meta = None
            if not isinstance(meta, dict):
                return ModelUploadAck(ok=False, detail="meta_json is not a JSON object")
            up = self._upload = {
                "id": msg.model_id,
                "sha": msg.sha256,
                "total": msg.total_bytes,
                "data": bytearray(),
                "meta": meta,
            }
            if not msg.chunk_b64:
                return ModelUploadAck(ok=True, received_bytes=0)
        if up is None or up["id"] != msg.model_id or len(up["data"]) != msg.offset:
            self._upload = None
            return ModelUploadAck(ok=False, detail="chunk out of order; start again at 0")
        try:
            chunk = base64.b64decode(msg.chunk_b64, validate=True)
        except ValueError:
            self._upload = None
            return ModelUploadAck(ok=False, detail="chunk is not base64")
        if len(chunk) > UPLOAD_CHUNK_BYTES or len(up["data"]) + len(chunk) > up["total"]:
            self._upload = None
            return ModelUploadAck(ok=False, detail="chunk too large")
        up["data"] += chunk
        got = len(up["data"])
        if got < up["total"]:
            return ModelUploadAck(ok=True, received_bytes=got)
        self._upload = None
        data = bytes(up["data"])
        if hashlib.sha256(data).hexdigest() != up["sha"]:
            return ModelUploadAck(
                ok=False, received_bytes=got, detail="sha256 of the received file does not match"
            )
        made_for = up["meta"].get("axis", TRANSLATION)
        try:
            if made_for not in AXES:
                raise ValueError(f"axis {made_for!r} is not one of {', '.join(AXES)}")
            model_meta = self._check_artefact(data, up["id"], Axis[made_for.upper()])
            store.add(data, up["id"], {**model_meta, **up["meta"], "axis": made_for})
        except (ValueError, StoreError) as exc:
            log.warning("model_upload_refused", model_id=up["id"], error=str(exc))
            return ModelUploadAck(ok=False, received_bytes=got, detail=str(exc)[:500])
        log.info("model_stored", model_id=up["id"], axis=made_for, size_bytes=got)
        return ModelUploadAck(ok=True, received_bytes=got, stored=True, detail=f"stored {up['id']}")

    def _check_artefact(self, data: bytes, model_id: str, axis: Axis) -> dict[str, Any]:
        """Load it as the slave would on `axis` (format, content id, features), run it on the
        axis's validation set (`validate_compensator`); its training summary. The file goes to
        a private temporary directory under a fixed name, never under the id."""
        plant = is_plant_id(model_id)
        summary = self._check_plant(data, model_id, axis) if plant else {}
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / ("model.plant" if plant else "model.onnx")
            path.write_bytes(data)
            build = build_with_plant if plant else build_with_model
            comp = build(self.config, str(path), axis)
            predictor = getattr(comp, "predictor", None)
            model = getattr(predictor, "model", None)
            if model is not None and model.model_id != model_id:
                raise ValueError(f"the file's model id is {model.model_id}, not {model_id}")
            validate_compensator(comp, model_id, axis)
        if model is None:
            return summary
        t = model.training
        return {
            "training": {
                "data": t.get("data"),
                "metrics": t.get("metrics"),
                "config": t.get("config"),
                "split": t.get("split"),
            }
        }

    @staticmethod
    def _check_plant(data: bytes, model_id: str, axis: Axis) -> dict[str, Any]:
        """A plant file: it validates as one, its id is the id of its content, and on rotation
        it has a rotation section (`rotation_plant`'s form)."""
        from pydantic import ValidationError

        from firmware_shims.world.plant import PlantSpec
        from slave_daemon.compensation.plant_model import plant_id

        try:
            spec = PlantSpec.model_validate_json(data)
        except ValidationError as exc:
            first = exc.errors()[0]
            raise ValueError(f"not a plant file: {first['loc']}: {first['msg']}") from exc
        if plant_id(spec) != model_id:
            raise ValueError(f"the file's plant id is {plant_id(spec)}, not {model_id}")
        if axis is Axis.TRANSLATION:
            return {"plant": {"effects": [e.name for e in spec.effects], "sigma_mm": spec.sigma_mm}}
        if spec.rotation is None:
            raise ValueError(
                f"{model_id} has no rotation section: not a rotation model (an ideal rotation)"
            )
        rot = spec.rotation
        return {"plant": {"effects": [e.name for e in rot.effects], "sigma_deg": rot.sigma_mm}}

    # -- status --------------------------------------------------------------------------------
    def listing(self, axis: Axis = Axis.TRANSLATION) -> dict[str, Any]:
        """`axis`'s active model, its source and history, and the stored models made for it."""
        slot = self.slots.get(axis)
        name = axis_name(axis)
        cfg = self.config.for_axis(axis)
        out: dict[str, Any] = {
            "axis": name,
            "active": slot.active_id if slot is not None else "",
            "source": (slot.active_stored if slot is not None else "") or "configured",
            "configured": cfg.kind,
        }
        if self.store is None:
            out["store"] = None
            return out
        try:
            models = self.store.list()
            state = self.store.state(name)
        except StoreError as exc:
            out["store_error"] = str(exc)
            return out
        out["history"] = state["history"][-8:]
        out["models"] = [
            {
                "id": m.get("model_id"),
                "stored_at": m.get("stored_at"),
                **({"corrupt": True} if m.get("corrupt") else {}),
                **{k: m[k] for k in ("label", "steps_recorded") if k in m},
            }
            for m in models
            if m.get("corrupt") or m.get("axis", TRANSLATION) == name
        ]
        return out

    def _slot_status(self, slot: AxisSlot) -> dict[str, Any]:
        comp = slot.runner.compensator
        out: dict[str, Any] = {"active": slot.active_id}
        if isinstance(comp, WatchedCompensator):
            out["watch"] = comp.watch.status()
        return out

    def status(self) -> dict[str, Any]:
        """The translation's active model and watch at the top level (as before the rotation
        had one), each other axis's in its own section."""
        out: dict[str, Any] = {}
        for axis, slot in self.slots.items():
            if axis is Axis.TRANSLATION:
                out.update(self._slot_status(slot))
                out["mode"] = "off (calibration)" if self.off_active else "on"
            else:
                out[slot.name] = self._slot_status(slot)
        if self.store_error:
            out["store_error"] = self.store_error
        return out
