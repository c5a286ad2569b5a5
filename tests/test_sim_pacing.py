"""The simulator's pacing policy (sim_vehicle.pacing) on hand-made timelines, and the clock
holding and resuming without a burst."""

from __future__ import annotations

import socket
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.clock import SimClock
from sim_vehicle.pacing import Pacer
from sim_vehicle.testing import Sim


def test_a_client_that_answers_in_time_never_holds_the_clock() -> None:
    p = Pacer(max_lag_s=1.0, period_s=0.5)
    for k in range(20):
        t = k * 0.5
        assert p.due("c", t)
        p.sent("c", t, wall_s=t / 20)
        assert p.answered("c", t)
        assert p.holder(t + 0.4, wall_s=t / 20) is None


def test_a_late_client_holds_the_clock_until_it_answers() -> None:
    p = Pacer(max_lag_s=1.0)
    p.sent("c", 0.0, 0.0)
    p.answered("c", 0.0)  # it speaks TIMESYNC: from now on it is waited for
    p.sent("c", 10.0, 0.5)
    assert p.holder(10.9, 0.55) is None
    assert p.holder(11.2, 0.56) == "c"
    assert p.lag_s("c", 11.2) == pytest.approx(1.2)
    p.sent("c", 10.5, 0.52)
    assert p.answered("c", 10.5)  # answers both outstanding requests
    assert p.holder(11.2, 0.6) is None and p.lag_s("c", 11.2) == 0.0


def test_a_client_that_never_answered_is_not_waited_for() -> None:
    p = Pacer(max_lag_s=1.0)
    p.sent("gcs", 0.0, 0.0)
    assert p.holder(50.0, 2.0) is None


def test_a_dead_client_is_given_up_after_the_wall_timeout_and_waited_for_again_later() -> None:
    p = Pacer(max_lag_s=1.0, give_up_wall_s=3.0)
    p.sent("c", 0.0, 0.0)
    p.answered("c", 0.0)
    p.sent("c", 5.0, 1.0)
    assert p.holder(7.0, 2.0) == "c"
    assert p.holder(7.0, 4.1) is None and p.given_up == ["c"]
    p.sent("c", 7.5, 4.2)
    assert p.answered("c", 7.5)  # back: it holds the clock again when late
    p.sent("c", 8.0, 4.3)
    assert p.holder(9.5, 4.4) == "c"


def test_an_echo_of_nothing_asked_is_ignored() -> None:
    p = Pacer(max_lag_s=1.0)
    assert not p.answered("c", 3.0)
    p.sent("c", 5.0, 0.0)
    assert not p.answered("c", 4.0)
    assert p.lag_s("c", 6.0) == pytest.approx(1.0)


def test_requests_go_out_once_per_period() -> None:
    p = Pacer(max_lag_s=2.0, period_s=1.0)
    assert p.period_s == 1.0 and Pacer(max_lag_s=0.5).period_s == 0.5
    p.sent("c", 0.0, 0.0)
    assert not p.due("c", 0.5) and p.due("c", 1.0)
    # An answer does not bring the next request forward.
    p.answered("c", 0.0)
    assert not p.due("c", 0.5) and p.due("c", 1.0)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_bad_lags_are_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="max_lag_s"):
        Pacer(max_lag_s=bad)


def test_a_held_clock_resumes_at_its_speedup_without_catching_up() -> None:
    clock = SimClock(0.05, 20.0, wall_now_s=0.0)
    wall = 0.0
    while clock.t_s < 1.0 - 1e-9:
        wall = clock.next_due_wall_s()
        clock.advance(wall)
    clock.hold(wall)
    assert not clock.due(wall + 5.0)
    clock.release(wall + 5.0)
    assert clock.held_wall_s == pytest.approx(5.0)
    # One step is due one step's wall time after the release, not 100 steps at once.
    assert not clock.due(wall + 5.0 + 0.001)
    assert clock.due(wall + 5.0 + 0.05 / 20 + 1e-9)
    assert clock.lag_s(wall + 5.0 + 0.05 / 20) < 0.06


# --- a real sim-vehicle process and raw TCP clients ------------------------------------


class RawClient:
    """A MAVLink client on a plain socket: it reads and answers TIMESYNC only when told."""

    def __init__(self, port: int, answer: bool = True) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
        self.mav.robust_parsing = True
        self.answer = answer
        self.t_s = 0.0  # newest simulated time seen (time_boot_ms)
        self.answered = 0

    def pump(self) -> None:
        """Read what is queued; answer its TIMESYNC requests if answering."""
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return
            if not data:
                return
            for msg in self.mav.parse_buffer(data) or []:
                if hasattr(msg, "time_boot_ms"):
                    self.t_s = max(self.t_s, msg.time_boot_ms / 1000.0)
                if msg.get_type() == "TIMESYNC" and msg.tc1 == 0 and self.answer:
                    self.sock.sendall(self.mav.timesync_encode(1, msg.ts1).pack(self.mav))
                    self.answered += 1

    def run_for(self, wall_s: float) -> None:
        end = time.monotonic() + wall_s
        while time.monotonic() < end:
            self.pump()
            time.sleep(0.002)

    def close(self) -> None:
        self.sock.close()


def _run_until(client: RawClient, sim_s: float, wall_timeout_s: float) -> None:
    end = time.monotonic() + wall_timeout_s
    while client.t_s < sim_s:
        assert time.monotonic() < end, f"simulated time stuck at {client.t_s:.1f} s"
        client.pump()
        time.sleep(0.002)


def test_a_client_that_falls_behind_holds_the_clock_and_releases_it() -> None:
    with Sim(count=1, speedup=20.0, args=("--pace-max-lag-s", "1.0")) as sim:
        client = RawClient(sim.port())
        try:
            _run_until(client, 5.0, 30.0)
            assert client.answered >= 3
            before = client.t_s
            time.sleep(1.5)  # the client stalls: 30 simulated seconds at 20x unpaced
            client.answer = False
            client.pump()  # what the simulator sent while the client slept
            stalled = client.t_s - before
            # At most the lag bound, a request period and a telemetry interval on top.
            assert stalled <= 2.5, f"the clock ran {stalled:.1f} s while the client slept"
            client.answer = True
            _run_until(client, before + 10.0, 30.0)  # answered: the clock runs again
        finally:
            client.close()
        log = sim.log_text()
    assert "clock held" in log


def test_clients_that_never_answer_or_stop_answering_do_not_freeze_the_clock() -> None:
    with Sim(count=1, speedup=20.0, args=("--pace-max-lag-s", "1.0")) as sim:
        silent = RawClient(sim.port(), answer=False)  # a GCS that ignores TIMESYNC
        try:
            _run_until(silent, 15.0, 30.0)
        finally:
            silent.close()
        quitter = RawClient(sim.port())
        try:
            _run_until(quitter, 25.0, 30.0)
            assert quitter.answered >= 3
            quitter.answer = False  # alive, reading, but no longer answering
            start = quitter.t_s
            _run_until(quitter, start + 20.0, 30.0)
        finally:
            quitter.close()
        log = sim.wait_log("stopped answering TIMESYNC")
    assert "not waiting for it" in log
