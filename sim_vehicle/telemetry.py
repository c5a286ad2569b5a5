"""Telemetry of the simulated vehicles: which stream message is due when, and its bytes.

Rates are in simulated time and per link (ArduPilot keeps them per MAVLink channel): a link
starts from its vehicle's MAV1_* parameters (ArduPilot's stream groups, SR0_* before 4.7);
REQUEST_DATA_STREAM changes a group and SET_MESSAGE_INTERVAL one message on that link only.
All due messages of one tick are computed from one batched snapshot of
the autopilot state and packed with the struct layout pymavlink publishes, so the per-message
cost is a struct pack and a CRC.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import (
    ARDUPLANE_INITIALISING,
    FLAVOUR_ARDUPILOT,
    FLAVOUR_PX4,
    INITIALISING_BASE_MODE,
    Mode,
    base_mode,
    custom_mode,
)
from swarm_shared.geo import ardupilot_north_east_m, px4_north_east_m

from . import battery
from .autopilot import NAV_PARKED, Autopilot
from .autopilot.boot import EKF_USING_GPS
from .dynamics import G_M_S2, course_rad_of
from .missions import FRAME_GLOBAL, FRAME_GLOBAL_INT
from .wire import Framer

MAV_TYPE_FIXED_WING = 1
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_STATE_BOOT = 1
MAV_STATE_CALIBRATING = 2
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
# POSITION_TARGET_GLOBAL_INT.type_mask as ArduPlane sends it (only lat, lon, alt are used).
ARDUPLANE_TARGET_TYPE_MASK = 0xFDF8
# GPS_RAW_INT with a fix: (fix_type, satellites_visible, eph, epv, h_acc mm, v_acc mm,
# vel_acc mm/s, hdg_acc degE5), as each recorded autopilot sent them all flight: ArduPlane
# SITL's simulated u-blox reports an RTK fixed solution (6), PX4 SIH a 3-D fix.
GPS_QUALITY = {FLAVOUR_ARDUPILOT: (6, 10, 121, 200, 300, 300, 0, 0),
               FLAVOUR_PX4: (3, 10, 70, 110, 900, 1780, 400, 0)}

# MAV_SYS_STATUS_SENSOR bits of a GPS + airspeed fixed-wing with a healthy AHRS.
_SENSORS = (0x01 | 0x02 | 0x04 | 0x08 | 0x10 | 0x20 | 0x400 | 0x800 | 0x1000 | 0x2000
            | 0x4000 | 0x8000 | 0x200000 | 0x2000000)
SENSOR_GPS = 0x20
SENSOR_BATTERY = 0x2000000
SENSOR_GEOFENCE = 0x100000  # MAV_SYS_STATUS_GEOFENCE
SENSOR_PREARM_CHECK = 0x10000000
# What the recorded ArduPlane SITL also marks: an RC receiver and logging, present, enabled
# and healthy; terrain (TERRAIN_ENABLE 1) present and enabled, unhealthy (no terrain data).
SENSOR_RC_RECEIVER = 0x10000
SENSOR_TERRAIN = 0x400000
SENSOR_LOGGING = 0x1000000
_ARDUPILOT_ALSO = SENSOR_RC_RECEIVER | SENSOR_LOGGING

# AUTOPILOT_VERSION.capabilities: MISSION_FLOAT | PARAM_FLOAT | MISSION_INT | COMMAND_INT |
# MAVLINK2, plus how integer parameters sit in PARAM_VALUE's float: ArduPilot casts them
# (PARAM_ENCODE_C_CAST), PX4 copies their bytes (PARAM_ENCODE_BYTEWISE; PX4 sets PARAM_FLOAT
# too). MISSION_FENCE: fences over the mission protocol (no MISSION_RALLY: rally points are
# not simulated). No FTP bit: FTP requests are refused at once.
_MISSION_FENCE = 16384
CAPABILITIES = {"ardupilot": 1 | 2 | 4 | 8 | 8192 | 131072 | _MISSION_FENCE,
                "px4": 1 | 2 | 4 | 8 | 8192 | 16 | _MISSION_FENCE}
_VERSIONS = {"ardupilot": (4, 7, 0), "px4": (1, 15, 0)}  # ArduPlane 4.7 as recorded


@dataclass(frozen=True)
class Stream:
    name: str
    msg_class: type
    group: str | None  # MAV1_* parameter giving the rate, or None for a fixed rate
    fixed_hz: float = 0.0
    px4_hz: float | None = None  # PX4 flavour: this fixed default rate instead (0 = never)
    configurable: bool = True  # SET_MESSAGE_INTERVAL may change its rate
    requestable: bool = True  # REQUEST_MESSAGE may ask for one


STREAMS: tuple[Stream, ...] = (
    # 1 Hz whatever a client asks: link-loss detection on both sides counts on it.
    Stream("HEARTBEAT", mavlink.MAVLink_heartbeat_message, None, 1.0, configurable=False),
    Stream("SYS_STATUS", mavlink.MAVLink_sys_status_message, "MAV1_EXT_STAT"),
    Stream("GPS_RAW_INT", mavlink.MAVLink_gps_raw_int_message, "MAV1_EXT_STAT"),
    Stream("MISSION_CURRENT", mavlink.MAVLink_mission_current_message, "MAV1_EXT_STAT"),
    # PX4 has no FENCE_STATUS stream (none in the recordings).
    Stream("FENCE_STATUS", mavlink.MAVLink_fence_status_message, "MAV1_EXT_STAT", px4_hz=0.0),
    # ArduPlane: its navigation target, in the extended status group, in every mode but
    # MANUAL; PX4: its position setpoint at 10 Hz while armed and off the ground.
    Stream("POSITION_TARGET_GLOBAL_INT", mavlink.MAVLink_position_target_global_int_message,
           "MAV1_EXT_STAT", px4_hz=10.0),
    Stream("GLOBAL_POSITION_INT", mavlink.MAVLink_global_position_int_message, "MAV1_POSITION"),
    Stream("ATTITUDE", mavlink.MAVLink_attitude_message, "MAV1_EXTRA1"),
    Stream("VFR_HUD", mavlink.MAVLink_vfr_hud_message, "MAV1_EXTRA2"),
    Stream("SYSTEM_TIME", mavlink.MAVLink_system_time_message, "MAV1_EXTRA3"),
    Stream("EXTENDED_SYS_STATE", mavlink.MAVLink_extended_sys_state_message, "MAV1_EXTRA3"),
    # PX4 streams HOME_POSITION at 0.5 Hz on every link.
    Stream("HOME_POSITION", mavlink.MAVLink_home_position_message, "MAV1_EXTRA3", px4_hz=0.5),
    # ArduPlane streams that the simulator can fill truthfully, in ArduPlane's groups
    # (STREAM_EXTRA1_msgs: ATTITUDE, SIMSTATE, AHRS2, ...; STREAM_EXTRA3_msgs: ... WIND ...);
    # PX4 has neither.
    Stream("AHRS2", mavlink.MAVLink_ahrs2_message, "MAV1_EXTRA1", px4_hz=0.0),
    Stream("WIND", mavlink.MAVLink_wind_message, "MAV1_EXTRA3", px4_hz=0.0),
    # TIMESYNC requests (tc1 = 0) on every link: ArduPilot every 10 s, PX4 at 10 Hz (both
    # as recorded); not a stream either of them lets a client configure.
    Stream("TIMESYNC", mavlink.MAVLink_timesync_message, None, 0.1, px4_hz=10.0,
           configurable=False, requestable=False),
    # The battery (autopilot/battery.py): ArduPlane in its EXTRA3 group, PX4 at 0.5 Hz (both
    # as recorded). Last, so that adding it moved no other stream's phase.
    Stream("BATTERY_STATUS", mavlink.MAVLink_battery_status_message, "MAV1_EXTRA3",
           px4_hz=0.5),
    # ArduPlane's navigation controller, in its extended status group, in every mode but
    # MANUAL (the recorded PX4 sent none).
    Stream("NAV_CONTROLLER_OUTPUT", mavlink.MAVLink_nav_controller_output_message,
           "MAV1_EXT_STAT", px4_hz=0.0),
    # The local position from the EKF origin: ArduPlane in its POSITION group with
    # GLOBAL_POSITION_INT (STREAM_POSITION_msgs); PX4 at 1 Hz, its rate on a normal (ground
    # station) link, as the PX4 flavour's other streams are (30 Hz on its onboard link,
    # recorded).
    Stream("LOCAL_POSITION_NED", mavlink.MAVLink_local_position_ned_message, "MAV1_POSITION",
           px4_hz=1.0),
    # ArduPlane's EKF health, in its EXTRA3 group (STREAM_EXTRA3_msgs), as ground stations and
    # DroneKit-style clients read it (their "EKF ok" wants a horizontal position); PX4 sends
    # none (none in the recordings).
    Stream("EKF_STATUS_REPORT", mavlink.MAVLink_ekf_status_report_message, "MAV1_EXTRA3",
           px4_hz=0.0),
)
STREAM_INDEX = {s.msg_class.id: k for k, s in enumerate(STREAMS)}
# The MAV1_* stream groups, in the order of their first stream.
STREAM_GROUPS = tuple(dict.fromkeys(s.group for s in STREAMS if s.group is not None))

# REQUEST_DATA_STREAM stream ids -> the MAV1_* groups they set (MAV_DATA_STREAM numbering).
DATA_STREAM_GROUPS = {0: ("MAV1_EXT_STAT", "MAV1_POSITION", "MAV1_EXTRA1", "MAV1_EXTRA2",
                          "MAV1_EXTRA3"),
                      2: ("MAV1_EXT_STAT",), 6: ("MAV1_POSITION",), 10: ("MAV1_EXTRA1",),
                      11: ("MAV1_EXTRA2",), 12: ("MAV1_EXTRA3",)}

# The field order the packers below use; checked against pymavlink at import so a change in
# the message definitions fails loudly instead of sending garbage.
_WIRE_ORDER = {
    "HEARTBEAT": ["custom_mode", "type", "autopilot", "base_mode", "system_status",
                  "mavlink_version"],
    "SYS_STATUS": ["onboard_control_sensors_present", "onboard_control_sensors_enabled",
                   "onboard_control_sensors_health", "load", "voltage_battery",
                   "current_battery", "drop_rate_comm", "errors_comm", "errors_count1",
                   "errors_count2", "errors_count3", "errors_count4", "battery_remaining",
                   "onboard_control_sensors_present_extended",
                   "onboard_control_sensors_enabled_extended",
                   "onboard_control_sensors_health_extended"],
    "GPS_RAW_INT": ["time_usec", "lat", "lon", "alt", "eph", "epv", "vel", "cog", "fix_type",
                    "satellites_visible", "alt_ellipsoid", "h_acc", "v_acc", "vel_acc",
                    "hdg_acc", "yaw"],
    "MISSION_CURRENT": ["seq", "total", "mission_state", "mission_mode"],
    "FENCE_STATUS": ["breach_time", "breach_count", "breach_status", "breach_type",
                     "breach_mitigation"],
    "GLOBAL_POSITION_INT": ["time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy",
                            "vz", "hdg"],
    "ATTITUDE": ["time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed",
                 "yawspeed"],
    "VFR_HUD": ["airspeed", "groundspeed", "alt", "climb", "heading", "throttle"],
    "SYSTEM_TIME": ["time_unix_usec", "time_boot_ms"],
    "EXTENDED_SYS_STATE": ["vtol_state", "landed_state"],
    "HOME_POSITION": ["latitude", "longitude", "altitude", "x", "y", "z", "q", "approach_x",
                      "approach_y", "approach_z", "time_usec"],
    "AHRS2": ["roll", "pitch", "yaw", "altitude", "lat", "lng"],
    "WIND": ["direction", "speed", "speed_z"],
    "POSITION_TARGET_GLOBAL_INT": ["time_boot_ms", "lat_int", "lon_int", "alt", "vx", "vy",
                                   "vz", "afx", "afy", "afz", "yaw", "yaw_rate", "type_mask",
                                   "coordinate_frame"],
    "TIMESYNC": ["tc1", "ts1"],
    "NAV_CONTROLLER_OUTPUT": ["nav_roll", "nav_pitch", "alt_error", "aspd_error",
                              "xtrack_error", "nav_bearing", "target_bearing", "wp_dist"],
    "LOCAL_POSITION_NED": ["time_boot_ms", "x", "y", "z", "vx", "vy", "vz"],
    "EKF_STATUS_REPORT": ["velocity_variance", "pos_horiz_variance", "pos_vert_variance",
                          "compass_variance", "terrain_alt_variance", "flags",
                          "airspeed_variance"],
    "BATTERY_STATUS": ["current_consumed", "energy_consumed", "temperature", "voltages",
                       "current_battery", "id", "battery_function", "type",
                       "battery_remaining", "time_remaining", "charge_state", "voltages_ext",
                       "mode", "fault_bitmask"],
}
for _s in STREAMS:
    if _s.msg_class.ordered_fieldnames[:len(_WIRE_ORDER[_s.name])] != _WIRE_ORDER[_s.name]:
        raise ImportError(f"pymavlink's {_s.name} layout changed; update sim_vehicle.telemetry")


_ROW = {s.name: k for k, s in enumerate(STREAMS)}
# EKF_STATUS_REPORT's variances (velocity, horizontal and vertical position, compass,
# terrain height, airspeed) once the EKF uses the GPS: the recorded ArduPlane's medians in
# flight (2026-12-15 SITL recording, after 60 s of boot).
EKF_VARIANCES = (0.0136, 0.0523, 0.0067, 0.0101, 0.0, 0.104)


_I32 = (-(2**31), 2**31 - 1)
# What packing a message can raise on a value that does not fit (a safety net: the snapshot
# keeps every field in range).
PACK_ERRORS = (struct.error, OverflowError, ValueError, TypeError)
_F32_MAX = 3.4e38


def _clipped_ints(fields: list[tuple[np.ndarray, tuple[int, int]]], n: int) -> list[list[int]]:
    """Each field rounded to an integer in its [lo, hi] (NaN as 0), so every integer fits
    its wire type; one batched pass over all fields."""
    values = np.empty((len(fields), n))
    for k, (v, _) in enumerate(fields):
        values[k] = v
    lo = np.array([[r[0]] for _, r in fields], dtype=np.float64)
    hi = np.array([[r[1]] for _, r in fields], dtype=np.float64)
    a = np.minimum(np.maximum(np.rint(values), lo), hi)  # NaN stays NaN ...
    return np.where(a == a, a, 0.0).astype(np.int64).tolist()  # ... and becomes 0


def _clipped_reals(fields: list[np.ndarray], n: int) -> list[list[float]]:
    """Each field within float32's range (NaN stays NaN: float32 carries it)."""
    values = np.empty((len(fields), n))
    for k, v in enumerate(fields):
        values[k] = v
    return np.minimum(np.maximum(values, -_F32_MAX), _F32_MAX).tolist()


class StreamSchedule:
    """Next due time of every stream message on every link, in simulated seconds.

    Each link (a TCP client, a UDP endpoint) is a MAVLink channel with its own schedule, as
    ArduPilot keeps stream rates per channel: REQUEST_DATA_STREAM and SET_MESSAGE_INTERVAL
    on one link leave every other link alone. A link starts from its vehicle's MAV1_*
    parameters and follows later changes of them for the groups it has not set itself.
    Rows are slots: `open(link, vehicle)` takes one, `close(link)` frees it for reuse.
    """

    def __init__(self, autopilot: Autopilot, capacity: int = 8) -> None:
        self.ap = autopilot
        self.links: list[object | None] = []
        self.slot_of: dict[object, int] = {}
        self._free: list[int] = []
        s, g = len(STREAMS), len(STREAM_GROUPS)
        cap = max(capacity, 1)
        self.vehicle = np.zeros(cap, dtype=np.int64)
        self.group_hz = np.full((g, cap), np.nan)  # REQUEST_DATA_STREAM; NaN = the parameter
        self.override_s = np.full((s, cap), np.nan)  # SET_MESSAGE_INTERVAL; inf = off
        self.interval_s = np.full((s, cap), np.inf)
        self.next_due_s = np.full((s, cap), np.inf)
        self._fresh = np.zeros(cap, dtype=bool)  # opened since the last refresh
        self._seen_version = -1
        self._dirty = True
        self.shared = False  # some vehicle has several open links
        # Rates a link set, kept per channel (a vehicle's serial port) when it closes, for
        # the next link on that channel: ArduPilot keeps them per serial port.
        self.channel_of: dict[object, object] = {}
        self._kept: dict[object, tuple[np.ndarray, np.ndarray]] = {}

    # --- slots ------------------------------------------------------------------------------

    @property
    def size(self) -> int:
        return len(self.links)

    def _grow(self) -> None:
        cap = self.vehicle.shape[0] * 2

        def wider(a: np.ndarray, fill: float) -> np.ndarray:
            out = np.full((*a.shape[:-1], cap), fill, dtype=a.dtype)
            out[..., :a.shape[-1]] = a
            return out

        self.vehicle = wider(self.vehicle, 0)
        self.group_hz = wider(self.group_hz, np.nan)
        self.override_s = wider(self.override_s, np.nan)
        self.interval_s = wider(self.interval_s, np.inf)
        self.next_due_s = wider(self.next_due_s, np.inf)
        self._fresh = wider(self._fresh, False)

    def open(self, link: object, vehicle: int, channel: object = None) -> int:
        """A schedule for a new link of `vehicle`: from what the last link on `channel` set
        (a reconnect to the same port), else from the defaults."""
        slot = self.slot_of.get(link)
        if slot is not None:
            return slot
        if self._free:
            slot = self._free.pop()
            self.links[slot] = link
        else:
            slot = len(self.links)
            if slot >= self.vehicle.shape[0]:
                self._grow()
            self.links.append(link)
        self.slot_of[link] = slot
        self.vehicle[slot] = vehicle
        self.group_hz[:, slot] = np.nan
        self.override_s[:, slot] = np.nan
        if channel is not None:
            self.channel_of[link] = channel
            kept = self._kept.get(channel)
            if kept is not None:
                self.group_hz[:, slot], self.override_s[:, slot] = kept
        self.interval_s[:, slot] = np.inf
        self.next_due_s[:, slot] = np.inf
        self._fresh[slot] = True
        self._dirty = True
        self._count_links()
        return slot

    def _count_links(self) -> None:
        open_slots = [j for j, link in enumerate(self.links) if link is not None]
        counts = np.bincount(self.vehicle[open_slots], minlength=1) if open_slots else [0]
        self.shared = bool(np.max(counts) > 1)

    def close(self, link: object) -> None:
        slot = self.slot_of.pop(link, None)
        if slot is None:
            return
        channel = self.channel_of.pop(link, None)
        if channel is not None:
            self._kept[channel] = (self.group_hz[:, slot].copy(), self.override_s[:, slot].copy())
        self.links[slot] = None
        self.interval_s[:, slot] = np.inf
        self.next_due_s[:, slot] = np.inf
        self._fresh[slot] = False
        self._free.append(slot)
        self._count_links()

    def reset_vehicle(self, vehicle: int) -> None:
        """A reboot of `vehicle`: what it held in memory only is gone from its open links and
        from the rates its serial ports kept. SET_MESSAGE_INTERVAL always is; a
        REQUEST_DATA_STREAM rate survives on ArduPilot, which saves it to the channel's
        stream parameter (GCS_MAVLINK_Plane::persist_streamrates), not on PX4."""
        keep_groups = self.ap.flavour != FLAVOUR_PX4
        for channel, (group_hz, override_s) in list(self._kept.items()):
            if isinstance(channel, tuple) and channel[0] == vehicle:
                override_s[:] = np.nan
                if not keep_groups:
                    group_hz[:] = np.nan
        for slot, link in enumerate(self.links):
            if link is not None and self.vehicle[slot] == vehicle:
                self.override_s[:, slot] = np.nan
                if not keep_groups:
                    self.group_hz[:, slot] = np.nan
                self._fresh[slot] = True
        self._dirty = True

    # --- rates ------------------------------------------------------------------------------

    def _intervals(self) -> np.ndarray:
        n = self.size
        params = self.ap.params
        px4 = self.ap.flavour == FLAVOUR_PX4
        vehicle = self.vehicle[:n]
        rates = np.empty((len(STREAM_GROUPS), n))
        for g, group in enumerate(STREAM_GROUPS):
            rates[g] = np.where(np.isnan(self.group_hz[g, :n]),
                                params.array(group)[vehicle], self.group_hz[g, :n])
        out = np.empty((len(STREAMS), n))
        for k, stream in enumerate(STREAMS):
            if px4 and stream.px4_hz is not None:
                out[k] = 1.0 / stream.px4_hz if stream.px4_hz > 0 else np.inf
            elif stream.group is None:
                out[k] = 1.0 / stream.fixed_hz
            else:
                rate = rates[STREAM_GROUPS.index(stream.group)]
                with np.errstate(divide="ignore"):
                    out[k] = np.where(rate > 0, 1.0 / np.maximum(rate, 1e-12), np.inf)
        out = np.where(np.isnan(self.override_s[:, :n]), out, self.override_s[:, :n])
        closed = np.array([link is None for link in self.links], dtype=bool)
        out[:, closed] = np.inf
        return out

    def _refresh(self, t_s: float) -> None:
        if not self._dirty and self._seen_version == self.ap.params.version:
            return
        n = self.size
        new = self._intervals()
        old = self.interval_s[:, :n]
        fresh = self._fresh[:n]
        finite = np.isfinite(new)
        # Spread the links over the period so one tick does not carry every link's burst.
        phase = np.mod(np.arange(n) * 0.6180339887, 1.0)
        start = t_s + phase[None, :] * np.where(finite, new, 0.0)
        changed = new != old
        # A new link starts at its phase; a changed rate is due now.
        due_next = np.where(finite, np.where(fresh[None, :], start, t_s), np.inf)
        self.next_due_s[:, :n] = np.where(changed | fresh[None, :], due_next,
                                          self.next_due_s[:, :n])
        self.interval_s[:, :n] = new
        self._fresh[:n] = False
        self._seen_version = self.ap.params.version
        self._dirty = False

    def set_group_rate(self, link: object, vehicle: int, group: str, rate_hz: float) -> None:
        """REQUEST_DATA_STREAM on one link: that group's rate there; as in ArduPilot, it also
        replaces earlier SET_MESSAGE_INTERVALs of the group's messages on that link."""
        slot = self.open(link, vehicle)
        self.group_hz[STREAM_GROUPS.index(group), slot] = rate_hz
        for k, stream in enumerate(STREAMS):
            if stream.group == group:
                self.override_s[k, slot] = np.nan
        self._dirty = True

    def set_interval(self, link: object, vehicle: int, msg_id: int,
                     interval_s: float | None) -> bool:
        """SET_MESSAGE_INTERVAL on one link: seconds, None = back to the default, inf = off."""
        k = STREAM_INDEX.get(msg_id)
        if k is None or not STREAMS[k].configurable:
            return False
        slot = self.open(link, vehicle)
        self.override_s[k, slot] = np.nan if interval_s is None else interval_s
        self._dirty = True
        return True

    def interval_of(self, link: object, vehicle: int, msg_id: int, t_s: float) -> float | None:
        k = STREAM_INDEX.get(msg_id)
        if k is None:
            return None
        slot = self.open(link, vehicle)
        self._refresh(t_s)
        return float(self.interval_s[k, slot])

    def due(self, t_s: float) -> np.ndarray:
        """(streams, slots) mask of messages due at t_s; moves their next due times on.
        Column j is link `links[j]` of vehicle `vehicle[j]`."""
        self._refresh(t_s)
        n = self.size
        next_due = self.next_due_s[:, :n]
        mask = next_due <= t_s + 1e-9
        if mask.any():
            interval = self.interval_s[:, :n]
            following = next_due + interval
            # After a stall, continue from now instead of sending a burst of stale messages.
            following = np.where(following <= t_s, t_s + interval, following)
            self.next_due_s[:, :n] = np.where(mask, following, next_due)
        return mask


class TelemetryEncoder:
    """Packs stream and status messages of every vehicle from the autopilot state."""

    def __init__(self, autopilot: Autopilot, framers: list[Framer], flavour: str,
                 epoch_unix_s: float) -> None:
        self.ap = autopilot
        self.framers = framers
        self.flavour = flavour
        self.epoch_unix_us = int(epoch_unix_s * 1e6)
        self.autopilot_type = MAV_AUTOPILOT_PX4 if flavour == FLAVOUR_PX4 else \
            MAV_AUTOPILOT_ARDUPILOTMEGA
        self._snap: dict[str, list] | None = None
        self._fence_on: list[bool] = []
        self._skip: dict[int, list[bool]] = {}
        self._flying: list[bool] = []
        self._battery_critical: list[bool] = []
        self.faults: list[tuple[int, str, str]] = []
        self._snap_t = math.nan
        self._packers = {
            "HEARTBEAT": self._heartbeat, "SYS_STATUS": self._sys_status,
            "GPS_RAW_INT": self._gps_raw_int, "MISSION_CURRENT": self._mission_current,
            "FENCE_STATUS": self._fence_status,
            "GLOBAL_POSITION_INT": self._global_position_int, "ATTITUDE": self._attitude,
            "VFR_HUD": self._vfr_hud, "SYSTEM_TIME": self._system_time,
            "EXTENDED_SYS_STATE": self._extended_sys_state,
            "HOME_POSITION": self._home_position,
            "AHRS2": self._ahrs2, "WIND": self._wind,
            "POSITION_TARGET_GLOBAL_INT": self._position_target, "TIMESYNC": self._timesync,
            "BATTERY_STATUS": self._battery_status,
            "NAV_CONTROLLER_OUTPUT": self._nav_controller_output,
            "LOCAL_POSITION_NED": self._local_position_ned,
            "EKF_STATUS_REPORT": self._ekf_status_report,
        }
        self._stream_packers = [self._packers[s.name] for s in STREAMS]

    # --- the batched snapshot ---------------------------------------------------------------

    def invalidate(self) -> None:
        """The state changed between steps in a way the next message must see (a vehicle
        rebooted, or booted): the snapshot is taken again."""
        self._snap_t = math.nan

    def snapshot(self) -> dict[str, list]:
        """Per-vehicle wire values of the current state, computed once per simulated time."""
        ap = self.ap
        if self._snap is not None and self._snap_t == ap.t_s:
            return self._snap
        with np.errstate(all="ignore"):  # a non-finite value becomes a clipped field
            return self._take_snapshot()

    def _take_snapshot(self) -> dict[str, list]:
        ap = self.ap
        st, prev, af = ap.state, ap.prev_state, ap.airframe
        lat, lon = ap.geo.to_lat_lon_deg(st.pos_enu_m)
        alt_amsl = ap.home_alt_amsl_m + st.alt_m
        vel = st.ground_velocity_m_s(af)
        parked = ap.nav == NAV_PARKED
        vel = np.where(parked[:, None], 0.0, vel)
        ground_speed = np.hypot(vel[:, 0], vel[:, 1])
        course = course_rad_of(vel)
        heading = np.mod(st.heading_rad, 2 * math.pi)
        airspeed = st.airspeed_m_s
        moving = airspeed > 1.0
        pitch = np.where(moving, np.arctan2(st.climb_m_s, np.maximum(airspeed, 1.0)), 0.0)
        roll_rate = ((st.bank_rad - prev.bank_rad) / ap.last_dt_s if ap.last_dt_s > 0
                     else np.zeros(ap.n))
        yaw_rate = np.where(moving, G_M_S2 * np.tan(st.bank_rad) / np.maximum(airspeed, 1.0),
                            0.0)
        # ATTITUDE carries body rates, as the recorded ArduPlane's: a coordinated turn at
        # heading rate psi' shows as pitch rate psi' sin(roll) and yaw rate psi' cos(roll)
        # (both times cos(pitch)), roll rate less psi' sin(pitch).
        cos_pitch = np.cos(pitch)
        body_p = roll_rate - yaw_rate * np.sin(pitch)
        body_q = yaw_rate * np.sin(st.bank_rad) * cos_pitch
        body_r = yaw_rate * np.cos(st.bank_rad) * cos_pitch
        throttle = np.where(ap.armed & ~parked, np.clip(
            45.0 + 8.0 * st.climb_m_s + 5.0 * (ap.airspeed_target_m_s() - airspeed), 0, 100), 0)
        hlat, hlon = ap.geo.to_lat_lon_deg(ap.home_enu_m)
        # Before its GPS fix ArduPlane reports position 0, 0 (no EKF origin yet).
        gps_fixed = ap.gps_fixed
        fixed = gps_fixed.astype(np.float64)
        target_enu, target_alt = ap.position_targets()
        tlat, tlon = ap.geo.to_lat_lon_deg(target_enu)
        wp_dist, wp_bearing, xtrack, alt_error = ap.nav_controller_errors(
            (target_enu, target_alt))
        # North, east, down from the EKF origin (none before the fix: not sent then), from
        # the latitude and longitude sent, as ArduPilot's flat earth or PX4's projection has
        # them.
        # A vehicle with no origin yet (0, 0, or its last boot's) gets numbers never sent.
        north_east_m = px4_north_east_m if self.flavour == FLAVOUR_PX4 \
            else ardupilot_north_east_m
        north, east = north_east_m(lat, lon, *ap.ekf_origin_lat_lon_deg)
        local_ned = np.stack([north, east, ap.ekf_origin_alt_amsl_m - alt_amsl])
        # Every field within its wire type, whatever the state holds (an absurd home
        # altitude must cost a wrong number, never the process): all integer fields are
        # clipped in one (fields, N) array, all float fields in another.
        i32, i16, u16 = _I32, (-32767, 32767), (0, 65534)
        ints = {
            "lat": (lat * fixed * 1e7, i32), "lon": (lon * fixed * 1e7, i32),
            "alt_mm": (alt_amsl * fixed * 1000, i32), "rel_mm": (st.alt_m * fixed * 1000, i32),
            "vn_cm": (vel[:, 1] * 100, i16), "ve_cm": (vel[:, 0] * 100, i16),
            "vd_cm": (-st.climb_m_s * 100, i16), "gs_cm": (ground_speed * 100, u16),
            "cog_cdeg": (np.mod(np.degrees(course) * 100, 36000), (0, 35999)),
            "hdg_cdeg": (np.mod(np.degrees(heading) * 100, 36000), (0, 35999)),
            "hdg_deg": (np.mod(np.degrees(heading), 360), (0, 359)),
            "throttle": (throttle, (0, 100)),
            "home_lat": (hlat * 1e7, i32), "home_lon": (hlon * 1e7, i32),
            "home_alt_mm": (ap.home_alt_amsl_m * 1000, i32),
            "target_lat": (tlat * 1e7, i32), "target_lon": (tlon * 1e7, i32),
            **self._battery_ints(),
            "wp_dist": (wp_dist, (0, 65535)), "wp_bearing": (wp_bearing, (-180, 180)),
        }
        reals = {
            # VFR_HUD and AHRS2 altitude: 0 before the fix too (recorded: -0.23 m, then AMSL).
            "alt_m": alt_amsl * fixed, "gs": ground_speed, "roll": st.bank_rad, "pitch": pitch,
            "yaw": np.arctan2(np.sin(heading), np.cos(heading)), "body_p": body_p,
            "body_q": body_q, "body_r": body_r, "airspeed": airspeed, "climb": st.climb_m_s,
            "target_alt_m": ap.home_alt_amsl_m + target_alt,
            "nav_roll_deg": np.degrees(ap.bank_command_rad), "nav_pitch_deg": np.degrees(pitch),
            "alt_error_m": alt_error, "xtrack_m": xtrack,
            # ArduPlane sends its airspeed error (m/s) times 100.
            "aspd_error": 100.0 * (ap.airspeed_target_m_s() - airspeed),
            "local_n": local_ned[0], "local_e": local_ned[1], "local_d": local_ned[2],
            "vn": vel[:, 1], "ve": vel[:, 0], "vd": -st.climb_m_s,
        }
        snap = dict(zip(ints, _clipped_ints(list(ints.values()), ap.n), strict=True))
        snap.update(zip(reals, _clipped_reals(list(reals.values()), ap.n), strict=True))
        snap["prearm"] = ap.prearm_ok().tolist()
        # The boot phases, per vehicle, once per step: messages read them per vehicle.
        snap["initialising"] = ap.initialising.tolist()
        snap["gps_fixed"] = gps_fixed.tolist()
        snap["gps_detected"] = ap.gps_detected.tolist()
        self._snap = snap
        self._fence_on = ap.fence_enabled().tolist()
        self._flying = ap.flying().tolist()
        self._battery_critical = ap.battery_failsafe_holds().tolist()
        self._skip = self._unavailable()
        self._snap_t = ap.t_s
        return self._snap

    def _battery_ints(self) -> dict[str, tuple[np.ndarray, tuple[int, int]]]:
        """The battery's integer fields for the snapshot: voltage mV, current cA, mAh, hJ
        cut as ArduPilot's casts cut them (float noise rounded away first); the percentage
        left (ArduPilot: of BATT_CAPACITY, rounded down; PX4: of the pack itself, full when
        unlimited, rounded in BATTERY_STATUS and up in SYS_STATUS, as the recording shows 50
        beside 51) and PX4's charge state by the fraction left."""
        ap = self.ap

        def cut(values: np.ndarray) -> np.ndarray:
            return np.floor(np.round(values, 6))

        out = {"batt_mv": (cut(ap.batt_voltage_v * 1000.0), (0, 65534)),
               "batt_ca": (cut(ap.batt_current_a * 100.0), (0, 32767)),
               "batt_mah": (cut(ap.monitor_consumed_mah), (0, 2**31 - 1)),
               "batt_hj": (cut(ap.monitor_energy_wh * 36.0), (0, 2**31 - 1))}
        if self.flavour != FLAVOUR_PX4:
            pct = ap.battery_remaining_pcts().astype(np.float64)
            return {**out, "batt_pct": (pct, (-1, 100)), "batt_pct_sys": (pct, (-1, 100)),
                    "batt_state": (1.0 + ap.batt_failsafe, (1, 3))}
        left = battery.state_of_charge(ap.batt_consumed_mah, ap.params.array("SIM_BATT_CAP_AH"))
        # MAV_BATTERY_CHARGE_STATE_OK (1), LOW, CRITICAL, EMERGENCY: PX4's live warning.
        state = 1.0 + ap.px4_battery_levels(left)
        return {**out, "batt_pct": (np.round(100.0 * left), (0, 100)),
                "batt_pct_sys": (np.ceil(100.0 * left), (0, 100)),
                "batt_state": (state, (1, 4))}

    # --- stream output ----------------------------------------------------------------------

    def encode_due(self, due: np.ndarray, wanted: np.ndarray) -> dict[int, bytes]:
        """Concatenated frames of the due messages of every vehicle in `wanted`."""
        mask = due & wanted[None, :]
        if not mask.any():
            return {}
        out: dict[int, list[bytes]] = {}
        self.snapshot()
        skip = self._skip
        for k, i in zip(*np.nonzero(mask), strict=True):
            if k in skip and skip[k][i]:
                continue
            try:
                frame = self._stream_packers[k](int(i))
            except PACK_ERRORS as exc:
                self._fault(int(i), int(k), exc)
                continue
            out.setdefault(int(i), []).append(frame)
        return {i: b"".join(frames) for i, frames in out.items()}

    def encode_links(self, due: np.ndarray, vehicle: np.ndarray,
                     shared: bool = True) -> dict[int, bytes]:
        """Concatenated frames of the due messages of every link: `due` is a (streams,
        slots) mask, `vehicle[j]` the vehicle of slot j. With `shared` (some vehicle has
        several links) a message due on several links of one vehicle in the same tick is
        packed once."""
        if not due.any():
            return {}
        ks, js = np.nonzero(due)
        vs = vehicle[js]
        self.snapshot()
        skip = self._skip
        packers = self._stream_packers
        packed: dict[tuple[int, int], bytes] = {}
        out: dict[int, list[bytes]] = {}
        for k, j, i in zip(ks.tolist(), js.tolist(), vs.tolist(), strict=True):
            if k in skip and skip[k][i]:
                continue
            try:
                if shared:
                    frame = packed.get((k, i))
                    if frame is None:
                        frame = packed[(k, i)] = packers[k](i)
                else:
                    frame = packers[k](i)
            except PACK_ERRORS as exc:  # this vehicle's message is lost, nobody else's
                self._fault(i, k, exc)
                continue
            frames = out.get(j)
            if frames is None:
                out[j] = [frame]
            else:
                frames.append(frame)
        return {j: b"".join(frames) for j, frames in out.items()}

    def pack(self, name: str, i: int) -> bytes:
        """One stream message of vehicle i now (REQUEST_MESSAGE, new links); b"" if it
        cannot be packed (the fault is kept in `faults`)."""
        self.snapshot()
        try:
            return self._packers[name](i)
        except PACK_ERRORS as exc:
            self._fault(i, _ROW[name], exc)
            return b""

    def _fault(self, i: int, k: int, exc: Exception) -> None:
        self.faults.append((i, STREAMS[k].name, f"{type(exc).__name__}: {exc}"))

    def drain_faults(self) -> list[tuple[int, str, str]]:
        """(vehicle, message, error) of the messages that could not be packed since the last
        call: for the owner to log."""
        faults, self.faults = self.faults, []
        return faults

    def available(self, name: str, i: int) -> bool:
        """Whether vehicle i has anything to say in stream message `name` now (no
        HOME_POSITION before the GPS fix, no FENCE_STATUS without a fence, ...)."""
        self.snapshot()
        skip = self._skip.get(_ROW[name])
        return not (skip is not None and skip[i])

    # --- status -----------------------------------------------------------------------------

    def _system_status(self, i: int) -> int:
        """HEARTBEAT.system_status of vehicle i now. ArduPlane (GCS_Plane::vehicle_system_status, as
        recorded): CALIBRATING while INITIALISING, CRITICAL in a failsafe, ACTIVE while
        flying, else STANDBY (armed on the ground too). PX4: BOOT while it boots, ACTIVE
        whenever armed (CRITICAL in a failsafe), else STANDBY."""
        ap = self.ap
        s = self.snapshot()
        px4 = self.flavour == FLAVOUR_PX4
        if s["initialising"][i]:
            return MAV_STATE_BOOT if px4 else MAV_STATE_CALIBRATING
        if ap.fs_active[i] or self._battery_critical[i]:
            return MAV_STATE_CRITICAL
        # flying() is per snapshot (it changes with the step); arming can change in between.
        active = ap.armed[i] if px4 else (self._flying[i] and ap.armed[i])
        return MAV_STATE_ACTIVE if active else MAV_STATE_STANDBY

    def _unavailable(self) -> dict[int, list[bool]]:
        """Stream rows -> per vehicle: nothing to send now."""
        ap = self.ap
        no_home = [not fixed for fixed in self._snap["gps_fixed"]]  # home: at the fix
        if self.flavour == FLAVOUR_PX4:
            no_target = ~ap.armed | (ap.nav == NAV_PARKED)
        else:
            no_target = ap.mode == int(Mode.MANUAL)
        return {_ROW["FENCE_STATUS"]: [not on for on in self._fence_on],
                _ROW["HOME_POSITION"]: no_home,
                # ArduPlane streams its second AHRS once its EKF has a position (recorded:
                # first on each link one stream period after the fix was).
                _ROW["AHRS2"]: (~ap.ekf_has_position).tolist(),
                # The local position needs the EKF's (recorded: from the first home on).
                _ROW["LOCAL_POSITION_NED"]: (~ap.ekf_has_position).tolist(),
                _ROW["POSITION_TARGET_GLOBAL_INT"]: no_target.tolist(),
                _ROW["NAV_CONTROLLER_OUTPUT"]: no_target.tolist()}

    def _heartbeat(self, i: int) -> bytes:
        ap = self.ap
        armed = bool(ap.armed[i])
        mode = int(ap.mode[i])
        status = self._system_status(i)
        if self._snap["initialising"][i] and self.flavour != FLAVOUR_PX4:
            custom, base = ARDUPLANE_INITIALISING, INITIALISING_BASE_MODE
        else:
            custom, base = custom_mode(mode, self.flavour), base_mode(mode, armed, self.flavour)
        return self.framers[i].pack(
            mavlink.MAVLink_heartbeat_message, custom, MAV_TYPE_FIXED_WING,
            self.autopilot_type, base, status, 3)

    def _sys_status(self, i: int) -> bytes:
        s = self._snap
        health = _SENSORS | (SENSOR_PREARM_CHECK if s["prearm"][i] else 0)
        if not s["gps_fixed"][i]:
            health &= ~SENSOR_GPS
        if self.ap.batt_failsafe[i]:  # ArduPilot: unhealthy once a battery failsafe ran
            health &= ~SENSOR_BATTERY
        present = enabled = _SENSORS | SENSOR_PREARM_CHECK
        if not s["gps_detected"][i]:  # as ArduPilot: a GPS not found yet is not present
            present &= ~SENSOR_GPS
            enabled &= ~SENSOR_GPS
        if self.flavour != FLAVOUR_PX4:
            terrain = SENSOR_TERRAIN if self.ap.params.value("TERRAIN_ENABLE", i) else 0
            present |= _ARDUPILOT_ALSO | terrain
            enabled |= _ARDUPILOT_ALSO | terrain
            health |= _ARDUPILOT_ALSO
        # As ArduPilot (GCS_MAVLINK::update_sensor_status_flags): the geofence is present
        # while a fence is loaded or on, enabled while on, and healthy unless breached, also
        # when there is none (MAVProxy says "fence breach" whenever the health bit is clear).
        # The recorded PX4 set none of the three.
        if self.flavour != FLAVOUR_PX4:
            if self._fence_on[i] or self.ap.has_geofence(i):
                present |= SENSOR_GEOFENCE
            if self._fence_on[i]:
                enabled |= SENSOR_GEOFENCE
            if not (self._fence_on[i] and self.ap.fence_breached[i]):
                health |= SENSOR_GEOFENCE
        return self.framers[i].pack(
            mavlink.MAVLink_sys_status_message, present, enabled, health, 100,
            s["batt_mv"][i], s["batt_ca"][i], 0, 0, 0, 0, 0, 0, s["batt_pct_sys"][i], 0, 0, 0)

    def _battery_status(self, i: int) -> bytes:
        s = self._snap
        if self.flavour == FLAVOUR_PX4:  # as PX4: function ALL, type LIPO, no energy count
            function, kind, energy_hj = 1, 1, -1
        else:  # as the recorded ArduPlane: unknown function and type
            function, kind, energy_hj = 0, 0, s["batt_hj"][i]
        return self.framers[i].pack(
            mavlink.MAVLink_battery_status_message, s["batt_mah"][i], energy_hj, 32767,
            s["batt_mv"][i], *([65535] * 9), s["batt_ca"][i], 0, function, kind,
            s["batt_pct"][i], 0, s["batt_state"][i], 0, 0, 0, 0, 0, 0)

    def _gps_raw_int(self, i: int) -> bytes:
        s = self._snap
        boot_us = self.ap.boot_ms(i) * 1000
        if not s["gps_fixed"][i]:  # no position, no satellites: no GPS yet, or no fix
            fix_type = 1 if s["gps_detected"][i] else 0
            return self.framers[i].pack(
                mavlink.MAVLink_gps_raw_int_message, boot_us, 0, 0, 0, 65535,
                65535, 0, 0, fix_type, 0, 0, 0, 0, 0, 0, 0)
        fix_type, sats, eph, epv, h_acc, v_acc, vel_acc, hdg_acc = GPS_QUALITY[self.flavour]
        return self.framers[i].pack(
            mavlink.MAVLink_gps_raw_int_message, boot_us, s["lat"][i],
            s["lon"][i], s["alt_mm"][i], eph, epv, s["gs_cm"][i], s["cog_cdeg"][i], fix_type,
            sats, s["alt_mm"][i], h_acc, v_acc, vel_acc, hdg_acc, 0)

    def _mission_current(self, i: int) -> bytes:
        ap = self.ap
        # ArduPilot leaves its home slot out of the total (as MAVLink asks; the recorded
        # ArduPlane said total 0 with only home stored), PX4 has none to leave out.
        total = len(ap.missions[i])
        if self.flavour != FLAVOUR_PX4:
            total = max(total - 1, 0)
            mode = 1 if ap.mode[i] == Mode.AUTO else 0
            wire_total = total
        else:
            # PX4 as recorded: no mission is total UINT16_MAX ("none on the vehicle", where
            # 0 would mean "not supported"); its navigator says "in mission mode" (1) in
            # AUTO.MISSION and through AUTO.TAKEOFF, "suspended" (2) in every other mode.
            # ArduPlane's recording says total 0 and mode 0 with no mission.
            mode = 1 if ap.mode[i] in (Mode.AUTO, Mode.TAKEOFF) else 2
            wire_total = total if total else 65535
        return self.framers[i].pack(
            mavlink.MAVLink_mission_current_message, int(ap.mission_seq[i]) if total else 0,
            wire_total, ap.mission_state(i), mode)

    def _fence_status(self, i: int) -> bytes:
        ap = self.ap
        breach_ms = int(ap.fence_breach_t_s[i] * 1000) & 0xFFFFFFFF
        return self.framers[i].pack(
            mavlink.MAVLink_fence_status_message, breach_ms,
            min(int(ap.fence_breach_count[i]), 65535),
            int(ap.fence_breached[i]), 3 if ap.fence_breached[i] else 0,
            1 if ap.fence_breached[i] else 0)

    def _global_position_int(self, i: int) -> bytes:
        s = self._snap
        return self.framers[i].pack(
            mavlink.MAVLink_global_position_int_message, self.ap.boot_ms(i), s["lat"][i],
            s["lon"][i], s["alt_mm"][i], s["rel_mm"][i], s["vn_cm"][i], s["ve_cm"][i],
            s["vd_cm"][i], s["hdg_cdeg"][i])

    def _attitude(self, i: int) -> bytes:
        s = self._snap
        return self.framers[i].pack(
            mavlink.MAVLink_attitude_message, self.ap.boot_ms(i), s["roll"][i], s["pitch"][i],
            s["yaw"][i], s["body_p"][i], s["body_q"][i], s["body_r"][i])

    def _vfr_hud(self, i: int) -> bytes:
        s = self._snap
        return self.framers[i].pack(
            mavlink.MAVLink_vfr_hud_message, s["airspeed"][i], s["gs"][i], s["alt_m"][i],
            s["climb"][i], s["hdg_deg"][i], s["throttle"][i])

    def _system_time(self, i: int) -> bytes:
        # Unix time comes from the GPS: 0 until the fix, as ArduPlane and PX4 report it.
        fixed = self._snap["gps_fixed"][i]
        unix_us = self.epoch_unix_us + int(self.ap.t_s * 1e6) if fixed else 0
        return self.framers[i].pack(
            mavlink.MAVLink_system_time_message, unix_us, self.ap.boot_ms(i))

    def _position_target(self, i: int) -> bytes:
        s = self._snap
        if self.flavour == FLAVOUR_PX4:  # PX4: GLOBAL_INT, everything "used", NaN unset
            nan = math.nan
            return self.framers[i].pack(
                mavlink.MAVLink_position_target_global_int_message, self.ap.boot_ms(i),
                s["target_lat"][i], s["target_lon"][i], s["target_alt_m"][i], nan, nan, nan,
                nan, nan, nan, nan, nan, 0, FRAME_GLOBAL_INT)
        return self.framers[i].pack(
            mavlink.MAVLink_position_target_global_int_message, self.ap.boot_ms(i),
            s["target_lat"][i], s["target_lon"][i], s["target_alt_m"][i], 0.0, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 0.0, ARDUPLANE_TARGET_TYPE_MASK, FRAME_GLOBAL)

    def _nav_controller_output(self, i: int) -> bytes:
        s = self._snap
        return self.framers[i].pack(
            mavlink.MAVLink_nav_controller_output_message, s["nav_roll_deg"][i],
            s["nav_pitch_deg"][i], s["alt_error_m"][i], s["aspd_error"][i], s["xtrack_m"][i],
            s["wp_bearing"][i], s["wp_bearing"][i], s["wp_dist"][i])

    def _timesync(self, i: int) -> bytes:
        # A request (tc1 = 0) stamped with the vehicle's boot clock in ns, as ArduPilot's.
        return self.framers[i].pack(mavlink.MAVLink_timesync_message, 0,
                                    self.ap.boot_ns(i))

    def _ahrs2(self, i: int) -> bytes:
        s = self._snap
        return self.framers[i].pack(
            mavlink.MAVLink_ahrs2_message, s["roll"][i], s["pitch"][i], s["yaw"][i],
            s["alt_m"][i], s["lat"][i], s["lon"][i])

    def _local_position_ned(self, i: int) -> bytes:
        s = self._snap
        return self.framers[i].pack(
            mavlink.MAVLink_local_position_ned_message, self.ap.boot_ms(i), s["local_n"][i],
            s["local_e"][i], s["local_d"][i], s["vn"][i], s["ve"][i], s["vd"][i])

    def _wind(self, i: int) -> bytes:
        # The constant simulated wind: direction it blows from, as ArduPilot reports it.
        params = self.ap.params
        return self.framers[i].pack(
            mavlink.MAVLink_wind_message, params.value("SIM_WIND_DIR", i),
            params.value("SIM_WIND_SPD", i), 0.0)

    def _ekf_status_report(self, i: int) -> bytes:
        flags = self.ap.ekf_status_flags(i)
        # Variances are test ratios (1 is the EKF failsafe's limit): the recorded ones in
        # flight once the GPS is used, 0 before it, as recorded but for the height's 0.01.
        variances = EKF_VARIANCES if flags == EKF_USING_GPS else (0.0,) * 6
        velocity, pos_horiz, pos_vert, compass, terrain, airspeed = variances
        return self.framers[i].pack(
            mavlink.MAVLink_ekf_status_report_message, velocity, pos_horiz, pos_vert,
            compass, terrain, flags, airspeed)

    def _extended_sys_state(self, i: int) -> bytes:
        return self.framers[i].pack(
            mavlink.MAVLink_extended_sys_state_message, 0, int(self.ap.landed[i]))

    def _home_position(self, i: int) -> bytes:
        s = self._snap
        return self.framers[i].pack(
            mavlink.MAVLink_home_position_message, s["home_lat"][i], s["home_lon"][i],
            s["home_alt_mm"][i], 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            self.ap.boot_ns(i) // 1000)

    def home_changed(self, i: int) -> bytes:
        """What ArduPilot sends on every link when home is set (the GPS fix, DO_SET_HOME,
        arming), whatever the link's stream rates (recorded: on a link where the companion
        had turned HOME_POSITION off, and on one that never streams it): GPS_GLOBAL_ORIGIN,
        the EKF origin (`Autopilot.ekf_origin_enu_m`), then HOME_POSITION. b"" before the
        fix, when there is no home to tell."""
        origin = self.gps_global_origin(i)
        if not origin:
            return b""
        self.snapshot()  # home as it is now
        try:
            return origin + self._home_position(i)
        except PACK_ERRORS as exc:
            self._fault(i, _ROW["HOME_POSITION"], exc)
            return b""

    def gps_global_origin(self, i: int) -> bytes:
        """GPS_GLOBAL_ORIGIN of vehicle i (its EKF origin); b"" before the GPS fix."""
        # Packed on demand, not in the per-step snapshot: it is sent only on events.
        ap = self.ap
        if not ap.ekf_origin_set[i]:
            return b""
        lat, lon = (a[i:i + 1] for a in ap.ekf_origin_lat_lon_deg)
        (lat_e7,), (lon_e7,), (alt_mm,) = _clipped_ints(
            [(lat * 1e7, _I32), (lon * 1e7, _I32),
             (ap.ekf_origin_alt_amsl_m[i:i + 1] * 1000, _I32)], 1)
        try:
            return self.framers[i].pack(mavlink.MAVLink_gps_global_origin_message, lat_e7,
                                        lon_e7, alt_mm, ap.boot_ns(i) // 1000)
        except PACK_ERRORS as exc:
            self._fault(i, _ROW["HOME_POSITION"], exc)
            return b""

    def autopilot_version(self, i: int) -> bytes:
        major, minor, patch = _VERSIONS[self.flavour]
        version = (major << 24) | (minor << 16) | (patch << 8) | 255  # 255 = official release
        uid = 0x53494D0000000000 | self.framers[i].sysid  # "SIM" + system id: unique per vehicle
        msg = mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES[self.flavour], version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid,
            [0] * 18)
        return self.framers[i].message(msg)
