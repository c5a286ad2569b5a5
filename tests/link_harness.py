"""Real links for process-level tests: MAVProxy routing one sim-vehicle to several UDP
clients, a pty pair standing in for a serial cable, a ground-station client that measures
what it receives in the vehicle's own time, and a companion process to put behind them.

Every helper is a context manager that stops what it started (processes get SIGTERM, then
SIGKILL after a bound; threads are joined; descriptors closed), so a failing test leaves no
process or socket behind.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil
from pymavlink import mavutil

from sim_vehicle.testing import free_udp_ports  # re-exported: one definition

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
STOP_TIMEOUT_S = 15.0
mav = mavutil.mavlink


def _child_env() -> dict[str, str]:
    """The test's environment, with this checkout first on the path (a worktree's code
    must win over an editable install of another checkout)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def stop_process(proc: subprocess.Popen, timeout_s: float = STOP_TIMEOUT_S) -> int:
    """SIGTERM, then SIGKILL after `timeout_s`; then SIGKILL any child it left behind
    (MAVProxy modules can fork helpers). Children are identified before the stop, and psutil
    checks that a pid still names the same process before signalling it. Returns the exit
    code of the process itself."""
    try:
        children = psutil.Process(proc.pid).children(recursive=True)
    except psutil.Error:
        children = []
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for child in children:
        with contextlib.suppress(psutil.Error):
            child.kill()
    return proc.returncode


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str,
               poll_s: float = 0.05) -> None:
    """Poll `predicate` (wall clock bound only: what it tests is up to the caller)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


# --- MAVProxy as a router --------------------------------------------------------------


def mavproxy_command() -> list[str]:
    """How to start the installed MAVProxy (the venv's script, else the module)."""
    script = BIN / "mavproxy.py"
    if script.exists():
        return [sys.executable, str(script)]
    found = shutil.which("mavproxy.py")
    if found:
        return [sys.executable, found]
    return [sys.executable, "-m", "MAVProxy.mavproxy"]


@dataclass
class MavproxyRouter:
    """A running MAVProxy: `out_ports[k]` is where it sends (udpout) output k."""

    proc: subprocess.Popen
    command: list[str]
    out_ports: list[int]
    log_path: Path
    exit_code: int | None = None

    def client_url(self, k: int) -> str:
        """The pymavlink URL a client of output k opens: MAVProxy's `--out udp:` sends to
        the port, so the client binds it (udpin) and answers to wherever MAVProxy sent
        from."""
        return f"udpin:127.0.0.1:{self.out_ports[k]}"

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")


@contextlib.contextmanager
def mavproxy_router(master_tcp_port: int, n_outputs: int, *, stream_rate_hz: int = -1,
                    modules: str = "", start_timeout_s: float = 60.0,
                    ) -> Iterator[MavproxyRouter]:
    """MAVProxy headless between a sim-vehicle's TCP port and `n_outputs` UDP clients.

    As a plain router by default: `--streamrate -1` (MAVProxy asks for no streams of its
    own; with its default of 4 it would send REQUEST_DATA_STREAM every 15 s and set every
    stream group to 4 Hz) and no modules (the defaults fetch parameters, missions, fences,
    home...). It still sends its own GCS HEARTBEAT (255:230) at 1 Hz, as a deployed
    MAVProxy does. Its cwd and HOME are a temp dir, so no ~/.mavinit.scr of the developer
    runs and nothing is written elsewhere (`--no-state` writes no tlog either).
    """
    if importlib.util.find_spec("MAVProxy") is None:
        raise RuntimeError("MAVProxy is not installed (it is in the dev extras: "
                           "pip install -e '.[dev]')")
    out_ports = free_udp_ports(n_outputs)
    with tempfile.TemporaryDirectory(prefix="mavproxy-") as tmp:
        cmd = [*mavproxy_command(), "--master", f"tcp:127.0.0.1:{master_tcp_port}",
               *[a for port in out_ports for a in ("--out", f"udp:127.0.0.1:{port}")],
               "--non-interactive", "--no-state", "--state-basedir", tmp,
               "--streamrate", str(stream_rate_hz), f"--default-modules={modules}"]
        log_path = Path(tmp) / "mavproxy.log"
        env = _child_env()
        env["HOME"] = tmp
        with open(log_path, "w") as log:
            proc = subprocess.Popen(cmd, cwd=tmp, env=env, stdin=subprocess.DEVNULL,
                                    stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        router = MavproxyRouter(proc, cmd, out_ports, log_path)
        try:
            # "Detected vehicle" is printed on the autopilot's first HEARTBEAT: from then on
            # MAVProxy forwards to its outputs.
            wait_until(lambda: "Detected vehicle" in router.log_text() or
                       proc.poll() is not None, start_timeout_s, "MAVProxy to see the vehicle")
            if proc.poll() is not None:
                raise RuntimeError(f"MAVProxy exited ({proc.returncode}):\n{router.log_text()}")
            yield router
        finally:
            router.exit_code = stop_process(proc)


@dataclass
class MavproxyConsole:
    """A running MAVProxy typed at as a user would: commands go to its stdin, and its
    console output (one log file) is read back."""

    proc: subprocess.Popen
    log_path: Path
    exit_code: int | None = None

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def send(self, line: str) -> int:
        """Type one command; returns the log length before it, for `wait_log(after=...)`."""
        mark = len(self.log_text())
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return mark

    def wait_log(self, text: str, timeout_s: float, after: int = 0) -> str:
        """The console output from `after` on, once it holds `text`."""
        try:
            wait_until(lambda: text in self.log_text()[after:] or self.proc.poll() is not None,
                       timeout_s, f"MAVProxy to print {text!r}")
        except AssertionError as exc:
            raise AssertionError(f"{exc}; its console said:\n{self.log_text()[after:][-3000:]}"
                                 ) from None
        if self.proc.poll() is not None:
            raise RuntimeError(f"MAVProxy exited ({self.proc.returncode}):\n{self.log_text()}")
        return self.log_text()[after:]


@contextlib.contextmanager
def mavproxy_console(master_tcp_port: int, modules: str, *, start_timeout_s: float = 60.0,
                     ) -> Iterator[MavproxyConsole]:
    """MAVProxy headless on a sim-vehicle's TCP port with `modules` loaded and its console
    on a pipe (not `--non-interactive`: it reads commands from stdin). As in
    `mavproxy_router`, cwd and HOME are a temp dir and no tlog is written. Yields once the
    parameters are fetched (the modules need them)."""
    if importlib.util.find_spec("MAVProxy") is None:
        raise RuntimeError("MAVProxy is not installed (it is in the dev extras: "
                           "pip install -e '.[dev]')")
    with tempfile.TemporaryDirectory(prefix="mavproxy-") as tmp:
        cmd = [*mavproxy_command(), "--master", f"tcp:127.0.0.1:{master_tcp_port}",
               "--no-state", "--state-basedir", tmp, "--streamrate", "-1",
               f"--default-modules={modules}"]
        log_path = Path(tmp) / "mavproxy.log"
        env = _child_env()
        env["HOME"] = tmp
        with open(log_path, "w") as log:
            proc = subprocess.Popen(cmd, cwd=tmp, env=env, stdin=subprocess.PIPE, stdout=log,
                                    stderr=subprocess.STDOUT, text=True,
                                    start_new_session=True)
        console = MavproxyConsole(proc, log_path)
        try:
            console.wait_log("Received", start_timeout_s)  # "Received N parameters"
            yield console
        finally:
            with contextlib.suppress(OSError):
                proc.stdin.close()  # type: ignore[union-attr]
            console.exit_code = stop_process(proc, 5.0)


# --- a pty pair as a serial cable -------------------------------------------------------


@contextlib.contextmanager
def pty_bridge(tcp_port: int, host: str = "127.0.0.1",
               connect_timeout_s: float = 10.0) -> Iterator[str]:
    """A serial cable to a simulator: yields the device path (/dev/pts/N) of a pty whose
    other end a thread relays to and from a TCP connection to `host:tcp_port`.

    The pty is raw (no echo, no line editing, no CR/LF translation: MAVLink bytes pass
    unchanged; with the default cooked mode the echo alone would send the vehicle's own
    bytes back to it). The bridge keeps the slave end open itself, so a client may close
    and reopen the device (as pymavlink's reconnect does) without a hang-up. Bytes from the
    vehicle that nobody reads are dropped once the pty's buffer is full, as a UART's would
    be; the bandwidth is not limited to the baud rate.
    """
    master_fd, slave_fd = os.openpty()
    tty.setraw(slave_fd)
    device = os.ttyname(slave_fd)
    os.set_blocking(master_fd, False)
    sock = socket.create_connection((host, tcp_port), timeout=connect_timeout_s)
    sock.setblocking(False)
    stop = threading.Event()
    errors: list[BaseException] = []

    def relay() -> None:
        try:
            while not stop.is_set():
                ready, _, _ = select.select([master_fd, sock], [], [], 0.1)
                if sock in ready:
                    data = sock.recv(65536)
                    if not data:
                        return  # the simulator closed the connection
                    with contextlib.suppress(BlockingIOError):
                        os.write(master_fd, data)  # a full pty drops, as a UART does
                if master_fd in ready:
                    try:
                        data = os.read(master_fd, 65536)
                    except BlockingIOError:
                        continue
                    sock.setblocking(True)
                    try:
                        sock.sendall(data)
                    finally:
                        sock.setblocking(False)
        except OSError as exc:
            if not stop.is_set():
                errors.append(exc)

    thread = threading.Thread(target=relay, name=f"pty-bridge-{device}", daemon=True)
    thread.start()
    try:
        yield device
    finally:
        stop.set()
        thread.join(5.0)
        sock.close()
        os.close(master_fd)
        os.close(slave_fd)
    if thread.is_alive():
        raise RuntimeError(f"pty bridge {device} did not stop")
    if errors:
        raise RuntimeError(f"pty bridge {device} <-> tcp {tcp_port} failed: {errors[0]!r}")


# --- a ground station that measures in vehicle time ------------------------------------


class GcsClient:
    """A pymavlink ground station (system 255, component 190) on its own thread.

    It beats its own GCS HEARTBEAT once per wall second, as a ground station does, and
    records for each message type from the vehicle (`target_system`, component 1) the
    vehicle time of every message: its own time_boot_ms where it has one, else the latest
    vehicle time seen (SYS_STATUS, VFR_HUD... carry none). Rates are then counted over
    windows of simulated time, which a loaded host or a lagging simulator do not distort.
    """

    HEARTBEAT_PERIOD_S = 1.0

    def __init__(self, url: str, target_system: int) -> None:
        self.url = url
        self.target_system = target_system
        self.conn: Any = mavutil.mavlink_connection(
            url, source_system=255, source_component=190, dialect="ardupilotmega")
        self.lock = threading.Lock()
        self.times_s: dict[str, list[float]] = {}
        self.acks: list[tuple[float, int, int, int, int]] = []  # t, command, result, tgt sys/comp
        self.vehicle_t_s = -1.0
        self.received = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-client", daemon=True)
        self._error: BaseException | None = None

    def __enter__(self) -> GcsClient:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.conn.close()
        if self._error is not None and exc[0] is None:
            raise RuntimeError(f"GCS client failed: {self._error!r}") from self._error

    def _run(self) -> None:
        next_beat = 0.0
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_beat:
                    # Dropped by a udpin socket until MAVProxy has sent us something: the
                    # socket does not know where to answer yet.
                    self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID,
                                                 0, 0, mav.MAV_STATE_ACTIVE)
                    next_beat = now + self.HEARTBEAT_PERIOD_S
                msg = self.conn.recv_match(blocking=True, timeout=0.1)
                if msg is not None:
                    self._record(msg)
        except Exception as exc:  # reported to the test on exit
            self._error = exc

    def _record(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        if msg.get_srcSystem() != self.target_system or msg.get_srcComponent() != 1:
            return
        with self.lock:
            t_ms = getattr(msg, "time_boot_ms", None)
            if t_ms is not None:
                self.vehicle_t_s = max(self.vehicle_t_s, t_ms / 1000.0)
            t_s = t_ms / 1000.0 if t_ms is not None else self.vehicle_t_s
            if t_s < 0:
                return  # no vehicle time yet: nothing to put this message against
            self.times_s.setdefault(kind, []).append(t_s)
            self.received += 1
            if kind == "COMMAND_ACK":
                self.acks.append((t_s, msg.command, msg.result, msg.target_system,
                                  msg.target_component))

    def vehicle_time_s(self) -> float:
        with self.lock:
            return self.vehicle_t_s

    def wait_vehicle_time(self, t_s: float, timeout_s: float) -> None:
        wait_until(lambda: self.vehicle_time_s() >= t_s, timeout_s,
                   f"vehicle time {t_s:.1f} s at the GCS (now {self.vehicle_time_s():.1f} s)")

    def rates_hz(self, t0_s: float, t1_s: float) -> dict[str, float]:
        """Messages per simulated second of each type stamped in [t0_s, t1_s)."""
        span_s = t1_s - t0_s
        with self.lock:
            counts = {kind: sum(t0_s <= t < t1_s for t in ts)
                      for kind, ts in self.times_s.items()}
        return {kind: n / span_s for kind, n in counts.items() if n}

    def measure(self, span_s: float, timeout_s: float) -> dict[str, float]:
        """Rates over the next `span_s` simulated seconds from now (waits for them)."""
        self.wait_vehicle_time(0.0, timeout_s)
        t0_s = self.vehicle_time_s()
        # A message stamped with the previous vehicle time may still be in flight.
        self.wait_vehicle_time(t0_s + span_s + 0.5, timeout_s)
        return self.rates_hz(t0_s, t0_s + span_s)


# --- a companion process ----------------------------------------------------------------


def companion_command() -> list[str]:
    exe = BIN / "cap-companion"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "cap_companion.cli"]


@dataclass
class CompanionProcess:
    """A `cap-companion` process and the JSON progress lines it prints (one per wall s)."""

    proc: subprocess.Popen
    stderr_path: Path
    log_dir: Path
    run_id: str
    lines: list[dict[str, Any]] = field(default_factory=list)
    exit_code: int | None = None

    def latest(self) -> dict[str, Any]:
        return self.lines[-1] if self.lines else {}

    def stderr_text(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def mcap_paths(self) -> list[Path]:
        return sorted((self.log_dir / self.run_id).glob("uav*.mcap"))

    def wait_status(self, predicate: Callable[[dict[str, Any]], bool], timeout_s: float,
                    what: str) -> dict[str, Any]:
        """The first progress line for which `predicate` holds (a dead companion fails at
        once, with its stderr)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.lines and predicate(self.lines[-1]):
                return self.lines[-1]
            if self.proc.poll() is not None:
                raise AssertionError(f"companion exited ({self.proc.returncode}) before "
                                     f"{what}:\n{self.stderr_text()[-3000:]}")
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}; last "
                             f"status {self.latest()}\n{self.stderr_text()[-3000:]}")

    def stop(self) -> int:
        self.exit_code = stop_process(self.proc, timeout_s=20.0)
        return self.exit_code


@contextlib.contextmanager
def companion_process(config_path: Path, uav_id: int, mavlink_url: str, log_dir: Path,
                      run_id: str = "run") -> Iterator[CompanionProcess]:
    """`cap-companion --config ... --mavlink URL`; stdout is read by a thread (a pipe that
    nobody drains would stall the companion), stderr goes to a file."""
    log_dir.mkdir(parents=True, exist_ok=True)
    stderr_path = log_dir / f"companion{uav_id}.stderr"
    cmd = [*companion_command(), "--config", str(config_path), "--uav-id", str(uav_id),
           "--mavlink", mavlink_url, "--log-dir", str(log_dir), "--run-id", run_id]
    with open(stderr_path, "w") as err:
        proc = subprocess.Popen(cmd, env=_child_env(), stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=err, text=True,
                                start_new_session=True)
    comp = CompanionProcess(proc, stderr_path, log_dir, run_id)

    def read_lines() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            with contextlib.suppress(ValueError):
                comp.lines.append(json.loads(line))

    reader = threading.Thread(target=read_lines, name="companion-stdout", daemon=True)
    reader.start()
    try:
        yield comp
    finally:
        comp.stop()
        reader.join(5.0)
        if proc.stdout is not None:
            proc.stdout.close()
