"""An autopilot that reboots under a running companion, on real parts: a real sim-vehicle
restarted on the same ports, as ArduPilot SITL reboots (its links drop, its clock starts
again from 0), and a real cap-companion on the default vehicle clock. The companion must
reconnect, say so (an `autopilot rebooted` event), start its flight over, and keep its one
HEARTBEAT per vehicle second on the new boot (what the autopilot's link-loss failsafe
counts): before, every HEARTBEAT was held back until the new boot's clock passed the old
one's."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from pymavlink import mavutil

from mavlink_vocab.ports import px4_onboard_ports
from sim_vehicle.testing import Sim, command, connect, sim_span, wait_for
from tests.recordings import mavlink_header, recorded_frames
from tests.test_companion_loss import _events
from tests.test_link_faults import CompanionProc, _config

REBOOT_AT_S = 80.0  # vehicle seconds of the first boot
COMMANDED_REBOOT_AT_S = 40.0  # the same, where a ground station commands the reboot


def _through_a_reboot(tmp_path, sim: Sim, url: str, reboot: Callable[[], object],
                      new_boot_s: float, reboot_at_s: float = REBOOT_AT_S
                      ) -> tuple[str, list[dict]]:
    """A companion on vehicle 0 waiting for its operator on the ground (a real aircraft's
    setting: a bench reboot); `reboot()` once its vehicle clock passes `reboot_at_s`.
    Returns its phase `new_boot_s` vehicle seconds into the new boot and its events, whose
    one `autopilot rebooted` is checked here."""
    cfg = _config(tmp_path, sim.instance, mission={"start_s": 300, "duration_s": 600,
                                                   "auto_takeoff": False})
    comp = CompanionProc(cfg, url, tmp_path)
    try:
        wait_for(lambda: comp.poll().get("t_s", 0) > reboot_at_s, 60, "the first boot")
        reboot()
        wait_for(lambda: 0 < comp.poll().get("t_s", 1e9) < reboot_at_s / 2, 60,
                 "the companion on the new boot")
        wait_for(lambda: comp.poll().get("t_s", 0) > new_boot_s, 60,
                 f"{new_boot_s:g} s of the new boot")
        phase = comp.poll()["phase"]
    finally:
        assert comp.stop() == 0
    events = _events(tmp_path / "run" / "uav0.mcap")
    (rebooted,) = [e for e in events if e["event"] == "autopilot rebooted"]
    assert rebooted["from_t_s"] > reboot_at_s and rebooted["t_s"] < reboot_at_s / 2
    return phase, events


def _command_reboot(port: int) -> None:
    """A ground station on `port` sends MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (param1 1)."""
    gcs = connect(port)
    assert command(gcs, mavutil.mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == 0


@pytest.mark.slow
def test_a_companion_follows_its_autopilot_through_a_reboot(tmp_path):
    with Sim(count=1, speedup=10.0) as sim:
        phase, events = _through_a_reboot(tmp_path, sim, f"tcp:127.0.0.1:{sim.port()}",
                                          sim.restart, 40)
    phases = [(e["from"], e["to"]) for e in events if e["event"] == "phase"]
    assert ("PREFLIGHT", "WAIT_VEHICLE") in phases and phases[-1] == ("WAIT_VEHICLE",
                                                                      "PREFLIGHT"), phases
    assert phase == "PREFLIGHT"
    # The companion's HEARTBEATs on the new boot, stamped with its vehicle time: one a second.
    newest, beats, rebooted = -np.inf, [], False
    for frame in recorded_frames(tmp_path / "run" / "uav0.mcap"):
        t_s = frame.log_time_ns / 1e9
        rebooted |= t_s < newest - 10.0
        newest = t_s if rebooted and not beats else max(newest, t_s)
        head = mavlink_header(frame.data)
        if rebooted and frame.outgoing and head is not None and head[2] == 0:
            beats.append(t_s)
    assert beats, "no HEARTBEAT from the companion on the new boot"
    span = beats[-1] - beats[0]
    assert span > 25 and len(beats) >= 0.8 * span, (len(beats), span)
    assert np.max(np.diff(beats)) < 5.0


@pytest.mark.slow
def test_a_ground_station_reboots_the_companions_vehicle_alone(tmp_path):
    """The usual way a reboot comes: a ground station beside the companion sends
    MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (after changing parameters that need one), here to
    vehicle 0 of a two-vehicle simulator. The companion's link is cut by the reboot; it
    reconnects, says the autopilot rebooted, and starts its flight over on the new boot,
    while the other vehicle's clock runs on untouched."""
    with Sim(count=2, speedup=10.0) as sim:
        other = connect(sim.port(1))
        phase, _ = _through_a_reboot(tmp_path, sim, f"tcp:127.0.0.1:{sim.port()}",
                                     lambda: _command_reboot(sim.port(0, serial=1)), 15,
                                     reboot_at_s=COMMANDED_REBOOT_AT_S)
        stamps = [m.time_boot_ms for m in sim_span(other, 2.0)]
    assert phase == "PREFLIGHT"
    # Vehicle 1 was never rebooted: its clock is the first boot's, well past vehicle 0's.
    assert stamps == sorted(stamps) and stamps[0] > (COMMANDED_REBOOT_AT_S + 15) * 1000


@pytest.mark.slow
def test_a_px4_companion_on_udp_follows_a_reboot_its_link_never_saw_drop(tmp_path):
    """PX4's onboard link is UDP: a reboot does not cut it, the vehicle goes quiet for a
    moment and then speaks from a new boot (Hold, clock from 0). Nothing tells the
    companion's link it was rebooted but the clock; it follows as over TCP."""
    with Sim(count=1, speedup=10.0, args=("--flavour", "px4", "--px4-udp")) as sim:
        _, remote = px4_onboard_ports(sim.instance)
        phase, _ = _through_a_reboot(tmp_path, sim, f"udpin:127.0.0.1:{remote}",
                                     lambda: _command_reboot(sim.port()), 15,
                                     reboot_at_s=COMMANDED_REBOOT_AT_S)
    assert phase == "PREFLIGHT"


@pytest.mark.slow
def test_a_refused_takeoff_goes_once_a_reboot_brings_the_failsafe_parameters(tmp_path):
    """`link.loss_failsafe: require` refuses to take off while the autopilot's link-loss
    failsafe would not notice the companion's loss (ArduPlane's defaults). The operator
    sets MAV_GCS_SYSID and FS_GCS_ENABL where the companion does not see it (stored, here:
    the simulator's parameters on its restart) and reboots: the companion reads the
    parameters again, judges afresh, and takes off. Before, it stayed refused until it was
    restarted itself."""
    with Sim(count=1, speedup=10.0) as sim:
        cfg = _config(tmp_path, sim.instance, link={"loss_failsafe": "require"},
                      mission={"start_s": 300, "duration_s": 600})
        comp = CompanionProc(cfg, f"tcp:127.0.0.1:{sim.port()}", tmp_path)
        try:
            wait_for(lambda: comp.poll().get("t_s", 0) > 40, 60, "40 s refused")
            assert comp.poll()["phase"] == "PREFLIGHT"
            sim.args += ("--param", f"MAV_GCS_SYSID={sim.sysid()}", "--param", "FS_GCS_ENABL=1")
            sim.restart()
            wait_for(lambda: comp.poll().get("phase") in ("TAKEOFF", "HOLD"), 60,
                     "the takeoff after the reboot")
        finally:
            assert comp.stop() == 0
    events = _events(tmp_path / "run" / "uav0.mcap")
    verdicts = [e["covered"] for e in events if e["event"] == "companion loss protection"]
    assert verdicts == [False, True], verdicts
    assert [e for e in events if e["event"] == "autopilot rebooted"]
