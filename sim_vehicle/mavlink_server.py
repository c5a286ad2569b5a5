"""MAVLink endpoints for N simulated vehicles sharing one simulated clock.

Vehicle i of a process started with --instance I has system id I+i+1, component 1, and
listens on TCP 127.0.0.1:5760+10*(I+i) (SERIAL0), 5762+10*(I+i) (SERIAL1) and 5763+10*(I+i)
(SERIAL2), ArduPilot SITL's layout; any number of clients may connect to a port. Optional UDP
endpoints (`--out`: send to an address, or listen on one) and, for the PX4 flavour, PX4 SITL's
UDP links. Every link (TCP client or UDP endpoint) has its own stream schedule, as ArduPilot
keeps stream rates per channel.

One thread, one `selectors` loop: physics ticks are paced by `SimClock`, sockets are
serviced in between, outgoing bytes are coalesced and flushed every few milliseconds of wall
time. Nothing a client sends can stop the loop: garbage bytes, messages for other systems,
unsigned traffic when signing is on and bad parameters are counted, logged with the reason
and dropped; an exception in a handler is logged and the message skipped.
"""

from __future__ import annotations

import contextlib
import logging
import math
import selectors
import socket
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT
from mavlink_vocab.ports import (
    BASE_PORT,
    SERIAL_PORT_OFFSETS,
    px4_gcs_ports,
    px4_onboard_ports,
    serial_tcp_port,
    tcp_port,
)
from mavlink_vocab.signing import SigningState
from swarm_shared.geo import GeoOrigin

from .autopilot import Autopilot, Event, FenceBox, Severity
from .clock import SimClock
from .pacing import Pacer
from .params import ParamTable
from .protocol import Protocol
from .recorder import SimRecorder
from .routing import Router, targets
from .telemetry import StreamSchedule, TelemetryEncoder
from .wire import Framer

MAX_OUT_BYTES = 1 << 20  # a client that stops reading loses telemetry, never the sim
FLUSH_WALL_S = 0.004
NOTE_REPEAT_WALL_S = 10.0
MAX_TICKS_PER_LOOP = 8  # when behind, still look at the sockets this often
LAG_REPORT_WALL_S = 3.0
# /sim/clock samples: at speedup 20 one wall second is 20 simulated ones, too coarse to
# place a companion's host-clock stamps in simulated time while the pace is uneven.
CLOCK_SAMPLE_WALL_S = 0.1
# Simulated seconds a vehicle is silent when it reboots (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN):
# ArduPilot waits 200 ms after its ACK, then restarts (SITL re-executes itself, a board runs
# its bootloader first).
REBOOT_DOWN_S = 1.0
# Wall seconds a rebooting vehicle's TCP client gets to take what was queued for it (the
# reboot's ACK last) before the connection is closed: ArduPilot's 200 ms before it restarts.
REBOOT_CLOSE_WALL_S = 0.2

log = logging.getLogger("sim-vehicle")


def _warm_up_kernels() -> None:
    """Load the compiled guidance, dynamics and battery loops before the clock starts:
    loading them on the first tick would cost the clock a stall (simulated seconds of lag at
    speedup)."""
    from . import battery, dynamics, guidance

    state = dynamics.initial_state(np.zeros((1, 2)), 0.0, 20.0, 100.0)
    airframe, params = dynamics.AirframeParams(), guidance.GuidanceParams()
    guidance.waypoint_accel(state, np.zeros((1, 2)), np.ones((1, 2)), params, airframe)
    guidance.loiter_accel(state, np.ones((1, 2)), 60.0, 1.0, params, airframe)
    guidance.bank_from_accel(np.zeros(1), airframe)
    dynamics.step(state, dynamics.VehicleCommand(np.zeros(1), np.full(1, 20.0),
                                                 np.full(1, 100.0)), 0.05, airframe)
    one = np.ones(1)
    battery.step_packs(np.ones(1, dtype=bool), one, one, one, one, one, 0.05, np.zeros(1),
                       np.zeros(1), np.zeros(1), np.zeros(1))
    battery.state_of_charge(one, one)


@dataclass(frozen=True)
class Fence:
    origin_lat_deg: float
    origin_lon_deg: float
    width_m: float
    height_m: float
    margin_m: float


UDP_OUT = "udpout"  # send to HOST:PORT from an ephemeral port, accept replies (udp: too)
UDP_IN = "udpin"  # listen on HOST:PORT, send to whoever sent last
UDP_MODES = (UDP_OUT, UDP_IN)


@dataclass(frozen=True)
class UdpEndpoint:
    """One `--out`: mode udpout (`udp:`/`udpout:HOST:PORT`) or udpin (`udpin:HOST:PORT`).
    Vehicle i of the process uses PORT + i for udpin (one socket cannot serve two systems),
    and sends to PORT itself for udpout (as several ArduPilot SITLs sending to one GCS)."""

    mode: str
    host: str
    port: int

    def url(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


@dataclass(frozen=True)
class SimConfig:
    count: int = 1
    instance: int = 0
    speedup: float = 1.0
    homes: tuple[tuple[float, float, float], ...] = ((48.0, 2.0, 100.0),)
    spacing_m: float = 30.0
    heading_deg: float = 0.0
    flavour: str = FLAVOUR_ARDUPILOT
    signing_key: bytes | None = None
    # Where the signing state (our timestamp, the last timestamp per sender) is kept across
    # restarts; None: for this process's life only.
    signing_state: str | None = None
    rate_hz: float = 20.0
    bind_host: str = "127.0.0.1"
    base_port: int = BASE_PORT
    outs: tuple[UdpEndpoint | tuple[str, int], ...] = ()  # (host, port) = udpout
    serials: int = len(SERIAL_PORT_OFFSETS)  # TCP ports per vehicle: SERIAL0 .. SERIALn-1
    px4_udp: bool = False  # PX4 SITL's GCS and onboard UDP links for every vehicle
    fence: Fence | None = None
    log_dir: str | None = None
    truth_hz: float = 2.0
    duration_s: float = math.inf
    boot_s: float = 3.0
    params: dict[str, float] = field(default_factory=dict)
    # Pacing (sim_vehicle/pacing.py): hold the clock while a client that answers TIMESYNC
    # is more than this many simulated seconds behind. None: run at the speedup regardless.
    pace_max_lag_s: float | None = None
    # ArduPilot SITL's "tcp:0:wait": the clock stands at zero until every vehicle's SERIAL0
    # has had a client, so that client sees the boot from its first state.
    wait_for_client: bool = False
    # UTC (Unix s) at simulated time 0, which SYSTEM_TIME counts on from (SITL's
    # --start-time); None: the wall clock when the server is made.
    start_time_unix_s: float | None = None

    def sysid(self, i: int) -> int:
        return self.instance + i + 1

    def port(self, i: int) -> int:
        """SERIAL0's TCP port of vehicle i."""
        return tcp_port(self.instance, i, self.base_port)

    def serial_port(self, i: int, serial: int) -> int:
        return serial_tcp_port(self.instance, i, serial, self.base_port)

    def udp_endpoints(self) -> tuple[UdpEndpoint, ...]:
        return tuple(o if isinstance(o, UdpEndpoint) else UdpEndpoint(UDP_OUT, *o)
                     for o in self.outs)


class Link:
    """One peer of one vehicle, a MAVLink channel: an accepted TCP client or a UDP endpoint.

    A UDP link sends to `udp_addr`; with `follow_sender` the address becomes whoever sent
    last (udpin, and PX4's links once a client has spoken), and until someone has, a udpin
    link drops its telemetry."""

    def __init__(self, vehicle: int, sock: socket.socket, peer: str, sysid: int,
                 signing: SigningState | None, udp_addr: tuple[str, int] | None = None,
                 udp: bool = False, follow_sender: bool = False) -> None:
        self.vehicle = vehicle
        self.sock = sock
        self.peer = peer
        self.udp = udp or udp_addr is not None
        self.udp_addr = udp_addr
        self.follow_sender = follow_sender
        self.parser = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser.robust_parsing = True  # bad bytes become BAD_DATA instead of exceptions
        if signing is not None:
            # Every link checks against the process's one signing state, so a frame captured
            # on one connection is a replay on any other.
            signing.attach(self.parser)
        self.channel: object = self  # the MAVLink channel: a TCP client's is its serial port
        self.out = bytearray()
        self.frames: list[bytes] = []  # UDP keeps message boundaries
        self.dropped_bytes = 0
        self.writing = False
        self.closed = False
        self.close_at_wall_s = math.inf  # a reboot closes it once flushed, or at this time

    def queue(self, data: bytes) -> bool:
        if self.closed:
            return False
        if self.udp:
            if self.udp_addr is None:
                return False  # udpin: nobody to send to yet
            self.frames.append(data)
            return True
        if len(self.out) > MAX_OUT_BYTES:
            self.dropped_bytes += len(data)
            return False
        self.out += data
        return True

    @property
    def pending(self) -> bool:
        return bool(self.out) or bool(self.frames)


class SimServer:
    """The simulator process: autopilot, clock, sockets and the optional sim.mcap."""

    def __init__(self, cfg: SimConfig, recorder: SimRecorder | None = None) -> None:
        self.cfg = cfg
        n = cfg.count
        self.sysids = [cfg.sysid(i) for i in range(n)]
        lat0, lon0, alt0 = cfg.homes[0]
        fence_box = None
        if cfg.fence is not None:
            geo = GeoOrigin(cfg.fence.origin_lat_deg, cfg.fence.origin_lon_deg, alt0)
            fence_box = FenceBox(0.0, 0.0, cfg.fence.width_m, cfg.fence.height_m)
        else:
            geo = GeoOrigin(lat0, lon0, alt0)
        homes_enu, home_alts = self._homes(cfg, geo)
        defaults = {"SIM_SPEEDUP": cfg.speedup}
        if cfg.fence is not None:
            defaults.update(FENCE_ENABLE=1, FENCE_MARGIN=cfg.fence.margin_m)
        defaults.update(cfg.params)
        # FENCE_ENABLE may be set without a rectangle: a fence can be uploaded (until then
        # there is nothing to check, as on ArduPilot with no fence loaded).
        self.params = ParamTable(n, defaults, sysids=self.sysids, flavour=cfg.flavour)
        self.ap = Autopilot(self.params, geo, homes_enu, home_alts,
                            math.radians(cfg.heading_deg), fence=fence_box,
                            flavour=cfg.flavour, boot_s=cfg.boot_s)
        # One signing state for the process (simplified: ArduPilot keeps one per vehicle,
        # shared by its channels): one timestamp for what every vehicle sends and accepts,
        # one table of the senders' last timestamps.
        self.signing = (SigningState(cfg.signing_key, cfg.signing_state)
                        if cfg.signing_key is not None else None)
        self.framers = [Framer(sid, 1, self.signing) for sid in self.sysids]
        self.schedule = StreamSchedule(self.ap)
        self.epoch_unix_s = (time.time() if cfg.start_time_unix_s is None
                             else cfg.start_time_unix_s)
        self.telemetry = TelemetryEncoder(self.ap, self.framers, cfg.flavour, self.epoch_unix_s)
        self.protocol = Protocol(self.ap, self.schedule, self.telemetry, self.framers, self,
                                 cfg.flavour, self.sysids)
        self.recorder = recorder
        self.links: list[list[Link]] = [[] for _ in range(n)]
        self.routers = [Router(sid, cfg.flavour) for sid in self.sysids]
        self.selector = selectors.DefaultSelector()
        self.listeners: list[socket.socket] = []
        self._notes: dict[str, tuple[float, int]] = {}
        self.stats = {"garbage_bytes": 0, "wrong_target": 0, "signing_rejected": 0,
                      "handler_errors": 0, "commands": 0, "pack_errors": 0,
                      "forwarded": 0}
        self._stop = False
        self._last_flush = 0.0
        self.clock: SimClock | None = None
        # Vehicles whose SERIAL0 has had a client since their last boot (the first-boot
        # clock start counts them; a reboot takes its vehicle out).
        self._serial0_clients: set[int] = set()
        # Rebooted vehicles that boot only once a client is on their SERIAL0 again (as SITL,
        # with the clock waiting for clients), and the earliest time they may.
        self._boot_waits: dict[int, float] = {}
        self._was_down = np.zeros(n, dtype=bool)
        self.pacer = Pacer(cfg.pace_max_lag_s) if cfg.pace_max_lag_s is not None else None
        self._holder: Link | None = None

    @staticmethod
    def _homes(cfg: SimConfig, geo: GeoOrigin) -> tuple[np.ndarray, np.ndarray]:
        if len(cfg.homes) == cfg.count:
            lat = np.array([h[0] for h in cfg.homes])
            lon = np.array([h[1] for h in cfg.homes])
            return geo.to_enu_m(lat, lon), np.array([h[2] for h in cfg.homes], dtype=float)
        # One home for all: a line across the takeoff direction, spacing_m apart.
        lat0, lon0, alt0 = cfg.homes[0]
        base = geo.to_enu_m(np.array(lat0), np.array(lon0))
        heading = math.radians(cfg.heading_deg)
        right = np.array([math.cos(heading), -math.sin(heading)])
        offsets = np.arange(cfg.count)[:, None] * cfg.spacing_m * right[None, :]
        return base[None, :] + offsets, np.full(cfg.count, float(alt0))

    # --- Sink interface used by Protocol ----------------------------------------------------

    def send(self, link: Link, frame: bytes) -> None:
        if not self.ap.is_down(link.vehicle):
            link.queue(frame)

    def broadcast(self, vehicle: int, frame: bytes) -> None:
        if self.ap.is_down(vehicle):
            return
        for link in self.links[vehicle]:
            link.queue(frame)

    def reboot(self, vehicle: int) -> None:
        """Vehicle `vehicle` restarts its autopilot (the COMMAND_ACK already queued): what it
        has queued goes out, its TCP clients are disconnected (SITL re-executes itself, which
        closes them), its UDP links stay open but silent, and every link and serial port
        starts again from the stream rates of its parameters. It boots REBOOT_DOWN_S later;
        with the clock waiting for clients, not before a client is on its SERIAL0 again."""
        for link in list(self.links[vehicle]):
            self._flush(link)
            if link.udp:
                self.protocol.drop_link(link)
                if self.pacer is not None:
                    self.pacer.forget(link)
            else:  # closed by _flush_all once it has taken the ACK
                link.close_at_wall_s = time.monotonic() + REBOOT_CLOSE_WALL_S
        self.schedule.reset_vehicle(vehicle)
        self.routers[vehicle].reset()
        ready_s = self.ap.t_s + REBOOT_DOWN_S
        if self.cfg.wait_for_client:
            self._serial0_clients.discard(vehicle)
            self._boot_waits[vehicle] = ready_s
            self.ap.reboot(vehicle, math.inf)
        else:
            self.ap.reboot(vehicle, ready_s)
        self.telemetry.invalidate()
        self._was_down[vehicle] = True
        self.note(vehicle, "info", "rebooting (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)")
        if self.recorder is not None:
            self.recorder.event(Event(self.ap.t_s, vehicle, "reboot", "Rebooting",
                                      Severity.INFO, False, {}))

    def note(self, vehicle: int, level: str, text: str, key: str | None = None) -> None:
        """A log line about vehicle `vehicle`; with a key, repeats are summarised."""
        line = f"vehicle {self.sysids[vehicle]}: {text}"
        if key is not None:
            now = time.monotonic()
            last, suppressed = self._notes.get(key, (-math.inf, 0))
            if now - last < NOTE_REPEAT_WALL_S:
                self._notes[key] = (last, suppressed + 1)
                return
            if suppressed:
                line += f" ({suppressed} more like this in the last {NOTE_REPEAT_WALL_S:.0f} s)"
            self._notes[key] = (now, 0)
        self._log(level, line)

    def record(self, vehicle: int, kind: str, data: dict) -> None:
        if kind == "command":
            self.stats["commands"] += 1
            if log.isEnabledFor(logging.DEBUG):
                log.debug("vehicle %d: %s %s -> %s %s", self.sysids[vehicle], data["msg"],
                          data["name"], data["result_name"], data.get("params"))
        if self.recorder is not None:
            self.recorder.command(self.ap.t_s, vehicle, kind, data)

    def timesync_reply(self, link: Link, ts1_ns: int) -> None:
        # Our requests carry the vehicle's boot clock. An echo ahead of it answers a request
        # of a boot before a reboot, which pacing has forgotten.
        if self.pacer is not None and ts1_ns <= self.ap.boot_ns(link.vehicle):
            self.pacer.answered(link, ts1_ns / 1e9 + self.ap.booted_at_s[link.vehicle])

    def _log(self, level: str, line: str) -> None:
        getattr(log, level if level != "fatal" else "critical")(line)
        if self.recorder is not None:
            self.recorder.log_line(self.ap.t_s, level, line)

    # --- sockets ----------------------------------------------------------------------------

    def open(self) -> None:
        """Bind every vehicle's TCP ports and UDP endpoints; raises OSError naming the port."""
        cfg = self.cfg
        try:
            for i, sid in enumerate(self.sysids):
                for serial in range(cfg.serials):
                    self._listen(i, sid, serial)
                for ep in cfg.udp_endpoints():
                    if ep.mode == UDP_IN:
                        self._udp_link(i, sid, f"udpin:{ep.host}:{ep.port + i}",
                                       (ep.host, ep.port + i), None, follow_sender=True)
                    else:
                        self._udp_link(i, sid, f"udpout:{ep.host}:{ep.port}", ("0.0.0.0", 0),
                                       (ep.host, ep.port), follow_sender=False)
                if cfg.px4_udp:
                    n_local, n_remote = px4_onboard_ports(cfg.instance, i)
                    g_local, g_remote = px4_gcs_ports(cfg.instance, i)
                    host = "127.0.0.1"
                    self._udp_link(i, sid, f"px4-onboard udp {n_local}->{n_remote}",
                                   (cfg.bind_host, n_local), (host, n_remote),
                                   follow_sender=True)
                    self._udp_link(i, sid, f"px4-gcs udp {g_local}->{g_remote}",
                                   (cfg.bind_host, g_local), (host, g_remote),
                                   follow_sender=True)
        except OSError:
            self.close()
            raise

    def _listen(self, i: int, sid: int, serial: int) -> None:
        port = self.cfg.serial_port(i, serial)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.cfg.bind_host, port))
        except OSError as exc:
            sock.close()
            raise OSError(f"cannot listen on {self.cfg.bind_host}:{port} (SERIAL{serial}) "
                          f"for system id {sid}: {exc.strerror or exc}") from exc
        sock.listen(8)
        sock.setblocking(False)
        self.listeners.append(sock)
        self.selector.register(sock, selectors.EVENT_READ, ("listen", (i, serial)))

    def _udp_link(self, i: int, sid: int, name: str, local: tuple[str, int],
                  remote: tuple[str, int] | None, follow_sender: bool) -> None:
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.setblocking(False)
        try:
            udp.bind(local)
        except OSError as exc:
            udp.close()
            raise OSError(f"cannot bind UDP {local[0]}:{local[1]} ({name}) for system id "
                          f"{sid}: {exc.strerror or exc}") from exc
        link = Link(i, udp, name, sid, self.signing, remote, udp=True,
                    follow_sender=follow_sender)
        self.links[i].append(link)
        self.schedule.open(link, i)
        self.selector.register(udp, selectors.EVENT_READ, ("link", link))

    def _accept(self, where: tuple[int, int], listener: socket.socket) -> None:
        vehicle, serial = where
        try:
            sock, addr = listener.accept()
        except OSError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        link = Link(vehicle, sock, f"{addr[0]}:{addr[1]}", self.sysids[vehicle],
                    self.signing)
        link.channel = ("SERIAL", serial)
        self.links[vehicle].append(link)
        # Its own stream rates, from those the last client on this port set (as ArduPilot
        # keeps them per serial port), else from the defaults.
        self.schedule.open(link, vehicle, channel=(vehicle, serial))
        self.selector.register(sock, selectors.EVENT_READ, ("link", link))
        self.note(vehicle, "info", f"client {link.peer} connected on SERIAL{serial}")
        if serial == 0:
            self._serial0_clients.add(vehicle)
            self._start_clock_once_connected()
            if vehicle in self._boot_waits:
                self.ap.boot_at(vehicle, self._boot_waits.pop(vehicle))
                self.telemetry.invalidate()  # it may boot now, before the next step
        # Greet at once so a client's wait_heartbeat does not wait for the next second.
        self.send(link, self.telemetry.pack("HEARTBEAT", vehicle))

    def _start_clock_once_connected(self) -> None:
        clock = self.clock
        if clock is not None and clock.waiting and len(self._serial0_clients) == self.cfg.count:
            clock.start(time.monotonic())
            self._log("info", "every SERIAL0 has a client: the clock starts")

    def _close_link(self, link: Link, why: str) -> None:
        if link.closed:
            return
        link.closed = True
        with contextlib.suppress(KeyError, ValueError):
            self.selector.unregister(link.sock)
        link.sock.close()
        if link in self.links[link.vehicle]:
            self.links[link.vehicle].remove(link)
        self.protocol.drop_link(link)
        self.routers[link.vehicle].forget_link(link)
        self.schedule.close(link)
        if self.pacer is not None:
            self.pacer.forget(link)
        self.note(link.vehicle, "info", f"client {link.peer} {why}")

    def _read(self, link: Link, wall_s: float) -> None:
        try:
            if link.udp:
                data, addr = link.sock.recvfrom(65536)
                if link.follow_sender and addr != link.udp_addr:
                    link.udp_addr = addr  # answer whoever spoke last, as PX4 and udpin do
                    self.note(link.vehicle, "info", f"{link.peer}: client {addr[0]}:"
                              f"{addr[1]}", key=f"udp-peer-{id(link)}")
            else:
                data = link.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            if link.udp:
                return  # e.g. ICMP port unreachable: nobody listens on the --out yet
            self._close_link(link, f"dropped ({exc.strerror or exc})")
            return
        if not data:
            self._close_link(link, "disconnected")
            return
        try:
            messages = link.parser.parse_buffer(data) or []
        except Exception as exc:  # pymavlink should not raise with robust parsing; be safe
            self.stats["garbage_bytes"] += len(data)
            self.note(link.vehicle, "warning", f"unparsable bytes from {link.peer}: {exc}",
                      key=f"parse-{id(link)}")
            link.parser.buf = bytearray()
            link.parser.buf_index = 0
            return
        for msg in messages:
            self._dispatch(link, msg, wall_s)

    def _dispatch(self, link: Link, msg: mavlink.MAVLink_message, wall_s: float) -> None:
        i = link.vehicle
        if self.ap.is_down(i):
            return  # rebooting: nothing runs to hear it
        sysid = self.sysids[i]
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._bad_data(link, msg)
            return
        if msg.get_srcSystem() == sysid and msg.get_srcComponent() == 1:
            return  # our own traffic echoed back (a UDP loop)
        routed = self.routers[i].route(link, msg, self.links[i])
        if routed.forward_to:
            frame = msg.get_msgbuf()  # as received: sequence and signature kept
            for out in routed.forward_to:
                out.queue(frame)
            self.stats["forwarded"] += len(routed.forward_to)
        if not routed.handle_here:
            if not routed.forward_to:
                self._unrouted(link, msg)
            return
        try:
            self.protocol.handle(i, link, msg, wall_s)
        except Exception as exc:
            self.stats["handler_errors"] += 1
            log.exception("vehicle %d: error handling %s from %s", sysid, mtype, link.peer)
            self.note(i, "error", f"{mtype} from {link.peer} dropped: "
                      f"{type(exc).__name__}: {exc}", key=f"error-{i}-{mtype}")

    def _unrouted(self, link: Link, msg: mavlink.MAVLink_message) -> None:
        """A message for a system or component that nobody on this vehicle's links is."""
        i, mtype = link.vehicle, msg.get_type()
        target, component = targets(msg)
        if target not in (0, self.sysids[i]):
            self.stats["wrong_target"] += 1
            self.note(i, "warning", f"ignored {mtype} for system {target} from {link.peer} "
                      f"(this port serves system {self.sysids[i]}, and no other link has "
                      f"heard it)", key=f"target-{i}-{target}")
            return
        self.note(i, "info", f"ignored {mtype} for component {component} from {link.peer} "
                  f"(only the autopilot, 1, is simulated, and no other link has heard it)",
                  key=f"component-{i}-{component}")

    def _bad_data(self, link: Link, msg: mavlink.MAVLink_message) -> None:
        i = link.vehicle
        raw = bytes(msg.data)
        if msg.reason == "Invalid signature":
            self.stats["signing_rejected"] += 1
            signed = len(raw) > 2 and raw[0] == 0xFD and raw[2] & 0x01
            msg_id = (raw[7] | raw[8] << 8 | raw[9] << 16) if len(raw) >= 10 and \
                raw[0] == 0xFD else (raw[5] if len(raw) > 5 else -1)
            name = mavlink.mavlink_map[msg_id].msgname if msg_id in mavlink.mavlink_map \
                else str(msg_id)
            kind = "badly signed" if signed else "unsigned"
            why = f" ({self.signing.last_refusal})" if signed and self.signing else ""
            self.note(i, "warning", f"dropped {kind} {name}{why} from {link.peer}: signing "
                      f"is on ({self.stats['signing_rejected']} rejected so far)",
                      key=f"signing-{i}-{kind}-{name}")
            return
        self.stats["garbage_bytes"] += len(raw)
        self.note(i, "warning", f"{len(raw)} bytes from {link.peer} are not MAVLink "
                  f"({msg.reason}); skipped", key=f"garbage-{id(link)}")

    def _flush(self, link: Link) -> None:
        if link.closed:
            return
        if link.udp:
            self._flush_udp(link)
            return
        try:
            sent = link.sock.send(link.out)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError as exc:
            self._close_link(link, f"dropped ({exc.strerror or exc})")
            return
        del link.out[:sent]
        want_write = bool(link.out)
        if want_write != link.writing:
            link.writing = want_write
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
            self.selector.modify(link.sock, events, ("link", link))

    def _flush_udp(self, link: Link) -> None:
        datagram = bytearray()
        frames, link.frames = link.frames, []
        for frame in frames:
            if datagram and len(datagram) + len(frame) > 1200:
                self._sendto(link, bytes(datagram))
                datagram = bytearray()
            datagram += frame
        if datagram:
            self._sendto(link, bytes(datagram))

    def _sendto(self, link: Link, data: bytes) -> None:
        try:
            link.sock.sendto(data, link.udp_addr)
        except OSError:
            link.dropped_bytes += len(data)  # nobody listening yet, or a full buffer

    def _flush_all(self) -> None:
        now = time.monotonic()
        for links in self.links:
            for link in list(links):
                if link.pending:
                    self._flush(link)
                if link.close_at_wall_s < math.inf and not link.closed and (
                        not link.pending or now >= link.close_at_wall_s):
                    self._close_link(link, "disconnected: the autopilot reboots")
                    continue
                if link.dropped_bytes and not link.udp:
                    self.note(link.vehicle, "warning", f"client {link.peer} is not reading: "
                              f"{link.dropped_bytes} bytes of telemetry dropped",
                              key=f"slow-{id(link)}")
                    link.dropped_bytes = 0

    # --- the simulation ---------------------------------------------------------------------

    def _tick(self, wall_s: float) -> None:
        ap = self.ap
        ap.step(self.clock.step_s, wall_s)
        for event in ap.drain_events():
            self._publish_event(event)
        down = ap.down
        if self._was_down.any():
            for i in np.flatnonzero(self._was_down & ~down):
                self.note(int(i), "info", "booted again")
            self._was_down = down.copy()
        schedule = self.schedule
        due = schedule.due(ap.t_s)
        if self._was_down.any():
            due[:, down[schedule.vehicle[:due.shape[1]]]] = False
        if due.size:
            links = schedule.links
            for slot, data in self.telemetry.encode_links(due, schedule.vehicle,
                                                          schedule.shared).items():
                links[slot].queue(data)
        for i, name, error in self.telemetry.drain_faults():
            self.stats["pack_errors"] += 1
            self.note(i, "error", f"{name} not sent: {error}", key=f"pack-{i}-{name}")
        if self.recorder is not None:
            self.recorder.truth(ap)
        if self.pacer is not None:
            self._ask_timesync(wall_s)
        speedup = self.params.value("SIM_SPEEDUP", 0)
        if speedup != self.clock.speedup:
            self.clock.set_speedup(speedup, wall_s)
            self._log("info", f"speedup now {speedup:g}x")

    def _ask_timesync(self, wall_s: float) -> None:
        """Pacing's round trips: a TIMESYNC request on every link that is due one."""
        pacer, t = self.pacer, self.ap.t_s
        assert pacer is not None
        for i, links in enumerate(self.links):
            if self.ap.is_down(i):
                continue
            for link in links:
                if pacer.due(link, t) and link.queue(self.telemetry.pack("TIMESYNC", i)):
                    pacer.sent(link, t, wall_s)

    def _pace(self, wall_s: float) -> None:
        """Hold the clock while a client is too far behind; say so when it starts and ends."""
        pacer, clock = self.pacer, self.clock
        assert pacer is not None and clock is not None
        holder = pacer.holder(self.ap.t_s, wall_s)
        for link in pacer.given_up:
            self.note(link.vehicle, "warning", f"client {link.peer} stopped answering "
                      f"TIMESYNC for {pacer.give_up_wall_s:g} s: not waiting for it")
        pacer.given_up.clear()
        if holder is not None:
            if not clock.held:
                clock.hold(wall_s)
                self.note(holder.vehicle, "info", f"clock held: client {holder.peer} is "
                          f"{pacer.lag_s(holder, self.ap.t_s):.2f} s behind",
                          key="pacing-hold")
        elif clock.held:
            clock.release(wall_s)

    def _publish_event(self, event: Event) -> None:
        i = event.vehicle
        self.protocol.publish(event)
        level = {Severity.CRITICAL: "warning", Severity.WARNING: "warning"}.get(
            event.severity, "info")
        self.note(i, level, event.text)
        if self.recorder is not None:
            self.recorder.event(event)

    def request_stop(self, *_args: object) -> None:
        self._stop = True

    def run(self) -> int:
        """Serve until stopped (signal or --duration-s); returns the exit status."""
        cfg = self.cfg
        _warm_up_kernels()
        wall0 = time.monotonic()
        self.clock = SimClock(1.0 / cfg.rate_hz, cfg.speedup, wall0,
                              waiting=cfg.wait_for_client)
        ports = ", ".join(
            f"system {sid} tcp:{cfg.bind_host}:"
            + ",".join(str(cfg.serial_port(i, s)) for s in range(cfg.serials))
            for i, sid in enumerate(self.sysids))
        self._log("info", f"ready: {cfg.count} vehicle(s), {cfg.flavour}, speedup "
                  f"{cfg.speedup:g}x, {cfg.rate_hz:g} Hz physics; {ports}"
                  + ("; waiting for a client on every SERIAL0" if cfg.wait_for_client else ""))
        last_report = wall0
        report = (wall0, 0.0, 0.0)  # wall, simulated t, lag at the last report
        sample = (wall0, 0.0)  # wall, simulated t at the last /sim/clock sample
        while not self._stop and self.ap.t_s < cfg.duration_s:
            now = time.monotonic()
            if self.pacer is not None and not self.clock.waiting:
                self._pace(now)
            ticks = 0
            while self.clock.due(now) and ticks < MAX_TICKS_PER_LOOP:
                self._tick(now)
                now = time.monotonic()
                self.clock.advance(now)
                ticks += 1
            if now - self._last_flush >= FLUSH_WALL_S or ticks == 0:
                self._flush_all()
                self._last_flush = now
            timeout = min(self.clock.wait_s(time.monotonic()), 0.05)
            for key, mask in self.selector.select(timeout):
                kind, obj = key.data
                if kind == "listen":
                    self._accept(obj, key.fileobj)
                    continue
                if mask & selectors.EVENT_READ:
                    self._read(obj, now)
                if mask & selectors.EVENT_WRITE and not obj.closed:
                    self._flush(obj)
            if now - sample[0] >= CLOCK_SAMPLE_WALL_S:
                sample = self._sample_clock(now, sample)
            if now - last_report >= 1.0:
                report = self._report_clock(now, report)
                last_report = now
                self.protocol.poll_uploads(now)
                if self.recorder is not None:
                    self.recorder.maybe_flush()
        self._finish(time.monotonic() - self.clock.wall_start_s)
        return 0

    def _sample_clock(self, now: float, sample: tuple[float, float]) -> tuple[float, float]:
        """One /sim/clock record: simulated time against the host's monotonic clock, and the
        speedup achieved since the last one."""
        wall_prev, t_prev = sample
        if self.recorder is not None:
            clock = self.clock
            achieved = (self.ap.t_s - t_prev) / max(now - wall_prev, 1e-9)
            self.recorder.clock(self.ap.t_s, now - clock.wall_start_s, clock.speedup,
                                achieved, clock.lag_s(now), monotonic_s=now)
        return (now, self.ap.t_s)

    def _report_clock(self, now: float, report: tuple[float, float, float]
                      ) -> tuple[float, float, float]:
        wall_prev, t_prev, lag_reported = report
        clock = self.clock
        achieved = (self.ap.t_s - t_prev) / max(now - wall_prev, 1e-9)
        lag = clock.lag_s(now)
        if lag - lag_reported >= 0.5 and now - wall_prev >= LAG_REPORT_WALL_S:
            text = (f"SIM: lagging, {achieved:.1f}x of {clock.speedup:g}x, lag "
                    f"{lag:.1f}s")
            self._log("warning", f"sim clock {text[5:]} (simulated seconds behind)")
            for i in range(self.ap.n):
                self.protocol.statustext(i, int(Severity.WARNING), text)
            return (now, self.ap.t_s, lag)
        if now - wall_prev >= LAG_REPORT_WALL_S:
            return (now, self.ap.t_s, lag_reported)
        return report

    def _finish(self, wall_s: float) -> None:
        clock = self.clock
        t = self.ap.t_s
        lag = clock.lag_s(time.monotonic())
        achieved = t / max(wall_s, 1e-9)
        s = self.stats
        self._log("info", f"stopped after {t:.1f} s simulated in {wall_s:.1f} s wall "
                  f"({achieved:.2f}x of {clock.speedup:g}x), lag {lag:.2f} s, held "
                  f"{clock.held_wall_s:.1f} s wall for clients; "
                  f"{s['commands']} commands, {s['garbage_bytes']} garbage bytes, "
                  f"{s['wrong_target']} messages for other systems, "
                  f"{s['signing_rejected']} signing rejects, "
                  f"{s['handler_errors']} handler errors")
        self._flush_all()
        self.close()

    def close(self) -> None:
        for links in self.links:
            for link in list(links):
                self._close_link(link, "closed at shutdown")
        for sock in self.listeners:
            with contextlib.suppress(KeyError, ValueError):
                self.selector.unregister(sock)
            sock.close()
        self.listeners = []
        if self.signing is not None:
            self.signing.save()
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None
