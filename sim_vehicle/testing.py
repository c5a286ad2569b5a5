"""Run real `sim-vehicle` processes from tests and scripts, and talk to them with pymavlink.

Each simulator gets a random free instance number (ports 5760+10*I...) so tests running in
parallel do not collide; its log goes to a file (never a pipe a test might not drain).

Under pytest-xdist every worker draws instance numbers, UDP ports and multicast groups from
its own slice of each range (`worker_slice`), so two workers can never pick the same one
between one's check that it is free and its child binding it.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from pymavlink import mavutil

from mavlink_vocab.modes import ARDUPLANE_INITIALISING
from mavlink_vocab.ports import serial_tcp_port, serial_tcp_ports, tcp_port

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 30.0


# UDP ports that tests hand to their children: below the kernel's ephemeral range
# (32768-60999 on Linux), so no socket bound to port 0 anywhere on the host lands there.
TEST_UDP_PORTS = (20000, 32768)
MAX_INSTANCE = 254  # system id = instance + vehicle + 1 must stay <= 254


def worker_slice(lo: int, hi: int) -> tuple[int, int]:
    """The part of [lo, hi) this process may draw from: all of it, or under pytest-xdist
    (PYTEST_XDIST_WORKER=gwK, PYTEST_XDIST_WORKER_COUNT=N) the K-th of N equal parts."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if not worker.startswith("gw") or count <= 1:
        return lo, hi
    k = int(worker.removeprefix("gw"))
    width = (hi - lo) // count
    return lo + k * width, lo + (k + 1) * width


def _can_bind(addresses: list[tuple[str, int]], kind: int, reuse: bool = False) -> bool:
    """Whether every (host, port) can be bound at once right now with sockets of `kind`
    (SO_REUSEADDR with `reuse`); the sockets are closed again."""
    socks = []
    try:
        for address in addresses:
            s = socket.socket(socket.AF_INET, kind)
            socks.append(s)
            if reuse:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(address)
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def udp_ports_free(ports: range) -> bool:
    """Whether every port of `ports` can be bound for UDP on all addresses right now (a
    multicast receiver binds the wildcard, a unicast one 127.0.0.1: this checks both)."""
    return _can_bind([("", port) for port in ports], socket.SOCK_DGRAM)


def free_udp_ports(count: int = 1, consecutive: bool = False, tries: int = 200) -> list[int]:
    """`count` distinct UDP ports, free now, from this worker's slice of TEST_UDP_PORTS;
    with `consecutive`, a block port, port+1, ... (unicast peers numbered from one port)."""
    lo, hi = worker_slice(*TEST_UDP_PORTS)
    out: list[int] = []
    for _ in range(tries):
        if consecutive:
            start = random.randrange(lo, hi - count)
            if udp_ports_free(range(start, start + count)):
                return list(range(start, start + count))
            continue
        port = random.randrange(lo, hi)
        if port not in out and udp_ports_free(range(port, port + 1)):
            out.append(port)
            if len(out) == count:
                return out
    raise RuntimeError(f"no {count} free UDP ports in {lo}-{hi - 1}")


def free_udp_port() -> int:
    """One UDP port that is free now, from this worker's slice (see free_udp_ports)."""
    return free_udp_ports(1)[0]


def free_tcp_port(tries: int = 200) -> int:
    """A TCP port on 127.0.0.1, free now, from this worker's slice of TEST_UDP_PORTS (the
    same numbers: below the ephemeral range, and a slice no other worker draws from)."""
    lo, hi = worker_slice(*TEST_UDP_PORTS)
    for _ in range(tries):
        port = random.randrange(lo, hi)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free TCP port in {lo}-{hi - 1}")


def multicast_group() -> str:
    """A random administratively scoped group 239.255.X.Y, X from this worker's slice:
    tests in parallel never share a group."""
    lo, hi = worker_slice(1, 251)
    return f"239.255.{random.randrange(lo, hi)}.{random.randrange(1, 255)}"


def ports_free(instance: int, count: int) -> bool:
    """Whether the TCP ports (SERIAL0..2) of `count` vehicles from `instance` on can be bound
    now, as sim-vehicle binds them (SO_REUSEADDR: a port whose last connection is in
    TIME_WAIT is free for it)."""
    return _can_bind([("127.0.0.1", port) for i in range(count)
                      for port in serial_tcp_ports(instance, i)], socket.SOCK_STREAM, reuse=True)


def free_instance(count: int, tries: int = 200) -> int:
    """A random --instance whose ports are free and whose system ids stay <= 254, with all
    `count` vehicles inside this worker's slice of instance numbers."""
    lo, hi = worker_slice(0, MAX_INSTANCE)
    if hi - lo < count:
        raise RuntimeError(f"{count} vehicles do not fit in instances {lo}-{hi - 1}")
    for _ in range(tries):
        instance = random.randrange(lo, hi - count + 1)
        if ports_free(instance, count):
            return instance
    raise RuntimeError(f"no free port range for {count} vehicles")


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll `predicate` until it holds, or fail naming `what`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


class Sim:
    """A running simulator process."""

    def __init__(self, count: int = 1, speedup: float = 10.0, args: tuple[str, ...] = (),
                 boot_s: float = 0.5) -> None:
        self.count = count
        self.speedup = speedup
        self.args = tuple(args)
        self.boot_s = boot_s
        self.instance = -1
        self.proc: subprocess.Popen | None = None
        self._log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)  # noqa: SIM115
        self.log_path = Path(self._log.name)

    def _spawn(self, instance: int) -> None:
        """Start the process on `instance`, its log emptied."""
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        cmd = [sys.executable, "-m", "sim_vehicle.cli", "--count", str(self.count),
               "--instance", str(instance), "--speedup", str(self.speedup),
               "--boot-s", str(self.boot_s), *self.args]
        self.log_path.write_text("")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT)
        self.instance = instance

    def start(self) -> Sim:
        for _attempt in range(20):
            self._spawn(free_instance(self.count))
            deadline = time.monotonic() + START_TIMEOUT_S
            while time.monotonic() < deadline:
                text = self.log_text()
                if "ready:" in text:
                    return self
                if self.proc.poll() is not None:
                    break
                time.sleep(0.05)
            if self.proc.poll() is None:
                self.stop()
                raise RuntimeError("sim-vehicle did not become ready:\n" + self.log_text())
            if not any(s in self.log_text() for s in ("cannot listen", "cannot bind")):
                raise RuntimeError("sim-vehicle exited:\n" + self.log_text())
        raise RuntimeError("no free instance number found")

    def restart(self) -> Sim:
        """Stop the process and start it again on the same instance (ports, system ids), as
        ArduPilot SITL reboots: its links drop and its clock starts again from 0."""
        self.stop()
        self._spawn(self.instance)
        self.wait_log("ready:", START_TIMEOUT_S)
        return self

    def port(self, i: int = 0, serial: int = 0) -> int:
        """TCP port of SERIAL`serial` of vehicle i."""
        return serial_tcp_port(self.instance, i, serial) if serial else tcp_port(self.instance, i)

    def sysid(self, i: int = 0) -> int:
        return self.instance + i + 1

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_log(self, text: str, timeout_s: float = 20.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            log = self.log_text()
            if text in log:
                return log
            time.sleep(0.05)
        raise AssertionError(f"{text!r} not in the simulator log:\n{self.log_text()[-3000:]}")

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 15.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def __enter__(self) -> Sim:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
        with contextlib.suppress(OSError):
            self.log_path.unlink()


def connect(port: int, source_system: int = 255, timeout_s: float = 15.0,
            **kwargs: object) -> mavutil.mavfile:
    """A pymavlink TCP connection that has seen the vehicle's HEARTBEAT, and one from after
    its INITIALISING (ArduPlane refuses mode changes and arming until then)."""
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=source_system,
                                      source_component=190, autoreconnect=False, **kwargs)
    hb = conn.wait_heartbeat(timeout=timeout_s)
    if hb is None:
        raise AssertionError(f"no HEARTBEAT on port {port}")
    if booting(hb):
        recv(conn, "HEARTBEAT", timeout_s, lambda m: m.get_srcComponent() == 1
             and not booting(m))
    return conn


def booting(hb: object) -> bool:
    """A HEARTBEAT of an autopilot still booting: ArduPlane's INITIALISING (custom mode 16),
    PX4's MAV_STATE_BOOT."""
    if hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4:
        return hb.system_status == mavutil.mavlink.MAV_STATE_BOOT
    return hb.custom_mode == ARDUPLANE_INITIALISING


def recv(conn: mavutil.mavfile, mtype: str | list[str], timeout_s: float = 10.0,
         cond: Callable[[object], bool] | None = None) -> object:
    """The next message of a type (matching `cond`), or an AssertionError."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=mtype, blocking=True, timeout=0.2)
        if msg is not None and (cond is None or cond(msg)):
            return msg
    raise AssertionError(f"no {mtype} within {timeout_s} s")


def sim_span(conn: mavutil.mavfile, seconds: float, mtype: str = "GLOBAL_POSITION_INT",
             timeout_s: float = 60.0) -> list:
    """Messages of `mtype` covering `seconds` of *simulated* time (by time_boot_ms), so a
    measurement does not shrink when a loaded host makes the simulator lag. Starts from
    fresh messages (what was buffered before the call is dropped)."""
    drain(conn)
    first = recv(conn, mtype, timeout_s)
    out = [first]
    deadline = time.monotonic() + timeout_s
    while out[-1].time_boot_ms - first.time_boot_ms < seconds * 1000:
        if time.monotonic() > deadline:
            raise AssertionError(f"{seconds} simulated s of {mtype} took over {timeout_s} s")
        out.append(recv(conn, mtype, timeout_s))
    return out


def drain(conn: mavutil.mavfile) -> None:
    """Drop every message already received but not read."""
    while conn.recv_match(blocking=False) is not None:
        pass


def messages(conn: mavutil.mavfile, mtype: str, wall_s: float) -> Iterator[object]:
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=mtype, blocking=True, timeout=0.1)
        if msg is not None:
            yield msg


def command(conn: mavutil.mavfile, cmd: int, *params: float, target: int | None = None,
            timeout_s: float = 10.0) -> int:
    """COMMAND_LONG; returns the COMMAND_ACK result."""
    p = [*params, *([0.0] * (7 - len(params)))]
    conn.mav.command_long_send(target if target is not None else conn.target_system, 0, cmd,
                               0, *p)
    ack = recv(conn, "COMMAND_ACK", timeout_s, lambda m: m.command == cmd)
    return ack.result


def read_param(conn: mavutil.mavfile, name: str, target: int | None = None,
               timeout_s: float = 10.0) -> object:
    """PARAM_REQUEST_READ by name; the PARAM_VALUE of that name (not another one the
    autopilot sends unasked meanwhile)."""
    conn.mav.param_request_read_send(target if target is not None else conn.target_system,
                                     1, name.encode(), -1)
    return recv(conn, "PARAM_VALUE", timeout_s, lambda m: m.param_id == name)


def message_interval_us(conn: mavutil.mavfile, msg_id: int, timeout_s: float = 10.0) -> int:
    """The interval the vehicle streams message `msg_id` at on this link (GET_MESSAGE_INTERVAL;
    -1 off, 0 not sent). The vehicle handles a link's messages in order, so once this answer
    is in, a REQUEST_DATA_STREAM sent before it has taken effect (that one has no reply)."""
    conn.mav.command_long_send(conn.target_system, 0,
                               mavutil.mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, msg_id,
                               0, 0, 0, 0, 0, 0)
    return recv(conn, "MESSAGE_INTERVAL", timeout_s,
                lambda m: m.message_id == msg_id).interval_us


def command_int(conn: mavutil.mavfile, cmd: int, frame: int, params: tuple[float, ...],
                lat_deg: float, lon_deg: float, alt_m: float, timeout_s: float = 10.0) -> int:
    p = [*params, *([0.0] * (4 - len(params)))]
    conn.mav.command_int_send(conn.target_system, 0, frame, cmd, 0, 0, *p,
                              round(lat_deg * 1e7), round(lon_deg * 1e7), alt_m)
    ack = recv(conn, "COMMAND_ACK", timeout_s, lambda m: m.command == cmd)
    return ack.result


def set_mode(conn: mavutil.mavfile, mode: int) -> int:
    return command(conn, mavutil.mavlink.MAV_CMD_DO_SET_MODE,
                   mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)


def position(conn: mavutil.mavfile, timeout_s: float = 10.0) -> object:
    return recv(conn, "GLOBAL_POSITION_INT", timeout_s)


def distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    r = 6371000.0
    north = math.radians(lat2 - lat1) * r
    east = math.radians(lon2 - lon1) * r * math.cos(math.radians(lat1))
    return math.hypot(north, east)


def offset(lat: float, lon: float, north_m: float, east_m: float) -> tuple[float, float]:
    r = 6371000.0
    return (lat + math.degrees(north_m / r),
            lon + math.degrees(east_m / (r * math.cos(math.radians(lat)))))


def wait_until(conn: mavutil.mavfile, predicate: Callable[[object], bool], timeout_s: float,
               mtype: str = "GLOBAL_POSITION_INT") -> object:
    """The first message of `mtype` for which predicate holds."""
    return recv(conn, mtype, timeout_s, predicate)


def take_off(conn: mavutil.mavfile, alt_m: float = 50.0, timeout_s: float = 30.0) -> object:
    """TAKEOFF mode, arm, wait until near the takeoff altitude; returns the position."""
    assert set_mode(conn, 13) == 0
    wait_armable(conn)
    assert command(conn, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    return wait_until(conn, lambda m: m.relative_alt > (alt_m - 3) * 1000, timeout_s)


def wait_armable(conn: mavutil.mavfile, timeout_s: float = 15.0) -> None:
    recv(conn, "SYS_STATUS", timeout_s,
         lambda m: m.onboard_control_sensors_health & 0x10000000)

