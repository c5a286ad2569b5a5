"""A hostile hello sender for flood tests, run as its own process:

    python -m tests.hello_flood --group G --port P --swarm-id S --epoch E --rate 2000
                                --duration-s 20 [--victim 0] [--n-uavs 3]

For `duration-s` wall seconds it sends `rate` datagrams per second to the multicast group, a
mix of what an attacker on the link can send: garbage, hellos of another run (wrong epoch),
fresh-looking hellos forged for the other UAVs (right epoch and time, a random signature, so
that they reach the authentication), far-future hellos, and replays of the victim's own
hellos (captured from the group). It learns the swarm's current time from the victim's own
hellos. At the end it prints one JSON line: what it sent, by kind.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import struct
import sys
import time

import numpy as np

from cap_companion import hello as wire

KINDS = ("garbage", "wrong_epoch", "forged", "future", "replay")
WEIGHTS = (0.35, 0.2, 0.25, 0.1, 0.1)


def _socket(group: str, port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    s.bind((group, port))
    iface = socket.inet_aton("127.0.0.1")
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                 struct.pack("4s4s", socket.inet_aton(group), iface))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, iface)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    s.setblocking(False)
    return s


def _forged(args: argparse.Namespace, rng: random.Random, epoch: int) -> bytearray:
    """A hello forged for another UAV of the swarm (its t_s and seq set per send), claiming
    a signature it cannot have: it costs the receiver an authentication, unless refused
    before."""
    uav = rng.randrange(args.n_uavs)
    uav = uav if uav != args.victim else (uav + 1) % args.n_uavs
    pos = (rng.uniform(0, 6000), rng.uniform(0, 6000))
    hello = wire.Hello(uav_id=uav, seq=0, t_s=0.0, pos_enu_m=pos, alt_m=0.0,
                       heading_deg=0.0, speed_m_s=20.0, next_wp_enu_m=pos,
                       patch_center=(int(pos[0] // 100), int(pos[1] // 100)),
                       patch=np.ones((5, 5), np.float32), epoch=epoch,
                       session=rng.getrandbits(32))
    body = bytearray(wire.encode(hello, swarm_id=args.swarm_id))
    body[5] |= wire.FLAG_SIGNED
    struct.pack_into("<H", body, 6, len(body) + wire.SIGNATURE_BYTES)
    return body + os.urandom(wire.SIGNATURE_BYTES)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--group", required=True)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--swarm-id", type=int, required=True)
    ap.add_argument("--epoch", type=int, required=True)
    ap.add_argument("--rate", type=float, default=2000.0)
    ap.add_argument("--duration-s", type=float, default=20.0)
    ap.add_argument("--victim", type=int, default=0)
    ap.add_argument("--n-uavs", type=int, default=3)
    args = ap.parse_args(argv)
    sock = _socket(args.group, args.port)
    rng = random.Random(7)
    sent = dict.fromkeys(KINDS, 0)
    captured: list[bytes] = []
    now_s, seq = 0.0, 0
    # Made once, stamped per send (a loaded host must still manage the rate from Python).
    garbage = [rng.randbytes(rng.randrange(1, 300)) for _ in range(256)]
    templates = {"forged": [_forged(args, rng, args.epoch) for _ in range(64)],
                 "wrong_epoch": [_forged(args, rng, args.epoch ^ 0x5A5A) for _ in range(64)]}
    templates["future"] = templates["forged"]
    t_at = wire.field_offset(bytes(templates["forged"][0]), "t_s")
    seq_at = wire.field_offset(bytes(templates["forged"][0]), "seq")
    batch = 20  # datagrams per burst; bursts are paced to the rate
    t_start = time.monotonic()
    next_burst = t_start
    while time.monotonic() - t_start < args.duration_s:
        while True:  # what the swarm sends: its time, and datagrams to replay
            try:
                data = sock.recv(65536)
            except BlockingIOError:
                break
            head = wire.peek(data, swarm_id=args.swarm_id)
            if head is not None and head.uav_id == args.victim and head.epoch == args.epoch:
                now_s = max(now_s, head.t_s)
                captured = [*captured, data][-20:]
        for _ in range(batch):
            kind = rng.choices(KINDS, WEIGHTS)[0]
            if kind == "replay" and not captured:
                kind = "garbage"
            seq += 1
            if kind == "garbage":
                data = rng.choice(garbage)
            elif kind == "replay":
                data = rng.choice(captured)
            else:
                buf = rng.choice(templates[kind])
                struct.pack_into("<d", buf, t_at, 1e10 if kind == "future" else now_s)
                struct.pack_into("<I", buf, seq_at, seq & 0xFFFF_FFFF)
                data = bytes(buf)
            try:
                sock.sendto(data, (args.group, args.port))
                sent[kind] += 1
            except BlockingIOError:
                pass
        next_burst += batch / args.rate
        time.sleep(max(0.0, next_burst - time.monotonic()))
    wall = time.monotonic() - t_start
    print(json.dumps({"sent": sent, "total": sum(sent.values()), "wall_s": round(wall, 2),
                      "rate": round(sum(sent.values()) / wall, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
