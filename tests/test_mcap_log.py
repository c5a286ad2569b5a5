"""The shared MCAP writer, read back with mcap's own reader; salvage of a killed writer."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from swarm_shared.mcap_log import (
    McapLog,
    grid_entry,
    location_fix,
    log_entry,
    salvage,
    salvage_main,
)

ROOT = Path(__file__).resolve().parents[1]


def read_all(path: Path) -> tuple[list, object]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        out = [(schema, channel, msg) for schema, channel, msg in reader.iter_messages()]
        attachments = list(reader.iter_attachments())
        metadata = list(reader.iter_metadata())
    return out, (summary, attachments, metadata)


def test_json_raw_attachment_metadata_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with McapLog(path) as log:
        log.attach("config.yaml", "swarm:\n  n_uavs: 3\n")
        log.metadata("run", {"run_id": "abc", "n_uavs": 3})
        log.json_channel("/uav3/gps", "foxglove.LocationFix")
        log.json_channel("/uav3/state", "cap.UavState", {"type": "object", "properties": {
            "speed_m_s": {"type": "number"}}})
        log.json_channel("/uav3/events", "foxglove.Log")
        log.json_channel("/uav3/pheromone", "foxglove.Grid")
        log.raw_channel("/uav3/mavlink", "mavlink2")
        log.write("/uav3/gps", 1_500_000_000, location_fix(1_500_000_000, -35.1, 149.2, 600.0))
        log.write("/uav3/state", 2_000_000_000, {"speed_m_s": math.nan, "ok": [1.0, math.inf]},
                  publish_time_ns=1_900_000_000)
        log.write("/uav3/events", 2_500_000_000, log_entry(2_500_000_000, "warning", "hi"))
        log.write("/uav3/pheromone", 3_000_000_000, grid_entry(
            3_000_000_000, np.arange(6, dtype=float).reshape(2, 3), 100.0, "map"))
        log.write_raw("/uav3/mavlink", 3_500_000_000, b"\xfd\x09raw")
        with pytest.raises(KeyError, match="not registered"):
            log.write("/nope", 0, {})
        with pytest.raises(TypeError, match="not a JSON channel"):
            log.write("/uav3/mavlink", 0, {})
    msgs, (summary, attachments, metadata) = read_all(path)
    by_topic = {c.topic: (s, c, m) for s, c, m in msgs}
    schema, channel, msg = by_topic["/uav3/gps"]
    assert schema.name == "foxglove.LocationFix" and schema.encoding == "jsonschema"
    assert channel.message_encoding == "json"
    assert "latitude" in json.loads(schema.data)["properties"]
    fix = json.loads(msg.data)
    assert fix["latitude"] == -35.1 and fix["timestamp"] == {"sec": 1, "nsec": 500_000_000}
    assert msg.log_time == 1_500_000_000
    state = json.loads(by_topic["/uav3/state"][2].data)
    assert state == {"speed_m_s": None, "ok": [1.0, None]}  # NaN has no JSON spelling
    assert by_topic["/uav3/state"][2].publish_time == 1_900_000_000
    assert json.loads(by_topic["/uav3/events"][2].data)["level"] == 3
    grid = json.loads(by_topic["/uav3/pheromone"][2].data)
    assert grid["column_count"] == 3 and grid["row_stride"] == 12
    raw_schema, raw_channel, raw = by_topic["/uav3/mavlink"]
    assert raw_schema is None and raw_channel.message_encoding == "mavlink2"
    assert raw.data == b"\xfd\x09raw"
    assert [a.name for a in attachments] == ["config.yaml"]
    assert attachments[0].data == b"swarm:\n  n_uavs: 3\n"
    assert metadata[0].name == "run" and metadata[0].metadata == {"run_id": "abc",
                                                                  "n_uavs": "3"}
    assert summary.statistics.message_count == 5


def test_chunks_are_flushed_at_the_flush_interval(tmp_path: Path) -> None:
    now = [0.0]
    path = tmp_path / "flush.mcap"
    log = McapLog(path, flush_interval_s=1.0, wall_clock=lambda: now[0])
    log.json_channel("/t", "cap.T", {"type": "object"})
    size = path.stat().st_size
    for k in range(30):
        now[0] = k * 0.25
        log.write("/t", k, {"k": k})
        if k == 3:
            assert path.stat().st_size == size  # still in the open chunk
    assert path.stat().st_size > size  # closed chunks reached the file before close()
    log.close()
    log.close()  # idempotent
    _, (summary, _a, _m) = read_all(path)
    assert len(summary.chunk_indexes) >= 7
    with pytest.raises(ValueError, match="closed"):
        log.write("/t", 0, {})


WRITER = """
import sys, time
from swarm_shared.mcap_log import McapLog
log = McapLog(sys.argv[1], flush_interval_s=0.2)
log.attach("config.yaml", "a: 1\\n")
log.metadata("run", {"id": "killed"})
log.json_channel("/uav1/gps", "foxglove.LocationFix")
n = 0
flushed = 0
while True:
    log.write("/uav1/gps", n * 1000, {"latitude": n, "longitude": 0.0, "altitude": 0.0})
    n += 1
    if log.flushes != flushed:
        flushed = log.flushes
        print(n, flush=True)
    time.sleep(0.001)
"""


def test_sigkilled_writer_is_salvaged(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE,
                            text=True, env=env, cwd=ROOT)
    flushed_counts = []
    deadline = time.monotonic() + 30
    while len(flushed_counts) < 3 and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line:
            flushed_counts.append(int(line))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stdout.close()
    assert len(flushed_counts) == 3
    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017 - any reader error
        summary = make_reader(f).get_summary()
        if summary is None:
            raise ValueError("no summary")
    fixed = tmp_path / "fixed.mcap"
    assert salvage_main([str(path), str(fixed)]) == 0
    msgs, (summary, attachments, metadata) = read_all(fixed)
    # Everything written before the last flush the writer reported survives, in order.
    assert len(msgs) >= flushed_counts[-1] - 1
    values = [json.loads(m.data)["latitude"] for _s, _c, m in msgs]
    assert values == list(range(len(values)))
    assert msgs[0][0].name == "foxglove.LocationFix"
    assert [a.name for a in attachments] == ["config.yaml"]
    assert metadata[0].metadata == {"id": "killed"}
    assert summary.statistics.message_count == len(msgs)


def test_salvage_reports_what_it_could_not_read(tmp_path: Path, capsys) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file")
    assert salvage_main([str(junk), str(tmp_path / "out.mcap")]) == 1
    assert "InvalidMagic" in capsys.readouterr().out
    good = tmp_path / "good.mcap"
    with McapLog(good) as log:
        log.json_channel("/a", "cap.A", {"type": "object"})
        log.write("/a", 5, {"x": 1})
    counts = salvage(good, tmp_path / "copy.mcap")
    assert counts["messages"] == 1 and counts["stopped_at"] == "end of file"
    assert salvage_main([str(good), str(good)]) == 2


def test_chunks_are_zstd_compressed_and_every_chunk_keeps_its_message_indexes(tmp_path: Path):
    """Compression is on by default (a companion's /uavK/input is mostly hello datagrams,
    which zstd takes back to about their own entropy), and message indexes stay: they cost
    16 bytes a message, but Foxglove refuses chunks without them (docs/logs.md, "What the
    flight recorder costs")."""
    path = tmp_path / "c.mcap"
    with McapLog(path) as log:
        log.json_channel("/uav0/input", "cap.CompanionInput")
        log.raw_channel("/uav0/mavlink", "application/x-mavlink")
        for n in range(500):
            log.write("/uav0/input", 10**18 + n * 10**7, {"kind": "coast", "t_s": n / 100})
            log.write_raw("/uav0/mavlink", 10**18 + n * 10**7, bytes([0xFD, n % 256]) * 8)
            if n % 100 == 99:
                log.flush()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == 5
    for ci in summary.chunk_indexes:
        assert ci.compression == "zstd" and ci.compressed_size < ci.uncompressed_size
        assert set(ci.message_index_offsets) == set(summary.channels)
