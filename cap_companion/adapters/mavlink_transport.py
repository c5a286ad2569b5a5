"""Bytes to and from an autopilot for asyncio: TCP (connect, or listen for one autopilot or
router), UDP (listen and reply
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

from .mavlink_url import MavlinkUrl

log = logging.getLogger("cap.mavlink")

# A peer that stops reading must not grow our memory without bound: past this many buffered
# bytes, writes are dropped until it drains.
MAX_BUFFERED_BYTES = 1 << 20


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
        self._server: asyncio.AbstractServer | None = None
        self._accepted: asyncio.Queue = asyncio.Queue()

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
                if self.url.kind == "tcpin":
                    await self._listen()
                    await self._open()  # waiting for the autopilot to connect is no failure
                else:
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

    async def _listen(self) -> None:
        """tcpin: one listening socket for the link's life; one connection served at a time
        (a second one waits until the first is gone)."""
        if self._server is not None:
            return

        def accepted(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            self._accepted.put_nowait((reader, writer))

        self._server = await asyncio.start_server(accepted, self.url.host, self.url.port)

    def _note_error(self, text: str) -> None:
        if text != self.last_error:
            log.warning("%s", text)
        self.last_error = text

    async def _open(self) -> None:
        kind, loop = self.url.kind, asyncio.get_running_loop()
        if kind == "tcp":
            reader, self._writer = await asyncio.open_connection(self.url.host, self.url.port)
            self._reading = loop.create_task(self._read_stream(reader))
        elif kind == "tcpin":
            reader, self._writer = await self._accepted.get()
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
        if self._server is not None:
            self._server.close()
            self._server = None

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
