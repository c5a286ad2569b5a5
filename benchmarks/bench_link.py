"""What a MAVLink link costs one companion: CPU time of a real `cap-companion` process per
100 MAVLink messages per second received from its autopilot.

A real PX4 sends about 260-300 messages per second on its onboard link, ArduPlane about 30.
The benchmark replays a real PX4's stream (the autopilot's frames of the PX4 SIH airplane
recording in the traces directory, `px4-sih-airplane/companion-global-int-frames.mcap`) to
one companion process and measures that process's CPU time:

  feeder     a thread of this process serves a TCP port, accepts the companion and sends it
             the recorded autopilot frames (system id from the trace's config, component 1)
             of one contiguous part of the flight (vehicle time 240-750 s of the recording:
             airborne, in SEARCH), with the recorded timing scaled so that R frames arrive
             per wall second, each frame in its own send (TCP_NODELAY) when it is due, as a
             UDP link delivers them; it reads and discards what the companion sends. The
             recording stamps frames every 0.5 s of vehicle time (its log_time); frames
             between two stamps are spread evenly. Nothing is looped: the companion takes
             its clock from GLOBAL_POSITION_INT.time_boot_ms, which must not jump back, so a
             run that would need more frames than the section holds is refused up front.
             Scaling the timing scales everything, GLOBAL_POSITION_INT too: at R = 1000 the
             vehicle clock runs about 3.9 times faster than the wall clock, and so do the
             companion's steps.
  companion  `python -m cap_companion.cli --config C --uav-id 0 --mavlink tcp:127.0.0.1:P`,
             C being the trace's companion-config.yaml with a free hello port; logs under a
             temporary directory. One process goes through all phases in order: idle (the
             feeder sends only the recorded HEARTBEAT, at 1 Hz), then each rate in
             increasing order; each phase settles for --settle-s, then the process's CPU
             time (user + system, all threads; psutil) is read over --window-s of wall time.
  delivery   from the companion's own log after it stopped: every frame the feeder sent
             must be in /uav0/mavlink, in order (a companion that silently drops input
             fails this). The rate delivered in a window is the number of autopilot frames
             the companion logged between its first and last state record of the window
             (/uav0/state carries the host's monotonic clock at the moment it acted on each
             position; its mavlink frames carry the vehicle time of the last position), per
             wall second; "lag" is how long after the feeder sent a GLOBAL_POSITION_INT the
             companion acted on it.
  parse      pymavlink's parse alone, in this process once the companion has stopped:
             MAVLink.parse_buffer of each of the same frames (ardupilotmega, v2, robust
             parsing, as the companion's link sets it up). `pymavlink_parse_us_per_msg` is
             its CPU time per message in a hot loop; `parse_pct_of_core` at each rate is
             measured with the frames paced at that rate for --parse-s (the thread sleeping
             between them as the companion's does, which costs several times the hot-loop
             figure on this machine), `parse_hot_pct_of_core` is rate x hot-loop cost.
`cpu_pct_per_100_msgs_s` is the least-squares slope of CPU % (of one core) over the
delivered rate, idle included, times 100. `--cprofile FILE` runs the companion under
cProfile (its CPU figures then include the profiler's overhead).

    .venv/bin/python benchmarks/bench_link.py [--rates 100,300,1000] [--window-s 15]
        [--settle-s 3] [--traces DIR] [--cprofile FILE]

The whole run takes about 90 s. The last line printed is JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import yaml
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # also runs from a checkout that is not pip-installed
    sys.path.insert(0, str(ROOT))
from cap_companion import replay  # noqa: E402

TRACES = Path(os.environ.get("CAP_TRACES", "/work/shared/traces"))
TRACE = "px4-sih-airplane"
HEARTBEAT, GPI = 0, 33
UAV = 0
SECTION_S = (240.0, 750.0)  # of the recording's vehicle clock: airborne, in SEARCH
DRAIN_S = 1.5  # heartbeats only before the companion is stopped, so it reads everything


def _header(frame: bytes) -> tuple[int, int, int, bytes] | None:
    """(system id, component id, message id, payload) of a MAVLink 1 or 2 frame."""
    if frame[:1] == b"\xfd" and len(frame) >= 10:
        return frame[5], frame[6], int.from_bytes(frame[7:10], "little"), frame[10:10 + frame[1]]
    if frame[:1] == b"\xfe" and len(frame) >= 6:
        return frame[3], frame[4], frame[5], frame[6:6 + frame[1]]
    return None


@dataclasses.dataclass
class Section:
    frames: list[bytes]  # autopilot frames, in recorded order
    times_s: np.ndarray  # recorded vehicle time of each, spread within the 0.5 s stamps
    gpi_ms: np.ndarray  # GLOBAL_POSITION_INT.time_boot_ms of a frame, -1 for other frames
    heartbeat: bytes

    @property
    def rate(self) -> float:
        """Frames per recorded (vehicle) second."""
        return (len(self.frames) - 1) / float(self.times_s[-1] - self.times_s[0])


def load_section(trace: Path, system_id: int, lo_s: float, hi_s: float) -> Section:
    stamps: list[int] = []
    frames: list[bytes] = []
    with open(trace, "rb") as f:
        for _s, _c, msg in make_reader(f).iter_messages(topics=[f"/uav{UAV}/mavlink"]):
            h = _header(msg.data)
            if h is None or h[:2] != (system_id, 1) or not lo_s * 1e9 <= msg.log_time < hi_s * 1e9:
                continue
            stamps.append(msg.log_time)
            frames.append(bytes(msg.data))
    if len(frames) < 1000:
        raise SystemExit(f"bench_link: only {len(frames)} autopilot frames of system "
                         f"{system_id} in {trace} between {lo_s} and {hi_s} s")
    t = np.array(stamps, dtype=np.float64) / 1e9
    starts = np.flatnonzero(np.r_[True, np.diff(t) > 0])
    ends = np.r_[starts[1:], len(t)]
    spans = np.diff(t[starts])
    spans = np.r_[spans, np.median(spans)]
    times = np.empty_like(t)
    for a, b, span in zip(starts, ends, spans, strict=True):
        times[a:b] = t[a] + span * np.arange(b - a) / (b - a)
    gpi = np.full(len(frames), -1, dtype=np.int64)
    heartbeat = None
    for i, fr in enumerate(frames):
        _sys, _comp, msg_id, payload = _header(fr)
        if msg_id == GPI:
            gpi[i] = int.from_bytes(payload[:4].ljust(4, b"\0"), "little")
        elif msg_id == HEARTBEAT and heartbeat is None:
            heartbeat = fr
    if heartbeat is None:
        raise SystemExit("bench_link: no autopilot HEARTBEAT in the section")
    return Section(frames, times, gpi, heartbeat)


class Feeder:
    """Serves one TCP client: the section's frames at `rate` per wall second (0: only the
    heartbeat, at 1 Hz); reads and discards what the client sends."""

    def __init__(self, section: Section) -> None:
        self.section = section
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.rate = 0.0
        self.connected = threading.Event()
        self.sent: list[bytes] = []  # every frame sent, in order
        self.gpi_sent: dict[int, float] = {}  # time_boot_ms -> monotonic when sent
        self.rx_bytes = 0
        self.exhausted = False
        self.error: str | None = None
        self.silent = False  # sends nothing at all (before the companion is stopped)
        self._stop = False
        self._conn: socket.socket | None = None
        self._threads = [threading.Thread(target=self._serve, daemon=True)]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def close(self) -> None:
        self._stop = True
        for s in (self._conn, self.server):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()
        for t in self._threads:
            t.join(timeout=5)

    def _read(self, conn: socket.socket) -> None:
        try:
            while data := conn.recv(65536):
                self.rx_bytes += len(data)
        except OSError:
            pass

    def _serve(self) -> None:
        try:
            conn, _ = self.server.accept()
        except OSError as exc:
            if not self._stop:
                self.error = f"accept: {exc}"
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._conn = conn
        reader = threading.Thread(target=self._read, args=(conn,), daemon=True)
        reader.start()
        self._threads.append(reader)
        self.connected.set()
        try:
            self._send_loop(conn)
        except OSError as exc:
            if not self._stop:
                self.error = f"send: {exc}"

    def _send_loop(self, conn: socket.socket) -> None:
        sec = self.section
        frames, times, gpi = sec.frames, sec.times_s, sec.gpi_ms
        n, i = len(frames), 0
        anchor: tuple[float, float, float] | None = None  # (wall, recorded time, rate)
        next_hb = time.monotonic()
        while not self._stop:
            rate, now = self.rate, time.monotonic()
            if self.silent:
                time.sleep(0.05)
                continue
            if rate <= 0 or i >= n:
                anchor = None
                if now >= next_hb:
                    conn.sendall(sec.heartbeat)
                    self.sent.append(sec.heartbeat)
                    next_hb = now + 1.0
                time.sleep(min(max(next_hb - now, 0.0), 0.05))
                continue
            if anchor is None or anchor[2] != rate:
                anchor = (now, float(times[i]), rate)
            wall_per_rec_s = sec.rate / rate
            due = now
            j = i
            while j < n:
                due = anchor[0] + (times[j] - anchor[1]) * wall_per_rec_s
                if due > now:
                    break
                j += 1
            if j > i:
                conn.sendall(b"".join(frames[i:j]))
                sent_at = time.monotonic()
                self.sent.extend(frames[i:j])
                for k in range(i, j):
                    if gpi[k] >= 0:
                        self.gpi_sent[int(gpi[k])] = sent_at
                i = j
                next_hb = sent_at + 1.0
                if i >= n:
                    self.exhausted = True
                    continue
            time.sleep(min(max(due - time.monotonic(), 0.0), 0.02))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _cpu_s(p: psutil.Process) -> tuple[float, float]:
    """(user + system, system) CPU seconds of the process, all its threads."""
    t = p.cpu_times()
    return t.user + t.system, t.system


@dataclasses.dataclass
class Window:
    name: str
    target_msgs_s: float
    wall: tuple[float, float]  # monotonic start, end
    cpu_pct: float
    sys_pct: float  # the kernel's part of cpu_pct
    sent: int  # frames the feeder sent during the window


def read_log(run_dir: Path, system_id: int) -> tuple[list[tuple[int, bytes]],
                                                      list[tuple[float, float]]]:
    """(log_time_ns, frame) of every autopilot frame the companion logged, and (t_s,
    monotonic_s) of its state records."""
    frames: list[tuple[int, bytes]] = []
    states: list[tuple[float, float]] = []
    for path in sorted(run_dir.glob(f"uav{UAV}*.mcap")):
        for topic, log_time, data in replay._messages(path):
            if topic == f"/uav{UAV}/mavlink":
                h = _header(data)
                if h is not None and h[:2] == (system_id, 1):
                    frames.append((log_time, bytes(data)))
            elif topic == f"/uav{UAV}/state":
                d = json.loads(data)
                if "monotonic_s" in d:
                    states.append((float(d["t_s"]), float(d["monotonic_s"])))
    return frames, states


def window_delivery(w: Window, frames: list[tuple[int, bytes]],
                    states: list[tuple[float, float]], gpi_sent: dict[int, float]) -> dict:
    """Frames the companion logged while acting on the window's positions, per wall second,
    and how long after sending a position the companion acted on it."""
    inside = [(t, m) for t, m in states if w.wall[0] <= m <= w.wall[1]]
    if len(inside) < 2:
        return {"delivered_msgs_s": 0.0, "lag_ms_p50": None, "lag_ms_max": None}
    (ta, ma), (tb, mb) = inside[0], inside[-1]
    lo, hi = round(ta * 1e9), round(tb * 1e9)
    count = sum(1 for lt, _ in frames if lo <= lt < hi)
    lags = [(m - gpi_sent[round(t * 1000)]) * 1000 for t, m in inside
            if round(t * 1000) in gpi_sent]
    return {"delivered_msgs_s": count / (mb - ma),
            "lag_ms_p50": float(np.median(lags)) if lags else None,
            "lag_ms_max": float(np.max(lags)) if lags else None}


def _parser():
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None, UAV + 1, 191)
    mav.robust_parsing = True
    return mav


def parse_cost_us(frames: list[bytes], repeats: int = 3) -> float:
    """CPU microseconds per message of pymavlink's parse_buffer, frame by frame, back to
    back (a hot loop)."""
    best = float("inf")
    for _ in range(repeats):
        mav, parsed = _parser(), 0
        t0 = time.process_time()
        for fr in frames:
            parsed += len(mav.parse_buffer(fr) or ())
        best = min(best, time.process_time() - t0)
        if parsed != len(frames):
            raise SystemExit(f"bench_link: pymavlink parsed {parsed} of {len(frames)} frames")
    return best / len(frames) * 1e6


def paced_parse_pct(section: Section, rate: float, duration_s: float) -> float:
    """Share of one core (this thread's CPU time) that parse_buffer of the same frames takes
    when they come at `rate` per second, on the feeder's schedule, the thread sleeping in
    between as the companion's does: a parser that wakes for each message runs with cold
    caches and costs several times its hot-loop figure."""
    mav = _parser()
    times, speed = section.times_s, rate / section.rate
    n = min(len(section.frames), round(rate * duration_s))
    busy, t0 = 0.0, time.monotonic()
    for k in range(n):
        wait = t0 + (times[k] - times[0]) / speed - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        c = time.thread_time()
        mav.parse_buffer(section.frames[k])
        busy += time.thread_time() - c
    return 100 * busy / (time.monotonic() - t0)


def run(args: argparse.Namespace) -> dict:
    trace_dir = Path(args.traces) / TRACE
    cfg = yaml.safe_load((trace_dir / "companion-config.yaml").read_text())
    system_id = int(cfg.get("mavlink_instance", 0)) + UAV + 1
    rates = sorted(float(r) for r in args.rates.split(","))
    section = load_section(trace_dir / "companion-global-int-frames.mcap", system_id,
                           *SECTION_S)
    need = sum(r * (args.settle_s + args.window_s) for r in rates) * 1.05
    if need > len(section.frames):
        raise SystemExit(f"bench_link: the rates and windows asked need about {need:.0f} "
                         f"frames; the flight section holds {len(section.frames)} (it is not "
                         "looped: the vehicle clock would jump back). Shorten --window-s.")
    cfg["hello_transport"] = {**cfg.get("hello_transport", {}), "port": _free_udp_port()}
    feeder = Feeder(section)
    windows: list[Window] = []
    with tempfile.TemporaryDirectory(prefix="bench-link-") as tmp:
        tmpdir = Path(tmp)
        cfg_path = tmpdir / "companion.yaml"
        cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
        cmd = [sys.executable]
        if args.cprofile:
            cmd += ["-m", "cProfile", "-o", str(Path(args.cprofile).resolve())]
        cmd += ["-m", "cap_companion.cli", "--config", str(cfg_path), "--uav-id", str(UAV),
                "--mavlink", f"tcp:127.0.0.1:{feeder.port}", "--log-dir", str(tmpdir),
                "--run-id", "bench"]
        feeder.start()
        out, err = open(tmpdir / "stdout", "wb"), open(tmpdir / "stderr", "wb")  # noqa: SIM115
        proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=out, stderr=err)
        try:
            deadline = time.monotonic() + 60
            while not feeder.connected.wait(0.2):
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit("bench_link: the companion did not connect:\n"
                                     + (tmpdir / "stderr").read_text()[-2000:])
            ps = psutil.Process(proc.pid)
            for name, rate in [("idle", 0.0)] + [(f"{r:g}", r) for r in rates]:
                feeder.rate = rate
                time.sleep(args.settle_s)
                c0, w0, s0 = _cpu_s(ps), time.monotonic(), len(feeder.sent)
                time.sleep(args.window_s)
                c1, w1, s1 = _cpu_s(ps), time.monotonic(), len(feeder.sent)
                windows.append(Window(name, rate, (w0, w1), 100 * (c1[0] - c0[0]) / (w1 - w0),
                                      100 * (c1[1] - c0[1]) / (w1 - w0), s1 - s0))
                if proc.poll() is not None:
                    raise SystemExit("bench_link: the companion exited:\n"
                                     + (tmpdir / "stderr").read_text()[-2000:])
                print(f"  {name:>6}: companion {windows[-1].cpu_pct:5.1f} % CPU, feeder sent "
                      f"{windows[-1].sent / (w1 - w0):7.1f} msgs/s", flush=True)
            feeder.rate = 0.0
            time.sleep(DRAIN_S)
            feeder.silent = True
            time.sleep(0.2)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            out.close()
            err.close()
            feeder.close()
        frames, states = read_log(tmpdir / "bench", system_id)
    if feeder.error or feeder.exhausted:
        raise SystemExit(f"bench_link: feeder {feeder.error or 'ran out of frames'}")
    logged = [fr for _, fr in frames]
    first_diff = next((k for k, (a, b) in enumerate(zip(logged, feeder.sent, strict=False))
                       if a != b), None)
    if first_diff is None and len(logged) != len(feeder.sent):
        first_diff = min(len(logged), len(feeder.sent))
    parse_us = parse_cost_us(section.frames[:20000])
    paced = {w.target_msgs_s: paced_parse_pct(section, w.target_msgs_s, args.parse_s)
             for w in windows[1:]}
    idle = windows[0]
    rows = []
    for w in windows[1:]:
        d = window_delivery(w, frames, states, feeder.gpi_sent)
        wall = w.wall[1] - w.wall[0]
        rows.append({"msgs_s": w.target_msgs_s, "cpu_pct": round(w.cpu_pct, 2),
                     "delivered_msgs_s": round(d["delivered_msgs_s"], 1),
                     "sent_msgs_s": round(w.sent / wall, 1),
                     "cpu_pct_per_100_over_idle": round(
                         100 * (w.cpu_pct - idle.cpu_pct) / max(d["delivered_msgs_s"], 1e-9), 3),
                     "lag_ms_p50": None if d["lag_ms_p50"] is None else round(d["lag_ms_p50"], 1),
                     "lag_ms_max": None if d["lag_ms_max"] is None else round(d["lag_ms_max"], 1),
                     "cpu_sys_pct": round(w.sys_pct, 2),
                     "parse_pct_of_core": round(paced[w.target_msgs_s], 2),
                     "parse_hot_pct_of_core": round(w.target_msgs_s * parse_us / 1e4, 2),
                     "keeps_up": bool(d["delivered_msgs_s"] >= 0.97 * w.target_msgs_s
                                      and (d["lag_ms_max"] or 0) < 1000)})
    x = np.array([idle.sent / (idle.wall[1] - idle.wall[0])] + [r["delivered_msgs_s"]
                                                                 for r in rows])
    y = np.array([idle.cpu_pct] + [r["cpu_pct"] for r in rows])
    slope = float(np.polyfit(x, y, 1)[0]) if len(x) >= 2 else float("nan")
    return {"bench": "link", "cpu_pct_per_100_msgs_s": round(100 * slope, 3),
            "rates": rows, "pymavlink_parse_us_per_msg": round(parse_us, 2),
            "idle_cpu_pct": round(idle.cpu_pct, 2),
            "frames_sent": len(feeder.sent), "frames_logged": len(logged),
            "logged_in_order": first_diff is None,
            "first_unlogged_frame": first_diff,
            "recorded_msgs_per_vehicle_s": round(section.rate, 1),
            "window_s": args.window_s, "cprofile": bool(args.cprofile)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", default="100,300,1000", help="messages per wall second")
    ap.add_argument("--window-s", type=float, default=15.0)
    ap.add_argument("--settle-s", type=float, default=3.0)
    ap.add_argument("--parse-s", type=float, default=3.0,
                    help="length of the paced in-process parse at each rate")
    ap.add_argument("--traces", default=str(TRACES), help="the recordings' directory "
                    "(default: $CAP_TRACES or %(default)s)")
    ap.add_argument("--cprofile", help="run the companion under cProfile, stats to this file")
    args = ap.parse_args()
    t0 = time.monotonic()
    res = run(args)
    print(f"\ncompanion CPU over {args.window_s:g} s windows; idle (heartbeat at 1 Hz): "
          f"{res['idle_cpu_pct']:.1f} % of one core")
    print(f"{'msgs/s':>7} {'sent/s':>8} {'delivered/s':>11} {'CPU %':>6} "
          f"{'%/100 over idle':>15} {'lag p50/max ms':>15} {'parse % (hot)':>14} keeps up")
    for r in res["rates"]:
        lag = (f"{r['lag_ms_p50']:.0f}/{r['lag_ms_max']:.0f}" if r["lag_ms_p50"] is not None
               else "-")
        print(f"{r['msgs_s']:7.0f} {r['sent_msgs_s']:8.1f} {r['delivered_msgs_s']:11.1f} "
              f"{r['cpu_pct']:6.1f} {r['cpu_pct_per_100_over_idle']:15.2f} {lag:>15} "
              f"{r['parse_pct_of_core']:7.2f} ({r['parse_hot_pct_of_core']:4.2f}) "
              f"{'yes' if r['keeps_up'] else 'NO'}")
    print(f"slope: {res['cpu_pct_per_100_msgs_s']:.2f} % of one core per 100 msgs/s; "
          f"pymavlink parse_buffer alone {res['pymavlink_parse_us_per_msg']:.1f} us/msg; "
          f"{res['frames_logged']} of {res['frames_sent']} frames sent are in the companion's "
          f"log{' in order' if res['logged_in_order'] else ' (NOT all, or not in order)'}; "
          f"{time.monotonic() - t0:.0f} s")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
