"""MAVProxy's `param`, `wp`, `fence`, `mode` and `rtl` commands typed at a real MAVProxy on a
real sim-vehicle, on both flavours; what they did is read back on SERIAL1 by pymavlink (the
vehicle's state, not MAVProxy's word for it). Also MAVProxy's `reboot`, and MAVProxy on
SERIAL1 beside a companion on SERIAL0, whose HEARTBEAT the vehicle routes to it."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim_vehicle.protocol import float_bytes_to_int
from sim_vehicle.testing import Sim, connect, drain, offset, recv, wait_armable
from tests.link_harness import mavproxy_console

HOME = (-35.3632621, 149.1652374, 584.0)
MODULES = "param,wp,fence,mode,arm,cmdlong"
WALL_S = 30.0  # safety net per console answer
GEOFENCE = 0x100000  # MAV_SYS_STATUS_GEOFENCE


def _wp_file(path: Path, flavour: str) -> list[tuple[float, float]]:
    """A QGC WPL 110 mission: (ArduPilot) home in slot 0, a takeoff, three waypoints."""
    points = [offset(HOME[0], HOME[1], n, e) for n, e in ((600, 0), (600, 600), (0, 600))]
    rows = [(22, 3, 0.0, 0.0, 50.0)] + [(16, 3, lat, lon, 60.0) for lat, lon in points]
    if flavour == "ardupilot":
        rows.insert(0, (16, 0, HOME[0], HOME[1], HOME[2]))
    lines = ["QGC WPL 110"]
    for k, (cmd, frame, lat, lon, alt) in enumerate(rows):
        lines.append(f"{k}\t{int(k == 0)}\t{frame}\t{cmd}\t0\t0\t0\t0\t{lat:.8f}\t{lon:.8f}\t"
                     f"{alt:.2f}\t1")
    path.write_text("\n".join(lines) + "\n")
    return points


def _fence_file(path: Path) -> None:
    """An inclusion polygon of four vertices and an exclusion circle (QGC WPL 110 with
    MAV_CMD_NAV_FENCE_* items, the form MAVProxy's `fence save` writes)."""
    corners = [offset(HOME[0], HOME[1], n, e) for n, e in
               ((-1000, -1000), (-1000, 1000), (1000, 1000), (1000, -1000))]
    hole = offset(HOME[0], HOME[1], 500, 500)
    lines = ["QGC WPL 110"]
    for k, (lat, lon) in enumerate(corners):
        lines.append(f"{k}\t0\t0\t5001\t4\t0\t0\t0\t{lat:.8f}\t{lon:.8f}\t0\t1")
    lines.append(f"4\t0\t0\t5004\t150\t0\t0\t0\t{hole[0]:.8f}\t{hole[1]:.8f}\t0\t1")
    path.write_text("\n".join(lines) + "\n")


def _items(conn, sysid: int, mission_type: int) -> list:
    conn.mav.mission_request_list_send(sysid, 1, mission_type)
    count = recv(conn, "MISSION_COUNT", 10, lambda m: m.mission_type == mission_type).count
    out = []
    for seq in range(count):
        conn.mav.mission_request_int_send(sysid, 1, seq, mission_type)
        out.append(recv(conn, "MISSION_ITEM_INT", 10, lambda m, s=seq: m.seq == s))
    return out


# PX4 custom modes as DO_SET_MODE (base mode, main mode, sub mode) arguments.
PX4_MODES = {"AUTO": "1 4 4", "RTL": "1 4 5", "LOITER": "1 4 3"}


def _mode(mp, name: str, px4: bool) -> None:
    """A mode change typed at MAVProxy. On ArduPilot `rtl` and `mode NAME`. On PX4 MAVProxy
    1.8.75 cannot: its `mode MISSION` hands pymavlink's PX4 mode tuple to set_mode, which
    fails before sending ("required argument is not a float"; a real PX4 sees nothing either),
    so a MAVProxy user sends DO_SET_MODE with `long`."""
    if px4:
        mp.send(f"long DO_SET_MODE {PX4_MODES[name]}")
    else:
        mp.send("rtl" if name == "RTL" else f"mode {name}")


def _decoded(pv, px4: bool) -> float:
    """A PARAM_VALUE's value: PX4's integers arrive as their int32 bytes in the float."""
    if px4 and pv.param_type == 6:  # MAV_PARAM_TYPE_INT32
        return float(float_bytes_to_int(pv.param_value))
    return pv.param_value


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavproxy_param_wp_fence_mode_rtl(flavour: str, tmp_path: Path) -> None:
    home = "{},{},{}".format(*HOME)
    px4 = flavour == "px4"
    loiter = "NAV_LOITER_RAD" if px4 else "WP_LOITER_RAD"
    with Sim(speedup=10, args=("--flavour", flavour, "--home", home)) as sim, \
            mavproxy_console(sim.port(), MODULES) as mp:
        obs = connect(sim.port(serial=1))
        sysid = sim.sysid()
        try:
            # param set / show: a float and an integer (PX4 sends integers byte-wise)
            ints = "NAV_DLL_ACT" if px4 else "FS_LONG_ACTN"
            for name, value in ((loiter, 95.0), (ints, 2.0)):
                mark = mp.send(f"param show {name}")
                mp.wait_log(name, WALL_S, mark)
                mp.send(f"param set {name} {value:g}")
                # the vehicle announces a changed parameter on every link, as ArduPilot does
                recv(obs, "PARAM_VALUE", WALL_S,
                     lambda m, n=name, v=value: m.param_id == n and _decoded(m, px4) == v)
                mark = mp.send(f"param show {name}")
                shown = mp.wait_log(name, WALL_S, mark).split(name, 1)[1].split()[0]
                assert float(shown) == value, (name, shown)

            # wp load / list
            points = _wp_file(tmp_path / "mission.txt", flavour)
            mark = mp.send(f"wp load {tmp_path / 'mission.txt'}")
            mp.wait_log("Sent all", WALL_S, mark)
            items = _items(obs, sysid, 0)
            assert [it.command for it in items] == ([16] if not px4 else []) + [22, 16, 16, 16]
            assert abs(items[-1].x - round(points[-1][0] * 1e7)) <= 1
            mark = mp.send("wp list")
            mp.wait_log(f"Requesting {len(items)} waypoints", WALL_S, mark)
            mp.wait_log(f"{items[-1].x * 1e-7:.7f}", WALL_S, mark)  # the last one printed

            # fence load / list
            _fence_file(tmp_path / "fence.txt")
            mark = mp.send(f"fence load {tmp_path / 'fence.txt'}")
            mp.wait_log("Sent all", WALL_S, mark)
            fence = _items(obs, sysid, 1)
            assert [it.command for it in fence] == [5001] * 4 + [5004]
            assert fence[4].param1 == pytest.approx(150.0)
            mark = mp.send("fence list")
            mp.wait_log("Requesting 5 fence items", WALL_S, mark)
            mark = mp.send("fence enable")  # DO_FENCE_ENABLE
            mp.wait_log("ACCEPTED", WALL_S, mark)
            drain(obs)  # SYS_STATUS from after the enable
            if px4:  # the recorded PX4 marks no geofence in SYS_STATUS
                status = recv(obs, "SYS_STATUS", WALL_S)
                assert not (status.onboard_control_sensors_present
                            | status.onboard_control_sensors_health) & GEOFENCE
            else:  # ArduPilot: on, and healthy (inside)
                status = recv(obs, "SYS_STATUS", WALL_S,
                              lambda m: m.onboard_control_sensors_enabled & GEOFENCE)
                assert status.onboard_control_sensors_present & GEOFENCE
                assert status.onboard_control_sensors_health & GEOFENCE

            # mode, arm, AUTO flies the mission; rtl
            wait_armable(obs)
            _mode(mp, "AUTO", px4)
            recv(obs, "HEARTBEAT", 20, lambda m: m.custom_mode == (0x04040000 if px4 else 10))
            mp.send("arm throttle")
            recv(obs, "HEARTBEAT", 20, lambda m: m.base_mode & 128)
            recv(obs, "MISSION_ITEM_REACHED", 60, lambda m: m.seq == (2 if not px4 else 1))
            _mode(mp, "RTL", px4)
            rtl = 0x05040000 if px4 else 11  # AUTO.RTL / RTL
            recv(obs, "HEARTBEAT", 20, lambda m: m.custom_mode == rtl)
            _mode(mp, "LOITER", px4)
            loiter_mode = 0x03040000 if px4 else 12
            recv(obs, "HEARTBEAT", 20, lambda m: m.custom_mode == loiter_mode)
        finally:
            obs.close()
        assert sim.alive()


def test_mavproxy_reboots_the_vehicle_and_commands_it_on_the_new_boot() -> None:
    # MAVProxy's `reboot` (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, param1 1): the simulator cuts
    # its TCP clients, as SITL does when it restarts; MAVProxy reconnects by itself and
    # commands the vehicle on the new boot.
    home = "{},{},{}".format(*HOME)
    with Sim(speedup=10, args=("--home", home)) as sim, \
            mavproxy_console(sim.port(), MODULES + ",misc") as mp:
        obs = connect(sim.port(serial=1))
        first_boot_ms = recv(obs, "GLOBAL_POSITION_INT", WALL_S,
                             lambda m: m.time_boot_ms > 40_000).time_boot_ms
        mp.send("reboot")
        sim.wait_log("booted again", WALL_S)
        obs = connect(sim.port(serial=1))  # SERIAL1's client was cut too
        # A step back: the new boot's clock is behind where the first one had got.
        assert recv(obs, "GLOBAL_POSITION_INT", WALL_S).time_boot_ms < first_boot_ms
        recv(obs, "SYS_STATUS", WALL_S, lambda m: m.onboard_control_sensors_health & 0x20)
        mp.send("rtl")  # after the GPS fix: a mode change MAVProxy sends on the new link
        recv(obs, "HEARTBEAT", WALL_S, lambda m: m.get_srcComponent() == 1
             and m.custom_mode == 11)


def test_mavproxy_on_serial1_sees_the_companion_on_serial0_and_still_commands_the_autopilot(
) -> None:
    # A ground station on its own port beside a companion, as on an aircraft with a telemetry
    # radio on TELEM1: the autopilot routes the companion's HEARTBEAT to it, and MAVProxy
    # reports a second component without taking it for the vehicle it commands.
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    home = "{},{},{}".format(*HOME)
    with Sim(speedup=10, args=("--home", home)) as sim:
        companion = mavutil.mavlink_connection(
            f"tcp:127.0.0.1:{sim.port(serial=0)}", source_system=sim.sysid(),
            source_component=191, autoreconnect=False)
        assert companion.wait_heartbeat(timeout=WALL_S) is not None

        def beat() -> None:
            companion.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                         mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)

        beat()
        with mavproxy_console(sim.port(serial=1), MODULES) as mp:
            beat()
            mp.wait_log(f"Detected vehicle {sim.sysid()}:191", WALL_S)
            mark = mp.send("param show WP_LOITER_RAD")
            assert "80" in mp.wait_log("WP_LOITER_RAD", WALL_S, mark).split("WP_LOITER_RAD")[-1]
            obs = connect(sim.port(serial=2))
            wait_armable(obs)
            mp.send("mode GUIDED")
            recv(obs, "HEARTBEAT", WALL_S, lambda m: m.get_srcComponent() == 1
                 and m.custom_mode == 15)
            # MAVProxy's own HEARTBEAT (system 255, once a wall second) reaches the
            # companion's port as well.
            drain(companion)
            recv(companion, "HEARTBEAT", WALL_S, lambda m: m.get_srcSystem() == 255)
        companion.close()
