"""The command channel's authentication: a per-drone secret key, an HMAC-SHA256 over every message that can move
the drone or change what it obeys (commands, safety verdicts, model updates), a signing time and a sequence number.

Zenoh carries whatever anyone publishes on a key; a router's access rules (deploy/) keep strangers out of the
network, and this keeps them out of the drone even inside an open one. The publisher signs (shared.stamp.Stamp), the
subscriber verifies (shared.port.accept) before any handler sees the message. A message is rejected when its tag
does not match (forged, or altered on the way), when it was signed outside the time window around now (an old one
replayed, or a clock far off), or when it is not newer than the last one accepted from its sender (replayed within
the window). A drone with a key rejects unsigned messages of these kinds; a drone without one accepts them and says
once that its command channel is open.

Keys are 32 random bytes, hex on one line, in a file only its owner can read: ``skyhand keys create``. Where a
process looks, first found wins: the bus setting ``key_file``, ``$SKYHAND_KEY_FILE``, ``$SKYHAND_KEY`` (the hex
itself), then ``<keys dir>/<drone>.key`` with the keys dir ``$SKYHAND_KEYS_DIR`` or ``~/.config/skyhand/keys``.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import threading
from pathlib import Path

from shared.codec import encode
from shared.messages import Message

SIGNED_KINDS = frozenset({"command", "safety", "model_update"})
KEY_BYTES = 32
DEFAULT_WINDOW_S = 2.0


class KeyFileError(ValueError):
    """A key that cannot be used: said in words a user can act on."""


def keys_dir() -> Path:
    raw = os.environ.get("SKYHAND_KEYS_DIR")
    return Path(raw).expanduser() if raw else Path.home() / ".config" / "skyhand" / "keys"


def default_key_path(drone: str) -> Path:
    return keys_dir() / f"{drone}.key"


def parse_key(text: str, where: str) -> bytes:
    raw = text.strip()
    try:
        key = bytes.fromhex(raw)
    except ValueError:
        raise KeyFileError(f"{where}: not a hex key (expected {2 * KEY_BYTES} hex digits on one line)") from None
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"{where}: a key is {KEY_BYTES} bytes ({2 * KEY_BYTES} hex digits), this one {len(key)}")
    return key


def read_key_file(path: Path) -> bytes:
    try:
        text = path.read_text()
    except OSError as exc:
        raise KeyFileError(f"key file {path}: {exc.strerror or exc}") from None
    return parse_key(text, f"key file {path}")


def find_key(drone: str, key_file: str | None = None) -> tuple[bytes, str] | None:
    """The drone's key and where it came from (for logs: never the key itself), or None if there is none."""
    if key_file:
        return read_key_file(Path(key_file).expanduser()), f"file {key_file}"
    env_file = os.environ.get("SKYHAND_KEY_FILE")
    if env_file:
        return read_key_file(Path(env_file).expanduser()), f"$SKYHAND_KEY_FILE ({env_file})"
    env_key = os.environ.get("SKYHAND_KEY")
    if env_key:
        return parse_key(env_key, "$SKYHAND_KEY"), "$SKYHAND_KEY"
    path = default_key_path(drone)
    if path.is_file():
        return read_key_file(path), f"file {path}"
    return None


def new_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def write_key(path: Path, key: bytes, overwrite: bool = False) -> None:
    """Writes ``key`` readable by its owner only; refuses to replace an existing key unless ``overwrite``."""
    if path.exists() and not overwrite:
        raise KeyFileError(f"{path} already holds a key; pass --force to replace it (every host then needs the "
                           "new one)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, stat.S_IRUSR | stat.S_IWUSR)
    with os.fdopen(fd, "w") as out:
        out.write(key.hex() + "\n")
    os.chmod(path, stat.S_IRUSR | stat.S_IWUSR)


def fingerprint(key: bytes) -> str:
    """What may be shown of a key: enough to compare two hosts' keys, nothing to forge with."""
    return hashlib.sha256(b"skyhand key fingerprint" + key).hexdigest()[:16]


def _tag(message: Message, key: bytes) -> str:
    unsigned = message.model_copy(update={"auth": ""})
    return hmac.new(key, encode(unsigned), hashlib.sha256).hexdigest()


def needs_signature(message: Message) -> bool:
    return message.kind in SIGNED_KINDS


def sign(message: Message, key: bytes, now_ns: int) -> Message:
    """``message`` with its signing time and tag; the tag covers every field, drone, seq and sender included."""
    timed = message.model_copy(update={"signed_ns": now_ns, "auth": ""})
    return timed.model_copy(update={"auth": _tag(timed, key)})


class Verifier:
    """Checks signed kinds for one subscriber; thread-safe (Zenoh calls handlers from its own threads)."""

    def __init__(self, key: bytes | None, window_s: float = DEFAULT_WINDOW_S) -> None:
        self.key = key
        self.window_ns = int(window_s * 1e9)
        self._last: dict[tuple[str, str], int] = {}  # (kind, sender) -> newest signing time accepted
        self._lock = threading.Lock()

    def reject_reason(self, message: Message, now_ns: int) -> str | None:
        """Why ``message`` must be dropped, or None when it may be delivered."""
        if self.key is None or not needs_signature(message):
            return None
        if not message.auth:
            return f"unsigned {message.kind} (this drone has a key: the sender needs it too, see `skyhand keys`)"
        if not hmac.compare_digest(message.auth, _tag(message, self.key)):
            return f"forged or altered {message.kind}: its signature does not match this drone's key"
        if abs(now_ns - message.signed_ns) > self.window_ns:
            return (f"{message.kind} signed outside the {self.window_ns / 1e9:.1f} s window around now (replayed, "
                    "or a clock off)")
        slot = (message.kind, message.sender)
        with self._lock:
            last = self._last.get(slot)
            if last is not None and message.signed_ns <= last:
                return f"replayed {message.kind} from {message.sender!r}: not newer than the last one accepted"
            self._last[slot] = message.signed_ns
        return None
