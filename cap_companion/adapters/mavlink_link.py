"""The companion's MAVLink link to its autopilot (pymavlink), for asyncio.

What it does for the companion:
  - connects to any pymavlink URL (tcp:HOST:PORT, udpin:..., /dev/ttyAMA0,921600) and
    reconnects when the link drops;
  - listens to the autopilot (component 1 of the target system; other systems and
    components are ignored) and turns its messages into `Telemetry` and `VehicleStatus`;
  - asks for the streams it needs (SET_MESSAGE_INTERVAL) and sends its own HEARTBEAT
    (type ONBOARD_CONTROLLER) when the runtime says so (once per second of vehicle time);
  - sends commands and confirms each with its COMMAND_ACK, retrying a bounded number of
    times, and reports the outcome;
  - hands every frame it reads or writes to `on_frame(bytes, outgoing)` for the log.

Modes use ArduPlane's numbers; for a PX4 autopilot they are mapped as sim_vehicle.modes does
(GUIDED flies as AUTO.LOITER with DO_REPOSITION's CHANGE_MODE bit; takeoff is NAV_TAKEOFF).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink import mavutil

from mavlink_vocab import modes

from ..companion import Command, Telemetry, VehicleStatus
from ..core.grid import GeoOrigin

log = logging.getLogger("cap.mavlink")
mav = mavutil.mavlink

COMPANION_COMPONENT = mav.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
PREARM_BIT = mav.MAV_SYS_STATUS_PREARM_CHECK
ACK_TIMEOUT_S = 0.5  # MAVSDK's default: wall time, the link's round trip does not scale
ACK_RETRIES = 3
LOST_AFTER_S = 3.0  # wall seconds without an autopilot heartbeat (MAVSDK: about 3 s)
RESULT_NAMES = {value: entry.name for value, entry in mav.enums["MAV_RESULT"].items()}


@dataclass
class CommandOutcome:
    command: Command
    mav_command: int
    result: int | None  # MAV_RESULT, None when no ACK came after all retries
    attempts: int

    @property
    def ok(self) -> bool:
        return self.result == mav.MAV_RESULT_ACCEPTED

    @property
    def text(self) -> str:
        if self.result is None:
            return f"no COMMAND_ACK after {self.attempts} attempts"
        return RESULT_NAMES.get(self.result, str(self.result))


class VehicleLink:
    """One autopilot over one pymavlink connection."""

    def __init__(
        self, url: str, target_system: int, origin: GeoOrigin, *, flavour: str = "ardupilot",
        position_rate_hz: float = 2.0, signing_key: bytes | None = None,
        on_frame: Callable[[bytes, bool], None] | None = None,
    ) -> None:
        self.url, self.target_system, self.origin = url, target_system, origin
        self.flavour = flavour
        self.position_rate_hz = position_rate_hz
        self.signing_key = signing_key
        self.on_frame = on_frame
        self.conn: Any = None
        self.status = VehicleStatus()
        self.telemetry: Telemetry | None = None
        self.last_heartbeat_wall = -math.inf
        self.time_boot_s = 0.0
        self._pending: dict[int, asyncio.Future] = {}
        self._telemetry_event = asyncio.Event()
        self._reader_installed = False
        self._tasks: set[asyncio.Task] = set()
        self.counts = {"rx": 0, "tx": 0, "ignored_other_system": 0, "bad_frames": 0,
                       "reconnects": 0, "commands_failed": 0}
        self.home_alt_amsl_m: float | None = None

    # --- connection ----------------------------------------------------------------------

    async def connect(self, timeout_s: float = 60.0) -> None:
        """Open the connection, retrying until it succeeds or the timeout passes."""
        deadline = time.monotonic() + timeout_s
        delay = 0.2
        while True:
            try:
                self._open()
                return
            except OSError as exc:
                if time.monotonic() > deadline:
                    raise ConnectionError(f"cannot reach the autopilot at {self.url}: "
                                          f"{exc}") from exc
                log.warning("autopilot at %s not reachable yet (%s); retrying", self.url, exc)
                await asyncio.sleep(delay)
                delay = min(delay * 2, 0.5)

    def _open(self) -> None:
        self.conn = mavutil.mavlink_connection(
            self.url, source_system=self.target_system, source_component=COMPANION_COMPONENT,
            autoreconnect=True, dialect="ardupilotmega")
        self.conn.mav.set_send_callback(self._sent)
        self.conn.mav.robust_parsing = True
        if self.signing_key is not None:
            self.conn.setup_signing(self.signing_key[:32].ljust(32, b"\0"), sign_outgoing=True)
        loop = asyncio.get_running_loop()
        fd = self._fd()
        if fd is not None:
            loop.add_reader(fd, self._readable)
            self._reader_installed = True
        else:
            self._tasks.add(loop.create_task(self._poll()))

    def _fd(self) -> int | None:
        port = getattr(self.conn, "port", None)
        try:
            return port.fileno() if port is not None else None
        except (OSError, ValueError, AttributeError):
            return None

    async def close(self) -> None:
        if self.conn is None:
            return
        fd = self._fd()
        if self._reader_installed and fd is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(fd)
        with contextlib.suppress(Exception):
            self.conn.close()
        self.conn = None

    # --- receiving -----------------------------------------------------------------------

    async def _poll(self) -> None:
        while self.conn is not None:
            self._readable()
            await asyncio.sleep(0.002)

    def _readable(self) -> None:
        conn = self.conn
        if conn is None:
            return
        for _ in range(500):  # bound the time one wake-up holds the loop
            try:
                msg = conn.recv_msg()
            except (ConnectionError, OSError) as exc:
                self._lost_socket(exc)
                return
            if msg is None:
                return
            self._handle(msg)

    def _lost_socket(self, exc: Exception) -> None:
        self.counts["reconnects"] += 1
        log.warning("link to %s failed (%s); reconnecting", self.url, exc)
        fd = self._fd()
        if self._reader_installed and fd is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(fd)
            self._reader_installed = False
        self._tasks.add(asyncio.get_running_loop().create_task(self._reopen()))

    async def _reopen(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.close()
        self.conn = None
        await self.connect(timeout_s=3600.0)
        self.request_streams()

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counts["bad_frames"] += 1
            return
        if self.on_frame is not None:
            self.on_frame(bytes(msg.get_msgbuf()), False)
        self.counts["rx"] += 1
        if msg.get_srcSystem() != self.target_system or msg.get_srcComponent() != 1:
            self.counts["ignored_other_system"] += 1
            return
        handler = getattr(self, f"_on_{kind}", None)
        if handler is not None:
            handler(msg)

    def _on_HEARTBEAT(self, msg: Any) -> None:  # noqa: N802 - MAVLink message name
        if msg.type in (mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER):
            return
        first = not self.status.connected
        self.last_heartbeat_wall = time.monotonic()
        armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        if self.flavour == "px4" or msg.autopilot == mav.MAV_AUTOPILOT_PX4:
            mode, _ = modes.decode_px4_custom(msg.custom_mode)
        else:
            mode, _ = modes.decode_ardupilot(msg.custom_mode)
        fixed_wing = msg.type == mav.MAV_TYPE_FIXED_WING and msg.autopilot in (
            mav.MAV_AUTOPILOT_ARDUPILOTMEGA, mav.MAV_AUTOPILOT_PX4)
        self.status = VehicleStatus(connected=True, mode=mode.name if mode else
                                    f"MODE{msg.custom_mode}", armed=armed,
                                    prearm_ok=self.status.prearm_ok,
                                    fixed_wing_autopilot=fixed_wing)
        if first:
            log.info("autopilot %d connected (type %d, autopilot %d, mode %s)",
                     self.target_system, msg.type, msg.autopilot, self.status.mode)
            self.request_streams()

    def _on_SYS_STATUS(self, msg: Any) -> None:  # noqa: N802
        present = msg.onboard_control_sensors_present & PREARM_BIT
        healthy = msg.onboard_control_sensors_health & PREARM_BIT
        self.status = dataclasses.replace(self.status, prearm_ok=bool(healthy) or not present)

    def _on_GLOBAL_POSITION_INT(self, msg: Any) -> None:  # noqa: N802
        self.time_boot_s = msg.time_boot_ms / 1000.0
        e, n = self.origin.to_enu_m(msg.lat / 1e7, msg.lon / 1e7)
        self.telemetry = Telemetry(
            t_s=self.time_boot_s, pos_enu_m=(float(e), float(n)),
            alt_m=msg.relative_alt / 1000.0,
            # NED cm/s: vy is east, vx is north.
            vel_enu_m_s=(msg.vy / 100.0, msg.vx / 100.0),
        )
        self._telemetry_event.set()

    def _on_COMMAND_ACK(self, msg: Any) -> None:  # noqa: N802
        fut = self._pending.get(msg.command)
        if fut is not None and not fut.done():
            fut.set_result(msg.result)

    def _on_HOME_POSITION(self, msg: Any) -> None:  # noqa: N802
        self.home_alt_amsl_m = msg.altitude / 1000.0

    async def next_telemetry(self) -> Telemetry:
        """Wait for the next GLOBAL_POSITION_INT."""
        self._telemetry_event.clear()
        await self._telemetry_event.wait()
        assert self.telemetry is not None
        return self.telemetry

    def current_status(self) -> VehicleStatus:
        """Status, with `connected` dropping when heartbeats stop."""
        if time.monotonic() - self.last_heartbeat_wall > LOST_AFTER_S:
            if self.status.connected:
                log.warning("autopilot %d stopped answering (no heartbeat for %.0f s)",
                            self.target_system, LOST_AFTER_S)
            self.status = dataclasses.replace(self.status, connected=False)
        return self.status

    # --- sending -------------------------------------------------------------------------

    def _sent(self, msg: Any, *args: Any, **kwargs: Any) -> None:
        self.counts["tx"] += 1
        if self.on_frame is not None:
            self.on_frame(bytes(msg.get_msgbuf()), True)

    def _send(self, fn: str, *args: Any) -> None:
        if self.conn is None:
            return
        try:
            getattr(self.conn.mav, fn)(*args)
        except (ConnectionError, OSError) as exc:
            self._lost_socket(exc)

    def heartbeat(self) -> None:
        self._send("heartbeat_send", mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                   0, 0, mav.MAV_STATE_ACTIVE)

    def request_streams(self) -> None:
        """Position at the companion's rate, status and time at 1 Hz (vehicle time), and
        nothing it does not read: at a simulator's speedup every message costs N companions
        real CPU."""
        wanted = {
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1e6 / self.position_rate_hz,
            mav.MAVLINK_MSG_ID_SYS_STATUS: 1e6,
            mav.MAVLINK_MSG_ID_SYSTEM_TIME: 1e6,
        }
        for unused in ("GPS_RAW_INT", "ATTITUDE", "VFR_HUD", "EXTENDED_SYS_STATE",
                       "MISSION_CURRENT", "FENCE_STATUS", "HOME_POSITION"):
            wanted[getattr(mav, f"MAVLINK_MSG_ID_{unused}")] = -1  # -1: stop sending it
        for msg_id, interval_us in wanted.items():
            self._send("command_long_send", self.target_system, 1,
                       mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval_us, 0, 0, 0, 0, 0)
        self._send("command_long_send", self.target_system, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                   mav.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)

    def _mode_params(self, name: str) -> tuple[float, float, float]:
        mode = modes.Mode[name]
        if self.flavour == "px4":
            custom = modes.custom_mode(mode, "px4")
            return (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (custom >> 16) & 0xFF,
                    (custom >> 24) & 0xFF)
        return mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(int(mode)), 0.0

    async def execute(self, command: Command) -> CommandOutcome:
        """Send a command and wait for its ACK, retrying; never raises for a refusal."""
        if command.kind == "set_mode":
            if self.flavour == "px4" and command.mode == "TAKEOFF":
                return await self._command_long(
                    command, mav.MAV_CMD_NAV_TAKEOFF,
                    (math.nan, 0, 0, math.nan, math.nan, math.nan, command.alt_m))
            return await self._command_long(command, mav.MAV_CMD_DO_SET_MODE,
                                            (*self._mode_params(command.mode), 0, 0, 0, 0))
        if command.kind == "speed":
            # speed type 0 = airspeed; throttle -1 = unchanged
            return await self._command_long(command, mav.MAV_CMD_DO_CHANGE_SPEED,
                                            (0, command.speed_m_s, -1, 0, 0, 0, 0))
        if command.kind == "arm":
            return await self._command_long(command, mav.MAV_CMD_COMPONENT_ARM_DISARM,
                                            (1, 0, 0, 0, 0, 0, 0))
        if command.kind == "goto":
            lat, lon = self.origin.to_lat_lon_deg(command.target_enu_m)
            return await self._command_int(
                command, mav.MAV_CMD_DO_REPOSITION, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                # ground speed default, CHANGE_MODE bit, default loiter radius, yaw unchanged
                (-1, mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan),
                round(float(lat) * 1e7), round(float(lon) * 1e7), command.alt_m)
        raise ValueError(f"unknown command kind {command.kind!r}")

    async def _await_ack(self, command: Command, mav_command: int,
                         send: Callable[[int], None]) -> CommandOutcome:
        loop = asyncio.get_running_loop()
        result = None
        attempt = 0
        for attempt in range(1, ACK_RETRIES + 1):
            fut = loop.create_future()
            self._pending[mav_command] = fut
            send(attempt - 1)
            try:
                result = await asyncio.wait_for(fut, ACK_TIMEOUT_S)
                break
            except TimeoutError:
                continue
            finally:
                if self._pending.get(mav_command) is fut:
                    del self._pending[mav_command]
        outcome = CommandOutcome(command, mav_command, result, attempt)
        if not outcome.ok:
            self.counts["commands_failed"] += 1
        return outcome

    async def _command_long(self, command: Command, mav_command: int,
                            params: tuple) -> CommandOutcome:
        def send(confirmation: int) -> None:
            self._send("command_long_send", self.target_system, 1, mav_command, confirmation,
                       *params)
        return await self._await_ack(command, mav_command, send)

    async def _command_int(self, command: Command, mav_command: int, frame: int,
                           params: tuple, x: int, y: int, z: float) -> CommandOutcome:
        def send(_: int) -> None:
            self._send("command_int_send", self.target_system, 1, frame, mav_command, 0, 0,
                       *params, x, y, z)
        return await self._await_ack(command, mav_command, send)
