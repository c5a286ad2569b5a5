"""What authenticating a hello costs, per hello, for each mode the swarm can run in.

For a 5 x 5 patch hello (the swarm's default) and each authentication mode (none, a shared
HMAC-SHA256 key, per-UAV Ed25519 keys) it measures, on one core of this machine:
  - encode: what a sender pays per hello it sends (packing, plus the tag or signature);
  - decode: what a receiver pays per hello it accepts (framing, the tag or signature check,
    the Hello's validation);
  - screen: what a receiver pays per datagram that its gate drops before authenticating
    (peek + HelloGate.screen), the bound on work per datagram of a flood.
Each figure is the best of `--repeats` timings of `--n` operations (the least disturbed by
other processes on a shared host), in microseconds.

    .venv/bin/python benchmarks/bench_hello_auth.py [--n 5000] [--repeats 5]

The last line printed is JSON: {"modes": {"none": {"encode_us": ..., "decode_us": ...,
"bytes": ...}, "hmac": {...}, "ed25519": {...}}, "screen_us": ...}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # also runs from a checkout that is not pip-installed
    sys.path.insert(0, str(ROOT))
from cap_companion import hello as wire  # noqa: E402
from cap_companion.hello_gate import HelloGate, HelloGuardParams, epoch_of  # noqa: E402

SWARM = 1


def best_us(fn, n: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000, help="operations per timing")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if args.n < 1 or args.repeats < 1:
        ap.error("--n and --repeats must be >= 1")
    epoch = epoch_of("bench")
    rng = np.random.default_rng(1)
    hello = wire.Hello(uav_id=1, seq=1, t_s=100.0, pos_enu_m=(3100.0, 3000.0), alt_m=0.0,
                       heading_deg=90.0, speed_m_s=20.0, next_wp_enu_m=(3200.0, 3000.0),
                       patch_center=(31, 30), patch=rng.random((5, 5), dtype=np.float32),
                       epoch=epoch, session=7)
    private = [wire.generate_private_key() for _ in range(20)]
    public = [wire.public_key_of(k) for k in private]
    modes = {
        "none": ({}, {}),
        "hmac": ({"key": bytes(range(32))}, {"key": bytes(range(32))}),
        "ed25519": ({"keys": wire.SwarmKeys(public, private[1], own_id=1)},
                    {"keys": wire.SwarmKeys(public)}),
    }
    results = {}
    for name, (send_auth, recv_auth) in modes.items():
        data = wire.encode(hello, swarm_id=SWARM, **send_auth)
        assert wire.decode(data, swarm_id=SWARM, **recv_auth) == hello
        results[name] = {
            "encode_us": round(best_us(lambda a=send_auth: wire.encode(
                hello, swarm_id=SWARM, **a), args.n, args.repeats), 2),
            "decode_us": round(best_us(lambda d=data, a=recv_auth: wire.decode(
                d, swarm_id=SWARM, **a), args.n, args.repeats), 2),
            "bytes": len(data),
        }
    # A flood datagram the gate drops unread: a replay of an already accepted hello.
    gate = HelloGate(HelloGuardParams(), epoch=epoch, n_uavs=20, own_id=0, patch_shape=(5, 5),
                     period_s=2.0, cell_size_m=100.0)
    gate.admit(hello, 100.0)
    replay = wire.encode(hello, swarm_id=SWARM,
                         keys=modes["ed25519"][0]["keys"])
    assert gate.screen(wire.peek(replay, swarm_id=SWARM), 100.0) == "replayed"
    screen_us = best_us(lambda: gate.screen(wire.peek(replay, swarm_id=SWARM), 100.0), args.n,
                        args.repeats)
    for name, r in results.items():
        print(f"{name:8s} {r['bytes']:4d} bytes  encode {r['encode_us']:7.2f} us  "
              f"decode {r['decode_us']:7.2f} us per hello")
    print(f"screen   (dropped before authentication)     {screen_us:7.2f} us per datagram")
    print(json.dumps({"n": args.n, "repeats": args.repeats, "patch_cells": 5,
                      "modes": results, "screen_us": round(screen_us, 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
