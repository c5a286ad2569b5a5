"""A flight controller on USB that is unplugged and plugged in again, on real parts: a real
sim-vehicle behind a pty (the serial cable), reached through a stable symlink as real
companions reach theirs (/dev/serial/by-id/...), and a real cap-companion process. The
device disappears until the companion has reported its vehicle lost, then comes back as a
new tty behind the same name: the companion keeps running, reopens it by itself, and searches
on."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import pytest

from sim_vehicle.testing import Sim, wait_for
from tests.link_harness import pty_bridge
from tests.test_companion_loss import _events
from tests.test_link_faults import CompanionProc, _config

SPEEDUP = 10.0


@pytest.fixture
def by_id():
    """A stable name for the device under /dev, as udev gives a USB autopilot (the companion
    takes only /dev/... paths as serial): a symlink in /dev/shm, the one place under /dev a
    test may write."""
    if not os.access("/dev/shm", os.W_OK):
        pytest.skip("/dev/shm is not writable here")
    path = Path(tempfile.mkdtemp(prefix="cap-serial-", dir="/dev/shm")) / "usb-ArduPilot-if00"
    yield path
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    path.parent.rmdir()


@pytest.mark.slow
def test_a_serial_autopilot_unplugged_and_plugged_in_again_is_flown_on(tmp_path, by_id):
    with Sim(count=1, speedup=SPEEDUP) as sim:
        cfg = _config(tmp_path, sim.instance, mission={"start_s": 60, "duration_s": 2000})
        with contextlib.ExitStack() as plugged:
            device = plugged.enter_context(pty_bridge(sim.port()))
            os.symlink(device, by_id)
            comp = CompanionProc(cfg, f"{by_id},115200", tmp_path)
            try:
                wait_for(lambda: comp.poll().get("phase") == "SEARCH"
                         and comp.poll().get("decisions", 0) >= 2, 120, "the search")
            except BaseException:
                comp.stop()
                raise
            plugged.close()  # unplugged: the tty and its name are gone
        try:
            os.unlink(by_id)
            before = comp.poll()
            # Gone until the companion reports the vehicle lost (no HEARTBEAT for 3 s of wall
            # time: 30 s of vehicle time here), while it keeps trying to reopen the name.
            wait_for(lambda: not comp.poll().get("connected", True), 30,
                     "the companion to see the link gone")
            assert comp.proc.poll() is None, "the companion exited with its device gone"
            with pty_bridge(sim.port()) as device2:  # plugged in again: another tty
                os.symlink(device2, by_id)
                wait_for(lambda: comp.poll().get("connected")
                         and comp.poll().get("decisions", 0) >= before["decisions"] + 3, 90,
                         "three more decisions after the device came back")
                status = comp.poll()
                assert comp.stop() == 0
        finally:
            if comp.proc.poll() is None:
                comp.stop()
    assert status["phase"] == "SEARCH", status
    events = _events(tmp_path / "run" / "uav0.mcap")
    names = [e["event"] for e in events]
    assert "vehicle stopped answering; retrying" in names, names
    assert "vehicle answering again" in names, names
    assert names.index("vehicle stopped answering; retrying") < \
        len(names) - 1 - names[::-1].index("vehicle answering again")
