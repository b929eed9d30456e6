"""Frame fuzzing of the slave's receive path, in process (a socket would close after the first
bad frame, and a million connections would measure the kernel, not us). Each case is one
connection: a valid Hello, the slave's admission, then hostile bytes — random bytes, huge
lengths, truncations, CRC-correct frames carrying NaN/inf/huge/negative values, wrong session
ids, unknown types, out-of-order sequence numbers. Counted: exceptions that escape other than
the typed `ProtocolError`, and actions that reach execution with a value the executor must
never see (non-finite, or outside the wire's bounds)."""

from __future__ import annotations

import gc
import math
import random
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol import ExecuteAction, ProtocolError, SlaveSession, StepLedger, encode_frame
from protocol.frame import CRC, HEADER, HEADER_SIZE, MAX_PAYLOAD, VERSION
from protocol.messages import (
    MAX_ABS_DELTA_MU,
    MAX_ABS_VELOCITY_MU_S,
    MESSAGE_TYPES,
    AckStatus,
    Axis,
    Clamp,
    ClampAck,
    Heartbeat,
    Hello,
    HelloAck,
    Move,
    MoveAck,
    Role,
    StatusRequest,
    Step,
    StepAck,
)
from protocol.session import Action, ActionAck

KINDS = (
    "random_bytes",
    "huge_length",
    "truncated",
    "bad_values",
    "random_payload",
    "wrong_session",
    "unknown_type",
    "out_of_order",
    "valid",
)


@dataclass
class FuzzResult:
    frames: int = 0
    cases: dict[str, int] = field(default_factory=lambda: dict.fromkeys(KINDS, 0))
    refused: int = 0  # typed ProtocolError: the connection would be closed
    escaped: list[str] = field(default_factory=list)  # any other exception (must stay empty)
    executed: int = 0  # actions that reached execution
    bad_executed: list[str] = field(default_factory=list)  # ... with a value never allowed
    rss_kib_start: int = 0
    rss_kib_end: int = 0
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "cases": self.cases,
            "refused": self.refused,
            "escaped": len(self.escaped),
            "escaped_examples": self.escaped[:5],
            "executed": self.executed,
            "bad_executed": len(self.bad_executed),
            "bad_examples": self.bad_executed[:5],
            "rss_growth_kib": self.rss_kib_end - self.rss_kib_start,
            "frames_per_s": self.frames / self.seconds if self.seconds else math.nan,
        }


def _rss_kib() -> int:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return -1


def hello_ack(**kw: Any) -> HelloAck:
    """The fuzzed slave's answer to a Hello (a 15–135 mm stroke, at its start); any field
    overridable by keyword, so that session tests answer with the same one."""
    base: dict[str, Any] = dict(
        resumed=False,
        last_executed_seq=0,
        translation_mm=15.0,
        translation_target_mm=15.0,
        rotation_deg=0.0,
        rotation_target_deg=0.0,
        translation_min_mm=15.0,
        translation_max_mm=135.0,
        max_step_mm=10.0,
        max_speed_mm_s=50.0,
        link_timeout_ms=500,
    )
    return HelloAck(**{**base, **kw})


def _with_crc(head_and_payload: bytes) -> bytes:
    return head_and_payload + CRC.pack(zlib.crc32(head_and_payload))


def _step(rng: random.Random, seq: int, sid: int) -> bytes:
    """A step, or one time in three a combined step of both axes."""
    delta = rng.uniform(-5.0, 5.0)
    step = Step(
        axis=Axis.TRANSLATION,
        delta_mu=delta,
        target_mu=15.0 + abs(delta),
        master_v_mu_s=rng.uniform(1.0, 20.0),
    )
    action: Step | Move = step
    if rng.random() < 1 / 3:
        turn = rng.uniform(-30.0, 30.0)
        action = Move.of(
            step,
            Step(axis=Axis.ROTATION, delta_mu=turn, target_mu=turn, master_v_mu_s=60.0),
        )
    return encode_frame(action, session_id=sid, seq=seq)


_EVIL_DOUBLES = (math.nan, math.inf, -math.inf, 1e308, -1e308, 1e12, -1e12, -0.0, 5e-324)


def _poison(frame: bytes, rng: random.Random) -> bytes:
    """Overwrite one 8-byte field of the payload with an evil double, CRC recomputed: the frame
    is well formed, only its value is hostile."""
    body = bytearray(frame[: -CRC.size])
    payload_len = len(body) - HEADER_SIZE
    if payload_len >= 8:
        at = HEADER_SIZE + rng.randrange(0, payload_len - 7)
        body[at : at + 8] = struct.pack(">d", rng.choice(_EVIL_DOUBLES))
    return _with_crc(bytes(body))


def _case(rng: random.Random, kind: str, sid: int, nonce: int) -> bytes:
    right = nonce if rng.random() < 0.8 else sid
    if kind == "random_bytes":
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 120)))
    if kind == "huge_length":
        return HEADER.pack(
            b"\xca\x7e",
            VERSION,
            Step.TYPE,
            0,
            0,
            right,
            1,
            rng.choice((MAX_PAYLOAD + 1, 2**31, 2**32 - 1)),
        )
    if kind == "truncated":
        f = _step(rng, 1, right)
        return f[: rng.randint(1, len(f) - 1)]
    if kind == "bad_values":
        return _poison(_step(rng, 1, right), rng)
    if kind == "random_payload":
        mtype = rng.choice(list(MESSAGE_TYPES))
        payload = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 80)))
        head = HEADER.pack(b"\xca\x7e", 2, mtype, 0, 0, right, rng.randint(0, 5), len(payload))
        return _with_crc(head + payload)
    if kind == "wrong_session":
        return _step(rng, 1, rng.getrandbits(32))
    if kind == "unknown_type":
        mtype = rng.choice([t for t in range(256) if t not in MESSAGE_TYPES])
        head = HEADER.pack(b"\xca\x7e", 2, mtype, 0, 0, right, 1, 0)
        return _with_crc(head)
    if kind == "out_of_order":
        return _step(rng, rng.choice((0, 3, 7, 2**40)), right)
    # a valid exchange around a hostile frame: heartbeat, status, a good step
    return (
        encode_frame(Heartbeat(sent_ns=1), session_id=right)
        + encode_frame(StatusRequest(), session_id=right)
        + _step(rng, 1, right)
    )


def done_ack(action: Action, at_mu: float = 15.0, *, as_asked: bool = False) -> ActionAck:
    """The executor's DONE answer to `action`, for where no drive runs: each step's drive at
    `at_mu` before and after, or (`as_asked`) moved exactly as asked, onto its target."""
    if isinstance(action, Clamp):
        return ClampAck(closed=action.closed, status=AckStatus.DONE)
    if isinstance(action, Move):
        parts = {
            axis: done_ack(step, at_mu, as_asked=as_asked) for axis, step in action.parts().items()
        }
        return MoveAck.of(
            {axis: ack for axis, ack in parts.items() if isinstance(ack, StepAck)},
            status=AckStatus.DONE,
        )
    sent = action.delta_mu if as_asked else 0.0
    return StepAck(
        axis=action.axis,
        status=AckStatus.DONE,
        cmd_delta_mu=action.delta_mu,
        sent_delta_mu=sent,
        target_mu=action.target_mu,
        slave_before_mu=action.target_mu - sent if as_asked else at_mu,
        slave_after_mu=action.target_mu if as_asked else at_mu,
    )


def _bad_value(step: Step) -> str | None:
    values = {
        "delta_mu": step.delta_mu,
        "target_mu": step.target_mu,
        "master_v_mu_s": step.master_v_mu_s,
        "master_mu": step.master_mu,
    }
    for name, v in values.items():
        if not math.isfinite(v):
            return f"{name}={v}"
    if abs(step.delta_mu) > MAX_ABS_DELTA_MU or abs(step.master_v_mu_s) > MAX_ABS_VELOCITY_MU_S:
        return f"delta {step.delta_mu} / speed {step.master_v_mu_s} outside the wire's bounds"
    return None


def fuzz(n_frames: int, seed: int = 0) -> FuzzResult:
    """Feed about `n_frames` hostile frames, one connection per case, through `SlaveSession`,
    all against one ledger as one long-running slave has."""
    rng = random.Random(seed)
    ledger = StepLedger()
    result = FuzzResult()
    warm_up = min(5000, n_frames // 10)  # first allocations (caches, pools) are not a leak
    t0 = time.perf_counter()
    i = 0
    while result.frames < n_frames:
        i += 1
        kind = KINDS[i % len(KINDS)]
        result.cases[kind] += 1
        sid = rng.getrandbits(32) or 1
        session = SlaveSession(ledger)
        try:
            session.receive_data(
                encode_frame(Hello(role=Role.MASTER, software="fuzz"), session_id=sid)
            )
            session.admit()
            session.send(hello_ack())
        except ProtocolError:  # a random id may collide with a retired one: fine
            result.refused += 1
            continue
        nonce = session.nonce or sid
        data = _case(rng, kind, sid, nonce)
        result.frames += max(1, data.count(b"\xca\x7e"))
        try:
            pending = data
            while True:
                events = session.receive_data(pending)
                if not events:
                    break
                for ev in events:
                    if isinstance(ev, ExecuteAction):
                        result.executed += 1
                        action = ev.action
                        steps = action.parts().values() if isinstance(action, Move) else [action]
                        for step in steps:
                            if isinstance(step, Step) and (why := _bad_value(step)):
                                result.bad_executed.append(f"{kind}: {why}")
                        # the executor's answer completes the ledger, as the server's does
                        session.send(done_ack(action), seq=ev.seq)
                pending = b""
        except ProtocolError:
            result.refused += 1
        except Exception as exc:
            result.escaped.append(f"{kind}: {type(exc).__name__}: {exc}")
        if not result.rss_kib_start and result.frames >= warm_up:
            gc.collect()
            result.rss_kib_start = _rss_kib()
    result.seconds = time.perf_counter() - t0
    gc.collect()
    result.rss_kib_end = _rss_kib()
    return result
