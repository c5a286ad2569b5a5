"""Hello record and its binary codec: compact, versioned, length-checked, authenticated.

A hello is what a UAV tells its 1-hop neighbours every hello period: who it is, where it is,
where it goes next, and the pheromone around it (or its whole map). This module is pure: no
sockets, clocks or files, so the companion, the tests and replay share one codec.

Wire format (little-endian; docs/hello.md has the tables). Version 2, what companions send:

    magic "CAPH" | version u8 = 2 | flags u8 | total length u16 | swarm id u32 |
    run epoch u64 | sender session u32 | uav id u16 |
    patch rows u16 | patch cols u16 | patch centre ix i16, iy i16 | seq u32 | t_s f64 |
    pos e, n f64 | alt f64 | heading f64 | speed f64 | next wp e, n f64 |
    rows*cols float32 pheromone |
    [16-byte truncated HMAC-SHA256 (shared key) or 64-byte Ed25519 signature (the sender's
     own key), over all bytes before it]

Version 1 is the same without epoch and session (and without signatures); it is still read,
so tools and old logs keep working, and a receiver's gate refuses it for having no epoch.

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
VERSION = 2  # what encode writes for a Hello with an epoch
VERSION_1 = 1  # no epoch, no session: still decoded
FLAG_MAC = 0x01  # a truncated HMAC-SHA256 tag follows the payload
FLAG_WHOLE_MAP = 0x02  # the payload is the sender's whole map, not a patch
FLAG_SIGNED = 0x04  # version 2: an Ed25519 signature by the sender follows the payload
_KNOWN_FLAGS = {VERSION_1: FLAG_MAC | FLAG_WHOLE_MAP,
                VERSION: FLAG_MAC | FLAG_WHOLE_MAP | FLAG_SIGNED}

# magic, version, flags, total length: enough to reject foreign traffic before anything else.
_PREFIX = struct.Struct("<4sBBH")
_HEADER_V1 = struct.Struct("<4sBBHIHHHhhIdddddddd")
_HEADER_V2 = struct.Struct("<4sBBHIQIHHHhhIdddddddd")
_HEADERS = {VERSION_1: _HEADER_V1, VERSION: _HEADER_V2}
HEADER_V1_BYTES = _HEADER_V1.size  # 90
HEADER_BYTES = _HEADER_V2.size  # 102
MAC_BYTES = 16  # HMAC-SHA256 truncated to 128 bits, as RFC 4868 does for IPsec
SIGNATURE_BYTES = 64  # Ed25519 (RFC 8032)
ED25519_KEY_BYTES = 32  # raw private (seed) and public keys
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
U64_MAX = 0xFFFF_FFFF_FFFF_FFFF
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
    "unknown_sender",  # signed by a uav id the swarm has no public key for
    "bad_signature",  # the Ed25519 signature is not the claimed sender's: forged or corrupted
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
    # Version 2: the run this hello belongs to (None: a version-1 hello, which has none) and
    # the sender process's session (random per companion start): replay rules per sender.
    epoch: int | None = None
    session: int = 0

    def __post_init__(self) -> None:
        put = object.__setattr__
        if self.epoch is not None:
            put(self, "epoch", _int_field("epoch", self.epoch, 0, U64_MAX))
        put(self, "session", _int_field("session", self.session, 0, U32_MAX))
        if self.epoch is None and self.session:
            raise HelloError("bad_value", "a session needs an epoch (version 2)")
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
             self.speed_m_s, self.next_wp_enu_m, self.patch_center, self.whole_map,
             self.epoch, self.session)
            == (other.uav_id, other.seq, other.t_s, other.pos_enu_m, other.alt_m,
                other.heading_deg, other.speed_m_s, other.next_wp_enu_m, other.patch_center,
                other.whole_map, other.epoch, other.session)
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


_FIELDS = {
    VERSION_1: ("magic", "version", "flags", "length", "swarm_id", "uav_id", "rows", "cols",
                "cx", "cy", "seq", "t_s", "pos_e", "pos_n", "alt_m", "heading_deg",
                "speed_m_s", "wp_e", "wp_n"),
    VERSION: ("magic", "version", "flags", "length", "swarm_id", "epoch", "session", "uav_id",
              "rows", "cols", "cx", "cy", "seq", "t_s", "pos_e", "pos_n", "alt_m",
              "heading_deg", "speed_m_s", "wp_e", "wp_n"),
}


def field_offset(data: bytes, name: str) -> int:
    """Byte offset of header field `name` in datagram `data` (of its version: 2 unless the
    version byte says 1), for tools and tests that edit a field in place."""
    version = data[4] if len(data) > 4 and data[4] in _FIELDS else VERSION
    names = _FIELDS[version]
    if name not in names:
        raise ValueError(f"no hello header field {name!r} in version {version}")
    fmt = _HEADERS[version].format.lstrip("<")
    # Every field is one format character but the magic ("4s").
    index = names.index(name)
    return 0 if index == 0 else 4 + struct.calcsize("<" + fmt[2:index + 1])


class SwarmKeys:
    """Ed25519 identities of a swarm: the public key of every UAV (index = uav id) and, for
    a sender, its own private key. A node holding its private key can sign only as itself:
    `encode` refuses to sign a hello of another id, and receivers check a signature against
    the public key of the id it claims.
    """

    def __init__(self, public_keys: list[bytes] | tuple[bytes, ...],
                 private_key: bytes | None = None, own_id: int | None = None) -> None:
        from cryptography.hazmat.primitives.asymmetric import ed25519

        self._verifiers = []
        for i, raw in enumerate(public_keys):
            if not isinstance(raw, bytes | bytearray) or len(raw) != ED25519_KEY_BYTES:
                raise ValueError(f"public key of UAV {i} must be {ED25519_KEY_BYTES} bytes")
            self._verifiers.append(ed25519.Ed25519PublicKey.from_public_bytes(bytes(raw)))
        self.public_keys = tuple(bytes(k) for k in public_keys)
        self._signer = None
        self.own_id = own_id
        if private_key is not None:
            if own_id is None or not 0 <= own_id < len(self.public_keys):
                raise ValueError(f"own_id {own_id} has no public key among "
                                 f"{len(self.public_keys)}")
            if len(private_key) != ED25519_KEY_BYTES:
                raise ValueError(f"a private key is {ED25519_KEY_BYTES} bytes, got "
                                 f"{len(private_key)}")
            self._signer = ed25519.Ed25519PrivateKey.from_private_bytes(bytes(private_key))
            if public_key_of(private_key) != self.public_keys[own_id]:
                raise ValueError(f"the private key is not UAV {own_id}'s: its public key "
                                 f"differs from public key {own_id} of the swarm")

    def sign(self, uav_id: int, body: bytes) -> bytes:
        if self._signer is None or uav_id != self.own_id:
            raise ValueError(f"this node holds the key of UAV {self.own_id}, not of {uav_id}: "
                             "it can sign only as itself")
        return self._signer.sign(body)

    def verify(self, uav_id: int, body: bytes | memoryview, signature: bytes) -> str | None:
        """None when `signature` is UAV `uav_id`'s over `body`, else the HelloError reason."""
        from cryptography.exceptions import InvalidSignature

        if not 0 <= uav_id < len(self._verifiers):
            return "unknown_sender"
        try:
            self._verifiers[uav_id].verify(signature, bytes(body))
        except InvalidSignature:
            return "bad_signature"
        return None


def generate_private_key() -> bytes:
    """A new raw Ed25519 private key (32 bytes)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    return ed25519.Ed25519PrivateKey.generate().private_bytes(
        serialization.Encoding.Raw, serialization.PrivateFormat.Raw,
        serialization.NoEncryption())


def public_key_of(private_key: bytes) -> bytes:
    """The raw public key (32 bytes) of a raw Ed25519 private key."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    return ed25519.Ed25519PrivateKey.from_private_bytes(bytes(private_key)).public_key(
    ).public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def encoded_size(patch_shape: tuple[int, int], *, authenticated: bool = False,
                 version: int = VERSION_1, signed: bool = False) -> int:
    """Datagram bytes of a hello with a patch of this shape (version 1 by default, as
    before versions existed; a tagged or signed one with `authenticated` / `signed`)."""
    rows, cols = patch_shape
    tag = SIGNATURE_BYTES if signed else (MAC_BYTES if authenticated else 0)
    return _HEADERS[version].size + 4 * rows * cols + tag


def encode(hello: Hello, *, swarm_id: int, key: bytes | None = None,
           keys: SwarmKeys | None = None) -> bytes:
    """The datagram for `hello`: version 2 when it carries an epoch, else version 1; tagged
    with a truncated HMAC-SHA256 when `key` is given, signed by the sender's Ed25519 key when
    `keys` is (version 2 only; ValueError when `keys` holds another UAV's key).

    Raises HelloError("oversized") when the datagram would exceed MAX_DATAGRAM_BYTES.
    """
    swarm_id = _check_swarm_id(swarm_id)
    key = _check_key(key)
    if key is not None and keys is not None:
        raise ValueError("a hello is either HMAC-tagged (key) or signed (keys), not both")
    version = VERSION if hello.epoch is not None else VERSION_1
    if keys is not None and version == VERSION_1:
        raise ValueError("only version-2 hellos (with an epoch) are signed")
    rows, cols = hello.patch.shape
    total = encoded_size((rows, cols), authenticated=key is not None, version=version,
                         signed=keys is not None)
    if total > MAX_DATAGRAM_BYTES:
        raise HelloError(
            "oversized", f"a {rows} x {cols} patch makes {total} bytes > {MAX_DATAGRAM_BYTES}")
    flags = ((FLAG_MAC if key is not None else 0) | (FLAG_SIGNED if keys is not None else 0)
             | (FLAG_WHOLE_MAP if hello.whole_map else 0))
    ids = ((swarm_id, hello.epoch, hello.session, hello.uav_id) if version == VERSION
           else (swarm_id, hello.uav_id))
    header = _HEADERS[version].pack(
        MAGIC, version, flags, total, *ids, rows, cols,
        hello.patch_center[0], hello.patch_center[1], hello.seq, hello.t_s,
        hello.pos_enu_m[0], hello.pos_enu_m[1], hello.alt_m, hello.heading_deg,
        hello.speed_m_s, hello.next_wp_enu_m[0], hello.next_wp_enu_m[1],
    )
    body = header + hello.patch.astype(PATCH_DTYPE, copy=False).tobytes()
    if keys is not None:
        return body + keys.sign(hello.uav_id, body)
    return body + _tag(key, body) if key is not None else body


@dataclass(frozen=True)
class _Frame:
    """The header of a well-framed datagram of this swarm, as read (nothing checked but the
    framing): the same fields whatever the version."""

    version: int
    flags: int
    declared: int
    header_bytes: int
    epoch: int | None
    session: int
    uav_id: int
    rows: int
    cols: int
    cx: int
    cy: int
    seq: int
    t_s: float
    pe: float
    pn: float
    alt_m: float
    heading_deg: float
    speed_m_s: float
    we: float
    wn: float


def _frame(view: memoryview, swarm_id: int) -> _Frame:
    """The header of a datagram whose framing is that of a hello of this swarm and a codec
    version this one reads; HelloError naming the first thing that is not. Constant work:
    nothing past the header is read."""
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
    layout = _HEADERS.get(version)
    if layout is None:
        raise HelloError("bad_version", f"version {version}, this codec reads "
                         f"{sorted(_HEADERS)}")
    if flags & ~_KNOWN_FLAGS[version]:
        raise HelloError("bad_flags",
                         f"unknown flag bits 0x{flags & ~_KNOWN_FLAGS[version]:02x}")
    if flags & FLAG_MAC and flags & FLAG_SIGNED:
        raise HelloError("bad_flags", "both an HMAC tag and a signature")
    if size < declared:
        raise HelloError("truncated", f"{size} bytes of a declared {declared}")
    if size > declared:
        raise HelloError("length_mismatch", f"{size} bytes but the header declares {declared}")
    if size < layout.size:
        raise HelloError("truncated", f"{size} bytes, the header alone is {layout.size}")
    fields = layout.unpack_from(view)
    if fields[4] != swarm_id:
        raise HelloError("foreign_swarm", f"swarm {fields[4]}, this is swarm {swarm_id}")
    if version == VERSION_1:
        epoch, session, rest = None, 0, fields[5:]
    else:
        epoch, session, rest = fields[5], fields[6], fields[7:]
    return _Frame(version, flags, declared, layout.size, epoch, session, *rest)


@dataclass(frozen=True)
class HelloHeader:
    """Who sent a datagram, and from where: read before the datagram is authenticated or
    checked (only the bounds a Hello enforces on these fields), so it may only ever be used
    to discard the hello, never to act on it."""

    uav_id: int
    seq: int
    t_s: float
    pos_enu_m: tuple[float, float]
    epoch: int | None = None  # None: version 1
    session: int = 0
    patch_shape: tuple[int, int] = (0, 0)
    flags: int = 0


def peek(data: bytes, *, swarm_id: int) -> HelloHeader | None:
    """The sender fields of a datagram framed as a hello of this swarm, or None when it is
    not one or its time or position is outside what a Hello may hold (NaN, inf, beyond the
    plausibility bounds; then `decode` names the problem). Constant work per datagram.

    A receiver that would drop the hello anyway on these fields (a simulated radio out of
    range, a stale time) saves decoding, authenticating and validating the rest.
    """
    try:
        f = _frame(memoryview(data).cast("B"), _check_swarm_id(swarm_id))
    except HelloError:
        return None
    # The same bounds as a decoded Hello: whatever the caller does with these fields (log
    # them, compare them), they are numbers a Hello could hold.
    if not (0.0 <= f.t_s <= MAX_T_S and abs(f.pe) <= MAX_ABS_POSITION_M
            and abs(f.pn) <= MAX_ABS_POSITION_M):
        return None
    return HelloHeader(f.uav_id, f.seq, f.t_s, (f.pe, f.pn), f.epoch, f.session,
                       (f.rows, f.cols), f.flags)


def frame_error(data: bytes, *, swarm_id: int) -> HelloError | None:
    """Why `data` is not a well-framed hello of this swarm with a time and position a Hello
    may hold (what `peek` refused), or None. Constant work: nothing is authenticated."""
    try:
        f = _frame(memoryview(data).cast("B"), _check_swarm_id(swarm_id))
    except HelloError as exc:
        return exc
    for name, value, bound in (("t_s", f.t_s, None), ("pos_enu_m[0]", f.pe, MAX_ABS_POSITION_M),
                               ("pos_enu_m[1]", f.pn, MAX_ABS_POSITION_M)):
        ok = (0.0 <= value <= MAX_T_S) if bound is None else abs(value) <= bound
        if not ok:
            return HelloError("bad_value", f"{name} = {value} outside its bounds")
    return None


def decode(data: bytes, *, swarm_id: int, key: bytes | None = None,
           keys: SwarmKeys | None = None) -> Hello:
    """The Hello in a datagram of swarm `swarm_id`, or HelloError naming why not.

    For any `data` bytes, HelloError is the only exception. With `key`, only hellos carrying
    a valid HMAC tag are accepted; with `keys`, only version-2 hellos signed by the UAV they
    name; without either, tagged or signed hellos are refused (a mixed swarm is a
    configuration error that should be loud, not silently half-authenticated).
    """
    swarm_id = _check_swarm_id(swarm_id)
    key = _check_key(key)
    if key is not None and keys is not None:
        raise ValueError("decode with an HMAC key or with swarm keys, not both")
    view = memoryview(data).cast("B")
    size = len(view)
    f = _frame(view, swarm_id)
    tagged, signed = bool(f.flags & FLAG_MAC), bool(f.flags & FLAG_SIGNED)
    want_tag, want_sig = key is not None, keys is not None
    if (want_tag and not tagged) or (want_sig and not signed):
        raise HelloError("missing_mac", "the swarm authenticates hellos; this one is "
                         f"{'signed' if signed else 'tagged' if tagged else 'neither'}")
    if (tagged and not want_tag) or (signed and not want_sig):
        raise HelloError("unexpected_mac", f"the hello is {'signed' if signed else 'tagged'}"
                         " but the receiver is not configured for it")
    trailer = SIGNATURE_BYTES if signed else MAC_BYTES if tagged else 0
    if size < f.header_bytes + trailer:
        raise HelloError("truncated", f"{size} bytes cannot hold header and tag")
    body_end = size - trailer
    # Authenticate before trusting any field past the swarm id.
    if tagged and not hmac.compare_digest(_tag(key, view[:body_end]), bytes(view[body_end:])):
        raise HelloError("bad_mac", "authentication tag does not match")
    if signed:
        why = keys.verify(f.uav_id, view[:body_end], bytes(view[body_end:]))
        if why is not None:
            raise HelloError(why, f"signature is not UAV {f.uav_id}'s")
    whole_map = bool(f.flags & FLAG_WHOLE_MAP)
    rows, cols = f.rows, f.cols
    if rows < 1 or cols < 1:
        raise HelloError("bad_shape", f"patch {rows} x {cols} is empty")
    if not whole_map and (rows != cols or rows % 2 == 0):
        raise HelloError("bad_shape", f"a patch must be S x S with S odd, got {rows} x {cols}")
    expected = encoded_size((rows, cols), authenticated=tagged, version=f.version,
                            signed=signed)
    if f.declared != expected:
        raise HelloError(
            "length_mismatch", f"a {rows} x {cols} patch needs {expected} bytes, got "
            f"{f.declared}")
    patch = np.frombuffer(view, PATCH_DTYPE, rows * cols, f.header_bytes)
    patch = patch.astype(np.float32, copy=False).reshape(rows, cols)
    # Every field is now of the right type; Hello's own checks raise HelloError("bad_value").
    return Hello(
        uav_id=f.uav_id, seq=f.seq, t_s=f.t_s, pos_enu_m=(f.pe, f.pn), alt_m=f.alt_m,
        heading_deg=f.heading_deg, speed_m_s=f.speed_m_s, next_wp_enu_m=(f.we, f.wn),
        patch_center=(f.cx, f.cy), patch=patch, whole_map=whole_map, epoch=f.epoch,
        session=f.session,
    )


class HelloInbox:
    """Decode received datagrams for one UAV, dropping and counting what is not for it.

    `accept(data)` returns the Hello, or None for the UAV's own hello (multicast loops it
    back) and for anything undecodable; `counts` has 'accepted', 'own' and one entry per
    HelloError reason, and `last_error` keeps the latest error for logging.
    """

    def __init__(self, *, swarm_id: int, own_id: int, key: bytes | None = None,
                 keys: SwarmKeys | None = None) -> None:
        self.swarm_id = _check_swarm_id(swarm_id)
        self.own_id = operator.index(own_id)
        if not 0 <= self.own_id <= U16_MAX:
            raise ValueError(f"own_id = {self.own_id} outside [0, {U16_MAX}]")
        self.key = _check_key(key)
        if self.key is not None and keys is not None:
            raise ValueError("an inbox checks an HMAC key or swarm keys, not both")
        self.keys = keys
        self.counts: dict[str, int] = dict.fromkeys(("accepted", "own", *REASONS), 0)
        self.last_error: HelloError | None = None

    def accept(self, data: bytes) -> Hello | None:
        try:
            hello = decode(data, swarm_id=self.swarm_id, key=self.key, keys=self.keys)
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
