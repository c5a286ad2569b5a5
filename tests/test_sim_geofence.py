"""Uploaded geofences: the zone geometry and how zones combine per flavour, the autopilot
enforcing them, and the fence transfer over the mission protocol on a real sim-vehicle."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import Mode
from sim_vehicle.autopilot.geofence import (
    CMD_FENCE_CIRCLE_EXCLUSION,
    CMD_FENCE_CIRCLE_INCLUSION,
    CMD_FENCE_POLYGON_EXCLUSION,
    CMD_FENCE_POLYGON_INCLUSION,
    CMD_FENCE_RETURN_POINT,
    FenceError,
    parse_fence,
)
from sim_vehicle.testing import Sim, connect, offset, recv
from tests.test_sim_autopilot import GEO, airborne, fly, make

FENCE = 1  # MAV_MISSION_TYPE_FENCE


def _e7(east_m: float, north_m: float) -> tuple[int, int]:
    lat, lon = GEO.to_lat_lon_deg(np.array([east_m, north_m]))
    return round(float(lat) * 1e7), round(float(lon) * 1e7)


def _square(command: int, x0: float, y0: float, size: float, seq0: int = 0) -> list:
    corners = ((x0, y0), (x0 + size, y0), (x0 + size, y0 + size), (x0, y0 + size))
    return [(seq0 + k, command, 0, 4.0, *_e7(*c)) for k, c in enumerate(corners)]


def test_polygons_and_circles_with_each_flavours_rule() -> None:
    items = (_square(CMD_FENCE_POLYGON_INCLUSION, 0, 0, 1000)
             + _square(CMD_FENCE_POLYGON_INCLUSION, 500, 0, 1000, 4)
             + [(8, CMD_FENCE_CIRCLE_EXCLUSION, 0, 100.0, *_e7(800, 800))])
    points = np.array([[250, 500], [750, 500], [1250, 500], [800, 820], [2000, 500]])
    ardupilot = parse_fence(items, GEO, union=False)  # inside every inclusion zone
    px4 = parse_fence(items, GEO, union=True)  # inside any
    assert ardupilot.breached(points).tolist() == [True, False, True, True, True]
    assert px4.breached(points).tolist() == [False, False, False, True, True]
    assert len(ardupilot.zones) == 3 and len(ardupilot.items) == 9
    circle = parse_fence([(0, CMD_FENCE_CIRCLE_INCLUSION, 5, 300.0, *_e7(0, 0)),
                          (1, CMD_FENCE_RETURN_POINT, 5, 0.0, *_e7(10, 10))], GEO, False)
    assert circle.breached(np.array([[0, 290], [0, 310]])).tolist() == [False, True]
    assert circle.return_point_enu_m == pytest.approx((10, 10), abs=0.01)
    assert parse_fence([], GEO, False).breached(np.array([[1e6, 1e6]])).tolist() == [False]


@pytest.mark.parametrize(("items", "field", "text"), [
    (_square(CMD_FENCE_POLYGON_INCLUSION, 0, 0, 100)[:3], "param1", "not 4 consecutive"),
    ([(0, CMD_FENCE_POLYGON_EXCLUSION, 0, 2.0, *_e7(0, 0)),
      (1, CMD_FENCE_POLYGON_EXCLUSION, 0, 2.0, *_e7(9, 9))], "param1", "vertex count 2"),
    ([(0, CMD_FENCE_CIRCLE_INCLUSION, 0, 0.0, *_e7(0, 0))], "param1", "radius 0"),
    ([(0, 16, 0, 0.0, *_e7(0, 0))], "command", "not a fence item"),
    ([(0, CMD_FENCE_CIRCLE_INCLUSION, 0, 50.0, 0, 0)], "x", "0/0"),
    ([(0, CMD_FENCE_CIRCLE_INCLUSION, 0, 50.0, 950_000_000, 0)], "x", "latitude 95"),
])
def test_bad_fence_lists_name_the_item_and_field(items, field, text) -> None:
    with pytest.raises(FenceError, match=text) as err:
        parse_fence(items, GEO, union=False)
    assert err.value.field_name == field


def test_autopilot_enforces_an_uploaded_fence_and_refuses_targets_outside() -> None:
    ap = airborne(make(1, FENCE_ENABLE=1))
    square = _square(CMD_FENCE_POLYGON_INCLUSION, -1500, -1500, 3000)
    hole = [(4, CMD_FENCE_CIRCLE_EXCLUSION, 0, 150.0, *_e7(0, 700))]
    ap.set_geofence(0, parse_fence(square + hole, GEO, union=False))
    assert ap.fence_enabled()[0] and ap.has_geofence(0)
    assert ap.reposition(0, np.array([1600.0, 0.0]), 80.0, change_mode=True).result == 2
    assert ap.reposition(0, np.array([0.0, 700.0]), 80.0, change_mode=True).result == 2
    assert ap.reposition(0, np.array([0.0, 1200.0]), 80.0, change_mode=True).ok
    fly(ap, 60)  # the straight way there crosses the hole
    events = [e.kind for e in ap.drain_events()]
    assert "fence_breach" in events and ap.mode[0] == Mode.RTL
    fly(ap, 60)
    assert not ap.fence_breached[0] and ap.fence_breach_count[0] == 1
    # Breached, then the fence is cleared: the breach ends with it.
    ap.set_mode(0, Mode.GUIDED)
    ap.set_geofence(0, parse_fence(_square(CMD_FENCE_POLYGON_INCLUSION, 5000, 5000, 100), GEO,
                                   union=False))
    fly(ap, 1)
    assert ap.fence_breached[0] and ap.mode[0] == Mode.RTL
    ap.set_geofence(0, parse_fence([], GEO, union=False))
    fly(ap, 1)
    assert not ap.fence_breached[0] and not ap.has_geofence(0)
    # Off: not checked (ArduPilot's FENCE_ENABLE); no zones: nothing to check.
    ap.params.set(0, "FENCE_ENABLE", 0)
    assert ap.reposition(0, np.array([0.0, 700.0]), 80.0, change_mode=True).ok


def test_prearm_fails_outside_an_enabled_fence_and_px4_checks_it_unless_gf_action_none(
) -> None:
    ap = make(1, FENCE_ENABLE=1)
    fly(ap, 1.1)
    ap.set_geofence(0, parse_fence(_square(CMD_FENCE_POLYGON_INCLUSION, 500, 500, 500), GEO,
                                   union=False))
    assert not ap.prearm_ok()[0] and "outside the fence" in ap.prearm_failures(0)[0]
    px4 = make(1, flavour="px4")
    px4.set_geofence(0, parse_fence(_square(CMD_FENCE_POLYGON_INCLUSION, 500, 500, 500), GEO,
                                    union=True))
    assert px4.fence_enabled()[0]  # PX4: any uploaded geofence is checked ...
    px4.params.set(0, "GF_ACTION", 0)
    assert not px4.fence_enabled()[0]  # ... unless its action is "none"


# --- the wire: real sim-vehicle, pymavlink client ---------------------------------------

def _upload(conn, sysid: int, items: list[mavlink.MAVLink_message]) -> int:
    """A fence upload as a ground station runs it; returns the MISSION_ACK result."""
    conn.mav.mission_count_send(sysid, 1, len(items), FENCE)
    while True:
        msg = recv(conn, ["MISSION_REQUEST_INT", "MISSION_ACK"], 10,
                   lambda m: m.mission_type == FENCE)
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        conn.mav.send(items[msg.seq])


def _download(conn, sysid: int) -> list:
    conn.mav.mission_request_list_send(sysid, 1, FENCE)
    count = recv(conn, "MISSION_COUNT", 10, lambda m: m.mission_type == FENCE).count
    out = []
    for seq in range(count):
        conn.mav.mission_request_int_send(sysid, 1, seq, FENCE)
        out.append(recv(conn, "MISSION_ITEM_INT", 10,
                        lambda m, s=seq: m.seq == s and m.mission_type == FENCE))
    return out


def test_fence_transfer_on_the_wire_keeps_the_old_fence_when_a_list_is_bad() -> None:
    home = (-35.3632621, 149.1652374, 584.0)
    with Sim(speedup=10, args=("--home", "{},{},{}".format(*home))) as sim:
        conn = connect(sim.port())
        sysid = sim.sysid()
        corners = [offset(home[0], home[1], n, e) for n, e in
                   ((-800, -800), (-800, 800), (800, 800), (800, -800))]
        good = [mavlink.MAVLink_mission_item_int_message(
            sysid, 1, k, 0, CMD_FENCE_POLYGON_INCLUSION, 0, 1, 4, 0, 0, 0,
            round(lat * 1e7), round(lon * 1e7), 0, FENCE) for k, (lat, lon) in
            enumerate(corners)]
        assert _upload(conn, sysid, good) == mavlink.MAV_MISSION_ACCEPTED
        back = _download(conn, sysid)
        assert [(m.command, m.param1, m.x, m.y) for m in back] == [
            (m.command, m.param1, m.x, m.y) for m in good]
        # A triangle announced as a square: refused, naming param1; the square stays.
        bad = [mavlink.MAVLink_mission_item_int_message(
            sysid, 1, k, 0, CMD_FENCE_POLYGON_EXCLUSION, 0, 1, 4, 0, 0, 0, m.x, m.y, 0, FENCE)
            for k, m in enumerate(good[:3])]
        assert _upload(conn, sysid, bad) == mavlink.MAV_MISSION_INVALID_PARAM1
        text = recv(conn, "STATUSTEXT", 5, lambda m: "Fence" in m.text).text
        assert "fence item 0" in text
        assert len(_download(conn, sysid)) == 4
        # The mission is a separate list: a mission download still sees home only.
        conn.mav.mission_request_list_send(sysid, 1, 0)
        assert recv(conn, "MISSION_COUNT", 10, lambda m: m.mission_type == 0).count == 1
        # SYS_STATUS: a fence is loaded (present), not yet enabled, healthy.
        status = recv(conn, "SYS_STATUS", 5)
        assert status.onboard_control_sensors_present & 0x100000
        assert not status.onboard_control_sensors_enabled & 0x100000
        assert status.onboard_control_sensors_health & 0x100000
        conn.mav.mission_clear_all_send(sysid, 1, FENCE)
        ack = recv(conn, "MISSION_ACK", 10, lambda m: m.mission_type == FENCE)
        assert ack.type == mavlink.MAV_MISSION_ACCEPTED and _download(conn, sysid) == []
        conn.close()
        assert sim.alive()
