"""The slave's model store: learned compensators named by their content id, with metadata, and
the activation history that `rcs model rollback` walks back.

Layout under the store directory (`compensation.store_dir`)::

    models/<model_id>.onnx   a learned model exactly as uploaded (its id is its content hash)
    models/<model_id>.plant  a physics model: a plant file (JSON) whose id is `plant_id` of it
                             (`rcs calibrate`'s extended plant, inverted by kind "model")
    models/<model_id>.json   metadata: sha256 and size of the file, when it was stored, the
                             axis it was made for (`axis`: "translation" when absent), what it
                             was trained on and its metrics (the artefact's own `training`
                             metadata, plus what the uploader adds, e.g. the validation)
    state.json               {"active": id or "", "history": [ids, oldest first],
                              "rotation": {"active": ..., "history": [...]}}

The top level of state.json is the translation axis's (a store written before the rotation
had one reads unchanged); each other axis has its own section. "" (no stored model) means the
axis's compensator from the slave's configuration. Every write is atomic
(a temporary file in the same directory, fsync, rename), so a power cut leaves the old or the
new version, never half a file. A store that cannot be read or written raises `StoreError` with
one line naming the directory and the problem; the caller keeps the running model.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import time
from pathlib import Path
from typing import Any

HISTORY_MAX = 64
TRANSLATION = "translation"
AXES = (TRANSLATION, "rotation")
_ID_RE = re.compile(r"^(gru|lstm|plant)-[0-9a-f]{12}$")
ARTEFACT_GLOBS = ("*.onnx", "*.plant")


def is_plant_id(model_id: str) -> bool:
    """A physics model (a plant file), not a learned one."""
    return model_id.startswith("plant-")


class StoreError(Exception):
    """One line: the store directory and what is wrong with it."""


def _reason(exc: OSError) -> str:
    if exc.errno == errno.ENOSPC:
        return "no space left on the device (the store is full)"
    return exc.strerror or str(exc)


def atomic_write(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that readers see the old or the new content, never a mix."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


class ModelStore:
    """A directory of content-addressed models. `max_bytes` bounds the models' total size: an
    upload beyond it is refused (the store is full) rather than filling the Pi's SD card."""

    def __init__(self, root: str | os.PathLike[str], max_bytes: int = 64 * 2**20) -> None:
        self.root = Path(root)
        self.max_bytes = max_bytes
        self.models_dir = self.root / "models"
        self.state_path = self.root / "state.json"

    def _error(self, what: str) -> StoreError:
        return StoreError(f"model store {self.root}: {what}")

    # -- opening -------------------------------------------------------------------------------
    def open(self) -> None:
        """Create the directories if needed and check the state file reads."""
        try:
            self.models_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise self._error(f"cannot create it: {_reason(exc)}") from exc
        self.state()

    # -- state (per axis) -----------------------------------------------------------------------
    def _read_state(self) -> dict[str, Any]:
        if not self.state_path.exists():
            return {}
        try:
            state = json.loads(self.state_path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise self._error(f"cannot read state.json: {_reason(exc)}") from exc
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise self._error(f"state.json is corrupt ({exc})") from exc
        if not isinstance(state, dict):
            raise self._error("state.json is corrupt (no active/history)")
        for axis in AXES:
            section: Any = state if axis == TRANSLATION else state.get(axis)
            if section is None and axis != TRANSLATION:
                continue
            if (
                not isinstance(section, dict)
                or not isinstance(section.get("history"), list)
                or not all(isinstance(h, str) for h in section["history"])
                or not isinstance(section.get("active"), str)
            ):
                where = "" if axis == TRANSLATION else f" of {axis}"
                raise self._error(f"state.json is corrupt (no active/history{where})")
        return state

    def state(self, axis: str = TRANSLATION) -> dict[str, Any]:
        """`axis`'s active model and activation history."""
        state = self._read_state()
        section = state if axis == TRANSLATION else state.get(axis, {})
        return {"active": section.get("active", ""), "history": list(section.get("history", []))}

    def _write_state(self, axis: str, active: str, history: list[str]) -> None:
        state = self._read_state()
        section = {"active": active, "history": history[-HISTORY_MAX:]}
        if axis == TRANSLATION:
            state.update(section)
        else:
            state.setdefault("active", "")
            state.setdefault("history", [])
            state[axis] = section
        body = json.dumps(state, indent=1)
        try:
            atomic_write(self.state_path, body.encode())
        except OSError as exc:
            raise self._error(f"cannot write state.json: {_reason(exc)}") from exc

    def record_activation(self, model_id: str, axis: str = TRANSLATION) -> None:
        state = self.state(axis)
        self._write_state(axis, model_id, [*state["history"], model_id])

    def record_rollback(self, axis: str = TRANSLATION) -> str:
        """Forget `axis`'s last activation; returns what is active now ("" = the configured
        one)."""
        hist = self.state(axis)["history"]
        if not hist:
            raise self._error(f"nothing to roll back to on {axis} (no model was activated)")
        hist.pop()
        active = hist[-1] if hist else ""
        self._write_state(axis, active, hist)
        return active

    def previous(self, axis: str = TRANSLATION) -> str:
        """What a rollback on `axis` would activate ("" = the configured compensator)."""
        hist = self.state(axis)["history"]
        return hist[-2] if len(hist) >= 2 else ""

    # -- models --------------------------------------------------------------------------------
    def check_id(self, model_id: str) -> None:
        """Refuse anything but a model id (a path, `..`, a newline): files are named by ids
        only, so nothing is ever written outside the store."""
        if not _ID_RE.fullmatch(model_id):
            shown = model_id if len(model_id) <= 60 else model_id[:57] + "..."
            raise self._error(f"{shown!r} is not a model id (<gru|lstm|plant>-<12 hex digits>)")

    def path(self, model_id: str) -> Path:
        self.check_id(model_id)
        return self.models_dir / f"{model_id}.{'plant' if is_plant_id(model_id) else 'onnx'}"

    def has(self, model_id: str) -> bool:
        return self.path(model_id).is_file()

    def meta(self, model_id: str) -> dict[str, Any]:
        p = self.path(model_id).with_suffix(".json")
        try:
            return json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise self._error(f"no model {model_id}") from exc
        except OSError as exc:
            raise self._error(f"cannot read {p.name}: {_reason(exc)}") from exc
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise self._error(f"{p.name} is corrupt ({exc})") from exc

    def axis_of(self, model_id: str) -> str:
        """The axis the model was made for (a model stored before axes were recorded:
        translation)."""
        return str(self.meta(model_id).get("axis", TRANSLATION))

    def verified_path(self, model_id: str) -> Path:
        """The model's file, after checking it still has the bytes it was stored with."""
        path = self.path(model_id)
        meta = self.meta(model_id)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise self._error(f"cannot read {path.name}: {_reason(exc)}") from exc
        if hashlib.sha256(data).hexdigest() != meta.get("sha256"):
            raise self._error(f"{path.name} is corrupt (its sha256 is not the stored one)")
        return path

    def list(self) -> list[dict[str, Any]]:
        try:
            names = sorted(self.models_dir.glob("*.json"))
        except OSError as exc:
            raise self._error(f"cannot list it: {_reason(exc)}") from exc
        out = []
        for p in names:
            try:
                meta = json.loads(p.read_text(encoding="utf-8"))
                out.append(meta)
            except (OSError, json.JSONDecodeError, UnicodeDecodeError):
                out.append({"model_id": p.stem, "corrupt": True})
        out.sort(key=lambda m: m.get("stored_at", ""))
        return out

    def used_bytes(self) -> int:
        try:
            return sum(p.stat().st_size for g in ARTEFACT_GLOBS for p in self.models_dir.glob(g))
        except OSError:
            return 0

    def add(self, data: bytes, model_id: str, meta: dict[str, Any]) -> Path:
        """Store a checked artefact (the caller has verified its content id). Storing a model
        that is already there only refreshes nothing: the content is the name."""
        path = self.path(model_id)
        digest = hashlib.sha256(data).hexdigest()
        if path.is_file():
            with contextlib.suppress(StoreError):
                if self.meta(model_id).get("sha256") == digest:
                    return path
        used = self.used_bytes()
        if used + len(data) > self.max_bytes:
            raise self._error(
                f"full ({used} of {self.max_bytes} bytes used; {len(data)} more do not fit)"
            )
        record = {
            **meta,
            "model_id": model_id,
            "sha256": digest,
            "size_bytes": len(data),
            "stored_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        try:
            self.models_dir.mkdir(parents=True, exist_ok=True)
            atomic_write(path, data)
            atomic_write(
                path.with_suffix(".json"), json.dumps(record, indent=1, default=str).encode()
            )
        except OSError as exc:
            with contextlib.suppress(OSError):
                path.unlink()
            raise self._error(f"cannot store {model_id}: {_reason(exc)}") from exc
        return path
