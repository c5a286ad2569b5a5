"""The mission protocol as ArduPlane runs it, on a real sim-vehicle with pymavlink: slot 0 is
home (an uploaded item 0 is never flown), MISSION_CURRENT leaves home out of the total and
says when the mission is complete, MISSION_START is a switch to AUTO (in AUTO it changes
nothing, so MAVSDK's mode-then-MISSION_START does not restart a mission)."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.testing import Sim, command, connect, offset, recv, wait_armable

HOME = (-35.3632621, 149.1652374, 584.0)


def _upload(conn, sysid: int, rows: list[tuple[int, int, float, float, float]]) -> int:
    items = [mavlink.MAVLink_mission_item_int_message(
        sysid, 1, k, frame, cmd, 0, 1, 0, 0, 0, 0, round(lat * 1e7), round(lon * 1e7), alt, 0)
        for k, (cmd, frame, lat, lon, alt) in enumerate(rows)]
    conn.mav.mission_count_send(sysid, 1, len(items), 0)
    while True:
        msg = recv(conn, ["MISSION_REQUEST_INT", "MISSION_ACK"], 10)
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        conn.mav.send(items[msg.seq])


def test_arduplane_mission_reporting_and_mission_start() -> None:
    with Sim(speedup=20, args=("--home", "{},{},{}".format(*HOME))) as sim:
        conn = connect(sim.port())
        sysid = sim.sysid()
        far = offset(HOME[0], HOME[1], 3000, 0)
        # Item 0 is a far waypoint: ArduPilot stores home over it, so it is never flown.
        rows = [(16, 6, *far, 60.0), (22, 6, 0.0, 0.0, 50.0),
                (16, 6, *offset(HOME[0], HOME[1], 600, 0), 60.0),
                (16, 6, *offset(HOME[0], HOME[1], 600, 2500), 60.0)]
        assert _upload(conn, sysid, rows) == mavlink.MAV_MISSION_ACCEPTED
        current = recv(conn, "MISSION_CURRENT")
        assert (current.total, current.mission_state) == (3, 2)  # home not counted; not started
        conn.mav.mission_request_int_send(sysid, 1, 0, 0)
        home_item = recv(conn, "MISSION_ITEM_INT", 10, lambda m: m.seq == 0)
        assert home_item.frame == 0 and abs(home_item.x - round(HOME[0] * 1e7)) <= 1

        wait_armable(conn)
        assert command(conn, mavlink.MAV_CMD_DO_SET_MODE, 1, 10) == 0  # AUTO
        assert command(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert recv(conn, "MISSION_ITEM_REACHED", 60, lambda m: m.seq == 2).seq == 2
        recv(conn, "MISSION_CURRENT", 10, lambda m: m.seq == 3 and m.mission_state == 3)
        assert command(conn, mavlink.MAV_CMD_MISSION_START, 2, 3) == mavlink.MAV_RESULT_DENIED
        # MISSION_START in AUTO: accepted, and the mission goes on with item 3 for the 20
        # simulated seconds after its ACK (a restart would reach items 1 and 2 again).
        sent = recv(conn, "GLOBAL_POSITION_INT").time_boot_ms
        conn.mav.command_long_send(sysid, 1, mavlink.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0,
                                   0, 0)
        acks = []
        first = None  # the vehicle time of the first position after the ACK
        while True:
            msg = recv(conn, ["MISSION_CURRENT", "MISSION_ITEM_REACHED", "GLOBAL_POSITION_INT",
                              "COMMAND_ACK"], 10)
            kind = msg.get_type()
            assert kind != "MISSION_ITEM_REACHED", f"item {msg.seq} reached again"
            if kind == "COMMAND_ACK":
                acks.append((msg.command, msg.result))
            elif kind == "MISSION_CURRENT":
                assert msg.seq == 3, msg
            elif first is None and acks:
                first = msg.time_boot_ms
            elif (first is not None and msg.time_boot_ms - first > 20_000) or (
                    first is None and msg.time_boot_ms - sent > 30_000):  # no ACK at all
                break
        assert acks == [(mavlink.MAV_CMD_MISSION_START, 0)]
        recv(conn, "MISSION_ITEM_REACHED", 120, lambda m: m.seq == 3)
        done = recv(conn, "MISSION_CURRENT", 10, lambda m: m.mission_state == 5)
        assert (done.seq, done.total) == (3, 3)
        recv(conn, "HEARTBEAT", 10, lambda h: h.custom_mode == 11)  # then RTL, as ArduPlane
        conn.close()
        assert sim.alive()


def test_px4_mission_counts_from_zero_and_holds_at_the_end() -> None:
    with Sim(speedup=20, args=("--flavour", "px4", "--home", "{},{},{}".format(*HOME))) as sim:
        conn = connect(sim.port())
        sysid = sim.sysid()
        rows = [(22, 6, *HOME[:2], 50.0), (16, 6, *offset(HOME[0], HOME[1], 600, 0), 60.0),
                (16, 6, *offset(HOME[0], HOME[1], 600, 600), 60.0)]
        assert _upload(conn, sysid, rows) == mavlink.MAV_MISSION_ACCEPTED
        assert recv(conn, "MISSION_CURRENT").total == 3  # no home slot on PX4
        wait_armable(conn)
        assert command(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert command(conn, mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 4) == 0  # AUTO.MISSION
        reached = [recv(conn, "MISSION_ITEM_REACHED", 120).seq for _ in rows]
        assert reached == [0, 1, 2]  # the takeoff item, then both waypoints
        done = recv(conn, "MISSION_CURRENT", 10, lambda m: m.mission_state == 5)
        assert (done.seq, done.total) == (2, 3)
        recv(conn, "HEARTBEAT", 10, lambda h: h.custom_mode == 0x03040000)  # AUTO.LOITER
        conn.close()
        assert sim.alive()
