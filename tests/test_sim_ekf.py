"""EKF_STATUS_REPORT as the recorded ArduPlane 4.7 sends it: in its EXTRA3 group, its flags
stepping through the boot (uninitialised, aligned, attitude and height, then a GPS
position) at the recorded proportions of the time to pre-arm, back to uninitialised after
a reboot; none from the PX4 flavour."""

from __future__ import annotations

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.autopilot import boot
from sim_vehicle.testing import Sim, command, connect, recv
from tests.recordings import recorded_frames, trace_path
from tests.test_sim_reboot import _closed_by_peer

RECORDED_BOOT_S = 23.7  # the recorded ArduPlane's time to pre-arm (sim_vehicle/autopilot/boot.py)
FLAGS = [boot.EKF_UNINITIALISED, 0, boot.EKF_CONST_POS, boot.EKF_USING_GPS]
REBOOT = mavutil.mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
# A report's boot time is the last time_boot_ms before it (ATTITUDE at 4 Hz, SYSTEM_TIME):
# up to a quarter second early.
EARLY_S = 0.3


def _flag_steps(messages) -> list[tuple[int, float]]:
    """(flags, boot s of the first report with them) for each change of EKF_STATUS_REPORT's
    flags, the boot time taken from the last time_boot_ms seen before it."""
    steps: list[tuple[int, float]] = []
    boot_s = None
    for msg in messages:
        if hasattr(msg, "time_boot_ms"):
            boot_s = msg.time_boot_ms / 1e3
        elif msg.get_type() == "EKF_STATUS_REPORT" and (not steps or steps[-1][0] != msg.flags):
            steps.append((msg.flags, boot_s))
    return steps


def _recorded_messages(path):
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    for frame in recorded_frames(path):
        if not frame.outgoing:
            yield from parser.parse_buffer(frame.data) or []


def test_the_recorded_arduplane_steps_its_ekf_flags_as_the_simulator_does():
    """The constants in boot.py are the recording's: each step's first report on SERIAL1
    (1 Hz, at x.06 s of boot) is the first at or after its fraction of the 23.7 s."""
    steps = _flag_steps(_recorded_messages(
        trace_path("arduplane-4.7-sitl", "observer-serial1.tlog")))
    assert [flags for flags, _ in steps] == FLAGS
    starts = [0.0, boot.EKF_ALIGNED_FRACTION, boot.EKF_ATTITUDE_FRACTION,
              boot.EKF_USING_GPS_FRACTION]
    for (_, first_s), fraction in zip(steps[1:], starts[1:], strict=True):
        assert -EARLY_S <= first_s - fraction * RECORDED_BOOT_S < 1.0, (first_s, fraction)


@pytest.mark.slow
def test_ekf_status_steps_through_the_boot_and_again_after_a_reboot():
    with Sim(count=1, speedup=10.0, boot_s=RECORDED_BOOT_S) as sim:
        conn = connect(sim.port(0))
        seen = []
        while not seen or seen[-1].get_type() != "EKF_STATUS_REPORT" or \
                seen[-1].flags != boot.EKF_USING_GPS:
            seen.append(recv(conn, ["EKF_STATUS_REPORT", "SYSTEM_TIME", "ATTITUDE"], 30))
            boot_s = getattr(seen[-1], "time_boot_ms", 0) / 1e3
            assert boot_s < 2 * RECORDED_BOOT_S, f"no GPS position by {boot_s} s of boot"
        steps = _flag_steps(seen)
        assert [flags for flags, _ in steps] == FLAGS
        for (_, first_s), fraction in zip(steps[1:], [boot.EKF_ALIGNED_FRACTION,
                                                      boot.EKF_ATTITUDE_FRACTION,
                                                      boot.EKF_USING_GPS_FRACTION],
                                          strict=True):
            # Reported once a vehicle second: the first report at or after the step.
            assert -EARLY_S <= first_s - fraction * RECORDED_BOOT_S < 1.0 + EARLY_S, steps
        final = seen[-1]
        assert final.pos_horiz_variance > 0 and final.velocity_variance > 0
        assert all(m.pos_horiz_variance == 0 for m in seen
                   if m.get_type() == "EKF_STATUS_REPORT" and m.flags != boot.EKF_USING_GPS)
        # What a DroneKit-style client asks before arming: a horizontal position, not in
        # constant position mode.
        assert final.flags & 0x200 and not final.flags & 0x80

        assert command(conn, REBOOT, 1) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert _closed_by_peer(conn, 10.0)  # as SITL re-executing itself
        conn = connect(sim.port(0))
        first = recv(conn, "EKF_STATUS_REPORT", 30)
        assert first.flags == boot.EKF_UNINITIALISED
        conn.close()


def test_the_px4_flavour_sends_no_ekf_status_report():
    with Sim(count=1, speedup=10.0, args=("--flavour", "px4")) as sim:
        conn = connect(sim.port(0))
        types = ["EKF_STATUS_REPORT", "ATTITUDE"]
        first = recv(conn, "ATTITUDE", 30)
        seen = [first]
        # Ten simulated seconds, by the vehicle's own clock: ten EXTRA3 periods.
        while seen[-1].get_type() != "ATTITUDE" or \
                seen[-1].time_boot_ms - first.time_boot_ms < 10_000:
            seen.append(recv(conn, types, 30))
        assert not [m for m in seen if m.get_type() == "EKF_STATUS_REPORT"]
        conn.close()
