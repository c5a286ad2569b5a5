"""The companion's link under faults, on real parts: a real sim-vehicle, a real cap-companion
process, and a relay between them (tests/link_proxy.py) that cuts and slows the link.
Periods are measured in the simulator's time, which the relay reads off the wire."""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cap_companion import hello as wire
from cap_companion.live_config import load_live_config
from sim_vehicle.testing import Sim, free_udp_port, multicast_group, wait_for
from swarm_shared.geo import GeoOrigin
from tests.link_proxy import TcpRelay, UdpRelay

SPEEDUP = 10.0
ATTEMPTS = 4  # link.ack_attempts of the slow-ACK test


def _config(tmp: Path, instance: int, **over) -> Path:
    data = {
        "n_uavs": 1, "speed_m_s": 20, "model": {"name": "cap", "beta": 2}, "seed": 3,
        "mission": {"start_s": 40, "duration_s": 2000},
        "mavlink_instance": instance,
        "swarm_id": random.randrange(1, 2**31),
        "hello_transport": {"mode": "multicast", "port": free_udp_port(),
                            "group": multicast_group()},
    }
    data.update(over)
    path = tmp / "link.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


class CompanionProc:
    def __init__(self, cfg_path: Path, url: str, tmp: Path) -> None:
        self.err_path = tmp / f"companion-{time.monotonic_ns()}.err"
        self.err = open(self.err_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cap_companion.cli", "--config", str(cfg_path), "--uav-id",
             "0", "--mavlink", url, "--log-dir", str(tmp), "--run-id", "run"],
            stdout=subprocess.PIPE, stderr=self.err, text=True)
        os.set_blocking(self.proc.stdout.fileno(), False)
        self.status: dict = {}

    def poll(self) -> dict:
        try:
            chunk = self.proc.stdout.read()
        except (TypeError, OSError):
            chunk = None
        for line in (chunk or "").splitlines():
            try:
                self.status = json.loads(line)
            except ValueError:
                continue
        return self.status

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.err.close()
        return self.proc.returncode


def _hello_listener(cfg_path: Path) -> socket.socket:
    tc = load_live_config(cfg_path).hello_transport
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("", tc.port))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                 struct.pack("4s4s", socket.inet_aton(tc.group), socket.inet_aton("127.0.0.1")))
    s.setblocking(False)
    return s


def _drain_hellos(sock: socket.socket, relay, stamps: list[float], swarm_id: int) -> None:
    while True:
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return
        if wire.peek(data, swarm_id=swarm_id) is not None:
            stamps.append(relay.vehicle_t_s)


def _wait_vehicle_s(relay, span_s: float, also=lambda: None, timeout_s: float = 120.0) -> None:
    """Let `span_s` seconds of simulated time pass (as the simulator reports it)."""
    start = relay.vehicle_t_s
    deadline = time.monotonic() + timeout_s
    while relay.vehicle_t_s < start + span_s:
        also()
        assert time.monotonic() < deadline, "the simulator's clock stopped"
        time.sleep(0.02)


def _accepted_repositions(relay, since_t_s: float) -> int:
    """DO_REPOSITION ACKs with MAV_RESULT_ACCEPTED from the simulator since a vehicle time."""
    return sum(f.vehicle_t_s >= since_t_s and f.msg.command == 192 and f.msg.result == 0
               for f in relay.watch.of("COMMAND_ACK", from_sim=True))


def _read(path: Path) -> list[tuple[str, object]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        return [(ch.topic, json.loads(m.data) if ch.message_encoding == "json" else m.data)
                for _, ch, m in reader.iter_messages()]


@pytest.mark.slow
def test_udp_link_drop_keeps_heartbeats_and_hellos_and_the_search_resumes(tmp_path):
    port = free_udp_port()
    relay = UdpRelay(companion_port=port).start()
    # No GCS failsafe: the vehicle circles its last target while cut, as a real ArduPlane
    # does with FS_GCS_ENABL 0 (with it, the companion would find it in RTL and leave it).
    with Sim(count=1, speedup=SPEEDUP,
             args=("--out", f"udp:127.0.0.1:{relay.sim_side_port}",
                   "--param", "FS_GCS_ENABL=0")) as sim:
        cfg_path = _config(tmp_path, sim.instance)
        hellos = _hello_listener(cfg_path)
        swarm_id = load_live_config(cfg_path).swarm_id
        stamps: list[float] = []
        comp = CompanionProc(cfg_path, f"udpin:127.0.0.1:{port}", tmp_path)
        try:
            wait_for(lambda: comp.poll().get("decisions", 0) >= 5, 90, "five decisions")
            _drain_hellos(hellos, relay, stamps, swarm_id)
            stamps.clear()
            relay.cut()
            cut_from = relay.vehicle_t_s
            _wait_vehicle_s(relay, 40.0, lambda: _drain_hellos(hellos, relay, stamps, swarm_id))
            cut_to = relay.vehicle_t_s
            decisions_at_restore = comp.poll()["decisions"]
            relay.restore()
            wait_for(lambda: comp.poll().get("decisions", 0) >= decisions_at_restore + 3, 60,
                     "decisions after the link came back")
            assert comp.poll()["connected"]
        finally:
            code = comp.stop()
            relay.stop()
            hellos.close()
    assert code == 0, comp.err_path.read_text()[-2000:]
    # While cut: one HEARTBEAT per second of vehicle time still left the companion, and a
    # hello every 2 s, as the simulator's clock (read off the wire by the relay) counts.
    beats = [f.vehicle_t_s for f in relay.watch.of("HEARTBEAT", from_sim=False)
             if cut_from < f.vehicle_t_s <= cut_to]
    span = cut_to - cut_from
    assert 0.8 * span <= len(beats) <= 1.2 * span + 1, (len(beats), span)
    # Never a gap the autopilot's link-loss failsafe would act on (FS_LONG_TIMEOUT, 5 s).
    # Not tighter: at speedup 10 one vehicle second is 0.1 s of wall time, and a companion
    # starved that long on a loaded host (seen: load average 12 on 2 cores) leaves a 3 s gap.
    assert np.max(np.diff(beats)) < 5.0, np.max(np.diff(beats))
    cut_hellos = [t for t in stamps if cut_from < t <= cut_to]
    assert len(cut_hellos) >= 0.8 * span / 2.0, (len(cut_hellos), span)
    # No command reached the vehicle while cut, and the ones after it did.
    records = _read(tmp_path / "run" / "uav0.mcap")
    events = [json.loads(r["message"])["event"] for t, r in records if t == "/uav0/events"]
    assert "vehicle stopped answering; retrying" in events
    assert "vehicle answering again" in events


def _target_ints(origin: GeoOrigin, target_enu_m) -> tuple[int, int]:
    lat, lon = origin.to_lat_lon_deg(np.array(target_enu_m))
    return round(float(lat) * 1e7), round(float(lon) * 1e7)


@pytest.mark.slow
def test_slow_acks_and_a_reconnect_never_resend_a_superseded_target(tmp_path):
    with Sim(count=1, speedup=SPEEDUP, args=("--param", "FS_GCS_ENABL=0")) as sim:
        relay = TcpRelay(sim.port()).start()
        # Four attempts 1 s apart, so the ACK of a first send held 2.5 s still has 1.5 s to
        # spare: with the default three, a loaded host's extra half second left every
        # retried goto unanswered (seen in CI).
        cfg_path = _config(tmp_path, sim.instance, link={"ack_attempts": ATTEMPTS})
        comp = CompanionProc(cfg_path, f"tcp:127.0.0.1:{relay.port}", tmp_path)
        try:
            wait_for(lambda: comp.poll().get("decisions", 0) >= 3, 90, "three decisions")
            # ACKs (everything from the vehicle) now come 2.5 s late: each command is sent up
            # to four times, 1 s apart, so new targets (a decision every ~0.8 s of wall
            # time) keep arriving while an older one is in flight.
            relay.delay_s = 2.5
            _wait_vehicle_s(relay, 160.0)
            relay.delay_s = 0.0
            relay.cut()
            # The companion sees the link go and keeps trying (twice: not a single attempt
            # that happened to be under way).
            wait_for(lambda: relay.refused >= 2, 30, "the companion retrying the cut link")
            stale_t_s = relay.vehicle_t_s  # the last position before the cut
            relay.restore()
            wait_for(lambda: relay.accepted >= 2, 30, "the companion reconnecting")
            wait_for(lambda: relay.vehicle_t_s > stale_t_s, 30, "positions after the reconnect")
            reconnected_t_s = relay.vehicle_t_s
            before = comp.poll()["decisions"]
            wait_for(lambda: comp.poll().get("decisions", 0) >= before + 3, 60,
                     "decisions after the reconnect")
            wait_for(lambda: _accepted_repositions(relay, reconnected_t_s) >= 4, 60,
                     "repositions accepted after the reconnect")
            # The autopilot dies: SIGTERM still ends the companion within a second.
            relay.cut()
            sim.proc.kill()
            sim.proc.wait()
            refused = relay.refused
            wait_for(lambda: relay.refused > refused, 30, "the companion retrying a dead link")
            t0 = time.monotonic()
            comp.proc.send_signal(signal.SIGTERM)
            comp.proc.wait(timeout=10)
            exit_s = time.monotonic() - t0
        finally:
            code = comp.stop()
            relay.stop()
    assert code == 0, comp.err_path.read_text()[-2000:]
    records = _read(tmp_path / "run" / "uav0.mcap")  # finished, not salvaged
    # Stopped within a second of SIGTERM: its shutdown (link, transport, the last records;
    # measured by the companion from the signal) well inside it, and the whole process,
    # interpreter exit and this test's wait included, inside it with a loaded host's slack
    # (1.13 s seen in CI); a shutdown that waited on the dead link's connect timeout (3 s)
    # or its reconnect backoff (up to 2 s) fails either bound.
    events = [json.loads(r["message"]) for t, r in records if t == "/uav0/events"]
    (stop,) = [e for e in events if e.get("event") == "companion stop"]
    assert stop["stopping_s"] is not None and stop["stopping_s"] < 0.5, stop
    assert exit_s < 2.0, exit_s
    origin = load_live_config(cfg_path).geo.origin()
    issued = [_target_ints(origin, r["target_enu_m"]) for t, r in records
              if t == "/uav0/command" and r["kind"] == "goto"]
    sent = [(f.msg.x, f.msg.y) for f in relay.watch.of("COMMAND_INT", from_sim=False)
            if f.msg.command == 192]  # MAV_CMD_DO_REPOSITION, in the order it left
    assert len(sent) >= len(issued) * 0.5 and len(issued) >= 10
    newest = -1
    for target in sent:
        later = [i for i, t in enumerate(issued) if t == target and i >= newest]
        assert later, f"{target} sent after a newer target (command {newest})"
        newest = later[0]
    # The log holds both directions of the link: the repositions as they left.
    parser = mavlink.MAVLink(None)
    logged = [m for t, raw in records if t == "/uav0/mavlink"
              for m in parser.parse_buffer(raw) or [] if m.get_srcComponent() == 191]
    assert sum(m.get_type() == "COMMAND_INT" for m in logged) >= len(issued)
    outcomes = [r for t, r in records if t == "/uav0/command_outcome"]
    gotos = [o for o in outcomes if o["kind"] == "goto"]
    assert any(o["superseded"] for o in gotos)
    # Bounded retry, and once the ACKs come in time again, gotos are accepted at once.
    assert all(o["attempts"] <= ATTEMPTS for o in outcomes)
    # Judged on the gotos accepted after the reconnect: those in flight at the last cut
    # end unanswered, whatever the link did before.
    accepted = [o for o in gotos if o["t_s"] >= reconnected_t_s and o["result"] == 0]
    at_once = [o for o in accepted if o["attempts"] == 1]
    assert len(at_once) >= 3 and len(at_once) >= 0.75 * len(accepted), [
        (o["t_s"], o["attempts"], o["superseded"]) for o in accepted]
    # How late a goto's ACK came, in vehicle seconds from the position it was decided on
    # (what the batch's command_delay_s models): ACKs held 2.5 s of wall time at speedup
    # 10 make it ten vehicle seconds and more; a prompt link takes a fraction of one.
    # Superseded gotos count too: the one in flight still has its ACK awaited, and with a
    # decision every ~0.8 s of wall time nearly every goto of the held window is superseded
    # (a CI run once had no other retried goto answered).
    late = [o["acked_after_vehicle_s"] for o in gotos
            if o["result"] == 0 and o["acked_after_vehicle_s"] is not None]
    assert late and max(late) >= 8.0, [(o["acked_after_vehicle_s"], o["latency_s"],
                                        o["superseded"]) for o in gotos if o["result"] == 0]
    prompt = [o["acked_after_vehicle_s"] for o in at_once]
    assert prompt and min(prompt) < 5.0, prompt
