"""MAVLink 2 signing as the companion and the simulator both do it: one key-file format, one
timestamp rule and one check of incoming signatures.

Key file: exactly 64 hex digits (the 32-byte secret key), surrounding whitespace ignored,
nothing else. `cap-swarm keygen FILE` writes a random one, or one from a ground station's
passphrase (SHA-256 of it, as MAVProxy's `signing setup` and Mission Planner derive theirs).

Timestamps follow the MAVLink signing spec: 10 us units since 2015-01-01 00:00 UTC, strictly
growing per stream (link id, system, component). A frame is accepted when its signature is
right and its timestamp is above the last one seen on its stream; a stream not seen before
must be at most a minute behind our own timestamp. One `SigningState` serves every link of
a system (ArduPilot shares one signing state across its channels): a frame captured on one
TCP connection and replayed on a new one meets the same stream table and is refused. With a
state file, the table and our timestamp survive a restart: saved every few seconds and at
the end, and restored a minute ahead as ArduPilot does (it saves every 30 s), so that what
was captured before the restart stays refused after it.

Unsigned frames are refused, except RADIO_STATUS and RADIO, which radios inject without a
key: ArduPilot's accept list (GCS_Signing.cpp). Stdlib only, imports neither package.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import os
import secrets
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
UNITS_PER_S = 100_000  # 10 us
NEW_STREAM_WINDOW = 60 * UNITS_PER_S  # the spec's (and pymavlink's) one minute
RESTART_AHEAD = 60 * UNITS_PER_S  # ArduPilot: restore one minute past the saved timestamp
SAVE_PERIOD_S = 5.0  # wall seconds between saves of the state file
SIGNATURE_LEN = 13  # link id (1), timestamp (6), signature (6)
MSG_ID_RADIO_STATUS = 109
MSG_ID_RADIO = 166
ACCEPTED_UNSIGNED = frozenset({MSG_ID_RADIO_STATUS, MSG_ID_RADIO})
KEY_FORMAT = "64 hex digits (a 32-byte key), e.g. written by `cap-swarm keygen FILE`"


class SigningKeyError(ValueError):
    """A key file that is missing, unreadable or not in the one format; names the file."""


def signing_timestamp(unix_s: float) -> int:
    """MAVLink signing timestamp (10 us units since 2015-01-01) of a Unix time."""
    return int((unix_s - SIGNING_EPOCH_UNIX_S) * UNITS_PER_S)


def load_key(path: str | Path) -> bytes:
    """The 32-byte key in a key file; SigningKeyError says what is wrong with the file."""
    try:
        text = Path(path).read_bytes().strip()
    except OSError as exc:
        raise SigningKeyError(f"cannot read signing key file {path} "
                              f"({exc.strerror or exc})") from None
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(text) != 64 or len(key) != 32:
        raise SigningKeyError(f"signing key file {path} holds {len(text)} bytes that are not "
                              f"{KEY_FORMAT}")
    return key


def key_from_passphrase(passphrase: str) -> bytes:
    """The key a ground station derives from a passphrase (SHA-256, as MAVProxy's
    `signing setup` and Mission Planner do)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def write_key(path: str | Path, key: bytes | None = None) -> bytes:
    """Write a key file (a new random key unless one is given), readable by its owner only."""
    key = secrets.token_bytes(32) if key is None else key
    if len(key) != 32:
        raise SigningKeyError("a MAVLink signing key is exactly 32 bytes")
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key


def accept_unsigned(msg_id: int) -> bool:
    """The unsigned messages a signed system still takes: radio status from the radios."""
    return msg_id in ACCEPTED_UNSIGNED


class SigningState:
    """The signing state of one system: key, our timestamp, the last timestamp per incoming
    stream, counts of what was refused and why; optionally kept in a file."""

    def __init__(self, key: bytes, state_path: str | Path | None = None,
                 unix_clock: Callable[[], float] = time.time,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        if len(key) != 32:
            raise SigningKeyError("a MAVLink signing key is exactly 32 bytes")
        self.key = key
        self._keyed = hashlib.sha256(key)
        self.state_path = Path(state_path) if state_path is not None else None
        self._unix, self._wall = unix_clock, wall_clock
        self.timestamp = signing_timestamp(unix_clock())
        self.streams: dict[tuple[int, int, int], int] = {}
        self.counts = {"good": 0, "bad_signature": 0, "replayed": 0, "too_old": 0,
                       "short": 0}
        self.last_refusal = ""  # why the last refused frame was refused
        self._saved_wall = -float("inf")
        if self.state_path is not None:
            self._load()

    # --- sending -------------------------------------------------------------------------

    def next_timestamp(self) -> int:
        """The timestamp for the next frame we sign: the clock, or one above the last."""
        # Inlined: the simulator signs every telemetry frame (tens of thousands a second).
        now = int((self._unix() - SIGNING_EPOCH_UNIX_S) * UNITS_PER_S)
        stamp = self.timestamp + 1
        self.timestamp = stamp = now if now > stamp else stamp
        if self.state_path is not None:
            self.maybe_save()
        return stamp

    def sign(self, frame: bytes, link_id: int = 0) -> bytes:
        """The 13-byte signature block of a MAVLink 2 frame whose incompat flag says signed."""
        tail = bytes((link_id,)) + self.next_timestamp().to_bytes(6, "little")
        digest = self._keyed.copy()  # SHA-256 already fed with the key
        digest.update(frame)
        digest.update(tail)
        return tail + digest.digest()[:6]

    # --- receiving -----------------------------------------------------------------------

    def verify(self, frame: bytes | bytearray, src_system: int, src_component: int) -> bool:
        """Whether a whole signed frame (signature block included) is to be accepted.

        The signature is checked before the timestamp is looked at: a forged frame must not
        move a stream's timestamp (pymavlink's own check stores it first, so one forged
        frame with a far-future timestamp would lock a genuine sender out)."""
        if len(frame) < 12 + SIGNATURE_LEN:
            return self._refuse("short")
        digest = self._keyed.copy()
        digest.update(frame[:-6])
        if not hmac.compare_digest(digest.digest()[:6], bytes(frame[-6:])):
            return self._refuse("bad_signature")
        link_id = frame[-SIGNATURE_LEN]
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, src_system, src_component)
        last = self.streams.get(stream)
        if last is not None and stamp <= last:
            return self._refuse("replayed")
        if last is None and stamp + NEW_STREAM_WINDOW < self.timestamp:
            return self._refuse("too_old")
        self.streams[stream] = stamp
        self.timestamp = max(self.timestamp, stamp)
        self.counts["good"] += 1
        self.maybe_save()
        return True

    def _refuse(self, reason: str) -> bool:
        self.counts[reason] += 1
        self.last_refusal = reason.replace("_", " ")
        return False

    def attach(self, parser: Any) -> None:
        """Make a pymavlink MAVLink parser verify with this state: unsigned frames refused
        except ACCEPTED_UNSIGNED, signatures and timestamps by `verify`."""
        parser.signing.secret_key = self.key
        parser.signing.allow_unsigned_callback = lambda _mav, msg_id: accept_unsigned(msg_id)
        parser.check_signature = self.verify  # the instance attribute shadows the method

    # --- keeping it ----------------------------------------------------------------------

    def maybe_save(self) -> None:
        if self.state_path is not None and self._wall() - self._saved_wall >= SAVE_PERIOD_S:
            self.save()

    def save(self) -> None:
        """Write the state file atomically (a kill mid-write leaves the previous one)."""
        if self.state_path is None:
            return
        self._saved_wall = self._wall()
        data = {"format": "cap-swarm mavlink signing state 1", "timestamp": self.timestamp,
                "streams": [[*k, v] for k, v in sorted(self.streams.items())]}
        tmp = self.state_path.with_name(self.state_path.name + ".tmp")
        with contextlib.suppress(OSError):
            tmp.write_text(json.dumps(data))
            tmp.replace(self.state_path)

    def _load(self) -> None:
        try:
            data = json.loads(self.state_path.read_text())
        except FileNotFoundError:
            return
        except (OSError, ValueError) as exc:
            raise SigningKeyError(f"signing state file {self.state_path} is unreadable "
                                  f"({exc}); remove it to start afresh") from None
        try:
            saved = int(data["timestamp"])
            streams = {(int(a), int(b), int(c)): int(t) for a, b, c, t in data["streams"]}
        except (KeyError, TypeError, ValueError):
            raise SigningKeyError(f"signing state file {self.state_path} is not a signing "
                                  "state; remove it to start afresh") from None
        self.streams = streams
        self.timestamp = max(self.timestamp, saved + RESTART_AHEAD)
