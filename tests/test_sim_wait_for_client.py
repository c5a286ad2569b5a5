"""--wait-for-client, as ArduPilot SITL's SERIAL0 "tcp:0:wait": the clock stands at zero
until every vehicle's SERIAL0 has a client, so the last of them still sees the whole boot."""

from __future__ import annotations

import time

import pytest
from pymavlink import mavutil

from mavlink_vocab.modes import ARDUPLANE_INITIALISING
from sim_vehicle.clock import SimClock
from sim_vehicle.testing import Sim, recv

SPEEDUP = 50.0


def test_a_waiting_clock_stands_still_and_then_runs_from_zero_without_lag() -> None:
    clock = SimClock(0.05, 20.0, wall_now_s=100.0, waiting=True)
    assert not clock.due(100.0) and not clock.due(200.0)
    assert clock.lag_s(200.0) == 0.0 and clock.wait_s(200.0) > 0
    clock.start(200.0)
    assert not clock.waiting and clock.wall_start_s == 200.0
    assert not clock.due(200.0) and clock.due(200.0 + 0.05 / 20)
    clock.advance(200.0 + 0.05 / 20)
    assert clock.t_s == pytest.approx(0.05) and clock.lag_s(200.0 + 0.05 / 20) == 0.0
    clock.start(300.0)  # a clock that runs already is not restarted
    assert clock.wall_start_s == 200.0


def _connect(port: int) -> mavutil.mavfile:
    return mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255,
                                      source_component=190, autoreconnect=False)


def test_the_clock_starts_when_the_last_serial0_has_a_client_which_sees_the_boot() -> None:
    with Sim(count=2, speedup=SPEEDUP, boot_s=23.7, args=("--wait-for-client",)) as sim:
        first = _connect(sim.port(0))
        other_serial = _connect(sim.port(1, serial=1))  # not SERIAL0: does not count
        try:
            for conn in (first, other_serial):
                hb = recv(conn, "HEARTBEAT", 15.0)
                assert hb.custom_mode == ARDUPLANE_INITIALISING
            # Unwaited, this would be 25 simulated seconds: past the boot and the pre-arm.
            time.sleep(0.5)
            assert "the clock starts" not in sim.log_text()
            last = _connect(sim.port(1))
            try:
                hb = recv(last, "HEARTBEAT", 15.0)
                assert hb.custom_mode == ARDUPLANE_INITIALISING
                assert hb.system_status == mavutil.mavlink.MAV_STATE_CALIBRATING
                # The first streamed message was sent at the start of simulated time,
                # however late this test reads it.
                first_stream = recv(last, "SYSTEM_TIME", 15.0)
                assert first_stream.time_boot_ms < 1000
            finally:
                last.close()
            assert "the clock starts" in sim.log_text()
        finally:
            first.close()
            other_serial.close()


def test_a_waiting_simulator_stops_on_sigterm() -> None:
    with Sim(count=1, speedup=SPEEDUP, args=("--wait-for-client",)) as sim:
        assert "waiting for a client on every SERIAL0" in sim.log_text()
        assert sim.stop(timeout_s=5.0) == 0  # by itself: a kill would give -9
        assert "stopped after 0.0 s simulated" in sim.log_text()
