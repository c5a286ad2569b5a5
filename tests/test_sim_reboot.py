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
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT, FLAVOUR_PX4, Mode
from sim_vehicle.testing import (
    Sim,
    command,
    connect,
    drain,
    message_interval_us,
    position,
    read_param,
    recv,
    sim_span,
    wait_armable,
    wait_until,
)
from tests.test_sim_px4 import Rig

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
        assert read_param(v0, "STAT_BOOTCNT").param_value == 1
        assert read_param(v1, "STAT_BOOTCNT").param_value == 1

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
        # A new boot: behind the other vehicle's clock by the first boot's length (both read
        # fresh, so a slow test process changes neither).
        drain(v1)
        assert position(v1).time_boot_ms - fresh > (FIRST_BOOT_S - 2.0) * 1000, fresh
        hb = recv(v0, "HEARTBEAT", 10, lambda m: m.get_srcComponent() == 1)
        assert hb.custom_mode == 0  # MANUAL, its first mode
        assert not hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert read_param(v0, "WP_LOITER_RAD").param_value == 77.0
        # Each boot counted and saved, as ArduPilot's AP_Stats does; the other not rebooted.
        assert read_param(v0, "STAT_BOOTCNT").param_value == 2
        assert read_param(v1, "STAT_BOOTCNT").param_value == 1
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
        age_ms = position(v0).time_boot_ms
        drain(v1)
        booted_ms = position(v1).time_boot_ms - age_ms  # the boot, on vehicle 1's clock
        # It booted at the reconnect, 10 vehicle s or more after the reboot, not 1 s after.
        assert booted_ms > rebooted_ms + 9_000, (rebooted_ms, booted_ms)


@pytest.mark.slow
def test_px4_answers_reboot_as_its_commander_does():
    with Sim(count=2, speedup=10.0, args=("--flavour", "px4")) as sim:
        v0, v1 = connect(sim.port(0)), connect(sim.port(1))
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
        fresh = position(v0).time_boot_ms
        drain(v1)
        assert position(v1).time_boot_ms - fresh > (FIRST_BOOT_S - 2.0) * 1000, fresh


# --- in process: the answers, and what a reboot resets -----------------------------------

@pytest.mark.parametrize("flavour, answers", [
    (FLAVOUR_ARDUPILOT, {0: UNSUPPORTED, 1: ACCEPTED, 2: UNSUPPORTED, 3: ACCEPTED}),
    (FLAVOUR_PX4, {0: ACCEPTED, 1: ACCEPTED, 2: DENIED, 3: ACCEPTED, 1.5: ACCEPTED}),
])
def test_reboot_answers_and_restarts_only_when_it_says_so(flavour, answers):
    for param1, result in answers.items():
        rig = Rig(flavour)
        rig.run(2.0)
        assert rig.command_long(REBOOT, param1) == result, param1
        restarts = result == ACCEPTED and int(param1) != 0
        assert rig.sink.reboots == ([0] if restarts else []), param1
    rig = Rig(flavour)
    rig.run(2.0)
    assert rig.command_long(ARM, 1) == ACCEPTED
    assert rig.command_long(REBOOT, 1) == (DENIED if flavour == FLAVOUR_PX4 else FAILED)
    assert rig.sink.reboots == []


def test_a_reboot_forgets_what_the_autopilot_held_in_memory_and_keeps_what_it_stored():
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.run(40.0)
    ap = rig.ap
    assert rig.param_set("WP_LOITER_RAD", 77.0)  # stored
    assert rig.command_long(mavlink.MAV_CMD_DO_FENCE_ENABLE, 1) == ACCEPTED  # this boot only
    assert ap.params.value("FENCE_ENABLE", 0) == 1
    ap.missions[0] = ["an item"]  # stored
    ap.mission_seq[0] = 1
    ap.fence_breached[0], ap.fence_breach_count[0], ap.fence_breach_t_s[0] = True, 2, 30.0
    ap.fs_active[0], ap.batt_failsafe[0] = True, 1
    ap.state.pos_enu_m[0] = (250.0, -40.0)  # it was carried elsewhere, on the ground
    runtime_s = ap.params.value("STAT_RUNTIME", 0)
    assert runtime_s >= 30  # one save in the first boot

    ap.reboot(0, ap.t_s + 1.0)
    assert ap.down[0] and ap.is_down(0)
    rig.run(0.5)
    assert ap.down[0]
    rig.run(1.5)  # booted, past its GPS fix (the rig boots in 1 s)
    assert not ap.down[0] and ap.boot_ms(0) < 1500
    assert ap.mode[0] == int(Mode.MANUAL) and not ap.armed[0]
    assert ap.params.value("WP_LOITER_RAD", 0) == 77.0
    assert ap.params.value("FENCE_ENABLE", 0) == 0
    assert ap.missions[0] == ["an item"] and ap.mission_seq[0] == 0
    assert not ap.fence_breached[0] and ap.fence_breach_count[0] == 0
    assert not ap.fs_active[0] and ap.batt_failsafe[0] == 0
    # Home and the EKF origin are set afresh at the new fix, where the vehicle stands.
    assert ap.ekf_origin_set[0]
    assert tuple(ap.home_enu_m[0]) == tuple(ap.ekf_origin_enu_m[0]) == (250.0, -40.0)
    # Statistics are totals: the next save, 30 s into the new boot, goes on from the last.
    rig.run(31.0)
    assert ap.params.value("STAT_RUNTIME", 0) >= runtime_s + 30


def test_a_parameter_set_after_a_fence_enable_command_is_the_one_a_reboot_keeps():
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.run(2.0)
    assert rig.command_long(mavlink.MAV_CMD_DO_FENCE_ENABLE, 1) == ACCEPTED
    assert rig.param_set("FENCE_ENABLE", 1.0)  # now stored on
    rig.ap.reboot(0, rig.ap.t_s + 1.0)
    rig.run(2.0)
    assert rig.ap.params.value("FENCE_ENABLE", 0) == 1


@pytest.mark.parametrize("flavour", [FLAVOUR_ARDUPILOT, FLAVOUR_PX4])
def test_a_reboot_restarts_the_battery_monitor_and_leaves_the_pack_as_drawn(flavour):
    """A battery monitor integrates the current from its own boot: after a reboot it has
    used 0 mAh (ArduPilot reads BATT_CAPACITY full again, its capacity failsafe and pre-arm
    check start afresh) while the pack keeps what it gave, and with it its voltage and PX4's
    estimate of what is left (from the pack, not from the count)."""
    rig = Rig(flavour, own_params=flavour == FLAVOUR_PX4, SIM_BATT_CAP_AH=3.3,
              **({"BATT_CAPACITY": 3300, "BATT_LOW_MAH": 1000}
                 if flavour == FLAVOUR_ARDUPILOT else {}))
    ap = rig.ap
    rig.run(2.0)
    ap.batt_consumed_mah[0], ap.batt_energy_wh[0] = 2500.0, 27.0  # a flight, landed
    rig.run(3.0)
    before = [m for m in rig.sink.sent if m.get_type() == "BATTERY_STATUS"][-1]
    volts, pack_left_pct = ap.batt_voltage_v[0], before.battery_remaining
    # hJ; PX4 sends -1 (unknown), as recorded.
    energy = (lambda hj: hj) if flavour == FLAVOUR_ARDUPILOT else (lambda _hj: -1)
    assert (before.current_consumed, before.energy_consumed) == (2500, energy(27 * 36))
    if flavour == FLAVOUR_ARDUPILOT:
        assert pack_left_pct == 24
        assert "Battery 1 low capacity failsafe" in ap.prearm_failures(0)

    ap.reboot(0, ap.t_s + 1.0)
    rig.run(4.0)
    after = [m for m in rig.sink.sent if m.get_type() == "BATTERY_STATUS"][-1]
    assert (after.current_consumed, after.energy_consumed) == (0, energy(0))
    assert ap.batt_voltage_v[0] == volts and ap.batt_consumed_mah[0] == 2500.0
    if flavour == FLAVOUR_ARDUPILOT:
        assert after.battery_remaining == 100
        assert not any(p.startswith("Battery") for p in ap.prearm_failures(0))
    else:
        assert after.battery_remaining == pack_left_pct < 50
