"""A Foxglove WebSocket server (the official `foxglove-sdk`) for a live or replayed swarm.

`LiveView(host, port)` starts the server; `publish(topic, schema_name, message, log_time_ns)`
sends a JSON message on a channel made on first use, with the named schema (the Foxglove
well-known ones, so the Map, 3D and Plot panels pick them up). Topics and schemas are those
of the merged run file (cap_companion/merge.py), so docs/foxglove-layout.json shows either.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

from swarm_shared.mcap_log import FOXGLOVE_SCHEMAS


def parse_host_port(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """`[HOST:]PORT` -> (host, port), with a clear error for anything else."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = default_host, text
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--foxglove {text!r}: [HOST:]PORT with a numeric port") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"--foxglove {text!r}: port outside 0..65535")
    return host or default_host, number


class LiveView:
    """One server, one foxglove context (so two views in a process do not mix).

    `channels` ((topic, schema name, schema or None), ...) are made before the server
    starts. Make every topic known in advance that way: the SDK (0.30) advertises a channel
    made while a client is connected before it lets that client subscribe to it, and a
    subscribe that comes in between is refused ("Unknown channel ID") and never retried by
    the client, whose panel then stays empty (seen: 7 of 100 trials on a loaded host).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765,
                 name: str = "cap-swarm",
                 channels: Iterable[tuple[str, str, dict[str, Any] | None]] = ()) -> None:
        import foxglove  # the SDK is only needed by who serves

        self._fox = foxglove
        self.context = foxglove.Context()
        self._channels: dict[str, Any] = {}
        for topic, schema_name, schema in channels:
            self.channel(topic, schema_name, schema)
        self.server = foxglove.start_server(name=name, host=host, port=port,
                                            context=self.context)
        self.port = self.server.port

    def channel(self, topic: str, schema_name: str, schema: dict[str, Any] | None = None) -> Any:
        """The channel of `topic` (made, and advertised to clients, on first use)."""
        channel = self._channels.get(topic)
        if channel is None:
            body = schema or FOXGLOVE_SCHEMAS.get(schema_name) or {"type": "object"}
            channel = self._channels[topic] = self._fox.Channel(
                topic, message_encoding="json", context=self.context,
                schema=self._fox.Schema(name=schema_name, encoding="jsonschema",
                                        data=json.dumps(body).encode()))
        return channel

    def subscribed(self, topic: str) -> bool:
        """Whether some client subscribes to `topic` now (False for a topic not made yet)."""
        channel = self._channels.get(topic)
        return channel is not None and channel.has_sinks()

    def publish(self, topic: str, schema_name: str, message: dict[str, Any] | bytes,
                log_time_ns: int, schema: dict[str, Any] | None = None) -> None:
        channel = self.channel(topic, schema_name, schema)
        data = message if isinstance(message, bytes) else json.dumps(message).encode()
        channel.log(data, log_time=int(log_time_ns))

    def close(self) -> None:
        self.server.stop()
