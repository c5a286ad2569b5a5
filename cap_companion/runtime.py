"""The companion process: asyncio wiring of the MAVLink link, the hello transport and the
MCAP log around the pure `Companion`.

Clock: everything is stamped with the vehicle's clock (GLOBAL_POSITION_INT.time_boot_ms),
so a simulator running S times faster than real time needs no code here. The companion's
HEARTBEAT goes out once per second of vehicle time, which is what an autopilot's link-loss
failsafe measures.

Log: logs/<run-id>/uav<K>.mcap with the topics of DESIGN.md (/uavK/gps, state, decision,
hello_tx, hello_rx, pheromone, mavlink, events). log_time is UTC: the run's time anchor plus
vehicle time (swarm_shared/timebase.py, docs/logs.md). The anchor is given by the launcher
(so that every file of a run lines up) or, for a companion started on its own, fixed at the
first position report (wall clock minus vehicle time: the vehicle clock's UTC). Nothing is
stamped before the vehicle clock is known: earlier records wait and get the first
position's time.
Progress: one JSON line per wall second on stdout (the launcher reads it); with `live_map`
(`cap-companion --live-map`, which `cap-swarm run --foxglove` passes) it also carries the
core's own pheromone map, compactly (cap_companion/status_map.py), for the live view.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from swarm_shared import timebase
from swarm_shared.mcap_log import McapLog, location_fix, log_entry

from . import companion_core as core
from . import status_map
from .adapters.mavlink_commands import CommandOutcome
from .adapters.mavlink_link import VehicleLink
from .adapters.udp_hello import HelloTransport, HelloTransportConfig
from .companion import Command, Telemetry, VehicleStatus, clock_went_back, warm_up
from .hello_gate import epoch_of
from .live_config import LiveConfig, resolved_yaml
from .vehicle import Vehicle, VehicleClock

log = logging.getLogger("cap.companion")
FrameSink = Callable[[bytes, bool], None]  # every frame to or from the vehicle (outgoing?)
OutcomeSink = Callable[[CommandOutcome], None]
EventSink = Callable[..., None]  # (level, message, **fields) -> /uavK/events
# Builds the runtime's vehicle from its log sinks: VehicleLink by default, any `Vehicle`
# in tests.
VehicleFactory = Callable[[FrameSink, OutcomeSink, EventSink], Vehicle]


# Records written before the vehicle clock is known wait in memory; a vehicle that never
# reports a position cannot make them grow without bound (the oldest go, counted).
HELD_RECORDS_MAX = 20_000


class CompanionRuntime:
    def __init__(self, cfg: LiveConfig, uav_id: int, mavlink_url: str, log_dir: Path,
                 run_id: str, vehicle: VehicleFactory | None = None,
                 time_anchor_ns: int | None = None, live_map: bool = False) -> None:
        self.cfg, self.uav_id, self.url = cfg, uav_id, mavlink_url
        self.live_map = live_map
        self.started_unix_s = round(time.time(), 3)
        # mission.clock "utc": the mission's time zero, and the log's anchor with it, so
        # that log_time is the UTC the autopilots report. A launcher's anchor is that epoch
        # already (utc_epoch_s checks it), and is kept to the nanosecond its other files use.
        self.utc_epoch_s = cfg.mission.utc_epoch_s(time_anchor_ns)
        if self.utc_epoch_s is not None and time_anchor_ns is None:
            time_anchor_ns = round(self.utc_epoch_s * 1e9)
        self.anchor_ns = time_anchor_ns
        self._clock_known = False  # a position report has given the vehicle clock
        self._held: deque[tuple[str, float | None, Any, float | None]] = deque(
            maxlen=HELD_RECORDS_MAX)
        self.held_dropped = 0
        self._file_done = False
        self.stop_requested_s: float | None = None  # host monotonic time of SIGTERM/SIGINT
        self.run_id = run_id
        # Everything between what this runtime is fed and what it logs and sends; its
        # inputs go to /uavK/input first, so that `cap-replay rerun` can feed it them again.
        # Every hello of this run carries its epoch; the session tells this process's hellos
        # from those of an earlier (killed) companion of the same UAV. Both are in the run
        # metadata, so that a rerun sends the same bytes.
        self.hello_session = int.from_bytes(os.urandom(4), "little")
        self.core = core.CompanionCore(cfg, uav_id, epoch=epoch_of(run_id),
                                       session=self.hello_session)
        self.companion = self.core.companion
        self.inbox = self.core.inbox
        self.origin = cfg.geo.origin()
        self.prefix = f"/uav{uav_id}"
        out_dir = log_dir / run_id
        out_dir.mkdir(parents=True, exist_ok=True)
        # A restarted companion keeps the earlier file (maybe cut short by a kill) and
        # writes the next one beside it: uav3.mcap, uav3-1.mcap, ...
        self.log_path = out_dir / f"uav{uav_id}.mcap"
        restart = 0
        while self.log_path.exists():
            restart += 1
            self.log_path = out_dir / f"uav{uav_id}-{restart}.mcap"
        self.mcap = McapLog(self.log_path)
        self._register_topics()
        self.link: Vehicle = (vehicle or self._mavlink_vehicle)(self._frame, self._outcome,
                                                                self._event)
        self.clock = VehicleClock()
        self._loss: tuple[bool, str] | None = None  # (covered, why), once known
        self._configured_at: float | None = None
        self.transport: HelloTransport | None = None
        self.t_s = 0.0  # vehicle time of the last telemetry
        self._last_heartbeat_s = -1.0
        self._tasks: set[asyncio.Task] = set()
        self._last_status_wall = 0.0
        self._last_status_phase = ""
        self._last_tel: Telemetry | None = None
        # id(command) -> (command, vehicle time it was issued at), until its outcome.
        self._issued_at: dict[int, tuple[Command, float]] = {}
        self._kernel_drops_logged = 0
        self._kernel_drops_logged_s = -math.inf

    def _mavlink_vehicle(self, on_frame: FrameSink, on_outcome: OutcomeSink,
                         on_event: EventSink) -> Vehicle:
        """The vehicle a companion flies: its autopilot over MAVLink at `self.url`."""
        lk = self.cfg.link
        return VehicleLink(
            self.url, self.cfg.system_id(self.uav_id), self.origin,
            flavour=None if lk.flavour == "auto" else lk.flavour,
            position_rate_hz=self.cfg.position_rate_hz, signing_key=self.cfg.signing_key(),
            quiet_streams=lk.quiet_streams, ack_timeout_s=lk.ack_timeout_s,
            ack_attempts=lk.ack_attempts, on_frame=on_frame, on_outcome=on_outcome,
            on_event=on_event, utc_epoch_s=self.utc_epoch_s)

    # --- log ----------------------------------------------------------------------------

    def _register_topics(self) -> None:
        p, m = self.prefix, self.mcap
        m.json_channel(f"{p}/gps", "foxglove.LocationFix")
        m.json_channel(f"{p}/events", "foxglove.Log")
        m.json_channel(f"{p}/pheromone", "foxglove.Grid")
        for topic, schema in (("state", "cap.State"), ("decision", "cap.Decision"),
                              ("hello_tx", "cap.Hello"), ("hello_rx", "cap.Hello"),
                              ("command", "cap.Command"), ("cells", "cap.CellEntry"),
                              ("command_outcome", "cap.CommandOutcome"),
                              (core.INPUT_TOPIC, "cap.CompanionInput")):
            m.json_channel(f"{p}/{topic}", schema)
        m.raw_channel(f"{p}/mavlink", "application/x-mavlink",
                      {"direction": "both; outgoing frames have component 191"})
        m.attach("config.yaml", resolved_yaml(self.cfg))
        if self.anchor_ns is not None:
            self._run_metadata()

    def _run_metadata(self) -> None:
        """The run's key facts, written once the time anchor is known."""
        self.mcap.metadata("run", {
            "run_id": self.run_id, "uav_id": self.uav_id, "n_uavs": self.cfg.n_uavs,
            "model": self.cfg.model.name, "param": self.cfg.model.param,
            "speed_m_s": self.cfg.speed_m_s, "seed": self.cfg.seed, "mavlink": self.url,
            "origin_lat_deg": self.origin.lat_deg, "origin_lon_deg": self.origin.lon_deg,
            "started_unix_s": self.started_unix_s, timebase.ANCHOR_KEY: self.anchor_ns,
            "hello_session": self.hello_session,
            "time_base": timebase.TIME_BASE_TEXT})

    def _write(self, topic: str, t_s: float | None, payload: Any,
               publish_t_s: float | None = None) -> None:
        """One record on `topic` at vehicle time `t_s` (None: now). `payload` is a JSON
        object, raw bytes, or a function of the log_time (ns) for messages that carry their
        own stamp. Held until the vehicle clock is known."""
        if self._file_done:
            return  # a command's outcome that lands after the file was finished
        if not self._clock_known:
            if len(self._held) == HELD_RECORDS_MAX:
                self.held_dropped += 1
            self._held.append((topic, t_s, payload, publish_t_s))
            return
        self._emit(topic, self.t_s if t_s is None else t_s, payload, publish_t_s)

    def _emit(self, topic: str, t_s: float, payload: Any, publish_t_s: float | None) -> None:
        assert self.anchor_ns is not None
        t = timebase.log_time_ns(self.anchor_ns, t_s)
        pub = None if publish_t_s is None else timebase.log_time_ns(self.anchor_ns, publish_t_s)
        obj = payload(t) if callable(payload) else payload
        if isinstance(obj, bytes):
            self.mcap.write_raw(topic, t, obj, publish_time_ns=pub)
        else:
            self.mcap.write(topic, t, obj, publish_time_ns=pub)

    def _clock_now_known(self, t_s: float) -> None:
        """The first position report: fix the anchor if the launcher gave none, and write
        what waited, stamped with this first vehicle time (or its own, if it had one)."""
        if self.anchor_ns is None:
            self.anchor_ns = time.time_ns() - round(t_s * 1e9)
            self._run_metadata()
        self._clock_known = True
        while self._held:
            topic, held_t, payload, pub = self._held.popleft()
            self._emit(topic, t_s if held_t is None else max(held_t, 0.0), payload, pub)

    def _finish_held(self) -> None:
        """At the end with no position ever: the held records at vehicle time 0 of an anchor
        taken from the wall clock now (there is no vehicle clock to tie them to)."""
        if self._clock_known:
            return
        if self.anchor_ns is None:
            self.anchor_ns = time.time_ns()
            self._run_metadata()
        self._clock_now_known(0.0)

    def _event(self, level: str, message: str, **fields: Any) -> None:
        text = json.dumps({"event": message, **fields}, default=str)
        self._write(f"{self.prefix}/events", None,
                    lambda t: log_entry(t, level, text, f"uav{self.uav_id}"))
        getattr(log, "warning" if level in ("warning", "error") else "info")(
            "uav%d %s", self.uav_id, text)

    def _frame(self, data: bytes, outgoing: bool) -> None:
        # Stamped with the link's latest vehicle time: a frame read in the same burst as a
        # later position report is not given that report's time.
        self._write(f"{self.prefix}/mavlink", self.link_time_s(), data)

    def link_time_s(self) -> float | None:
        return self.link.vehicle_time_s

    # --- hellos -------------------------------------------------------------------------

    def _now_s(self) -> float | None:
        """The receiver's clock for judging a hello's time: the vehicle's, estimated ahead
        while the autopilot is silent; None before the vehicle has been heard."""
        if self._last_tel is None:
            return None
        est = self.clock.estimate_s(time.monotonic())
        return self.t_s if est is None else max(self.t_s, est)

    def _datagram(self, data: bytes, addr: tuple) -> None:
        t_s = self.t_s if self._clock_known else None
        now = self._now_s()
        source = f"{addr[0]}:{addr[1]}"
        self._input(core.datagram_record(data, t_s, source, now), t_s)
        self._apply(self.core.datagram(data, t_s, source, now))

    def _receive_hellos(self) -> None:
        """Hand what waits in the hello socket to the receive path; report what the kernel
        dropped for a full buffer (a flood, or a companion that fell behind), at most once
        per hello_guard.event_period_s."""
        if self.transport is None:
            return
        self.transport.receive_pending()
        drops = self.transport.stats.kernel_drops
        if drops is None or drops <= self._kernel_drops_logged:
            return
        period = self.cfg.hello_guard.event_period_s
        last = self._kernel_drops_logged_s
        if self.t_s - last >= period or self.t_s < last:
            self._event("warning", "hello datagrams dropped by the kernel", total=drops,
                        since_last_report=drops - self._kernel_drops_logged,
                        recv_buffer_bytes=self.transport.recv_buffer_bytes, security=True)
            self._kernel_drops_logged, self._kernel_drops_logged_s = drops, self.t_s

    def _kernel_drops(self) -> int:
        drops = self.transport.stats.kernel_drops if self.transport is not None else None
        return drops or 0

    def _input(self, rec: dict[str, Any], t_s: float | None) -> None:
        self._write(f"{self.prefix}/{core.INPUT_TOPIC}", t_s, rec)

    # --- outputs ------------------------------------------------------------------------

    def _apply(self, out: core.Out) -> None:
        for rec in out.records:
            self._write(f"{self.prefix}/{rec.leaf}", rec.t_s, rec.payload, rec.publish_t_s)
            if rec.leaf == "events":
                entry = rec.payload(0)  # type: ignore[operator]
                getattr(log, "warning" if entry["level"] >= 3 else "info")(
                    "uav%d %s", self.uav_id, entry["message"])
        for cmd in out.commands:
            self._issued_at[id(cmd)] = (cmd, self.t_s)
            while len(self._issued_at) > 256:  # outcomes a dropped link never reported
                del self._issued_at[next(iter(self._issued_at))]
            task = asyncio.get_running_loop().create_task(self._execute(cmd))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        if self.transport is not None:
            for data in out.datagrams:
                self.transport.send(data)

    async def _execute(self, cmd: Command) -> None:
        await self.link.execute(cmd)

    def _outcome(self, outcome: CommandOutcome) -> None:
        """Every command's end, logged: ACK result, attempts, latency, superseded or not."""
        cmd = outcome.command
        # Vehicle seconds from the position the command was decided on to its ACK: what a
        # simulator's speedup makes of the link's and the companion's latency (the batch
        # simulator's command_delay_s models it).
        now_s = self.clock.estimate_s(time.monotonic())
        issued = self._issued_at.pop(id(cmd), None)
        acked_after = (None if now_s is None or issued is None or issued[0] is not cmd
                       else round(max(0.0, now_s - issued[1]), 3))
        self._write(f"{self.prefix}/command_outcome", self.t_s, {
            "t_s": self.t_s, "kind": cmd.kind, "mode": cmd.mode, "reason": cmd.reason,
            "mav_command": outcome.mav_command, "result": outcome.result,
            "text": outcome.text, "attempts": outcome.attempts,
            "latency_s": round(outcome.latency_s, 4), "superseded": outcome.superseded,
            "sent": outcome.sent, "target_enu_m": list(cmd.target_enu_m),
            "acked_after_vehicle_s": acked_after})
        if not outcome.ok and not outcome.superseded and cmd.kind != "message_interval":
            self._event("warning", "command refused or unanswered", kind=cmd.kind,
                        mode=cmd.mode, result=outcome.text, attempts=outcome.attempts)

    def _gps(self, tel: Telemetry) -> None:
        """Every position report on /uavK/gps, stepped on or not."""
        lat, lon = self.origin.to_lat_lon_deg(np.array(tel.pos_enu_m))
        alt = self.origin.alt_amsl_m + tel.alt_m
        name = f"uav{self.uav_id}"
        self._write(f"{self.prefix}/gps", tel.t_s, lambda t: location_fix(
            t, float(lat), float(lon), alt, name))

    def _state(self, tel: Telemetry, phase: str) -> None:
        st = self.link.status
        wp = self.companion.waypoint_enu_m()
        self._write(f"{self.prefix}/state", tel.t_s, {
            "t_s": tel.t_s, "pos_enu_m": list(tel.pos_enu_m), "alt_m": tel.alt_m,
            "vel_enu_m_s": list(tel.vel_enu_m_s), "phase": phase, "mode": st.mode,
            "armed": st.armed, "waypoint_enu_m": list(wp) if wp else None,
            # When this telemetry was acted on, on the host's clock: with the simulator's
            # /sim/clock it shows how far behind the vehicle a companion runs.
            "monotonic_s": time.monotonic()})

    def _progress(self, force: bool = False) -> None:
        """The status line for cap-swarm: once a second of wall time, and at once when the
        phase changes (the launcher ends the run when every UAV has gone RTL; at speedup 20
        a second's wait would fly 20 s past the mission's end)."""
        now = time.monotonic()
        phase = self.companion.phase
        if phase == "WAIT_VEHICLE" and self._last_tel is None and not self.link.status.connected:
            phase = "STARTING"
        if not force and now - self._last_status_wall < 1.0 \
                and phase == self._last_status_phase:
            return
        self._last_status_wall = now
        self._last_status_phase = phase
        tel = self._last_tel
        c = self.companion.counts
        co = self.core
        line = {"uav": self.uav_id, "t_s": round(self.t_s, 2), "phase": phase,
                "pos": list(tel.pos_enu_m) if tel else None, "new_cells": co.new_cells,
                "hello_tx": co.tx, "hello_rx": co.rx, "decisions": c["decisions"],
                "malformed": co.malformed, "connected": self.link.status.connected,
                "security": dict(co.security.counts), "kernel_drops": self._kernel_drops(),
                "patches_withheld": co.patches_withheld}
        co.new_cells = []
        if self.live_map:
            # The map the core steps on, not a copy kept here: what it was at the last step.
            m = self.companion.pheromone_map()
            if m is not None:
                line["map"] = status_map.encode_map(m)
        sys.stdout.write(json.dumps(line) + "\n")
        sys.stdout.flush()

    def _transport_config(self) -> HelloTransportConfig:
        """Unicast with one peer per UAV (in id order): this companion listens on its own."""
        tc = self.cfg.hello_transport
        if tc.mode == "unicast" and len(tc.peers) == self.cfg.n_uavs:
            return dataclasses.replace(tc, bind=tc.peers[self.uav_id])
        return tc

    # --- main loop ----------------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> int:
        self._event("info", "companion start", url=self.url, log=str(self.log_path))
        warm_up(self.cfg.swarm, self.cfg.model, self.cfg.speed_m_s, self.cfg.n_uavs)
        try:
            # Hellos are applied at the next step, so they are collected then (see _loop).
            self.transport = await HelloTransport.open(self._transport_config(), self._datagram,
                                                       wake=False)
            self._progress(force=True)  # "STARTING": loaded and listening, vehicle next
            self.link.start()  # connects (and reconnects) in the background
            await self._loop(stop)
            return 0
        finally:
            await self._shutdown()

    async def _loop(self, stop: asyncio.Event) -> None:
        """Step on every position; between positions, wake once per (estimated) vehicle
        second, so that heartbeats and hellos keep their period while the autopilot is away
        and a stop request is seen at once."""
        stopper = asyncio.ensure_future(stop.wait())
        lost_reported = False
        try:
            while not stop.is_set():
                waiter = asyncio.ensure_future(self.link.next_telemetry())
                done, _ = await asyncio.wait({waiter, stopper}, timeout=self.clock.tick_wall_s(),
                                             return_when=asyncio.FIRST_COMPLETED)
                if waiter not in done:
                    waiter.cancel()
                    if stop.is_set():
                        return
                    lost_reported = self._idle(lost_reported)
                    continue
                tel = waiter.result()
                if lost_reported:
                    self._event("info", "vehicle answering again", t_s=tel.t_s)
                    lost_reported = False
                # A companion that fell behind (a starved CPU) acts on the newest position;
                # the ones it skipped are still logged, as skipped.
                backlog = [tel, *self.link.take_telemetry()]
                for old in backlog[:-1]:
                    self._on_telemetry(old, stale=True)
                self._on_telemetry(backlog[-1])
        finally:
            stopper.cancel()

    def _on_telemetry(self, tel: Telemetry, stale: bool = False) -> None:
        self.clock.observe(tel.t_s, time.monotonic())
        if not self._clock_known:
            self._clock_now_known(tel.t_s)
        self.t_s = tel.t_s
        self._gps(tel)
        self._heartbeat_due(tel.t_s)
        if stale or not self.core.due(tel):  # it steps at its own position rate
            self._input(core.telemetry_record(tel, None, stale), tel.t_s)
            self._apply(self.core.telemetry(tel, None, stale))
            return
        # Hellos that arrived since the last step, handed over before it.
        self._receive_hellos()
        self._last_tel = tel
        status = self._guard_loss(self.link.current_status())
        self._input(core.telemetry_record(tel, status), tel.t_s)
        self._apply(self.core.telemetry(tel, status))
        self._state(tel, self.companion.phase)
        self._progress()

    def _guard_loss(self, st: VehicleStatus) -> VehicleStatus:
        """Companion loss (link.loss_failsafe): the takeoff waits until the link has read the
        autopilot's parameters and it is known whether its failsafe watches this companion,
        and, with "require", for good when it does not."""
        policy = self.cfg.link.loss_failsafe
        if (st.ready and self._loss is not None and policy == "require"
                and not self._loss[0] and self.link.loss_protection()[0]):
            # The operator made the failsafe watch the companion (a PARAM_SET the link saw,
            # or parameters read again after a reboot): judged afresh, and the takeoff goes.
            self._loss = None
        if st.ready and self._loss is None:
            self._loss = self._judge_loss(policy)
        held = (not st.ready or self._loss is None
                or (policy == "require" and not self._loss[0]))
        return dataclasses.replace(st, prearm_ok=False) if held else st

    def _judge_loss(self, policy: str) -> tuple[bool, str] | None:
        """(covered, why), logged; None while "configure" waits for the autopilot to echo
        the parameters it was sent (ArduPilot)."""
        covered, why = self.link.loss_protection()
        now = time.monotonic()
        if not covered and policy == "configure":
            if self._configured_at is None:
                self._configured_at = now
                self._event("info", "configuring the companion-loss failsafe",
                            set=self.link.configure_loss_failsafe())
            if now - self._configured_at < 3.0:
                return None
        self._event("info" if covered else "warning", "companion loss protection",
                    covered=covered, why=why, policy=policy)
        if not covered and policy == "require":
            self._event("error", "refusing to take off: the autopilot would not notice "
                        "the companion's loss", why=why)
        return covered, why

    def _heartbeat_due(self, t_s: float) -> None:
        """One HEARTBEAT per second of vehicle time: what a link-loss failsafe counts."""
        # A clock gone back (a reboot) starts the count again: comparing with the last boot
        # would hold every HEARTBEAT back for as long as that boot had run.
        if (math.floor(t_s) > math.floor(self._last_heartbeat_s)
                or clock_went_back(t_s, self._last_heartbeat_s)):
            self._last_heartbeat_s = t_s
            self.link.heartbeat()

    def _idle(self, lost_reported: bool) -> bool:
        """No position for a vehicle second: keep announcing ourselves, keep the swarm's
        hellos going from the last known state at the estimated vehicle time."""
        self._receive_hellos()
        status = self.link.current_status()
        t_est = self.clock.estimate_s(time.monotonic())
        if t_est is None:  # no vehicle clock yet: announce in wall seconds
            self.link.heartbeat()
        else:
            self._heartbeat_due(t_est)
            if self._last_tel is not None:
                self._input(core.coast_record(t_est), t_est)
                self._apply(self.core.coast(t_est))
        if not status.connected and not lost_reported and self._last_tel is not None:
            self._event("warning", "vehicle stopped answering; retrying",
                        last_t_s=self._last_tel.t_s)
            lost_reported = True
        self._progress()
        return lost_reported

    async def _shutdown(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        with contextlib.suppress(Exception):
            if self.transport is not None:
                await self.transport.close()
        with contextlib.suppress(Exception):
            await self.link.close()
        # Positions that arrived while the companion was stopping are logged too (no step:
        # every frame of the vehicle is in the log, every position on /uavK/gps).
        with contextlib.suppress(Exception):
            for tel in self.link.take_telemetry():
                if not self._clock_known:
                    self._clock_now_known(tel.t_s)
                self.t_s = tel.t_s
                self._gps(tel)
        c = self.companion.counts
        # Host seconds from the stop signal to this record: the shutdown's own share of the
        # one second a process has to stop (the interpreter's exit comes on top).
        stopping_s = (None if self.stop_requested_s is None
                      else round(time.monotonic() - self.stop_requested_s, 3))
        with contextlib.suppress(Exception):
            co = self.core
            self._event("info", "companion stop", stopping_s=stopping_s, counts=c,
                        malformed_hellos=co.malformed,
                        inbox=dict(self.inbox.counts), link=self.link.counts,
                        held_dropped=self.held_dropped, security=dict(co.security.counts),
                        own_loopbacks=co.own_loopbacks, unclocked_hellos=co.unclocked,
                        late_hellos=co.late, patches_withheld=co.patches_withheld,
                        kernel_drops=self._kernel_drops(),
                        mcap_records_refused=self.mcap.records_refused)
        self._progress(force=True)
        with contextlib.suppress(Exception):
            self._finish_held()
        self._file_done = True
        self.mcap.close()


def run_companion(cfg: LiveConfig, uav_id: int, mavlink_url: str, log_dir: Path,
                  run_id: str, time_anchor_ns: int | None = None,
                  live_map: bool = False) -> int:
    """Run until SIGINT/SIGTERM; the MCAP file is finished either way."""
    async def main() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        runtime = CompanionRuntime(cfg, uav_id, mavlink_url, log_dir, run_id,
                                   time_anchor_ns=time_anchor_ns, live_map=live_map)

        def on_signal() -> None:
            if runtime.stop_requested_s is None:
                runtime.stop_requested_s = time.monotonic()
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal)
        return await runtime.run(stop)

    return asyncio.run(main())
