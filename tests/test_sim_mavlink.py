"""A real sim-vehicle process flown over TCP with pymavlink, as a companion or GCS would."""

from __future__ import annotations

import contextlib
import math
import socket
import time

import pytest
from pymavlink import mavutil

from mavlink_vocab.signing import key_from_passphrase, write_key
from sim_vehicle.testing import (
    Sim,
    command,
    command_int,
    connect,
    distance_m,
    drain,
    message_interval_us,
    messages,
    offset,
    position,
    recv,
    set_mode,
    sim_span,
    take_off,
    wait_armable,
    wait_until,
)

mav = mavutil.mavlink
HOME = (-35.3632621, 149.1652374, 584.0)
GUIDED, TAKEOFF, AUTO, RTL, LOITER = 15, 13, 10, 11, 12


def home_args(lat: float = HOME[0], lon: float = HOME[1], alt: float = HOME[2]) -> tuple:
    return ("--home", f"{lat},{lon},{alt}")


def heartbeat_mode(conn: mavutil.mavfile, mode: int, timeout_s: float = 15.0) -> None:
    recv(conn, "HEARTBEAT", timeout_s,
         lambda m: m.get_srcComponent() == 1 and m.custom_mode == mode)


def test_identity_streams_and_services() -> None:
    with Sim(speedup=10, args=home_args()) as sim:
        conn = connect(sim.port())
        hb = recv(conn, "HEARTBEAT", cond=lambda m: m.get_srcComponent() == 1)
        assert hb.get_srcSystem() == sim.sysid() and conn.target_system == sim.sysid()
        assert hb.type == mav.MAV_TYPE_FIXED_WING
        assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED

        assert command(conn, mav.MAV_CMD_REQUEST_MESSAGE,
                       mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED
        caps = recv(conn, "AUTOPILOT_VERSION").capabilities
        for bit in (mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
                    mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                    mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
                    mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT):
            assert caps & bit

        # GLOBAL_POSITION_INT at >= 4 Hz of simulated time; timestamps are simulated.
        stamps = [m.time_boot_ms for m in messages(conn, "GLOBAL_POSITION_INT", 1.5)]
        span_s = (stamps[-1] - stamps[0]) / 1000.0
        assert span_s > 5  # 1.5 s wall at speedup 10 (a loaded host may lag a little)
        assert (len(stamps) - 1) / span_s >= 3.9
        st = recv(conn, "SYSTEM_TIME")
        assert abs(st.time_unix_usec / 1e6 - time.time()) < 3600
        assert st.time_boot_ms > 1000

        assert command(conn, mav.MAV_CMD_GET_HOME_POSITION) == mav.MAV_RESULT_ACCEPTED
        home = recv(conn, "HOME_POSITION")
        assert home.latitude == round(HOME[0] * 1e7) and home.altitude == 584000
        ext = recv(conn, "EXTENDED_SYS_STATE")
        assert ext.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
        wait_armable(conn)

        # SET_MESSAGE_INTERVAL (simulated time) and REQUEST_DATA_STREAM change rates.
        assert command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000) == 0
        stamps = [m.time_boot_ms for m in messages(conn, "GLOBAL_POSITION_INT", 1.0)]
        rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000.0)
        assert 8.5 < rate < 11.5
        assert command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0) == 0
        conn.mav.request_data_stream_send(sim.sysid(), 1, mav.MAV_DATA_STREAM_POSITION, 2, 1)
        # In effect once the next reply is in (not after a wall-clock pause).
        assert message_interval_us(conn, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT) == 500_000
        drain(conn)
        stamps = [m.time_boot_ms for m in messages(conn, "GLOBAL_POSITION_INT", 1.0)]
        rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000.0)
        assert 1.5 < rate < 2.5
        # ArduPilot: any message it can schedule is accepted (even one the simulator does
        # not send), an id it has no ap_message for is DENIED.
        assert command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT, 1e6) == mav.MAV_RESULT_ACCEPTED
        assert command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == \
            mav.MAV_RESULT_DENIED
        assert command(conn, 31999, 1) == mav.MAV_RESULT_UNSUPPORTED

        # TIMESYNC answers with simulated nanoseconds.
        conn.mav.timesync_send(0, 123456789)
        ts = recv(conn, "TIMESYNC", cond=lambda m: m.ts1 == 123456789)
        assert ts.tc1 > 1e9

        # MAVFTP is refused at once (NAK), so MAVProxy falls back to the parameter protocol.
        t0 = time.monotonic()
        payload = [0] * 251
        payload[0], payload[3] = 7, 4  # seq 7, OpenFileRO
        conn.mav.file_transfer_protocol_send(0, sim.sysid(), 1, payload)
        nak = recv(conn, "FILE_TRANSFER_PROTOCOL", 5.0)
        assert time.monotonic() - t0 < 2.0
        assert nak.payload[3] == 129 and nak.payload[5] == 4 and nak.payload[0] == 8
        assert sim.alive()


def test_parameter_protocol_list_read_set_and_range_checks() -> None:
    with Sim(speedup=5, args=home_args()) as sim:
        conn = connect(sim.port())
        conn.mav.param_request_list_send(sim.sysid(), 1)
        values = {}
        count = None
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (count is None or len(values) < count):
            pv = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if pv is not None:
                count = pv.param_count
                values[pv.param_id] = (pv.param_value, pv.param_index)
        assert count and len(values) == count
        # ArduPlane 4.7 names and defaults; the pre-4.7 names are not listed.
        assert values["AIRSPEED_CRUISE"][0] == pytest.approx(22.0)
        assert values["MAV_SYSID"][0] == sim.sysid() and values["MAV_GCS_SYSID"][0] == 255
        assert values["FS_GCS_ENABL"][0] == 0 and values["MAV1_POSITION"][0] == 4
        assert "SYSID_THISMAV" not in values and "SR0_POSITION" not in values
        index = values["WP_LOITER_RAD"][1]

        conn.mav.param_request_read_send(sim.sysid(), 1, b"", index)
        pv = recv(conn, "PARAM_VALUE", cond=lambda m: m.param_index == index)
        assert pv.param_id == "WP_LOITER_RAD" and pv.param_value == 80
        # An old name reads (and writes) the same value, answered under the name asked for.
        conn.mav.param_request_read_send(sim.sysid(), 1, b"SYSID_THISMAV", -1)
        pv = recv(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "SYSID_THISMAV")
        assert pv.param_value == sim.sysid()

        conn.mav.param_set_send(sim.sysid(), 1, b"WP_LOITER_RAD", 90.0,
                                mav.MAV_PARAM_TYPE_INT16)
        pv = recv(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "WP_LOITER_RAD")
        assert pv.param_value == 90

        conn.mav.param_set_send(sim.sysid(), 1, b"AIRSPEED_CRUISE", 500.0,
                                mav.MAV_PARAM_TYPE_REAL32)
        pv = recv(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "AIRSPEED_CRUISE")
        assert pv.param_value == pytest.approx(22.0)  # unchanged: the set was refused
        text = recv(conn, "STATUSTEXT", cond=lambda m: "AIRSPEED_CRUISE" in m.text).text
        assert "out of range" in text
        conn.mav.param_set_send(sim.sysid(), 1, b"NO_SUCH_PARAM", 1.0, 9)
        conn.mav.param_request_read_send(sim.sysid(), 1, b"AIRSPEED_CRUISE", -1)
        # A condition on the name: ArduPilot also sends PARAM_VALUEs nobody asked for (its
        # flight statistics, every 30 s), which a bare read could take for the reply.
        assert recv(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "AIRSPEED_CRUISE")
        log = sim.wait_log("unknown parameter 'NO_SUCH_PARAM'")
        assert "AIRSPEED_CRUISE=500 out of range [12, 45]" in log

        # SIM_SPEEDUP is a parameter like the others: the clock follows it.
        conn.mav.param_set_send(sim.sysid(), 1, b"SIM_SPEEDUP", 20.0, 9)
        recv(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "SIM_SPEEDUP")
        sim.wait_log("speedup now 20x")
        first = list(messages(conn, "SYSTEM_TIME", 0.3))[-1]  # the latest, not a stale one
        t0 = time.monotonic()
        time.sleep(2.0)  # long enough that a few tenths of a stalled host change little
        last = list(messages(conn, "SYSTEM_TIME", 0.3))[-1]
        rate = (last.time_boot_ms - first.time_boot_ms) / 1000 / (time.monotonic() - t0)
        assert 14 < rate < 22
        assert sim.alive()


def test_takeoff_reposition_converges_loiters_and_refusals() -> None:
    fence = ("--fence-origin", f"{HOME[0] - 0.005},{HOME[1] - 0.005}",
             "--fence-size-m", "2000,2000", "--fence-margin-m", "100")
    with Sim(speedup=50, args=(*home_args(), *fence)) as sim:
        conn = connect(sim.port())
        assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0  # already disarmed
        take_off(conn)
        assert recv(conn, "EXTENDED_SYS_STATE", cond=lambda m: m.landed_state ==
                    mav.MAV_LANDED_STATE_IN_AIR)
        assert recv(conn, "HEARTBEAT", cond=lambda m: m.get_srcComponent() == 1
                    ).base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED

        # Refusals: outside the fence (DENIED), not GUIDED without the flag (FAILED),
        # disarm in flight (FAILED), a mode ArduPlane has but the sim does not (FAILED).
        far = offset(HOME[0], HOME[1], 3000, 0)
        assert command_int(conn, mav.MAV_CMD_DO_REPOSITION,
                           mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (-1, 1, 0, 0), *far, 80) \
            == mav.MAV_RESULT_DENIED
        target = offset(HOME[0], HOME[1], 700, 400)
        assert command_int(conn, mav.MAV_CMD_DO_REPOSITION,
                           mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (-1, 0, 0, 0), *target, 80) \
            == mav.MAV_RESULT_FAILED
        assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_FAILED
        assert set_mode(conn, 5) == mav.MAV_RESULT_FAILED
        assert command(conn, mav.MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, math.nan, math.nan,
                       math.inf) == mav.MAV_RESULT_DENIED

        # The companion's way: GUIDED, then COMMAND_INT DO_REPOSITION.
        assert set_mode(conn, GUIDED) == 0
        assert command_int(conn, mav.MAV_CMD_DO_REPOSITION,
                           mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (-1, 0, 0, 0), *target, 80) \
            == mav.MAV_RESULT_ACCEPTED
        near = wait_until(conn, lambda m: distance_m(m.lat * 1e-7, m.lon * 1e-7, *target) < 95,
                          30)
        assert abs(near.relative_alt / 1000 - 80) < 15
        sim_span(conn, 40)  # ArduPlane-style entry: over the point, then onto the circle
        dists = [distance_m(m.lat * 1e-7, m.lon * 1e-7, *target) for m in sim_span(conn, 40)]
        assert min(dists) > 65 and max(dists) < 95  # loitering at WP_LOITER_RAD 80

        # COMMAND_LONG, altitude AMSL (MAV_FRAME_GLOBAL), with a loiter radius of 120 m.
        second = offset(HOME[0], HOME[1], 200, -400)
        assert command(conn, mav.MAV_CMD_DO_REPOSITION, -1, 1, 120, 0, *second,
                       HOME[2] + 100) == mav.MAV_RESULT_ACCEPTED
        wait_until(conn, lambda m: distance_m(m.lat * 1e-7, m.lon * 1e-7, *second) < 140, 30)
        sim_span(conn, 50)
        dists = [distance_m(m.lat * 1e-7, m.lon * 1e-7, *second) for m in sim_span(conn, 40)]
        assert min(dists) > 100 and max(dists) < 140
        assert abs(position(conn).relative_alt / 1000 - 100) < 10

        # ArduPilot's guided goto: MISSION_ITEM_INT with current=2, answered by MISSION_ACK.
        third = offset(HOME[0], HOME[1], 900, 900)
        conn.mav.mission_item_int_send(sim.sysid(), 1, 0, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                       mav.MAV_CMD_NAV_WAYPOINT, 2, 0, 0, 0, 0, 0,
                                       round(third[0] * 1e7), round(third[1] * 1e7), 90)
        assert recv(conn, "MISSION_ACK").type == mav.MAV_MISSION_ACCEPTED
        wait_until(conn, lambda m: distance_m(m.lat * 1e-7, m.lon * 1e-7, *third) < 80, 30)

        assert command(conn, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH) == 0
        heartbeat_mode(conn, RTL)
        wait_until(conn, lambda m: distance_m(m.lat * 1e-7, m.lon * 1e-7, *HOME[:2]) < 100, 40)
        assert sim.alive()


def upload(conn: mavutil.mavfile, sysid: int, items: list[tuple]) -> int:
    """Mission upload (INT protocol); items are (frame, command, p1..p4, lat, lon, alt)."""
    conn.mav.mission_count_send(sysid, 1, len(items), 0)
    while True:
        msg = recv(conn, ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], 10)
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        frame, cmd, p1, p2, p3, p4, lat, lon, alt = items[msg.seq]
        conn.mav.mission_item_int_send(sysid, 1, msg.seq, frame, cmd, 0, 1, p1, p2, p3, p4,
                                       round(lat * 1e7), round(lon * 1e7), alt)


def download(conn: mavutil.mavfile, sysid: int) -> list:
    conn.mav.mission_request_list_send(sysid, 1, 0)
    count = recv(conn, "MISSION_COUNT").count
    items = []
    for seq in range(count):
        conn.mav.mission_request_int_send(sysid, 1, seq, 0)
        items.append(recv(conn, "MISSION_ITEM_INT", cond=lambda m, s=seq: m.seq == s))
    conn.mav.mission_ack_send(sysid, 1, 0, 0)
    return items


def test_four_waypoint_mission_upload_download_and_auto_flight() -> None:
    with Sim(speedup=40, args=home_args()) as sim:
        conn = connect(sim.port())
        rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        wps = [offset(HOME[0], HOME[1], n, e) for n, e in
               ((600, 0), (600, 600), (0, 600), (-300, 300))]
        items = [(mav.MAV_FRAME_GLOBAL, 16, 0, 0, 0, 0, HOME[0], HOME[1], HOME[2]),
                 (rel, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 60)]
        items += [(rel, mav.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0, lat, lon, 80) for lat, lon in wps]
        assert upload(conn, sim.sysid(), items) == mav.MAV_MISSION_ACCEPTED
        got = download(conn, sim.sysid())
        assert len(got) == 6
        assert [m.command for m in got] == [16, 22, 16, 16, 16, 16]
        assert [m.x for m in got[2:]] == [round(lat * 1e7) for lat, _ in wps]
        assert got[1].z == 60
        conn.mav.mission_request_send(sim.sysid(), 1, 3, 0)  # the float protocol too
        item = recv(conn, "MISSION_ITEM", cond=lambda m: m.seq == 3)
        assert item.x == pytest.approx(wps[1][0], abs=1e-5) and item.frame == rel  # float32

        bad = [(rel, 16, 0, 0, 0, 0, 0, 0, 80), (11, 16, 0, 0, 0, 0, HOME[0], HOME[1], 80)]
        assert upload(conn, sim.sysid(), bad) == mav.MAV_MISSION_UNSUPPORTED_FRAME
        assert len(download(conn, sim.sysid())) == 6  # a failed upload keeps the old one

        wait_armable(conn)
        assert set_mode(conn, AUTO) == 0
        assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        reached = []
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and len(reached) < 5:
            msg = conn.recv_match(type="MISSION_ITEM_REACHED", blocking=True, timeout=0.5)
            if msg is not None:
                reached.append(msg.seq)
        assert reached == [1, 2, 3, 4, 5]
        recv(conn, "STATUSTEXT", 10, lambda m: "Mission complete" in m.text)
        heartbeat_mode(conn, RTL)
        current = recv(conn, "MISSION_CURRENT")  # the last item, 5 of 5 (home not counted)
        assert (current.seq, current.total, current.mission_state) == (5, 5, 5)


def test_two_vehicles_have_their_own_ports_and_ids_and_share_one_clock() -> None:
    second_home = offset(HOME[0], HOME[1], 200, 0)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(0.5)
    args = (*home_args(), *home_args(*second_home, 600.0),
            "--out", f"udp:127.0.0.1:{udp.getsockname()[1]}")
    with Sim(count=2, speedup=10, args=args) as sim:
        a, b = connect(sim.port(0)), connect(sim.port(1))
        assert a.target_system == sim.sysid(0) and b.target_system == sim.sysid(1)
        assert sim.port(1) - sim.port(0) == 10
        pa, pb = position(a), position(b)
        assert distance_m(pa.lat * 1e-7, pa.lon * 1e-7, pb.lat * 1e-7, pb.lon * 1e-7) == \
            pytest.approx(200, abs=1)
        assert pb.alt == 600_000
        # The UDP output carries both vehicles; replies to a vehicle's address reach it.
        parser = mav.MAVLink(None, 255, 190)
        parser.robust_parsing = True
        sources: dict[int, tuple] = {}
        deadline = time.monotonic() + 10
        while len(sources) < 2 and time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                data, addr = udp.recvfrom(65536)
                for msg in parser.parse_buffer(data) or []:
                    if msg.get_type() == "HEARTBEAT":
                        sources[msg.get_srcSystem()] = addr
        assert set(sources) == {sim.sysid(0), sim.sysid(1)}
        request = mav.MAVLink_command_long_message(sim.sysid(1), 1, mav.MAV_CMD_REQUEST_MESSAGE,
                                                   0, 148, 0, 0, 0, 0, 0, 0)
        udp.sendto(request.pack(mav.MAVLink(None, 255, 190)), sources[sim.sysid(1)])
        acked = False
        while not acked and time.monotonic() < deadline + 5:
            with contextlib.suppress(TimeoutError):
                data, _ = udp.recvfrom(65536)
                acked = any(m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == sim.sysid(1)
                            for m in parser.parse_buffer(data) or [])
        assert acked
        udp.close()
        # One clock: the same instant reads the same simulated time on both.
        for conn in (a, b):
            command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_SYSTEM_TIME,
                    50_000)
        time.sleep(0.5)
        for conn in (a, b):  # drop what is buffered: compare fresh messages only
            drain(conn)
        ta, tb = recv(a, "SYSTEM_TIME").time_boot_ms, recv(b, "SYSTEM_TIME").time_boot_ms
        assert abs(ta - tb) < 1500  # a few ticks apart at most
        # Commands for the other vehicle on this port are ignored (no ACK), and logged.
        a.mav.command_long_send(sim.sysid(1), 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                0, 0, 0, 0, 0, 0)
        assert a.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.5) is None
        sim.wait_log(f"ignored COMMAND_LONG for system {sim.sysid(1)}")
        wait_armable(b)
        assert set_mode(b, TAKEOFF) == 0
        assert command(b, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        heartbeat_mode(b, TAKEOFF)
        drain(a)  # a's state after b armed and took off, not a buffered earlier one
        hb_a = recv(a, "HEARTBEAT", cond=lambda m: m.get_srcComponent() == 1)
        assert hb_a.custom_mode == 0 and not hb_a.base_mode & 128


def test_link_loss_failsafe_after_companion_heartbeats_stop() -> None:
    params = ("--param", "FS_LONG_TIMEOUT=3", "--param", "SIM_FS_WALL_S=0.5")
    with Sim(speedup=20, args=home_args() + params) as sim:
        conn = connect(sim.port())
        companion = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.port()}",
                                               source_system=sim.sysid(), source_component=191)
        beat_until = time.monotonic() + 30

        def beat() -> None:
            companion.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER,
                                         mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        # As the companion will: its own system id becomes the GCS id, and the failsafe on
        # (ArduPlane's defaults are MAV_GCS_SYSID 255 and FS_GCS_ENABL 0).
        for name, value in ((b"MAV_GCS_SYSID", sim.sysid()), (b"FS_GCS_ENABL", 1)):
            companion.mav.param_set_send(sim.sysid(), 1, name, float(value),
                                         mav.MAV_PARAM_TYPE_INT16)
            pv = recv(companion, "PARAM_VALUE", cond=lambda m, n=name: m.param_id == n.decode())
            assert pv.param_value == value
        wait_armable(conn)
        assert set_mode(conn, TAKEOFF) == 0
        assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        while time.monotonic() < beat_until:  # keep the link alive through the takeoff
            beat()
            msg = conn.recv_match(type="EXTENDED_SYS_STATE", blocking=True, timeout=0.05)
            if msg is not None and msg.landed_state == mav.MAV_LANDED_STATE_IN_AIR:
                break
        for _ in range(20):  # 2 s of wall time = 40 s simulated, still beating: no failsafe
            beat()
            time.sleep(0.1)
        drain(conn)  # what came during the window: the mode now, and a failsafe text after it
        assert recv(conn, "HEARTBEAT", cond=lambda m: m.get_srcComponent() == 1
                    ).custom_mode == TAKEOFF
        companion.close()  # silence
        text = recv(conn, "STATUSTEXT", 10, lambda m: "Failsafe" in m.text).text
        assert "RTL" in text
        heartbeat_mode(conn, RTL)
        assert recv(conn, "HEARTBEAT", cond=lambda m: m.get_srcComponent() == 1
                    ).system_status == mav.MAV_STATE_CRITICAL
        sim.wait_log("Failsafe: no GCS heartbeat")


def test_fence_breach_switches_to_rtl() -> None:
    fence = ("--fence-origin", f"{HOME[0]},{HOME[1]}", "--fence-size-m", "1000,1000",
             "--fence-margin-m", "100")
    with Sim(speedup=25, args=home_args() + fence) as sim:
        conn = connect(sim.port())
        take_off(conn)
        edge = offset(HOME[0], HOME[1], 960, 500)
        assert set_mode(conn, GUIDED) == 0
        assert command_int(conn, mav.MAV_CMD_DO_REPOSITION,
                           mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (-1, 0, 0, 0), *edge, 80) == 0
        wait_until(conn, lambda m: distance_m(m.lat * 1e-7, m.lon * 1e-7, *edge) < 95, 30)
        conn.mav.param_set_send(sim.sysid(), 1, b"FENCE_MARGIN", 0.0, 9)  # now it's outside
        text = recv(conn, "STATUSTEXT", 15, lambda m: "Fence" in m.text).text
        assert "breached" in text
        heartbeat_mode(conn, RTL)
        status = recv(conn, "FENCE_STATUS", 10, lambda m: m.breach_count >= 1)
        assert status.breach_count >= 1


def test_bad_input_never_stops_the_simulator() -> None:
    with Sim(speedup=10, args=(*home_args(), "--boot-s", "1e6")) as sim:
        raw = socket.create_connection(("127.0.0.1", sim.port()), timeout=5)
        raw.sendall(b"\x00\x01garbage\xfe\x05\x00junk\xfd\x09\x00\x00\x00" + bytes(range(256)))
        raw.sendall(b"\xfd" * 50)
        raw.close()
        sim.wait_log("are not MAVLink")
        conn = connect(sim.port())
        # Pre-arm checks refuse arming (the sim is still "booting").
        assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_FAILED
        assert "PreArm" in recv(conn, "STATUSTEXT", 5, lambda m: "PreArm" in m.text).text
        health = recv(conn, "SYS_STATUS").onboard_control_sensors_health
        assert not health & mav.MAV_SYS_STATUS_PREARM_CHECK
        # Other system ids, NaN parameters, nonsense modes, a stray mission item.
        conn.mav.command_long_send(200 if sim.sysid() != 200 else 201, 1,
                                   mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert command(conn, mav.MAV_CMD_DO_SET_MODE, math.nan, math.nan) == \
            mav.MAV_RESULT_DENIED
        assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 7) == mav.MAV_RESULT_DENIED
        assert set_mode(conn, 99) == mav.MAV_RESULT_FAILED
        conn.mav.mission_item_int_send(sim.sysid(), 1, 3, 6, 16, 0, 1, 0, 0, 0, 0, 1, 1, 50)
        conn.mav.param_set_send(sim.sysid(), 1, b"TKOFF_ALT", float("nan"), 4)
        conn.mav.param_set_send(sim.sysid(), 1, b"WP_RADIUS", 1.5, 4)
        conn.mav.set_mode_send(sim.sysid(), 1, 77)
        assert recv(conn, "COMMAND_ACK", cond=lambda m: m.command == 11).result == \
            mav.MAV_RESULT_FAILED
        log = sim.wait_log("WP_RADIUS=1.5 must be an integer")
        assert "ignored COMMAND_LONG for system" in log
        assert "TKOFF_ALT=nan is not a finite number" in log
        assert "without an upload in progress" in log
        assert recv(conn, "HEARTBEAT", cond=lambda m: m.get_srcComponent() == 1)
        assert sim.alive()
    assert sim.proc.returncode == 0  # SIGTERM: a clean exit


def test_signing_drops_unsigned_commands_and_accepts_signed_ones(tmp_path) -> None:
    key_file = tmp_path / "key"
    key = key_from_passphrase("correct horse battery staple")  # as a ground station makes it
    write_key(key_file, key)
    with Sim(speedup=5, args=(*home_args(), "--signing-key", str(key_file))) as sim:
        plain = connect(sim.port())
        assert recv(plain, "HEARTBEAT")._signed is False  # unverified without a key ...
        plain.mav.command_long_send(sim.sysid(), 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148,
                                    0, 0, 0, 0, 0, 0)
        assert plain.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.5) is None
        sim.wait_log("dropped unsigned COMMAND_LONG")

        signed = connect(sim.port())
        signed.setup_signing(key, sign_outgoing=True)
        assert command(signed, mav.MAV_CMD_REQUEST_MESSAGE, 148) == mav.MAV_RESULT_ACCEPTED
        assert recv(signed, "AUTOPILOT_VERSION")._signed  # ... verified with it

        wrong = connect(sim.port())
        wrong.setup_signing(bytes(32), sign_outgoing=True)
        wrong.mav.command_long_send(sim.sysid(), 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148,
                                    0, 0, 0, 0, 0, 0)
        assert wrong.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.5) is None
        sim.wait_log("dropped badly signed COMMAND_LONG")


def test_px4_flavour_speaks_px4_modes_and_needs_change_mode() -> None:
    with Sim(speedup=25, args=(*home_args(), "--flavour", "px4")) as sim:
        conn = connect(sim.port())
        hb = recv(conn, "HEARTBEAT", cond=lambda m: m.get_srcComponent() == 1)
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4
        wait_armable(conn)
        # PX4 style: NAV_TAKEOFF switches to AUTO.TAKEOFF, then arm.
        assert command(conn, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                       HOME[2] + 60) == 0
        assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        heartbeat_mode(conn, (4 << 16) | (2 << 24))
        # PX4 ends a finished takeoff in AUTO.LOITER by itself, at the takeoff altitude.
        heartbeat_mode(conn, (4 << 16) | (3 << 24), 30)
        assert position(conn).relative_alt > 58_000
        target = offset(HOME[0], HOME[1], 500, 500)
        assert command(conn, mav.MAV_CMD_DO_SET_MODE, 1, 4, 5) == 0  # AUTO.RTL
        assert command_int(conn, mav.MAV_CMD_DO_REPOSITION, mav.MAV_FRAME_GLOBAL_INT,
                           (-1, 0, 0, math.nan), *target, HOME[2] + 80) == mav.MAV_RESULT_DENIED
        # Only AMSL frames (GLOBAL_INT, GLOBAL): a relative-altitude one is result 9, as the
        # real PX4 says.
        assert command_int(conn, mav.MAV_CMD_DO_REPOSITION, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                           (-1, 1, 0, math.nan), *target, 80) == 9
        heartbeat_mode(conn, (4 << 16) | (5 << 24))  # still AUTO.RTL: not flown
        assert command_int(conn, mav.MAV_CMD_DO_REPOSITION, mav.MAV_FRAME_GLOBAL_INT,
                           (-1, 1, 0, math.nan), *target, HOME[2] + 80) == 0
        heartbeat_mode(conn, (4 << 16) | (3 << 24))  # AUTO.LOITER
        wait_until(conn, lambda m: distance_m(m.lat * 1e-7, m.lon * 1e-7, *target) < 80, 30)
