"""UDP transport for hello datagrams: multicast on loopback (default) or unicast to peers.

Bytes in, bytes out: the codec (cap_companion.hello) stays out of here, so this layer only
moves datagrams and counts what the network did to them. Socket errors never escape `send` or
the receive path; they are counted in `stats` by errno name and, for unicast, by peer.

Multicast: every companion joins one group on one interface and binds the group's port with
SO_REUSEADDR/SO_REUSEPORT, so N processes on one host share it; every datagram, including the
sender's own (multicast loop), reaches every member. Callers drop their own hellos after
decoding (HelloInbox does).

Unicast: every companion binds its own port and sends one copy to each peer. Each peer gets
its own connected sending socket: Linux reports an ICMP port-unreachable only to a connected
socket (an unconnected one never hears of it), and only on that socket's next send, so a dead
peer is counted under its own name and cannot make a send to a live peer fail.
"""

from __future__ import annotations

import asyncio
import errno
import ipaddress
import socket
import struct
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

from ..hello import MAX_DATAGRAM_BYTES

MODES = ("multicast", "unicast")
DEFAULT_GROUP = "239.255.67.80"  # administratively scoped (RFC 2365), "CAP" in the low octets
DEFAULT_PORT = 14650
_RECV_BYTES = 65_536  # larger than any UDP payload: a datagram is never cut short unseen
_MAX_READS_PER_WAKEUP = 256  # bound the time one readable event holds the event loop
# Linux: with SO_RXQ_OVFL set, every datagram read carries (as ancillary data) how many
# datagrams the kernel has dropped on this socket so far because its buffer was full.
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
_OVFL_SPACE = socket.CMSG_SPACE(4) if hasattr(socket, "CMSG_SPACE") else 0

Address = tuple[str, int]


class HelloTransportError(OSError):
    """The transport could not be set up (bad address, port in use, no multicast route)."""


def parse_endpoint(text: str, *, allow_port_zero: bool = False) -> Address:
    """("host", port) from "host:port" (IPv4 or a host name), with an error naming the fault."""
    if not isinstance(text, str) or ":" not in text:
        raise ValueError(f"endpoint {text!r} must be 'host:port'")
    host, _, port_text = text.rpartition(":")
    if not host:
        raise ValueError(f"endpoint {text!r} has no host")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"endpoint {text!r}: port {port_text!r} is not a number") from None
    lo = 0 if allow_port_zero else 1
    if not lo <= port <= 65535:
        raise ValueError(f"endpoint {text!r}: port must be in [{lo}, 65535]")
    return host, port


def _ipv4(name: str, text: str) -> ipaddress.IPv4Address:
    try:
        return ipaddress.IPv4Address(text)
    except ValueError:
        raise ValueError(f"{name} {text!r} is not an IPv4 address") from None


@dataclass(frozen=True)
class HelloTransportConfig:
    """Where hellos go. Maps 1:1 onto YAML (cap_companion.config.load_dataclass)."""

    mode: str = "multicast"
    # multicast
    group: str = DEFAULT_GROUP
    port: int = DEFAULT_PORT
    interface: str = "127.0.0.1"  # address of the interface to join on and send from
    ttl: int = 1  # 1: never past the first router, even when the interface is a real one
    loop: bool = True  # deliver to other members on this host (required on loopback)
    # unicast
    bind: str = "127.0.0.1:0"  # this companion's listening host:port (0 = any free port)
    peers: tuple[str, ...] = ()  # host:port of the others; an entry equal to bind is skipped
    # both
    recv_buffer_bytes: int = 1 << 22  # asked for; the kernel caps it at net.core.rmem_max

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"hello transport mode {self.mode!r} must be one of {MODES}")
        if not _ipv4("group", self.group).is_multicast:
            raise ValueError(f"group {self.group!r} is not a multicast address (224.0.0.0/4)")
        if not (isinstance(self.port, int) and 1 <= self.port <= 65535):
            raise ValueError(f"port must be in [1, 65535], got {self.port!r}")
        _ipv4("interface", self.interface)
        if not (isinstance(self.ttl, int) and 0 <= self.ttl <= 255):
            raise ValueError(f"ttl must be in [0, 255], got {self.ttl!r}")
        parse_endpoint(self.bind, allow_port_zero=True)
        if not isinstance(self.peers, tuple):
            raise ValueError("peers must be a tuple of 'host:port' strings")
        for peer in self.peers:
            parse_endpoint(peer)
        if self.mode == "unicast" and not self.peers:
            raise ValueError("unicast mode needs at least one peer 'host:port'")
        if not (isinstance(self.recv_buffer_bytes, int) and self.recv_buffer_bytes > 0):
            raise ValueError("recv_buffer_bytes must be a positive integer")


@dataclass
class TransportStats:
    """What the transport did; counts only grow."""

    datagrams_sent: int = 0  # one per destination handed to the kernel
    datagrams_received: int = 0  # including own multicast loop-backs and garbage
    bytes_sent: int = 0
    bytes_received: int = 0
    send_errors: int = 0
    receive_errors: int = 0
    callback_errors: int = 0  # on_datagram raised
    # Datagrams the kernel dropped on the receive socket (buffer full), as SO_RXQ_OVFL
    # reports them with the next datagram read (Linux); None where it cannot be counted.
    kernel_drops: int | None = None
    errors_by_kind: dict[str, int] = field(default_factory=dict)  # errno name -> count
    send_errors_by_destination: dict[str, int] = field(default_factory=dict)
    last_error: str = ""

    def as_dict(self) -> dict:
        return asdict(self)

    def _count(self, kind: str, message: str) -> None:
        self.errors_by_kind[kind] = self.errors_by_kind.get(kind, 0) + 1
        self.last_error = message


def _errno_name(exc: OSError) -> str:
    return errno.errorcode.get(exc.errno or 0, type(exc).__name__)


def _multicast_socket(config: HelloTransportConfig) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, config.recv_buffer_bytes)
        # On Linux, binding the group address keeps other groups on the same port out.
        host = config.group if sys.platform.startswith("linux") else ""
        sock.bind((host, config.port))
        group, iface = socket.inet_aton(config.group), socket.inet_aton(config.interface)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                        struct.pack("4s4s", group, iface))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, iface)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, int(config.loop))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, config.ttl)
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        raise HelloTransportError(
            exc.errno, f"cannot join multicast {config.group}:{config.port} on interface "
            f"{config.interface}: {exc.strerror or exc}") from exc
    return sock


def _count_kernel_drops(sock: socket.socket) -> bool:
    """Ask the kernel to report its drops on `sock` (SO_RXQ_OVFL); False where it cannot."""
    if SO_RXQ_OVFL is None or not _OVFL_SPACE:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    except OSError:
        return False
    return True


def _unicast_socket(config: HelloTransportConfig) -> socket.socket:
    host, port = parse_endpoint(config.bind, allow_port_zero=True)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, config.recv_buffer_bytes)
        sock.bind((host, port))
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        raise HelloTransportError(
            exc.errno, f"cannot bind hello port {config.bind}: {exc.strerror or exc}") from exc
    return sock


def open_receive_socket(config: HelloTransportConfig) -> socket.socket:
    """The non-blocking socket a transport of `config` receives on."""
    return _multicast_socket(config) if config.mode == "multicast" else _unicast_socket(config)


def _is_self(peer: Address, local: Address) -> bool:
    if peer[1] != local[1]:
        return False
    return peer[0] == local[0] or (local[0] == "0.0.0.0" and peer[0].startswith("127."))


class HelloTransport:
    """An open hello transport; create with `await HelloTransport.open(config, on_datagram)`.

    `on_datagram(data, source_address)` runs in the event loop for every datagram received.
    With `wake=False` a datagram does not wake the event loop: the owner collects what has
    arrived with `receive_pending()` when it is ready to use it. A receiver that applies
    hellos only at its next step loses nothing by waiting, and on one host N companions
    hearing each other's multicast otherwise cost N x N process wake-ups per hello period.
    """

    def __init__(self, config: HelloTransportConfig, on_datagram: Callable[[bytes, Address], None],
                 loop: asyncio.AbstractEventLoop, rx_sock: socket.socket,
                 destinations: list[tuple[str, socket.socket | None, Address]],
                 wake: bool = True) -> None:
        self.config = config
        self._on_datagram = on_datagram
        self._loop = loop
        self._rx = rx_sock
        # (label, connected socket or None for the receive socket, address)
        self._destinations = destinations
        self.stats = TransportStats()
        self.local_address: Address = rx_sock.getsockname()
        self.recv_buffer_bytes: int = rx_sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self._ovfl = _count_kernel_drops(rx_sock)
        if self._ovfl:
            self.stats.kernel_drops = 0
        self._closed = False
        self._wake = wake
        if wake:
            loop.add_reader(rx_sock.fileno(), self._on_readable)

    @classmethod
    async def open(cls, config: HelloTransportConfig,
                   on_datagram: Callable[[bytes, Address], None], *,
                   wake: bool = True) -> HelloTransport:
        loop = asyncio.get_running_loop()
        rx = open_receive_socket(config)
        destinations: list[tuple[str, socket.socket | None, Address]] = []
        try:
            if config.mode == "multicast":
                destinations.append(
                    (f"{config.group}:{config.port}", None, (config.group, config.port)))
            else:
                local = rx.getsockname()
                for peer in config.peers:
                    address = await _resolve(loop, peer)
                    if _is_self(address, local) or any(d[2] == address for d in destinations):
                        continue  # one shared peer list for the whole swarm; no duplicates
                    destinations.append((peer, _connected_socket(local[0], address, peer),
                                         address))
        except BaseException:
            rx.close()
            for _, sock, _ in destinations:
                if sock is not None:
                    sock.close()
            raise
        return cls(config, on_datagram, loop, rx, destinations, wake)

    @property
    def destinations(self) -> list[str]:
        """Where `send` delivers, as configured ('host:port')."""
        return [label for label, _, _ in self._destinations]

    def send(self, data: bytes) -> int:
        """Hand `data` to every destination; returns how many accepted it. Never raises for
        network errors (they are counted); raises ValueError for an oversized datagram."""
        if self._closed:
            raise RuntimeError("send on a closed HelloTransport")
        if len(data) > MAX_DATAGRAM_BYTES:
            raise ValueError(f"datagram of {len(data)} bytes > {MAX_DATAGRAM_BYTES}")
        delivered = 0
        for label, sock, address in self._destinations:
            try:
                if sock is None:
                    self._rx.sendto(data, address)
                else:
                    sock.send(data)
            except OSError as exc:
                # EAGAIN included: a hello that cannot leave now is stale by the next one.
                st = self.stats
                st.send_errors += 1
                st.send_errors_by_destination[label] = (
                    st.send_errors_by_destination.get(label, 0) + 1)
                st._count(_errno_name(exc), f"send to {label}: {exc}")
                continue
            delivered += 1
            self.stats.datagrams_sent += 1
            self.stats.bytes_sent += len(data)
        return delivered

    def receive_pending(self, max_passes: int = 16) -> int:
        """Hand the datagrams waiting in the socket to `on_datagram`, in arrival order, up to
        `max_passes` x 256 of them (a flood must not hold the caller forever: the rest wait
        for the next call, or overflow the socket buffer and are lost as on a busy radio);
        returns how many were read."""
        if self._closed:
            return 0
        before = self.stats.datagrams_received + self.stats.receive_errors
        for _ in range(max_passes):
            if not self._on_readable():
                break
        return self.stats.datagrams_received + self.stats.receive_errors - before

    def _on_readable(self) -> bool:
        """Read up to a bound of datagrams; True when the bound stopped it, not the socket."""
        for _ in range(_MAX_READS_PER_WAKEUP):
            try:
                if self._ovfl:
                    data, ancillary, _flags, source = self._rx.recvmsg(_RECV_BYTES, _OVFL_SPACE)
                    for level, kind, value in ancillary:
                        if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(value) >= 4:
                            # A running total since the socket opened (u32; it wraps).
                            self.stats.kernel_drops = int.from_bytes(value[:4], sys.byteorder)
                else:
                    data, source = self._rx.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return False
            except OSError as exc:
                self.stats.receive_errors += 1
                self.stats._count(_errno_name(exc), f"receive: {exc}")
                continue
            self.stats.datagrams_received += 1
            self.stats.bytes_received += len(data)
            try:
                self._on_datagram(data, source)
            except Exception as exc:
                # One bad datagram handler call must not stop reception for the others.
                self.stats.callback_errors += 1
                self.stats._count(type(exc).__name__, f"on_datagram: {exc!r}")
                self._loop.call_exception_handler({
                    "message": "HelloTransport on_datagram raised", "exception": exc})
        return True

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._wake:
            self._loop.remove_reader(self._rx.fileno())
        self._rx.close()
        for _, sock, _ in self._destinations:
            if sock is not None:
                sock.close()

    async def __aenter__(self) -> HelloTransport:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()


async def _resolve(loop: asyncio.AbstractEventLoop, peer: str) -> Address:
    host, port = parse_endpoint(peer)
    try:
        infos = await loop.getaddrinfo(host, port, family=socket.AF_INET,
                                       type=socket.SOCK_DGRAM)
    except OSError as exc:
        raise HelloTransportError(exc.errno, f"peer {peer!r}: cannot resolve {host!r}") from exc
    return infos[0][4][:2]


def _connected_socket(local_host: str, address: Address, label: str) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.bind((local_host, 0))
        sock.connect(address)
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        raise HelloTransportError(
            exc.errno, f"peer {label!r}: cannot open a socket to it: {exc.strerror or exc}"
        ) from exc
    return sock


class SyncReceiver:
    """Blocking receiver on the socket a transport of `config` would use; for tests/tools."""

    def __init__(self, config: HelloTransportConfig) -> None:
        self._sock = open_receive_socket(config)
        self.local_address: Address = self._sock.getsockname()

    def recv(self, timeout_s: float) -> tuple[bytes, Address] | None:
        """The next datagram, or None after `timeout_s` seconds without one."""
        self._sock.settimeout(timeout_s)
        try:
            return self._sock.recvfrom(_RECV_BYTES)
        except TimeoutError:
            return None

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> SyncReceiver:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
