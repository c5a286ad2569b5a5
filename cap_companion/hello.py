"""Hello record and its binary codec: compact, versioned, length-checked, authenticated.

A hello is what a UAV tells its 1-hop neighbours every hello period: who it is, where it is,
where it goes next, and the pheromone around it (or its whole map). This module is pure: no
sockets, clocks or files, so the companion, the tests and replay share one codec.

Wire format (version 1, little-endian; docs/hello.md has the table):

    magic "CAPH" | version u8 | flags u8 | total length u16 | swarm id u32 | uav id u16 |
    patch rows u16 | patch cols u16 | patch centre ix i16, iy i16 | seq u32 | t_s f64 |
    pos e, n f64 | alt f64 | heading f64 | speed f64 | next wp e, n f64 |
    rows*cols float32 pheromone | [16-byte truncated HMAC-SHA256 over all bytes before it]

Floats travel at full precision: the receiver merges patches by element-wise max and must end
up with exactly what the batch simulator computes, so nothing is quantised.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import operator
import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"CAPH"
VERSION = 1
FLAG_MAC = 0x01  # a truncated HMAC-SHA256 tag follows the payload
FLAG_WHOLE_MAP = 0x02  # the payload is the sender's whole map, not a patch
_KNOWN_FLAGS = FLAG_MAC | FLAG_WHOLE_MAP

# magic, version, flags, total length: enough to reject foreign traffic before anything else.
_PREFIX = struct.Struct("<4sBBH")
_HEADER = struct.Struct("<4sBBHIHHHhhIdddddddd")
HEADER_BYTES = _HEADER.size  # 90
MAC_BYTES = 16  # HMAC-SHA256 truncated to 128 bits, as RFC 4868 does for IPsec
MIN_KEY_BYTES = 16
# Loopback carries 64 KiB datagrams; 60 000 bytes leaves room for IP/UDP headers and still
# holds a whole 60 x 60 map (14 400 payload bytes) with a wide margin.
MAX_DATAGRAM_BYTES = 60_000
PATCH_DTYPE = np.dtype("<f4")

# Plausibility bounds: anything outside is a corrupted or hostile hello, not a UAV.
MAX_ABS_POSITION_M = 1.0e6  # a local ENU frame stops making sense long before 1000 km
MAX_ABS_ALT_M = 1.0e5
MAX_ABS_HEADING_DEG = 360.0  # compass course; 360.0 itself can come out of rounding
MAX_SPEED_M_S = 1000.0
MAX_T_S = 1.0e10  # also admits Unix time if a real flight stamps with it

U16_MAX = 0xFFFF
U32_MAX = 0xFFFF_FFFF
I16_MIN, I16_MAX = -0x8000, 0x7FFF

REASONS = (
    "truncated",  # fewer bytes than the header or the declared length
    "oversized",  # more than MAX_DATAGRAM_BYTES
    "bad_magic",  # not a hello at all
    "bad_version",  # a hello of a codec version this one does not speak
    "bad_flags",  # flag bits this version does not define
    "length_mismatch",  # declared length disagrees with the datagram or with the patch shape
    "foreign_swarm",  # a hello of another swarm sharing the group or port
    "missing_mac",  # a key is configured but the hello carries no tag
    "unexpected_mac",  # the hello carries a tag but no key is configured
    "bad_mac",  # the tag does not match: corrupted, forged or another key
    "bad_shape",  # patch dimensions zero, or a patch that is not odd and square
    "bad_value",  # NaN/inf, pheromone outside [0, 1], absurd position, time, speed, ids
)


class HelloError(ValueError):
    """A hello that cannot be encoded or decoded; `.reason` is one of REASONS."""

    def __init__(self, reason: str, message: str) -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown HelloError reason {reason!r}")
        super().__init__(f"{reason}: {message}")
        self.reason = reason


def _int_field(name: str, value: object, lo: int, hi: int) -> int:
    try:
        number = operator.index(value)  # ints and numpy ints, never floats or bools' cousins
    except TypeError:
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}") from None
    if not lo <= number <= hi:
        raise HelloError("bad_value", f"{name} = {number} outside [{lo}, {hi}]")
    return number


def _float_field(name: str, value: object, lo: float, hi: float) -> float:
    try:
        number = float(value)  # type: ignore[arg-type]
    except OverflowError:
        raise HelloError("bad_value", f"{name} = {value!r} is not a finite float") from None
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}") from None
    if not math.isfinite(number):
        raise HelloError("bad_value", f"{name} is {number}")
    if not lo <= number <= hi:
        raise HelloError("bad_value", f"{name} = {number} outside [{lo}, {hi}]")
    return number


def _pair(name: str, value: object, bound: float) -> tuple[float, float]:
    try:
        items = tuple(value)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError(f"{name} must be a pair of numbers") from None
    if len(items) != 2:
        raise HelloError("bad_shape", f"{name} must have 2 components, got {len(items)}")
    e, n = (_float_field(f"{name}[{i}]", v, -bound, bound) for i, v in enumerate(items))
    return (e, n)


@dataclass(frozen=True, eq=False)
class Hello:
    """One hello. Construction validates everything, so a Hello in hand always encodes.

    `patch` is float32 (S, S), S odd: row = dy from -r (south) to +r (north), column = dx from
    west to east, centred on `patch_center` (cell ix, iy). With `whole_map` it is the sender's
    whole map (H, W) indexed [iy, ix] and `patch_center` carries no meaning. The array is
    copied and made read-only: a record must not change after it was logged or sent.
    """

    uav_id: int
    seq: int  # u32, +1 per hello sent; the first hello of a run has seq 0 (as in the batch)
    t_s: float  # sender's simulated time at sending
    pos_enu_m: tuple[float, float]
    alt_m: float
    heading_deg: float  # compass course over ground
    speed_m_s: float  # ground speed
    next_wp_enu_m: tuple[float, float]
    patch_center: tuple[int, int]
    patch: np.ndarray
    whole_map: bool = False

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "uav_id", _int_field("uav_id", self.uav_id, 0, U16_MAX))
        put(self, "seq", _int_field("seq", self.seq, 0, U32_MAX))
        put(self, "t_s", _float_field("t_s", self.t_s, 0.0, MAX_T_S))
        put(self, "pos_enu_m", _pair("pos_enu_m", self.pos_enu_m, MAX_ABS_POSITION_M))
        put(self, "alt_m", _float_field("alt_m", self.alt_m, -MAX_ABS_ALT_M, MAX_ABS_ALT_M))
        put(self, "heading_deg", _float_field(
            "heading_deg", self.heading_deg, -MAX_ABS_HEADING_DEG, MAX_ABS_HEADING_DEG))
        put(self, "speed_m_s", _float_field("speed_m_s", self.speed_m_s, 0.0, MAX_SPEED_M_S))
        put(self, "next_wp_enu_m",
            _pair("next_wp_enu_m", self.next_wp_enu_m, MAX_ABS_POSITION_M))
        try:
            center = tuple(self.patch_center)
        except TypeError:
            raise TypeError("patch_center must be a pair of integers (ix, iy)") from None
        if len(center) != 2:
            raise HelloError("bad_shape", f"patch_center must be (ix, iy), got {center!r}")
        put(self, "patch_center", (_int_field("patch_center[0]", center[0], I16_MIN, I16_MAX),
                                   _int_field("patch_center[1]", center[1], I16_MIN, I16_MAX)))
        if not isinstance(self.whole_map, bool | np.bool_):
            raise TypeError("whole_map must be a bool")
        put(self, "whole_map", bool(self.whole_map))
        put(self, "patch", _checked_patch(self.patch, self.whole_map))

    @property
    def patch_cells(self) -> int:
        """S of an S x S patch; 0 for a whole map (the convention of HelloParams)."""
        return 0 if self.whole_map else int(self.patch.shape[0])

    def __eq__(self, other: object) -> bool:
        # Bit-exact on the patch: equal records merge to equal maps.
        if not isinstance(other, Hello):
            return NotImplemented
        return (
            (self.uav_id, self.seq, self.t_s, self.pos_enu_m, self.alt_m, self.heading_deg,
             self.speed_m_s, self.next_wp_enu_m, self.patch_center, self.whole_map)
            == (other.uav_id, other.seq, other.t_s, other.pos_enu_m, other.alt_m,
                other.heading_deg, other.speed_m_s, other.next_wp_enu_m, other.patch_center,
                other.whole_map)
            and self.patch.shape == other.patch.shape
            and self.patch.tobytes() == other.patch.tobytes()
        )

    __hash__ = None  # type: ignore[assignment]  # holds an array; equal is not identical


def _checked_patch(patch: object, whole_map: bool) -> np.ndarray:
    arr = np.asarray(patch)
    if arr.dtype != np.float32:
        # Refuse rather than convert: a float64 patch rounded here would no longer be the map.
        raise TypeError(f"patch must be float32 (the map dtype), got {arr.dtype}")
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise HelloError("bad_shape", f"patch must be a non-empty 2-D array, got {arr.shape}")
    rows, cols = arr.shape
    if not whole_map and (rows != cols or rows % 2 == 0):
        raise HelloError("bad_shape", f"a patch must be S x S with S odd, got {rows} x {cols}")
    if rows > U16_MAX or cols > U16_MAX:
        raise HelloError("oversized", f"patch {rows} x {cols} exceeds the u16 dimension fields")
    _check_pheromone(arr)
    out = np.array(arr, dtype=np.float32, order="C", copy=True)
    out.flags.writeable = False
    return out


def _check_pheromone(values: np.ndarray) -> None:
    finite = np.isfinite(values)
    if not finite.all():
        iy, ix = np.argwhere(~finite)[0]
        raise HelloError("bad_value", f"patch[{iy}, {ix}] is {values[iy, ix]}")
    if values.size and not (values.min() >= 0.0 and values.max() <= 1.0):
        bad = (values < 0.0) | (values > 1.0)
        iy, ix = np.argwhere(bad)[0]
        raise HelloError("bad_value", f"patch[{iy}, {ix}] = {values[iy, ix]} outside [0, 1]")


def _check_swarm_id(swarm_id: int) -> int:
    number = operator.index(swarm_id)
    if not 0 <= number <= U32_MAX:
        raise ValueError(f"swarm_id = {number} outside [0, {U32_MAX}]")
    return number


def _check_key(key: bytes | None) -> bytes | None:
    # A configuration mistake, not bad input from the network: plain ValueError/TypeError.
    if key is None:
        return None
    if not isinstance(key, bytes | bytearray):
        raise TypeError(f"key must be bytes or None, got {type(key).__name__}")
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(f"key must be at least {MIN_KEY_BYTES} bytes, got {len(key)}")
    return bytes(key)


def _tag(key: bytes, body: bytes | memoryview) -> bytes:
    return hmac.new(key, body, hashlib.sha256).digest()[:MAC_BYTES]


_V1_FIELDS = ("magic", "version", "flags", "length", "swarm_id", "uav_id", "rows", "cols",
              "cx", "cy", "seq", "t_s", "pos_e", "pos_n", "alt_m", "heading_deg", "speed_m_s",
              "wp_e", "wp_n")


def field_offset(data: bytes, name: str) -> int:
    """Byte offset of header field `name` in a datagram of this codec (for tools and tests
    that edit a field in place); ValueError for an unknown name."""
    if name not in _V1_FIELDS:
        raise ValueError(f"unknown hello header field {name!r}")
    fmt = _HEADER.format[1:]  # without the byte-order mark
    return struct.calcsize("<" + fmt[: _field_chars(fmt, _V1_FIELDS.index(name))])


def _field_chars(fmt: str, index: int) -> int:
    """Characters of a struct format (no counts other than on 's') before field `index`."""
    i = count = 0
    while count < index:
        while fmt[i].isdigit():
            i += 1
        i += 1
        count += 1
    return i


def encoded_size(patch_shape: tuple[int, int], *, authenticated: bool) -> int:
    """Datagram bytes of a hello with a patch of this shape."""
    rows, cols = patch_shape
    return HEADER_BYTES + 4 * rows * cols + (MAC_BYTES if authenticated else 0)


def encode(hello: Hello, *, swarm_id: int, key: bytes | None = None) -> bytes:
    """The datagram for `hello`; tagged with a truncated HMAC-SHA256 when `key` is given.

    Raises HelloError("oversized") when the datagram would exceed MAX_DATAGRAM_BYTES.
    """
    swarm_id = _check_swarm_id(swarm_id)
    key = _check_key(key)
    rows, cols = hello.patch.shape
    total = encoded_size((rows, cols), authenticated=key is not None)
    if total > MAX_DATAGRAM_BYTES:
        raise HelloError(
            "oversized", f"a {rows} x {cols} patch makes {total} bytes > {MAX_DATAGRAM_BYTES}")
    flags = (FLAG_MAC if key is not None else 0) | (FLAG_WHOLE_MAP if hello.whole_map else 0)
    header = _HEADER.pack(
        MAGIC, VERSION, flags, total, swarm_id, hello.uav_id, rows, cols,
        hello.patch_center[0], hello.patch_center[1], hello.seq, hello.t_s,
        hello.pos_enu_m[0], hello.pos_enu_m[1], hello.alt_m, hello.heading_deg,
        hello.speed_m_s, hello.next_wp_enu_m[0], hello.next_wp_enu_m[1],
    )
    body = header + hello.patch.astype(PATCH_DTYPE, copy=False).tobytes()
    return body + _tag(key, body) if key is not None else body


def _framed_fields(view: memoryview, swarm_id: int) -> tuple[int, int, tuple]:
    """(flags, declared length, header fields) of a datagram whose framing is that of a
    hello of this swarm and codec version; HelloError naming the first thing that is not."""
    size = len(view)
    if size > MAX_DATAGRAM_BYTES:
        raise HelloError("oversized", f"{size} bytes > {MAX_DATAGRAM_BYTES}")
    head = bytes(view[: len(MAGIC)])
    if head != MAGIC[: len(head)]:
        raise HelloError("bad_magic", f"starts with {head!r}, not {MAGIC!r}")
    if size < _PREFIX.size:
        raise HelloError("truncated", f"{size} bytes, the fixed prefix alone is {_PREFIX.size}")
    _, version, flags, declared = _PREFIX.unpack_from(view)
    # Version before anything else: a later version may lay the rest out differently.
    if version != VERSION:
        raise HelloError("bad_version", f"version {version}, this codec speaks {VERSION}")
    if flags & ~_KNOWN_FLAGS:
        raise HelloError("bad_flags", f"unknown flag bits 0x{flags & ~_KNOWN_FLAGS:02x}")
    if size < declared:
        raise HelloError("truncated", f"{size} bytes of a declared {declared}")
    if size > declared:
        raise HelloError("length_mismatch", f"{size} bytes but the header declares {declared}")
    if size < HEADER_BYTES:
        raise HelloError("truncated", f"{size} bytes, the header alone is {HEADER_BYTES}")
    fields = _HEADER.unpack_from(view)
    if fields[4] != swarm_id:
        raise HelloError("foreign_swarm", f"swarm {fields[4]}, this is swarm {swarm_id}")
    return flags, declared, fields


@dataclass(frozen=True)
class HelloHeader:
    """Who sent a datagram, and from where: read before the datagram is authenticated or
    checked, so it may only ever be used to discard the hello, never to act on it."""

    uav_id: int
    seq: int
    t_s: float
    pos_enu_m: tuple[float, float]


def peek(data: bytes, *, swarm_id: int) -> HelloHeader | None:
    """The sender fields of a datagram framed as a hello of this swarm, or None when it is
    not one or its time or position is outside what a Hello may hold (NaN, inf, beyond the
    plausibility bounds; then `decode` names the problem).

    A receiver that would drop the hello anyway on these fields (a simulated radio out of
    range) saves decoding, authenticating and validating the rest.
    """
    try:
        _, _, fields = _framed_fields(memoryview(data).cast("B"), _check_swarm_id(swarm_id))
    except HelloError:
        return None
    uav_id, seq, t_s, pe, pn = fields[5], fields[10], fields[11], fields[12], fields[13]
    # The same bounds as a decoded Hello: whatever the caller does with these fields (log
    # them, compare them), they are numbers a Hello could hold.
    if not (0.0 <= t_s <= MAX_T_S and abs(pe) <= MAX_ABS_POSITION_M
            and abs(pn) <= MAX_ABS_POSITION_M):
        return None
    return HelloHeader(uav_id, seq, t_s, (pe, pn))


def decode(data: bytes, *, swarm_id: int, key: bytes | None = None) -> Hello:
    """The Hello in a datagram of swarm `swarm_id`, or HelloError naming why not.

    For any `data` bytes, HelloError is the only exception. With `key`, only hellos carrying
    a valid tag are accepted; without, tagged hellos are refused (a mixed swarm is a
    configuration error that should be loud, not silently half-authenticated).
    """
    swarm_id = _check_swarm_id(swarm_id)
    key = _check_key(key)
    view = memoryview(data).cast("B")
    size = len(view)
    flags, declared, fields = _framed_fields(view, swarm_id)
    (_, _, _, _, _, uav_id, rows, cols, cx, cy, seq, t_s,
     pe, pn, alt_m, heading_deg, speed_m_s, we, wn) = fields
    tagged = bool(flags & FLAG_MAC)
    if key is not None and not tagged:
        raise HelloError("missing_mac", "a key is configured but the hello is not tagged")
    if key is None and tagged:
        raise HelloError("unexpected_mac", "the hello is tagged but no key is configured")
    if key is not None:
        if size < HEADER_BYTES + MAC_BYTES:
            raise HelloError("truncated", f"{size} bytes cannot hold header and tag")
        body_end = size - MAC_BYTES
        # Authenticate before trusting any field past the swarm id.
        if not hmac.compare_digest(_tag(key, view[:body_end]), bytes(view[body_end:])):
            raise HelloError("bad_mac", "authentication tag does not match")
    whole_map = bool(flags & FLAG_WHOLE_MAP)
    if rows < 1 or cols < 1:
        raise HelloError("bad_shape", f"patch {rows} x {cols} is empty")
    if not whole_map and (rows != cols or rows % 2 == 0):
        raise HelloError("bad_shape", f"a patch must be S x S with S odd, got {rows} x {cols}")
    expected = encoded_size((rows, cols), authenticated=tagged)
    if declared != expected:
        raise HelloError(
            "length_mismatch", f"a {rows} x {cols} patch needs {expected} bytes, got {declared}")
    patch = np.frombuffer(view, PATCH_DTYPE, rows * cols, HEADER_BYTES)
    patch = patch.astype(np.float32, copy=False).reshape(rows, cols)
    # Every field is now of the right type; Hello's own checks raise HelloError("bad_value").
    return Hello(
        uav_id=uav_id, seq=seq, t_s=t_s, pos_enu_m=(pe, pn), alt_m=alt_m,
        heading_deg=heading_deg, speed_m_s=speed_m_s, next_wp_enu_m=(we, wn),
        patch_center=(cx, cy), patch=patch, whole_map=whole_map,
    )


class HelloInbox:
    """Decode received datagrams for one UAV, dropping and counting what is not for it.

    `accept(data)` returns the Hello, or None for the UAV's own hello (multicast loops it
    back) and for anything undecodable; `counts` has 'accepted', 'own' and one entry per
    HelloError reason, and `last_error` keeps the latest error for logging.
    """

    def __init__(self, *, swarm_id: int, own_id: int, key: bytes | None = None) -> None:
        self.swarm_id = _check_swarm_id(swarm_id)
        self.own_id = operator.index(own_id)
        if not 0 <= self.own_id <= U16_MAX:
            raise ValueError(f"own_id = {self.own_id} outside [0, {U16_MAX}]")
        self.key = _check_key(key)
        self.counts: dict[str, int] = dict.fromkeys(("accepted", "own", *REASONS), 0)
        self.last_error: HelloError | None = None

    def accept(self, data: bytes) -> Hello | None:
        try:
            hello = decode(data, swarm_id=self.swarm_id, key=self.key)
        except HelloError as exc:
            self.counts[exc.reason] += 1
            self.last_error = exc
            return None
        if hello.uav_id == self.own_id:
            self.counts["own"] += 1
            return None
        self.counts["accepted"] += 1
        return hello

    def peek(self, data: bytes) -> HelloHeader | None:
        """The unauthenticated sender fields of another UAV's hello (see `peek`), for
        discarding it early; None when `accept` has to look at it (its own hellos too)."""
        head = peek(data, swarm_id=self.swarm_id)
        return head if head is not None and head.uav_id != self.own_id else None

    @property
    def dropped(self) -> int:
        """Datagrams refused by the codec (own hellos are not counted as dropped)."""
        return sum(self.counts[r] for r in REASONS)
