"""Binary payload codec: each message declares its wire layout once; encoding packs the fixed
fields with one precompiled `struct.Struct`, then appends length-prefixed UTF-8 strings, then
the optional *tail*.

The tail (wire code "+" and a fixed code, e.g. "+B", "+o") is how a message grows compatibly:
its fields come after the strings, in the order they were added, and a payload carries them up
to the last one that differs from its default, so a message that uses none of them is byte for
byte what it was before they existed, and a payload with fewer of them (from a peer that knows
only the older ones) decodes with the rest at their defaults. (A peer that predates a tail field
refuses a payload that carries it, `BAD_LENGTH`: a new feature is refused by an old peer, never
misread.)

Why not JSON: a `Step`/`StepAck` round trip must cost a few microseconds (see `rcs bench
protocol`), and a fixed binary layout makes every field's range checkable before pydantic runs.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from operator import attrgetter
from typing import Any

from protocol.errors import Reason, RemoteProtocolError

#: wire codes: struct codes, plus "s" (u16 length + UTF-8) and "o" (f64, NaN on the wire = None)
_FIXED = {"B", "H", "I", "Q", "q", "d", "?"}
MAX_STRING_BYTES = 1536
_U16 = struct.Struct(">H")
_NAN = float("nan")


@dataclass(frozen=True, slots=True)
class Layout:
    """The compiled wire layout of one message type."""

    fixed_names: tuple[str, ...]
    optional_index: tuple[int, ...]
    string_names: tuple[str, ...]
    fixed: struct.Struct
    getter: Callable[[Any], tuple[Any, ...]]
    tail_names: tuple[str, ...] = ()
    #: the tail's first k fields, k = 1 … all (a payload carries one of these prefixes)
    tails: tuple[struct.Struct, ...] = ()
    tail_defaults: tuple[Any, ...] = ()
    tail_optional: tuple[int, ...] = ()

    @classmethod
    def compile(
        cls, fields: tuple[tuple[str, str], ...], defaults: dict[str, Any] | None = None
    ) -> Layout:
        """`defaults`: the tail fields' defaults (a tail equal to them is not sent)."""
        fixed_names: list[str] = []
        strings: list[str] = []
        optional: list[int] = []
        tail_names: list[str] = []
        tail_optional: list[int] = []
        fmt = ">"
        tails: list[struct.Struct] = []
        for name, code in fields:
            if code.startswith("+"):
                tail_code = code[1:]
                if tail_code == "o":
                    tail_optional.append(len(tail_names))
                    tail_code = "d"
                elif tail_code not in _FIXED:  # pragma: no cover - programming error at import
                    raise ValueError(f"unknown tail wire code {code!r} for field {name}")
                tail_names.append(name)
                tails.append(struct.Struct((tails[-1].format if tails else ">") + tail_code))
                continue
            if tail_names:  # pragma: no cover - programming error at import time
                raise ValueError(f"field {name} after the tail")
            if code == "s":
                strings.append(name)
                continue
            if code == "o":
                optional.append(len(fixed_names))
                code = "d"
            elif code not in _FIXED:  # pragma: no cover - programming error at import time
                raise ValueError(f"unknown wire code {code!r} for field {name}")
            fixed_names.append(name)
            fmt += code
        names = (*fixed_names, *strings)
        getter = attrgetter(*names) if len(names) > 1 else _tuple_getter(names)
        tail_defaults = tuple((defaults or {}).get(name) for name in tail_names)
        return cls(
            tuple(fixed_names),
            tuple(optional),
            tuple(strings),
            struct.Struct(fmt),
            getter,
            tuple(tail_names),
            tuple(tails),
            tail_defaults,
            tuple(tail_optional),
        )

    def pack(self, message: Any) -> bytes:
        body = self._pack_body(message)
        if self.tail_names:
            tail = [getattr(message, name) for name in self.tail_names]
            sent = len(tail)
            while sent and tail[sent - 1] == self.tail_defaults[sent - 1]:
                sent -= 1
            if sent:
                for i in self.tail_optional:
                    if tail[i] is None:
                        tail[i] = _NAN
                body += self.tails[sent - 1].pack(*tail[:sent])
        return body

    def _pack_body(self, message: Any) -> bytes:
        values: tuple[Any, ...] | list[Any] = self.getter(message)
        if self.optional_index and None in values:
            values = list(values)
            for i in self.optional_index:
                if values[i] is None:
                    values[i] = _NAN
        if not self.string_names:
            return self.fixed.pack(*values)
        nfixed = len(self.fixed_names)
        out = self.fixed.pack(*values[:nfixed])
        for text in values[nfixed:]:
            raw = text.encode("utf-8")
            out += _U16.pack(len(raw)) + raw
        return out

    def unpack(self, payload: bytes | bytearray) -> dict[str, Any]:
        size = self.fixed.size
        end = len(payload)
        if not self.string_names and self._tail_fits(end - size):
            end = size  # a tail right behind the fixed part
        if end < size or (end != size and not self.string_names):
            raise RemoteProtocolError(Reason.BAD_LENGTH, f"payload {end} B, fixed part {size} B")
        fixed: tuple[Any, ...] | list[Any] = self.fixed.unpack_from(payload)
        if self.optional_index:
            fixed = list(fixed)
            for i in self.optional_index:
                if fixed[i] != fixed[i]:  # NaN marks "no value"
                    fixed[i] = None
        values = dict(zip(self.fixed_names, fixed))  # noqa: B905 - lengths equal by layout
        if not self.string_names:
            if end != len(payload):
                values.update(self._unpack_tail(payload, end))
            return values
        pos = size
        for name in self.string_names:
            if pos + 2 > end:
                raise RemoteProtocolError(Reason.BAD_LENGTH, f"string {name} truncated")
            n = (payload[pos] << 8) | payload[pos + 1]
            pos += 2
            if n > MAX_STRING_BYTES or pos + n > end:
                raise RemoteProtocolError(Reason.BAD_LENGTH, f"string {name} length {n} invalid")
            try:
                values[name] = payload[pos : pos + n].decode("utf-8")
            except UnicodeDecodeError as exc:
                raise RemoteProtocolError(Reason.BAD_FIELD, f"{name}: not UTF-8") from exc
            pos += n
        if pos != end and self._tail_fits(end - pos):
            values.update(self._unpack_tail(payload, pos))
            pos = end
        if pos != end:
            raise RemoteProtocolError(
                Reason.BAD_LENGTH, f"{end - pos} trailing bytes after payload"
            )
        return values

    def _tail_fits(self, n: int) -> bool:
        """`n` bytes are a prefix of the tail this end knows."""
        return any(t.size == n for t in self.tails)

    def _unpack_tail(self, payload: bytes | bytearray, pos: int) -> dict[str, Any]:
        n = len(payload) - pos
        tail = next(t for t in self.tails if t.size == n)
        values = list(tail.unpack_from(payload, pos))
        for i in self.tail_optional:
            if i < len(values) and values[i] != values[i]:  # NaN marks "no value"
                values[i] = None
        return dict(zip(self.tail_names, values))  # noqa: B905 - a prefix of the names


def _tuple_getter(names: tuple[str, ...]) -> Callable[[Any], tuple[Any, ...]]:
    if not names:
        return lambda _m: ()
    get = attrgetter(names[0])
    return lambda m: (get(m),)
