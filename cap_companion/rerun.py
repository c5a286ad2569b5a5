"""`cap-replay rerun RUN_DIR [--uav K]`: flight-recorder replay, bit for bit.

A companion's log holds everything its runtime fed it (`/uavK/input`: every position
report with, when it stepped on it, the vehicle status it read; every hello datagram with
the vehicle time it was handed over at; every coast tick). Rerun rebuilds the companion from
the file alone (its `config.yaml` attachment and `run` metadata), feeds it those inputs in
their recorded order through the same `CompanionCore` code, and compares every output with
the log, bytes and log_time: commands and their targets, hellos sent (the datagrams),
hellos received (with their fate), decision records, cell entries, map snapshots and the
companion's events. The first divergence is reported with its context (the input that
produced it). A restarted companion's file (uav3-1.mcap) is its own companion.

What is not compared: what the runtime and the link log themselves (MAVLink frames,
command outcomes, link events, the state record's host clock), which depend on the world
outside the companion.
"""

from __future__ import annotations

import base64
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from swarm_shared import timebase
from swarm_shared.mcap_log import encode_json

from . import companion_core as core
from . import replay
from .config import ConfigError
from .hello_gate import epoch_of
from .live_config import LiveConfig, load_live_config

CONTEXT_CHARS = 400


@dataclass
class FileLog:
    """What rerun reads of one companion file."""

    path: Path
    complete: bool  # finished (summary and footer), not cut by a kill
    meta: dict[str, str]
    config_yaml: str | None
    inputs: list[tuple[int, dict[str, Any]]] = field(default_factory=list)  # (log_time, rec)
    outputs: dict[str, list[tuple[int, int, bytes]]] = field(default_factory=dict)


def _records(path: Path) -> tuple[bool, list]:
    """Every record of a file in write order, and whether the file was finished."""
    with open(path, "rb") as f:
        try:
            complete = make_reader(f).get_summary() is not None
        except Exception:  # cut short
            complete = False
        f.seek(0)
        out = []
        try:
            out.extend(StreamReader(f, skip_magic=False).records)
        except Exception:  # the cut: keep what was complete
            complete = False
    return complete, out


def read_file(path: Path) -> FileLog:
    complete, records = _records(path)
    log = FileLog(path, complete, {}, None)
    channels: dict[int, str] = {}
    for r in records:
        if isinstance(r, Channel):
            channels[r.id] = r.topic
        elif isinstance(r, Metadata) and r.name == "run":
            log.meta = dict(r.metadata)
        elif isinstance(r, Attachment) and r.name == "config.yaml":
            log.config_yaml = r.data.decode("utf-8")
    uav = log.meta.get("uav_id")
    if uav is None:
        raise ValueError(f"{path}: no run metadata with uav_id (not a companion log?)")
    prefix = f"/uav{int(uav)}/"
    wanted = {prefix + leaf for leaf in core.OUTPUT_TOPICS}
    for r in records:
        if not isinstance(r, Message) or r.channel_id not in channels:
            continue
        topic = channels[r.channel_id]
        if topic == prefix + core.INPUT_TOPIC:
            log.inputs.append((r.log_time, _json(r.data)))
        elif topic in wanted:
            if topic.endswith("/events") and not _core_event(r.data):
                continue  # the runtime's and the link's own events
            log.outputs.setdefault(topic.removeprefix(prefix), []).append(
                (r.log_time, r.publish_time, bytes(r.data)))
    return log


def _json(data: bytes) -> Any:
    import json

    return json.loads(data)


def _core_event(data: bytes) -> bool:
    return str(_json(data).get("name", "")).endswith("/" + core.CORE_LOGGER)


@dataclass
class Divergence:
    topic: str
    index: int  # the n-th record on that topic
    input_index: int | None  # the input that produced the rerun's record (None: none did)
    input: dict[str, Any] | None
    logged: dict[str, Any] | None
    rerun: dict[str, Any] | None

    def as_dict(self) -> dict[str, Any]:
        return {"topic": self.topic, "index": self.index, "input_index": self.input_index,
                "input": self.input, "logged": self.logged, "rerun": self.rerun}


def _shown(item: tuple[int, int, bytes] | None, anchor: int) -> dict[str, Any] | None:
    if item is None:
        return None
    log_time, publish, data = item
    return {"t_s": timebase.sim_time_s(anchor, log_time),
            "publish_t_s": timebase.sim_time_s(anchor, publish),
            "data": data[:CONTEXT_CHARS].decode("utf-8", "replace")}


def _input_shown(rec: dict[str, Any]) -> dict[str, Any]:
    shown = dict(rec)
    if "data" in shown:
        shown["data"] = shown["data"][:80] + ("..." if len(shown["data"]) > 80 else "")
    return shown


def _keys_of_this_run(cfg: LiveConfig, uav_id: int, run_dir: Path) -> LiveConfig:
    """`cfg` with its hello key files where they are now. The logged config names them as
    the launcher saw them (cap-swarm: logs/<run>/keys/uav<K>.key, relative to where it ran),
    so a run directory read from elsewhere, or moved, finds its own keys/ (or a shared HMAC
    key beside its files) instead. Re-made hellos are compared byte for byte, signatures
    included, so a companion's own key is needed: ConfigError naming both places if absent."""
    private = cfg.hello_private_key_file
    if private is not None:
        logged = Path(private.replace("{uav_id}", str(uav_id)))
        if not logged.exists():
            here = run_dir / "keys" / logged.name
            if not here.exists():
                raise ConfigError(
                    f"hello_private_key_file: UAV {uav_id}'s signing key, needed to re-make "
                    f"its hellos, is neither at {logged} (as logged) nor at {here}")
            cfg = dataclasses.replace(cfg, hello_private_key_file=str(
                run_dir / "keys" / Path(private).name))
    shared = cfg.hello_key_file
    if shared is not None and not Path(shared).exists():
        here = run_dir / Path(shared).name
        if not here.exists():
            raise ConfigError(f"hello_key_file: the swarm's HMAC key, needed to re-make the "
                              f"hellos, is neither at {shared} (as logged) nor at {here}")
        cfg = dataclasses.replace(cfg, hello_key_file=str(here))
    return cfg


def rerun_file(path: Path) -> dict[str, Any]:
    """Re-run one companion from its file; the result names the first divergence."""
    log = read_file(path)
    if "uav_id" not in log.meta:
        raise ValueError(f"{path}: no uav_id in the run metadata (not a companion's file?)")
    uav_id = int(log.meta["uav_id"])
    anchor = timebase.log_anchor_ns(log.meta)
    result: dict[str, Any] = {"file": path.name, "uav": uav_id, "complete": log.complete,
                              "inputs": len(log.inputs)}
    if not log.inputs:
        result.update(identical=False, error=f"no recorded inputs (/uav{uav_id}/input): a log "
                      "from before the flight recorder, or a companion that never ran")
        return result
    if log.config_yaml is None:
        raise ValueError(f"{path}: no config.yaml attachment")
    cfg = _keys_of_this_run(load_live_config(yaml.safe_load(log.config_yaml)), uav_id,
                            path.parent)
    run_id = log.meta.get("run_id")
    if not run_id:
        raise ValueError(f"{path}: no run_id in the run metadata, so the hello epoch "
                         "cannot be rebuilt (not a companion's flight recorder file?)")
    companion = core.CompanionCore(
        cfg, uav_id, epoch=epoch_of(str(run_id)),
        session=int(log.meta.get("hello_session", 0)))
    # Records made before the vehicle clock was known are stamped with the first position.
    first_t = next((rec["t_s"] for _, rec in log.inputs if rec["kind"] == "telemetry"), 0.0)
    produced: dict[str, list[tuple[int, int, bytes]]] = {}
    made_by: dict[str, list[int]] = {}
    first_input_divergence: Divergence | None = None
    for i, (log_time, rec) in enumerate(log.inputs):
        kind = rec.get("kind")
        t_s = rec.get("t_s")
        # The input record's own stamp is the runtime's: it must agree with its time.
        want = timebase.log_time_ns(anchor, first_t if t_s is None else t_s)
        if log_time != want and first_input_divergence is None:
            first_input_divergence = Divergence(
                core.INPUT_TOPIC, i, i, _input_shown(rec),
                {"t_s": timebase.sim_time_s(anchor, log_time)},
                {"t_s": timebase.sim_time_s(anchor, want)})
        try:
            if kind == "telemetry":
                tel, status = core.telemetry_of(rec)
                stale = bool(rec.get("stale", False))
                if status is not None and (stale or not companion.due(tel)):
                    raise ValueError("a status was logged for a position the companion "
                                     "does not step on")
                out = companion.telemetry(tel, status, stale)
            elif kind == "datagram":
                out = companion.datagram(base64.b64decode(rec["data"]), t_s,
                                         rec.get("source", ""), rec.get("now_s", t_s))
            elif kind == "coast":
                out = companion.coast(t_s)
            else:
                raise ValueError(f"unknown input kind {kind!r}")
        except (KeyError, TypeError, ValueError) as exc:
            result.update(identical=False, first_divergence=Divergence(
                core.INPUT_TOPIC, i, i, _input_shown(rec), None,
                {"error": f"{type(exc).__name__}: {exc}"}).as_dict())
            return result
        for r in out.records:
            t = first_t if r.t_s is None else r.t_s
            t_ns = timebase.log_time_ns(anchor, t)
            pub = t_ns if r.publish_t_s is None else timebase.log_time_ns(anchor, r.publish_t_s)
            obj = r.payload(t_ns) if callable(r.payload) else r.payload
            produced.setdefault(r.leaf, []).append((t_ns, pub, encode_json(obj)))
            made_by.setdefault(r.leaf, []).append(i)
    divergences = [] if first_input_divergence is None else [first_input_divergence]
    counts = {}
    for leaf in core.OUTPUT_TOPICS:
        logged = log.outputs.get(leaf, [])
        again = produced.get(leaf, [])
        counts[leaf] = len(logged)
        n = min(len(logged), len(again))
        k = next((j for j in range(n) if logged[j] != again[j]), None)
        if k is None and len(logged) != len(again):
            if len(again) > len(logged) and not log.complete:
                continue  # a cut file lost the last records it made
            k = n
        if k is not None:
            by = made_by.get(leaf, [])
            idx = by[k] if k < len(by) else None
            divergences.append(Divergence(
                leaf, k, idx, _input_shown(log.inputs[idx][1]) if idx is not None else None,
                _shown(logged[k] if k < len(logged) else None, anchor),
                _shown(again[k] if k < len(again) else None, anchor)))
    result["compared"] = counts
    if not divergences:
        result["identical"] = True
        return result
    # The first: the one the earliest input produced.
    first = min(divergences, key=lambda d: (d.input_index is None,
                                            d.input_index if d.input_index is not None else 0))
    result.update(identical=False, first_divergence=first.as_dict(),
                  diverging_topics=sorted({d.topic for d in divergences}))
    return result


def rerun_run(run_dir: Path, uav_id: int | None = None) -> list[dict[str, Any]]:
    """Re-run every companion of a run (or UAV `uav_id`'s), file by file."""
    files = replay.uav_files(run_dir)
    if uav_id is not None and uav_id not in files:
        raise FileNotFoundError(f"{run_dir}: no log of UAV {uav_id}")
    chosen = [uav_id] if uav_id is not None else sorted(files)
    return [rerun_file(p) for k in chosen for p in files[k]]
