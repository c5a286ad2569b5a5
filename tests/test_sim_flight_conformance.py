"""A whole flight of sim-vehicle held to the recorded flights of a real ArduPlane 4.7 and a
real PX4 (traces/): boot, pre-arm, TAKEOFF, GUIDED repositions, RTL.

The sim is flown with the very commands the companion sent in each recording, replayed from
the recording at the same vehicle-time spacing (waiting, where the companion waited, for
pre-arm and for the end of the takeoff), over real TCP links of a real `sim-vehicle`: for
ArduPlane the companion's SERIAL0 plus a passive observer on SERIAL1, as recorded. Both
flights, recorded and simulated, go through one `summarise`, and the test compares the
summaries: the sequence of HEARTBEAT (custom_mode, base_mode, system_status) states, the
ACK results per command, which messages stream at what rate in each phase, and the status
messages the recordings show (boot order, POSITION_TARGET_GLOBAL_INT echoes of each
reposition, MISSION_ITEM_REACHED, TIMESYNC requests, speed-change STATUSTEXT). All times
are vehicle times (time_boot_ms). Intended differences are named below and in
docs/sim_vehicle.md."""

from __future__ import annotations

import itertools
import math
import statistics
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT, FLAVOUR_PX4, decode_px4_custom, mode_name
from sim_vehicle.testing import Sim
from swarm_shared.geo import ardupilot_north_east_m, px4_north_east_m
from tests.recordings import mavlink_header, recorded_frames, trace_path

STREAM_MIN_HZ = 0.4  # below this a type is an event or a reply, not a stream
RATE_TOLERANCE = 0.15
GUIDED_REPLAY_S = 200.0  # of the recorded search, then the recorded RTL
RTL_S = 60.0
SPEEDUP = 20
WALL_LIMIT_S = 240.0
COMPANION = 191
PX4_HOLD, PX4_TAKEOFF, PX4_RTL = 0x03040000, 0x02040000, 0x05040000  # AUTO.LOITER, ...

# --- intended differences (docs/sim_vehicle.md, "Differences") ----------------------------
# ArduPlane's default streams the simulator has nothing to fill with (sensors, servos, RC,
# terrain), on either link.
ARDUPLANE_NOT_SIMULATED = {
    "AHRS", "POWER_STATUS", "MEMINFO", "SERVO_OUTPUT_RAW", "RC_CHANNELS", "RAW_IMU",
    "SCALED_IMU2", "SCALED_IMU3", "SCALED_PRESSURE", "SCALED_PRESSURE2", "SIMSTATE",
    "TERRAIN_REPORT", "TERRAIN_REQUEST", "VIBRATION", "AOA_SSA", "AIRSPEED",
    "ESC_TELEMETRY_1_TO_4",
}
# Streamed by the simulator only: MAVSDK waits for HOME_POSITION and EXTENDED_SYS_STATE
# (on SERIAL1, which nobody quietened).
ARDUPLANE_SIM_ONLY = {"HOME_POSITION", "EXTENDED_SYS_STATE"}
# PX4 streams about 260 messages per second on its onboard link; the simulator streams its
# ArduPilot-like set. These recorded PX4 streams are not simulated ...
PX4_NOT_SIMULATED = {
    "ALTITUDE", "ATTITUDE_QUATERNION", "ATTITUDE_TARGET", "DISTANCE_SENSOR",
    "ESTIMATOR_STATUS", "HIGHRES_IMU", "ODOMETRY",
    "OPEN_DRONE_ID_LOCATION", "OPEN_DRONE_ID_SYSTEM", "ORBIT_EXECUTION_STATUS", "PING",
    "POSITION_TARGET_LOCAL_NED", "SCALED_PRESSURE", "SERVO_OUTPUT_RAW", "VIBRATION",
    "WIND_COV", "UNKNOWN_8", "UNKNOWN_380", "UNKNOWN_411", "UNKNOWN_436",
}
# ... and MISSION_CURRENT, whose interval PX4 refuses to change (FAILED, as recorded and as
# simulated), streams at the simulator's MAV1_EXT_STAT default (2 Hz), PX4's at 1 Hz.
# LOCAL_POSITION_NED streams at PX4's rate for a ground-station link, 1 Hz; its onboard
# link's (recorded) is 30 Hz.
PX4_RATE_DIFFERENT = {"MISSION_CURRENT": 2.0, "LOCAL_POSITION_NED": 1.0 / 30.0}
# The recorded PX4 plane climbed to its takeoff altitude and ended the takeoff 10 s after
# NAV_TAKEOFF; the simulated one rolls and climbs for longer, so its TAKEOFF heartbeats run
# longer: the states and their order are compared, not their count.


@dataclass
class Seen:
    """One message on one link, at the vehicle time of the last position seen on it."""

    t_s: float
    msg: object
    outgoing: bool
    link: str


def _decoder() -> mavlink.MAVLink:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    return parser


def _from_recording(path, link: str) -> list[Seen]:
    parser, out, t = _decoder(), [], math.nan
    for frame in recorded_frames(path):
        if mavlink_header(frame.data) is None:
            continue
        msg = parser.decode(bytearray(frame.data))
        if msg is None or msg.get_type() == "BAD_DATA":
            continue
        if msg.get_type() == "GLOBAL_POSITION_INT" and msg.get_srcComponent() == 1:
            t = msg.time_boot_ms / 1000.0
        out.append(Seen(t, msg, frame.outgoing, link))
    return out


def _name(msg) -> str:
    name = msg.get_type()
    return f"UNKNOWN_{msg.get_msgId()}" if name.startswith("UNKNOWN") else name


# --- one summary for a recorded and a simulated flight ------------------------------------

@dataclass
class Summary:
    states: list[tuple[int, int, int]] = field(default_factory=list)
    acks: dict[str, set[int]] = field(default_factory=lambda: defaultdict(set))
    # link -> phase -> message -> Hz: over the whole phase (which messages stream), and
    # between its first and last message in the phase (the rate it streams at once it
    # started: a stream that starts mid-phase, as AHRS2 does after the GPS fix, has a phase
    # average that depends on how long the phase lasted, which a replay cannot pin).
    rates: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    streaming_hz: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    echoes: tuple[int, int] = (0, 0)  # repositions echoed by POSITION_TARGET, of those checked
    reached: tuple[int, int] = (0, 0)  # reposition intervals with MISSION_ITEM_REACHED, of all
    timesync_period_s: float = math.nan
    speed_texts: tuple[int, int] = (0, 0)  # accepted DO_CHANGE_SPEEDs said, of all
    boot: dict[str, float] = field(default_factory=dict)
    # ATTITUDE in GUIDED turns banked over 0.2 rad: (pitchspeed / yawspeed) / tan(roll), 1
    # for body rates (earth-frame heading rates would give 0).
    turn_rate_ratios: list[float] = field(default_factory=list)
    mission_current: set[tuple[int, int, int, int]] = field(default_factory=set)
    # On the companion link, within 1 s of the accepted ARM: the messages that told home.
    home_at_arming: set[str] = field(default_factory=set)
    # BATTERY_STATUS on the companion link: (battery_function, type), and per phase the
    # (current A, mAh used, % remaining) of each.
    battery_kind: set[tuple[int, int]] = field(default_factory=set)
    # Unsolicited PARAM_VALUEs of the flight statistics on the companion link: name ->
    # [(vehicle time, value, type, index)].
    stats: dict[str, list[tuple[float, float, int, int]]] = field(
        default_factory=lambda: defaultdict(list))
    battery: dict[str, list[tuple[float, int, int]]] = field(
        default_factory=lambda: defaultdict(list))
    # NAV_CONTROLLER_OUTPUT on the companion link, per phase: (wp_dist, xtrack_error,
    # |nav_roll|, alt_error, nav_bearing - target_bearing).
    nav_output: dict[str, list[tuple[float, float, float, float, float]]] = field(
        default_factory=lambda: defaultdict(list))
    # LOCAL_POSITION_NED against GLOBAL_POSITION_INT (_local_against_global).
    local_position: list[tuple[float, float]] = field(default_factory=list)
    # SYS_STATUS on the companion link, per phase: (present, enabled, healthy) -> count.
    sensors: dict[str, Counter] = field(default_factory=lambda: defaultdict(Counter))


def _phase(hb, flavour: str) -> str:
    if not hb.base_mode & 128:
        return "disarmed"
    if flavour == FLAVOUR_PX4:
        mode = decode_px4_custom(hb.custom_mode)[0]
        name = mode.name if mode is not None else str(hb.custom_mode)
    else:
        name = mode_name(hb.custom_mode)
    return {"TAKEOFF": "takeoff", "GUIDED": "guided", "LOITER": "guided",
            "RTL": "rtl"}.get(name, name)


def _command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry else str(command)


def summarise(seen: list[Seen], flavour: str, home_amsl_m: float) -> Summary:
    s = Summary()
    hb = None
    counts: dict[str, dict[str, Counter]] = defaultdict(lambda: defaultdict(Counter))
    span: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    last_t: dict[str, float] = {}
    span_at_first: dict[tuple[str, str, str], float] = {}
    span_at_last: dict[tuple[str, str, str], float] = {}
    reposition = None  # (t, lat, lon, alt AMSL) of the last accepted one
    repositions: list[tuple[float, int, int, float]] = []
    targets: list[tuple[float, int, int, float]] = []
    reached_t: list[float] = []
    sent_speed: dict[str, tuple[float, float]] = {}
    speed_acks: list[tuple[float, float]] = []
    texts: list[tuple[float, str]] = []
    timesync_t: list[float] = []
    for item in seen:
        msg, name = item.msg, _name(item.msg)
        if item.outgoing:
            if name == "COMMAND_INT" and msg.command == mavlink.MAV_CMD_DO_REPOSITION:
                alt = msg.z + (home_amsl_m if msg.frame in (3, 6) else 0.0)
                reposition = (item.t_s, msg.x, msg.y, alt)
            elif name == "COMMAND_LONG" and msg.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
                sent_speed[item.link] = (item.t_s, msg.param2)
            continue
        if msg.get_srcComponent() != 1:
            continue  # a companion's heartbeat forwarded to SERIAL1
        if name == "HEARTBEAT":
            state = (msg.custom_mode, msg.base_mode, msg.system_status)
            if item.link == "companion" and (not s.states or s.states[-1] != state):
                s.states.append(state)
            hb = msg
        if item.link == "companion" and name == "COMMAND_ACK":
            s.acks[_command_name(msg.command)].add(msg.result)
        if hb is None or math.isnan(item.t_s):
            continue
        phase = _phase(hb, flavour)
        counts[item.link][phase][name] += 1
        if name == "GLOBAL_POSITION_INT":
            prev = last_t.get(item.link)
            if prev is not None and 0 < item.t_s - prev < 5:
                span[item.link][phase] += item.t_s - prev
            last_t[item.link] = item.t_s
        span_at_first.setdefault((item.link, phase, name), span[item.link][phase])
        span_at_last[(item.link, phase, name)] = span[item.link][phase]
        if item.link != "companion":
            continue
        if name == "COMMAND_ACK":
            if msg.command == mavlink.MAV_CMD_DO_REPOSITION and msg.result == 0 and reposition:
                repositions.append(reposition)
            if msg.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and msg.result == 0 \
                    and item.link in sent_speed:
                speed_acks.append((item.t_s, sent_speed[item.link][1]))
        elif name == "POSITION_TARGET_GLOBAL_INT" and phase == "guided":
            targets.append((item.t_s, msg.lat_int, msg.lon_int, msg.alt))
        elif name == "MISSION_ITEM_REACHED":
            reached_t.append(item.t_s)
        elif name == "TIMESYNC" and msg.tc1 == 0:
            timesync_t.append(item.t_s)
        elif name == "STATUSTEXT":
            texts.append((item.t_s, msg.text))
        elif name == "MISSION_CURRENT":
            s.mission_current.add((msg.seq, msg.total, msg.mission_state, msg.mission_mode))
        elif name == "PARAM_VALUE" and msg.param_id.startswith("STAT_"):
            s.stats[msg.param_id].append((item.t_s, msg.param_value, msg.param_type,
                                          msg.param_index))
        elif name == "NAV_CONTROLLER_OUTPUT":
            s.nav_output[phase].append((msg.wp_dist, msg.xtrack_error, abs(msg.nav_roll),
                                        msg.alt_error, msg.nav_bearing - msg.target_bearing))
        elif name == "SYS_STATUS":
            s.sensors[phase][(msg.onboard_control_sensors_present,
                              msg.onboard_control_sensors_enabled,
                              msg.onboard_control_sensors_health)] += 1
        elif name == "BATTERY_STATUS":
            s.battery_kind.add((msg.battery_function, msg.type))
            s.battery[phase].append((msg.current_battery / 100.0, msg.current_consumed,
                                     msg.battery_remaining))
    armed_t = next((i.t_s for i in seen if not i.outgoing and i.link == "companion"
                    and _name(i.msg) == "COMMAND_ACK" and i.msg.result == 0
                    and i.msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM), math.nan)
    s.home_at_arming = {_name(i.msg) for i in seen
                        if not i.outgoing and i.link == "companion"
                        and armed_t <= i.t_s <= armed_t + 1.0
                        and _name(i.msg) in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN")}
    for item in seen:  # ATTITUDE is quiet on the companion link: any link's will do
        msg = item.msg
        if not item.outgoing and _name(msg) == "ATTITUDE" and abs(msg.roll) > 0.2 \
                and abs(msg.yawspeed) > 0.02:
            s.turn_rate_ratios.append(msg.pitchspeed / msg.yawspeed / math.tan(msg.roll))
    for link, phases in counts.items():
        s.rates[link] = {p: {k: n / span[link][p] for k, n in c.items()}
                         for p, c in phases.items() if span[link][p] >= 5.0}
        s.streaming_hz[link] = {
            p: {k: (n - 1) / (span_at_last[link, p, k] - span_at_first[link, p, k])
                for k, n in c.items()
                if n > 1 and span_at_last[link, p, k] > span_at_first[link, p, k]}
            for p, c in phases.items() if p in s.rates[link]}
    # Each accepted reposition: the last target streamed before the next one echoes it.
    echoed = checked = with_reached = intervals = 0
    for k, (t0, lat, lon, alt) in enumerate(repositions):
        t1 = repositions[k + 1][0] if k + 1 < len(repositions) else t0 + 10.0
        inside = [tg for tg in targets if t0 + 1.0 < tg[0] < t1]
        if inside:
            checked += 1
            _, tlat, tlon, talt = inside[-1]
            echoed += abs(tlat - lat) <= 1 and abs(tlon - lon) <= 1 and abs(talt - alt) < 0.5
        if t1 - t0 >= 5.0 and k + 1 < len(repositions):
            intervals += 1
            with_reached += any(t0 <= t < t1 for t in reached_t)
    s.echoes, s.reached = (echoed, checked), (with_reached, intervals)
    s.local_position = _local_against_global(seen)
    if len(timesync_t) > 2:  # mean period (vehicle times are as coarse as the positions)
        s.timesync_period_s = (timesync_t[-1] - timesync_t[0]) / (len(timesync_t) - 1)
    said = sum(any(t0 - 0.01 <= t <= t0 + 1.0 and text == f"Set airspeed {int(v)} m/s"
                   for t, text in texts) for t0, v in speed_acks)
    s.speed_texts = (said, len(speed_acks))
    return s


def _local_against_global(seen: list[Seen], flavour: str = FLAVOUR_ARDUPILOT
                          ) -> list[tuple[float, float]]:
    """Each LOCAL_POSITION_NED of the companion link against GLOBAL_POSITION_INT
    interpolated to its time_boot_ms, north, east and down from the EKF origin as the
    autopilot's flat earth has them: (position difference m, velocity difference m/s).
    ArduPilot's origin is its GPS_GLOBAL_ORIGIN, on its sphere of 6378.1 km; PX4 sends no
    origin, so its own is the one that fits best (the median difference taken out), on its
    azimuthal equidistant projection of 6371 km."""
    px4 = flavour == FLAVOUR_PX4
    north_east_m = px4_north_east_m if px4 else ardupilot_north_east_m
    origin, globals_, locals_ = None, [], []
    for item in seen:
        msg, name = item.msg, _name(item.msg)
        if item.outgoing or item.link != "companion" or msg.get_srcComponent() != 1:
            continue
        if px4 and name == "GLOBAL_POSITION_INT" and origin is None and msg.lat != 0:
            origin = (msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0)  # the first position
        if name == "GPS_GLOBAL_ORIGIN" and origin is None:
            origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
        elif name == "GLOBAL_POSITION_INT" and origin is not None:
            north, east = north_east_m(msg.lat / 1e7, msg.lon / 1e7, *origin[:2])
            globals_.append((msg.time_boot_ms / 1000.0, north, east,
                             origin[2] - msg.alt / 1000.0, msg.vx / 100.0, msg.vy / 100.0,
                             msg.vz / 100.0))
        elif name == "LOCAL_POSITION_NED" and origin is not None:
            locals_.append((msg.time_boot_ms / 1000.0, msg.x, msg.y, msg.z, msg.vx, msg.vy,
                            msg.vz))
    if len(globals_) < 2:
        return []
    g, lo = np.array(globals_), np.array(locals_)
    lo = lo[(lo[:, 0] > g[0, 0]) & (lo[:, 0] < g[-1, 0])]
    at = np.stack([np.interp(lo[:, 0], g[:, 0], g[:, k]) for k in range(1, 7)], axis=1)
    diff = at - lo[:, 1:]
    if px4:
        diff[:, :3] -= np.median(diff[:, :3], axis=0)
    return list(zip(np.linalg.norm(diff[:, :3], axis=1).tolist(),
                    np.linalg.norm(diff[:, 3:], axis=1).tolist(), strict=True))


def _boot_order(seen: list[Seen]) -> dict[str, float]:
    """Vehicle times of the GPS fix, the first HOME_POSITION and the first GPS time, and the
    largest VFR_HUD altitude before the fix, on the observer link (ArduPlane); and on the
    companion link, where HOME_POSITION does not stream, of the first home told and the
    first AHRS2."""
    out: dict[str, float] = {}
    for item in seen:
        if item.outgoing or math.isnan(item.t_s):
            continue
        name = _name(item.msg)
        if item.link == "companion" and name in ("HOME_POSITION", "AHRS2",
                                                 "LOCAL_POSITION_NED"):
            out.setdefault(f"companion_{name.lower()}", item.t_s)
        if item.link != "observer":
            continue
        if name == "GPS_RAW_INT":
            out.setdefault(f"fix_type_{min(item.msg.fix_type, 3)}", item.t_s)
        if name == "GPS_RAW_INT" and item.msg.fix_type >= 3:
            out.setdefault("fix", item.t_s)
        elif name == "SYS_STATUS" and item.msg.onboard_control_sensors_present & 0x20:
            out.setdefault("gps_present", item.t_s)
        elif name == "HOME_POSITION":
            out.setdefault("home", item.t_s)
        elif name == "VFR_HUD" and "fix" not in out:
            out["hud_alt_before_fix_m"] = max(out.get("hud_alt_before_fix_m", -math.inf),
                                              abs(item.msg.alt))
        elif name == "SYSTEM_TIME":
            out.setdefault("first_time" if item.msg.time_unix_usec else "no_time", item.t_s)
            if item.msg.time_unix_usec == 0:
                out["last_no_time"] = item.t_s
    return out


# --- flying the sim with the recorded commands ---------------------------------------------

class Link:
    def __init__(self, name: str, port: int, source: tuple[int, int]) -> None:
        self.name = name
        self.conn = mavutil.mavlink_connection(
            f"tcp:127.0.0.1:{port}", source_system=source[0], source_component=source[1],
            autoreconnect=False)
        self.seen: list[Seen] = []
        self.t_s = math.nan
        self.last: dict[str, object] = {}

    def pump(self) -> None:
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            if msg.get_type() == "BAD_DATA":
                continue
            if msg.get_type() == "GLOBAL_POSITION_INT":
                self.t_s = msg.time_boot_ms / 1000.0
            self.last[msg.get_type()] = msg
            self.seen.append(Seen(self.t_s, msg, False, self.name))

    def send(self, msg) -> None:
        self.conn.mav.send(msg)
        self.seen.append(Seen(self.t_s, msg, True, self.name))


class Flight:
    """A sim flown by the recorded companion's commands."""

    def __init__(self, sim: Sim, links: list[Link], flavour: str) -> None:
        self.sim, self.links, self.flavour = sim, links, flavour
        self.companion = links[0]
        self.wall_deadline = time.monotonic() + WALL_LIMIT_S
        self.next_beat_s = 0.0

    @property
    def t_s(self) -> float:
        t = self.companion.t_s
        return 0.0 if math.isnan(t) else t

    def pump(self) -> None:
        for link in self.links:
            link.pump()
        if self.t_s >= self.next_beat_s:  # the companion's own 1 Hz heartbeat
            self.next_beat_s = self.t_s + 1.0
            self.companion.send(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))
        time.sleep(0.005)

    def until(self, done, what: str) -> None:
        while not done():
            assert time.monotonic() < self.wall_deadline, f"no {what} in {WALL_LIMIT_S} s"
            assert self.sim.alive(), self.sim.log_text()[-2000:]
            self.pump()

    def wait_s(self, seconds: float) -> None:
        end = self.t_s + seconds
        self.until(lambda: self.t_s >= end, f"{seconds} vehicle seconds")

    def replay(self, commands: list[tuple[float, object]], limit_s: float = math.inf) -> None:
        """Send commands at their recorded spacing in vehicle time, and after an ARM the
        next only once a HEARTBEAT says armed, as the recorded companion did (PX4 tells
        arming at its next 1 Hz beat: a loaded host that delays the ARM would otherwise let
        the takeoff follow before any beat showed the vehicle armed in Hold)."""
        if not commands:
            return
        t0_rec, t0 = commands[0][0], self.t_s
        for t_rec, msg in commands:
            if t_rec - t0_rec > limit_s:
                break
            self.until(lambda t_rec=t_rec: self.t_s - t0 >= t_rec - t0_rec, "replay time")
            msg.target_system = self.sim.sysid()
            self.companion.send(msg)
            if (msg.get_type() == "COMMAND_LONG" and msg.param1 == 1
                    and msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM):
                self.until(lambda: self.companion.last["HEARTBEAT"].base_mode
                           & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, "an armed HEARTBEAT")


def _recorded_commands(seen: list[Seen]) -> list[tuple[float, object]]:
    wanted = {"COMMAND_LONG", "COMMAND_INT", "SET_MODE"}
    return [(0.0 if math.isnan(i.t_s) else i.t_s, i.msg) for i in seen
            if i.outgoing and i.msg.get_type() in wanted]


def _split(commands: list[tuple[float, object]], flavour: str):
    """Setup (before the takeoff), takeoff (mode/arm/NAV_TAKEOFF), search (after the takeoff,
    until RTL), and the RTL command."""
    def is_mode(msg, *modes) -> bool:
        if msg.get_type() != "COMMAND_LONG" or msg.command != mavlink.MAV_CMD_DO_SET_MODE:
            return False
        return (msg.param2, msg.param3) in modes if flavour == FLAVOUR_PX4 else \
            msg.param2 in modes

    takeoff_cmds = {mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_NAV_TAKEOFF}
    first_takeoff = next(k for k, (_, m) in enumerate(commands)
                         if getattr(m, "command", None) in takeoff_cmds or is_mode(m, 13))
    if flavour == FLAVOUR_PX4:
        search_start = next(k for k, (_, m) in enumerate(commands)
                            if k > first_takeoff and is_mode(m, (4, 3)))
        rtl = next(k for k, (_, m) in enumerate(commands) if is_mode(m, (4, 5)))
    else:
        search_start = next(k for k, (_, m) in enumerate(commands) if is_mode(m, 15))
        rtl = next(k for k, (_, m) in enumerate(commands) if is_mode(m, 11))
    return (commands[:first_takeoff], commands[first_takeoff:search_start],
            commands[search_start:rtl], commands[rtl:rtl + 1])


def _fly_sim(flavour: str, recorded: list[Seen], sim_args: tuple[str, ...],
             observer: bool) -> list[Seen]:
    setup, takeoff, search, rtl = _split(_recorded_commands(recorded), flavour)
    # ArduPlane: boot as recorded (pre-arm at 23.7 s); the recorded PX4 was booted already.
    boot_s = 23.7 if flavour == FLAVOUR_ARDUPILOT else 2.0
    # ArduPlane SITL waits for its SERIAL0 client (tcp:0:wait), so the recorded companion saw
    # the boot from INITIALISING on, however long it took to connect: the simulator too.
    wait = ("--wait-for-client",) if flavour == FLAVOUR_ARDUPILOT else ()
    with Sim(speedup=SPEEDUP, boot_s=boot_s, args=("--flavour", flavour, *wait,
                                                   *sim_args)) as sim:
        links = [Link("companion", sim.port(), (sim.sysid(), COMPANION))]
        if observer:
            links.append(Link("observer", sim.port(serial=1), (255, 190)))
        flight = Flight(sim, links, flavour)
        if observer and flavour == FLAVOUR_ARDUPILOT:
            # The recorded observer asked for GLOBAL_POSITION_INT at 2 Hz (test_sim_conformance
            # says how the recording shows it; its tlog holds only what it received). Its
            # ACK is awaited before the companion's first HEARTBEAT: from then on SERIAL1 is
            # an active channel, which every forwarded HEARTBEAT needs.
            links[1].send(mavlink.MAVLink_command_long_message(
                sim.sysid(), 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 500_000, 0, 0, 0, 0, 0))
            while "COMMAND_ACK" not in links[1].last:
                assert time.monotonic() < flight.wall_deadline, "no ACK on SERIAL1"
                links[1].pump()
                time.sleep(0.005)
        flight.until(lambda: "HEARTBEAT" in flight.companion.last, "first HEARTBEAT")
        for _, msg in setup:
            msg.target_system = sim.sysid()
            flight.companion.send(msg)
        # The simulator's own speedup (not in the recording): faster once connected.
        flight.companion.send(mavlink.MAVLink_param_set_message(
            sim.sysid(), 1, b"SIM_SPEEDUP", SPEEDUP, mavlink.MAV_PARAM_TYPE_REAL32))
        # Ready as the companion judges it: ArduPlane's pre-arm bit; PX4 booted (STANDBY).
        flight.until(lambda: flight.t_s > boot_s and flight.companion.last.get("SYS_STATUS")
                     is not None and (flavour == FLAVOUR_PX4 or flight.companion.last[
                         "SYS_STATUS"].onboard_control_sensors_health & 0x10000000), "pre-arm")
        flight.replay(takeoff)
        if flavour == FLAVOUR_PX4:  # PX4 ends its takeoff itself: Hold
            flight.until(lambda: flight.companion.last["HEARTBEAT"].custom_mode == PX4_TAKEOFF,
                         "AUTO.TAKEOFF")
            flight.until(lambda: flight.companion.last["HEARTBEAT"].custom_mode == PX4_HOLD,
                         "Hold after the takeoff")
        else:
            flight.until(lambda: flight.companion.last["GLOBAL_POSITION_INT"].relative_alt
                         > 45_000, "the takeoff altitude")
        flight.replay(search, GUIDED_REPLAY_S)
        flight.replay(rtl)
        flight.wait_s(RTL_S)
    return [item for link in links for item in link.seen]


# Replies and events, compared by their own checks, not as streams (ArduPlane's ~1 Hz of boot
# STATUSTEXTs about its EKF and GPS detection is a named difference: not simulated).
EVENTS = {"STATUSTEXT", "COMMAND_ACK", "PARAM_VALUE", "TIMESYNC", "MISSION_ITEM_REACHED"}


def _companion_beats(seen: list[Seen]) -> tuple[list[bytes], list[bytes]]:
    """The frames of the HEARTBEATs the companion sent on SERIAL0, and of those of its
    HEARTBEATs the observer received on SERIAL1."""
    sent, forwarded = [], []
    for item in seen:
        if _name(item.msg) != "HEARTBEAT" or item.msg.get_srcComponent() != COMPANION:
            continue
        if item.outgoing and item.link == "companion":
            sent.append(bytes(item.msg.get_msgbuf()))
        elif not item.outgoing and item.link == "observer":
            forwarded.append(bytes(item.msg.get_msgbuf()))
    return sent, forwarded


def _streams(rates: dict[str, float]) -> set[str]:
    return {k for k, hz in rates.items() if hz >= STREAM_MIN_HZ and k not in EVENTS}


def _compare_rates(recorded: Summary, simulated: Summary, link: str, phase: str,
                   not_simulated: set[str], sim_only: set[str],
                   different: dict[str, float] | None = None) -> None:
    """The same messages stream in the phase, at the same rates once they streamed."""
    rec, sim = (_streams(x.rates[link][phase]) for x in (recorded, simulated))
    assert rec - not_simulated - sim == set(), ("recorded, not simulated", rec - sim)
    assert sim - rec - sim_only == set(), ("simulated, not recorded", sim - rec)
    rec_hz, sim_hz = (x.streaming_hz[link][phase] for x in (recorded, simulated))
    for name in rec & sim:
        want = rec_hz[name] * (different or {}).get(name, 1.0)
        assert abs(sim_hz[name] - want) <= RATE_TOLERANCE * want, (name, sim_hz[name],
                                                                   rec_hz[name])


# --- the tests --------------------------------------------------------------------------

ARDUPLANE_HOME = (-35.363262, 149.165237, 584.09)
ARDUPLANE_SITL_RATES = ("MAV1_EXT_STAT=1", "MAV1_POSITION=1", "MAV1_EXTRA1=1", "MAV1_EXTRA2=1",
                        "MAV1_EXTRA3=1")


@pytest.mark.slow
def test_a_flight_of_the_arduplane_flavour_matches_the_recorded_arduplane() -> None:
    recorded = (_from_recording(trace_path("arduplane-4.7-sitl", "companion-serial0.mcap"),
                                "companion")
                + _from_recording(trace_path("arduplane-4.7-sitl", "observer-serial1.tlog"),
                                  "observer"))
    lat, lon, alt = ARDUPLANE_HOME
    params = [a for p in ARDUPLANE_SITL_RATES for a in ("--param", p)]
    simulated = _fly_sim(FLAVOUR_ARDUPILOT, [i for i in recorded if i.link == "companion"],
                         ("--home", f"{lat},{lon},{alt}", "--heading-deg", "353", *params),
                         observer=True)
    rec, sim = (summarise(x, FLAVOUR_ARDUPILOT, alt) for x in (recorded, simulated))

    # HEARTBEAT states, in order: INITIALISING (16, CALIBRATING), MANUAL standby, TAKEOFF
    # disarmed, armed on the ground (STANDBY), flying (ACTIVE), GUIDED, RTL.
    assert rec.states == [(16, 17, 2), (0, 81, 3), (13, 89, 3), (13, 217, 3), (13, 217, 4),
                          (15, 217, 4), (11, 217, 4)]
    assert sim.states == rec.states
    # ACK results per command: all accepted, in both.
    assert dict(sim.acks) == dict(rec.acks)
    # ArduPilot forwards the companion's HEARTBEATs to SERIAL1 (active once the observer
    # had asked for its stream): the recorded observer got every one, frame for frame; the
    # simulated one too, but for two still on their way when the flight ended.
    sent, forwarded = _companion_beats(recorded)
    assert len(sent) > 800 and forwarded == sent
    sent, forwarded = _companion_beats(simulated)
    assert forwarded == sent[:len(forwarded)] and len(forwarded) >= len(sent) - 2
    # Streams and rates per phase, per link.
    for link in ("companion", "observer"):
        for phase in ("disarmed", "guided", "rtl"):
            _compare_rates(rec, sim, link, phase, ARDUPLANE_NOT_SIMULATED,
                           ARDUPLANE_SIM_ONLY if link == "observer" else set())
    # Each reposition echoed by POSITION_TARGET_GLOBAL_INT; GUIDED targets reached.
    for summary in (rec, sim):
        echoed, checked = summary.echoes
        assert checked >= 10 and echoed == checked, summary.echoes
        reached, intervals = summary.reached
        assert intervals >= 10 and reached >= 0.7 * intervals, summary.reached
        assert summary.timesync_period_s == pytest.approx(10.0, rel=0.1)
        said, speeds = summary.speed_texts
        assert speeds >= 2 and said == speeds, summary.speed_texts
    # Home is told at arming although the companion turned HOME_POSITION off (511, 242, -1).
    for summary in (rec, sim):
        assert summary.home_at_arming == {"HOME_POSITION", "GPS_GLOBAL_ORIGIN"}
    # The battery: what level GUIDED flight at the companion's 20 m/s draws (recorded 8.3 A
    # of the SITL pack), and the percentage of BATT_CAPACITY falling with the mAh used.
    assert sim.battery_kind == rec.battery_kind == {(0, 0)}
    rec_a, sim_a = (statistics.median(a for a, _, _ in x.battery["guided"]) for x in (rec, sim))
    assert sim_a == pytest.approx(rec_a, rel=RATE_TOLERANCE), (sim_a, rec_a)
    for summary in (rec, sim):
        _, used_mah, left_pct = summary.battery["guided"][-1]
        assert used_mah > 100
        assert left_pct == pytest.approx(100.0 * (1.0 - used_mah / 3300.0), abs=1.0)
    # NAV_CONTROLLER_OUTPUT while circling a GUIDED target and home: the distance to the
    # circle's centre about WP_LOITER_RAD (80 m; the real plane's L1 loiter settles about
    # 14 m outside it, the simulator's on it: recorded median 94 and 96 m, cross-track
    # +9 and +11 m), no altitude error, and the navigation bearing the target's. The
    # circle L1 flies, wp_dist less the cross-track error, is WP_LOITER_RAD grown with
    # altitude as ArduPlane's L1 grows it (EAS2TAS squared): 84.9 m recorded at 684 m AMSL,
    # 85.5 m simulated (the ISA's air; 80 m before the simulator grew it).
    for summary in (rec, sim):
        for phase in ("guided", "rtl"):
            wp_dist, xtrack, _, alt_error, bearing_diff = (
                statistics.median(c) for c in zip(*summary.nav_output[phase], strict=True))
            assert 75 <= wp_dist <= 110 and -3 <= xtrack <= 15, (phase, wp_dist, xtrack)
            assert abs(alt_error) < 2.0 and bearing_diff == 0, (phase, alt_error)
            circle_m = statistics.median(d - x for d, x, *_ in summary.nav_output[phase]
                                         if abs(x) < 30)
            assert circle_m == pytest.approx(85.2, abs=1.0), (phase, circle_m)
    # SYS_STATUS in flight: the same sensors present, enabled and healthy (recorded: an RC
    # receiver and logging too, and terrain present and enabled but unhealthy, with no
    # terrain data; the geofence healthy with no fence).
    for phase in ("guided", "rtl"):
        flags = [x.sensors[phase].most_common(1)[0][0] for x in (rec, sim)]
        assert flags[0] == flags[1], (phase, [tuple(hex(v) for v in f) for f in flags])
    # Flight statistics saved every 31 s, each save told unasked on the link: STAT_RUNTIME
    # the seconds since boot, STAT_FLTTIME those flying (fewer), both INT32, index 65535.
    for summary in (rec, sim):
        runtime, flttime = summary.stats["STAT_RUNTIME"], summary.stats["STAT_FLTTIME"]
        assert len(runtime) >= 8 and {(t, i) for _, _, t, i in runtime + flttime} == {
            (mavlink.MAV_PARAM_TYPE_INT32, 65535)}
        times = [t for t, _, _, _ in runtime]
        assert statistics.median(b - a for a, b in itertools.pairwise(times)) == \
            pytest.approx(31.0, abs=0.6)
        assert all(abs(v - t) <= 1.0 for t, v, _, _ in runtime), runtime[:3]
        assert all(0 < f < r for (_, f, _, _), (_, r, _, _) in zip(flttime, runtime,
                                                                 strict=False))
    # LOCAL_POSITION_NED is GLOBAL_POSITION_INT's position and velocity, north, east and
    # down from the EKF origin (GPS_GLOBAL_ORIGIN) on ArduPilot's spherical flat earth
    # (recorded: 2.5 cm median, 6 cm at the 95th percentile; the WGS-84 radii would put
    # them 1.8 and 5.8 m apart). The simulator sends the two half a period apart, so the
    # interpolation across a turn takes a few tenths of a metre there.
    for summary in (rec, sim):
        assert len(summary.local_position) >= 200
        position_m, velocity_m_s = (statistics.quantiles(c, n=20)[-1]
                                    for c in zip(*summary.local_position, strict=True))
        assert position_m < 0.5 and velocity_m_s < 0.5, (position_m, velocity_m_s)
    # ATTITUDE's rates are body rates: in a banked turn pitchspeed / yawspeed = tan(roll).
    for summary in (rec, sim):
        assert len(summary.turn_rate_ratios) >= 20
        assert statistics.median(summary.turn_rate_ratios) == pytest.approx(1.0, abs=0.1)
    # Boot: GPS fix, then home and GPS time, never before.
    for seen in (recorded, simulated):
        boot = _boot_order(seen)
        assert boot["home"] >= boot["fix"] and boot["first_time"] >= boot["fix"], boot
        assert boot["last_no_time"] < boot["fix"], boot
        assert boot["hud_alt_before_fix_m"] < 1.0, boot  # no AMSL altitude before the fix
        # The GPS found (fix type 0 -> 1, the GPS sensor present) before its fix.
        assert boot["fix_type_0"] < boot["fix_type_1"] < boot["fix_type_3"] == boot["fix"]
        assert boot["fix_type_0"] < boot["gps_present"] <= boot["fix_type_1"] + 1.0, boot
        # AHRS2 streams once the EKF has a position, when home is first told (recorded: the
        # first home 1 s after the fix, the first AHRS2 1 s after that, both on SERIAL0),
        # and so does the local position (recorded: on each link with the first AHRS2).
        # Compared on one link: the observer's fix comes with its 1 Hz GPS_RAW_INT, up to a
        # second late, at a phase that depends on when the observer connected.
        assert boot["companion_home_position"] <= boot["companion_ahrs2"], boot
        assert boot["companion_home_position"] <= boot["companion_local_position_ned"], boot


PX4_HOME = (47.3977399, 8.5455927, 489.379)


@pytest.mark.slow
def test_a_flight_of_the_px4_flavour_matches_the_recorded_px4() -> None:
    recorded = _from_recording(
        trace_path("px4-sih-airplane", "companion-global-int-frames.mcap"), "companion")
    lat, lon, alt = PX4_HOME
    simulated = _fly_sim(FLAVOUR_PX4, recorded, ("--home", f"{lat},{lon},{alt}"),
                         observer=False)
    rec, sim = (summarise(x, FLAVOUR_PX4, alt) for x in (recorded, simulated))
    hold, takeoff, rtl = PX4_HOLD, PX4_TAKEOFF, PX4_RTL
    # The recording starts with PX4 booted: Hold, STANDBY; armed: ACTIVE at once.
    assert rec.states == [(hold, 29, 3), (hold, 157, 4), (takeoff, 157, 4), (hold, 157, 4),
                          (rtl, 157, 4)]
    assert sim.states[sim.states.index((hold, 29, 3)):] == rec.states
    assert dict(sim.acks) == dict(rec.acks)  # MISSION_CURRENT / FENCE_STATUS intervals FAILED
    for phase in ("guided", "rtl"):
        _compare_rates(rec, sim, "companion", phase, PX4_NOT_SIMULATED, set(),
                       PX4_RATE_DIFFERENT)
    for summary in (rec, sim):
        assert summary.timesync_period_s == pytest.approx(0.1, rel=0.1)
        assert summary.reached[0] == 0  # no MISSION_ITEM_REACHED outside a mission
        assert summary.speed_texts[0] == 0 and summary.speed_texts[1] >= 2  # nothing said
        echoed, checked = summary.echoes
        assert checked >= 10 and echoed >= 0.9 * checked, summary.echoes
    # No mission on the vehicle: total UINT16_MAX and state NO_MISSION; the mode "in
    # mission" through the takeoff, "suspended" otherwise.
    assert rec.mission_current == {(0, 65535, 1, 1), (0, 65535, 1, 2)}, rec.mission_current
    assert sim.mission_current == rec.mission_current
    # BATTERY_STATUS as PX4 fills it: battery function ALL, type LIPO.
    assert sim.battery_kind == rec.battery_kind == {(1, 1)}
    # LOCAL_POSITION_NED is GLOBAL_POSITION_INT's position and velocity on PX4's azimuthal
    # equidistant projection about its origin (recorded: 4 mm median over 700 m, against
    # 0.27 m on ArduPilot's flat earth), which MAVSDK's position_velocity_ned reads.
    for seen in (recorded, simulated):
        pairs = _local_against_global(seen, FLAVOUR_PX4)
        assert len(pairs) >= 100
        position_m, velocity_m_s = (statistics.quantiles(c, n=20)[-1]
                                    for c in zip(*pairs, strict=True))
        assert position_m < 0.5 and velocity_m_s < 0.5, (position_m, velocity_m_s)
