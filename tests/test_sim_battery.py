"""The simulated battery: the pack's physics, ArduPlane's battery monitor and its low and
critical failsafes in the autopilot, its telemetry (SYS_STATUS, BATTERY_STATUS), and the
whole path over a real sim-vehicle process: a low battery in GUIDED flight turns into
ArduPlane's STATUSTEXT, RTL and a LOW charge state on the wire."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle import battery, params
from sim_vehicle.autopilot import Autopilot, Mode, Result
from sim_vehicle.params import ParamError, ParamTable
from sim_vehicle.telemetry import TelemetryEncoder
from sim_vehicle.testing import (
    Sim,
    command,
    connect,
    recv,
    set_mode,
    take_off,
)
from sim_vehicle.wire import Framer
from tests.test_sim_autopilot import DT, GEO, fly
from tests.test_sim_autopilot import airborne as airborne_after_takeoff

mav = mavutil.mavlink
GUIDED, RTL = 15, 11


def make(n: int = 1, flavour: str = "ardupilot", **params: float) -> Autopilot:
    table = ParamTable(n, {"AIRSPEED_CRUISE": 20.0, **params}, flavour=flavour)
    homes = np.stack([np.arange(n) * 30.0, np.zeros(n)], axis=-1)
    return Autopilot(table, GEO, homes, np.full(n, 500.0), 0.0, flavour=flavour, boot_s=1.0)


def airborne(ap: Autopilot) -> Autopilot:
    """Taken off, then level in GUIDED at the cruise airspeed."""
    airborne_after_takeoff(ap)
    for i in range(ap.n):
        assert ap.set_mode(i, Mode.GUIDED).ok
    fly(ap, 20)
    return ap


def battery_events(ap: Autopilot) -> list:
    return [e for e in ap.drain_events() if e.kind == "battery_failsafe"]


# --- the pack ------------------------------------------------------------------------------

def test_power_is_calibrated_to_the_recorded_sitl_plane() -> None:
    rest = battery.resting_voltage_v(np.array([0.95]), 12.6)
    current = {}
    for airspeed, climb in ((20.0, 0.0), (22.0, 0.0), (21.4, 2.49)):
        current[airspeed], _ = battery.draw(
            battery.flight_power_w(np.array([airspeed]), np.array([climb])), rest, 0.035)
    # Recorded: 8.3 A level at 20 m/s, 11.4 A at 22 m/s, 15 A climbing 2.5 m/s at 21.4 m/s.
    assert current[20.0][0] == pytest.approx(8.3, rel=0.05)
    assert current[22.0][0] == pytest.approx(11.4, rel=0.05)
    assert current[21.4][0] == pytest.approx(15.0, rel=0.05)
    # Descending, the throttle closes, but never below the idle share of the level power.
    assert battery.flight_power_w(np.array([20.0]), np.array([-10.0]))[0] == pytest.approx(
        battery.IDLE_FRACTION * battery.P_LEVEL_W)


def test_draw_delivers_the_power_across_the_internal_resistance() -> None:
    power = np.array([0.0, 50.0, 150.0, 400.0])
    current, voltage = battery.draw(power, np.full(4, 11.0), 0.05)
    assert np.allclose(current * voltage, power)
    assert np.allclose(voltage, 11.0 - 0.05 * current)
    # Beyond V^2 / 4R the pack gives what it can, at half its resting voltage.
    too_much, v = battery.draw(np.array([1e6]), np.array([11.0]), 0.05)
    assert too_much[0] == pytest.approx(11.0 / 0.1) and v[0] == pytest.approx(5.5)
    ideal, v = battery.draw(np.array([110.0]), np.array([11.0]), 0.0)
    assert ideal[0] == pytest.approx(10.0) and v[0] == 11.0


def test_resting_voltage_falls_with_the_charge_to_the_lipo_knee() -> None:
    soc = np.linspace(1.0, 0.0, 21)
    v = battery.resting_voltage_v(soc, 12.6)
    assert v[0] == pytest.approx(12.6) and v[-1] == pytest.approx(9.0)
    assert np.all(np.diff(v) < 0)
    # A BATT_LOW_VOLT of 10.5 V (Copter's default; Plane's is 0, off) is passed near empty.
    assert battery.resting_voltage_v(np.array([0.5]), 12.6)[0] > 11.0
    assert battery.resting_voltage_v(np.array([0.08]), 12.6)[0] < 10.6


# --- the monitor and its failsafe ----------------------------------------------------------

def test_a_parked_vehicle_draws_nothing_and_flight_counts_the_mah() -> None:
    ap = make(1)
    fly(ap, 5)
    assert ap.batt_current_a[0] == 0.0 and ap.battery_remaining_pct(0) == 100
    assert ap.batt_voltage_v[0] == pytest.approx(12.6)
    airborne(ap)
    # SITL's unlimited pack (SIM_BATT_CAP_AH 0) rests full: only the sag shows.
    sag_v = 0.035 * ap.batt_current_a[0]
    assert ap.batt_voltage_v[0] == pytest.approx(12.6 - sag_v)
    used0, currents = ap.batt_consumed_mah[0], []
    for _ in range(round(30 / DT)):
        ap.step(DT)
        currents.append(ap.batt_current_a[0])
    assert float(np.mean(currents)) == pytest.approx(8.3, rel=0.1)  # level, 20 m/s
    assert ap.batt_consumed_mah[0] - used0 == pytest.approx(np.sum(currents) * DT / 3.6)
    left = 100.0 * (3300.0 - ap.batt_consumed_mah[0]) / 3300.0
    assert ap.battery_remaining_pct(0) == int(left)  # rounded down, as ArduPilot
    for capacity in (0, 10):  # ArduPilot reports no percentage for 10 mAh or less
        assert make(1, BATT_CAPACITY=capacity).battery_remaining_pct(0) == -1
    assert make(1, BATT_CAPACITY=11).battery_remaining_pct(0) == 100


def test_low_then_critical_by_capacity_each_said_once_and_acted_on() -> None:
    ap = airborne(make(2))
    for i, action in ((0, 1), (1, 0)):
        ap.params.set(i, "BATT_FS_LOW_ACT", action)
        ap.params.set(i, "BATT_LOW_MAH", 3300 - ap.batt_consumed_mah[i] - 10)  # ~4 s away
    battery_events(ap)
    fly(ap, 2)
    assert not battery_events(ap) and ap.batt_failsafe.tolist() == [0, 0]
    fly(ap, 4)
    low = battery_events(ap)
    assert [e.vehicle for e in low] == [0, 1] and ap.batt_failsafe.tolist() == [1, 1]
    assert all(e.text.startswith("Battery 1 is low ") and e.text.endswith(" mAh")
               and e.severity == 4 for e in low)
    volts = float(low[0].text.split()[4].removesuffix("V"))
    assert volts == pytest.approx(low[0].data["voltage_v"], abs=0.005)
    assert ap.mode.tolist() == [int(Mode.RTL), int(Mode.GUIDED)]  # action 1 RTL, 0 none
    fly(ap, 10)
    assert not battery_events(ap)  # a level is said once
    ap.params.set(1, "BATT_FS_CRT_ACT", 2)  # Land: RTL, no landing sequence is simulated
    ap.params.set(1, "BATT_CRT_MAH", 3300 - ap.batt_consumed_mah[1] + 1)
    fly(ap, DT * 2)
    critical = battery_events(ap)
    assert [(e.vehicle, e.data["level"]) for e in critical] == [(1, "critical")]
    assert ap.batt_failsafe[1] == 2 and ap.mode[1] == Mode.RTL


def test_low_voltage_must_last_batt_low_timer() -> None:
    ap = airborne(make(1, BATT_LOW_TIMER=5, BATT_FS_LOW_ACT=1))
    ap.params.set(0, "BATT_LOW_VOLT", float(ap.batt_voltage_v[0]) + 0.05)
    battery_events(ap)
    fly(ap, 4.5)
    assert ap.batt_failsafe[0] == 0 and ap.mode[0] == Mode.GUIDED
    fly(ap, 1.0)
    assert [e.data["level"] for e in battery_events(ap)] == ["low"]
    assert ap.mode[0] == Mode.RTL


def test_a_voltage_back_above_the_threshold_restarts_the_timer() -> None:
    ap = airborne(make(1, BATT_LOW_TIMER=5))
    threshold = float(ap.batt_voltage_v[0]) + 0.05
    ap.params.set(0, "BATT_LOW_VOLT", threshold)
    fly(ap, 4)
    ap.params.set(0, "BATT_LOW_VOLT", 0.0)  # above again (a threshold of 0 is off)
    fly(ap, DT)
    ap.params.set(0, "BATT_LOW_VOLT", threshold)
    fly(ap, 4)
    assert ap.batt_failsafe[0] == 0
    fly(ap, 1.5)
    assert ap.batt_failsafe[0] == 1


def test_no_battery_failsafe_while_disarmed_nor_on_px4_from_arduplanes_names() -> None:
    ap = make(1, BATT_LOW_MAH=4000, BATT_FS_LOW_ACT=1)  # below it from the start
    fly(ap, 5)
    assert ap.batt_failsafe[0] == 0 and not battery_events(ap)
    px4 = airborne(make(1, flavour="px4", BATT_LOW_MAH=4000, BATT_FS_LOW_ACT=1))
    assert px4.batt_failsafe[0] == 0 and px4.batt_current_a[0] > 5.0


def test_actions_that_are_not_simulated_are_refused_by_name() -> None:
    table = ParamTable(1)
    assert table.value("BATT_LOW_VOLT", 0) == 0.0  # Plane's default: off
    for name in ("BATT_FS_LOW_ACT", "BATT_FS_CRT_ACT"):
        for value in (3, 4, 5, 6):
            with pytest.raises(ParamError, match=f"{name}={value} rejected: only"):
                table.set(0, name, value)
        for value in (0, 1, 2, 7):
            table.set(0, name, value)


def test_a_zero_timer_turns_the_voltage_checks_off() -> None:
    ap = airborne(make(1, BATT_LOW_TIMER=0))
    ap.params.set(0, "BATT_LOW_VOLT", 20.0)
    fly(ap, 30)
    assert ap.batt_failsafe[0] == 0 and not battery_events(ap)


def test_critical_by_voltage_straight_away_is_one_message_and_its_action() -> None:
    ap = airborne(make(1, BATT_LOW_TIMER=2, BATT_FS_LOW_ACT=0, BATT_FS_CRT_ACT=7))
    battery_events(ap)
    ap.params.set(0, "BATT_LOW_VOLT", 20.0)
    ap.params.set(0, "BATT_CRT_VOLT", 19.0)  # both below at once: critical outranks low
    fly(ap, 2.5)
    (event,) = battery_events(ap)
    assert event.data["level"] == "critical" and event.text.startswith("Battery 1 is critical")
    assert ap.batt_failsafe[0] == 2 and ap.mode[0] == Mode.RTL  # 7: AUTOLAND or RTL


def test_an_action_ranked_below_the_last_one_is_not_run() -> None:
    ap = airborne(make(1, BATT_FS_LOW_ACT=2, BATT_FS_CRT_ACT=1))  # Land, then RTL
    ap.params.set(0, "BATT_LOW_MAH", 3300 - ap.batt_consumed_mah[0] + 1)
    fly(ap, DT * 2)
    assert ap.mode[0] == Mode.RTL
    assert ap.set_mode(0, Mode.GUIDED).ok  # the operator takes it back
    ap.params.set(0, "BATT_CRT_MAH", 3300 - ap.batt_consumed_mah[0] + 1)
    fly(ap, DT * 2)
    assert [e.data["level"] for e in battery_events(ap)] == ["low", "critical"]
    assert ap.mode[0] == Mode.GUIDED  # RTL ranks below Land: told, not run


def test_arming_is_refused_while_a_battery_check_fails() -> None:
    cases = ({"BATT_LOW_MAH": 4000}, {"BATT_CRT_VOLT": 13.0, "BATT_LOW_VOLT": 14.0},
             {"BATT_LOW_MAH": 500, "BATT_CRT_MAH": 600})
    problems = ("low capacity failsafe", "low voltage failsafe",
                "capacity failsafe critical >= low")
    for params_, problem in zip(cases, problems, strict=True):
        ap = make(1, **params_)
        fly(ap, 1.1)
        outcome = ap.arm(0)
        assert outcome.result == Result.FAILED and f"Battery 1 {problem}" in outcome.reason
        assert not ap.prearm_ok()[0]
    ap = make(1, BATT_LOW_MAH=500, BATT_CRT_MAH=200, BATT_LOW_VOLT=10.5, BATT_CRT_VOLT=10.0)
    fly(ap, 1.1)
    assert ap.prearm_ok()[0] and ap.arm(0).ok


# --- telemetry -----------------------------------------------------------------------------

def _decoded(enc: TelemetryEncoder, name: str) -> object:
    parser = mavlink.MAVLink(None, 255, 190)
    (msg,) = parser.parse_buffer(enc.pack(name, 0))
    return msg


def test_sys_status_and_battery_status_report_the_monitor() -> None:
    ap = airborne(make(1, BATT_FS_LOW_ACT=1))
    enc = TelemetryEncoder(ap, [Framer(1, 1)], "ardupilot", 0.0)
    status, sys_status = _decoded(enc, "BATTERY_STATUS"), _decoded(enc, "SYS_STATUS")
    # Cut to integers, as ArduPilot's casts do.
    assert status.voltages[0] == int(round(ap.batt_voltage_v[0] * 1000, 6))
    assert status.voltages[1:] == [65535] * 9 and status.temperature == 32767
    assert status.current_battery == int(round(ap.batt_current_a[0] * 100, 6))
    assert status.current_consumed == int(round(ap.batt_consumed_mah[0], 6))
    assert status.energy_consumed == int(round(ap.batt_energy_wh[0] * 36, 6))  # hJ
    assert status.battery_remaining == sys_status.battery_remaining == \
        ap.battery_remaining_pct(0)
    assert status.charge_state == mav.MAV_BATTERY_CHARGE_STATE_OK
    assert sys_status.voltage_battery == status.voltages[0]
    assert sys_status.current_battery == status.current_battery
    assert sys_status.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_BATTERY
    ap.params.set(0, "BATT_LOW_MAH", 3299)
    fly(ap, DT)
    ap.step(DT)  # a new snapshot
    status, sys_status = _decoded(enc, "BATTERY_STATUS"), _decoded(enc, "SYS_STATUS")
    assert status.charge_state == mav.MAV_BATTERY_CHARGE_STATE_LOW
    assert not sys_status.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_BATTERY


def test_a_full_pack_reads_its_voltage_to_the_millivolt() -> None:
    for capacity_ah in (0.0, 13.4):  # unlimited, and at the top of the LiPo curve
        ap = make(1, SIM_BATT_CAP_AH=capacity_ah)
        ap.step(DT)
        enc = TelemetryEncoder(ap, [Framer(1, 1)], "ardupilot", 0.0)
        assert _decoded(enc, "BATTERY_STATUS").voltages[0] == 12600
        assert _decoded(enc, "SYS_STATUS").voltage_battery == 12600


def test_px4_battery_status_charge_states_follow_its_thresholds() -> None:
    ap = make(1, flavour="px4", SIM_BATT_CAP_AH=1.0)
    fly(ap, 1.1)
    enc = TelemetryEncoder(ap, [Framer(1, 1)], "px4", 0.0)
    seen = []
    # Below 0.15, 0.07 and 0.05 left, strictly (Battery::determineWarning).
    for used_mah, state in ((0, 1), (849, 1), (851, 2), (929, 2), (931, 3), (949, 3),
                            (951, 4)):
        ap.batt_consumed_mah[0] = used_mah
        ap.step(DT)
        msg = _decoded(enc, "BATTERY_STATUS")
        assert (msg.battery_function, msg.type) == (1, 1)  # ALL, LIPO, as recorded
        assert msg.energy_consumed == -1  # PX4 counts no energy
        seen.append((used_mah, msg.charge_state))
        assert msg.charge_state == state, seen
    # PX4 rounds the percentage in BATTERY_STATUS and rounds it up in SYS_STATUS.
    ap.batt_consumed_mah[0] = 506.0
    ap.step(DT)
    assert _decoded(enc, "BATTERY_STATUS").battery_remaining == 49
    assert _decoded(enc, "SYS_STATUS").battery_remaining == 50
    # An unlimited pack (SIM_BATT_CAP_AH 0, the default) reads full, as PX4's voltage-based
    # estimate of a pack at full voltage would.
    full = make(1, flavour="px4")
    full.batt_consumed_mah[0] = 5000.0
    full.step(DT)
    assert _decoded(TelemetryEncoder(full, [Framer(1, 1)], "px4", 0.0),
                    "BATTERY_STATUS").battery_remaining == 100


# --- PX4's battery failsafe ------------------------------------------------------------------

def _px4_events(ap: Autopilot) -> list[tuple[str, str, int, bool]]:
    return [(e.kind, e.text, int(e.severity), e.statustext) for e in ap.drain_events()
            if e.kind.startswith("battery_failsafe")]


def _px4_at(ap: Autopilot, used_mah: float) -> None:
    """The 10 Ah pack with `used_mah` used, then one step (flight draws about 2.5 mAh
    a second: thresholds 200 mAh apart stay minutes apart)."""
    ap.batt_consumed_mah[0] = used_mah
    ap.step(DT)


def test_px4_battery_failsafe_holds_then_returns_and_a_mode_change_takes_over() -> None:
    ap = airborne(make(1, flavour="px4", SIM_BATT_CAP_AH=10.0, COM_LOW_BAT_ACT=3))
    enc = TelemetryEncoder(ap, [Framer(1, 1)], "px4", 0.0)
    _px4_events(ap)
    _px4_at(ap, 8600)  # 14 % left: LOW warns only, as a PX4 event (not a STATUSTEXT)
    assert _px4_events(ap) == [("battery_failsafe", "Low battery level, return advised",
                                4, False)]
    # (PX4 after its takeoff: Hold, which is also how GUIDED shows on PX4.)
    assert ap.mode[0] == Mode.LOITER and not ap.batt_fs_active[0]
    assert _decoded(enc, "HEARTBEAT").system_status == mav.MAV_STATE_ACTIVE
    _px4_at(ap, 9350)  # 6.5 %: CRITICAL, action 3 returns after COM_FAIL_ACT_T of Hold
    assert _px4_events(ap) == [
        ("battery_failsafe", "Critical battery level, land now", 2, False),
        ("battery_failsafe_hold", "Failsafe activated: entering Hold for 5 seconds\t", 2,
         True)]
    assert ap.mode[0] == Mode.LOITER and ap.batt_fs_due_s[0] == pytest.approx(ap.t_s + 5.0)
    assert _decoded(enc, "HEARTBEAT").system_status == mav.MAV_STATE_CRITICAL
    fly(ap, 4.8)
    assert ap.mode[0] == Mode.LOITER and not _px4_events(ap)
    fly(ap, 0.3)
    assert ap.mode[0] == Mode.RTL
    assert _px4_events(ap) == [("battery_failsafe_action", "Failsafe activated\t", 2, True)]
    # A mode change from outside takes over: no failsafe until the level worsens.
    assert ap.set_mode(0, Mode.GUIDED).ok
    fly(ap, 10)
    assert ap.mode[0] == Mode.GUIDED and not _px4_events(ap)
    assert _decoded(enc, "HEARTBEAT").system_status == mav.MAV_STATE_ACTIVE
    _px4_at(ap, 9600)  # 4 %: EMERGENCY, Land (flown as Return) after the Hold again
    assert [k for k, *_ in _px4_events(ap)] == ["battery_failsafe", "battery_failsafe_hold"]
    fly(ap, 5.1)
    assert ap.mode[0] == Mode.RTL


def test_px4_battery_failsafe_warns_only_by_default_and_refuses_arming_at_critical() -> None:
    ap = airborne(make(1, flavour="px4", SIM_BATT_CAP_AH=10.0))
    _px4_events(ap)
    _px4_at(ap, 9600)
    assert [(k, t) for k, t, *_ in _px4_events(ap)] == [
        ("battery_failsafe", "Emergency battery level, land immediately")]
    assert ap.mode[0] == Mode.LOITER and not ap.batt_fs_active[0]
    # Levels only rise while armed; disarmed, the live level counts and arming is refused.
    ground = make(1, flavour="px4", SIM_BATT_CAP_AH=10.0)
    fly(ground, 1.1)
    _px4_at(ground, 9350)
    assert ground.batt_failsafe[0] == 2 and not ground.prearm_ok()[0]
    refused = ground.arm(0)
    assert refused.result == Result.FAILED
    assert refused.reason == "PreArm: Critical battery level, land now"
    _px4_at(ground, 9000)  # 10 % left: LOW only, armable
    assert ground.batt_failsafe[0] == 1 and ground.arm(0).ok


def test_px4_battery_failsafe_returns_at_once_without_a_delay_and_only_warns_in_return() -> None:
    ap = airborne(make(1, flavour="px4", SIM_BATT_CAP_AH=10.0, COM_LOW_BAT_ACT=3,
                       COM_FAIL_ACT_T=0))
    _px4_events(ap)
    _px4_at(ap, 9350)
    assert ap.mode[0] == Mode.RTL
    assert [k for k, *_ in _px4_events(ap)] == ["battery_failsafe", "battery_failsafe_action"]
    returning = airborne(make(1, flavour="px4", SIM_BATT_CAP_AH=10.0, COM_LOW_BAT_ACT=3))
    assert returning.set_mode(0, Mode.RTL).ok
    _px4_events(returning)
    _px4_at(returning, 9350)
    assert [k for k, *_ in _px4_events(returning)] == ["battery_failsafe"]
    assert returning.mode[0] == Mode.RTL and not returning.batt_fs_active[0]


def test_arduplanes_heartbeat_is_critical_once_a_battery_failsafe_was_reached() -> None:
    ap = airborne(make(1, BATT_LOW_MAH=1, BATT_FS_LOW_ACT=0))
    enc = TelemetryEncoder(ap, [Framer(1, 1)], "ardupilot", 0.0)
    assert _decoded(enc, "HEARTBEAT").system_status == mav.MAV_STATE_ACTIVE
    ap.params.set(0, "BATT_LOW_MAH", 3300 - ap.batt_consumed_mah[0] + 1)
    fly(ap, DT * 2)
    # Plane::any_failsafe_triggered: battery.has_failsafed(), whatever the action.
    assert ap.batt_failsafe[0] == 1 and ap.mode[0] == Mode.GUIDED
    assert _decoded(enc, "HEARTBEAT").system_status == mav.MAV_STATE_CRITICAL


# --- over the wire -------------------------------------------------------------------------

HOME = (-35.3632621, 149.1652374, 584.0)


def test_a_low_battery_in_guided_flight_is_said_and_flown_home_on_the_wire() -> None:
    with Sim(speedup=25, args=("--home", f"{HOME[0]},{HOME[1]},{HOME[2]}", "--param",
                                "BATT_FS_LOW_ACT=1")) as sim:
        conn = connect(sim.port())
        assert command(conn, mav.MAV_CMD_REQUEST_MESSAGE,
                       mav.MAVLINK_MSG_ID_BATTERY_STATUS) == mav.MAV_RESULT_ACCEPTED
        full = recv(conn, "BATTERY_STATUS")
        assert full.battery_remaining == 100 and full.voltages[0] == 12600
        take_off(conn)
        assert set_mode(conn, GUIDED) == 0
        used = recv(conn, "BATTERY_STATUS", 10, lambda m: m.current_battery > 500)
        assert used.current_consumed > 0 and used.battery_remaining < 100
        # Less than BATT_LOW_MAH left about 5 s of flight from now.
        reserve = 3300 - used.current_consumed - 10
        conn.mav.param_set_send(sim.sysid(), 1, b"BATT_LOW_MAH", reserve,
                                mav.MAV_PARAM_TYPE_REAL32)
        text = recv(conn, "STATUSTEXT", 30, lambda m: m.text.startswith("Battery 1 is")).text
        assert text.startswith("Battery 1 is low ") and text.endswith(" mAh")
        recv(conn, "HEARTBEAT", 15, lambda m: m.get_srcComponent() == 1
             and m.custom_mode == RTL)
        low = recv(conn, "BATTERY_STATUS", 10,
                   lambda m: m.charge_state == mav.MAV_BATTERY_CHARGE_STATE_LOW)
        assert 3300 - low.current_consumed <= reserve  # (mAh cut to an integer)
        health = recv(conn, "SYS_STATUS").onboard_control_sensors_health
        assert not health & mav.MAV_SYS_STATUS_SENSOR_BATTERY


def test_a_pack_sized_for_a_flight_lasts_it_with_the_reserve_left() -> None:
    flight_s = 3660.0
    pack = params.pack_parameters(flight_s, 20.0)
    ap = airborne(make(1, BATT_LOW_VOLT=10.5, **pack))
    while ap.t_s < flight_s:
        ap.step(0.5)
    # About the 30 % reserve: the takeoff climb drew more than level flight, the capacity
    # was rounded up to 0.1 Ah and sized at the half-charged pack's voltage.
    assert 27 <= ap.battery_remaining_pct(0) <= 35
    assert ap.batt_failsafe[0] == 0  # a BATT_LOW_VOLT of 10.5 V not reached
    assert 10.5 < ap.batt_voltage_v[0] < 11.6  # the pack has discharged (rest 11.7 V at 30 %)
    # The default BATT_CAPACITY (3300 mAh) would have counted down to 0 % on the way.
    assert pack["BATT_CAPACITY"] > 3300 * flight_s / (23 * 60)
