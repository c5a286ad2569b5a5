"""MAVSDK's mission, action, telemetry and geofence plugins against real sim-vehicle processes,
on both flavours, the way a user of MAVSDK flies ArduPlane or PX4.

Everything the vehicle does is waited for on its own (simulated) clock, read by a pymavlink
client on SERIAL1 next to MAVSDK's SERIAL0; wall-clock timeouts are only a safety net.
(The param plugin on both flavours is in test_sim_mavsdk.py.)
"""

from __future__ import annotations

import math
import threading

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402  (after importorskip)
from mavsdk.plugins.action.action import Action, ActionError  # noqa: E402
from mavsdk.plugins.geofence.geofence import (  # noqa: E402
    Circle,
    FenceType,
    Geofence,
    GeofenceData,
    Point,
    Polygon,
)
from mavsdk.plugins.mission.mission import (  # noqa: E402
    Mission,
    MissionError,
    MissionItem,
    MissionPlan,
    MissionResult,
)
from mavsdk.plugins.mission_raw.mission_raw import MissionRaw  # noqa: E402
from mavsdk.plugins.param.param import Param  # noqa: E402
from mavsdk.plugins.telemetry.telemetry import FlightMode, Telemetry  # noqa: E402

from sim_vehicle.testing import (  # noqa: E402
    Sim,
    connect,
    distance_m,
    drain,
    offset,
    recv,
    wait_for,
)

SPEEDUP = 20
HOME = (-35.3632621, 149.1652374, 584.0)
WAYPOINTS_NE_M = ((700.0, 0.0), (700.0, 600.0), (0.0, 600.0))
ALT_M = 60.0
# Wall-clock safety nets only: at speedup 20 a 3 km mission is about 10 wall seconds.
MISSION_WALL_S = 120.0
GEOFENCE_BIT = 0x100000  # MAV_SYS_STATUS_GEOFENCE


class SdkVehicle:
    """MAVSDK on SERIAL0 of a simulator and a pymavlink observer on SERIAL1."""

    def __init__(self, sim: Sim) -> None:
        self.sim = sim
        self.sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        self.sdk.add_any_connection(f"tcpout://127.0.0.1:{sim.port()}")
        system = self.sdk.first_autopilot(15.0)
        assert system is not None, "MAVSDK found no autopilot"
        self.system = system
        self.telemetry = Telemetry(system)
        self.action = Action(system)
        self.observer = connect(sim.port(serial=1))

    def close(self) -> None:
        self.observer.close()
        self.sdk.destroy()

    def wait_sim_s(self, predicate, sim_s: float, what: str) -> None:
        """Wait until `predicate()` holds, for at most `sim_s` simulated seconds."""
        first = recv(self.observer, "GLOBAL_POSITION_INT", 10.0).time_boot_ms
        while not predicate():
            now = recv(self.observer, "GLOBAL_POSITION_INT", 10.0).time_boot_ms
            if now - first > sim_s * 1000:
                raise AssertionError(f"{what}: not within {sim_s} simulated s")


def _wait_takeoff(v: SdkVehicle, flavour: str) -> None:
    """Until the takeoff is over (EXTENDED_SYS_STATE in air, not taking off): PX4 ends it
    itself by switching to Hold, and a mode change before that makes it fail, as on a real
    PX4; ArduPlane's climbs on in GUIDED."""
    recv(v.observer, "EXTENDED_SYS_STATE", MISSION_WALL_S,
         lambda m: m.landed_state == 2)  # MAV_LANDED_STATE_IN_AIR
    if flavour == "px4":
        # 30 s: the window starts at a position the observer may have buffered, and MAVSDK
        # (on the other link) reads the Hold a heartbeat after the vehicle is in it.
        v.wait_sim_s(lambda: v.telemetry.flight_mode() == FlightMode.HOLD, 30,
                     "PX4 to be in Hold after its takeoff")
    v.wait_sim_s(lambda: v.telemetry.position().relative_altitude_m > 40, 90, "takeoff climb")


def _plan(flavour: str) -> MissionPlan:
    """Takeoff then three waypoints; on ArduPilot the first item fills slot 0, which the
    autopilot keeps for home (as a real ArduPlane does with MAVSDK's mission plugin)."""
    def item(north_m: float, east_m: float, **kw: object) -> MissionItem:
        lat, lon = offset(HOME[0], HOME[1], north_m, east_m)
        return MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=ALT_M,
                           is_fly_through=True, acceptance_radius_m=40.0, **kw)
    items = [item(0, 0, vehicle_action=MissionItem.VehicleAction.TAKEOFF)]
    items += [item(n, e) for n, e in WAYPOINTS_NE_M]
    if flavour == "ardupilot":
        items.insert(0, item(0, 0))  # the home slot
    return MissionPlan(items)


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavsdk_mission_flies_every_waypoint_with_progress_and_finishes(flavour: str) -> None:
    home = "{},{},{}".format(*HOME)
    with Sim(speedup=SPEEDUP, args=("--flavour", flavour, "--home", home)) as sim:
        v = SdkVehicle(sim)
        try:
            mission = Mission(v.system)
            progress: list[tuple[int, int]] = []
            lock = threading.Lock()

            def on_progress(p, _user) -> None:
                with lock:
                    progress.append((p.current, p.total))

            mission.subscribe_mission_progress(on_progress)
            mission.set_return_to_launch_after_mission(False)
            plan = _plan(flavour)
            mission.upload_mission(plan)
            wait_for(lambda: v.telemetry.health().is_armable, 15, "is_armable")
            drain(v.observer)  # from here on it queues what the flight sends
            v.action.arm()
            mission.start_mission()
            wait_for(lambda: v.telemetry.flight_mode() == FlightMode.MISSION, 10, "MISSION mode")

            reached: list[int] = []
            closest = [math.inf] * len(WAYPOINTS_NE_M)
            targets = [offset(HOME[0], HOME[1], n, e) for n, e in WAYPOINTS_NE_M]
            first = recv(v.observer, "GLOBAL_POSITION_INT").time_boot_ms
            while not mission.is_mission_finished():
                msg = recv(v.observer, ["GLOBAL_POSITION_INT", "MISSION_ITEM_REACHED"],
                           MISSION_WALL_S)
                if msg.get_type() == "MISSION_ITEM_REACHED":
                    reached.append(msg.seq)
                    continue
                for k, (lat, lon) in enumerate(targets):
                    closest[k] = min(closest[k], distance_m(msg.lat * 1e-7, msg.lon * 1e-7,
                                                            lat, lon))
                assert msg.time_boot_ms - first < 600_000, (
                    f"not finished in 600 sim s: reached {reached}, progress {progress[-3:]}, "
                    f"now {mission.mission_progress()}")
            # MAVSDK (on SERIAL0) can see the end before this observer (on SERIAL1) has read
            # the last MISSION_ITEM_REACHED: both links carry it at the same vehicle time, so it
            # comes before MISSION_CURRENT says the mission is complete, and within a few
            # simulated seconds of that. The seconds count from when the observer itself reads
            # the end: on a loaded host it reads the same vehicle time later than MAVSDK does.
            # Every read keeps the item reports (one for positions alone would drop them).
            start = 1 if flavour == "ardupilot" else 0
            last = start + len(WAYPOINTS_NE_M)
            complete_ms = None
            complete_seen = False
            while last not in reached:
                msg = recv(v.observer, ["GLOBAL_POSITION_INT", "MISSION_ITEM_REACHED",
                                        "MISSION_CURRENT"], MISSION_WALL_S)
                kind = msg.get_type()
                if kind == "MISSION_ITEM_REACHED":
                    reached.append(msg.seq)
                elif kind == "MISSION_CURRENT":
                    complete_seen |= msg.mission_state == 5  # MISSION_STATE_COMPLETE
                elif complete_seen:
                    complete_ms = complete_ms if complete_ms is not None else msg.time_boot_ms
                    assert msg.time_boot_ms - complete_ms < 5_000, (
                        f"item {last} not reported 5 sim s after the end: {reached}")
            # Every waypoint was flown, the first one too.
            assert max(closest) < 60, closest
            assert reached[:4] == list(range(start, start + 4))
            total = len(WAYPOINTS_NE_M) + 1 + start
            wait_for(lambda: progress and progress[-1] == (total, total), 10,
                     "mission progress to report the end")  # callbacks arrive on their own
            with lock:
                seen = list(progress)
            assert [c for c, _ in seen] == sorted(c for c, _ in seen)  # forward only
            assert any(c == start + 1 for c, _ in seen)  # the takeoff's successor reported
            # At the end: ArduPlane switches to RTL, PX4 holds; both stay armed.
            after = FlightMode.RETURN_TO_LAUNCH if flavour == "ardupilot" else FlightMode.HOLD
            wanted = 11 if flavour == "ardupilot" else 0x03040000  # RTL / AUTO.LOITER
            recv(v.observer, "HEARTBEAT", 10, lambda m: m.custom_mode == wanted)
            wait_for(lambda: v.telemetry.flight_mode() == after, 10, after.name)  # MAVSDK's view
            assert v.telemetry.armed()
            current = recv(v.observer, "MISSION_CURRENT")
            assert current.mission_state == 5  # MISSION_STATE_COMPLETE
            if flavour == "px4":
                back = mission.download_mission()
                assert len(back.mission_items) == len(plan.mission_items)
                for sent, got in zip(plan.mission_items, back.mission_items, strict=True):
                    assert distance_m(sent.latitude_deg, sent.longitude_deg,
                                      got.latitude_deg, got.longitude_deg) < 0.05
                    assert got.relative_altitude_m == pytest.approx(ALT_M)
            else:
                # ArduPilot sends home back in slot 0 in frame GLOBAL (0), which MAVSDK's
                # mission plugin cannot read (and its failed download forgets the uploaded plan,
                # progress included: so it comes last). As on a real ArduPlane; raw works.
                with pytest.raises(MissionError) as err:
                    mission.download_mission()
                assert err.value.result == MissionResult.UNSUPPORTED
                raw = MissionRaw(v.system).download_mission()
                assert [it.command for it in raw] == [16, 22, 16, 16, 16]
                assert raw[0].frame == 0 and raw[0].z == pytest.approx(HOME[2], abs=0.5)
        finally:
            v.close()
        assert sim.alive()


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavsdk_action_takeoff_goto_rtl_and_telemetry(flavour: str) -> None:
    home = "{},{},{}".format(*HOME)
    with Sim(speedup=SPEEDUP, args=("--flavour", flavour, "--home", home)) as sim:
        v = SdkVehicle(sim)
        try:
            fixes = []
            lock = threading.Lock()

            def on_position(pos, _user) -> None:
                with lock:
                    fixes.append(pos)

            v.telemetry.subscribe_position(on_position)
            wait_for(lambda: v.telemetry.health().is_armable, 15, "is_armable")
            # HOME_POSITION comes after the GPS fix (PX4: streamed at 0.5 Hz)
            wait_for(lambda: math.isfinite(v.telemetry.home().latitude_deg), 15, "home")
            home_pos = v.telemetry.home()
            assert distance_m(home_pos.latitude_deg, home_pos.longitude_deg, *HOME[:2]) < 1
            assert v.telemetry.gps_info().fix_type.value >= 3
            v.action.set_takeoff_altitude(50.0)
            v.action.arm()
            v.action.takeoff()
            wait_for(lambda: v.telemetry.armed(), 5, "armed")
            _wait_takeoff(v, flavour)
            target = offset(HOME[0], HOME[1], 800, -600)
            v.action.goto_location(target[0], target[1], HOME[2] + 80, 0.0)
            v.wait_sim_s(lambda: distance_m(fixes[-1].latitude_deg, fixes[-1].longitude_deg,
                                            *target) < 120, 120, "goto_location")
            v.action.return_to_launch()
            wait_for(lambda: v.telemetry.flight_mode() == FlightMode.RETURN_TO_LAUNCH, 10,
                     "RTL mode")
            v.wait_sim_s(lambda: distance_m(fixes[-1].latitude_deg, fixes[-1].longitude_deg,
                                            *HOME[:2]) < 150, 150, "back over home")
            assert v.telemetry.armed()  # loitering over home, as both autopilots do
        finally:
            v.close()
        assert sim.alive()


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavsdk_reboot_is_refused_armed_then_restarts_the_vehicle_and_mavsdk_reconnects(
        flavour: str) -> None:
    # Action.reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN): refused while armed on both
    # autopilots; disarmed, the simulator cuts its TCP clients as SITL does, and MAVSDK's
    # tcpout connection must find the new boot by itself: an arm through it afterwards.
    home = "{},{},{}".format(*HOME)
    with Sim(speedup=SPEEDUP, args=("--flavour", flavour, "--home", home)) as sim:
        v = SdkVehicle(sim)
        try:
            wait_for(lambda: v.telemetry.health().is_armable, 15, "is_armable")
            v.action.arm()
            with pytest.raises(ActionError):
                v.action.reboot()
            v.action.disarm()
            drain(v.observer)
            first_boot_ms = recv(v.observer, "GLOBAL_POSITION_INT", 10).time_boot_ms
            v.action.reboot()
            sim.wait_log("booted again", 30)
            v.observer.close()
            v.observer = connect(sim.port(serial=1))  # SERIAL1's client was cut too
            # A step back: the new boot's clock is behind where the first one had got.
            assert recv(v.observer, "GLOBAL_POSITION_INT", 10).time_boot_ms < first_boot_ms
            recv(v.observer, "SYS_STATUS", 30,
                 lambda m: m.onboard_control_sensors_health & 0x10000000)  # pre-arm again
            v.action.arm()
            recv(v.observer, "HEARTBEAT", 10,
                 lambda m: m.get_srcComponent() == 1 and m.base_mode & 128)
        finally:
            v.close()
        assert sim.alive()


# --- geofence ---------------------------------------------------------------------------

def _fence() -> GeofenceData:
    """An inclusion square of 2 km round home and an exclusion circle inside it."""
    corners = [offset(HOME[0], HOME[1], n, e) for n, e in
               ((-1000, -1000), (-1000, 1000), (1000, 1000), (1000, -1000))]
    square = Polygon([Point(lat, lon) for lat, lon in corners], FenceType.INCLUSION)
    hole = offset(HOME[0], HOME[1], 600, 600)
    circle = Circle(Point(*hole), 150.0, FenceType.EXCLUSION)
    return GeofenceData([square], [circle])


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavsdk_geofence_uploads_downloads_and_is_enforced(flavour: str) -> None:
    home = "{},{},{}".format(*HOME)
    with Sim(speedup=SPEEDUP, args=("--flavour", flavour, "--home", home)) as sim:
        v = SdkVehicle(sim)
        try:
            fence = Geofence(v.system)
            fence.upload_geofence(_fence())
            back = fence.download_geofence()
            assert len(back.polygons) == 1 and len(back.circles) == 1
            assert back.polygons[0].fence_type == FenceType.INCLUSION
            assert len(back.polygons[0].points) == 4
            assert back.circles[0].fence_type == FenceType.EXCLUSION
            assert back.circles[0].radius == pytest.approx(150.0)
            # ArduPlane enforces it once FENCE_ENABLE is set, and says so in SYS_STATUS; PX4
            # whenever one is uploaded, with GF_ACTION (here 3, Return) as the breach action.
            param = Param(v.system)
            if flavour == "ardupilot":
                param.set_param_int("FENCE_ENABLE", 1)
                status = recv(v.observer, "SYS_STATUS", 5.0,
                              lambda m: m.onboard_control_sensors_enabled & GEOFENCE_BIT)
                assert status.onboard_control_sensors_health & GEOFENCE_BIT  # inside
            else:
                param.set_param_int("GF_ACTION", 3)
            wait_for(lambda: v.telemetry.health().is_armable, 15, "is_armable")
            v.action.set_takeoff_altitude(50.0)
            v.action.arm()
            v.action.takeoff()
            _wait_takeoff(v, flavour)
            # A reposition outside the inclusion square is refused (ArduPlane: DENIED) ...
            outside = offset(HOME[0], HOME[1], 1500, 0)
            with pytest.raises(ActionError):
                v.action.goto_location(outside[0], outside[1], HOME[2] + 80, 0.0)
            # ... as is one inside the exclusion circle; flying through it to a point beyond
            # breaches the fence: the fence action, RTL (ArduPlane's FENCE_ACTION 1) or
            # Return (GF_ACTION 3).
            hole = offset(HOME[0], HOME[1], 600, 600)
            with pytest.raises(ActionError):
                v.action.goto_location(hole[0], hole[1], HOME[2] + 80, 0.0)
            beyond = offset(HOME[0], HOME[1], 900, 900)
            v.action.goto_location(beyond[0], beyond[1], HOME[2] + 80, 0.0)
            rtl = 0x05040000 if flavour == "px4" else 11  # AUTO.RTL / RTL
            unhealthy = False
            last = None
            deadline_ms = None
            while True:  # until the mode switch, on the vehicle's clock
                msg = recv(v.observer, ["HEARTBEAT", "GLOBAL_POSITION_INT", "SYS_STATUS"],
                           MISSION_WALL_S)
                kind = msg.get_type()
                if kind == "GLOBAL_POSITION_INT":
                    last = msg
                    deadline_ms = deadline_ms or msg.time_boot_ms + 200_000
                    assert msg.time_boot_ms < deadline_ms, "no fence action in 200 sim s"
                elif kind == "SYS_STATUS":
                    unhealthy |= not msg.onboard_control_sensors_health & GEOFENCE_BIT
                elif msg.get_srcComponent() == 1 and msg.custom_mode == rtl:
                    break
            # switched where the path enters the circle (radius 150 m)
            assert distance_m(last.lat * 1e-7, last.lon * 1e-7, *hole) < 200
            switched_ms = last.time_boot_ms
            while last.time_boot_ms - switched_ms < 20_000:  # turning back out of the circle
                msg = recv(v.observer, ["GLOBAL_POSITION_INT", "SYS_STATUS"], MISSION_WALL_S)
                if msg.get_type() == "SYS_STATUS":
                    unhealthy |= not msg.onboard_control_sensors_health & GEOFENCE_BIT
                else:
                    last = msg
            if flavour == "ardupilot":
                assert unhealthy  # SYS_STATUS said so while breached
                status = recv(v.observer, "FENCE_STATUS", 10.0)
                assert status.breach_count >= 1
            fence.clear_geofence()
            assert fence.download_geofence().polygons == []
        finally:
            v.close()
        assert sim.alive()
