"""What a companion process does between what its runtime is fed and what it logs and
sends, with no I/O: the `Companion`, the hello inbox and codec, the step rate, and the log
records of its outputs. The runtime (runtime.py) feeds it live and writes its outputs;
`cap-replay rerun` (rerun.py) feeds it the inputs the runtime logged and compares its
outputs with those in the log, bit for bit.

Inputs, each logged on `/uavK/input` before it is fed (`input_record`):
  telemetry(tel, status)   every position report; `status` only when the companion steps
                           on it (`due`), as the runtime read it then; `stale` when a
                           newer one was already waiting (the runtime fell behind)
  datagram(data, t_s, now_s)  every hello datagram, with the vehicle time it is handed over
                           at (None before the vehicle clock is known) and the receiver's
                           clock it is judged by (the vehicle's, estimated ahead while the
                           autopilot is silent: docs/hello.md, "Receive path")
  coast(t_s)               the autopilot is silent: the estimated vehicle time
Outputs (`Out`): commands to execute, datagrams to send, and log records (topic leaf,
vehicle time or None, payload: a JSON object or a function of the log_time for messages that
carry their own stamp; publish time).
"""

from __future__ import annotations

import base64
import dataclasses
import functools
import json
import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarm_shared.mcap_log import grid_entry, log_entry

from . import hello as wire
from .companion import Command, Companion, StepOutput, Telemetry, VehicleStatus
from .core import draws
from .hello_gate import LATE, HelloGate, SecurityLog
from .live_config import LiveConfig
from .radio import loss_draw

# The topics whose records the companion core writes (rerun compares these); events of
# the core carry this logger name suffix, the runtime's and the link's do not.
OUTPUT_TOPICS = ("command", "hello_tx", "hello_rx", "decision", "cells", "pheromone",
                 "events")
CORE_LOGGER = "companion"
INPUT_TOPIC = "input"

Payload = dict[str, Any] | Callable[[int], dict[str, Any]]


@dataclass(frozen=True)
class Record:
    leaf: str  # topic under /uavK/
    t_s: float | None  # vehicle time; None: when the vehicle clock becomes known
    payload: Payload
    publish_t_s: float | None = None


@dataclass
class Out:
    commands: list[Command] = field(default_factory=list)
    datagrams: list[bytes] = field(default_factory=list)
    records: list[Record] = field(default_factory=list)


def event_payload(level: str, message: str, name: str, **fields: Any) -> Callable[[int], dict]:
    """A foxglove.Log event (its text a JSON object) stamped with its log_time."""
    text = json.dumps({"event": message, **fields}, default=str)
    return lambda t_ns: log_entry(t_ns, level, text, name)


def pheromone_grid(t_ns: int, values: Any, cell_size_m: float) -> dict[str, Any]:
    """A UAV's own map as a foxglove.Grid in the ENU frame (row 0 south)."""
    return grid_entry(t_ns, values, cell_size_m, "enu", field="pheromone")


def hello_json(h: wire.Hello, raw: bytes, **extra: Any) -> dict[str, Any]:
    """A hello as logged: its decoded fields, and the datagram itself (base64), which also
    carries the pheromone values (cap_companion.hello.decode reads them back)."""
    return {"uav_id": h.uav_id, "seq": h.seq, "t_s": h.t_s, "pos_enu_m": list(h.pos_enu_m),
            "heading_deg": h.heading_deg, "speed_m_s": h.speed_m_s,
            "next_wp_enu_m": list(h.next_wp_enu_m), "patch_center": list(h.patch_center),
            "patch_shape": list(h.patch.shape),
            "raw": base64.b64encode(raw).decode("ascii"), **extra}


# --- the input log -------------------------------------------------------------------------

def telemetry_record(tel: Telemetry, status: VehicleStatus | None,
                     stale: bool = False) -> dict[str, Any]:
    rec: dict[str, Any] = {"kind": "telemetry", "t_s": tel.t_s,
                           "pos_enu_m": list(tel.pos_enu_m), "alt_m": tel.alt_m,
                           "vel_enu_m_s": list(tel.vel_enu_m_s)}
    if status is not None:
        rec["status"] = dataclasses.asdict(status)
    if stale:
        rec["stale"] = True
    return rec


def datagram_record(data: bytes, t_s: float | None, source: str,
                    now_s: float | None = None) -> dict[str, Any]:
    rec: dict[str, Any] = {"kind": "datagram", "t_s": t_s, "source": source,
                           "data": base64.b64encode(data).decode("ascii")}
    if now_s is not None and now_s != t_s:
        rec["now_s"] = now_s
    return rec


def coast_record(t_s: float) -> dict[str, Any]:
    return {"kind": "coast", "t_s": t_s}


def telemetry_of(rec: dict[str, Any]) -> tuple[Telemetry, VehicleStatus | None]:
    """A logged telemetry input back as the objects it was made from."""
    tel = Telemetry(rec["t_s"], tuple(rec["pos_enu_m"]), rec["alt_m"],
                    tuple(rec["vel_enu_m_s"]))
    st = rec.get("status")
    return tel, None if st is None else VehicleStatus(**st)


class CompanionCore:
    """The companion of UAV `uav_id` of the swarm `cfg` describes. Its hellos carry the
    run's `epoch` and this process's `session` (docs/hello.md): both are inputs, so that a
    rerun sends the same bytes."""

    def __init__(self, cfg: LiveConfig, uav_id: int, epoch: int = 0, session: int = 0) -> None:
        self.cfg, self.uav_id = cfg, uav_id
        self.epoch, self.session = epoch, session
        self.run_key = draws.run_key(cfg.seed)
        self.companion = Companion(cfg.swarm, cfg.model, cfg.speed_m_s, cfg.n_uavs, uav_id,
                                   self.run_key, cfg.mission, cfg.radio_model())
        self.key = cfg.hello_key()
        self.keys = cfg.hello_keys(uav_id)
        self.inbox = wire.HelloInbox(swarm_id=cfg.swarm_id, own_id=uav_id, key=self.key,
                                     keys=self.keys)
        hp = cfg.swarm.hello
        patch = ((cfg.swarm.grid.n_cells_y, cfg.swarm.grid.n_cells_x) if hp.patch_cells == 0
                 else (hp.patch_cells, hp.patch_cells))
        self.gate = HelloGate(cfg.hello_guard, epoch=epoch, n_uavs=cfg.n_uavs,
                              own_id=uav_id, patch_shape=patch, period_s=hp.period_s,
                              cell_size_m=cfg.swarm.grid.cell_size_m)
        self.security = SecurityLog(cfg.hello_guard.event_period_s)
        # The last datagrams sent, until their loop-back: that is this companion's own, any
        # other datagram with its id (a second copy included) is someone speaking for it.
        self._sent: deque[bytes] = deque(maxlen=8)
        self.own_loopbacks = 0
        self.unclocked = 0  # hellos heard before this companion knew its vehicle's clock
        self.late = 0  # hellos older than hello_guard.max_age_s when read
        # Admitted hellos whose patch was over hello_guard.max_saturated_cells: not merged.
        self.patches_withheld = 0
        self.name = f"uav{uav_id}/{CORE_LOGGER}"
        self.step_s = 1.0 / cfg.position_rate_hz
        self.last_tel: Telemetry | None = None  # the last position stepped on
        self.tx = self.rx = self.malformed = 0
        self.new_cells: list[list[int]] = []

    # --- inputs -------------------------------------------------------------------------

    def due(self, tel: Telemetry) -> bool:
        """Whether the companion steps on this position: at its position rate, whatever the
        autopilot streams (the batch simulator's physics step, and a CPU cost that does not
        grow with a ground station's 10 Hz)."""
        last = self.last_tel
        return last is None or not 0 <= tel.t_s - last.t_s < 0.9 * self.step_s

    def telemetry(self, tel: Telemetry, status: VehicleStatus | None,
                  stale: bool = False) -> Out:
        """A position report; `status` (needed when `due`) is the vehicle's status then.
        A `stale` one (a newer one was already waiting: the runtime fell behind) is not
        stepped on."""
        if stale or not self.due(tel):
            return Out()
        if status is None:
            raise ValueError(f"telemetry at t_s={tel.t_s} is due a step but has no status")
        self.last_tel = tel
        return self._apply(self.companion.step(tel, status), tel.t_s)

    def coast(self, t_s: float) -> Out:
        return self._apply(self.companion.coast(t_s), t_s)

    def datagram(self, data: bytes, t_s: float | None, source: str = "",
                 now_s: float | None = None) -> Out:
        """A datagram handed over at vehicle time `t_s`, judged by the receiver's clock
        `now_s` (default `t_s`), in the order of docs/hello.md ("Receive path"): everything
        up to the authentication is constant work on the header. Every datagram leaves a
        record (with a checksum where its bytes are not in it), or counts in a security
        event's tally."""
        out = Out()
        now = t_s if now_s is None else now_s
        cfg = self.cfg
        crc = zlib.crc32(data)
        head = wire.peek(data, swarm_id=cfg.swarm_id)
        if head is None:  # not a hello of this swarm, or absurd time or position
            err = wire.frame_error(data, swarm_id=cfg.swarm_id)
            self._refuse(out, err.reason if err is not None else "bad_value", data, source,
                         t_s, now)
            return out
        if head.uav_id == self.uav_id:
            if data in self._sent:  # the multicast loop-back of our own hello
                # Each comes back once: a second copy is someone replaying it.
                self._sent.remove(data)
                self.own_loopbacks += 1
                out.records.append(Record("hello_rx", t_s, {
                    "uav_id": self.uav_id, "bytes": len(data), "fate": "own", "crc32": crc}))
                return out
            self._refuse(out, "impersonation", data, source, t_s, now, head.uav_id)
            return out
        if now is None:  # no clock to judge its time by; the companion is idle anyway
            self.unclocked += 1
            out.records.append(Record("hello_rx", t_s, {
                "uav_id": head.uav_id, "seq": head.seq, "bytes": len(data),
                "fate": "unclocked", "crc32": crc}))
            return out
        reason = self.gate.screen(head, now)
        if reason == LATE:  # this receiver fell behind, or the sender's link did
            self.late += 1
            out.records.append(Record("hello_rx", t_s, {
                "uav_id": head.uav_id, "seq": head.seq, "t_s": head.t_s, "bytes": len(data),
                "fate": "late", "crc32": crc}, head.t_s))
            return out
        if reason is not None:
            self._refuse(out, reason, data, source, t_s, now, head.uav_id)
            return out
        own = self.last_tel.pos_enu_m if self.last_tel is not None else None
        # Over loopback every companion hears every hello; most would never have reached
        # it over the radio, and are logged without being decoded or authenticated.
        fate = self.companion.screen(head.pos_enu_m, own)
        if fate == "range":
            out.records.append(Record("hello_rx", t_s, {
                "uav_id": head.uav_id, "seq": head.seq, "t_s": head.t_s,
                "pos_enu_m": list(head.pos_enu_m), "bytes": len(data), "fate": fate,
                "rx_pos_enu_m": list(own) if own is not None else None,
                # Not decoded, but every byte of it is accounted for.
                "crc32": crc}, head.t_s))
            return out
        hello = self.inbox.accept(data)
        if hello is None:
            err = self.inbox.last_error
            self._refuse(out, err.reason if err is not None else "own", data, source, t_s,
                         now, head.uav_id)
            return out
        reason = self.gate.admit(hello, now)
        if reason is not None:
            self._refuse(out, reason, data, source, t_s, now, hello.uav_id)
            return out
        withheld = self.gate.patch_saturated(hello)
        if withheld:
            # Its table entry is stored, its patch not merged (a zero patch merges nothing):
            # genuine swarms leaving their start send such patches too.
            self.patches_withheld += 1
            hello = dataclasses.replace(hello, patch=np.zeros_like(hello.patch))
        # The keyed loss draw only matters when hellos can be lost.
        lossy = cfg.radio.loss_probability > 0 and hello.uav_id < cfg.n_uavs
        draw = (loss_draw(self.run_key, hello.uav_id, self.uav_id, cfg.n_uavs, hello.seq)
                if lossy else 1.0)
        fate = self.companion.hear(hello, own, draw, 0.0 if t_s is None else t_s)
        if fate == "queued":
            self.rx += 1
        # `raw` keeps the patch as sent: a reader must know it never reached the map.
        marks = {"patch_withheld": True} if withheld else {}
        out.records.append(Record("hello_rx", t_s, hello_json(
            hello, data, fate=fate, rx_pos_enu_m=list(own) if own is not None else None,
            **marks), hello.t_s))
        return out

    def _refuse(self, out: Out, reason: str, data: bytes, source: str, t_s: float | None,
                now: float | None, sender: int | None = None) -> None:
        """A datagram refused as suspicious: counted, and logged on /uavK/events (the first
        of each reason, then one per hello_guard.event_period_s with the count between)."""
        self.malformed += 1
        unlogged = self.security.note(reason, 0.0 if now is None else now)
        if unlogged is not None:
            out.records.append(Record("events", t_s, event_payload(
                "warning", "hello dropped", self.name, reason=reason, sender=sender,
                source=source, bytes=len(data), crc32=zlib.crc32(data),
                unlogged_before=unlogged, security=True)))

    def encode_hello(self, h: wire.Hello) -> bytes:
        """The datagram this companion sends for `h`: version 2, with this run's epoch and
        this process's session, tagged or signed as the swarm authenticates."""
        h = dataclasses.replace(h, epoch=self.epoch, session=self.session)
        return wire.encode(h, swarm_id=self.cfg.swarm_id, key=self.key, keys=self.keys)

    # --- outputs ------------------------------------------------------------------------

    def _apply(self, step: StepOutput, t_s: float) -> Out:
        out = Out()
        for cmd in step.commands:
            if cmd.kind == "none":
                out.records.append(Record("events", t_s, event_payload(
                    "error", "vehicle refused", self.name, why=cmd.reason)))
                continue
            out.commands.append(cmd)
            out.records.append(Record("command", t_s, {
                "t_s": t_s, "kind": cmd.kind, "mode": cmd.mode,
                "target_enu_m": list(cmd.target_enu_m), "alt_m": cmd.alt_m,
                "speed_m_s": cmd.speed_m_s, "reason": cmd.reason}))
        for h in step.hellos:
            data = self.encode_hello(h)
            self._sent.append(data)
            out.datagrams.append(data)
            self.tx += 1
            out.records.append(Record("hello_tx", h.t_s, hello_json(h, data)))
        cell_m = self.cfg.swarm.grid.cell_size_m
        for topic, rec in step.records:
            if topic == "pheromone":
                out.records.append(Record("pheromone", rec["t_s"], functools.partial(
                    pheromone_grid, values=rec["map"], cell_size_m=cell_m)))
            elif topic == "events":
                fields = dict(rec)
                message = fields.pop("event")
                out.records.append(Record("events", rec["t_s"], event_payload(
                    "info", message, self.name, **fields)))
            else:
                if topic == "cells":
                    self.new_cells.append(rec["cell"])
                out.records.append(Record(topic, rec["t_s"], rec))
        return out
