"""MAVLink 2 framing and signing for everything the simulator sends.

Telemetry is the hot path (tens of vehicles x several messages x the speedup), so stream
messages are packed straight from pymavlink's per-message struct layout and CRC extra
instead of building a pymavlink message object first; rarer replies go through pymavlink's
own payload packing. Both end in `Framer.frame`, which owns the sequence number and signs
when a key is set (MAVLink 2 signing, mavlink_vocab/signing.py: link id, 48-bit timestamp in
10 us units since 2015-01-01, first 6 bytes of SHA-256 over key + frame).
"""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.signing import SigningState

try:  # pymavlink itself prefers fastcrc when it is installed
    import fastcrc

    def _crc16(data: bytes) -> int:
        return fastcrc.crc16.mcrf4xx(data)
except ImportError:  # pragma: no cover - fallback for environments without fastcrc
    def _crc16(data: bytes) -> int:
        return mavlink.x25crc(data).crc

MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")

# A MAVLink object used only to let pymavlink pack payloads (never sends, never signs).
_PAYLOAD_PACKER = mavlink.MAVLink(None, 0, 0)


class Framer:
    """Builds complete MAVLink 2 frames from one system/component."""

    def __init__(self, sysid: int, compid: int = 1,
                 signing: SigningState | bytes | None = None, link_id: int = 0) -> None:
        # One SigningState per vehicle, shared with the vehicle's incoming links: one
        # timestamp for what it sends and what it accepts, as ArduPilot keeps it.
        self.signing = SigningState(signing) if isinstance(signing, bytes) else signing
        self.sysid = sysid
        self.compid = compid
        self.seq = 0
        self.link_id = link_id

    def frame(self, msg_id: int, crc_extra: int, payload: bytes) -> bytes:
        # MAVLink 2 drops trailing zero bytes of the payload (at least one byte stays).
        body = payload.rstrip(b"\0") or b"\0"
        flags = IFLAG_SIGNED if self.signing is not None else 0
        header = _HEADER.pack(MAGIC_V2, len(body), flags, 0, self.seq, self.sysid,
                              self.compid, msg_id & 0xFFFF, msg_id >> 16)
        self.seq = (self.seq + 1) & 0xFF
        crc = _crc16(header[1:] + body + bytes((crc_extra,)))
        frame = header + body + _CRC.pack(crc)
        if self.signing is not None:
            frame += self.signing.sign(frame, self.link_id)
        return frame

    def pack(self, msg_class: type, *wire_values: object) -> bytes:
        """Frame a message from its field values in wire (struct) order."""
        return self.frame(msg_class.id, msg_class.crc_extra, msg_class.unpacker.pack(*wire_values))

    def message(self, msg: mavlink.MAVLink_message) -> bytes:
        """Frame any pymavlink message object."""
        raw = msg.pack(_PAYLOAD_PACKER)
        return self.frame(msg.get_msgId(), msg.crc_extra, raw[10:-2])


def statustext_chunks(text: str, limit: int = 50) -> list[bytes]:
    """STATUSTEXT pieces of at most 50 bytes (MAVLink 2 id/chunk_seq join longer texts)."""
    raw = text.encode("utf-8", "replace")
    return [raw[k:k + limit] for k in range(0, max(len(raw), 1), limit)]
