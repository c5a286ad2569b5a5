"""Bytes to and from an autopilot for asyncio: TCP (connect), UDP (listen and reply
to the last sender, or send to a fixed address) and serial ports.

This is the transport only; MAVLink framing is pymavlink's parser on top (mavlink_link.py),
so recordings replay through the same decoding as a live link. Nothing here blocks the event
loop: connecting, opening a serial device and waiting between attempts all happen in a
background task, which retries with a capped backoff until `close()`. A write while the link
is down is dropped and counted: the caller's commands have their own retry.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger("cap.mavlink")

KINDS = ("tcp", "udpin", "udpout", "serial")
# A peer that stops reading must not grow our memory without bound: past this many buffered
# bytes, writes are dropped until it drains.
MAX_BUFFERED_BYTES = 1 << 20


@dataclass(frozen=True)
class MavlinkUrl:
    """Where the autopilot is. `kind` is one of KINDS; host/port for the network kinds,
    device/baud for a serial port."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def _port(text: str, url: str) -> int:
    if not text.isdigit():
        raise ValueError(f"mavlink url {url!r}: port {text!r} is not a number")
    port = int(text)
    if not 0 < port < 65536:
        raise ValueError(f"mavlink url {url!r}: port {port} is not in 1..65535")
    return port


def parse_mavlink_url(url: str, default_baud: int = 115200) -> MavlinkUrl:
    """The URL forms ArduPilot's tools use for a companion: tcp:HOST:PORT (connect),
    udpin:HOST:PORT or udp:HOST:PORT (listen), udpout:HOST:PORT (send), and a serial
    device with an optional baud rate, /dev/ttyAMA0,921600 or COM3,57600."""
    text = url.strip()
    head, sep, rest = text.partition(":")
    if sep and head in ("tcp", "udp", "udpin", "udpout"):
        host, sep2, port = rest.rpartition(":")
        if not sep2 or not host:
            raise ValueError(f"mavlink url {url!r}: expected {head}:HOST:PORT")
        kind = "udpin" if head == "udp" else head
        return MavlinkUrl(kind, host=host, port=_port(port, url))
    if text.startswith("/") or text.upper().startswith("COM"):
        device, _, baud = text.partition(",")
        if baud and not baud.isdigit():
            raise ValueError(f"mavlink url {url!r}: baud rate {baud!r} is not a number")
        rate = int(baud) if baud else default_baud
        if rate <= 0:
            raise ValueError(f"mavlink url {url!r}: baud rate must be positive")
        return MavlinkUrl("serial", device=device, baud=rate)
    raise ValueError(f"mavlink url {url!r}: expected tcp:, udpin:, udpout: or udp:HOST:PORT "
                     "or a serial device such as /dev/ttyAMA0,921600")


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, owner: Transport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        if self.owner.url.kind == "udpin":
            self.owner._peer = addr  # replies go to whoever spoke last, as pymavlink's udpin
        self.owner._received(data)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable on udpout while nobody listens yet: not a lost link.
        log.debug("udp error on %s: %s", self.owner.url, exc)


class Transport:
    """One autopilot link. `run()` is the task that keeps it open; `on_bytes` gets whatever
    arrives, `write` sends."""

    def __init__(self, url: MavlinkUrl, on_bytes: Callable[[bytes], None], *,
                 connect_timeout_s: float = 3.0, backoff_min_s: float = 0.2,
                 backoff_max_s: float = 2.0) -> None:
        self.url = url
        self.on_bytes = on_bytes
        self.connect_timeout_s = connect_timeout_s
        self.backoff_min_s, self.backoff_max_s = backoff_min_s, backoff_max_s
        self.counts = {"opens": 0, "losses": 0, "open_failures": 0, "rx_bytes": 0,
                       "tx_bytes": 0, "tx_dropped": 0}
        self.last_error = ""
        self._closing = False
        self._lost: asyncio.Event | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._dgram: asyncio.DatagramTransport | None = None
        self._peer: tuple | None = None
        self._fd: int | None = None
        self._serial = None
        self._out = bytearray()
        self._reading: asyncio.Task | None = None

    @property
    def connected(self) -> bool:
        if self._writer is not None:
            return not self._writer.is_closing()
        if self._dgram is not None:
            return self.url.kind == "udpout" or self._peer is not None
        return self._fd is not None

    # --- keeping it open ------------------------------------------------------------------

    async def run(self) -> None:
        """Open, serve until the link is lost, wait, reopen; until close()."""
        delay = self.backoff_min_s
        while not self._closing:
            self._lost = asyncio.Event()
            try:
                await asyncio.wait_for(self._open(), self.connect_timeout_s)
            except (OSError, TimeoutError, ValueError) as exc:
                self.counts["open_failures"] += 1
                self._note_error(f"cannot open {self.url}: {exc or type(exc).__name__}")
                self._teardown()
                await asyncio.sleep(delay)
                delay = min(2 * delay, self.backoff_max_s)
                continue
            self.counts["opens"] += 1
            self.last_error = ""
            delay = self.backoff_min_s
            log.info("link %s open", self.url)
            await self._lost.wait()
            self._teardown()
            if not self._closing:
                self.counts["losses"] += 1
                log.warning("link %s lost (%s); reopening", self.url, self.last_error)

    def _note_error(self, text: str) -> None:
        if text != self.last_error:
            log.warning("%s", text)
        self.last_error = text

    async def _open(self) -> None:
        kind, loop = self.url.kind, asyncio.get_running_loop()
        if kind == "tcp":
            reader, self._writer = await asyncio.open_connection(self.url.host, self.url.port)
            self._reading = loop.create_task(self._read_stream(reader))
        elif kind in ("udpin", "udpout"):
            addr = {"local_addr" if kind == "udpin" else "remote_addr":
                    (self.url.host, self.url.port)}
            self._dgram, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(self),
                                                                 **addr)
        else:
            self._serial = await asyncio.to_thread(self._open_serial)
            self._fd = self._serial.fileno()
            os.set_blocking(self._fd, False)
            loop.add_reader(self._fd, self._read_fd)

    def _open_serial(self):  # runs in a worker thread: opening a tty may block
        import serial  # pyserial, only needed for serial links

        return serial.Serial(self.url.device, self.url.baud, timeout=0, write_timeout=0,
                             exclusive=True)

    async def _read_stream(self, reader: asyncio.StreamReader) -> None:
        try:
            while True:
                data = await reader.read(65536)
                if not data:
                    self._lose("closed by the autopilot")
                    return
                self._received(data)
        except (OSError, asyncio.IncompleteReadError) as exc:
            self._lose(str(exc))

    def _read_fd(self) -> None:
        try:
            data = os.read(self._fd, 65536)
        except BlockingIOError:
            return
        except OSError as exc:
            self._lose(str(exc))
            return
        if not data:
            self._lose("serial device closed")
            return
        self._received(data)

    def _received(self, data: bytes) -> None:
        self.counts["rx_bytes"] += len(data)
        self.on_bytes(data)

    def _lose(self, why: str) -> None:
        self.last_error = why
        if self._lost is not None:
            self._lost.set()

    def _teardown(self) -> None:
        if self._reading is not None:
            self._reading.cancel()
            self._reading = None
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.close()
            self._writer = None
        if self._dgram is not None:
            with contextlib.suppress(Exception):
                self._dgram.close()
            self._dgram = None
            self._peer = None
        if self._fd is not None:
            loop = asyncio.get_running_loop()
            with contextlib.suppress(Exception):
                loop.remove_reader(self._fd)
                loop.remove_writer(self._fd)
            self._fd = None
        if self._serial is not None:
            with contextlib.suppress(Exception):
                self._serial.close()
            self._serial = None
        self._out.clear()

    def close(self) -> None:
        """Stop at once: no reconnect, no waiting for buffered bytes."""
        self._closing = True
        self._lose("closed")
        self._teardown()

    # --- sending --------------------------------------------------------------------------

    def write(self, data: bytes) -> bool:
        """Queue bytes for the autopilot; False (and counted) when the link is down or the
        peer has stopped reading."""
        if self._writer is not None and not self._writer.is_closing():
            if self._writer.transport.get_write_buffer_size() > MAX_BUFFERED_BYTES:
                return self._dropped(len(data))
            self._writer.write(data)
        elif self._dgram is not None and (self.url.kind == "udpout" or self._peer):
            if self.url.kind == "udpout":
                self._dgram.sendto(data)
            else:
                self._dgram.sendto(data, self._peer)
        elif self._fd is not None:
            if len(self._out) > MAX_BUFFERED_BYTES:
                return self._dropped(len(data))
            self._out += data
            self._flush_fd()
        else:
            return self._dropped(len(data))
        self.counts["tx_bytes"] += len(data)
        return True

    def _dropped(self, n: int) -> bool:
        self.counts["tx_dropped"] += n
        return False

    def _flush_fd(self) -> None:
        if self._fd is None:
            return
        loop = asyncio.get_running_loop()
        try:
            sent = os.write(self._fd, self._out)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            self._lose(str(exc))
            return
        del self._out[:sent]
        if self._out:
            loop.add_writer(self._fd, self._flush_fd)
        else:
            with contextlib.suppress(Exception):
                loop.remove_writer(self._fd)
