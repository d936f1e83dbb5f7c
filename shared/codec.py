"""msgpack encoding of shared.messages, with clear reasons when bytes cannot be trusted."""

from __future__ import annotations

import logging
from typing import TypeVar, overload

import msgpack
from pydantic import ValidationError

from shared.messages import KINDS, SCHEMA_VERSION, Message

M = TypeVar("M", bound=Message)


class DecodeError(ValueError):
    """Bytes that are not a valid Skyhand message; ``reason`` is short enough to log."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def encode(message: Message) -> bytes:
    return msgpack.packb(message.model_dump(mode="python"), use_bin_type=True)


def decode_dict(data: bytes | bytearray | memoryview) -> dict:
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise DecodeError(f"not msgpack ({type(exc).__name__})") from exc
    if not isinstance(obj, dict):
        raise DecodeError(f"expected a map, got {type(obj).__name__}")
    version = obj.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DecodeError(f"unsupported schema version {version!r} (this build speaks {SCHEMA_VERSION})")
    return obj


@overload
def decode(data: bytes | bytearray | memoryview) -> Message: ...
@overload
def decode(data: bytes | bytearray | memoryview, expected: type[M]) -> M: ...
def decode(data: bytes | bytearray | memoryview, expected: type[M] | None = None) -> M | Message:
    """The message in ``data``, of the type ``expected`` if given (anything else is a DecodeError)."""
    obj = decode_dict(data)
    kind = obj.get("kind")
    model = KINDS.get(kind) if isinstance(kind, str) else None
    if model is None:
        raise DecodeError(f"unknown message kind {kind!r}")
    if expected is not None and model is not expected:
        raise DecodeError(f"expected a {expected.__name__.lower()} message, got {kind!r}")
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "message"
        raise DecodeError(f"invalid {kind}: {where}: {first['msg']}") from exc


class DropLog:
    """Logs each distinct reason for dropping a message once, then only counts it."""

    def __init__(self, logger: logging.Logger) -> None:
        self._logger = logger
        self.counts: dict[str, int] = {}

    def drop(self, key: str, reason: str) -> None:
        tag = f"{key}: {reason}"
        seen = self.counts.get(tag, 0)
        self.counts[tag] = seen + 1
        if seen == 0:
            self._logger.warning("dropped a message on %s: %s (further drops for this reason are counted)",
                                 key, reason)

    @property
    def total(self) -> int:
        return sum(self.counts.values())
