"""Hypothesis strategies for every wire message, derived from the models' own constraints."""

from __future__ import annotations

import asyncio
import enum
import types
import typing

from hypothesis import strategies as st

from protocol.messages import MESSAGE_TYPES, Axis, Message, Step, StepAck
from protocol.session import SlaveSession, StepLedger
from tools.chaos.fuzz import done_ack, hello_ack


def _bounds(metadata: list) -> dict[str, float]:
    out: dict[str, float] = {}
    for m in metadata:
        for attr in ("ge", "gt", "le", "lt", "max_length"):
            value = getattr(m, attr, None)
            if value is not None:
                out[attr] = value
    return out


def _for(annotation, metadata) -> st.SearchStrategy:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return st.none() | _for(args[0], metadata)
    if origin is typing.Annotated:
        base, *extra = typing.get_args(annotation)
        return _for(base, list(metadata) + list(extra))
    b = _bounds(metadata)
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        return st.sampled_from(list(annotation))
    if annotation is bool:
        return st.booleans()
    if annotation is int:
        return st.integers(min_value=int(b.get("ge", 0)), max_value=int(b.get("le", 2**32 - 1)))
    if annotation is float:
        lo = b.get("ge", b.get("gt", -1e6))
        hi = b.get("le", b.get("lt", 1e6))
        return st.floats(
            min_value=lo,
            max_value=hi,
            allow_nan=False,
            allow_infinity=False,
            exclude_min="gt" in b,
            exclude_max="lt" in b,
        )
    if annotation is str:
        return st.text(max_size=min(int(b.get("max_length", 64)), 64))
    raise TypeError(f"no strategy for {annotation!r}")


def message_strategy(cls: type[Message]) -> st.SearchStrategy[Message]:
    fields = {name: _for(info.annotation, info.metadata) for name, info in cls.model_fields.items()}
    return st.fixed_dictionaries(fields).map(lambda kw: cls(**kw))


any_message = st.one_of([message_strategy(cls) for cls in MESSAGE_TYPES.values()])


def step(n: int) -> Step:
    """The n-th of a run of 1 mm translation steps from 15 mm, for session tests."""
    return Step(axis=Axis.TRANSLATION, delta_mu=1.0, target_mu=15.0 + n, master_v_mu_s=5.0)


def ack_for(s: Step) -> StepAck:
    """The slave's DONE answer to `s`, as if the drive had moved exactly as asked."""
    ack = done_ack(s, as_asked=True)
    assert isinstance(ack, StepAck)
    return ack


async def answer_hello(
    reader: asyncio.StreamReader,
    writer: asyncio.StreamWriter,
    ledger: StepLedger,
    **kw: object,
) -> SlaveSession:
    """A fake slave's handshake on a real connection: read the master's Hello, answer it with
    `hello_ack(**kw)` (resumed if the ledger knows the session); the session, for what follows."""
    session = SlaveSession(ledger)
    session.receive_data(await reader.read(65536))
    resumed = session.admit()
    writer.write(session.send(hello_ack(**{"resumed": resumed, **kw})))
    return session
