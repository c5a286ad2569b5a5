"""The companion's MAVLink link to its autopilot: the `Vehicle` the runtime flies.

Three parts, each in its own module: the transport (bytes over TCP, UDP or a serial port,
reopened in the background: mavlink_transport.py), the view (what the autopilot's messages
mean: autopilot_view.py) and the command channel (one command in flight per MAV_CMD, latest
target wins, ACKs matched: mavlink_commands.py). This module frames MAVLink with pymavlink's
parser and encoder and ties them together:
  - only messages of the target system's component 1 feed the view; COMMAND_ACKs only when
    addressed to this companion (a GCS behind a router gets its own ACKs too);
  - streams: the companion asks for what it reads (GLOBAL_POSITION_INT at its position
    rate, SYS_STATUS at 1 Hz) only when the autopilot sends less, and leaves every other
    stream as the autopilot and a ground station set it. With `quiet_streams` it also
    stops every other message type it sees, for crowded simulation hosts; on a channel
    shared with a ground station that takes the station's telemetry away too;
  - parameters: the guidance radii and failsafe parameters are read at connection;
  - TIMESYNC requests from the autopilot are answered; the companion's own HEARTBEAT goes
    out when the runtime says so;
  - a command addressed to the companion itself (a ground station's, routed by the
    autopilot) is answered UNSUPPORTED: it takes commands from nobody.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab import modes
from mavlink_vocab.signing import SigningState
from swarm_shared.geo import GeoOrigin

from ..companion import Command, Telemetry, VehicleStatus
from .autopilot_view import PARAMS, AutopilotView
from .mavlink_commands import CommandChannel, CommandOutcome
from .mavlink_transport import Transport
from .mavlink_url import parse_mavlink_url

log = logging.getLogger("cap.mavlink")
PARAMS_OF = PARAMS[modes.FLAVOUR_ARDUPILOT]

COMPANION_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
LOST_AFTER_S = 3.0  # wall seconds without an autopilot heartbeat (MAVSDK: about 3 s)
STREAM_CHECK_S = 5.0  # wall seconds between checks that the needed streams arrive
PARAM_RETRY_S = 0.3  # wall seconds between rounds of parameter requests
PARAM_TRIES = 4
# Messages that are answers or events, not streams: quiet_streams leaves them alone.
NOT_STREAMS = {getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in (
    "HEARTBEAT", "COMMAND_ACK", "PARAM_VALUE", "TIMESYNC", "STATUSTEXT", "MISSION_ACK",
    "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_REQUEST", "MISSION_REQUEST_INT",
    "MISSION_ITEM_REACHED", "AUTOPILOT_VERSION", "MESSAGE_INTERVAL", "HOME_POSITION",
    "FILE_TRANSFER_PROTOCOL", "PARAM_EXT_VALUE")}
TELEMETRY_BACKLOG = 1000  # position reports held for a runtime that is behind


class _Sink:
    """pymavlink's encoder writes to a file; ours is the transport."""

    def __init__(self) -> None:
        self.transport: Transport | None = None

    def write(self, data: bytes) -> None:
        if self.transport is not None:
            self.transport.write(data)


class VehicleLink:
    """One autopilot (system `target_system`, component 1) over one MAVLink link."""

    def __init__(
        self, url: str, target_system: int, origin: GeoOrigin, *, flavour: str | None = None,
        position_rate_hz: float = 2.0, signing_key: bytes | None = None,
        quiet_streams: bool = False, ack_timeout_s: float = 1.0, ack_attempts: int = 3,
        on_frame: Callable[[bytes, bool], None] | None = None,
        on_outcome: Callable[[CommandOutcome], None] | None = None,
        on_event: Callable[..., None] | None = None, utc_epoch_s: float | None = None,
    ) -> None:
        self.url = parse_mavlink_url(url)
        self.target_system, self.origin = target_system, origin
        self.position_rate_hz = position_rate_hz
        self.quiet_streams = quiet_streams
        self.on_frame = on_frame
        # What the link learns or fears, for the companion's event log: on_event(level,
        # message, **fields).
        self.on_event = on_event or (lambda level, message, **fields: None)
        # utc_epoch_s: positions are stamped with the autopilot's UTC less it (mission.clock
        # "utc"), and SYSTEM_TIME becomes a stream the companion needs.
        self.view = AutopilotView(target_system, origin, configured_flavour=flavour,
                                  utc_epoch_s=utc_epoch_s)
        self.commands = CommandChannel(ack_timeout_s=ack_timeout_s, attempts=ack_attempts,
                                       on_outcome=on_outcome)
        self._sink = _Sink()
        self.mav = mavlink.MAVLink(self._sink, target_system, COMPANION_COMPONENT)
        self.mav.robust_parsing = True
        self.mav.set_send_callback(self._sent)
        # MAVLink 2 signing (mavlink_vocab/signing.py): every frame out signed, every frame in
        # checked. pymavlink serves as the codec only: its mavutil connections switch to
        # MAVLink 2 by replacing the parser, which loses the signing state (every frame
        # went out unsigned); this parser is ours for the link's life.
        self.signing = SigningState(signing_key) if signing_key is not None else None
        if self.signing is not None:
            self.signing.attach(self.mav)
            self.mav.signing.sign_outgoing = True
        self.transport = Transport(self.url, self.receive)
        self._sink.transport = self.transport
        self.last_heartbeat_wall = -math.inf
        self._telemetry_event = asyncio.Event()
        # Every position report, in order, until the runtime takes it: one TCP read may carry
        # several, and each is logged and fed to the companion (a runtime that falls this far
        # behind loses the oldest, counted).
        self._telemetry: deque[Telemetry] = deque(maxlen=TELEMETRY_BACKLOG)
        self._tasks: set[asyncio.Task] = set()
        # msg id -> [vehicle t_s the count started, messages since]: the stream check's count
        self._stream_seen: dict[int, list[float]] = {}
        self._quieted: set[int] = set()
        self._param_rounds = 0
        self._params_done = False
        self._reboots_read = 0  # the autopilot reboots its parameters were read after
        self.counts = {"rx": 0, "tx": 0, "ignored_other_system": 0, "bad_frames": 0,
                       "acks_for_others": 0, "timesync_requests": 0, "timesync_answered": 0,
                       "stream_requests": 0, "signing_refused": 0,
                       "telemetry_overrun": 0, "commands_refused": 0}

    # --- the Vehicle interface -----------------------------------------------------------

    @property
    def status(self) -> VehicleStatus:
        return self.view.status

    def start(self) -> None:
        """Start keeping the link open (in the background; returns at once)."""
        loop = asyncio.get_running_loop()
        for job in (self.transport.run(), self._housekeeping()):
            task = loop.create_task(job)
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    async def next_telemetry(self) -> Telemetry:
        """The next GLOBAL_POSITION_INT not yet taken (waits for one)."""
        while not self._telemetry:
            self._telemetry_event.clear()
            await self._telemetry_event.wait()
        return self._telemetry.popleft()

    def take_telemetry(self) -> list[Telemetry]:
        """Every position report not yet taken, at once (what a stopping runtime still logs)."""
        out = list(self._telemetry)
        self._telemetry.clear()
        return out

    @property
    def vehicle_time_s(self) -> float | None:
        """The vehicle clock of the latest position report (None before the first)."""
        tel = self.view.telemetry
        return None if tel is None else tel.t_s

    def current_status(self) -> VehicleStatus:
        """Status, with `connected` dropping when heartbeats stop."""
        st = self.view.status
        if st.connected and time.monotonic() - self.last_heartbeat_wall > LOST_AFTER_S:
            log.warning("autopilot %d stopped answering (no heartbeat for %.0f s)",
                        self.target_system, LOST_AFTER_S)
            self.view.status = st = dataclasses.replace(st, connected=False)
        return dataclasses.replace(st, ready=self._params_done)

    def heartbeat(self) -> None:
        self._send(self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink.MAV_STATE_ACTIVE))

    async def execute(self, command: Command) -> CommandOutcome:
        """Send a command and wait for its outcome; never raises for a refusal."""
        mav_command, send, policy = self._encode(command)
        return await self.commands.submit(command, mav_command, send, policy)

    async def close(self) -> None:
        self.commands.cancel_all()
        for task in list(self._tasks):
            task.cancel()
        self.transport.close()

    # --- receiving -----------------------------------------------------------------------

    def receive(self, data: bytes) -> None:
        """Bytes from the autopilot: the transport's callback, and how a recording replays
        through the same decoding."""
        try:
            msgs = self.mav.parse_buffer(data) or []
        except mavlink.MAVError:
            self.counts["bad_frames"] += 1
            return
        for msg in msgs:
            self._handle(msg)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            if getattr(msg, "reason", "") == "Invalid signature":
                self._signing_refused(bytes(msg.data))
                return
            self.counts["bad_frames"] += 1
            return
        if self.on_frame is not None:
            self.on_frame(bytes(msg.get_msgbuf()), False)
        self.counts["rx"] += 1
        if kind in ("COMMAND_LONG", "COMMAND_INT") and self._for_this_companion(msg):
            self._refuse_command(msg)
            return
        if not self.view.is_autopilot(msg):
            self.counts["ignored_other_system"] += 1
            return
        first = not self.view.status.connected
        changed = self.view.feed(msg)
        if self.view.counts.reboots != self._reboots_read:
            # Its parameters may have changed with the reboot (set where this link did not
            # see them, and stored): read them all again; not ready until then.
            self._reboots_read = self.view.counts.reboots
            self.view.params.clear()
            self._read_params_afresh()
        for text in self.view.take_warnings():
            log.warning("autopilot %d: %s", self.target_system, text)
            self.on_event("warning", "autopilot", problem=text)
        for severity, text in self.view.take_said():
            # Its failsafes and refusals, in its words ("Battery 1 is low ..."); quoted in
            # the log, so a text from the wire cannot start a log line of its own.
            log.warning("autopilot %d says: %r", self.target_system, text)
            self.on_event("warning", "autopilot says", text=text, severity=severity)
        if changed == "HEARTBEAT":
            self.last_heartbeat_wall = time.monotonic()
            if first:
                v = self.view
                log.info("autopilot %d connected (%s, type %d, mode %s)", self.target_system,
                         v.flavour or f"autopilot {v.autopilot_id}", v.vehicle_type,
                         v.mode_label)
                self.on_event("info", "autopilot connected", flavour=v.flavour,
                              heartbeat_flavour=v.heartbeat_flavour, autopilot=v.autopilot_id,
                              type=v.vehicle_type, mode=v.mode_label)
                self._read_params_afresh()
        elif changed == "SYSTEM_TIME":
            v = self.view
            assert v.utc_epoch_s is not None and v.clock_offset_s is not None
            self.on_event("info", "mission clock set from the autopilot's UTC",
                          epoch_unix_s=v.utc_epoch_s, boot_to_mission_s=v.clock_offset_s,
                          mission_t_s=msg.time_unix_usec / 1e6 - v.utc_epoch_s)
        elif changed == "GLOBAL_POSITION_INT":
            if len(self._telemetry) == TELEMETRY_BACKLOG:
                self.counts["telemetry_overrun"] += 1
            assert self.view.telemetry is not None
            self._telemetry.append(self.view.telemetry)
            self._telemetry_event.set()
        elif kind == "COMMAND_ACK":
            self._on_ack(msg)
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            # A request: answer with our clock (ns) and its stamp, as the protocol asks.
            self.counts["timesync_requests"] += 1
            if self._send(self.mav.timesync_encode(time.monotonic_ns(), msg.ts1)):
                self.counts["timesync_answered"] += 1
        self._seen(msg)

    def _for_this_companion(self, msg: Any) -> bool:
        """Addressed to this companion itself, not broadcast: an autopilot routes what a
        ground station sends to component 191 to the port it heard that component on."""
        return (msg.target_system == self.target_system
                and msg.target_component == COMPANION_COMPONENT)

    def _refuse_command(self, msg: Any) -> None:
        """The command protocol wants an answer from whoever a command is for, or the
        sender retries and times out: the companion takes no commands (UNSUPPORTED)."""
        self.counts["commands_refused"] += 1
        self._send(self.mav.command_ack_encode(
            msg.command, mavlink.MAV_RESULT_UNSUPPORTED, 0, 0, msg.get_srcSystem(),
            msg.get_srcComponent()))
        if self.counts["commands_refused"] == 1:
            log.info("refused command %d from %d:%d (the companion takes no commands)",
                     msg.command, msg.get_srcSystem(), msg.get_srcComponent())
            self.on_event("info", "command for the companion refused", command=msg.command,
                          sender_system=msg.get_srcSystem(),
                          sender_component=msg.get_srcComponent())

    def _on_ack(self, msg: Any) -> None:
        target_sys = getattr(msg, "target_system", 0)
        target_comp = getattr(msg, "target_component", 0)
        # MAVLink 2 ACKs name whom they answer; a router hands us those of others as well.
        if (target_sys and target_sys != self.target_system) or (
                target_comp and target_comp != COMPANION_COMPONENT):
            self.counts["acks_for_others"] += 1
            return
        command = self.commands.awaiting(msg.command)
        if (self.commands.on_ack(msg.command, msg.result) and command is not None
                and msg.result == mavlink.MAV_RESULT_ACCEPTED):
            # Counted here, as the ACK is read: every HEARTBEAT the view counts after it was
            # sent after the autopilot acted on the command.
            self.view.accepted(command.kind, command.mode)

    def _seen(self, msg: Any) -> None:
        """Count what arrives, per message id, over vehicle time (for the stream check)."""
        tel = self.view.telemetry
        if tel is None:
            return
        msg_id = msg.get_msgId()
        span = self._stream_seen.setdefault(msg_id, [tel.t_s, 0])
        span[1] += 1
        if (self.quiet_streams and span[1] >= 3 and msg_id not in self._quieted
                and msg_id not in self._needed() and msg_id not in NOT_STREAMS):
            self._quieted.add(msg_id)
            self._interval(msg_id, -1)

    # --- streams and parameters ----------------------------------------------------------

    def _needed(self) -> dict[int, float]:
        """msg id -> the rate (Hz of vehicle time) the companion needs."""
        # GPS_RAW_INT: PX4's readiness needs the fix; and the log is a flight recorder, whose
        # tlog (cap-replay tlog) ground-station tools read the fix and ground speed from
        # (pymavlink's mavflighttime counts time in the air from it alone).
        needed = {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.position_rate_hz,
                  mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0}
        if self.view.utc_epoch_s is not None:
            needed[mavlink.MAVLINK_MSG_ID_SYSTEM_TIME] = 1.0
        return needed

    def _interval(self, msg_id: int, interval_us: float) -> None:
        cmd = Command("message_interval", reason=f"{msg_id}:{interval_us}")
        task = asyncio.get_running_loop().create_task(self.commands.submit(
            cmd, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
            lambda attempt: self._send(self.mav.command_long_encode(
                self.target_system, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attempt,
                msg_id, interval_us, 0, 0, 0, 0, 0)), policy="all"))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        self.counts["stream_requests"] += 1

    def streams_short(self, restart: bool = False) -> list[int]:
        """The needed streams to ask for at their rate: those that arrived at under 80 % of
        it over the vehicle time since the last check (no position at all yet: that one),
        and with quiet_streams those above 125 %; `restart` begins the next count."""
        tel = self.view.telemetry
        needed = self._needed()
        if tel is None:
            # No position yet; with a UTC clock maybe for want of the autopilot's UTC.
            return [msg_id for msg_id in (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                          mavlink.MAVLINK_MSG_ID_SYSTEM_TIME)
                    if msg_id in needed]
        short = []
        for msg_id, rate_hz in needed.items():
            first, n = self._stream_seen.get(msg_id, [tel.t_s, 0])
            span = tel.t_s - first
            if span < 3.0 / rate_hz:
                continue  # too early to tell
            # Too slow; or, with quiet_streams (no ground station on the link), faster than
            # needed: every message costs the host CPU.
            if n / span < 0.8 * rate_hz or (self.quiet_streams and n / span > 1.25 * rate_hz):
                short.append(msg_id)
            if restart:
                self._stream_seen[msg_id] = [tel.t_s, 0]
        return short

    def _check_streams(self) -> None:
        """Ask for each needed stream the autopilot sends too slowly, at the rate needed."""
        for msg_id in self.streams_short(restart=True):
            self._interval(msg_id, 1e6 / self._needed()[msg_id])

    def _read_params_afresh(self) -> None:
        """Start the parameter reads over (a new autopilot, or one that rebooted): the link
        is not ready until they are done."""
        self._param_rounds = 0
        self._params_done = False
        self._request_params()

    def _request_params(self) -> None:
        """Ask for every parameter not read yet, by all its names at once (the current
        firmware's and older ones'); after PARAM_TRIES rounds the rest are given up on."""
        missing = self.view.wanted_params() if self.view.flavour else []
        self._param_rounds += 1
        if not missing or self._param_rounds > PARAM_TRIES:
            if missing:
                log.warning("autopilot %d did not report %s", self.target_system,
                            ", ".join(names[0] for names in missing))
                self.on_event("warning", "parameters not reported",
                              names=[names[0] for names in missing])
            self._params_done = True
            self.on_event("info", "autopilot parameters", **{
                key: self.view.param(key) for key in PARAMS.get(self.view.flavour, {})})
            return
        for names in missing:
            for name in names:
                self._send(self.mav.param_request_read_encode(
                    self.target_system, 1, name.encode("ascii"), -1))

    async def _housekeeping(self) -> None:
        """Wall-clock chores: parameter reads until answered, the stream check."""
        last_stream_check = time.monotonic()
        while True:
            # Quick rounds only while parameters are outstanding: 40 idle companions waking
            # 3 times a second would cost the host a tenth of a core.
            await asyncio.sleep(PARAM_RETRY_S if not self._params_done else 1.0)
            if not self.view.status.connected:
                continue
            if not self._params_done:
                self._request_params()
            now = time.monotonic()
            if now - last_stream_check >= STREAM_CHECK_S:
                last_stream_check = now
                self._check_streams()

    # --- companion loss --------------------------------------------------------------------

    def loss_protection(self) -> tuple[bool, str]:
        """Whether the autopilot's link-loss failsafe watches this companion's HEARTBEAT,
        and why (from the parameters read at connection). ArduPlane's GCS failsafe counts
        heartbeats from MAV_GCS_SYSID only, and acts only with FS_GCS_ENABL set and an
        FS_LONG_ACTN other than 0 (continue); PX4 has no action on an onboard computer's
        loss at all (COM_OBC_LOSS_T only warns)."""
        v = self.view
        if v.flavour == modes.FLAVOUR_PX4:
            return False, ("PX4 takes no action when its onboard computer goes silent: "
                           "bound the flight with COM_FLT_TIME_MAX and a geofence")
        enable, sysid = v.param("gcs_failsafe_enable"), v.param("gcs_sysid")
        action = v.param("long_failsafe_action")
        if enable is None or sysid is None:
            return False, "the autopilot did not report FS_GCS_ENABL / MAV_GCS_SYSID"
        if int(sysid) != self.target_system:
            return False, (f"MAV_GCS_SYSID is {int(sysid)}, the companion sends as "
                           f"{self.target_system}: its heartbeat does not feed the failsafe")
        if int(enable) not in (1, 2):
            return False, (f"FS_GCS_ENABL is {int(enable)}: " + (
                "no GCS failsafe" if int(enable) == 0 else "the failsafe acts in AUTO only"))
        if action is not None and int(action) == 0:
            return False, "FS_LONG_ACTN is 0: the failsafe continues in GUIDED"
        timeout = v.param("long_failsafe_timeout_s")
        return True, (f"GCS failsafe on the companion's heartbeat (MAV_GCS_SYSID "
                      f"{int(sysid)}, FS_GCS_ENABL {int(enable)}, FS_LONG_ACTN "
                      f"{'?' if action is None else int(action)}, FS_LONG_TIMEOUT "
                      f"{'?' if timeout is None else f'{timeout:g}'} s)")

    def configure_loss_failsafe(self) -> list[str]:
        """ArduPilot: set the parameters that make its GCS failsafe watch this companion
        (MAV_GCS_SYSID = the companion's system id, FS_GCS_ENABL 1, FS_LONG_ACTN 1 = RTL
        when it was 0). The autopilot answers each with its PARAM_VALUE, which the view
        takes. Returns what was set. A ground station's heartbeats no longer feed it then."""
        v = self.view
        if v.flavour != modes.FLAVOUR_ARDUPILOT:
            return []
        wanted = {"gcs_sysid": float(self.target_system), "gcs_failsafe_enable": 1.0}
        action = v.param("long_failsafe_action")
        if action is None or int(action) == 0:
            wanted["long_failsafe_action"] = 1.0
        done = []
        for key, value in wanted.items():
            if v.param(key) == value:
                continue
            names = [n for n in PARAMS_OF[key] if n in v.params] or [PARAMS_OF[key][0]]
            self._send(self.mav.param_set_encode(self.target_system, 1, names[0].encode(),
                                                 value, mavlink.MAV_PARAM_TYPE_INT32))
            done.append(f"{names[0]}={value:g}")
        return done

    # --- sending -------------------------------------------------------------------------

    def _signing_refused(self, raw: bytes) -> None:
        """A frame refused by signing: said once, since a whole link of them (an autopilot
        without the key, or with another) would look like a silent autopilot."""
        self.counts["signing_refused"] += 1
        if self.counts["signing_refused"] > 1:
            return
        signed = len(raw) > 2 and raw[0] == 0xFD and raw[2] & 0x01
        why = f"signed, but {self.signing.last_refusal}" if signed else "unsigned"
        text = (f"frames from the link refused by MAVLink signing (the first: {why}); is the "
                "autopilot set up with the same key? (docs/deploy.md, MAVLink signing)")
        log.warning("%s", text)
        self.on_event("warning", "signing", problem=text)

    def _sent(self, msg: Any, *args: Any, **kwargs: Any) -> None:
        self.counts["tx"] += 1
        if self.on_frame is not None:
            self.on_frame(bytes(msg.get_msgbuf()), True)

    def _send(self, msg: Any) -> bool:
        if not self.transport.connected:
            return False
        if self.signing is not None:
            # pymavlink signs with this and counts up from it; ours follows the clock too,
            # so a restarted companion's frames are never older than its last ones.
            self.mav.signing.timestamp = self.signing.next_timestamp()
        with contextlib.suppress(mavlink.MAVError):
            self.mav.send(msg)
            return True
        return False

    def _mode_params(self, name: str) -> tuple[float, float, float]:
        mode = modes.Mode[name]
        if self.view.flavour == modes.FLAVOUR_PX4:
            custom = modes.custom_mode(mode, modes.FLAVOUR_PX4)
            return (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (custom >> 16) & 0xFF,
                    (custom >> 24) & 0xFF)
        return mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(int(mode)), 0.0

    def _long(self, mav_command: int, params: tuple) -> Callable[[int], bool]:
        return lambda attempt: self._send(self.mav.command_long_encode(
            self.target_system, 1, mav_command, attempt, *params))

    def _encode(self, command: Command) -> tuple[int, Callable[[int], bool], str]:
        """(MAV_CMD, a sender taking the attempt number, slot policy)."""
        px4 = self.view.flavour == modes.FLAVOUR_PX4
        if command.kind == "set_mode":
            if px4 and command.mode == "TAKEOFF":
                # PX4 reads param7 as metres above sea level; NaN keeps position and yaw.
                alt = self.view.alt_amsl_m(command.alt_m)
                return (mavlink.MAV_CMD_NAV_TAKEOFF, self._long(
                    mavlink.MAV_CMD_NAV_TAKEOFF,
                    (math.nan, 0, 0, math.nan, math.nan, math.nan, alt)), "latest")
            return (mavlink.MAV_CMD_DO_SET_MODE, self._long(
                mavlink.MAV_CMD_DO_SET_MODE, (*self._mode_params(command.mode), 0, 0, 0, 0)),
                "latest")
        if command.kind == "speed":
            # speed type 0 = airspeed; throttle -1 = unchanged
            return (mavlink.MAV_CMD_DO_CHANGE_SPEED, self._long(
                mavlink.MAV_CMD_DO_CHANGE_SPEED, (0, command.speed_m_s, -1, 0, 0, 0, 0)),
                "latest")
        if command.kind == "arm":
            return (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, self._long(
                mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0)), "latest")
        if command.kind == "goto":
            lat, lon = self.origin.to_lat_lon_deg(command.target_enu_m)
            x, y = round(float(lat) * 1e7), round(float(lon) * 1e7)
            alt = self.view.alt_amsl_m(command.alt_m)
            # Frame GLOBAL_INT (AMSL): the one PX4 accepts for a reposition, and ArduPlane
            # too. Ground speed default, the autopilot's loiter radius, yaw as is. PX4 needs
            # the CHANGE_MODE bit; ArduPlane would switch to GUIDED from any mode with it, so
            # it goes without and a reposition can never undo a pilot's mode change.
            flags = mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE if px4 else 0
            params = (-1, flags, 0, math.nan if px4 else 0)
            return (mavlink.MAV_CMD_DO_REPOSITION, lambda attempt: self._send(
                self.mav.command_int_encode(
                    self.target_system, 1, mavlink.MAV_FRAME_GLOBAL_INT,
                    mavlink.MAV_CMD_DO_REPOSITION, 0, 0, *params, x, y, alt)), "latest")
        raise ValueError(f"unknown command kind {command.kind!r}")
