"""What `/uav<K>/input` costs in a companion's MCAP file (docs/logs.md, "What the flight
recorder costs").

    python benchmarks/input_cost.py logs/<run-id>/uav0.mcap [...]

Each file is rewritten with the writer the companion uses (swarm_shared.mcap_log.McapLog),
cut into chunks at the original's chunk boundaries (the live writer closes one every wall
second, so the compression context is the same), with and without the input topic, and
with lz4 in place of zstd.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from collections.abc import Callable

from mcap.reader import make_reader

from swarm_shared.mcap_log import McapLog


def rewrite(path: str, keep: Callable[[str], bool] = lambda topic: True,
            compression: str = "zstd") -> int:
    """Bytes of `path` rewritten with the topics `keep` accepts."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, f"{path}: no summary (mcap-salvage it first)"
        ends = sorted(ci.message_end_time for ci in summary.chunk_indexes)
        fd, out = tempfile.mkstemp(suffix=".mcap")
        os.close(fd)
        log = McapLog(out, compression=compression, chunk_size=1 << 40,
                      flush_interval_s=float("inf"))
        for ch in summary.channels.values():
            if not keep(ch.topic):
                continue
            if ch.message_encoding == "json":
                schema = summary.schemas[ch.schema_id]
                log.json_channel(ch.topic, schema.name, json.loads(schema.data))
            else:
                log.raw_channel(ch.topic, ch.message_encoding, ch.metadata)
        k = 0
        for _, ch, msg in reader.iter_messages(log_time_order=False):  # in file order
            while k < len(ends) and msg.log_time > ends[k]:
                log.flush()
                k += 1
            if not keep(ch.topic):
                continue
            if ch.message_encoding == "json":
                log.write_json_bytes(ch.topic, msg.log_time, msg.data, msg.publish_time)
            else:
                log.write_raw(ch.topic, msg.log_time, msg.data, msg.publish_time)
        log.close()
    size = os.path.getsize(out)
    os.unlink(out)
    return size


def main(paths: list[str]) -> None:
    for path in paths:
        full = rewrite(path)
        bare = rewrite(path, keep=lambda topic: not topic.endswith("/input"))
        lz4 = rewrite(path, compression="lz4")
        print(f"{path}: {os.path.getsize(path)} B as written, {full} B rewritten, {bare} B "
              f"without /input: the input adds {100 * (full - bare) / bare:.1f} %; "
              f"lz4 instead of zstd: {100 * (lz4 - full) / full:+.1f} %")


if __name__ == "__main__":
    main(sys.argv[1:])
