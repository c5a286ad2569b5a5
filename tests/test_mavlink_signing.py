"""MAVLink 2 signing end to end: one key-file format for companion and simulator, the
spec's timestamps, replays refused on a new connection and after a restart, unsigned
commands refused. The signing client is pymavlink's own, an implementation independent of
ours; the simulator is a real sim-vehicle process on loopback."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cap_companion.adapters.mavlink_link import VehicleLink
from cap_companion.config import ConfigError
from cap_companion.live_config import load_live_config
from mavlink_vocab.signing import (
    NEW_STREAM_WINDOW,
    SigningKeyError,
    SigningState,
    key_from_passphrase,
    load_key,
    signing_timestamp,
    write_key,
)
from sim_vehicle.testing import Sim
from sim_vehicle.wire import Framer
from swarm_shared.geo import GeoOrigin

KEY = bytes(range(32))
HOME = ("--home", "-35.3632621,149.1652374,584")


def _client(key: bytes | None, sysid: int = 255, stamp: int | None = None) -> mavlink.MAVLink:
    """pymavlink's encoder, signing as a ground station does when given a key."""
    mav = mavlink.MAVLink(None, sysid, 190)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp(time.time()) if stamp is None else stamp
    return mav


def _heartbeat(mav: mavlink.MAVLink) -> bytes:
    return mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)


def test_one_key_file_format_read_alike_by_companion_and_simulator(tmp_path: Path) -> None:
    path = tmp_path / "signing.key"
    key = write_key(path)
    assert path.read_text().strip() == key.hex() and path.stat().st_mode & 0o077 == 0
    cfg = load_live_config({"mavlink_signing_key_file": str(path)})
    assert cfg.signing_key() == load_key(path) == key
    assert key_from_passphrase("x") == bytes.fromhex(
        "2d711642b726b04401627ca9fbac32f5c8530fb1903cc4db02258717921a4881")
    # Everything else is refused, naming the file and the format (once read four ways).
    for name, content in (("passphrase", b"correct horse battery staple\n"),
                          ("raw", bytes(32)), ("short", b"ab" * 31),
                          ("nonhex", b"zz" * 32)):
        bad = tmp_path / name
        bad.write_bytes(content)
        with pytest.raises(SigningKeyError, match=f"{bad}.*64 hex digits"):
            load_key(bad)
        with pytest.raises(ConfigError, match="mavlink_signing_key_file: signing key file"):
            load_live_config({"mavlink_signing_key_file": str(bad)}).signing_key()
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_key(tmp_path / "missing")


def test_verify_refuses_replays_forgeries_and_stale_new_streams() -> None:
    rx = SigningState(KEY)
    sender = _client(KEY)
    first, second = _heartbeat(sender), _heartbeat(sender)
    assert rx.verify(first, 255, 190) and rx.verify(second, 255, 190)
    assert not rx.verify(first, 255, 190) and rx.last_refusal == "replayed"
    # A forged frame with a far-future timestamp is refused and moves nothing: the genuine
    # sender's next frame still passes (pymavlink's own check would store the timestamp).
    forger = _client(bytes(32), stamp=signing_timestamp(time.time()) + 10**12)
    assert not rx.verify(_heartbeat(forger), 255, 190)
    assert rx.last_refusal == "bad signature"
    assert rx.verify(_heartbeat(sender), 255, 190)
    # A stream never seen must be at most a minute behind our own timestamp.
    stale = _client(KEY, sysid=42, stamp=rx.timestamp - NEW_STREAM_WINDOW - 10)
    assert not rx.verify(_heartbeat(stale), 42, 190) and rx.last_refusal == "too old"
    assert rx.counts == {"good": 3, "bad_signature": 1, "replayed": 1, "too_old": 1,
                         "short": 0}


def test_the_state_file_keeps_captured_frames_refused_after_a_restart(tmp_path) -> None:
    state = tmp_path / "state.json"
    sender = _client(KEY)
    captured = _heartbeat(sender)
    before = SigningState(KEY, state)
    assert before.verify(captured, 255, 190)
    before.save()
    after = SigningState(KEY, state)  # a restarted process
    assert after.timestamp >= before.timestamp + NEW_STREAM_WINDOW  # restored a minute ahead
    assert not after.verify(captured, 255, 190) and after.last_refusal == "replayed"
    assert after.verify(_heartbeat(sender), 255, 190)
    # Signing follows the clock and never repeats, across the restart too.
    stamps = [after.next_timestamp() for _ in range(3)]
    assert stamps == sorted(set(stamps)) and stamps[0] > before.timestamp


def test_the_companion_checks_the_simulators_signatures_and_says_when_it_cannot(tmp_path):
    events = []
    link = VehicleLink("tcp:127.0.0.1:9", 5, GeoOrigin(-35.36, 149.16, 584.0),
                       signing_key=KEY, on_event=lambda *a, **kw: events.append((a, kw)))
    sim_side = Framer(5, 1, SigningState(KEY))
    heartbeat = mavlink.MAVLink_heartbeat_message(1, 3, 0, 0, 3, 3)
    link.receive(sim_side.message(heartbeat))
    assert link.counts["rx"] == 1 and link.counts["signing_refused"] == 0
    assert link.view.status.connected
    # An autopilot that does not sign, or signs with another key: refused, said once.
    link.receive(Framer(5, 1, None).message(heartbeat))
    link.receive(Framer(5, 1, SigningState(bytes(32))).message(heartbeat))
    assert link.counts["rx"] == 1 and link.counts["signing_refused"] == 2
    said = [kw["problem"] for (_level, what), kw in events if what == "signing"]
    assert len(said) == 1 and "(the first: unsigned)" in said[0]


class RawLink:
    """A TCP connection to sim-vehicle sending exact bytes and parsing the replies."""

    def __init__(self, port: int, key: bytes | None) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.parser = mavlink.MAVLink(None, 255, 190)
        self.parser.robust_parsing = True
        if key is not None:
            self.parser.signing.secret_key = key
            self.parser.signing.allow_unsigned_callback = lambda *_: False

    def send(self, frame: bytes) -> None:
        self.sock.sendall(frame)

    def wait(self, mtype: str, cond=lambda m: True, timeout_s: float = 10.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.sock.settimeout(max(0.05, deadline - time.monotonic()))
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                break
            for msg in self.parser.parse_buffer(data) or []:
                if msg.get_type() == mtype and cond(msg):
                    return msg
        return None

    def close(self) -> None:
        self.sock.close()


def _param_set(mav: mavlink.MAVLink, sysid: int, name: str, value: float) -> bytes:
    return mav.param_set_encode(sysid, 1, name.encode(), value,
                                mavlink.MAV_PARAM_TYPE_REAL32).pack(mav)


def _param_is(link: RawLink, mav: mavlink.MAVLink, sysid: int, name: str) -> float:
    link.send(mav.param_request_read_encode(sysid, 1, name.encode(), -1).pack(mav))
    msg = link.wait("PARAM_VALUE", lambda m: m.param_id == name)
    assert msg is not None and msg._signed  # the simulator's answer is signed and verified
    return msg.param_value


def test_simulator_refuses_unsigned_and_replayed_frames_on_a_new_connection(tmp_path):
    key_file, state = tmp_path / "signing.key", tmp_path / "sim.signing.json"
    write_key(key_file, KEY)
    args = (*HOME, "--signing-key", str(key_file), "--signing-state", str(state))
    with Sim(speedup=5, args=args) as sim:
        sid = sim.sysid()
        gcs = _client(KEY)
        a = RawLink(sim.port(), KEY)
        assert a.wait("HEARTBEAT", lambda m: m._signed) is not None
        captured = _param_set(gcs, sid, "TKOFF_ALT", 77.0)
        a.send(captured)
        assert a.wait("PARAM_VALUE", lambda m: m.param_id == "TKOFF_ALT").param_value == 77.0
        # The same signed frame on a fresh TCP connection (as from someone who captured it).
        b = RawLink(sim.port(serial=1), KEY)
        b.send(captured)
        sim.wait_log("dropped badly signed PARAM_SET (replayed)")
        # Unsigned: a parameter, the process-wide speedup, a command, a heartbeat; only the
        # radio's RADIO_STATUS is taken unsigned, as ArduPilot does.
        plain = _client(None)
        c = RawLink(sim.port(serial=2), None)
        c.send(_param_set(plain, sid, "TKOFF_ALT", 10.0))
        c.send(_param_set(plain, sid, "SIM_SPEEDUP", 100.0))
        c.send(plain.command_long_encode(sid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                         0, 0, 0, 0, 0, 0).pack(plain))
        c.send(plain.radio_status_encode(200, 190, 100, 90, 80, 0, 0).pack(plain))
        c.send(_heartbeat(plain))
        log = sim.wait_log("dropped unsigned HEARTBEAT")
        assert "dropped unsigned PARAM_SET" in log and "dropped unsigned COMMAND_LONG" in log
        assert "RADIO_STATUS" not in log
        assert _param_is(a, gcs, sid, "TKOFF_ALT") == 77.0
        assert _param_is(a, gcs, sid, "SIM_SPEEDUP") == 5.0
        for link in (a, b, c):
            link.close()
    # A restarted simulator with the same state file still refuses the captured frame.
    with Sim(speedup=5, args=args) as sim:
        d = RawLink(sim.port(), KEY)
        assert d.wait("HEARTBEAT", lambda m: m._signed) is not None
        d.send(captured)
        sim.wait_log("dropped badly signed PARAM_SET (replayed)")
        d.close()
