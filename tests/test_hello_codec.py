"""Hello record and codec: bit-exact round trips, every rejection reason, fuzzed decode."""

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cap_companion import hello as codec
from cap_companion.hello import (
    HEADER_V1_BYTES,
    MAC_BYTES,
    MAX_DATAGRAM_BYTES,
    REASONS,
    Hello,
    HelloError,
    HelloInbox,
    decode,
    encode,
)

SWARM = 0xC0FFEE
KEY = bytes(range(32))

# Float32 values that a lossy codec would change: subnormals, the largest value below 1,
# signed zero, and arbitrary mantissas.
TRICKY = np.array(
    [0.0, -0.0, 1.0, np.nextafter(np.float32(1), np.float32(0)), np.float32(1e-45),
     np.float32(1.17549435e-38), np.float32(2.0**-80), np.float32(0.1), np.float32(1 / 3)],
    np.float32,
)


def make_hello(patch: np.ndarray | None = None, *, whole_map: bool = False, **kw) -> Hello:
    if patch is None:
        rng = np.random.default_rng(1)
        patch = rng.random((5, 5), dtype=np.float32)
    fields = dict(
        uav_id=7, seq=41, t_s=1234.5, pos_enu_m=(3012.25, 812.0), alt_m=120.0,
        heading_deg=44.9, speed_m_s=20.3, next_wp_enu_m=(3050.0, 850.0),
        patch_center=(30, 8), patch=patch, whole_map=whole_map,
    )
    fields.update(kw)
    return Hello(**fields)


def raw_packet(*, key: bytes | None = None, version: int = codec.VERSION_1,
               flags: int | None = None,
               swarm: int = SWARM, uav_id: int = 7, rows: int = 3, cols: int = 3,
               center: tuple[int, int] = (1, 2), seq: int = 5, t_s: float = 10.0,
               pos: tuple[float, float] = (100.0, 200.0), alt: float = 100.0,
               heading: float = 90.0, speed: float = 20.0, wp: tuple[float, float] = (1.0, 2.0),
               payload: np.ndarray | None = None, length: int | None = None) -> bytes:
    """A datagram laid out by hand, to reach checks that encode() never lets through."""
    if payload is None:
        payload = np.zeros(rows * cols, np.float32)
    body_payload = np.asarray(payload, "<f4").tobytes()
    if flags is None:
        flags = codec.FLAG_MAC if key is not None else 0
    total = HEADER_V1_BYTES + len(body_payload) + (MAC_BYTES if key is not None else 0)
    header = struct.pack(
        "<4sBBHIHHHhhIdddddddd", codec.MAGIC, version, flags,
        total if length is None else length, swarm, uav_id, rows, cols, *center, seq, t_s,
        *pos, alt, heading, speed, *wp,
    )
    body = header + body_payload
    return body + codec._tag(key, body) if key is not None else body


# --- round trips --------------------------------------------------------------------------


@pytest.mark.parametrize("key", [None, KEY])
def test_round_trip_patch_is_bit_exact(key):
    patch = np.resize(TRICKY, (5, 5)).astype(np.float32)
    hello = make_hello(patch)
    data = encode(hello, swarm_id=SWARM, key=key)
    assert len(data) == HEADER_V1_BYTES + 100 + (MAC_BYTES if key else 0)
    back = decode(data, swarm_id=SWARM, key=key)
    assert back == hello
    assert back.patch.dtype == np.float32
    assert back.patch.tobytes() == patch.tobytes()  # -0.0 and subnormals survive
    assert back.t_s == 1234.5 and back.heading_deg == 44.9 and back.speed_m_s == 20.3
    assert back.whole_map is False and back.patch_cells == 5


def test_round_trip_whole_60x60_map_fits_a_datagram():
    rng = np.random.default_rng(2)
    whole = rng.random((60, 60), dtype=np.float32)
    whole[0, :9] = TRICKY
    hello = make_hello(whole, whole_map=True, patch_center=(0, 0))
    data = encode(hello, swarm_id=SWARM, key=KEY)
    assert len(data) == HEADER_V1_BYTES + 60 * 60 * 4 + MAC_BYTES < MAX_DATAGRAM_BYTES
    back = decode(data, swarm_id=SWARM, key=KEY)
    assert back == hello and back.whole_map and back.patch_cells == 0
    assert back.patch.tobytes() == whole.tobytes()


def test_whole_map_may_be_any_rectangle_but_a_patch_must_be_odd_square():
    rect = np.zeros((4, 7), np.float32)
    assert decode(encode(make_hello(rect, whole_map=True), swarm_id=1), swarm_id=1).patch.shape \
        == (4, 7)
    with pytest.raises(HelloError) as err:
        make_hello(rect)
    assert err.value.reason == "bad_shape"


def test_patch_of_one_cell_round_trips():
    hello = make_hello(np.ones((1, 1), np.float32))
    assert decode(encode(hello, swarm_id=0), swarm_id=0) == hello


finite_m = st.floats(-codec.MAX_ABS_POSITION_M, codec.MAX_ABS_POSITION_M, allow_nan=False)
pheromone = st.floats(0.0, 1.0, width=32, allow_subnormal=True)


@st.composite
def hellos(draw):
    whole = draw(st.booleans())
    if whole:
        shape = (draw(st.integers(1, 12)), draw(st.integers(1, 12)))
    else:
        s = draw(st.sampled_from([1, 3, 5, 7, 9]))
        shape = (s, s)
    patch = draw(hnp.arrays(np.float32, shape, elements=pheromone))
    return Hello(
        uav_id=draw(st.integers(0, codec.U16_MAX)), seq=draw(st.integers(0, codec.U32_MAX)),
        t_s=draw(st.floats(0.0, codec.MAX_T_S)), pos_enu_m=(draw(finite_m), draw(finite_m)),
        alt_m=draw(st.floats(-codec.MAX_ABS_ALT_M, codec.MAX_ABS_ALT_M)),
        heading_deg=draw(st.floats(-360.0, 360.0)), speed_m_s=draw(st.floats(0.0, 1000.0)),
        next_wp_enu_m=(draw(finite_m), draw(finite_m)),
        patch_center=(draw(st.integers(codec.I16_MIN, codec.I16_MAX)),
                      draw(st.integers(codec.I16_MIN, codec.I16_MAX))),
        patch=patch, whole_map=whole,
    )


@settings(max_examples=200, deadline=None)
@given(hello=hellos(), swarm=st.integers(0, codec.U32_MAX), keyed=st.booleans())
def test_any_valid_hello_round_trips_exactly(hello, swarm, keyed):
    key = KEY if keyed else None
    assert decode(encode(hello, swarm_id=swarm, key=key), swarm_id=swarm, key=key) == hello


# --- rejection reasons --------------------------------------------------------------------


def _flip(data: bytes, index: int) -> bytes:
    b = bytearray(data)
    b[index] ^= 0x01
    return bytes(b)


GOOD = encode(make_hello(), swarm_id=SWARM)
# Ed25519 identities of a swarm of 10: node 7 holds its own private key only.
PRIVATE = [codec.generate_private_key() for _ in range(10)]
PUBLIC = [codec.public_key_of(k) for k in PRIVATE]
KEYS7 = codec.SwarmKeys(PUBLIC, PRIVATE[7], own_id=7)
VERIFY = codec.SwarmKeys(PUBLIC)  # what every receiver holds
SIGNED = encode(make_hello(epoch=99, session=3), swarm_id=SWARM, keys=KEYS7)
GOOD_KEYED = encode(make_hello(), swarm_id=SWARM, key=KEY)
NAN_PATCH = np.zeros(9, np.float32)
NAN_PATCH[4] = np.nan

# reason -> list of (datagram, decode key); every reason must be reachable from the network.
CASES = {
    "truncated": [(GOOD[:-1], None), (GOOD[:5], None), (b"", None), (GOOD_KEYED[:-3], KEY),
                  (raw_packet(length=HEADER_V1_BYTES - 2)[: HEADER_V1_BYTES - 2], None)],
    "oversized": [(codec.MAGIC + bytes(MAX_DATAGRAM_BYTES), None)],
    "bad_magic": [(b"XAPH" + GOOD[4:], None), (b"\x00", None), (b"GET / HTTP/1.1\r\n", None)],
    "bad_version": [(raw_packet(version=3), None), (raw_packet(version=0), None)],
    "bad_flags": [(raw_packet(flags=0x80), None)],
    "length_mismatch": [(GOOD + b"\x00", None), (raw_packet(rows=5, cols=5, payload=np.zeros(9)),
                                                 None)],
    "foreign_swarm": [(encode(make_hello(), swarm_id=SWARM + 1), None)],
    "missing_mac": [(GOOD, KEY)],
    "unexpected_mac": [(GOOD_KEYED, None)],
    "bad_mac": [(_flip(GOOD_KEYED, HEADER_V1_BYTES + 3), KEY), (_flip(GOOD_KEYED, -1), KEY),
                (encode(make_hello(), swarm_id=SWARM, key=b"another key, 16+ bytes"), KEY)],
    "unknown_sender": [(encode(make_hello(uav_id=12, epoch=1), swarm_id=SWARM,
                               keys=codec.SwarmKeys([*PUBLIC, *PUBLIC[:3]], PRIVATE[2], 12)),
                        VERIFY)],
    "bad_signature": [(_flip(SIGNED, 40), VERIFY), (_flip(SIGNED, -1), VERIFY),
                      # UAV 7's key signing a hello that claims to be UAV 3's
                      (SIGNED[:codec.field_offset(SIGNED, "uav_id")] + struct.pack("<H", 3)
                       + SIGNED[codec.field_offset(SIGNED, "uav_id") + 2:], VERIFY)],
    "bad_shape": [(raw_packet(rows=4, cols=4), None), (raw_packet(rows=3, cols=5), None),
                  (raw_packet(rows=0, cols=0), None)],
    "bad_value": [
        (raw_packet(payload=NAN_PATCH), None),
        (raw_packet(payload=np.full(9, np.inf)), None),
        (raw_packet(payload=np.full(9, -0.5)), None),
        (raw_packet(payload=np.full(9, 1.0000001)), None),
        (raw_packet(pos=(np.nan, 0.0)), None),
        (raw_packet(pos=(2.0e6, 0.0)), None),
        (raw_packet(wp=(0.0, -np.inf)), None),
        (raw_packet(heading=400.0), None),
        (raw_packet(speed=-1.0), None),
        (raw_packet(t_s=-5.0), None),
        (raw_packet(alt=1e9), None),
        # Authenticated does not mean sane: a buggy sender with the key is refused too.
        (raw_packet(key=KEY, payload=np.full(9, 2.0)), KEY),
    ],
}


def test_every_reason_has_a_case():
    assert set(CASES) == set(REASONS)


@pytest.mark.parametrize(
    ("reason", "data", "key"),
    [(reason, data, key) for reason, cases in CASES.items() for data, key in cases],
)
def test_decode_names_the_reason(reason, data, key):
    auth = {"keys": key} if isinstance(key, codec.SwarmKeys) else {"key": key}
    with pytest.raises(HelloError) as err:
        decode(data, swarm_id=SWARM, **auth)
    assert err.value.reason == reason
    assert str(err.value).startswith(reason + ":")


def test_version_2_round_trip_carries_epoch_and_session_signed_or_tagged_or_not():
    hello = make_hello(epoch=2**64 - 1, session=2**32 - 1)
    for auth, extra in (({}, 0), ({"key": KEY}, MAC_BYTES), ({"keys": KEYS7}, 64)):
        data = encode(hello, swarm_id=SWARM, **auth)
        assert data[4] == codec.VERSION == 2
        assert len(data) == codec.HEADER_BYTES + 100 + extra
        back = decode(data, swarm_id=SWARM, **({"keys": VERIFY} if "keys" in auth else auth))
        assert back == hello and back.epoch == 2**64 - 1 and back.session == 2**32 - 1
    # Version 1 is still read: no epoch, no session.
    assert decode(GOOD, swarm_id=SWARM).epoch is None


def test_a_node_signs_only_as_itself():
    with pytest.raises(ValueError, match="only as itself"):
        encode(make_hello(uav_id=3, epoch=1), swarm_id=SWARM, keys=KEYS7)
    with pytest.raises(ValueError, match="not UAV 4's"):
        codec.SwarmKeys(PUBLIC, PRIVATE[7], own_id=4)
    # A signed hello is refused by a receiver without keys, and a plain one by one with.
    with pytest.raises(HelloError, match="unexpected_mac"):
        decode(SIGNED, swarm_id=SWARM)
    with pytest.raises(HelloError, match="missing_mac"):
        decode(encode(make_hello(epoch=1), swarm_id=SWARM), swarm_id=SWARM, keys=VERIFY)
    with pytest.raises(HelloError, match="missing_mac"):
        decode(encode(make_hello(epoch=1), swarm_id=SWARM, key=KEY), swarm_id=SWARM,
               keys=VERIFY)


def test_raw_packet_helper_builds_valid_hellos():
    # So the cases above fail for the one field they change, not for the layout.
    assert decode(raw_packet(), swarm_id=SWARM).uav_id == 7
    assert decode(raw_packet(key=KEY), swarm_id=SWARM, key=KEY).seq == 5


def test_encode_refuses_an_oversized_hello():
    big = make_hello(np.zeros((123, 123), np.float32), whole_map=True)
    with pytest.raises(HelloError) as err:
        encode(big, swarm_id=SWARM)
    assert err.value.reason == "oversized" and "60000" in str(err.value)


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({"patch": np.full((3, 3), np.nan, np.float32)}, "bad_value"),
        ({"patch": np.full((3, 3), -1.0, np.float32)}, "bad_value"),
        ({"patch": np.zeros((2, 2), np.float32)}, "bad_shape"),
        ({"patch": np.zeros((3,), np.float32)}, "bad_shape"),
        ({"uav_id": -1}, "bad_value"),
        ({"uav_id": 70000}, "bad_value"),
        ({"seq": 2**32}, "bad_value"),
        ({"pos_enu_m": (0.0, 0.0, 0.0)}, "bad_shape"),
        ({"speed_m_s": float("inf")}, "bad_value"),
        ({"t_s": 10**400}, "bad_value"),
        ({"patch_center": (40000, 0)}, "bad_value"),
    ],
)
def test_construction_rejects_what_decode_would(kw, reason):
    with pytest.raises(HelloError) as err:
        make_hello(**kw)
    assert err.value.reason == reason


def test_construction_type_errors_are_type_errors():
    with pytest.raises(TypeError, match="float32"):
        make_hello(np.zeros((3, 3)))  # float64 would be rounded on the wire: refused
    with pytest.raises(TypeError, match="uav_id"):
        make_hello(uav_id=1.0)


def test_hello_owns_a_read_only_copy_of_its_patch():
    patch = np.zeros((3, 3), np.float32)
    hello = make_hello(patch)
    patch[1, 1] = 1.0
    assert hello.patch[1, 1] == 0.0
    with pytest.raises(ValueError):
        hello.patch[0, 0] = 1.0


def test_equality_is_bit_exact_and_hellos_are_unhashable():
    a = make_hello(np.zeros((1, 1), np.float32))
    b = make_hello(np.full((1, 1), -0.0, np.float32))
    assert a != b and a == make_hello(np.zeros((1, 1), np.float32))
    with pytest.raises(TypeError):
        hash(a)


def test_bad_configuration_is_a_plain_error_not_a_hello_error():
    with pytest.raises(ValueError, match="at least 16 bytes") as err:
        decode(GOOD, swarm_id=SWARM, key=b"short")
    assert not isinstance(err.value, HelloError)
    with pytest.raises(ValueError, match="swarm_id"):
        encode(make_hello(), swarm_id=-1)


def test_inbox_counts_every_drop_and_skips_own_hellos():
    inbox = HelloInbox(swarm_id=SWARM, own_id=7, key=KEY)
    other = encode(make_hello(uav_id=3), swarm_id=SWARM, key=KEY)
    assert inbox.accept(other).uav_id == 3
    assert inbox.accept(GOOD_KEYED) is None  # uav 7 is this UAV
    assert inbox.accept(GOOD) is None
    assert inbox.accept(b"junk") is None
    assert inbox.counts["accepted"] == 1 and inbox.counts["own"] == 1
    assert inbox.counts["missing_mac"] == 1 and inbox.counts["bad_magic"] == 1
    assert inbox.dropped == 2 and inbox.last_error.reason == "bad_magic"


FRAMING = ("truncated", "oversized", "bad_magic", "bad_version", "bad_flags",
           "length_mismatch", "foreign_swarm")


@pytest.mark.parametrize(
    ("reason", "data"),
    # (A declared length that disagrees with the patch shape is framed well: decode's case.)
    [(reason, data) for reason in FRAMING for data, _key in CASES[reason]
     if data is not CASES["length_mismatch"][1][0]]
    + [("bad_value", raw_packet(pos=(np.nan, 0.0))), ("bad_value", raw_packet(t_s=np.inf))],
)
def test_peek_leaves_what_is_not_a_well_framed_hello_to_decode(reason, data):
    # Whatever peek cannot read is decoded in full and counted under its reason; peek never
    # hands out a sender position that is not a number.
    assert codec.peek(data, swarm_id=SWARM) is None
    with pytest.raises(HelloError, match=reason):
        decode(data, swarm_id=SWARM)


@pytest.mark.parametrize("data", [GOOD, GOOD_KEYED, raw_packet(rows=4, cols=4),
                                  raw_packet(payload=np.full(9, 2.0))])
def test_peek_reads_the_sender_fields_of_any_framed_hello(data):
    # Unauthenticated and unvalidated beyond the framing: fit only for discarding a hello.
    head = codec.peek(data, swarm_id=SWARM)
    fields = struct.unpack_from("<4sBBHIHHHhhIdddddddd", data)
    assert (head.uav_id, head.seq, head.t_s, head.pos_enu_m) == (
        fields[5], fields[10], fields[11], (fields[12], fields[13]))


def test_inbox_peek_skips_own_hellos():
    inbox = HelloInbox(swarm_id=SWARM, own_id=7)
    assert inbox.peek(GOOD) is None  # uav 7 is this UAV: accept() counts it as own
    head = inbox.peek(encode(make_hello(uav_id=3, pos_enu_m=(5.0, 6.0)), swarm_id=SWARM))
    assert head.uav_id == 3 and head.pos_enu_m == (5.0, 6.0)


# --- fuzzing ------------------------------------------------------------------------------

FUZZ = settings(max_examples=400, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


def _decode_or_reason(data: bytes, key: bytes | None) -> Hello | str:
    try:
        return decode(data, swarm_id=SWARM, key=key)
    except HelloError as exc:  # anything else propagates and fails the test
        assert exc.reason in REASONS
        return exc.reason


@FUZZ
@given(data=st.binary(max_size=400), keyed=st.booleans())
def test_fuzz_random_bytes_only_raise_hello_error(data, keyed):
    _decode_or_reason(data, KEY if keyed else None)


@FUZZ
@given(body=st.binary(min_size=0, max_size=300), flags=st.integers(0, 255),
       keyed=st.booleans())
def test_fuzz_plausible_prefix_with_random_rest(body, flags, keyed):
    # Past the magic and version check, so the deeper branches are exercised.
    total = 8 + len(body)
    data = struct.pack("<4sBBH", codec.MAGIC, codec.VERSION, flags, total & 0xFFFF) + body
    _decode_or_reason(data, KEY if keyed else None)


@FUZZ
@given(
    base=st.sampled_from([(GOOD, None), (GOOD_KEYED, KEY)]),
    edits=st.lists(st.tuples(st.integers(0, len(GOOD_KEYED) - 1), st.integers(0, 255)),
                   max_size=6),
    cut=st.integers(0, len(GOOD_KEYED) + 8),
    tail=st.binary(max_size=8),
)
def test_fuzz_mutated_valid_datagrams(base, edits, cut, tail):
    data, key = base
    buf = bytearray(data)
    for index, value in edits:
        if index < len(buf):
            buf[index] = value
    mutated = bytes(buf[:cut]) + tail
    out = _decode_or_reason(mutated, key)
    head = codec.peek(mutated, swarm_id=SWARM)
    if isinstance(out, Hello):
        assert (head.uav_id, head.seq, head.t_s, head.pos_enu_m) == (
            out.uav_id, out.seq, out.t_s, out.pos_enu_m)
    elif out in FRAMING and out != "length_mismatch":
        assert head is None
    if key is not None and isinstance(out, Hello):
        # With a key, only the untouched datagram may decode.
        assert bytes(buf[:cut]) + tail == data
