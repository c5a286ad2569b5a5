"""What protects the aircraft when its companion dies, on real parts: a real sim-vehicle
(whose GCS failsafe, as ArduPlane's, counts only heartbeats from MAV_GCS_SYSID) and a real
cap-companion process with each link.loss_failsafe policy."""

from __future__ import annotations

import contextlib
import json
import signal
import time

import pytest
from mcap.exceptions import EndOfFile
from mcap.stream_reader import StreamReader

from sim_vehicle.testing import Sim, connect, wait_for
from tests.test_link_faults import CompanionProc, _config


def _events(path) -> list[dict]:
    """The companion's events, also from a file its killed writer left unfinished."""
    from mcap.records import Channel, Message

    topics, out = {}, []
    with open(path, "rb") as f, contextlib.suppress(EndOfFile):
        for rec in StreamReader(f, skip_magic=False).records:
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message) and topics.get(rec.channel_id, "").endswith("events"):
                out.append(json.loads(json.loads(rec.data)["message"]))
    return out


def _loss_event(path) -> dict:
    return next(e for e in _events(path) if e["event"] == "companion loss protection")


@pytest.mark.slow
def test_warn_reports_an_unprotected_arduplane_and_require_refuses_to_take_off(tmp_path):
    with Sim(count=1, speedup=10.0) as sim:  # ArduPlane 4.7 defaults: FS_GCS_ENABL 0
        warn_dir, require_dir = tmp_path / "warn", tmp_path / "require"
        warn_dir.mkdir()
        require_dir.mkdir()
        warn = CompanionProc(_config(warn_dir, sim.instance), f"tcp:127.0.0.1:{sim.port()}",
                             warn_dir)
        try:
            wait_for(lambda: warn.poll().get("phase") == "TAKEOFF", 60, "a warned takeoff")
        finally:
            assert warn.stop() == 0
    event = _loss_event(warn_dir / "run" / "uav0.mcap")
    assert event["covered"] is False and "MAV_GCS_SYSID is 255" in event["why"]
    with Sim(count=1, speedup=10.0) as sim:
        cfg = _config(require_dir, sim.instance, link={"loss_failsafe": "require"})
        strict = CompanionProc(cfg, f"tcp:127.0.0.1:{sim.port()}", require_dir)
        obs = connect(sim.port())
        try:
            wait_for(lambda: strict.poll().get("t_s", 0) > 60, 60, "a minute of vehicle time")
            phase = strict.poll()["phase"]
            # Every HEARTBEAT of that minute, buffered since the observer connected.
            beats = []
            while (msg := obs.recv_match(blocking=False)) is not None:
                if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                    beats.append(msg.base_mode)
        finally:
            assert strict.stop() == 0
            obs.close()
    assert phase == "PREFLIGHT" and len(beats) > 30
    assert not any(mode & 128 for mode in beats)  # never armed
    names = [e["event"] for e in _events(require_dir / "run" / "uav0.mcap")]
    assert "refusing to take off: the autopilot would not notice the companion's loss" in names


@pytest.mark.slow
def test_configure_makes_the_failsafe_watch_the_companion_and_a_kill_triggers_rtl(tmp_path):
    with Sim(count=1, speedup=10.0) as sim:
        cfg = _config(tmp_path, sim.instance, link={"loss_failsafe": "configure"},
                      mission={"start_s": 40, "duration_s": 2000})
        comp = CompanionProc(cfg, f"tcp:127.0.0.1:{sim.port()}", tmp_path)
        obs = connect(sim.port())  # a ground station: its sysid-255 heartbeats stop counting
        try:
            wait_for(lambda: comp.poll().get("decisions", 0) >= 2, 90, "the search")
            killed_at = comp.poll()["t_s"]  # vehicle time of its last step
            comp.proc.send_signal(signal.SIGKILL)
            comp.proc.wait()
            deadline = time.monotonic() + 60
            mode, now_s = None, 0.0
            while time.monotonic() < deadline:
                obs.mav.heartbeat_send(6, 8, 0, 0, 4)  # GCS type, keeps sending
                msg = obs.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT"], blocking=True,
                                     timeout=1)
                if msg is None:
                    continue
                if msg.get_type() == "GLOBAL_POSITION_INT":
                    now_s = msg.time_boot_ms / 1e3
                elif msg.get_srcComponent() == 1 and msg.type == 1:
                    mode = msg.custom_mode
                    if mode == 11:  # RTL
                        break
        finally:
            comp.stop()
            obs.close()
    event = _loss_event(tmp_path / "run" / "uav0.mcap")
    assert event["covered"] is True and "MAV_GCS_SYSID" in event["why"], event
    assert mode == 11, "the vehicle did not return when its companion died"
    # FS_LONG_TIMEOUT (5 s) after the last companion heartbeat, in vehicle time, and (the
    # simulator's own guard against host lag) SIM_FS_WALL_S = 2.5 s of wall time at 10x.
    assert 5.0 <= now_s - killed_at < 5.0 + 25.0 + 10.0, (killed_at, now_s)
