"""Pure tests of the batched autopilot, parameters, clock, streams and framing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import (
    FLAVOUR_PX4,
    base_mode,
    custom_mode,
    decode_ardupilot,
    decode_px4,
)
from sim_vehicle.autopilot import (
    CMD_DO_JUMP,
    CMD_NAV_LOITER_TIME,
    CMD_NAV_TAKEOFF,
    CMD_NAV_WAYPOINT,
    Autopilot,
    FenceBox,
    Landed,
    MissionItem,
    Mode,
    Result,
)
from sim_vehicle.clock import SimClock
from sim_vehicle.dynamics import G_M_S2
from sim_vehicle.params import ParamError, ParamTable
from sim_vehicle.telemetry import STREAM_INDEX, StreamSchedule, TelemetryEncoder
from sim_vehicle.wire import Framer
from swarm_shared.geo import GeoOrigin

GEO = GeoOrigin(-35.36, 149.16, 500.0)
DT = 0.05


def make(n: int = 1, fence: FenceBox | None = None, flavour: str = "ardupilot",
         **params: float) -> Autopilot:
    table = ParamTable(n, params)
    homes = np.stack([np.arange(n) * 30.0, np.zeros(n)], axis=-1)
    return Autopilot(table, GEO, homes, np.full(n, 500.0), 0.0, fence=fence, flavour=flavour,
                     boot_s=1.0)


def fly(ap: Autopilot, seconds: float) -> None:
    for _ in range(round(seconds / DT)):
        ap.step(DT)


def airborne(ap: Autopilot) -> Autopilot:
    fly(ap, 1.1)
    for i in range(ap.n):
        assert ap.set_mode(i, Mode.TAKEOFF).ok
        assert ap.arm(i).ok
    fly(ap, 40)
    assert (ap.landed == Landed.IN_AIR).all()
    return ap


def circle_radius(ap: Autopilot, center: np.ndarray, seconds: float, i: int = 0) -> tuple:
    d = []
    for _ in range(round(seconds / DT)):
        ap.step(DT)
        d.append(float(np.hypot(*(ap.state.pos_enu_m[i] - center))))
    return min(d), max(d), float(np.mean(d))


def test_takeoff_climbs_to_tkoff_alt_then_loiters_ahead() -> None:
    ap = make(1)
    fly(ap, 0.5)
    assert ap.arm(0).result == Result.FAILED  # pre-arm: still booting
    fly(ap, 0.6)
    assert ap.set_mode(0, Mode.TAKEOFF).ok and ap.arm(0).ok
    fly(ap, 2)
    assert ap.landed[0] == Landed.TAKEOFF and ap.state.alt_m[0] == 0  # ground roll
    fly(ap, 60)
    assert ap.landed[0] == Landed.IN_AIR
    assert abs(ap.state.alt_m[0] - 50) < 1
    lo, hi, _ = circle_radius(ap, np.array([0.0, 200.0]), 30)
    assert lo > 70 and hi < 95  # WP_LOITER_RAD 80 around the point TKOFF_DIST ahead
    kinds = [e.kind for e in ap.drain_events()]
    assert "takeoff" in kinds and "takeoff_complete" in kinds


@pytest.mark.parametrize(("speed", "expected"), [(20.0, 40.8), (40.0, 163.1)])
def test_loiter_radius_never_below_minimum_turn_radius(speed: float, expected: float) -> None:
    assert speed**2 / (G_M_S2 * math.tan(math.radians(45))) == pytest.approx(expected, abs=0.1)
    ap = airborne(make(1, AIRSPEED_CRUISE=speed, WP_LOITER_RAD=10, ROLL_LIMIT_DEG=45))
    target = np.array([0.0, 1500.0])
    assert ap.reposition(0, target, 80.0, change_mode=True).ok
    fly(ap, 200)
    lo, _hi, mean = circle_radius(ap, target, 2 * math.pi * expected / speed)
    assert lo > expected * 0.95
    assert mean == pytest.approx(expected, rel=0.06)


def test_guided_reposition_converges_and_loiters_until_the_next_one() -> None:
    ap = airborne(make(1))
    first = np.array([800.0, 600.0])
    assert ap.reposition(0, first, 120.0, change_mode=True).ok
    assert ap.mode[0] == Mode.GUIDED
    fly(ap, 120)
    lo, hi, _ = circle_radius(ap, first, 30)
    assert lo > 70 and hi < 90 and abs(ap.state.alt_m[0] - 120) < 1  # WP_LOITER_RAD 80
    second = np.array([-500.0, 900.0])
    assert ap.reposition(0, second, 80.0, radius_m=150.0, ccw=True).ok  # already GUIDED
    fly(ap, 120)
    lo, hi, _ = circle_radius(ap, second, 40)
    assert lo > 140 and hi < 160


def test_reposition_outside_guided_needs_change_mode_and_px4_denies() -> None:
    ap = airborne(make(1))
    assert ap.set_mode(0, Mode.LOITER).ok
    out = ap.reposition(0, np.array([500.0, 500.0]), 100.0)
    assert out.result == Result.FAILED and "CHANGE_MODE" in out.reason
    px4 = airborne(make(1, flavour=FLAVOUR_PX4))
    assert px4.set_mode(0, Mode.RTL).ok
    assert px4.reposition(0, np.array([500.0, 500.0]), 100.0).result == Result.DENIED
    assert px4.set_mode(0, Mode.LOITER).ok  # Hold: PX4 moves the loiter point
    assert px4.reposition(0, np.array([500.0, 500.0]), 100.0).ok


def _wp(seq: int, east: float, north: float, alt: float = 80.0,
        command: int = CMD_NAV_WAYPOINT, **kw: float) -> MissionItem:
    return MissionItem(seq=seq, frame=6, command=command, pos_enu_m=(east, north),
                       alt_rel_m=alt, **kw)


def test_auto_mission_with_takeoff_waypoints_and_jump_then_rtl() -> None:
    ap = make(1)
    items = [_wp(0, 0, 0, 0), MissionItem(seq=1, frame=6, command=CMD_NAV_TAKEOFF,
                                          alt_rel_m=60.0),
             _wp(2, 0, 800), _wp(3, 800, 800), _wp(4, 800, 0),
             MissionItem(seq=5, frame=2, command=CMD_DO_JUMP, param1=2, param2=1),
             _wp(6, 0, 0, 100)]
    ap.set_mission(0, items)
    fly(ap, 1.1)
    assert ap.set_mode(0, Mode.AUTO).ok and ap.arm(0).ok
    reached = []
    for _ in range(round(600 / DT)):
        ap.step(DT)
        reached += [e.data["seq"] for e in ap.drain_events() if e.kind == "mission_item_reached"]
        if ap.mode[0] == Mode.RTL:
            break
    assert reached == [1, 2, 3, 4, 2, 3, 4, 6]  # DO_JUMP repeats 2..4 once
    assert ap.mode[0] == Mode.RTL and ap.mission_complete[0]


def test_auto_refuses_an_empty_mission_and_loiter_time_holds() -> None:
    ap = airborne(make(1))
    assert ap.set_mode(0, Mode.AUTO).result == Result.FAILED
    ap.set_mission(0, [_wp(0, 0, 0, 0), _wp(1, 600, 600, 80, CMD_NAV_LOITER_TIME,
                                            param1=30.0), _wp(2, 0, 600)])
    assert ap.set_mode(0, Mode.AUTO).ok
    t_reached = None
    for _ in range(round(200 / DT)):
        ap.step(DT)
        for e in ap.drain_events():
            if e.kind == "mission_item_reached" and e.data["seq"] == 1:
                t_reached = ap.t_s
        if t_reached:
            break
    assert t_reached is not None and ap.mission_seq[0] == 2


def test_fence_denies_targets_outside_and_breach_triggers_rtl() -> None:
    fence = FenceBox(-500.0, -500.0, 1500.0, 1500.0)
    ap = airborne(make(1, fence=fence, FENCE_ENABLE=1, FENCE_MARGIN=100))
    out = ap.reposition(0, np.array([1650.0, 0.0]), 80.0, change_mode=True)
    assert out.result == Result.DENIED and "fence" in out.reason
    assert ap.reposition(0, np.array([1460.0, 0.0]), 80.0, change_mode=True).ok
    fly(ap, 100)
    assert ap.mode[0] == Mode.GUIDED and not ap.fence_breached[0]
    ap.params.set(0, "FENCE_MARGIN", 0)  # the loiter circle is now partly outside
    fly(ap, 30)
    events = ap.drain_events()
    assert any(e.kind == "fence_breach" for e in events)
    assert ap.mode[0] == Mode.RTL and ap.fence_breach_count[0] >= 1


def test_link_loss_failsafe_rtl_or_loiter_and_recovery() -> None:
    ap = airborne(make(2, FS_GCS_ENABL=1, FS_LONG_TIMEOUT=5, SIM_FS_WALL_S=0))
    ap.params.set(1, "FS_LONG_ACTN", 2)
    for i in range(2):
        assert ap.reposition(i, np.array([600.0, 600.0]), 80.0, change_mode=True).ok
        ap.heartbeat(i, wall_s=0.0)
    for _ in range(round(4 / DT)):  # beating: no failsafe
        ap.step(DT)
        ap.heartbeat(0, 0.0)
        ap.heartbeat(1, 0.0)
    assert not ap.fs_active.any()
    fly(ap, 5.5)
    assert ap.fs_active.all()
    assert ap.mode[0] == Mode.RTL and ap.mode[1] == Mode.LOITER
    texts = [e.text for e in ap.drain_events() if e.kind == "failsafe"]
    assert len(texts) == 2 and "RTL" in texts[0] and "LOITER" in texts[1]
    ap.heartbeat(0, 0.0)
    assert not ap.fs_active[0]
    assert any(e.kind == "failsafe_cleared" for e in ap.drain_events())


def test_failsafe_waits_for_wall_time_floor_and_first_heartbeat() -> None:
    ap = airborne(make(1, FS_GCS_ENABL=1, FS_LONG_TIMEOUT=2, SIM_FS_WALL_S=2.5))
    fly(ap, 10)  # never heard a GCS: no failsafe (ArduPlane does the same)
    assert not ap.fs_active[0]
    ap.heartbeat(0, wall_s=100.0)
    for _ in range(round(5 / DT)):
        ap.step(DT, wall_s=101.0)  # 5 s simulated but only 1 s of wall time
    assert not ap.fs_active[0]
    ap.step(DT, wall_s=103.0)
    assert ap.fs_active[0] and ap.mode[0] == Mode.RTL


def test_disarm_in_flight_needs_force_and_then_the_vehicle_is_down() -> None:
    ap = airborne(make(1))
    assert ap.disarm(0).result == Result.FAILED
    assert ap.disarm(0, force=True).ok
    assert ap.landed[0] == Landed.ON_GROUND and ap.state.alt_m[0] == 0
    p = ap.state.pos_enu_m[0].copy()
    fly(ap, 5)
    assert np.allclose(ap.state.pos_enu_m[0], p)


def test_rtl_returns_home_and_loiters_at_rtl_altitude() -> None:
    ap = airborne(make(1, RTL_ALTITUDE=120))
    assert ap.reposition(0, np.array([1500.0, 1500.0]), 80.0, change_mode=True).ok
    fly(ap, 60)
    assert ap.set_mode(0, Mode.RTL).ok
    fly(ap, 200)
    lo, hi, _ = circle_radius(ap, ap.home_enu_m[0], 30)
    assert lo > 70 and hi < 90 and abs(ap.state.alt_m[0] - 120) < 1


def test_params_range_integer_and_sim_scope() -> None:
    table = ParamTable(3)
    assert table.set(1, "WP_LOITER_RAD", 60) == 60
    assert table.array("WP_LOITER_RAD").tolist() == [80, 60, 80]
    with pytest.raises(ParamError, match=r"AIRSPEED_CRUISE=500 out of range \[12, 45\]"):
        table.set(0, "AIRSPEED_CRUISE", 500)
    with pytest.raises(ParamError, match="must be an integer"):
        table.set(0, "WP_RADIUS", 1.5)
    with pytest.raises(ParamError, match="not a finite"):
        table.set(0, "TKOFF_ALT", math.nan)
    with pytest.raises(ParamError, match="unknown parameter"):
        table.set(0, "NO_SUCH", 1)
    assert table.value("AIRSPEED_CRUISE", 0) == 22
    table.set(2, "SIM_SPEEDUP", 7)
    assert table.array("SIM_SPEEDUP").tolist() == [7, 7, 7]
    fenced = ParamTable(1, constraints={"FENCE_ENABLE": lambda v: "no fence" if v else None})
    with pytest.raises(ParamError, match="no fence"):
        fenced.set(0, "FENCE_ENABLE", 1)


def test_roll_limit_parameter_widens_the_loiter() -> None:
    ap = airborne(make(1, ROLL_LIMIT_DEG=20, WP_LOITER_RAD=10, AIRSPEED_CRUISE=20))
    target = np.array([0.0, 1200.0])
    assert ap.reposition(0, target, 80.0, change_mode=True).ok
    fly(ap, 200)
    expected = 20.0**2 / (G_M_S2 * math.tan(math.radians(20)))
    _lo, _hi, mean = circle_radius(ap, target, 40)
    assert mean == pytest.approx(expected, rel=0.06)
    assert np.abs(np.degrees(ap.state.bank_rad)).max() <= 20.0 + 1e-9


def test_clock_paces_catches_up_short_stalls_and_reports_lag() -> None:
    clock = SimClock(0.05, 20.0, wall_now_s=100.0)
    assert not clock.due(100.0) and clock.due(100.0 + 0.05 / 20)
    wall = 100.0
    for _ in range(400):  # 20 simulated seconds, exactly on time
        wall = clock.next_due_wall_s()
        clock.advance(wall)
    assert clock.t_s == pytest.approx(20.0) and clock.lag_s(wall) < 1e-9
    clock.advance(wall + 0.05)  # a short stall is caught up ...
    assert clock.lost_s == 0.0
    clock.advance(wall + 2.0)  # ... a long one is given up and counted
    assert clock.lost_s == pytest.approx(2.0 * 20 - 0.1, abs=0.2)
    assert clock.due(wall + 2.0) and not clock.due(wall + 1.9)


def test_stream_schedule_follows_sr_params_and_message_interval() -> None:
    ap = make(2)
    sched = StreamSchedule(ap)
    assert [sched.open(name, i) for i, name in enumerate(("a", "b"))] == [0, 1]
    gpi = STREAM_INDEX[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
    counts = np.zeros(2)
    for k in range(200):  # 10 s at 20 Hz
        counts += sched.due(k * DT)[gpi]
    assert counts.tolist() == [40, 40]  # SR0_POSITION = 4 Hz
    ap.params.set(1, "SR0_POSITION", 10)
    assert sched.set_interval("a", 0, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0.5)
    counts[:] = 0
    for k in range(200, 400):
        counts += sched.due(k * DT)[gpi]
    assert counts.tolist() == [20, 100]
    assert not sched.set_interval("a", 0, 9999, 1.0)


def test_stream_schedule_is_per_link() -> None:
    """Two links of one vehicle: what one asks for leaves the other's rates alone; a new
    link starts from the parameters; a closed link's slot is reused from the defaults."""
    ap = make(1)
    sched = StreamSchedule(ap, capacity=1)
    sched.open("companion", 0)
    sched.open("gcs", 0)  # grows past the capacity
    gpi = STREAM_INDEX[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
    att = STREAM_INDEX[mavlink.MAVLINK_MSG_ID_ATTITUDE]
    sched.set_interval("companion", 0, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, math.inf)
    sched.set_interval("companion", 0, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0.1)
    sched.set_group_rate("gcs", 0, "MAV1_EXTRA2", 0.0)  # REQUEST_DATA_STREAM, gcs only
    vfr = STREAM_INDEX[mavlink.MAVLINK_MSG_ID_VFR_HUD]
    counts = np.zeros((len(STREAM_INDEX), 2))
    for k in range(200):
        counts += sched.due(k * DT)
    assert counts[gpi].tolist() == [0, 40] and counts[att].tolist() == [100, 40]
    assert counts[vfr].tolist() == [20, 0]
    assert sched.interval_of("gcs", 0, mavlink.MAVLINK_MSG_ID_ATTITUDE, 10.0) == 0.25
    assert math.isinf(sched.interval_of("companion", 0, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                        10.0))
    sched.close("companion")
    assert sched.open("observer", 0) == 0  # the freed slot, with the default rates again
    counts[:] = 0
    for k in range(200, 400):
        counts += sched.due(k * DT)
    assert counts[gpi].tolist() == [40, 40] and counts[att].tolist() == [40, 40]


def test_framer_output_parses_and_signs_like_pymavlink() -> None:
    key = bytes(range(32))
    ap = make(1)
    fly(ap, 1.1)  # booted: out of INITIALISING, a GPS fix, home known
    framers = [Framer(7, 1, key)]
    enc = TelemetryEncoder(ap, framers, "ardupilot", 1.7e9)
    parser = mavlink.MAVLink(None, 255, 190)
    parser.signing.secret_key = key
    parser.signing.allow_unsigned_callback = lambda *_: False
    parser.robust_parsing = True
    data = b"".join(enc.pack(name, 0) for name in ("HEARTBEAT", "SYS_STATUS",
                                                 "GLOBAL_POSITION_INT", "HOME_POSITION"))
    data += enc.autopilot_version(0)
    msgs = parser.parse_buffer(data)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "SYS_STATUS", "GLOBAL_POSITION_INT",
                                            "HOME_POSITION", "AUTOPILOT_VERSION"]
    assert all(m.get_srcSystem() == 7 and m._signed for m in msgs)
    hb = msgs[0]
    assert hb.type == 1 and hb.autopilot == 3 and hb.custom_mode == 0
    assert msgs[2].lat == round(GEO.lat_deg * 1e7) and msgs[2].alt == 500_000
    assert msgs[4].capabilities & 4 and msgs[4].capabilities & 8 and msgs[4].capabilities & 8192
    tampered = bytearray(enc.pack("HEARTBEAT", 0))
    tampered[-1] ^= 0xFF
    assert parser.parse_buffer(bytes(tampered))[0].get_type() == "BAD_DATA"


def test_mode_numbers_for_both_flavours() -> None:
    assert custom_mode(Mode.GUIDED, "ardupilot") == 15
    assert custom_mode(Mode.AUTO, FLAVOUR_PX4) == (4 << 16) | (4 << 24)
    assert custom_mode(Mode.GUIDED, FLAVOUR_PX4) == (4 << 16) | (3 << 24)
    # As the recorded ArduPlane: GUIDED armed 217, MANUAL disarmed 81; PX4 Hold 29.
    assert base_mode(Mode.GUIDED, True, "ardupilot") == 1 | 8 | 16 | 64 | 128 == 217
    assert base_mode(Mode.MANUAL, False, "ardupilot") == 81
    assert base_mode(Mode.LOITER, False, FLAVOUR_PX4) == 29
    assert decode_ardupilot(5)[0] is None and "FBWA" in decode_ardupilot(5)[1]
    assert decode_px4(4, 2)[0] == Mode.TAKEOFF and decode_px4(6, 0)[0] is None


def test_one_home_spreads_vehicles_across_the_takeoff_direction() -> None:
    from sim_vehicle.mavlink_server import SimConfig, SimServer

    cfg = SimConfig(count=3, homes=((-35.0, 149.0, 100.0),), spacing_m=25.0, heading_deg=90.0)
    geo = GeoOrigin(-35.0, 149.0, 100.0)
    enu, alts = SimServer._homes(cfg, geo)
    # Heading east: the line runs south (to the right of the heading), 25 m apart.
    assert np.allclose(enu, [[0, 0], [0, -25], [0, -50]], atol=1e-6)
    assert alts.tolist() == [100.0, 100.0, 100.0]


def test_nav_controller_output_reports_the_navigation() -> None:
    ap = airborne(make(1, WP_LOITER_RAD=80))
    assert ap.reposition(0, np.array([0.0, 2000.0]), 80.0, change_mode=True).ok
    fly(ap, 5)
    enc = TelemetryEncoder(ap, [Framer(1, 1)], "ardupilot", 0.0)
    parser = mavlink.MAVLink(None, 255, 190)
    (msg,) = parser.parse_buffer(enc.pack("NAV_CONTROLLER_OUTPUT", 0))
    dist, bearing, xtrack, alt_error = ap.nav_controller_errors()
    target, _ = ap.position_targets()
    assert msg.wp_dist == round(float(np.hypot(*(target[0] - ap.state.pos_enu_m[0]))))
    assert msg.target_bearing == msg.nav_bearing == round(float(bearing[0]))
    assert msg.nav_roll == pytest.approx(math.degrees(ap.bank_command_rad[0]), abs=1e-3)
    assert msg.alt_error == pytest.approx(float(alt_error[0]), abs=1e-3)
    fly(ap, 200)  # circling the target: about the loiter radius from it, on the circle
    dist, _, xtrack, alt_error = ap.nav_controller_errors()
    assert dist[0] == pytest.approx(80.0, abs=5.0) and abs(xtrack[0]) < 5.0
    assert abs(alt_error[0]) < 1.0
    # Streamed in the extended status group, except in MANUAL, as ArduPlane.
    schedule = StreamSchedule(ap)
    schedule.open("link", 0)
    for mode, expected in ((Mode.GUIDED, True), (Mode.MANUAL, False)):
        assert ap.set_mode(0, mode).ok
        names = set()
        for _ in range(round(3 / DT)):
            ap.step(DT)
            for data in enc.encode_links(schedule.due(ap.t_s), schedule.vehicle).values():
                names.update(m.get_type() for m in parser.parse_buffer(data) or [])
        assert "SYS_STATUS" in names
        assert ("NAV_CONTROLLER_OUTPUT" in names) == expected, mode
