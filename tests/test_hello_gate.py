"""Hello freshness, identity and patch bounds, through the companion's real receive path
(CompanionRuntime._datagram): forged, replayed (same run, previous run), impersonating,
far-future hellos are each refused and counted under their reason, a map-saturating patch
is not merged, and genuine ones still pass."""

from __future__ import annotations

import base64
import dataclasses
import json

import numpy as np
import pytest
from mcap.reader import make_reader

from cap_companion import hello as wire
from cap_companion.hello_gate import HelloGuardParams, epoch_of
from tests.test_receive_path import peer_hello, runtime_in_search

ADDR = ("127.0.0.1", 14650)


def hello(uav: int, t_s: float, seq: int, pos=(3100.0, 3000.0), patch=None) -> wire.Hello:
    cx, cy = int(pos[0] // 100), int(pos[1] // 100)
    return wire.Hello(uav_id=uav, seq=seq, t_s=t_s, pos_enu_m=pos, alt_m=0.0,
                      heading_deg=90.0, speed_m_s=20.0, next_wp_enu_m=(pos[0] + 100, pos[1]),
                      patch_center=(cx, cy),
                      patch=np.full((5, 5), 0.25, np.float32) if patch is None else patch)


def queued(rt) -> int:
    return rt.core.rx


def at(rt, t_s: float) -> None:
    """The receiver's vehicle clock is now `t_s`."""
    rt.t_s = t_s
    rt._last_tel = dataclasses.replace(rt._last_tel, t_s=t_s)
    rt.core.last_tel = rt._last_tel


@pytest.fixture(params=["none", "hmac", "ed25519"])
def rt(request, tmp_path):
    over = {}
    if request.param == "hmac":
        key = tmp_path / "hello.key"
        key.write_bytes(b"0123456789abcdef0123")
        over["hello_key_file"] = str(key)
    runtime, _tel = runtime_in_search(tmp_path, signed=request.param == "ed25519", **over)
    runtime.mode = request.param
    return runtime


def test_genuine_hellos_pass_and_a_replay_of_any_of_them_is_refused(rt):
    first = peer_hello(rt, hello(1, 100.0, 0))
    rt._datagram(first, ADDR)
    rt._datagram(peer_hello(rt, hello(1, 102.0, 1, pos=(3140.0, 3000.0))), ADDR)
    assert queued(rt) == 2
    rt._datagram(first, ADDR)  # a captured hello sent again, same run
    assert queued(rt) == 2 and rt.core.security.counts["replayed"] == 1


def test_a_hello_of_a_previous_run_is_refused(rt):
    old = dataclasses.replace(hello(1, 100.0, 50), epoch=epoch_of("an earlier run"),
                              session=5)
    keys = rt.peer_keys[1] if rt.peer_keys else None
    rt._datagram(wire.encode(old, swarm_id=rt.cfg.swarm_id, key=rt.core.key, keys=keys), ADDR)
    assert queued(rt) == 0 and rt.core.security.counts["wrong_epoch"] == 1
    if rt.mode != "ed25519":  # version 1 (no epoch at all; it cannot be signed)
        rt._datagram(wire.encode(hello(1, 100.0, 51), swarm_id=rt.cfg.swarm_id, key=rt.core.key),
                     ADDR)
        assert queued(rt) == 0 and rt.core.security.counts["no_epoch"] == 1


def test_a_far_future_hello_is_refused_and_does_not_freeze_the_sender(rt):
    rt._datagram(peer_hello(rt, hello(1, 1e10, 0)), ADDR)
    rt._datagram(peer_hello(rt, hello(1, 100.0 + rt.cfg.hello_guard.max_future_s + 1, 1)),
                 ADDR)
    assert rt.core.security.counts["future"] == 2 and queued(rt) == 0
    for k in range(5):  # the genuine ones that follow are all taken
        at(rt, 100.0 + 2 * k)
        rt._datagram(peer_hello(rt, hello(1, 100.0 + 2 * k, 2 + k,
                                          pos=(3100.0 + 40 * k, 3000.0))), ADDR)
    assert queued(rt) == 5
    rt._datagram(peer_hello(rt, hello(2, 108.0 - 21.0, 0)), ADDR)
    assert rt.core.late == 1 and "stale" not in rt.core.security.counts  # late, not suspicious


def test_an_old_session_cannot_come_back_but_a_restarted_sender_rejoins_at_once(rt):
    rt._datagram(peer_hello(rt, hello(1, 100.0, 40), session=1), ADDR)
    # Restarted: new session, seq from 0, a later time: taken at once.
    rt._datagram(peer_hello(rt, hello(1, 102.0, 0), session=2), ADDR)
    # The old session's next hello (captured, or late): older than the newest, refused.
    rt._datagram(peer_hello(rt, hello(1, 101.0, 41), session=1), ADDR)
    assert queued(rt) == 2 and rt.core.security.counts["replayed"] == 1


def test_someone_else_speaking_for_this_uav_is_impersonation_its_own_loopback_is_not(rt):
    own = hello(0, 100.0, 0, pos=(3000.0, 3000.0))
    data = rt.core.encode_hello(own)
    rt.core._sent.append(data)  # what _apply does when it sends
    rt._datagram(data, ADDR)
    assert rt.core.own_loopbacks == 1 and rt.core.security.total == 0
    rt._datagram(data, ADDR)  # the same bytes again: a replay, not a second loop-back
    rt._datagram(rt.core.encode_hello(hello(0, 100.0, 1, pos=(3000.0, 3000.0))), ADDR)
    assert rt.core.own_loopbacks == 1 and rt.core.security.counts["impersonation"] == 2


def test_with_ed25519_no_node_can_sign_as_another(rt):
    if rt.mode != "ed25519":
        pytest.skip("per-UAV identities need per-UAV keys")
    # UAV 2's key, a hello claiming to be UAV 1's: the codec refuses to make it ...
    with pytest.raises(ValueError, match="only as itself"):
        wire.encode(dataclasses.replace(hello(1, 100.0, 0), epoch=rt.core.epoch),
                    swarm_id=rt.cfg.swarm_id, keys=rt.peer_keys[2])
    # ... and one made by hand (UAV 2's signature, UAV 1's id) is refused by the receiver.
    genuine2 = peer_hello(rt, hello(2, 100.0, 0))
    at = wire.field_offset(genuine2, "uav_id")
    forged = genuine2[:at] + (1).to_bytes(2, "little") + genuine2[at + 2:]
    rt._datagram(forged, ADDR)
    assert rt.core.security.counts["bad_signature"] == 1 and queued(rt) == 0


def test_patches_that_would_saturate_the_map_are_not_merged(rt):
    # The attack once measured: 144 all-ones patches that tiled the whole map (sent at the
    # sender's hello rate, and heard whatever the range: real radios).
    rt.companion.radio = dataclasses.replace(rt.companion.radio, enabled=False)
    ones = np.ones((5, 5), np.float32)
    seq = 0
    for iy in range(12):
        for ix in range(12):
            pos = (ix * 500.0 + 250.0, iy * 500.0 + 250.0)
            at(rt, 100.0 + 2 * seq)
            rt._datagram(peer_hello(rt, hello(1, rt.t_s, seq, pos=pos, patch=ones)), ADDR)
            seq += 1
    # Each is admitted for its table entry (what any hello of that key could claim) or
    # refused for its jump (too_fast: 77 of them), but no patch gets into the map.
    counts = rt.core.security.counts
    assert rt.core.patches_withheld == queued(rt) > 50, (rt.core.patches_withheld, counts)
    assert queued(rt) + counts.get("too_fast", 0) == 144, counts
    held = [h for _t, _n, h in rt.companion._delay._heap]
    assert len(held) == queued(rt) and all(not h.patch.any() for h in held)
    # Off-centre patches and teleporting senders are refused too.
    t, too_fast, taken = rt.t_s, counts.get("too_fast", 0), queued(rt)
    rt._datagram(peer_hello(rt, hello(3, t, 0)), ADDR)
    off = dataclasses.replace(hello(3, t + 1, 1), patch_center=(5, 5))
    rt._datagram(peer_hello(rt, off), ADDR)
    rt._datagram(peer_hello(rt, hello(3, t + 2, 2, pos=(6000.0, 6000.0))), ADDR)
    assert rt.core.security.counts["patch_off_center"] == 1
    assert counts["too_fast"] == too_fast + 1 and queued(rt) == taken + 1
    # The log says which received hellos' patches (kept as sent in `raw`) were withheld.
    rt.mcap.close()
    with open(rt.log_path, "rb") as f:
        rx = [json.loads(m.data)
              for _, _, m in make_reader(f).iter_messages(topics=["/uav0/hello_rx"])]
    marked = [r for r in rx if r.get("patch_withheld")]
    assert len(marked) == rt.core.patches_withheld
    inbox = rt.core.inbox
    assert all(wire.decode(base64.b64decode(r["raw"]), swarm_id=inbox.swarm_id, key=inbox.key,
                           keys=inbox.keys).patch.min() == 1.0 for r in marked)
    assert sum(r["fate"] == "queued" and not r.get("patch_withheld") for r in rx) == 1


def test_a_sender_is_held_to_its_hello_rate(rt):
    for seq in range(8):  # eight hellos (the verify budget) within a second of its clock
        rt._datagram(peer_hello(rt, hello(1, 100.0 + seq * 0.1, seq)), ADDR)
    burst = rt.cfg.hello_guard.burst
    assert queued(rt) == int(burst)
    assert rt.core.security.counts["rate_limited"] == 8 - int(burst)


def test_refusals_are_logged_as_security_events_once_per_period(rt):
    for seq in range(50):
        rt._datagram(peer_hello(rt, hello(1, 1e9, seq)), ADDR)
    rt.mcap.close()
    with open(rt.log_path, "rb") as f:
        events = [json.loads(json.loads(m.data)["message"])
                  for _, _, m in make_reader(f).iter_messages(topics=["/uav0/events"])]
    dropped = [e for e in events if e["event"] == "hello dropped"]
    assert len(dropped) == 1 and dropped[0]["reason"] == "future" and dropped[0]["security"]
    assert rt.core.security.counts["future"] == 50


def test_bad_guard_parameters_name_the_key():
    with pytest.raises(ValueError, match="max_future_s"):
        HelloGuardParams(max_future_s=float("nan"))
    with pytest.raises(ValueError, match="verify_per_period"):
        HelloGuardParams(verify_per_period=0)


def test_whole_map_hellos_are_judged_by_the_swarm_sized_bound():
    # The authors' variant (patch_cells 0): a whole map holds every UAV's trail, so its
    # saturation bound scales with the swarm, and it has no centre to check.
    from cap_companion.hello_gate import HelloGate

    p = HelloGuardParams()
    gate = HelloGate(p, epoch=1, n_uavs=4, own_id=0, patch_shape=(60, 60), period_s=2.0,
                     cell_size_m=100.0)
    whole = np.zeros((60, 60), np.float32)
    whole.flat[: 4 * p.max_saturated_cells] = 1.0
    ok = dataclasses.replace(hello(1, 100.0, 0), patch=whole, whole_map=True,
                             patch_center=(0, 0), epoch=1)
    assert gate.screen(wire.peek(wire.encode(ok, swarm_id=1), swarm_id=1), 100.0) is None
    assert gate.admit(ok, 100.0) is None
    assert not gate.patch_saturated(ok)
    whole.flat[: 4 * p.max_saturated_cells + 1] = 1.0
    bad = dataclasses.replace(ok, seq=1, t_s=102.0, patch=whole)
    assert gate.admit(bad, 102.0) is None and gate.patch_saturated(bad)
    # A 5 x 5 patch where the swarm exchanges whole maps never gets authenticated.
    small = dataclasses.replace(hello(2, 100.0, 0), epoch=1)
    assert gate.screen(wire.peek(wire.encode(small, swarm_id=1), swarm_id=1),
                       100.0) == "wrong_patch"


def test_a_coasting_sender_and_a_stalled_receiver_are_not_taken_for_attackers():
    from cap_companion.hello_gate import HelloGate

    def gate() -> HelloGate:
        return HelloGate(HelloGuardParams(), epoch=1, n_uavs=4, own_id=0, patch_shape=(5, 5),
                         period_s=2.0, cell_size_m=100.0)

    def through(g: HelloGate, h: wire.Hello, now_s: float) -> str | None:
        h = dataclasses.replace(h, epoch=1)
        return g.screen(wire.peek(wire.encode(h, swarm_id=1), swarm_id=1), now_s) or \
            g.admit(h, now_s)

    # Autopilot silent: the sender repeats its last position's time, seq going on, one
    # hello per period of the receiver's clock, until it is too old to matter (late).
    g = gate()
    verdicts = [through(g, hello(1, 100.0, seq), 100.0 + 2 * seq) for seq in range(12)]
    assert verdicts == [None] * 11 + ["stale"]
    # The receiver stalled 19 s: twelve hellos of one sender read at one instant.
    g = gate()
    verdicts = [through(g, hello(2, 81.0 + 1.5 * k, k, pos=(3100.0 + 30 * k, 3000.0)), 100.0)
                for k in range(12)]
    assert verdicts.count("verify_budget") == 0 and verdicts.count(None) >= 3, verdicts
