"""msgpack encoding of shared.messages, with clear reasons when bytes cannot be trusted."""

from __future__ import annotations

import logging
import re
import threading
from typing import TypeVar, overload

import msgpack
from pydantic import ValidationError

from shared.messages import KINDS, SCHEMA_VERSION, DropCategory, DropCounts, Message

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


# The reasons as shared.auth.Verifier, the decoder above and shared.port.accept word them, first match wins;
# tests/test_health.py makes each reason with the code that words it, so a rewording fails there, not silently here.
_CATEGORIES: tuple[tuple[re.Pattern[str], DropCategory], ...] = tuple(
    (re.compile(pattern), category) for pattern, category in (
        (r"^forged or altered \w+: ", DropCategory.FORGED),
        (r"^unsigned \w+ \(", DropCategory.UNSIGNED),
        (r"^replayed \w+ from .*: not newer than", DropCategory.REPLAYED),
        (r"^\w+ signed outside the .* window around now", DropCategory.EXPIRED),
        (r"^not msgpack \(", DropCategory.MALFORMED),
        (r"^expected a map, got ", DropCategory.MALFORMED),
        (r"^unsupported schema version ", DropCategory.MALFORMED),
        (r"^unknown message kind ", DropCategory.MALFORMED),
        (r"^expected a \w+ message, got ", DropCategory.MALFORMED),
        (r"^invalid \w+: ", DropCategory.MALFORMED),
        (r"^message for drone .* on .*'s key$", DropCategory.WRONG_DRONE),
    ))


def drop_category(reason: str) -> DropCategory:
    """The category of a drop ``reason``: what a service's Health counts it as."""
    for pattern, category in _CATEGORIES:
        if pattern.match(reason):
            return category
    return DropCategory.OTHER


class DropLog:
    """Logs each distinct reason for dropping a message once, then only counts it, also by category (for the
    service's Health). Thread-safe: Zenoh calls handlers on its own threads while Health is read on another."""

    def __init__(self, logger: logging.Logger) -> None:
        self._logger = logger
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self._categories: dict[DropCategory, int] = {}

    def drop(self, key: str, reason: str, category: DropCategory | None = None) -> None:
        """Counts a drop; ``category`` for a reason worded elsewhere than drop_category knows (a frame's)."""
        tag = f"{key}: {reason}"
        which = category if category is not None else drop_category(reason)
        with self._lock:
            seen = self.counts.get(tag, 0)
            self.counts[tag] = seen + 1
            self._categories[which] = self._categories.get(which, 0) + 1
        if seen == 0:
            self._logger.warning("dropped a message on %s: %s (further drops for this reason are counted)",
                                 key, reason)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def by_category(self) -> DropCounts:
        with self._lock:
            return DropCounts.model_validate({c.value: n for c, n in self._categories.items()})
