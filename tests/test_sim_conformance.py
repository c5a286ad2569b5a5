"""sim-vehicle's default streams held to a real ArduPlane 4.7's (the recording in traces/).

The companion on SERIAL0 changed some intervals at once (its SET_MESSAGE_INTERVALs are in the
recording), so those messages' defaults come from the observer on SERIAL1: the types neither
link touched stream at the same rate on both, i.e. the channels share their defaults, and the
real autopilot applied the companion's intervals to SERIAL0 only. The observer's tlog holds
no messages of its own, but it asked for GLOBAL_POSITION_INT at 2 Hz all the same:
LOCAL_POSITION_NED, in the same ArduPlane group, streams at 1 Hz on both links with the very
same timestamps (buckets set up together at boot), while GLOBAL_POSITION_INT runs at 2 Hz on
each link at its own phase (set per link, at different times)."""

from __future__ import annotations

from collections import Counter

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.autopilot import Autopilot, FenceBox
from sim_vehicle.params import ParamTable
from sim_vehicle.telemetry import STREAMS, StreamSchedule, TelemetryEncoder
from sim_vehicle.wire import Framer
from tests.recordings import mavlink_header, recorded_frames, trace_path
from tests.test_sim_px4 import GEO

STREAM_MIN_HZ = 0.4  # below this a type is an event or a reply, not a default stream
# Intended differences, also in docs/sim_vehicle.md:
# - the MAV1_* defaults are 2/4/4/2/1 Hz for a companion; ArduPlane SITL streams 1 Hz
ARDUPLANE_SITL_RATES = {"MAV1_EXT_STAT": 1, "MAV1_POSITION": 1, "MAV1_EXTRA1": 1,
                        "MAV1_EXTRA2": 1, "MAV1_EXTRA3": 1}
# What the recorded observer set for itself (see above): message -> Hz.
OBSERVER_INTERVALS_HZ = {"GLOBAL_POSITION_INT": 2.0}
# ArduPlane's stream groups (ArduPlane/GCS_Mavlink.cpp, STREAM_*_msgs) of the recorded
# default streams the simulator sends: the rate of each is its group's MAV1_* rate. The
# recording alone cannot tell the groups apart, as SITL runs them all at 1 Hz.
ARDUPLANE_STREAM_GROUPS = {
    "SYS_STATUS": "MAV1_EXT_STAT", "GPS_RAW_INT": "MAV1_EXT_STAT",
    "MISSION_CURRENT": "MAV1_EXT_STAT", "GLOBAL_POSITION_INT": "MAV1_POSITION",
    "ATTITUDE": "MAV1_EXTRA1", "AHRS2": "MAV1_EXTRA1", "VFR_HUD": "MAV1_EXTRA2",
    "SYSTEM_TIME": "MAV1_EXTRA3", "WIND": "MAV1_EXTRA3", "BATTERY_STATUS": "MAV1_EXTRA3",
    "NAV_CONTROLLER_OUTPUT": "MAV1_EXT_STAT", "LOCAL_POSITION_NED": "MAV1_POSITION",
    "EKF_STATUS_REPORT": "MAV1_EXTRA3",
}
# The simulator's defaults against SITL's, per stream.
RATE_FACTOR = {name: ParamTable(1).value(group, 0) / ARDUPLANE_SITL_RATES[group]
               for name, group in ARDUPLANE_STREAM_GROUPS.items()}
# - streamed by the simulator, not by ArduPlane by default: MAVSDK waits for HOME_POSITION
#   and EXTENDED_SYS_STATE; FENCE_STATUS because the simulator's fence is on
SIM_ONLY = {"HOME_POSITION", "EXTENDED_SYS_STATE", "FENCE_STATUS"}
# - ArduPlane's default streams the simulator has no meaningful data for (sensors, servos,
#   RC, terrain); and the navigation
#   controller and target, which ArduPlane sends in every mode but MANUAL, where this
#   test's vehicle stays (the recorded one flew: test_sim_flight_conformance compares them)
NOT_SIMULATED = {"AHRS", "POWER_STATUS", "MEMINFO", "SERVO_OUTPUT_RAW", "RC_CHANNELS",
                 "RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "SCALED_PRESSURE",
                 "SCALED_PRESSURE2", "SIMSTATE", "TERRAIN_REPORT", "TERRAIN_REQUEST",
                 "VIBRATION", "AOA_SSA", "AIRSPEED", "ESC_TELEMETRY_1_TO_4",
                 "POSITION_TARGET_GLOBAL_INT", "NAV_CONTROLLER_OUTPUT"}


def _name(msg_id: int) -> str:
    entry = mavlink.mavlink_map.get(msg_id)
    return entry.msgname if entry else str(msg_id)


def _recorded(path) -> tuple[dict[str, float], dict[int, float]]:
    """Rates per vehicle-second of the autopilot's messages (component 1), and the
    companion's SET_MESSAGE_INTERVALs (message id -> interval us)."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    counts: Counter[str] = Counter()
    intervals: dict[int, float] = {}
    boot_ms: list[int] = []
    for frame in recorded_frames(path):
        head = mavlink_header(frame.data)
        if head is None:
            continue
        if frame.outgoing:
            msg = parser.decode(bytearray(frame.data))
            if msg.get_type() == "COMMAND_LONG" and msg.command == 511:
                intervals[int(msg.param1)] = msg.param2
            continue
        if head[1] != 1:
            continue  # not the autopilot (e.g. the companion's heartbeat routed to SERIAL1)
        name = _name(head[2])
        counts[name] += 1
        if name == "SYSTEM_TIME":
            boot_ms.append(parser.decode(bytearray(frame.data)).time_boot_ms)
    span_s = (boot_ms[-1] - boot_ms[0]) / 1000.0
    return {k: v / span_s for k, v in counts.items()}, intervals


def _sim_rates(seconds: float = 60.0, **params: float) -> dict[str, float]:
    """Rates per vehicle-second on one link of a simulated ArduPlane with its defaults."""
    table = ParamTable(1, {"FENCE_ENABLE": 1, **params}, sysids=[1])
    ap = Autopilot(table, GEO, np.zeros((1, 2)), np.array([489.4]), 0.0,
                   fence=FenceBox(-1000.0, -1000.0, 1000.0, 1000.0), boot_s=1.0)
    framers = [Framer(1, 1, None)]
    schedule = StreamSchedule(ap)
    schedule.open("serial0", 0)
    telemetry = TelemetryEncoder(ap, framers, "ardupilot", 0.0)
    parser = mavlink.MAVLink(None)
    counts: Counter[str] = Counter()
    dt = 0.05
    for _ in range(round(seconds / dt)):
        ap.step(dt)
        for data in telemetry.encode_links(schedule.due(ap.t_s), schedule.vehicle).values():
            counts.update(m.get_type() for m in parser.parse_buffer(data) or [])
    return {k: v / seconds for k, v in counts.items()}


def _streams(rates: dict[str, float]) -> set[str]:
    return {k for k, hz in rates.items() if hz >= STREAM_MIN_HZ}


def test_the_real_arduplane_keeps_stream_rates_per_channel() -> None:
    serial0, intervals = _recorded(trace_path("arduplane-4.7-sitl", "companion-serial0.mcap"))
    serial1, _ = _recorded(trace_path("arduplane-4.7-sitl", "observer-serial1.tlog"))
    touched = {_name(k) for k in intervals}
    assert {"ATTITUDE", "GPS_RAW_INT", "VFR_HUD"} <= touched
    for name in _streams(serial1) - touched:
        assert abs(serial0.get(name, 0) - serial1[name]) < 0.1 * serial1[name], name
    for msg_id, us in intervals.items():
        name = _name(msg_id)
        if name not in serial1 or serial1[name] < STREAM_MIN_HZ:
            continue
        assert serial1[name] > 0.9  # SERIAL1 kept its default ...
        want = 0.0 if us < 0 else 1e6 / us
        assert abs(serial0.get(name, 0.0) - want) < 0.1 * max(want, 1), name  # ... SERIAL0 not


def test_each_stream_is_in_arduplanes_group() -> None:
    groups = {s.name: s.group for s in STREAMS}
    assert {name: groups[name] for name in ARDUPLANE_STREAM_GROUPS} == ARDUPLANE_STREAM_GROUPS


def test_default_streams_match_the_recorded_arduplane() -> None:
    recorded = _recorded(trace_path("arduplane-4.7-sitl", "observer-serial1.tlog"))[0]
    defaults = _streams(recorded)
    sim = _sim_rates()
    assert _streams(sim) - defaults == SIM_ONLY
    assert defaults - _streams(sim) == NOT_SIMULATED
    assert {s.name for s in STREAMS} >= defaults - NOT_SIMULATED
    # ArduPlane's defaults, less what the observer set for itself.
    default_hz = {**recorded, **{name: recorded[name] * ARDUPLANE_SITL_RATES[
        ARDUPLANE_STREAM_GROUPS[name]] / hz for name, hz in OBSERVER_INTERVALS_HZ.items()}}
    for name in defaults & _streams(sim):
        want = default_hz[name] * RATE_FACTOR.get(name, 1)
        assert abs(sim[name] - want) < 0.1 * want, (name, sim[name], want)
    # With ArduPlane SITL's stream rates the rates are ArduPlane's defaults.
    as_arduplane = _sim_rates(**ARDUPLANE_SITL_RATES)
    for name in defaults & _streams(sim):
        assert abs(as_arduplane[name] - default_hz[name]) < 0.1 * default_hz[name], name
