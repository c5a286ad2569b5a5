"""ArduPlane 4.7 parameter names, aliases and defaults, --defaults files, and the GCS failsafe
fed only by MAV_GCS_SYSID."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT
from sim_vehicle.autopilot import Mode, Result
from sim_vehicle.cli import DefaultsError, build_parser, config_from_args, read_parm_file
from sim_vehicle.params import ParamError, ParamTable
from sim_vehicle.testing import ROOT
from tests.test_sim_px4 import DT, SYSID, Rig, until

# ArduPlane 4.7 defaults (ArduPilot's plane parameters, as the recorded SITL flew them).
ARDUPLANE_47 = {
    "AIRSPEED_CRUISE": 22, "WP_LOITER_RAD": 80, "WP_RADIUS": 50, "ROLL_LIMIT_DEG": 65,
    "FS_GCS_ENABL": 0, "MAV_GCS_SYSID": 255, "ARMING_CHECK": 1, "RTL_AUTOLAND": 0,
    "AIRSPEED_MIN": 9, "AIRSPEED_MAX": 22, "TKOFF_ALT": 50, "TKOFF_DIST": 200,
    "RTL_ALTITUDE": 100, "FS_LONG_TIMEOUT": 5,
}


def test_defaults_and_types_are_arduplane_47() -> None:
    table = ParamTable(2, sysids=[5, 6])
    for name, value in ARDUPLANE_47.items():
        assert table.array(name).tolist() == [value, value], name
    assert table.array("MAV_SYSID").tolist() == [5, 6]
    types = {name: table.spec(name).mav_type for name in table.names}
    assert types["ARMING_CHECK"] == mavlink.MAV_PARAM_TYPE_INT32
    assert types["MAV_GCS_SYSID"] == types["WP_LOITER_RAD"] == mavlink.MAV_PARAM_TYPE_INT16
    assert types["FS_GCS_ENABL"] == types["RTL_AUTOLAND"] == mavlink.MAV_PARAM_TYPE_INT8
    assert types["AIRSPEED_CRUISE"] == types["ROLL_LIMIT_DEG"] == mavlink.MAV_PARAM_TYPE_REAL32
    assert {"MAV1_EXT_STAT", "MAV1_POSITION", "MAV1_EXTRA1", "MAV1_EXTRA2",
            "MAV1_EXTRA3"} <= set(table.names)
    assert not {"SYSID_THISMAV", "SYSID_MYGCS", "SR0_POSITION"} & set(table.names)


def test_old_names_read_and_write_the_same_value() -> None:
    table = ParamTable(2, {"SR0_EXTRA1": 7}, sysids=[1, 2])
    assert table.array("MAV1_EXTRA1").tolist() == [7, 7]
    table.set(1, "SYSID_MYGCS", 2)
    assert table.value("MAV_GCS_SYSID", 1) == 2 and table.value("SYSID_MYGCS", 1) == 2
    table.set(0, "MAV1_POSITION", 10)
    assert table.value("SR0_POSITION", 0) == 10
    assert table.index_of("SR0_POSITION") == table.index_of("MAV1_POSITION")
    assert table.value("SYSID_THISMAV", 1) == 2


def test_mav_sysid_is_fixed_and_rtl_autoland_cannot_land() -> None:
    table = ParamTable(2, sysids=[3, 4])
    assert table.set(1, "MAV_SYSID", 4) == 4  # its own value: fine, nothing changes
    with pytest.raises(ParamError, match="fixed by --instance"):
        table.set(0, "SYSID_THISMAV", 9)
    with pytest.raises(ParamError, match="landing is not simulated"):
        table.set(0, "RTL_AUTOLAND", 1)


def test_param_protocol_answers_an_old_name_under_that_name() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    (pv,) = rig.param_read("SYSID_THISMAV")
    assert pv.param_id == "SYSID_THISMAV" and pv.param_value == SYSID
    assert pv.param_index == 65535
    replies = rig.param_set("SR0_EXTRA1", 9)
    assert {m.param_id for m in replies} == {"MAV1_EXTRA1", "SR0_EXTRA1"}
    assert all(m.param_value == 9 for m in replies)
    assert {m.param_index for m in replies} == {65535}  # a set's confirmation: -1
    # ArduPilot echoes a read's index: -1 (65535) by name, the list index by index.
    (pv,) = rig.param_read("MAV1_EXTRA1")
    assert pv.param_value == 9 and pv.param_index == 65535
    index = rig.ap.params.index_of("MAV1_EXTRA1")
    rig.send(mavlink.MAVLink_param_request_read_message(SYSID, 1, b"", index))
    (pv,) = rig.sink.take("PARAM_VALUE")
    assert pv.param_id == "MAV1_EXTRA1" and pv.param_index == index
    # Refused: the unchanged value and the reason.
    (pv,) = rig.param_set("MAV_SYSID", 42)
    assert pv.param_value == SYSID
    assert "fixed by --instance" in "".join(m.text for m in rig.sink.take("STATUSTEXT"))


def test_arming_check_zero_arms_during_boot() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    assert rig.ap.arm(0).result == Result.TEMPORARILY_REJECTED  # INITIALISING: never
    rig.fly(0.3)
    assert rig.ap.arm(0).result == Result.FAILED  # GPS/AHRS still settling
    rig.ap.params.set(0, "ARMING_CHECK", 0)
    assert rig.ap.prearm_ok()[0] and rig.ap.arm(0).ok


def test_change_speed_within_airspeed_min_max() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.fly(1.1)
    assert rig.ap.set_mode(0, Mode.TAKEOFF).ok and rig.ap.arm(0).ok
    rig.fly(40)
    assert rig.ap.set_mode(0, Mode.GUIDED).ok
    assert rig.ap.change_speed(0, 20).ok
    assert rig.ap.change_speed(0, 30).result == Result.DENIED  # AIRSPEED_MAX 22
    rig.ap.params.set(0, "AIRSPEED_MAX", 35)
    assert rig.ap.change_speed(0, 30).ok


def test_roll_limit_65_banks_past_45() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT, WP_LOITER_RAD=10, AIRSPEED_CRUISE=20)
    rig.fly(1.1)
    assert rig.ap.set_mode(0, Mode.TAKEOFF).ok and rig.ap.arm(0).ok
    rig.fly(40)
    assert rig.ap.reposition(0, np.array([0.0, 1500.0]), 80.0, change_mode=True).ok
    rig.fly(200)
    banks, dists = [], []
    for _ in range(round(20 / DT)):
        rig.ap.step(DT)
        banks.append(abs(float(rig.ap.state.bank_rad[0])))
        dists.append(float(np.hypot(*(rig.ap.state.pos_enu_m[0] - [0.0, 1500.0]))))
    # Steeper than 45 deg allows: circling tighter than 20^2 / (g tan 45) = 40.8 m.
    assert 46 < np.degrees(max(banks)) <= 65 + 1e-9 and max(dists) < 40


# --- GCS failsafe: MAV_GCS_SYSID only ------------------------------------------------------

def _flying(**params: float) -> Rig:
    rig = Rig(FLAVOUR_ARDUPILOT, FS_LONG_TIMEOUT=5, SIM_FS_WALL_S=0, **params)
    rig.fly(1.1)
    assert rig.ap.set_mode(0, Mode.TAKEOFF).ok and rig.ap.arm(0).ok
    rig.fly(40)
    assert rig.ap.set_mode(0, Mode.GUIDED).ok
    return rig


def _beat_for(rig: Rig, seconds: float, sysid: int) -> None:
    for _ in range(round(seconds / DT)):
        rig.ap.step(DT)
        rig.heartbeat(sysid)


def test_failsafe_is_off_by_default_as_on_arduplane_47() -> None:
    rig = _flying()
    rig.heartbeat(255, component=190)
    rig.fly(30)
    assert not rig.ap.fs_active[0] and rig.ap.mode[0] == Mode.GUIDED


def test_only_heartbeats_from_mav_gcs_sysid_feed_the_failsafe() -> None:
    rig = _flying(FS_GCS_ENABL=1)
    rig.heartbeat(255, component=190)  # the GCS (MAV_GCS_SYSID 255): the failsafe is armed
    _beat_for(rig, 8, SYSID)  # the companion's beats do not count while the GCS id is 255
    assert rig.ap.fs_active[0] and rig.ap.mode[0] == Mode.RTL


def test_companion_that_sets_mav_gcs_sysid_keeps_the_link_alive() -> None:
    rig = _flying()
    # What the companion will do: PARAM_SET MAV_GCS_SYSID = its own (= the vehicle's) id.
    assert [m.param_value for m in rig.param_set("MAV_GCS_SYSID", SYSID)] == [SYSID]
    rig.param_set("FS_GCS_ENABL", 1)
    _beat_for(rig, 20, SYSID)
    assert not rig.ap.fs_active[0]
    _beat_for(rig, 8, 255)  # a ground station beating under 255 is not the GCS any more
    assert rig.ap.fs_active[0] and rig.ap.mode[0] == Mode.RTL
    rig.heartbeat(SYSID)
    assert not rig.ap.fs_active[0]


def test_gcs_sysid_is_per_vehicle() -> None:
    from sim_vehicle.autopilot import Autopilot
    from sim_vehicle.protocol import Protocol
    from sim_vehicle.telemetry import StreamSchedule, TelemetryEncoder
    from sim_vehicle.wire import Framer
    from tests.test_sim_px4 import GEO, FakeSink

    table = ParamTable(2, {"FS_GCS_ENABL": 1, "FS_LONG_TIMEOUT": 5, "SIM_FS_WALL_S": 0},
                       sysids=[1, 2])
    ap = Autopilot(table, GEO, np.array([[0.0, 0.0], [30.0, 0.0]]), np.full(2, 489.4),
                   boot_s=1.0)
    framers = [Framer(1, 1, None), Framer(2, 1, None)]
    proto = Protocol(ap, StreamSchedule(ap), TelemetryEncoder(ap, framers, "ardupilot", 0.0),
                     framers, FakeSink(), "ardupilot", [1, 2])

    def beat(vehicle: int, sysid: int) -> None:
        msg = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
        raw = msg.pack(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=191))
        proto.handle(vehicle, "link", mavlink.MAVLink(None).decode(bytearray(raw)), 0.0)

    for i in range(2):  # each companion makes its own system id its vehicle's GCS id
        table.set(i, "MAV_GCS_SYSID", i + 1)
    for _ in range(round(1.1 / DT)):
        ap.step(DT)
    for i in range(2):
        assert ap.set_mode(i, Mode.TAKEOFF).ok and ap.arm(i).ok
    for _ in range(round(60 / DT)):
        ap.step(DT)
        beat(0, 1)
        beat(1, 1)  # vehicle 2 hears only system 1, which is not its GCS
    assert ap.fs_active.tolist() == [False, False]  # vehicle 2 never heard its GCS at all
    beat(1, 2)
    for _ in range(round(8 / DT)):
        ap.step(DT)
        beat(0, 1)
        beat(1, 1)
    assert ap.fs_active.tolist() == [False, True] and ap.mode[1] == Mode.RTL


# --- --defaults FILE.parm -----------------------------------------------------------------

def test_parm_file_comments_commas_whitespace(tmp_path: Path) -> None:
    path = tmp_path / "airframe.parm"
    path.write_text("# batch airframe\nWP_LOITER_RAD 60\nROLL_LIMIT_DEG,45 # deg\n\n"
                    "sr0_position\t8\nAIRSPEED_CRUISE   20.5\n")
    assert read_parm_file(path) == {"WP_LOITER_RAD": 60, "ROLL_LIMIT_DEG": 45,
                                    "SR0_POSITION": 8, "AIRSPEED_CRUISE": 20.5}


@pytest.mark.parametrize(("line", "problem"), [
    ("NO_SUCH_PARAM 3", "unknown parameter 'NO_SUCH_PARAM'"),
    ("WP_RADIUS 1.5", "WP_RADIUS=1.5 must be an integer"),
    ("AIRSPEED_CRUISE fast", "AIRSPEED_CRUISE value 'fast' is not a number"),
    ("AIRSPEED_CRUISE 500", "AIRSPEED_CRUISE=500 out of range [12, 45]"),
    ("WP_RADIUS 40 50", "expected NAME VALUE, got 'WP_RADIUS 40 50'"),
    ("SYSID_THISMAV 1", "SYSID_THISMAV cannot be set here: the system ids come from "
                        "--instance (vehicle i is --instance + i + 1)"),
])
def test_parm_file_errors_name_the_file_and_line(tmp_path: Path, line: str,
                                                 problem: str) -> None:
    path = tmp_path / "bad.parm"
    path.write_text(f"# header\nWP_LOITER_RAD 60\n{line}\n")
    with pytest.raises(DefaultsError) as err:
        read_parm_file(path)
    assert str(err.value) == f"{path}:3: {problem}"


def test_defaults_apply_before_param(tmp_path: Path) -> None:
    path = tmp_path / "a.parm"
    path.write_text("WP_LOITER_RAD 60\nROLL_LIMIT_DEG 45\n")
    parser = build_parser()
    args = parser.parse_args(["--defaults", str(path), "--param", "WP_LOITER_RAD=70"])
    cfg = config_from_args(args, parser)
    table = ParamTable(1, cfg.params)
    assert table.value("WP_LOITER_RAD", 0) == 70 and table.value("ROLL_LIMIT_DEG", 0) == 45


def test_cli_bad_defaults_file_is_one_clear_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.parm"
    path.write_text("WP_LOITER_RAD 60\nWP_LOITER_RADIUS 70\n")
    proc = subprocess.run([sys.executable, "-m", "sim_vehicle.cli", "--defaults", str(path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert f"--defaults {path}:2: unknown parameter 'WP_LOITER_RADIUS'" in proc.stderr


def test_sim_process_flies_the_defaults_file(tmp_path: Path) -> None:
    from sim_vehicle.testing import Sim, connect, recv

    path = tmp_path / "batch.parm"
    path.write_text("WP_LOITER_RAD 60\nSR0_POSITION 8\n")
    with Sim(count=2, speedup=5, args=("--defaults", str(path))) as sim:
        for i in range(2):
            conn = connect(sim.port(i))
            conn.mav.param_request_read_send(sim.sysid(i), 1, b"WP_LOITER_RAD", -1)
            assert recv(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "WP_LOITER_RAD"
                        ).param_value == 60
            conn.mav.param_request_read_send(sim.sysid(i), 1, b"MAV_SYSID", -1)
            assert recv(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "MAV_SYSID"
                        ).param_value == sim.sysid(i)
            conn.close()


def test_until_helper_is_shared() -> None:  # keeps the import of `until` honest
    rig = Rig(FLAVOUR_ARDUPILOT)
    assert until(rig, lambda r: r.ap.t_s >= 1.0, 2.0) >= 1.0


# --- SYS_STATUS geofence bit, AUTOPILOT_VERSION ---------------------------------------------

def test_sys_status_geofence_bit_and_autopilot_version_47() -> None:
    from sim_vehicle.autopilot import FenceBox

    fence_bit = mavlink.MAV_SYS_STATUS_GEOFENCE
    rig = Rig(FLAVOUR_ARDUPILOT, fence=FenceBox(-2000.0, -2000.0, 2000.0, 2000.0))

    def sys_status():
        rig.sink.parser.parse_buffer(b"")
        (msg,) = rig.sink.parser.parse_buffer(rig.telemetry.pack("SYS_STATUS", 0))
        return msg

    msg = sys_status()
    assert msg.onboard_control_sensors_present & fence_bit
    assert msg.onboard_control_sensors_enabled & fence_bit
    assert msg.onboard_control_sensors_health & fence_bit
    rig.ap.fence_breached[0] = True  # (what _check_fence sets on a breach in flight)
    assert not sys_status().onboard_control_sensors_health & fence_bit
    rig.ap.params.set(0, "FENCE_ENABLE", 0)
    rig.ap.step(DT)
    assert not sys_status().onboard_control_sensors_present & fence_bit
    (version,) = rig.sink.parser.parse_buffer(rig.telemetry.autopilot_version(0))
    assert version.flight_sw_version >> 8 == (4 << 16) | (7 << 8) | 0


def test_flight_statistics_are_saved_every_31_s_and_told_unasked() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.fly(1.1)
    assert rig.ap.set_mode(0, Mode.TAKEOFF).ok and rig.ap.arm(0).ok
    rig.run(28.0)  # 29.1 s
    assert not rig.sink.take("PARAM_VALUE")  # the first save comes at 30 s
    rig.run(1.0)
    saved = [(m.param_id, m.param_value, m.param_type, m.param_index)
             for m in rig.sink.take("PARAM_VALUE")]
    flying_s = saved[0][1]
    assert saved == [("STAT_FLTTIME", flying_s, mavlink.MAV_PARAM_TYPE_INT32, 65535),
                     ("STAT_RUNTIME", 30.0, mavlink.MAV_PARAM_TYPE_INT32, 65535)]
    assert 10 < flying_s < 28  # from the rotation on, not from arming
    rig.run(30.5)
    assert not rig.sink.take("PARAM_VALUE")
    rig.run(0.6)  # 61 s
    values = {m.param_id: m.param_value for m in rig.sink.take("PARAM_VALUE")}
    assert values == {"STAT_FLTTIME": flying_s + 31, "STAT_RUNTIME": 61.0}
    # Read-only to a client: refused with the unchanged value and the reason.
    (pv,) = rig.param_set("STAT_RUNTIME", 0)
    assert pv.param_value == 61.0
    assert "flight statistics" in "".join(m.text for m in rig.sink.take("STATUSTEXT"))
    # PX4 has no such parameters and tells nothing.
    px4 = Rig(own_params=True)
    px4.run(62.0)
    assert not px4.sink.take("PARAM_VALUE")
