"""sim-vehicle cannot be killed by its input: every outgoing field is range-safe, incoming
values outside a sane envelope are refused, a message one vehicle cannot pack is lost for
that vehicle only (and logged), HEARTBEAT stays at 1 Hz whatever a client asks, and bad
command lines end in one clear line and exit status 2, never a traceback."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT
from sim_vehicle.autopilot import Autopilot
from sim_vehicle.dynamics import VehicleState
from sim_vehicle.params import ParamTable
from sim_vehicle.telemetry import STREAMS, StreamSchedule, TelemetryEncoder
from sim_vehicle.testing import Sim, command, connect, drain, recv
from sim_vehicle.wire import Framer
from tests.test_sim_px4 import GEO, HOME_AMSL, SYSID, Rig

ALL = tuple(s.name for s in STREAMS)


def _pair() -> tuple[Autopilot, TelemetryEncoder]:
    ap = Autopilot(ParamTable(2, sysids=[1, 2]), GEO, np.array([[0.0, 0.0], [30.0, 0.0]]),
                   np.array([HOME_AMSL, HOME_AMSL]), 0.0, boot_s=1.0)
    for _ in range(30):
        ap.step(0.05)
    return ap, TelemetryEncoder(ap, [Framer(1, 1, None), Framer(2, 1, None)], "ardupilot", 0.0)


def _decode(data: bytes) -> list:
    parser = mavlink.MAVLink(None)
    return parser.parse_buffer(data) or []


@pytest.mark.parametrize("poison", [math.inf, -math.inf, math.nan, 1e300, -1e300])
def test_every_message_packs_whatever_the_state_of_a_vehicle_holds(poison: float) -> None:
    ap, telemetry = _pair()
    healthy = {name: _decode(telemetry.pack(name, 1)) for name in ALL}
    st = ap.state
    bad = np.array([poison, 0.0])
    ap.state = VehicleState(pos_enu_m=st.pos_enu_m + np.array([[poison, poison], [0, 0]]),
                            alt_m=st.alt_m + bad, heading_rad=st.heading_rad + bad,
                            airspeed_m_s=st.airspeed_m_s + bad, bank_rad=st.bank_rad + bad,
                            climb_m_s=st.climb_m_s + bad)
    ap.home_alt_amsl_m[0] = poison
    ap.home_enu_m[0] = poison
    ap.fence_breach_count[0] = 10**9
    ap.step(0.05)
    for name in ALL:
        assert len(_decode(telemetry.pack(name, 0))) == 1, name
    assert not telemetry.drain_faults()
    # The other vehicle is untouched.
    for name in ("GLOBAL_POSITION_INT", "HOME_POSITION", "GPS_RAW_INT"):
        (before,), (after,) = healthy[name], _decode(telemetry.pack(name, 1))
        assert (getattr(after, "lat", None), getattr(after, "alt", None)) == (
            getattr(before, "lat", None), getattr(before, "alt", None)), name


def test_a_message_one_vehicle_cannot_pack_is_lost_for_it_alone_and_reported() -> None:
    ap, telemetry = _pair()
    ap.mission_seq[0] = 10**6  # no command gets it there: a stand-in for an unforeseen bug
    # MISSION_CURRENT reports the seq of a mission with items besides ArduPilot's home slot
    ap.missions[0] = [None, None]
    schedule = StreamSchedule(ap)
    schedule.open("a", 0)
    schedule.open("b", 1)
    seen: dict[int, set[str]] = {0: set(), 1: set()}
    for _ in range(40):
        ap.step(0.05)
        out = telemetry.encode_links(schedule.due(ap.t_s), schedule.vehicle)
        for slot, data in out.items():
            seen[slot] |= {m.get_type() for m in _decode(data)}
    assert "MISSION_CURRENT" not in seen[0] and "MISSION_CURRENT" in seen[1]
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "SYS_STATUS"} <= seen[0]
    faults = telemetry.drain_faults()
    assert faults and {(v, name) for v, name, _ in faults} == {(0, "MISSION_CURRENT")}


@pytest.mark.parametrize(("params", "why"), [
    ((1, 0, 0, 0, -35.0, 149.0, 3e6), "home altitude"),  # overflowed int32 mm before
    ((0, 0, 0, 0, GEO.lat_deg, GEO.lon_deg, -1e9), "home altitude"),
    ((0, 0, 0, 0, GEO.lat_deg, GEO.lon_deg, math.inf), "not finite"),
    ((0, 0, 0, 0, 95.0, GEO.lon_deg, 500.0), "out of range"),
])
def test_absurd_home_positions_are_refused(params: tuple, why: str) -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.run(1.5)
    if params[0] == 1:  # "here", at an absurd altitude of the vehicle itself
        rig.ap.home_alt_amsl_m[0] = 3e6
        assert rig.command_long(mavlink.MAV_CMD_DO_SET_HOME, *params) == \
            mavlink.MAV_RESULT_DENIED
        rig.ap.home_alt_amsl_m[0] = HOME_AMSL
    else:
        assert rig.command_long(mavlink.MAV_CMD_DO_SET_HOME, *params) == \
            mavlink.MAV_RESULT_DENIED
    assert any(why in m.text for m in rig.sink.take("STATUSTEXT"))
    assert rig.ap.home_alt_amsl_m[0] == HOME_AMSL
    rig.run(2.0)
    assert rig.sink.take("GLOBAL_POSITION_INT")


def test_targets_beyond_the_envelope_are_refused() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.run(1.5)
    lat, lon = rig.latlon(100.0, 100.0)
    for frame, params, alt in ((6, (-1, 1, 0, 0), 1e9), (6, (-1, 1, 1e12, 0), 100.0),
                               (5, (-1, 1, 0, 0), math.inf)):
        assert rig.command_int(mavlink.MAV_CMD_DO_REPOSITION, frame, params, lat, lon,
                               alt) == mavlink.MAV_RESULT_DENIED
    assert rig.command_long(mavlink.MAV_CMD_DO_CHANGE_ALTITUDE, 1e30, 3) == \
        mavlink.MAV_RESULT_DENIED
    rig.run(1.0)
    assert rig.sink.take("HEARTBEAT")


def test_one_bad_command_stops_neither_vehicle_and_heartbeat_stays_at_1_hz() -> None:
    with Sim(count=2, speedup=5) as sim:
        a, b = connect(sim.port(0)), connect(sim.port(1))
        # DO_SET_HOME 3e6 m AMSL used to overflow GLOBAL_POSITION_INT and end the process.
        assert command(a, mavlink.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, -35.36, 149.16, 3e6) == \
            mavlink.MAV_RESULT_DENIED
        # 1 us intervals: refused for HEARTBEAT, taken for a stream (which then goes out at
        # most once per physics step); HEARTBEAT stays at 1 Hz of simulated time.
        assert command(a, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1) == mavlink.MAV_RESULT_DENIED
        assert command(a, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mavlink.MAVLINK_MSG_ID_ATTITUDE, 1) == mavlink.MAV_RESULT_ACCEPTED
        drain(a)
        beats, attitudes, first = 0, 0, None
        while True:  # 6 simulated seconds, by the vehicle's own clock
            msg = recv(a, ["HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT"], 10)
            if msg.get_type() == "GLOBAL_POSITION_INT":
                first = msg.time_boot_ms if first is None else first
                if msg.time_boot_ms - first >= 6000:
                    break
            elif first is not None and msg.get_type() == "HEARTBEAT":
                beats += msg.get_srcComponent() == 1
            elif first is not None:
                attitudes += 1
        assert 5 <= beats <= 7, beats
        assert attitudes >= 100  # 20 Hz physics: one per step
        drain(b)  # unread since it connected: the next position is from after a's commands
        assert recv(b, "GLOBAL_POSITION_INT").lat != 0  # the other vehicle flies on
        assert sim.alive()
    assert sim.proc.returncode == 0


CLI_CASES = [
    (("--heading-deg", "inf"), "--heading-deg: 'inf' must be a finite number"),
    (("--heading-deg", "nan"), "--heading-deg: 'nan' must be a finite number"),
    (("--spacing-m", "nan"), "--spacing-m: 'nan' must be a finite number"),
    (("--spacing-m", "1e30"), "--spacing-m 1e+30 out of range"),
    (("--fence-origin", "-35.37,149.16", "--fence-size-m", "1000,1000",
      "--fence-margin-m", "1e30"), "--fence-margin-m 1e+30 out of range"),
    (("--home", "-35.36,149.16,3e6"), "altitude 3e+06 m outside"),
    (("--boot-s", "inf"), "--boot-s: 'inf' must be a finite number"),
    (("--truth-hz", "nan"), "--truth-hz: 'nan' must be a finite number"),
]


@pytest.mark.parametrize(("args", "message"), CLI_CASES)
def test_bad_command_lines_end_in_one_clear_line(args: tuple, message: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "sim_vehicle.cli", "--duration-s", "1",
                           *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and message in proc.stderr.strip().splitlines()[-1]


def test_an_unwritable_log_directory_is_one_clear_line(tmp_path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    proc = subprocess.run([sys.executable, "-m", "sim_vehicle.cli", "--duration-s", "1",
                           "--log", str(blocker / "logs")], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == (
        f"sim-vehicle: error: --log {blocker / 'logs'}: cannot write there (Not a directory)")


def test_a_port_in_use_is_one_clear_line(tmp_path) -> None:
    with Sim() as sim:
        proc = subprocess.run([sys.executable, "-m", "sim_vehicle.cli", "--duration-s", "1",
                               "--instance", str(sim.instance), "--log", str(tmp_path)],
                              capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert f"cannot listen on 127.0.0.1:{sim.port()} (SERIAL0)" in last
    assert "Address already in use" in last


NASTY = (math.nan, math.inf, -math.inf, 1e30, -1e30, 2.0**31, -1.0, 0.0, 1.0, 3.0)


def test_every_command_with_nasty_parameters_gets_an_ack_and_no_exception() -> None:
    rng = np.random.default_rng(7)
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.run(1.5)
    for command_id in sorted(rig.protocol._commands):
        for _ in range(40):
            params = [float(rng.choice(NASTY)) for _ in range(7)]
            rig.command_long(command_id, *params)  # raises if no COMMAND_ACK came back
            x, y = (int(rng.integers(-(2**31), 2**31)) for _ in range(2))
            rig.send(mavlink.MAVLink_command_int_message(
                SYSID, 1, int(rng.integers(0, 20)), command_id, 0, 0, *params[:4], x, y,
                params[6]))
            assert rig.sink.take("COMMAND_ACK")
        rig.run(0.2)
    assert rig.sink.take("HEARTBEAT")


def _random_message(cls: type, rng: np.random.Generator):
    """A message of `cls` with random field values of the right wire types: ints anywhere in
    their range, floats from NASTY, strings and arrays of random bytes."""
    ints = {"uint8_t": (0, 2**8), "int8_t": (-(2**7), 2**7), "uint16_t": (0, 2**16),
            "int16_t": (-(2**15), 2**15), "uint32_t": (0, 2**32), "int32_t": (-(2**31), 2**31),
            "uint64_t": (0, 2**63), "int64_t": (-(2**63), 2**63)}
    def one(kind: str) -> object:
        if kind in ("float", "double"):
            return float(rng.choice(NASTY))
        lo, hi = ints[kind]
        return int(rng.integers(lo, min(hi, 2**63), dtype=np.int64))

    values = []
    for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        length = cls.array_lengths[cls.ordered_fieldnames.index(name)]
        if kind == "char":
            values.append(bytes(rng.integers(0, 256, max(length, 1)).tolist()))
        else:
            values.append([one(kind) for _ in range(length)] if length else one(kind))
    return cls(*values)


def test_every_handled_message_with_random_fields_raises_nothing() -> None:
    rng = np.random.default_rng(11)
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.run(1.5)
    classes = {cls.msgname: cls for cls in mavlink.mavlink_map.values()}
    for name in sorted(rig.protocol._messages):
        for _ in range(200):
            msg = _random_message(classes[name], rng)
            if hasattr(msg, "target_system"):
                msg.target_system = SYSID
            rig.send(msg)
        rig.run(0.1)
    rig.sink.sent.clear()
    rig.run(1.0)
    assert rig.sink.take("HEARTBEAT")
