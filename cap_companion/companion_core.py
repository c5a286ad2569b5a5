"""What a companion process does between what its runtime is fed and what it logs and
sends, with no I/O: the `Companion`, the hello inbox and codec, the step rate, and the log
records of its outputs. The runtime (runtime.py) feeds it live and writes its outputs;
`cap-replay rerun` (rerun.py) feeds it the inputs the runtime logged and compares its
outputs with those in the log, bit for bit.

Inputs, each logged on `/uavK/input` before it is fed (`input_record`):
  telemetry(tel, status)   every position report; `status` only when the companion steps
                           on it (`due`), as the runtime read it then; `stale` when a
                           newer one was already waiting (the runtime fell behind)
  datagram(data, t_s)      every hello datagram, with the vehicle time it is handed over at
                           (None before the vehicle clock is known)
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
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from . import hello as wire
from .adapters.mcap_log import grid_entry, log_entry
from .companion import Command, Companion, StepOutput, Telemetry, VehicleStatus
from .core import draws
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


def datagram_record(data: bytes, t_s: float | None, source: str) -> dict[str, Any]:
    return {"kind": "datagram", "t_s": t_s, "source": source,
            "data": base64.b64encode(data).decode("ascii")}


def coast_record(t_s: float) -> dict[str, Any]:
    return {"kind": "coast", "t_s": t_s}


def telemetry_of(rec: dict[str, Any]) -> tuple[Telemetry, VehicleStatus | None]:
    """A logged telemetry input back as the objects it was made from."""
    tel = Telemetry(rec["t_s"], tuple(rec["pos_enu_m"]), rec["alt_m"],
                    tuple(rec["vel_enu_m_s"]))
    st = rec.get("status")
    return tel, None if st is None else VehicleStatus(**st)


class CompanionCore:
    """The companion of UAV `uav_id` of the swarm `cfg` describes."""

    def __init__(self, cfg: LiveConfig, uav_id: int) -> None:
        self.cfg, self.uav_id = cfg, uav_id
        self.run_key = draws.run_key(cfg.seed)
        self.companion = Companion(cfg.swarm, cfg.model, cfg.speed_m_s, cfg.n_uavs, uav_id,
                                   self.run_key, cfg.mission, cfg.radio_model())
        self.key = cfg.hello_key()
        self.inbox = wire.HelloInbox(swarm_id=cfg.swarm_id, own_id=uav_id, key=self.key)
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

    def datagram(self, data: bytes, t_s: float | None, source: str = "") -> Out:
        """A datagram handed over at vehicle time `t_s`."""
        out = Out()
        own = self.last_tel.pos_enu_m if self.last_tel is not None else None
        head = self.inbox.peek(data)
        # Over loopback every companion hears every hello; most would never have reached
        # it over the radio, and are logged without being decoded or authenticated.
        fate = self.companion.screen(head.pos_enu_m, own) if head is not None else None
        if fate == "range":
            assert head is not None
            out.records.append(Record("hello_rx", t_s, {
                "uav_id": head.uav_id, "seq": head.seq, "t_s": head.t_s,
                "pos_enu_m": list(head.pos_enu_m), "bytes": len(data), "fate": fate,
                "rx_pos_enu_m": list(own) if own is not None else None,
                # Not decoded, but every byte of it is accounted for.
                "crc32": zlib.crc32(data)}, head.t_s))
            return out
        errors_before = self.inbox.dropped
        hello = self.inbox.accept(data)
        if hello is None:
            # Every datagram leaves a record, with a checksum where its bytes are not in it.
            if self.inbox.dropped > errors_before and self.inbox.last_error is not None:
                self.malformed += 1
                out.records.append(Record("events", t_s, event_payload(
                    "warning", "hello dropped", self.name,
                    reason=self.inbox.last_error.reason, source=source, bytes=len(data),
                    crc32=zlib.crc32(data))))
            else:  # its own hello, looped back by multicast
                out.records.append(Record("hello_rx", t_s, {
                    "uav_id": self.uav_id, "bytes": len(data), "fate": "own",
                    "crc32": zlib.crc32(data)}))
            return out
        # The keyed loss draw only matters when hellos can be lost.
        cfg = self.cfg
        lossy = cfg.radio.loss_probability > 0 and hello.uav_id < cfg.n_uavs
        draw = (loss_draw(self.run_key, hello.uav_id, self.uav_id, cfg.n_uavs, hello.seq)
                if lossy else 1.0)
        fate = self.companion.hear(hello, own, draw, 0.0 if t_s is None else t_s)
        if fate == "queued":
            self.rx += 1
        out.records.append(Record("hello_rx", t_s, hello_json(
            hello, data, fate=fate, rx_pos_enu_m=list(own) if own is not None else None),
            hello.t_s))
        return out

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
            data = wire.encode(h, swarm_id=self.cfg.swarm_id, key=self.key)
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
