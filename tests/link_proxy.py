"""A MAVLink link a test can cut, slow down and watch: a relay between a real sim-vehicle and
a real companion, in a thread, over real sockets.

- `TcpRelay`: the companion connects to the relay's port, the relay to the simulator's.
  `cut()` closes every connection and refuses new ones until `restore()`.
- `UdpRelay`: the simulator sends to the relay (`--out udp:127.0.0.1:PORT`), the relay to
  the companion's `udpin:` port, and back. `cut()` drops every datagram both ways.
Both decode what passes with pymavlink, stamp each frame with the vehicle time last seen
from the simulator (GLOBAL_POSITION_INT), so a test measures periods in simulated time, and
can hold frames from the simulator back by `delay_s` of wall time (a slow link).
"""

from __future__ import annotations

import contextlib
import heapq
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink


@dataclass
class Seen:
    """One frame that reached the relay: who sent it, its decoded message, vehicle time."""

    from_sim: bool
    msg: object
    vehicle_t_s: float
    forwarded: bool


@dataclass
class _Watch:
    frames: list[Seen] = field(default_factory=list)
    vehicle_t_s: float = -1.0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.parsers = {True: mavlink.MAVLink(None), False: mavlink.MAVLink(None)}
        for p in self.parsers.values():
            p.robust_parsing = True

    def see(self, data: bytes, from_sim: bool, forwarded: bool) -> None:
        with self.lock:
            for msg in self.parsers[from_sim].parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    continue
                if from_sim and msg.get_type() == "GLOBAL_POSITION_INT":
                    self.vehicle_t_s = msg.time_boot_ms / 1000.0
                self.frames.append(Seen(from_sim, msg, self.vehicle_t_s, forwarded))

    def of(self, kind: str, from_sim: bool | None = None) -> list[Seen]:
        with self.lock:
            return [f for f in self.frames if f.msg.get_type() == kind
                    and (from_sim is None or f.from_sim == from_sim)]


class _Relay:
    def __init__(self) -> None:
        self.watch = _Watch()
        self.delay_s = 0.0
        self._cut = threading.Event()
        self._stop = threading.Event()
        self._sel = selectors.DefaultSelector()
        self._late: list[tuple[float, int, object, bytes]] = []  # (due, n, destination, data)
        self._n = 0
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def vehicle_t_s(self) -> float:
        return self.watch.vehicle_t_s

    def cut(self) -> None:
        self._cut.set()

    def restore(self) -> None:
        self._cut.clear()

    def start(self):
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._close_all()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._sel.select(timeout=0.01):
                key.data(key.fileobj)
            now = time.monotonic()
            while self._late and self._late[0][0] <= now:
                _, _, dest, data = heapq.heappop(self._late)
                self._deliver(dest, data)
            self._tick()

    def _from_sim(self, dest, data: bytes) -> None:
        """Frames from the simulator go out now or after the delay (in order)."""
        if self.delay_s > 0:
            self._n += 1
            heapq.heappush(self._late, (time.monotonic() + self.delay_s, self._n, dest, data))
        else:
            self._deliver(dest, data)

    def _tick(self) -> None:
        pass

    def _deliver(self, dest, data: bytes) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def _close_all(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class TcpRelay(_Relay):
    def __init__(self, sim_port: int) -> None:
        super().__init__()
        self.sim_port = sim_port
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(4)
        self.listener.setblocking(False)
        self.port = self.listener.getsockname()[1]
        self._pairs: dict[socket.socket, socket.socket] = {}
        self._sel.register(self.listener, selectors.EVENT_READ, self._accept)
        self.accepted = 0
        self.refused = 0  # connections turned away while cut: the client is trying again

    def _accept(self, sock: socket.socket) -> None:
        client, _ = sock.accept()
        if self._cut.is_set():
            self.refused += 1
            client.close()
            return
        try:
            upstream = socket.create_connection(("127.0.0.1", self.sim_port), timeout=2)
        except OSError:
            client.close()
            return
        self.accepted += 1
        for s in (client, upstream):
            s.setblocking(False)
        self._pairs[client], self._pairs[upstream] = upstream, client
        self._sel.register(client, selectors.EVENT_READ, self._read_client)
        self._sel.register(upstream, selectors.EVENT_READ, self._read_sim)

    def _read_client(self, sock: socket.socket) -> None:
        data = self._recv(sock)
        if data:
            self.watch.see(data, False, True)
            with contextlib.suppress(OSError, KeyError):
                self._pairs[sock].sendall(data)

    def _read_sim(self, sock: socket.socket) -> None:
        data = self._recv(sock)
        if data:
            self.watch.see(data, True, True)
            self._from_sim(self._pairs.get(sock), data)

    def _recv(self, sock: socket.socket) -> bytes:
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return b""
        except OSError:
            data = b""
        if not data:
            self._drop(sock)
        return data

    def _deliver(self, dest, data: bytes) -> None:
        if dest is not None and dest in self._pairs:
            with contextlib.suppress(OSError):
                dest.sendall(data)

    def _tick(self) -> None:
        if self._cut.is_set() and self._pairs:
            for sock in list(self._pairs):
                self._drop(sock)

    def _drop(self, sock: socket.socket) -> None:
        other = self._pairs.pop(sock, None)
        for s in (sock, other):
            if s is None:
                continue
            self._pairs.pop(s, None)
            with contextlib.suppress(Exception):
                self._sel.unregister(s)
            with contextlib.suppress(OSError):
                s.close()

    def _close_all(self) -> None:
        for sock in list(self._pairs):
            self._drop(sock)
        self.listener.close()


class UdpRelay(_Relay):
    """sim --out udp:127.0.0.1:<sim_side_port> ... companion --mavlink udpin:127.0.0.1:<port>"""

    def __init__(self, companion_port: int) -> None:
        super().__init__()
        self.companion_addr = ("127.0.0.1", companion_port)
        self.sim_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sim_side.bind(("127.0.0.1", 0))
        self.sim_side_port = self.sim_side.getsockname()[1]
        self.companion_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.companion_side.bind(("127.0.0.1", 0))
        self._sim_addr: tuple | None = None
        for s, handler in ((self.sim_side, self._read_sim), (self.companion_side,
                                                              self._read_companion)):
            s.setblocking(False)
            self._sel.register(s, selectors.EVENT_READ, handler)

    def _read_sim(self, sock: socket.socket) -> None:
        with contextlib.suppress(BlockingIOError):
            data, self._sim_addr = sock.recvfrom(65536)
            forward = not self._cut.is_set()
            self.watch.see(data, True, forward)
            if forward:
                self._from_sim(self.companion_addr, data)

    def _read_companion(self, sock: socket.socket) -> None:
        with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
            data, _ = sock.recvfrom(65536)
            forward = not self._cut.is_set() and self._sim_addr is not None
            self.watch.see(data, False, forward)
            if forward:
                self.sim_side.sendto(data, self._sim_addr)

    def _deliver(self, dest, data: bytes) -> None:
        with contextlib.suppress(OSError):
            self.companion_side.sendto(data, dest)

    def _close_all(self) -> None:
        self.sim_side.close()
        self.companion_side.close()
