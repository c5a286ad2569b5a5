"""MAVLink routing between one vehicle's links, as ArduPilot and PX4 forward (sim_vehicle/
routing.py): each rule on a hand-made case, then over real sockets: a companion on SERIAL0
and a ground station on SERIAL1 (ArduPlane), on PX4 SITL's onboard and GCS UDP links (PX4),
and against the recorded ArduPlane, whose SERIAL1 observer got every HEARTBEAT the companion
sent on SERIAL0."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT, FLAVOUR_PX4
from mavlink_vocab.ports import px4_gcs_ports, px4_onboard_ports
from sim_vehicle.routing import ARDUPILOT_MAX_ROUTES, PX4_MAX_COMPONENTS, Router
from sim_vehicle.testing import Sim, connect, drain, read_param, recv
from tests.recordings import mavlink_header, recorded_frames, trace_path

SYSID = 1
COMPANION = (SYSID, 191)
GCS = (255, 190)


def _msg(source: tuple[int, int], kind: str = "heartbeat", *fields: object):
    """A message as a link's parser hands it over: from `source`, with its frame."""
    codec = mavlink.MAVLink(None, srcSystem=source[0], srcComponent=source[1])
    msg = getattr(codec, f"{kind}_encode")(*fields)
    msg.pack(codec)
    return msg


def _heartbeat(source: tuple[int, int]):
    return _msg(source, "heartbeat", mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0,
                0, 4)


def _command(source: tuple[int, int], target: tuple[int, int]):
    return _msg(source, "command_long", *target, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                *([0.0] * 7))


# --- the rules, one hand-made case each -----------------------------------------------------

SERIAL0, SERIAL1, SERIAL2 = "serial0", "serial1", "serial2"
LINKS = (SERIAL0, SERIAL1, SERIAL2)


def _router_with_companion_and_gcs() -> Router:
    router = Router(SYSID, FLAVOUR_ARDUPILOT)
    router.route(SERIAL0, _heartbeat(COMPANION), LINKS)
    router.route(SERIAL1, _heartbeat(GCS), LINKS)
    return router


def test_ardupilot_sends_a_heartbeat_to_every_active_channel_but_its_senders() -> None:
    router = Router(SYSID, FLAVOUR_ARDUPILOT)
    # Nothing received on SERIAL1 and SERIAL2 yet: they are not active, and get nothing.
    routed = router.route(SERIAL0, _heartbeat(COMPANION), LINKS)
    assert routed.forward_to == () and routed.handle_here
    # A RADIO_STATUS does not make a channel active; anything else does.
    router.route(SERIAL1, _msg((51, 68), "radio_status", 200, 190, 90, 40, 35, 0, 0), LINKS)
    assert router.route(SERIAL0, _heartbeat(COMPANION), LINKS).forward_to == ()
    router.route(SERIAL1, _heartbeat(GCS), LINKS)
    router.route(SERIAL2, _command((42, 1), (SYSID, 1)), LINKS)
    assert router.route(SERIAL0, _heartbeat(COMPANION), LINKS).forward_to == (SERIAL1, SERIAL2)
    # The same sender heard on SERIAL2 too (a loop through a router): not sent back there.
    router.route(SERIAL2, _heartbeat(COMPANION), LINKS)
    assert router.route(SERIAL0, _heartbeat(COMPANION), LINKS).forward_to == (SERIAL1,)
    # A reboot forgets which channels were active.
    router.reset()
    assert router.route(SERIAL0, _heartbeat(COMPANION), LINKS).forward_to == ()


def test_ardupilot_forwards_by_target_and_handles_what_is_its_own() -> None:
    router = _router_with_companion_and_gcs()
    # For the autopilot alone: handled, forwarded nowhere.
    routed = router.route(SERIAL1, _command(GCS, (SYSID, 1)), LINKS)
    assert routed == type(routed)((), True)
    # For the companion: to SERIAL0 only, and not handled by the autopilot.
    routed = router.route(SERIAL1, _command(GCS, COMPANION), LINKS)
    assert routed.forward_to == (SERIAL0,) and not routed.handle_here
    # For every component of this system: handled and passed to the companion.
    routed = router.route(SERIAL1, _command(GCS, (SYSID, 0)), LINKS)
    assert routed.forward_to == (SERIAL0,) and routed.handle_here
    # For everyone: to every channel with a route except the one it came on.
    routed = router.route(SERIAL0, _command(COMPANION, (0, 0)), LINKS)
    assert routed.forward_to == (SERIAL1,) and routed.handle_here
    # For the ground station's system, any component: to where that system was heard.
    routed = router.route(SERIAL0, _command(COMPANION, (255, 5)), LINKS)
    assert routed.forward_to == (SERIAL1,) and not routed.handle_here
    # For a system nobody heard: nowhere, and not for us.
    routed = router.route(SERIAL1, _command(GCS, (7, 1)), LINKS)
    assert routed.forward_to == () and not routed.handle_here
    # For a component of ours nobody heard: taken to be the autopilot's own (rule 1e).
    routed = router.route(SERIAL1, _command(GCS, (SYSID, 154)), LINKS)
    assert routed.forward_to == () and routed.handle_here
    # A message without a target component (SET_MODE) for this system: handled, and passed
    # to the other components of it.
    routed = router.route(SERIAL1, _msg(GCS, "set_mode", SYSID, 1, 15), LINKS)
    assert routed.forward_to == (SERIAL0,) and routed.handle_here


def test_ardupilot_keeps_radio_and_adsb_messages_and_learns_twenty_routes() -> None:
    router = _router_with_companion_and_gcs()
    radio = _msg((51, 68), "radio_status", 200, 190, 90, 40, 35, 0, 0)
    assert router.route(SERIAL2, radio, LINKS).forward_to == ()
    # System 0 is no route; the vehicle's table holds 20 in all.
    router.route(SERIAL2, _heartbeat((0, 5)), LINKS)
    assert all(r[0] != 0 for r in router.routes)
    for compid in range(100, 140):
        router.route(SERIAL2, _heartbeat((42, compid)), LINKS)
    assert len(router.routes) == ARDUPILOT_MAX_ROUTES
    router.forget_link(SERIAL2)
    assert {r[2] for r in router.routes} == {SERIAL0, SERIAL1}
    router.reset()
    assert router.routes == []


def test_px4_forwards_to_instances_that_heard_the_target_and_handles_by_its_own_rule() -> None:
    onboard, gcs, payload = "onboard", "gcs", "payload"
    links = (onboard, gcs, payload)
    router = Router(SYSID, FLAVOUR_PX4)
    # Nobody heard anywhere else yet: a HEARTBEAT goes nowhere.
    assert router.route(onboard, _heartbeat(COMPANION), links).forward_to == ()
    routed = router.route(gcs, _heartbeat(GCS), links)
    assert routed.forward_to == (onboard,) and routed.handle_here
    assert router.route(onboard, _heartbeat(COMPANION), links).forward_to == (gcs,)
    # For the autopilot alone: not forwarded.
    assert router.route(gcs, _command(GCS, (SYSID, 1)), links).forward_to == ()
    # For the companion: where it was heard, not handled by the autopilot.
    routed = router.route(gcs, _command(GCS, COMPANION), links)
    assert routed.forward_to == (onboard,) and not routed.handle_here
    # For any component of this system: handled, and forwarded where the system was heard.
    routed = router.route(gcs, _command(GCS, (SYSID, 0)), links)
    assert routed.forward_to == (onboard,) and routed.handle_here
    # A component of ours nobody heard: nowhere, and PX4's handlers do not take it.
    routed = router.route(gcs, _command(GCS, (SYSID, 154)), links)
    assert routed.forward_to == () and not routed.handle_here
    # 16 senders per instance.
    for compid in range(100, 140):
        router.route(payload, _heartbeat((42, compid)), links)
    assert sum(1 for r in router.routes if r[2] == payload) == PX4_MAX_COMPONENTS


# --- over sockets ---------------------------------------------------------------------------

def _mavfile(url: str, source: tuple[int, int]) -> mavutil.mavfile:
    return mavutil.mavlink_connection(url, source_system=source[0], source_component=source[1],
                                      **({"autoreconnect": False} if url.startswith("tcp") else {}))


def _beat(conn: mavutil.mavfile, kind: int) -> None:
    conn.mav.heartbeat_send(kind, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)


def _from(source: tuple[int, int]):
    return lambda m: (m.get_srcSystem(), m.get_srcComponent()) == source


def _types_before(conn: mavutil.mavfile, cond, timeout_s: float = 10.0) -> list[str]:
    """The types of the messages `conn` receives before the first one matching `cond`. A
    link delivers in order, so this asks what came before a later message, on no clock."""
    seen, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=0.1)
        if m is None:
            continue
        if cond(m):
            return seen
        seen.append(m.get_type())
    raise AssertionError(f"the awaited message did not come within {timeout_s} s")


@contextlib.contextmanager
def _arduplane_with_companion_and_gcs() -> Iterator[tuple[Sim, tuple[int, int],
                                                          mavutil.mavfile, mavutil.mavfile]]:
    """A sim-vehicle with a companion (component 191) on SERIAL0 and a ground station on
    SERIAL1, both connected; the station has announced itself with a HEARTBEAT, which
    makes SERIAL1 an active channel (the companion has sent nothing yet)."""
    with Sim(speedup=5.0) as sim:
        companion_id = (sim.sysid(), 191)
        companion = _mavfile(f"tcp:127.0.0.1:{sim.port(serial=0)}", companion_id)
        gcs = connect(sim.port(serial=1), source_system=GCS[0])
        try:
            assert companion.wait_heartbeat(timeout=15) is not None
            _beat(gcs, mavlink.MAV_TYPE_GCS)
            read_param(gcs, "WP_RADIUS")  # answered: the HEARTBEAT before it was taken
            yield sim, companion_id, companion, gcs
        finally:
            companion.close()
            gcs.close()


def test_a_ground_station_and_a_companion_on_two_ports_hear_each_other() -> None:
    with _arduplane_with_companion_and_gcs() as (sim, companion_id, companion, gcs):
        _beat(companion, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
        hb = recv(gcs, "HEARTBEAT", 10, _from(companion_id))
        assert hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
        _beat(gcs, mavlink.MAV_TYPE_GCS)
        assert recv(companion, "HEARTBEAT", 10, _from(GCS)).type == mavlink.MAV_TYPE_GCS
        # A command for the companion reaches it, and the autopilot does not answer it: its
        # answer would come before that to a parameter read sent after the command.
        drain(gcs)
        gcs.mav.command_long_send(*companion_id, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                  mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                  0, 0, 0, 0, 0, 0)
        gcs.mav.param_request_read_send(sim.sysid(), 1, b"WP_LOITER_RAD", -1)
        assert "AUTOPILOT_VERSION" not in _types_before(
            gcs, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "WP_LOITER_RAD")
        got = recv(companion, "COMMAND_LONG", 10, _from(GCS))
        assert (got.target_system, got.target_component) == companion_id
        # That read, for the autopilot alone, never reached the companion: it would have
        # come before the ground station's next HEARTBEAT, which does.
        _beat(gcs, mavlink.MAV_TYPE_GCS)
        assert "PARAM_REQUEST_READ" not in _types_before(
            companion, lambda m: m.get_type() == "HEARTBEAT" and _from(GCS)(m))
        # A system nobody heard: dropped, and the log says so.
        unheard = 254 if sim.sysid() != 254 else 253  # neither the vehicle nor the GCS
        gcs.mav.command_long_send(unheard, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                  mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                  0, 0, 0, 0, 0, 0)
        sim.wait_log(f"ignored COMMAND_LONG for system {unheard}")


def test_px4_passes_heartbeats_and_commands_between_its_onboard_and_gcs_links() -> None:
    with Sim(speedup=5.0, args=("--flavour", "px4", "--px4-udp")) as sim:
        companion_id = (sim.sysid(), 191)
        # Each speaks to its link's own port (PX4 answers whoever spoke last there), not to
        # 14550, which every PX4 of the machine sends to.
        onboard_local, _ = px4_onboard_ports(sim.instance)
        gcs_local, _ = px4_gcs_ports(sim.instance)
        companion = _mavfile(f"udpout:127.0.0.1:{onboard_local}", companion_id)
        gcs = _mavfile(f"udpout:127.0.0.1:{gcs_local}", GCS)
        try:
            # PX4 forwards to an instance only once it has heard someone there: both speak
            # until the companion's HEARTBEAT comes out on the GCS link.
            deadline = time.monotonic() + 20
            while True:
                _beat(companion, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
                _beat(gcs, mavlink.MAV_TYPE_GCS)
                m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
                if m is not None and _from(companion_id)(m):
                    break
                assert time.monotonic() < deadline, "no companion HEARTBEAT on the GCS link"
            assert recv(companion, "HEARTBEAT", 10, _from(GCS)).type == mavlink.MAV_TYPE_GCS
            gcs.mav.command_long_send(*companion_id, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                      mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                      0, 0, 0, 0, 0, 0)
            got = recv(companion, "COMMAND_LONG", 10, _from(GCS))
            assert (got.target_system, got.target_component) == companion_id
        finally:
            companion.close()
            gcs.close()


def test_the_recorded_arduplane_forwarded_every_companion_heartbeat_to_serial1() -> None:
    """What the routing is held to: the recorded observer on SERIAL1 received the
    companion's HEARTBEATs (system 1, component 191) as the companion sent them on SERIAL0,
    every one, each frame unchanged (its sequence number included)."""
    recording = trace_path("arduplane-4.7-sitl")
    sent = [f.data for f in recorded_frames(recording / "companion-serial0.mcap")
            if f.outgoing and mavlink_header(f.data)[2] == mavlink.MAVLINK_MSG_ID_HEARTBEAT]
    forwarded = [f.data for f in recorded_frames(recording / "observer-serial1.tlog")
                 if mavlink_header(f.data)[:2] == COMPANION]
    assert len(sent) > 800
    assert forwarded == sent


def test_serial1_gets_every_companion_heartbeat_as_sent_like_the_recorded_arduplane() -> None:
    """The same over a real sim-vehicle: every frame the companion sends on SERIAL0 comes out
    on SERIAL1 unchanged, in order; a listener on SERIAL2 that never sent anything gets
    none (ArduPilot forwards HEARTBEATs to active channels only)."""
    with _arduplane_with_companion_and_gcs() as (sim, companion_id, companion, observer):
        passive = connect(sim.port(serial=2))
        frames = []
        for _ in range(12):
            hb = companion.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)
            frames.append(bytes(hb.pack(companion.mav)))
            companion.write(frames[-1])
            time.sleep(0.05)
        got: list[bytes] = []
        deadline = time.monotonic() + 15
        while len(got) < len(frames):
            assert time.monotonic() < deadline, f"{len(got)} of {len(frames)} forwarded"
            m = observer.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None and _from(companion_id)(m):
                got.append(bytes(m.get_msgbuf()))
        assert got == frames
        # Positions stamped after the last forward: the passive link's messages up to one
        # of those would hold the HEARTBEATs, had they been forwarded to it too.
        after_ms = recv(observer, "GLOBAL_POSITION_INT").time_boot_ms
        heard = []
        while True:
            m = recv(passive, ["GLOBAL_POSITION_INT", "HEARTBEAT"])
            if m.get_type() == "GLOBAL_POSITION_INT" and m.time_boot_ms > after_ms:
                break
            heard.append(m)
        assert heard and not any(_from(companion_id)(m) for m in heard)
        passive.close()


def test_a_message_of_no_known_definition_is_neither_learned_nor_forwarded() -> None:
    """Its checksum cannot be checked (no CRC_EXTRA), so the autopilots' parsers drop it:
    unverified bytes are passed to no other link, and its sender is no route."""
    for flavour in (FLAVOUR_ARDUPILOT, FLAVOUR_PX4):
        router = (_router_with_companion_and_gcs() if flavour == FLAVOUR_ARDUPILOT
                  else Router(SYSID, FLAVOUR_PX4))
        router.route(SERIAL1, _heartbeat(GCS), LINKS)
        before = list(router.routes)
        frame = bytearray(_heartbeat((77, 5)).get_msgbuf())
        frame[7:10] = (9999).to_bytes(3, "little")  # an id no dialect here defines
        codec = mavlink.MAVLink(None)
        codec.robust_parsing = True
        (unknown,) = codec.parse_buffer(bytes(frame))
        assert unknown.get_type() == "UNKNOWN_9999"
        assert router.route(SERIAL2, unknown, LINKS).forward_to == ()
        assert router.routes == before


def test_a_ground_station_on_serial1_gets_an_answer_from_the_companion_on_serial0(tmp_path):
    """End to end with a real cap-companion: the ground station sees its HEARTBEAT, and a
    command addressed to it (component 191) is routed to it and answered UNSUPPORTED, so
    the station's command protocol stops retrying; the companion flies on and logs it."""
    from tests.test_companion_loss import _events
    from tests.test_link_faults import CompanionProc, _config

    with Sim(speedup=5.0) as sim:
        cfg = _config(tmp_path, sim.instance)
        comp = CompanionProc(cfg, f"tcp:127.0.0.1:{sim.port()}", tmp_path)
        gcs = connect(sim.port(serial=1), source_system=GCS[0])
        companion_id = (sim.sysid(), 191)
        try:
            _beat(gcs, mavlink.MAV_TYPE_GCS)  # a ground station announces itself
            hb = recv(gcs, "HEARTBEAT", 30, _from(companion_id))
            assert hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
            gcs.mav.command_long_send(*companion_id, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                      mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                      0, 0, 0, 0, 0, 0)
            ack = recv(gcs, "COMMAND_ACK", 30, _from(companion_id))
            assert ack.command == mavlink.MAV_CMD_REQUEST_MESSAGE
            assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
            assert (ack.target_system, ack.target_component) == GCS
            assert comp.poll().get("phase") not in (None, "DONE")
        finally:
            assert comp.stop() == 0
            gcs.close()
    events = _events(tmp_path / "run" / "uav0.mcap")
    (refused,) = [e for e in events if e["event"] == "command for the companion refused"]
    assert refused["command"] == mavlink.MAV_CMD_REQUEST_MESSAGE
    assert (refused["sender_system"], refused["sender_component"]) == GCS
