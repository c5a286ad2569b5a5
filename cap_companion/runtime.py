"""The companion process: asyncio wiring of the MAVLink link, the hello transport and the
MCAP log around the pure `Companion`.

Clock: everything is stamped with the vehicle's clock (GLOBAL_POSITION_INT.time_boot_ms),
so a simulator running S times faster than real time needs no code here. The companion's
HEARTBEAT goes out once per second of vehicle time, which is what an autopilot's link-loss
failsafe measures.

Log: logs/<run-id>/uav<K>.mcap with the topics of DESIGN.md (/uavK/gps, state, decision,
hello_tx, hello_rx, pheromone, mavlink, events); log_time is vehicle time in ns.
Progress: one JSON line per wall second on stdout (the launcher reads it).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import dataclasses
import json
import logging
import math
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from swarm_shared.mcap_log import McapLog, grid_entry, location_fix, log_entry

from . import hello as wire
from .adapters.mavlink_commands import CommandOutcome
from .adapters.mavlink_link import VehicleLink
from .adapters.udp_hello import HelloTransport, HelloTransportConfig
from .companion import Command, Companion, StepOutput, Telemetry, VehicleStatus, warm_up
from .core import draws
from .live_config import LiveConfig, resolved_yaml
from .radio import loss_draw
from .vehicle import Vehicle, VehicleClock

log = logging.getLogger("cap.companion")
FrameSink = Callable[[bytes, bool], None]  # every frame to or from the vehicle (outgoing?)
OutcomeSink = Callable[[CommandOutcome], None]
EventSink = Callable[..., None]  # (level, message, **fields) -> /uavK/events
# Builds the runtime's vehicle from its log sinks: VehicleLink by default, any `Vehicle`
# in tests.
VehicleFactory = Callable[[FrameSink, OutcomeSink, EventSink], Vehicle]


def _ns(t_s: float) -> int:
    return max(0, round(t_s * 1e9))


class CompanionRuntime:
    def __init__(self, cfg: LiveConfig, uav_id: int, mavlink_url: str, log_dir: Path,
                 run_id: str, vehicle: VehicleFactory | None = None) -> None:
        self.cfg, self.uav_id, self.url = cfg, uav_id, mavlink_url
        self.run_id = run_id
        self.run_key = draws.run_key(cfg.seed)
        self.companion = Companion(cfg.swarm, cfg.model, cfg.speed_m_s, cfg.n_uavs, uav_id,
                                   self.run_key, cfg.mission, cfg.radio_model())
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
        self.key = cfg.hello_key()
        self.inbox = wire.HelloInbox(swarm_id=cfg.swarm_id, own_id=uav_id, key=self.key)
        self.link: Vehicle = (vehicle or self._mavlink_vehicle)(self._frame, self._outcome,
                                                                self._event)
        self.clock = VehicleClock()
        self._loss: tuple[bool, str] | None = None  # (covered, why), once known
        self._configured_at: float | None = None
        self.transport: HelloTransport | None = None
        self.t_s = 0.0  # vehicle time of the last telemetry
        self._last_heartbeat_s = -1.0
        self._tasks: set[asyncio.Task] = set()
        # id(command) -> (command, vehicle time it was issued at), until its outcome.
        self._issued_at: dict[int, tuple[Command, float]] = {}
        self._new_cells: list[list[int]] = []
        self._tx = 0
        self._rx = 0
        self.malformed = 0
        self._last_status_wall = 0.0
        self._last_tel: Telemetry | None = None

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
            on_event=on_event)

    # --- log ----------------------------------------------------------------------------

    def _register_topics(self) -> None:
        p, m = self.prefix, self.mcap
        m.json_channel(f"{p}/gps", "foxglove.LocationFix")
        m.json_channel(f"{p}/events", "foxglove.Log")
        m.json_channel(f"{p}/pheromone", "foxglove.Grid")
        for topic, schema in (("state", "cap.State"), ("decision", "cap.Decision"),
                              ("hello_tx", "cap.Hello"), ("hello_rx", "cap.Hello"),
                              ("command", "cap.Command"), ("cells", "cap.CellEntry"),
                              ("command_outcome", "cap.CommandOutcome")):
            m.json_channel(f"{p}/{topic}", schema)
        m.raw_channel(f"{p}/mavlink", "application/x-mavlink",
                      {"direction": "both; outgoing frames have component 191"})
        m.attach("config.yaml", resolved_yaml(self.cfg))
        m.metadata("run", {"run_id": self.run_id, "uav_id": self.uav_id,
                           "n_uavs": self.cfg.n_uavs, "model": self.cfg.model.name,
                           "param": self.cfg.model.param, "speed_m_s": self.cfg.speed_m_s,
                           "seed": self.cfg.seed, "mavlink": self.url,
                           "origin_lat_deg": self.origin.lat_deg,
                           "origin_lon_deg": self.origin.lon_deg,
                           "started_unix_s": round(time.time(), 3)})

    def _event(self, level: str, message: str, **fields: Any) -> None:
        text = json.dumps({"event": message, **fields}, default=str)
        self.mcap.write(f"{self.prefix}/events", _ns(self.t_s),
                        log_entry(_ns(self.t_s), level, text, f"uav{self.uav_id}"))
        getattr(log, "warning" if level in ("warning", "error") else "info")(
            "uav%d %s", self.uav_id, text)

    def _frame(self, data: bytes, outgoing: bool) -> None:
        self.mcap.write_raw(f"{self.prefix}/mavlink", _ns(self.t_s), data)

    # --- hellos -------------------------------------------------------------------------

    def _datagram(self, data: bytes, addr: tuple) -> None:
        own = self._last_tel.pos_enu_m if self._last_tel is not None else None
        head = self.inbox.peek(data)
        # Over loopback every companion hears every hello; most would never have reached
        # it over the radio, and are logged without being decoded or authenticated.
        fate = self.companion.screen(head.pos_enu_m, own) if head is not None else None
        if fate == "range":
            self.mcap.write(f"{self.prefix}/hello_rx", _ns(self.t_s), {
                "uav_id": head.uav_id, "seq": head.seq, "t_s": head.t_s,
                "pos_enu_m": list(head.pos_enu_m), "bytes": len(data), "fate": fate,
                "rx_pos_enu_m": list(own) if own is not None else None},
                publish_time_ns=_ns(head.t_s))
            return
        hello = self.inbox.accept(data)
        if hello is None:
            if self.inbox.last_error is not None:
                self.malformed += 1
                self._event("warning", "hello dropped", reason=self.inbox.last_error.reason,
                            source=f"{addr[0]}:{addr[1]}", bytes=len(data))
            return
        # The keyed loss draw only matters when hellos can be lost.
        lossy = self.cfg.radio.loss_probability > 0 and hello.uav_id < self.cfg.n_uavs
        draw = (loss_draw(self.run_key, hello.uav_id, self.uav_id, self.cfg.n_uavs, hello.seq)
                if lossy else 1.0)
        fate = self.companion.hear(hello, own, draw, self.t_s)
        if fate == "queued":
            self._rx += 1
        self.mcap.write(f"{self.prefix}/hello_rx", _ns(self.t_s), self._hello_json(
            hello, data, fate=fate, rx_pos_enu_m=list(own) if own is not None else None),
            publish_time_ns=_ns(hello.t_s))

    @staticmethod
    def _hello_json(h: wire.Hello, raw: bytes, **extra: Any) -> dict[str, Any]:
        """A hello as logged: its decoded fields, and the datagram itself (base64), which
        also carries the pheromone values (cap_companion.hello.decode reads them back)."""
        return {"uav_id": h.uav_id, "seq": h.seq, "t_s": h.t_s, "pos_enu_m": list(h.pos_enu_m),
                "heading_deg": h.heading_deg, "speed_m_s": h.speed_m_s,
                "next_wp_enu_m": list(h.next_wp_enu_m), "patch_center": list(h.patch_center),
                "patch_shape": list(h.patch.shape),
                "raw": base64.b64encode(raw).decode("ascii"), **extra}

    # --- outputs of a step --------------------------------------------------------------

    def _apply(self, out: StepOutput) -> None:
        for cmd in out.commands:
            if cmd.kind == "none":
                self._event("error", "vehicle refused", why=cmd.reason)
                continue
            self.mcap.write(f"{self.prefix}/command", _ns(self.t_s), {
                "t_s": self.t_s, "kind": cmd.kind, "mode": cmd.mode,
                "target_enu_m": list(cmd.target_enu_m), "alt_m": cmd.alt_m,
                "speed_m_s": cmd.speed_m_s, "reason": cmd.reason})
            self._issued_at[id(cmd)] = (cmd, self.t_s)
            while len(self._issued_at) > 256:  # outcomes a dropped link never reported
                del self._issued_at[next(iter(self._issued_at))]
            task = asyncio.get_running_loop().create_task(self._execute(cmd))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        for h in out.hellos:
            data = wire.encode(h, swarm_id=self.cfg.swarm_id, key=self.key)
            if self.transport is not None:
                self.transport.send(data)
            self._tx += 1
            self.mcap.write(f"{self.prefix}/hello_tx", _ns(h.t_s), self._hello_json(h, data))
        for topic, rec in out.records:
            if topic == "pheromone":
                grid = grid_entry(_ns(rec["t_s"]), rec["map"], self.cfg.swarm.grid.cell_size_m,
                                  "enu", field="pheromone")
                self.mcap.write(f"{self.prefix}/pheromone", _ns(rec["t_s"]), grid)
            elif topic == "events":
                self._event("info", rec.pop("event"), **rec)
            else:
                if topic == "cells":
                    self._new_cells.append(rec["cell"])
                self.mcap.write(f"{self.prefix}/{topic}", _ns(rec["t_s"]), rec)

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
        self.mcap.write(f"{self.prefix}/command_outcome", _ns(self.t_s), {
            "t_s": self.t_s, "kind": cmd.kind, "mode": cmd.mode, "reason": cmd.reason,
            "mav_command": outcome.mav_command, "result": outcome.result,
            "text": outcome.text, "attempts": outcome.attempts,
            "latency_s": round(outcome.latency_s, 4), "superseded": outcome.superseded,
            "sent": outcome.sent, "target_enu_m": list(cmd.target_enu_m),
            "acked_after_vehicle_s": acked_after})
        if not outcome.ok and not outcome.superseded and cmd.kind != "message_interval":
            self._event("warning", "command refused or unanswered", kind=cmd.kind,
                        mode=cmd.mode, result=outcome.text, attempts=outcome.attempts)

    def _state(self, tel: Telemetry, phase: str) -> None:
        lat, lon = self.origin.to_lat_lon_deg(np.array(tel.pos_enu_m))
        st = self.link.status
        t = _ns(tel.t_s)
        self.mcap.write(f"{self.prefix}/gps", t, location_fix(
            t, float(lat), float(lon), self.origin.alt_amsl_m + tel.alt_m, f"uav{self.uav_id}"))
        wp = self.companion.waypoint_enu_m()
        self.mcap.write(f"{self.prefix}/state", t, {
            "t_s": tel.t_s, "pos_enu_m": list(tel.pos_enu_m), "alt_m": tel.alt_m,
            "vel_enu_m_s": list(tel.vel_enu_m_s), "phase": phase, "mode": st.mode,
            "armed": st.armed, "waypoint_enu_m": list(wp) if wp else None,
            # When this telemetry was acted on, on the host's clock: with the simulator's
            # /sim/clock it shows how far behind the vehicle a companion runs.
            "monotonic_s": time.monotonic()})

    def _progress(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_status_wall < 1.0:
            return
        self._last_status_wall = now
        tel = self._last_tel
        c = self.companion.counts
        phase = self.companion.phase
        if phase == "WAIT_VEHICLE" and self._last_tel is None and not self.link.status.connected:
            phase = "STARTING"
        line = {"uav": self.uav_id, "t_s": round(self.t_s, 2), "phase": phase,
                "pos": list(tel.pos_enu_m) if tel else None, "new_cells": self._new_cells,
                "hello_tx": self._tx, "hello_rx": self._rx, "decisions": c["decisions"],
                "malformed": self.malformed, "connected": self.link.status.connected}
        self._new_cells = []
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
                self._on_telemetry(tel)
        finally:
            stopper.cancel()

    def _on_telemetry(self, tel: Telemetry) -> None:
        # Hellos that arrived since the last telemetry, judged (range, log time) as of it,
        # as they would have been had each woken the loop on arrival.
        self.clock.observe(tel.t_s, time.monotonic())
        self._heartbeat_due(tel.t_s)
        # Step at the companion's position rate, whatever the autopilot streams (a ground
        # station may have asked for 10 Hz): the batch simulator's physics step, and a CPU
        # cost that does not grow with the autopilot's rate.
        step_s = 1.0 / self.cfg.position_rate_hz
        if self._last_tel is not None and 0 <= tel.t_s - self._last_tel.t_s < 0.9 * step_s:
            return
        self.transport.receive_pending()
        self.t_s = tel.t_s
        self._last_tel = tel
        out = self.companion.step(tel, self._guard_loss(self.link.current_status()))
        self._apply(out)
        self._state(tel, self.companion.phase)
        self._progress()

    def _guard_loss(self, st: VehicleStatus) -> VehicleStatus:
        """Companion loss (link.loss_failsafe): the takeoff waits until the link has read the
        autopilot's parameters and it is known whether its failsafe watches this companion,
        and, with "require", for good when it does not."""
        policy = self.cfg.link.loss_failsafe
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
        if math.floor(t_s) > math.floor(self._last_heartbeat_s):
            self._last_heartbeat_s = t_s
            self.link.heartbeat()

    def _idle(self, lost_reported: bool) -> bool:
        """No position for a vehicle second: keep announcing ourselves, keep the swarm's
        hellos going from the last known state at the estimated vehicle time."""
        self.transport.receive_pending()
        status = self.link.current_status()
        t_est = self.clock.estimate_s(time.monotonic())
        if t_est is None:  # no vehicle clock yet: announce in wall seconds
            self.link.heartbeat()
        else:
            self._heartbeat_due(t_est)
            if self._last_tel is not None:
                self._apply(self.companion.coast(t_est))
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
        c = self.companion.counts
        with contextlib.suppress(Exception):
            self._event("info", "companion stop", counts=c, malformed_hellos=self.malformed,
                        inbox=dict(self.inbox.counts), link=self.link.counts)
        self._progress(force=True)
        self.mcap.close()


def run_companion(cfg: LiveConfig, uav_id: int, mavlink_url: str, log_dir: Path,
                  run_id: str) -> int:
    """Run until SIGINT/SIGTERM; the MCAP file is finished either way."""
    async def main() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        runtime = CompanionRuntime(cfg, uav_id, mavlink_url, log_dir, run_id)
        return await runtime.run(stop)

    return asyncio.run(main())
