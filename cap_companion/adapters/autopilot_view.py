"""What the companion concludes from its autopilot's messages: which autopilot it is, its
mode and readiness in the companion's terms, its position and clock, its home altitude and
the parameters the companion reads. Pure: decoded pymavlink messages in, state out, no
sockets or clocks, so the recordings of real autopilots replay through it in tests exactly
as a live link feeds it.

Flavour comes from the HEARTBEAT's autopilot field (ARDUPILOTMEGA or PX4); a configured
flavour overrides it, with a warning when they disagree.

Readiness ("pre-arm checks pass") as each autopilot reports it:
  - ArduPilot marks MAV_SYS_STATUS_PREARM_CHECK present in SYS_STATUS and sets its health
    bit once its checks pass;
  - PX4 never marks that bit present, so readiness is judged as a ground station does: every
    sensor PX4 marks present and enabled is healthy, the GPS has a 3-D fix, and the
    HEARTBEAT's system_status is STANDBY (PX4 reports BOOT/UNINIT until its checks settle).

Time: only GLOBAL_POSITION_INT.time_boot_ms sets the vehicle clock. PX4 stamps other
messages with sensor sample times that run backwards across message types; a position older
than the last one is dropped, unless the clock went back by more than REBOOT_BACKSTEP_S
(the autopilot rebooted), which is reported.

With a UTC epoch (mission.clock "utc") a position's time is the autopilot's UTC less the
epoch: time_boot_ms plus the offset between the two clocks that SYSTEM_TIME reports (its
time_unix_usec comes from the GPS, 0 until the autopilot knows it). Positions wait, dropped
and counted, until that offset is known, and those before the epoch are dropped too. The
offset is taken once per boot: a later SYSTEM_TIME that disagrees by more than
UTC_DISAGREE_S is counted and reported, not followed, since the mission clock must not jump
in flight (a PX4 SITL at a speed factor keeps UTC at wall-clock rate: it disagrees at once).
"""

from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab import modes
from swarm_shared import timebase
from swarm_shared.geo import GeoOrigin

from ..companion import Telemetry, VehicleStatus, clock_went_back

FLAVOUR_OF_AUTOPILOT = {mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: modes.FLAVOUR_ARDUPILOT,
                        mavlink.MAV_AUTOPILOT_PX4: modes.FLAVOUR_PX4}
PREARM_BIT = mavlink.MAV_SYS_STATUS_PREARM_CHECK
# HEARTBEAT system_status of an autopilot in a failsafe (ArduPlane: any failsafe triggered,
# a battery failsafe from its first level on; PX4: while a failsafe action holds).
FAILSAFE_STATES = (mavlink.MAV_STATE_CRITICAL, mavlink.MAV_STATE_EMERGENCY)
STATUSTEXT_CHUNK_BYTES = 50  # a full chunk: more of the same text follows
STATUSTEXT_CHUNK_WAIT_S = 1.0  # vehicle seconds after which a text ends on a full chunk
# A GPS-disciplined UTC and the boot clock keep one offset to well under a millisecond (the
# recorded ArduPlane: 0.1 ms over 900 s); a step beyond this is a clock set anew.
UTC_DISAGREE_S = 0.5
NULL_ISLAND_E7 = 100_000  # 0.01 deg
# HEARTBEAT types that are not an autopilot (pymavlink's wait_heartbeat skips the same).
NOT_AUTOPILOT_TYPES = {mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                       mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_ADSB}

# Parameters read at start, per flavour: (what the companion calls it, the names to try in
# order: the current firmware's first, then older names).
PARAMS = {
    modes.FLAVOUR_ARDUPILOT: {
        "loiter_radius_m": ("WP_LOITER_RAD",),
        "acceptance_radius_m": ("WP_RADIUS",),
        "bank_limit_deg": ("ROLL_LIMIT_DEG",),
        "gcs_failsafe_enable": ("FS_GCS_ENABL",),
        "gcs_sysid": ("MAV_GCS_SYSID", "SYSID_MYGCS"),
        "long_failsafe_action": ("FS_LONG_ACTN",),
        "long_failsafe_timeout_s": ("FS_LONG_TIMEOUT",),
    },
    modes.FLAVOUR_PX4: {
        "loiter_radius_m": ("NAV_LOITER_RAD",),
        "acceptance_radius_m": ("NAV_ACC_RAD",),
        "bank_limit_deg": ("FW_R_LIM",),
        "datalink_loss_action": ("NAV_DLL_ACT",),
        "datalink_loss_timeout_s": ("COM_DL_LOSS_T",),
    },
}
INT_PARAM_TYPES = {mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT8,
                   mavlink.MAV_PARAM_TYPE_UINT16, mavlink.MAV_PARAM_TYPE_INT16,
                   mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT32}


def px4_label(custom_mode: int) -> str:
    """PX4's own name of a packed custom mode: MANUAL, POSCTL, AUTO.LOITER, ..."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    mains = {modes.PX4_MAIN_MANUAL: "MANUAL", modes.PX4_MAIN_ALTCTL: "ALTCTL",
             modes.PX4_MAIN_POSCTL: "POSCTL", modes.PX4_MAIN_ACRO: "ACRO",
             modes.PX4_MAIN_OFFBOARD: "OFFBOARD", modes.PX4_MAIN_STABILIZED: "STABILIZED"}
    subs = {modes.PX4_AUTO_READY: "READY", modes.PX4_AUTO_TAKEOFF: "TAKEOFF",
            modes.PX4_AUTO_LOITER: "LOITER", modes.PX4_AUTO_MISSION: "MISSION",
            modes.PX4_AUTO_RTL: "RTL", modes.PX4_AUTO_LAND: "LAND"}
    if main == modes.PX4_MAIN_AUTO:
        return f"AUTO.{subs.get(sub, sub)}"
    return mains.get(main, f"PX4 main {main}")


# What PX4's AUTO sub-modes are in the companion's vocabulary: Hold (AUTO.LOITER) is where
# DO_REPOSITION flies, the companion's GUIDED.
_PX4_BEHAVIOUR = {"AUTO.TAKEOFF": "TAKEOFF", "AUTO.LOITER": "GUIDED", "AUTO.RTL": "RTL",
                  "AUTO.MISSION": "AUTO", "AUTO.LAND": "LAND", "MANUAL": "MANUAL"}


def mode_names(custom_mode: int, flavour: str) -> tuple[str, str]:
    """(the companion's name of the mode, the autopilot's own label)."""
    if flavour == modes.FLAVOUR_PX4:
        label = px4_label(custom_mode)
        return _PX4_BEHAVIOUR.get(label, label), label
    label = modes.mode_name(custom_mode)
    return label, label


def param_value(msg: Any, flavour: str) -> float:
    """A PARAM_VALUE's value. PX4 sends integers as their bytes in the float field
    (MAVLink's byte-wise encoding); ArduPilot sends the number cast to float."""
    if flavour == modes.FLAVOUR_PX4 and msg.param_type in INT_PARAM_TYPES:
        return float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])
    return float(msg.param_value)


@dataclass
class ViewCounts:
    position_out_of_order: int = 0
    no_position: int = 0
    reboots: int = 0
    heartbeats: int = 0
    no_utc_time: int = 0  # positions before the autopilot reported its UTC
    before_epoch: int = 0  # positions stamped before the UTC epoch
    utc_disagreed: int = 0  # SYSTEM_TIMEs off the offset taken
    utc_implausible: int = 0  # SYSTEM_TIMEs with a UTC outside 1970..2106, ignored


@dataclass
class _ChunkedText:
    """A STATUSTEXT arriving in chunks: its id, severity, when it started (vehicle time),
    the chunk_seq expected next and the parts so far."""

    text_id: int
    severity: int
    t_s: float
    next_seq: int = 0
    parts: list[str] = field(default_factory=list)


@dataclass
class AutopilotView:
    """State of one autopilot (system `target_system`, component 1) as its messages tell it."""

    target_system: int
    origin: GeoOrigin
    configured_flavour: str | None = None
    # Unix seconds of the mission's time zero: times are the autopilot's UTC less it; None:
    # its time since boot.
    utc_epoch_s: float | None = None
    # UTC - epoch - time since boot (s), from this boot's first SYSTEM_TIME with a UTC.
    clock_offset_s: float | None = None
    status: VehicleStatus = field(default_factory=lambda: VehicleStatus(fixed_wing_autopilot=False))
    telemetry: Telemetry | None = None
    flavour: str = ""
    heartbeat_flavour: str = ""
    autopilot_id: int = -1
    vehicle_type: int = -1
    mode_label: str = ""
    system_status: int = -1
    home_amsl_m: float | None = None
    params: dict[str, float] = field(default_factory=dict)  # autopilot names -> values
    gps_fix_type: int = 0
    sensors_ok: bool = False
    prearm_bit: tuple[bool, bool] = (False, False)  # (present, healthy)
    counts: ViewCounts = field(default_factory=ViewCounts)
    warnings: list[str] = field(default_factory=list)  # for the runtime to log, then clear
    # What the autopilot said at WARNING or worse (a failsafe, a refusal): (MAV_SEVERITY,
    # text), for the runtime to log, then clear; `_pending` gathers a MAVLink 2 text that
    # comes in chunks.
    said: list[tuple[int, str]] = field(default_factory=list)
    _pending: _ChunkedText | None = None
    _last_position_boot_s: float = -math.inf  # time_boot_ms of the last position, s
    _offset_boot_s: float = -math.inf  # time_boot_ms of the SYSTEM_TIME the offset is from

    def is_autopilot(self, msg: Any) -> bool:
        return msg.get_srcSystem() == self.target_system and msg.get_srcComponent() == 1

    def feed(self, msg: Any) -> str:
        """Take one message from the autopilot; returns its type if it changed the view
        ("HEARTBEAT", "GLOBAL_POSITION_INT", ...) and "" otherwise."""
        kind = msg.get_type()
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is None:
            return ""
        return kind if handler(msg) is not False else ""

    # --- handlers (False: the message did not change anything) ----------------------------

    def _on_heartbeat(self, msg: Any) -> bool:
        if msg.type in NOT_AUTOPILOT_TYPES:
            return False
        self.counts.heartbeats += 1
        self.autopilot_id, self.vehicle_type = msg.autopilot, msg.type
        self.heartbeat_flavour = FLAVOUR_OF_AUTOPILOT.get(msg.autopilot, "")
        flavour = self.configured_flavour or self.heartbeat_flavour
        if flavour != self.flavour:
            if (self.configured_flavour and self.heartbeat_flavour
                    and self.configured_flavour != self.heartbeat_flavour):
                self.warnings.append(
                    f"configured flavour {self.configured_flavour} but the HEARTBEAT says "
                    f"{self.heartbeat_flavour} (autopilot {msg.autopilot}); using "
                    f"{self.configured_flavour}")
            self.flavour = flavour
        self.system_status = msg.system_status
        name, self.mode_label = mode_names(msg.custom_mode, self.flavour)
        px4 = self.flavour == modes.FLAVOUR_PX4
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        st = self.status
        self.status = dataclasses.replace(
            st, connected=True, mode=name, armed=armed,
            beats_since_arm=st.beats_since_arm + 1, beats_since_mode=st.beats_since_mode + 1,
            failsafe=armed and msg.system_status in FAILSAFE_STATES,
            fixed_wing_autopilot=(msg.type == mavlink.MAV_TYPE_FIXED_WING
                                  and bool(self.heartbeat_flavour or self.configured_flavour)),
            flavour=self.flavour, arm_before_takeoff=px4, takeoff_ends_itself=px4)
        self._update_readiness()
        return True

    def accepted(self, kind: str, mode: str = "") -> None:
        """The autopilot accepted the companion's command of `kind` (its COMMAND_ACK, read
        before whatever followed it): an arm or a mode change is counted, and the HEARTBEATs
        from here on (VehicleStatus.arms_accepted, beats_since_arm, ...)."""
        st = self.status
        if kind == "arm":
            self.status = dataclasses.replace(st, arms_accepted=st.arms_accepted + 1,
                                              beats_since_arm=0)
        elif kind == "set_mode":
            self.status = dataclasses.replace(st, modes_accepted=st.modes_accepted + 1,
                                              mode_accepted=mode, beats_since_mode=0)

    def _on_sys_status(self, msg: Any) -> bool:
        present = msg.onboard_control_sensors_present
        enabled = msg.onboard_control_sensors_enabled
        health = msg.onboard_control_sensors_health
        self.prearm_bit = (bool(present & PREARM_BIT), bool(health & PREARM_BIT))
        watched = present & enabled & ~PREARM_BIT
        self.sensors_ok = (health & watched) == watched
        self._update_readiness()
        return True

    def _on_gps_raw_int(self, msg: Any) -> bool:
        self.gps_fix_type = msg.fix_type
        self._update_readiness()
        return True

    def _update_readiness(self) -> None:
        if self.flavour == modes.FLAVOUR_PX4:
            ok = (self.sensors_ok and self.gps_fix_type >= 3
                  and self.system_status == mavlink.MAV_STATE_STANDBY)
        else:
            present, healthy = self.prearm_bit
            ok = healthy if present else self.sensors_ok
        ready = self.home_amsl_m is not None
        self.status = dataclasses.replace(self.status, prearm_ok=ok and ready)

    def _on_global_position_int(self, msg: Any) -> bool:
        if abs(msg.lat) < NULL_ISLAND_E7 and abs(msg.lon) < NULL_ISLAND_E7:
            # Until it has a GPS fix and an EKF origin ArduPilot reports 0, 0 or a few metres
            # of local offset from it: not a position (nobody flies within 1 km of 0 N 0 E).
            self.counts.no_position += 1
            return False
        boot_s = msg.time_boot_ms / 1000.0
        if boot_s < self._last_position_boot_s:
            if not clock_went_back(boot_s, self._last_position_boot_s):
                self.counts.position_out_of_order += 1
                return False
            self.counts.reboots += 1
            self.warnings.append(f"vehicle clock went back from {self._last_position_boot_s:.1f}"
                                 f" s to {boot_s:.1f} s: the autopilot rebooted")
        self._last_position_boot_s = boot_s
        t_s = boot_s
        if self.utc_epoch_s is not None:
            if not self._offset_of_this_boot(boot_s):
                self.counts.no_utc_time += 1
                return False
            t_s = boot_s + self.clock_offset_s
            if t_s < 0:
                self.counts.before_epoch += 1
                return False
        e, n = self.origin.to_enu_m(msg.lat / 1e7, msg.lon / 1e7)
        self.telemetry = Telemetry(
            t_s=t_s, pos_enu_m=(float(e), float(n)), alt_m=msg.relative_alt / 1000.0,
            # NED cm/s: vy is east, vx is north.
            vel_enu_m_s=(msg.vy / 100.0, msg.vx / 100.0))
        # alt is AMSL and relative_alt is above home, both as the autopilot has them now
        # (both reset home at arming: PX4 without a HOME_POSITION on this link, ArduPlane
        # with one on every link, which can come after the next position).
        known = self.home_amsl_m is not None
        self.home_amsl_m = (msg.alt - msg.relative_alt) / 1000.0
        if not known:
            self._update_readiness()
        return True

    def _offset_of_this_boot(self, boot_s: float) -> bool:
        """A UTC offset is known and was taken since the boot that stamped `boot_s`."""
        return (self.clock_offset_s is not None
                and not clock_went_back(boot_s, self._offset_boot_s))

    def _on_system_time(self, msg: Any) -> bool:
        if self.utc_epoch_s is None or msg.time_unix_usec == 0:
            return False
        if not timebase.plausible_unix_s(msg.time_unix_usec / 1e6):
            # A u64 can say year 500000; mission times from it would fit no hello stamp.
            self.counts.utc_implausible += 1
            return False
        boot_s = msg.time_boot_ms / 1000.0
        offset_s = msg.time_unix_usec / 1e6 - self.utc_epoch_s - boot_s
        if not self._offset_of_this_boot(boot_s):
            self.clock_offset_s, self._offset_boot_s = offset_s, boot_s
            return True
        assert self.clock_offset_s is not None
        if abs(offset_s - self.clock_offset_s) > UTC_DISAGREE_S:
            self.counts.utc_disagreed += 1
            if self.counts.utc_disagreed == 1:
                self.warnings.append(
                    f"the autopilot's UTC moved {offset_s - self.clock_offset_s:+.3f} s against "
                    "its boot clock; the mission clock keeps the offset it took")
        return False

    def _on_home_position(self, msg: Any) -> bool:
        self.home_amsl_m = msg.altitude / 1000.0
        self._update_readiness()
        return True

    def _on_param_value(self, msg: Any) -> bool:
        name = msg.param_id.rstrip("\0") if isinstance(msg.param_id, str) else msg.param_id
        self.params[name] = param_value(msg, self.flavour)
        radius, bank = self.param("loiter_radius_m"), self.param("bank_limit_deg")
        if radius is not None:
            # ArduPlane: a negative WP_LOITER_RAD means circling counter-clockwise.
            self.status = dataclasses.replace(self.status, loiter_radius_m=abs(radius))
        if bank is not None:
            self.status = dataclasses.replace(self.status, bank_limit_deg=bank)
        return True

    # --- what the companion reads ---------------------------------------------------------

    def param(self, key: str) -> float | None:
        """The value of one of PARAMS' keys, by whichever of its names the autopilot has."""
        for name in PARAMS.get(self.flavour, {}).get(key, ()):
            if name in self.params:
                return self.params[name]
        return None

    def wanted_params(self) -> list[tuple[str, ...]]:
        """Name choices of the parameters not yet read."""
        return [names for key, names in PARAMS.get(self.flavour, {}).items()
                if self.param(key) is None]

    def alt_amsl_m(self, alt_above_home_m: float) -> float:
        """An altitude above home in metres above sea level, as frame GLOBAL_INT wants."""
        if self.home_amsl_m is None:
            return math.nan
        return self.home_amsl_m + alt_above_home_m

    def take_warnings(self) -> list[str]:
        out, self.warnings = self.warnings, []
        return out

    def take_said(self) -> list[tuple[int, str]]:
        pending = self._pending
        if pending is not None and self.telemetry is not None \
                and self.telemetry.t_s - pending.t_s > STATUSTEXT_CHUNK_WAIT_S:
            self._flush_text()  # a last chunk that was full: nothing more is coming
        out, self.said = self.said, []
        return out

    def _on_statustext(self, msg: Any) -> bool:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
        text_id, seq = getattr(msg, "id", 0), getattr(msg, "chunk_seq", 0)
        pending = self._pending
        if pending is not None and (text_id != pending.text_id or seq != pending.next_seq):
            self._flush_text()  # another text, or a chunk lost: tell what arrived
        if msg.severity > mavlink.MAV_SEVERITY_WARNING:
            return False
        if not text_id:  # a whole text
            self.said.append((int(msg.severity), text))
            return True
        # MAVLink 2: a text longer than 50 bytes comes as chunks of one id, chunk_seq 0, 1,
        # ...; a chunk shorter than 50 bytes is the last. PX4 numbers every text.
        if self._pending is None:
            t_s = self.telemetry.t_s if self.telemetry is not None else 0.0
            self._pending = _ChunkedText(text_id, int(msg.severity), t_s)
        self._pending.parts.append(text)
        self._pending.next_seq = seq + 1
        if len(text.encode("utf-8")) < STATUSTEXT_CHUNK_BYTES:
            self._flush_text()
        return True

    def _flush_text(self) -> None:
        pending, self._pending = self._pending, None
        if pending is not None:
            self.said.append((pending.severity, "".join(pending.parts)))
