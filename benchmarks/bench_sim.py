"""How many vehicles one sim-vehicle process flies at speedup 20 without lagging.

For each fleet size the benchmark starts `sim-vehicle --count N --speedup 20`, connects a
reader (a separate process, like a real companion would be) to every vehicle's TCP port,
parses every byte with pymavlink for a fixed wall-clock window, then stops the simulator.

A fleet size passes when both
  - the simulator's own account shows no lag: simulated seconds it could not deliver stay
    under 0.5 % of the simulated time, and
  - the clients see it: on every vehicle, GLOBAL_POSITION_INT's time_boot_ms advanced at
    least 0.98 x speedup times faster than the wall clock, at >= 4 Hz simulated.
The vehicles fly (TAKEOFF then loiter), so guidance runs for all of them.

    .venv/bin/python benchmarks/bench_sim.py [--speedup 20] [--sizes 10,20,40,60] [--window-s 12]

`--log` also writes sim.mcap (ground truth of every vehicle at 2 Hz) while measuring.
The last line printed is JSON: {"speedup": 20, "max_vehicles_no_lag": ..., ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import selectors
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # also runs from a checkout that is not pip-installed
    sys.path.insert(0, str(ROOT))
from mavlink_vocab.ports import tcp_port  # noqa: E402
from sim_vehicle.testing import free_instance  # noqa: E402

GPI = 33
POSITION_MIN_HZ = 4.0


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def reader_main(ports: list[int], window_s: float, warmup_s: float) -> None:
    """Connect to every port, fly each vehicle (TAKEOFF + arm), parse everything."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    sel = selectors.DefaultSelector()
    conns = []
    for port in ports:
        sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        sock.setblocking(False)
        mav = mavlink.MAVLink(None, 255, 190)
        mav.robust_parsing = True
        conns.append({"sock": sock, "mav": mav, "n": 0, "first": None, "last": None,
                      "gpi": 0, "sysid": None})
        sel.register(sock, selectors.EVENT_READ, conns[-1])
    t0 = time.monotonic()
    commanded = False
    total = 0
    while time.monotonic() - t0 < warmup_s + window_s:
        now = time.monotonic()
        for key, _ in sel.select(0.05):
            c = key.data
            try:
                data = c["sock"].recv(1 << 16)
            except BlockingIOError:
                continue
            for msg in c["mav"].parse_buffer(data) or []:
                total += 1
                if msg.get_type() == "HEARTBEAT" and c["sysid"] is None:
                    c["sysid"] = msg.get_srcSystem()
                if msg.get_msgId() == GPI and now - t0 >= warmup_s:
                    sample = (now, msg.time_boot_ms)
                    c["first"] = c["first"] or sample
                    c["last"] = sample
                    c["gpi"] += 1
                c["n"] += 1
        if not commanded and all(c["sysid"] for c in conns) and now - t0 > 1.0:
            for c in conns:  # TAKEOFF mode, arm: everybody climbs out and loiters
                for cmd, p1, p2 in ((176, 1, 13), (400, 1, 0)):
                    msg = mavlink.MAVLink_command_long_message(c["sysid"], 1, cmd, 0, p1, p2,
                                                               0, 0, 0, 0, 0)
                    c["sock"].sendall(msg.pack(c["mav"]))
            commanded = True
    result = []
    for c in conns:
        if c["first"] is None or c["last"] is None or c["last"][0] <= c["first"][0]:
            result.append({"sysid": c["sysid"], "speedup": 0.0, "position_hz": 0.0})
            continue
        wall = c["last"][0] - c["first"][0]
        sim = (c["last"][1] - c["first"][1]) / 1000.0
        result.append({"sysid": c["sysid"], "speedup": sim / wall,
                       "position_hz": (c["gpi"] - 1) / sim if sim > 0 else 0.0,
                       "messages": c["n"]})
    print(json.dumps({"vehicles": result, "messages": total,
                      "wall_s": time.monotonic() - t0}))


def run_size(count: int, speedup: float, window_s: float, warmup_s: float,
             mcap_dir: str | None = None) -> dict:
    inst = free_instance(count)
    log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)  # noqa: SIM115
    extra = ["--log", mcap_dir] if mcap_dir else []
    sim = subprocess.Popen(
        [sys.executable, "-m", "sim_vehicle.cli", "--count", str(count), "--instance",
         str(inst), "--speedup", str(speedup), "--boot-s", "0.5", *extra],
        cwd=ROOT, env=_env(), stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30
        while "ready:" not in Path(log.name).read_text():
            if sim.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("simulator did not start:\n" + Path(log.name).read_text())
            time.sleep(0.1)
        ports = [tcp_port(inst, i) for i in range(count)]
        reader = subprocess.run(
            [sys.executable, __file__, "--reader", ",".join(map(str, ports)),
             "--window-s", str(window_s), "--warmup-s", str(warmup_s)],
            cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=window_s + 120)
        if reader.returncode != 0:
            raise RuntimeError("reader failed:\n" + reader.stderr + "\nsimulator log:\n"
                               + Path(log.name).read_text()[-3000:])
        clients = json.loads(reader.stdout.strip().splitlines()[-1])
    finally:
        sim.send_signal(signal.SIGTERM)
        try:
            sim.wait(20)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()
    text = Path(log.name).read_text()
    os.unlink(log.name)
    m = re.search(r"stopped after ([\d.]+) s simulated in ([\d.]+) s wall \(([\d.]+)x of "
                  r"[\d.]+x\), lag ([\d.]+) s", text)
    if m is None:
        raise RuntimeError("no summary line from the simulator:\n" + text[-2000:])
    sim_s, _wall_s, _achieved, lag_s = (float(g) for g in m.groups())
    speeds = [v["speedup"] for v in clients["vehicles"]]
    rates = [v["position_hz"] for v in clients["vehicles"]]
    lag_fraction = lag_s / max(sim_s, 1e-9)
    ok = (lag_fraction < 0.005 and min(speeds) >= 0.98 * speedup
          and min(rates) >= POSITION_MIN_HZ * 0.95)
    return {"vehicles": count, "ok": ok, "sim_lag_s": lag_s, "sim_s": sim_s,
            "lag_fraction": round(lag_fraction, 5), "client_speedup_min": round(min(speeds), 3),
            "client_speedup_mean": round(sum(speeds) / len(speeds), 3),
            "position_hz_min": round(min(rates), 2),
            "messages_per_wall_s": round(clients["messages"] / clients["wall_s"])}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--speedup", type=float, default=20.0)
    p.add_argument("--sizes", default="10,20,40,60,80,100,120,140,160,200",
                   help="fleet sizes to try, in order; stops at the first that lags")
    p.add_argument("--window-s", type=float, default=12.0, help="wall seconds measured")
    p.add_argument("--warmup-s", type=float, default=3.0)
    p.add_argument("--log", action="store_true",
                   help="also write sim.mcap (ground truth at 2 Hz) while measuring")
    p.add_argument("--reader", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.reader:
        reader_main([int(x) for x in args.reader.split(",")], args.window_s, args.warmup_s)
        return
    results = []
    best = 0
    mcap_dir = tempfile.mkdtemp(prefix="bench_sim_") if args.log else None
    for count in (int(s) for s in args.sizes.split(",")):
        r = run_size(count, args.speedup, args.window_s, args.warmup_s, mcap_dir)
        results.append(r)
        print(f"{count:4d} vehicles: {'ok ' if r['ok'] else 'LAG'} sim lag {r['sim_lag_s']:.2f}"
              f" s of {r['sim_s']:.0f} s, client speedup min {r['client_speedup_min']:.2f}x,"
              f" GLOBAL_POSITION_INT >= {r['position_hz_min']:.1f} Hz sim, "
              f"{r['messages_per_wall_s']} msg/s wall", flush=True)
        if not r["ok"]:
            break
        best = count
    print(json.dumps({"speedup": args.speedup, "max_vehicles_no_lag": best,
                      "target": 40, "cpus": os.cpu_count(), "window_s": args.window_s,
                      "sim_mcap": bool(args.log), "runs": results}))


if __name__ == "__main__":
    main()
