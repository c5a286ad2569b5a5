"""The simulator as MAVSDK (the `mavsdk` 4.x ctypes binding) sees it: a real autopilot."""

from __future__ import annotations

import math
import threading

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action.action import Action  # noqa: E402
from mavsdk.plugins.mission_raw.mission_raw import MissionItem, MissionRaw  # noqa: E402
from mavsdk.plugins.telemetry.telemetry import Telemetry  # noqa: E402

from sim_vehicle.testing import (  # noqa: E402
    Sim,
    connect,
    distance_m,
    offset,
    read_param,
    sim_span,
    wait_for,
)
from swarm_shared.geo import ardupilot_north_east_m, px4_north_east_m  # noqa: E402

HOME = (-35.3632621, 149.1652374, 584.0)


def test_mavsdk_connects_streams_arms_flies_goto_and_moves_missions() -> None:
    with Sim(speedup=20, args=("--home", "{},{},{}".format(*HOME))) as sim:
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            sdk.add_any_connection(f"tcpout://127.0.0.1:{sim.port()}")
            system = sdk.first_autopilot(15.0)
            assert system is not None
            telemetry, action, missions = Telemetry(system), Action(system), MissionRaw(system)
            clock = connect(sim.port())
            fixes = []
            lock = threading.Lock()

            def on_position(pos, _user_data) -> None:
                with lock:
                    fixes.append(pos)

            telemetry.subscribe_position(on_position)
            local = []  # LOCAL_POSITION_NED, as MAVSDK's position_velocity_ned

            def on_local(pvn, _user_data) -> None:
                with lock:
                    local.append(pvn)

            telemetry.subscribe_position_velocity_ned(on_local)
            wait_for(lambda: len(fixes) >= 5, 10, "telemetry.position updates")
            first = fixes[0]
            assert distance_m(first.latitude_deg, first.longitude_deg, *HOME[:2]) < 1
            assert first.absolute_altitude_m == pytest.approx(HOME[2], abs=0.5)
            wait_for(lambda: telemetry.health().is_armable, 10, "is_armable")

            # Mission upload and download (ArduPilot keeps home in slot 0).
            wps = [offset(HOME[0], HOME[1], n, e) for n, e in
                   ((500, 0), (500, 500), (0, 500), (-200, 200))]
            items = [MissionItem(0, 0, 16, 1, 1, 0, 0, 0, 0, round(HOME[0] * 1e7),
                                 round(HOME[1] * 1e7), HOME[2], 0),
                     MissionItem(1, 6, 22, 0, 1, 0, 0, 0, 0, 0, 0, 60.0, 0)]
            items += [MissionItem(k + 2, 6, 16, 0, 1, 0, 0, 0, 0, round(lat * 1e7),
                                  round(lon * 1e7), 80.0, 0) for k, (lat, lon) in enumerate(wps)]
            missions.upload_mission(items)
            back = missions.download_mission()
            assert len(back) == len(items)
            for sent, got in zip(items[1:], back[1:], strict=True):
                assert (got.seq, got.frame, got.command, got.x, got.y, got.z) == \
                    (sent.seq, sent.frame, sent.command, sent.x, sent.y, sent.z)
            assert abs(back[0].x - items[0].x) <= 1 and back[0].command == 16

            # Arm and take off: MAVSDK asks ArduPilot for GUIDED + NAV_TAKEOFF.
            action.arm()
            action.takeoff()
            wait_for(lambda: telemetry.armed(), 5, "armed")
            wait_for(lambda: fixes[-1].relative_altitude_m > 45, 30, "takeoff climb")

            target = offset(HOME[0], HOME[1], 700, -500)
            action.goto_location(target[0], target[1], HOME[2] + 90, 0.0)
            wait_for(lambda: distance_m(fixes[-1].latitude_deg, fixes[-1].longitude_deg,
                                        *target) < 95, 40, "goto_location to arrive")
            # Waits in simulated time (read on a second, pymavlink, client of the same port),
            # however loaded the host: 30 s to get over the point and onto the circle (as
            # ArduPlane does), then 30 s of loiter.
            sim_span(clock, 30)
            with lock:
                start, start_local = len(fixes), len(local)
            sim_span(clock, 30)
            with lock:
                around = [distance_m(p.latitude_deg, p.longitude_deg, *target)
                          for p in fixes[start:]]
                circling = local[start_local:]
            assert min(around) > 60 and max(around) < 100  # WP_LOITER_RAD 80
            assert fixes[-1].relative_altitude_m == pytest.approx(90, abs=8)
            # The same circle in the local frame: north, east and down from the EKF origin
            # (home at the GPS fix), on ArduPilot's flat earth, at the speed flown.
            north, east = ardupilot_north_east_m(*target, *HOME[:2])
            around = [math.hypot(p.position.north_m - north, p.position.east_m - east)
                      for p in circling]
            assert len(around) >= 60 and min(around) > 60 and max(around) < 100
            assert circling[-1].position.down_m == pytest.approx(-90, abs=8)
            speed = math.hypot(circling[-1].velocity.north_m_s, circling[-1].velocity.east_m_s)
            assert 15 < speed < 30
        finally:
            sdk.destroy()
        assert sim.alive()


def test_mavsdk_gets_position_velocity_ned_from_the_px4_flavour() -> None:
    """MAVSDK's position_velocity_ned on the PX4 flavour (it had none before the flavour
    streamed LOCAL_POSITION_NED): at PX4's 1 Hz, north, east and down of the EKF origin
    (home at the GPS fix) where MAVSDK's position puts the vehicle. The projection itself
    is pinned against the recorded PX4 in test_link_recordings.py."""
    with Sim(speedup=10, args=("--flavour", "px4", "--home", "{},{},{}".format(*HOME))) as sim:
        sdk, system = _sdk_system(sim)
        try:
            telemetry = Telemetry(system)
            got, lock = [], threading.Lock()

            def on_sample(pvn, _user_data) -> None:
                pos = telemetry.position()
                with lock:
                    got.append((pvn, pos))

            telemetry.subscribe_position_velocity_ned(on_sample)
            clock = connect(sim.port())
            sim_span(clock, 6)
            with lock:
                samples = list(got)
            assert len(samples) >= 4  # 1 Hz of vehicle time
            for pvn, pos in samples[1:]:
                north, east = px4_north_east_m(pos.latitude_deg, pos.longitude_deg, *HOME[:2])
                assert math.hypot(pvn.position.north_m - north,
                                  pvn.position.east_m - east) < 0.5
                assert pvn.position.down_m == pytest.approx(-pos.relative_altitude_m, abs=0.5)
        finally:
            sdk.destroy()
        assert sim.alive()


# --- parameters: PX4's byte-wise integers, ArduPilot's casts --------------------------------

PX4_DEFAULT_INTS = {"NAV_DLL_ACT": 0, "COM_DL_LOSS_T": 10, "GF_ACTION": 2, "COM_LOW_BAT_ACT": 0}
PX4_DEFAULT_FLOATS = {"NAV_LOITER_RAD": 80.0, "NAV_ACC_RAD": 10.0, "MIS_TAKEOFF_ALT": 2.5,
                      "RTL_RETURN_ALT": 60.0, "FW_AIRSPD_TRIM": 15.0, "FW_R_LIM": 50.0,
                      "BAT_LOW_THR": 0.15, "COM_FAIL_ACT_T": 5.0}


def _sdk_system(sim: Sim):
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    sdk.add_any_connection(f"tcpout://127.0.0.1:{sim.port()}")
    system = sdk.first_autopilot(15.0)
    assert system is not None
    return sdk, system


def test_mavsdk_reads_and_writes_px4_integer_parameters_byte_wise() -> None:
    from mavsdk.plugins.param.param import Param

    from sim_vehicle.protocol import float_bytes_to_int

    with Sim(speedup=10, args=("--flavour", "px4")) as sim:
        sdk, system = _sdk_system(sim)
        try:
            param = Param(system)
            every = param.get_all_params()
            ints = {p.name: p.value for p in every.int_params}
            floats = {p.name: p.value for p in every.float_params}
            assert ints == {**PX4_DEFAULT_INTS, "MAV_SYS_ID": sim.sysid()}
            for name, value in PX4_DEFAULT_FLOATS.items():
                assert floats[name] == pytest.approx(value), name
            assert not {"WP_LOITER_RAD", "FS_GCS_ENABL", "MAV1_POSITION"} & (
                set(ints) | set(floats))

            param.set_param_int("NAV_DLL_ACT", 2)  # Return on data link loss
            param.set_param_int("COM_DL_LOSS_T", 25)
            param.set_param_float("NAV_LOITER_RAD", 120.0)
            assert param.get_param_int("NAV_DLL_ACT") == 2
            assert param.get_param_int("COM_DL_LOSS_T") == 25
            assert param.get_param_float("NAV_LOITER_RAD") == pytest.approx(120.0)

            conn = connect(sim.port())  # a second client sees the same, byte-wise
            for name, value in (("NAV_DLL_ACT", 2), ("COM_DL_LOSS_T", 25),
                                ("MAV_SYS_ID", sim.sysid())):
                pv = read_param(conn, target=sim.sysid(), name=name)
                assert pv.param_type == 6 and float_bytes_to_int(pv.param_value) == value
            pv = read_param(conn, target=sim.sysid(), name="NAV_LOITER_RAD")
            assert pv.param_type == 9 and pv.param_value == pytest.approx(120.0)
            conn.close()
        finally:
            sdk.destroy()
        assert sim.alive()


def test_mavsdk_reads_and_writes_ardupilot_integer_parameters_as_casts() -> None:
    from mavsdk.plugins.param.param import Param

    with Sim(speedup=10) as sim:
        sdk, system = _sdk_system(sim)
        try:
            param = Param(system)
            ints = {p.name: p.value for p in param.get_all_params().int_params}
            assert ints["MAV_SYSID"] == sim.sysid() and ints["FS_GCS_ENABL"] == 0
            assert ints["WP_LOITER_RAD"] == 80 and ints["MAV_GCS_SYSID"] == 255
            param.set_param_int("FS_GCS_ENABL", 1)
            assert param.get_param_int("FS_GCS_ENABL") == 1
            conn = connect(sim.port())
            pv = read_param(conn, target=sim.sysid(), name="FS_GCS_ENABL")
            assert pv.param_type == 2 and pv.param_value == 1.0  # INT8, C cast
            conn.close()
        finally:
            sdk.destroy()
        assert sim.alive()
