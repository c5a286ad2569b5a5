"""The mission clock (mission.clock): each autopilot's boot clock, or the UTC the autopilots
report (SYSTEM_TIME) counted from the mission's epoch, the one aircraft booted at different
times agree on."""

from __future__ import annotations

import json
import subprocess
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cap_companion import replay, swarm
from cap_companion.adapters.autopilot_view import AutopilotView
from cap_companion.companion import MissionParams
from cap_companion.live_config import load_live_config
from mavlink_vocab.ports import tcp_port
from sim_vehicle.testing import Sim, connect, recv, wait_for
from swarm_shared import timebase
from swarm_shared.geo import GeoOrigin
from tests.test_live_swarm import Companion, _config, _exe, _read_all

ORIGIN = GeoOrigin(-35.3632621, 149.1652374, 584.0)


def _system_time(unix_s: float, boot_s: float):
    return mavlink.MAVLink_system_time_message(round(unix_s * 1e6), round(boot_s * 1e3))


def _position(boot_s: float):
    return mavlink.MAVLink_global_position_int_message(
        round(boot_s * 1e3), -353632621, 1491652374, 684000, 100000, 2000, 0, 0, 0)


def test_positions_wait_for_the_autopilots_utc_and_count_from_the_epoch():
    view = AutopilotView(1, ORIGIN, utc_epoch_s=1_800_000_000.0)
    view.feed(_position(5.0))
    assert view.telemetry is None and view.counts.no_utc_time == 1
    view.feed(_system_time(0.0, 5.5))  # no GPS time yet: 0
    view.feed(_position(6.0))
    assert view.telemetry is None and view.counts.no_utc_time == 2
    view.feed(_system_time(1_799_999_990.0, 7.0))  # UTC 10 s before the epoch at boot 7 s
    assert view.clock_offset_s == pytest.approx(-17.0)
    view.feed(_position(8.0))  # mission time -9 s: before the epoch
    assert view.telemetry is None and view.counts.before_epoch == 1
    view.feed(_position(20.0))
    assert view.telemetry.t_s == pytest.approx(3.0)
    # A SYSTEM_TIME that has moved against the boot clock is reported, not followed.
    view.feed(_system_time(1_800_000_010.0, 21.0))
    assert view.counts.utc_disagreed == 1 and view.take_warnings()
    view.feed(_position(21.5))
    assert view.telemetry.t_s == pytest.approx(4.5)


def test_a_utc_no_date_can_have_is_ignored_and_counted():
    view = AutopilotView(1, ORIGIN, utc_epoch_s=1_800_000_000.0)
    view.feed(mavlink.MAVLink_system_time_message(2**63, 7000))
    view.feed(_position(8.0))
    assert view.counts.utc_implausible == 1 and view.clock_offset_s is None
    assert view.telemetry is None and view.counts.no_utc_time == 1


def test_a_reboot_takes_the_utc_offset_afresh():
    view = AutopilotView(1, ORIGIN, utc_epoch_s=1_800_000_000.0)
    view.feed(_system_time(1_800_000_100.0, 100.0))
    view.feed(_position(200.0))
    assert view.telemetry.t_s == pytest.approx(200.0)
    # It reboots 300 s of UTC later: its boot clock starts again at 0.
    view.feed(_position(2.0))
    assert view.counts.reboots == 1 and view.counts.no_utc_time == 1
    assert view.telemetry.t_s == pytest.approx(200.0)  # nothing new until its UTC is known
    view.feed(_system_time(1_800_000_402.5, 2.5))
    view.feed(_position(3.0))
    assert view.telemetry.t_s == pytest.approx(403.0)


def test_the_vehicle_clock_ignores_system_time():
    view = AutopilotView(1, ORIGIN)
    view.feed(_system_time(1_800_000_100.0, 100.0))
    view.feed(_position(200.0))
    assert view.telemetry.t_s == 200.0 and view.clock_offset_s is None


def test_mission_clock_config_is_checked():
    m = MissionParams(clock="utc", epoch_utc="2026-12-24T09:30:00+01:00")
    assert m.epoch_utc == "2026-12-24T08:30:00.000000Z"
    assert m.utc_epoch_s(None) == timebase.epoch_unix_s("2026-12-24T08:30:00Z")
    assert MissionParams(clock="utc").utc_epoch_s(1_800_000_000_000_000_000) == 1.8e9
    assert MissionParams().utc_epoch_s(None) is None
    with pytest.raises(ValueError, match=r"needs mission\.epoch_utc"):
        MissionParams(clock="utc").utc_epoch_s(None)
    with pytest.raises(ValueError, match=r"is not mission\.epoch_utc"):
        m.utc_epoch_s(1_800_000_000_000_000_000)
    with pytest.raises(ValueError, match="UTC offset"):
        MissionParams(clock="utc", epoch_utc="2026-12-24T09:30:00")
    with pytest.raises(ValueError, match=r"only with mission\.clock: utc"):
        MissionParams(epoch_utc="2026-12-24T09:30:00Z")
    with pytest.raises(ValueError, match=r"mission\.clock must be one of"):
        MissionParams(clock="gps")


def test_a_companion_on_the_utc_clock_without_an_epoch_is_refused(tmp_path):
    cfg = _config(tmp_path, n_uavs=1, mission={"clock": "utc"})
    proc = subprocess.run([*_exe("cap-companion"), "--config", str(cfg), "--uav-id", "0",
                           "--log-dir", str(tmp_path)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "mission.clock utc needs mission.epoch_utc" in proc.stderr


BOOT_GAP_S = 8.0  # wall (= vehicle) seconds between the two autopilots' boots
START_S = 28.0  # the later one is airborne about 22 s after the epoch


@pytest.mark.slow
def test_two_aircraft_booted_apart_fly_one_mission_on_the_utc_clock(tmp_path):
    """Two simulators booted BOOT_GAP_S apart at speedup 1 (each one's UTC is the host's):
    their boot clocks disagree by more than the hello gate's 5 s future window and the 6 s
    neighbour timeout, which on the vehicle clock made each useless to the other. On the
    UTC clock both start the search at the same UTC, and each uses the other's hellos."""
    epoch_s = round(time.time()) + 2.0
    cfg_path = _config(tmp_path, n_uavs=2, sim={"speedup": 1},
                       mission={"start_s": START_S, "duration_s": 36, "takeoff_alt_m": 30,
                                "clock": "utc", "epoch_utc": epoch_s})
    cfg = load_live_config(cfg_path)
    run_id = "utc"
    run_dir = tmp_path / run_id
    (a_home, b_home) = swarm.home_positions(cfg)
    parm = swarm.write_airframe_parm(cfg, tmp_path)
    comps = [Companion(cfg_path, k, tmp_path, run_id) for k in range(2)]
    sims: list[subprocess.Popen] = []
    try:
        for k, (lat, lon, alt) in enumerate((a_home, b_home)):
            if k:
                time.sleep(BOOT_GAP_S)
            # Vehicle k of the swarm is the only vehicle of its own simulator.
            sims.append(subprocess.Popen(
                [*_exe("sim-vehicle"), "--count", "1", "--instance",
                 str(cfg.mavlink_instance + k), "--home", f"{lat:.8f},{lon:.8f},{alt:.1f}",
                 "--defaults", str(parm), "--quiet"],
                stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT))
            swarm._wait_port(tcp_port(cfg.mavlink_instance + k), 30, sims[-1])
        wait_for(lambda: all(c.poll_lines().get("phase") in ("RTL", "DONE") for c in comps),
                 150, "mission end")
    finally:
        for p in [c.proc for c in comps] + sims:
            if p.poll() is None:
                p.terminate()
        for p in [c.proc for c in comps] + sims:
            p.wait(timeout=20)
    assert [c.proc.returncode for c in comps] == [0, 0]

    logs = {k: _read_all(run_dir / f"uav{k}.mcap") for k in range(2)}
    clock = {}
    for k, msgs in logs.items():
        events = [json.loads(d["message"]) for topic, _t, d in msgs if topic.endswith("/events")]
        (set_ev,) = [e for e in events if e["event"].startswith("mission clock set")]
        clock[k] = set_ev["boot_to_mission_s"]
    # The later boot's clock is at least 6.5 s behind (its boot-to-mission offset that much
    # larger): more than the future window and the neighbour timeout.
    gap_s = clock[1] - clock[0]
    assert gap_s > BOOT_GAP_S - 1.5, clock
    cfg_run, uav_logs = replay.read_run(run_dir)
    # Replay re-decides each decision from its logged inputs, on the mission clock.
    check = replay.check_decisions(cfg_run, uav_logs)
    assert check["checked"] >= 4 and check["agreed"] == check["checked"], check
    for lg in uav_logs:
        other = 1 - lg.uav_id
        assert lg.decisions and all(d["t_s"] >= START_S for d in lg.decisions)
        # Every decision once the other's first hello can have come (one per 2 s).
        used = [any(n["id"] == other for n in d["inputs"]["neighbors"])
                for d in lg.decisions if d["t_s"] >= START_S + 2 * cfg.swarm.hello.period_s]
        assert len(used) >= 2 and all(used), (lg.uav_id, used)
        fates = [d["fate"] for topic, _t, d in logs[lg.uav_id]
                 if topic == f"/uav{lg.uav_id}/hello_rx"]
        assert fates.count("queued") >= 8 and "future" not in fates, fates
    # log_time is the autopilots' UTC: the first search decision at epoch + start_s.
    first = min(t for msgs in logs.values() for topic, t, _d in msgs
                if topic.endswith("/decision"))
    assert abs(first / 1e9 - (epoch_s + START_S)) < 2.0


def test_sim_vehicles_system_time_counts_from_its_start_time():
    """sim-vehicle --start-time (as ArduPilot SITL's): SYSTEM_TIME is that UTC plus the
    simulated time, 0 until the GPS fix, on every vehicle of the process."""
    with Sim(count=2, speedup=10, args=("--start-time", "2027-01-15T08:00:00Z")) as sim:
        for k in range(2):
            conn = connect(sim.port(k))
            msg = recv(conn, "SYSTEM_TIME", cond=lambda m: m.time_unix_usec > 0)
            utc_s = timebase.epoch_unix_s("2027-01-15T08:00:00Z")
            assert msg.time_unix_usec / 1e6 - msg.time_boot_ms / 1e3 == pytest.approx(
                utc_s, abs=0.01)
            conn.close()
