"""The one MCAP writer of cap-swarm (simulator and companion), and `mcap-salvage`.

Conventions (DESIGN.md, "MCAP conventions"):
  - JSON channels with named schemas (encoding ``jsonschema``). Foxglove picks panels by
    schema name, so `foxglove.LocationFix`, `foxglove.Log` and `foxglove.Grid` channels use
    those names; everything else uses the caller's own schema names.
  - Raw-bytes channels (no schema) for captured traffic such as MAVLink.
  - log_time is the run's time anchor (UTC ns) + simulated time (swarm_shared/timebase.py);
    publish_time is the sender's stamp and defaults to log_time.
  - The run's resolved config as attachment `config.yaml`, key facts as metadata `run`.
  - A killed writer loses at most about `flush_interval_s` of data: chunks are closed and
    written out at least that often (on writes, and whenever the owner calls
    `maybe_flush`). `mcap-salvage IN OUT` recovers every complete chunk of a truncated file.
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import math
import struct
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

LIBRARY = "cap-swarm mcap_log"
JSON_SCHEMA_ENCODING = "jsonschema"
JSON_MESSAGE_ENCODING = "json"
# The fixed fields of an MCAP Message record (channel id, sequence, log and publish time), as
# the writer packs them: packed here first, a value that does not fit costs its own record and
# never a half-written one in the middle of the file.
_MESSAGE_FIELDS = struct.Struct("<HIQQ")
_log = logging.getLogger("cap.mcap_log")

_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}

# The subset of Foxglove's JSON schemas these files use, written out here so the files are
# self-describing; field names and enums follow the published foxglove schemas.
FOXGLOVE_SCHEMAS: dict[str, dict] = {
    "foxglove.LocationFix": {
        "title": "foxglove.LocationFix", "type": "object",
        "description": "A navigation satellite fix for any Global Navigation Satellite System",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "latitude": {"type": "number", "description": "Latitude in degrees"},
            "longitude": {"type": "number", "description": "Longitude in degrees"},
            "altitude": {"type": "number", "description": "Altitude in meters"},
            "position_covariance": {"type": "array", "items": {"type": "number"},
                                    "minItems": 9, "maxItems": 9},
            "position_covariance_type": {"type": "integer", "enum": [0, 1, 2, 3]},
        },
    },
    "foxglove.Log": {
        "title": "foxglove.Log", "type": "object", "description": "A log message",
        "properties": {
            "timestamp": _TIME,
            "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5],
                      "description": "UNKNOWN, DEBUG, INFO, WARNING, ERROR, FATAL"},
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
    },
    "foxglove.Grid": {
        "title": "foxglove.Grid", "type": "object",
        "description": "A 2D grid of data",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": {"type": "object", "properties": {"position": _VEC3,
                                                      "orientation": _QUAT}},
            "column_count": {"type": "integer", "minimum": 0},
            "cell_size": {"type": "object", "properties": {"x": {"type": "number"},
                                                           "y": {"type": "number"}}},
            "row_stride": {"type": "integer", "minimum": 0},
            "cell_stride": {"type": "integer", "minimum": 0},
            "fields": {"type": "array", "items": {"type": "object", "properties": {
                "name": {"type": "string"}, "offset": {"type": "integer", "minimum": 0},
                "type": {"type": "integer", "description": "foxglove NumericType"}}}},
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    },
}

LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
NUMERIC_FLOAT32 = 7  # foxglove NumericType


def foxglove_time(t_ns: int) -> dict[str, int]:
    t_ns = max(int(t_ns), 0)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def location_fix(t_ns: int, lat_deg: float, lon_deg: float, alt_m: float,
                 frame_id: str = "") -> dict[str, Any]:
    """A foxglove.LocationFix message (position covariance unknown)."""
    return {"timestamp": foxglove_time(t_ns), "frame_id": frame_id, "latitude": lat_deg,
            "longitude": lon_deg, "altitude": alt_m, "position_covariance": [0.0] * 9,
            "position_covariance_type": 0}


def log_entry(t_ns: int, level: str, message: str, name: str = "") -> dict[str, Any]:
    """A foxglove.Log message; level is debug/info/warning/error/fatal."""
    return {"timestamp": foxglove_time(t_ns), "level": LOG_LEVELS.get(level.lower(), 0),
            "message": message, "name": name, "file": "", "line": 0}


def grid_entry(t_ns: int, values_rows_cols: Any, cell_size_m: float, frame_id: str,
               field: str = "value", origin_xy_m: tuple[float, float] = (0.0, 0.0)
               ) -> dict[str, Any]:
    """A foxglove.Grid of float32 values; row 0 is at the origin (south), rows go up."""
    import numpy as np  # only grid users need numpy here

    data = np.ascontiguousarray(values_rows_cols, dtype="<f4")
    cols = data.shape[1]
    return {"timestamp": foxglove_time(t_ns), "frame_id": frame_id,
            "pose": {"position": {"x": origin_xy_m[0], "y": origin_xy_m[1], "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "column_count": cols, "cell_size": {"x": cell_size_m, "y": cell_size_m},
            "row_stride": cols * 4, "cell_stride": 4,
            "fields": [{"name": field, "offset": 0, "type": NUMERIC_FLOAT32}],
            "data": base64.b64encode(data.tobytes()).decode("ascii")}


def _finite(obj: Any) -> Any:
    """NaN and infinities have no JSON spelling: they become null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def encode_json(obj: Any) -> bytes:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")
    except ValueError:
        return json.dumps(_finite(obj), separators=(",", ":")).encode("utf-8")


class McapLog:
    """Append-only MCAP file with named JSON and raw channels.

    Topics are registered on first use (`json_channel` / `raw_channel`), written with
    `write` / `write_raw`, and the file is finished by `close` (also on `with` exit).
    """

    def __init__(self, path: str | Path, *, flush_interval_s: float = 1.0,
                 compression: str = "zstd", chunk_size: int = 1 << 20,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                 "none": CompressionType.NONE}
        if compression not in kinds:
            raise ValueError(f"compression must be one of {sorted(kinds)}")
        self.path = Path(path)
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=kinds[compression])
        self._writer.start(profile="", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._encodings: dict[str, str] = {}
        self._clock = wall_clock
        self._flush_interval_s = flush_interval_s
        self._last_flush = wall_clock()
        self._closed = False
        self.messages_written = 0
        # Records refused before any byte was written (a time that fits no u64, data that is
        # not bytes): a bad value costs its record, never the file.
        self.records_refused = 0
        self.last_refusal = ""
        self.flushes = 0  # chunks closed and written so far (a kill loses at most the rest)

    # --- channels -------------------------------------------------------------------------

    def json_channel(self, topic: str, schema_name: str,
                     schema: Mapping[str, Any] | None = None) -> int:
        """Register (once) a JSON channel whose schema is `schema_name`; Foxglove's
        well-known schemas are filled in when `schema` is None."""
        if topic in self._channels:
            return self._channels[topic]
        if schema is None:
            schema = FOXGLOVE_SCHEMAS.get(schema_name, {"title": schema_name,
                                                        "type": "object"})
        schema_id = self._schemas.get(schema_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                schema_name, JSON_SCHEMA_ENCODING, encode_json(dict(schema)))
            self._schemas[schema_name] = schema_id
        channel_id = self._writer.register_channel(topic, JSON_MESSAGE_ENCODING, schema_id)
        self._channels[topic] = channel_id
        self._encodings[topic] = JSON_MESSAGE_ENCODING
        return channel_id

    def raw_channel(self, topic: str, message_encoding: str = "application/octet-stream",
                    metadata: Mapping[str, str] | None = None) -> int:
        """Register (once) a schema-less channel carrying raw bytes."""
        if topic in self._channels:
            return self._channels[topic]
        channel_id = self._writer.register_channel(topic, message_encoding, 0,
                                                   dict(metadata or {}))
        self._channels[topic] = channel_id
        self._encodings[topic] = message_encoding
        return channel_id

    # --- writing --------------------------------------------------------------------------

    def _channel_of(self, topic: str, want_json: bool) -> int:
        channel_id = self._channels.get(topic)
        if channel_id is None:
            raise KeyError(f"MCAP topic {topic!r} was not registered")
        if (self._encodings[topic] == JSON_MESSAGE_ENCODING) != want_json:
            kind = "JSON" if want_json else "raw"
            raise TypeError(f"MCAP topic {topic!r} is not a {kind} channel")
        return channel_id

    def write(self, topic: str, log_time_ns: int, obj: Any,
              publish_time_ns: int | None = None) -> bool:
        """Write one JSON message (dicts, lists, numbers; NaN becomes null). False when the
        record was refused (see `_add`)."""
        channel_id = self._channel_of(topic, True)
        try:
            data = encode_json(obj)
        except (TypeError, ValueError, RecursionError) as exc:
            return self._refuse(topic, f"not JSON-encodable: {exc}")
        return self._add(channel_id, log_time_ns, data, publish_time_ns, topic)

    def write_json_bytes(self, topic: str, log_time_ns: int, data: bytes,
                         publish_time_ns: int | None = None) -> bool:
        """Write a message already encoded as JSON (hot paths format it themselves)."""
        return self._add(self._channel_of(topic, True), log_time_ns, data, publish_time_ns,
                         topic)

    def write_raw(self, topic: str, log_time_ns: int, data: bytes,
                  publish_time_ns: int | None = None) -> bool:
        return self._add(self._channel_of(topic, False), log_time_ns, data, publish_time_ns,
                         topic)

    def _refuse(self, topic: str, why: str) -> bool:
        self.records_refused += 1
        self.last_refusal = f"{topic}: {why}"
        if self.records_refused == 1 or self.records_refused % 1000 == 0:
            _log.warning("%s: MCAP record refused (%d so far): %s", self.path,
                         self.records_refused, self.last_refusal)
        return False

    def _add(self, channel_id: int, log_time_ns: int, data: bytes,
             publish_time_ns: int | None, topic: str = "") -> bool:
        """Add one message; every field is checked and packed before the writer sees it, so a
        value that cannot be encoded is refused (counted in `records_refused`, False) with
        the file intact. A caller bug (unknown topic, closed file) still raises."""
        if self._closed:
            raise ValueError(f"MCAP file {self.path} is closed")
        if not isinstance(data, bytes | bytearray | memoryview):
            return self._refuse(topic, f"data is {type(data).__name__}, not bytes")
        try:
            log_time = max(int(log_time_ns), 0)
            publish = log_time if publish_time_ns is None else max(int(publish_time_ns), 0)
            _MESSAGE_FIELDS.pack(channel_id, 0, log_time, publish)
        except (struct.error, OverflowError, ValueError, TypeError) as exc:
            return self._refuse(topic, f"log_time {log_time_ns!r} / publish_time "
                                f"{publish_time_ns!r} do not fit an MCAP record: {exc}")
        self._writer.add_message(channel_id, log_time=log_time, data=bytes(data),
                                 publish_time=publish)
        self.messages_written += 1
        self.maybe_flush()
        return True

    def attach(self, name: str, data: bytes | str, media_type: str = "application/yaml",
               log_time_ns: int = 0) -> None:
        """An attachment such as the run's `config.yaml` (stored outside chunks)."""
        payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
        self._writer.add_attachment(create_time=time.time_ns(), log_time=int(log_time_ns),
                                    name=name, media_type=media_type, data=payload)
        self._file.flush()

    def metadata(self, name: str, values: Mapping[str, object]) -> None:
        """A metadata record (string -> string map), e.g. the run's key facts as `run`."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})
        self._file.flush()

    def maybe_flush(self) -> None:
        """Close the open chunk if the last flush is older than the flush interval."""
        now = self._clock()
        if now - self._last_flush >= self._flush_interval_s:
            self.flush()

    def flush(self) -> None:
        if self._closed:
            return
        self._writer.flush()
        self._last_flush = self._clock()
        self.flushes += 1

    def close(self) -> None:
        """Finish the file (summary, footer) and close it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


# --- salvage --------------------------------------------------------------------------------

def salvage(src: str | Path, dst: str | Path) -> dict[str, Any]:
    """Copy every complete record of a possibly truncated MCAP file into a valid one.

    Reads sequentially with mcap's StreamReader (which needs no summary) and stops at the
    first incomplete or corrupt record. Returns counts and the reason reading stopped.
    """
    counts = {"schemas": 0, "channels": 0, "messages": 0, "attachments": 0, "metadata": 0}
    stop = "end of file"
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        writer = Writer(fout, compression=CompressionType.ZSTD)
        writer.start(profile="", library=LIBRARY + " salvage")
        try:
            for record in StreamReader(fin, skip_magic=False).records:
                if isinstance(record, Schema):
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data)
                        counts["schemas"] += 1
                elif isinstance(record, Channel):
                    if record.id not in channel_ids:
                        channel_ids[record.id] = writer.register_channel(
                            record.topic, record.message_encoding,
                            schema_ids.get(record.schema_id, 0), dict(record.metadata))
                        counts["channels"] += 1
                elif isinstance(record, Message):
                    channel = channel_ids.get(record.channel_id)
                    if channel is not None:
                        writer.add_message(channel, log_time=record.log_time,
                                           data=record.data, publish_time=record.publish_time,
                                           sequence=record.sequence)
                        counts["messages"] += 1
                elif isinstance(record, Attachment):
                    writer.add_attachment(record.create_time, record.log_time, record.name,
                                          record.media_type, record.data)
                    counts["attachments"] += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    counts["metadata"] += 1
                elif isinstance(record, Footer):
                    break
        except Exception as exc:  # a truncated or corrupt record ends the salvage
            stop = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        writer.finish()
    counts["stopped_at"] = stop
    return counts


def salvage_main(argv: list[str] | None = None) -> int:
    """Console script `mcap-salvage IN OUT`."""
    parser = argparse.ArgumentParser(
        prog="mcap-salvage",
        description="Recover every complete chunk of a truncated or killed MCAP file.")
    parser.add_argument("input", help="damaged .mcap file")
    parser.add_argument("output", help="where to write the repaired file")
    args = parser.parse_args(argv)
    if Path(args.input).resolve() == Path(args.output).resolve():
        print("mcap-salvage: output must differ from input", file=sys.stderr)
        return 2
    try:
        counts = salvage(args.input, args.output)
    except OSError as exc:
        print(f"mcap-salvage: {exc}", file=sys.stderr)
        return 1
    print(f"mcap-salvage: {counts['messages']} messages on {counts['channels']} channels, "
          f"{counts['attachments']} attachments, {counts['metadata']} metadata records "
          f"written to {args.output}; input stopped at: {counts['stopped_at']}")
    return 0 if counts["messages"] or counts["channels"] else 1


if __name__ == "__main__":
    sys.exit(salvage_main())
