"""MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN on a real sim-vehicle, as ArduPlane and PX4 answer it:
refused while armed, the parameter values each autopilot does not take refused, and an
accepted reboot that restarts that vehicle alone. Its TCP clients are disconnected (SITL
re-executes itself), it comes back on a new boot clock in its first mode, with what it
stores (parameters) and without what it only held in memory (a port's stream rates), while
the other vehicles of the process fly on."""

from __future__ import annotations

import socket
import time

import pytest
from pymavlink import mavutil

from sim_vehicle.testing import (
    Sim,
    command,
    connect,
    drain,
    message_interval_us,
    position,
    recv,
    sim_span,
    wait_armable,
    wait_until,
)

REBOOT = mavutil.mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
ARM = mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM
VFR_HUD = mavutil.mavlink.MAVLINK_MSG_ID_VFR_HUD
ACCEPTED, DENIED, FAILED, UNSUPPORTED = 0, 2, 4, 3
FIRST_BOOT_S = 20.0  # vehicle seconds before the reboot: well over a reboot's step back


def _closed_by_peer(conn: mavutil.mavfile, wall_s: float) -> bool:
    """Whether the simulator closes this TCP connection within `wall_s` (EOF on the
    socket; what arrives before it is read and dropped)."""
    sock: socket.socket = conn.port
    sock.setblocking(True)
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        sock.settimeout(max(deadline - time.monotonic(), 0.01))
        try:
            if sock.recv(65536) == b"":
                return True
        except TimeoutError:
            return False
        except ConnectionResetError:
            return True
    return False


def _param(conn: mavutil.mavfile, name: str) -> float:
    conn.mav.param_request_read_send(conn.target_system, 1, name.encode(), -1)
    return recv(conn, "PARAM_VALUE", 10, lambda m: m.param_id == name).param_value


@pytest.mark.slow
def test_arduplane_reboots_one_vehicle_and_keeps_what_it_stores():
    with Sim(count=2, speedup=10.0) as sim:
        v0, v1 = connect(sim.port(0)), connect(sim.port(1))
        wait_until(v0, lambda m: m.time_boot_ms > FIRST_BOOT_S * 1000, 30)
        # Stored: a parameter. Held in memory only: this port's stream rate.
        v0.mav.param_set_send(v0.target_system, 1, b"WP_LOITER_RAD", 77.0,
                              mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        recv(v0, "PARAM_VALUE", 10, lambda m: m.param_id == "WP_LOITER_RAD")
        assert command(v0, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, VFR_HUD, -1) == 0
        assert message_interval_us(v0, VFR_HUD) == -1

        wait_armable(v0)
        assert command(v0, ARM, 1) == ACCEPTED
        assert command(v0, REBOOT, 1) == FAILED  # refused while armed
        assert command(v0, ARM, 0) == ACCEPTED
        assert command(v0, REBOOT, 0) == UNSUPPORTED  # ArduPilot takes only 1 and 3
        assert command(v0, REBOOT, 2) == UNSUPPORTED  # no shutdown
        drain(v1)
        t1_before = position(v1).time_boot_ms
        assert command(v0, REBOOT, 1) == ACCEPTED
        assert _closed_by_peer(v0, 10.0), "the rebooted vehicle kept its TCP client"

        # The other vehicle flies on: its clock never stepped back, its link stayed up.
        span = sim_span(v1, 3.0)
        stamps = [m.time_boot_ms for m in span]
        assert stamps[0] > t1_before and stamps == sorted(stamps)

        v0 = connect(sim.port(0))
        fresh = position(v0).time_boot_ms
        # A new boot: behind the other vehicle's clock by the first boot's length.
        assert fresh < 10_000, fresh
        drain(v1)
        assert position(v1).time_boot_ms - fresh > (FIRST_BOOT_S - 2.0) * 1000
        hb = recv(v0, "HEARTBEAT", 10, lambda m: m.get_srcComponent() == 1)
        assert hb.custom_mode == 0  # MANUAL, its first mode
        assert not hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert _param(v0, "WP_LOITER_RAD") == 77.0
        assert message_interval_us(v0, VFR_HUD) > 0  # the port's rates start afresh
        log = sim.log_text()
    assert "rebooting (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)" in log
    assert "booted again" in log


@pytest.mark.slow
def test_a_rebooted_sitl_vehicle_waits_for_its_serial0_client_when_the_clock_does():
    # With --wait-for-client, SITL does not run until SERIAL0 has a client, after a reboot
    # too: the new boot's clock starts at the reconnect, not at the reboot. Vehicle 1, never
    # rebooted, measures the wait in vehicle time.
    with Sim(count=2, speedup=10.0, args=("--wait-for-client",)) as sim:
        # The clock starts once both SERIAL0s have a client: open vehicle 1's first.
        v1 = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.port(1)}", source_system=255,
                                        source_component=190, autoreconnect=False)
        v0 = connect(sim.port(0))
        wait_until(v0, lambda m: m.time_boot_ms > FIRST_BOOT_S * 1000, 30)
        assert command(v0, REBOOT, 1) == ACCEPTED
        drain(v1)  # unread since it connected: the next position is fresh
        rebooted_ms = position(v1).time_boot_ms
        assert _closed_by_peer(v0, 10.0)
        wait_until(v1, lambda m: m.time_boot_ms > rebooted_ms + 10_000, 30)
        v0 = connect(sim.port(0))
        assert position(v0).time_boot_ms < 5_000  # 10 vehicle s passed with nobody there


@pytest.mark.slow
def test_px4_answers_reboot_as_its_commander_does():
    with Sim(count=1, speedup=10.0, args=("--flavour", "px4")) as sim:
        v0 = connect(sim.port(0))
        wait_until(v0, lambda m: m.time_boot_ms > FIRST_BOOT_S * 1000, 30)
        assert command(v0, REBOOT, 0) == ACCEPTED  # "do nothing for the autopilot"
        assert command(v0, REBOOT, 2) == DENIED  # shutdown: no power control
        wait_armable(v0)
        assert command(v0, ARM, 1) == ACCEPTED
        assert command(v0, REBOOT, 1) == DENIED  # armed
        assert command(v0, ARM, 0) == ACCEPTED
        assert position(v0).time_boot_ms > FIRST_BOOT_S * 1000  # still the first boot
        assert command(v0, REBOOT, 1) == ACCEPTED
        assert _closed_by_peer(v0, 10.0)
        v0 = connect(sim.port(0))
        assert position(v0).time_boot_ms < 10_000
