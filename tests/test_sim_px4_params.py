"""PX4 flavour parameters: PX4's names, defaults and types, each driving the simulation,
and PX4's byte-wise integer encoding on the wire (ArduPilot's C cast stays as it was)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT, FLAVOUR_PX4
from sim_vehicle.autopilot import Mode
from sim_vehicle.params import PX4_SPECS, ParamError, ParamTable
from sim_vehicle.protocol import float_bytes_to_int, int_to_float_bytes
from tests.test_sim_px4 import DT, HOME_AMSL, SYSID, Rig

INT32, REAL32 = mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32
BYTEWISE = mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
C_CAST = mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST

# PX4 v1.15 defaults, and the column each one drives.
PX4_DEFAULTS = {
    "NAV_LOITER_RAD": (80, "WP_LOITER_RAD", 80), "NAV_ACC_RAD": (10, "WP_RADIUS", 10),
    "MIS_TAKEOFF_ALT": (2.5, "TKOFF_ALT", 2.5), "RTL_RETURN_ALT": (60, "RTL_ALTITUDE", 60),
    "NAV_DLL_ACT": (0, "FS_GCS_ENABL", 0), "COM_DL_LOSS_T": (10, "FS_LONG_TIMEOUT", 10),
    "FW_AIRSPD_TRIM": (15, "AIRSPEED_CRUISE", 15), "FW_AIRSPD_MIN": (10, "AIRSPEED_MIN", 10),
    "FW_AIRSPD_MAX": (20, "AIRSPEED_MAX", 20), "FW_R_LIM": (50, "ROLL_LIMIT_DEG", 50),
    "GF_ACTION": (2, "FENCE_ACTION", 2),
}


def px4_rig(**params: float) -> Rig:
    return Rig(FLAVOUR_PX4, own_params=True, **params)


def test_px4_table_offers_px4_names_with_px4_defaults_and_types() -> None:
    table = ParamTable(2, sysids=[4, 5], flavour=FLAVOUR_PX4)
    for name, (value, column, column_value) in PX4_DEFAULTS.items():
        assert [table.value(name, i) for i in range(2)] == [value, value], name
        assert table.array(column).tolist() == [column_value] * 2, name
    assert [table.value("MAV_SYS_ID", i) for i in range(2)] == [4, 5]
    types = {s.name: s.mav_type for s in PX4_SPECS}
    assert {n for n, t in types.items() if t != REAL32} == {
        "MAV_SYS_ID", "NAV_DLL_ACT", "COM_DL_LOSS_T", "GF_ACTION", "COM_LOW_BAT_ACT"}
    # PX4's battery failsafe parameters are its own columns, with PX4's defaults.
    assert [table.value(n, 1) for n in ("BAT_LOW_THR", "BAT_CRIT_THR", "BAT_EMERGEN_THR",
                                        "COM_LOW_BAT_ACT", "COM_FAIL_ACT_T")] == pytest.approx(
        [0.15, 0.07, 0.05, 0, 5.0])
    assert set(types.values()) == {INT32, REAL32}  # PX4 has no other types
    assert table.names == tuple(types)
    for name in ("WP_LOITER_RAD", "FS_GCS_ENABL", "MAV1_POSITION", "SYSID_THISMAV"):
        assert not table.offers(name) and table.index_of(name) is None
    assert table.offers("NAV_LOITER_RAD") and table.offers("SIM_SPEEDUP")
    # ArduPilot's table does not offer PX4's names (its own, and aliases, as before).
    ardu = ParamTable(1)
    assert not ardu.offers("NAV_LOITER_RAD") and ardu.offers("SR0_POSITION")
    assert "NAV_LOITER_RAD" not in ardu.names
    # Start-up settings (--defaults, --param) take either flavour's names.
    table = ParamTable(1, {"WP_LOITER_RAD": 60, "FW_R_LIM": 45}, flavour=FLAVOUR_PX4)
    assert table.value("NAV_LOITER_RAD", 0) == 60 and table.value("ROLL_LIMIT_DEG", 0) == 45


def test_px4_actions_map_onto_the_failsafe_and_fence_and_refuse_what_is_not_simulated() -> None:
    table = ParamTable(1, flavour=FLAVOUR_PX4)
    for dll, (enabled, action) in {1: (1, 2), 2: (1, 1), 0: (0, None)}.items():
        table.set(0, "NAV_DLL_ACT", dll)
        assert table.value("FS_GCS_ENABL", 0) == enabled
        if action is not None:
            assert table.value("FS_LONG_ACTN", 0) == action  # 2 LOITER (Hold), 1 RTL
        assert table.value("NAV_DLL_ACT", 0) == dll
    for gf, fence in {0: -1, 1: 0, 2: 2, 3: 1}.items():
        table.set(0, "GF_ACTION", gf)
        assert table.value("FENCE_ACTION", 0) == fence and table.value("GF_ACTION", 0) == gf
    for name, value in (("NAV_DLL_ACT", 3), ("NAV_DLL_ACT", 6), ("GF_ACTION", 4)):
        with pytest.raises(ParamError, match="simulated"):
            table.set(0, name, value)
    with pytest.raises(ParamError, match="fixed by --instance"):
        table.set(0, "MAV_SYS_ID", 9)


def test_px4_param_value_carries_integers_byte_wise_as_int32() -> None:
    rig = px4_rig()
    (pv,) = rig.param_read("COM_DL_LOSS_T")
    assert pv.param_type == INT32 and float_bytes_to_int(pv.param_value) == 10
    assert pv.param_value != 10.0  # not a cast: 10's bytes are a tiny float
    (pv,) = rig.param_read("MAV_SYS_ID")
    assert pv.param_type == INT32 and float_bytes_to_int(pv.param_value) == SYSID
    (pv,) = rig.param_read("NAV_LOITER_RAD")
    assert pv.param_type == REAL32 and pv.param_value == 80.0
    # PARAM_SET: integers byte-wise and typed INT32, floats REAL32.
    (pv,) = rig.param_set("NAV_DLL_ACT", int_to_float_bytes(1), INT32)
    assert float_bytes_to_int(pv.param_value) == 1
    assert rig.ap.params.value("FS_GCS_ENABL", 0) == 1
    assert rig.ap.params.value("FS_LONG_ACTN", 0) == 2
    (pv,) = rig.param_set("NAV_ACC_RAD", 25.5, REAL32)
    assert pv.param_value == 25.5 and rig.ap.params.value("WP_RADIUS", 0) == 25.5
    # A type that is not the parameter's is ignored without a reply, as PX4 does.
    assert rig.param_set("COM_DL_LOSS_T", 20.0, REAL32) == []
    assert rig.param_set("NAV_LOITER_RAD", int_to_float_bytes(100), INT32) == []
    assert rig.ap.params.value("FS_LONG_TIMEOUT", 0) == 10
    assert rig.ap.params.value("WP_LOITER_RAD", 0) == 80
    # ArduPlane's names are unknown to a PX4 vehicle.
    assert rig.param_read("WP_LOITER_RAD") == [] and rig.param_set("WP_LOITER_RAD", 60) == []
    assert rig.ap.params.value("WP_LOITER_RAD", 0) == 80
    texts = "".join(m.text for m in rig.sink.take("STATUSTEXT"))
    assert "no parameter 'WP_LOITER_RAD'" in texts and "unknown parameter" in texts
    # The whole list: PX4 names only, indexed 0..count-1.
    rig.send(mavlink.MAVLink_param_request_list_message(SYSID, 1))
    listed = rig.sink.take("PARAM_VALUE")
    assert [m.param_id for m in listed] == [s.name for s in PX4_SPECS]
    assert [m.param_index for m in listed] == list(range(len(PX4_SPECS)))
    assert {m.param_type for m in listed} == {INT32, REAL32}


def test_ardupilot_flavour_still_casts_and_does_not_know_px4_names() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.param_set("FS_GCS_ENABL", 1)
    (pv,) = rig.param_read("FS_GCS_ENABL")
    assert pv.param_type == mavlink.MAV_PARAM_TYPE_INT8 and pv.param_value == 1.0
    (pv,) = rig.param_read("MAV_SYSID")
    assert pv.param_value == SYSID
    assert rig.param_read("NAV_LOITER_RAD") == []
    assert rig.param_set("NAV_LOITER_RAD", 120) == []
    assert rig.ap.params.value("WP_LOITER_RAD", 0) == 80


def test_autopilot_version_declares_the_encoding() -> None:
    for flavour, has, lacks in ((FLAVOUR_PX4, BYTEWISE, C_CAST),
                                (FLAVOUR_ARDUPILOT, C_CAST, BYTEWISE)):
        rig = Rig(flavour)
        (version,) = rig.sink.parser.parse_buffer(rig.telemetry.autopilot_version(0))
        assert version.capabilities & has and not version.capabilities & lacks, flavour
        assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT


def _hold_and_reposition(rig: Rig, north_m: float = 1500.0) -> np.ndarray:
    rig.takeoff_amsl(HOME_AMSL + 60)
    rig.fly(120)
    assert rig.ap.mode[0] == Mode.LOITER  # PX4 ended the takeoff in Hold
    lat, lon = rig.latlon(0.0, north_m)
    assert rig.command_int(mavlink.MAV_CMD_DO_REPOSITION, 5, (-1, 1), lat, lon,
                           HOME_AMSL + 60) == 0
    return np.array([0.0, north_m])


def _circle(rig: Rig, centre: np.ndarray, seconds: float) -> np.ndarray:
    dists = []
    for _ in range(round(seconds / DT)):
        rig.ap.step(DT)
        dists.append(float(np.hypot(*(rig.ap.state.pos_enu_m[0] - centre))))
    return np.array(dists)


@pytest.mark.parametrize("radius", [80.0, 120.0])
def test_nav_loiter_rad_is_the_radius_hold_flies(radius: float) -> None:
    rig = px4_rig()
    if radius != 80.0:
        (pv,) = rig.param_set("NAV_LOITER_RAD", radius)
        assert pv.param_value == radius
    centre = _hold_and_reposition(rig)
    rig.fly(150)  # there, and onto the circle (simulated time)
    dists = _circle(rig, centre, 60)
    assert radius - 8 < dists.min() and dists.max() < radius + 15, (dists.min(), dists.max())
    assert abs(float(np.median(dists)) - radius) < 10


def test_mis_takeoff_alt_is_the_default_and_least_takeoff_altitude() -> None:
    rig = px4_rig()
    rig.param_set("MIS_TAKEOFF_ALT", 40.0)
    rig.fly(1.1)
    nan = math.nan
    assert rig.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, nan) == 0
    assert rig.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    rig.fly(90)
    assert rig.ap.mode[0] == Mode.LOITER and rig.rel_alt == pytest.approx(40, abs=2)
    # A NAV_TAKEOFF below it climbs to it, as PX4 does.
    rig = px4_rig(MIS_TAKEOFF_ALT=55)
    rig.takeoff_amsl(HOME_AMSL + 20)
    rig.fly(90)
    assert rig.ap.mode[0] == Mode.LOITER and rig.rel_alt == pytest.approx(55, abs=2)


def test_nav_dll_act_on_a_gcs_heartbeat_and_com_dl_loss_t() -> None:
    rig = px4_rig(SIM_FS_WALL_S=0)
    rig.param_set("NAV_DLL_ACT", int_to_float_bytes(2), INT32)  # Return
    rig.param_set("COM_DL_LOSS_T", int_to_float_bytes(20), INT32)
    rig.takeoff_amsl(HOME_AMSL + 60)
    rig.fly(90)
    assert rig.ap.mode[0] == Mode.LOITER
    gcs = mavlink.MAV_TYPE_GCS
    companion = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, 8,
                                                  0, 0, 4, 3)
    for _ in range(round(5 / DT)):  # a ground station (any system id) is heard
        rig.ap.step(DT)
        rig.heartbeat(245, component=190, mav_type=gcs)
    for _ in range(round(15 / DT)):  # then only the companion: it does not count on PX4
        rig.ap.step(DT)
        rig.send(companion)
    assert not rig.ap.fs_active[0]  # 15 s < COM_DL_LOSS_T 20 s
    for _ in range(round(10 / DT)):
        rig.ap.step(DT)
        rig.send(companion)
    assert rig.ap.fs_active[0] and rig.ap.mode[0] == Mode.RTL
