"""The pure companion: flight flow, command retry, hello intake with the radio model."""

import dataclasses

import numpy as np

from cap_companion import hello as wire
from cap_companion.companion import Companion, MissionParams, Telemetry, VehicleStatus
from cap_companion.core import draws
from cap_companion.core.mobility import CapModel
from cap_companion.core.params import SwarmParams
from cap_companion.radio import RadioModel
from sim_vehicle.testing import free_udp_port

MISSION = MissionParams(start_s=100.0, duration_s=50.0, command_retry_s=10.0)


def make(mission=MISSION, radio=None):
    return Companion(SwarmParams(), CapModel(2.0), 20.0, 4, 1, draws.run_key(3), mission, radio)


def tel(t, pos=(3000.0, 400.0), alt=0.0, vel=(0.0, 20.0)):
    return Telemetry(t_s=t, pos_enu_m=pos, alt_m=alt, vel_enu_m_s=vel)


def kinds(out):
    return [(c.kind, c.mode) for c in out.commands]


def test_flight_flow_from_the_ground_to_rtl():
    c = make()
    assert kinds(c.step(tel(1), VehicleStatus())) == [] and c.phase == "WAIT_VEHICLE"
    out = c.step(tel(2), VehicleStatus(connected=True, mode="MANUAL"))
    assert c.phase == "PREFLIGHT" and kinds(out) == []
    out = c.step(tel(3), VehicleStatus(connected=True, mode="MANUAL", prearm_ok=True))
    assert c.phase == "TAKEOFF" and kinds(out) == [("set_mode", "TAKEOFF")]
    # Not yet in TAKEOFF: not asked again before the retry interval, then again.
    st = VehicleStatus(connected=True, mode="MANUAL", prearm_ok=True)
    assert kinds(c.step(tel(5), st)) == []
    assert kinds(c.step(tel(13.5), st)) == [("set_mode", "TAKEOFF")]
    st = VehicleStatus(connected=True, mode="TAKEOFF", prearm_ok=True)
    assert kinds(c.step(tel(14), st)) == [("arm", "")]
    st = dataclasses.replace(st, armed=True)
    assert kinds(c.step(tel(20, alt=10), st)) == []
    out = c.step(tel(30, alt=40, vel=(0.0, 15.0)), st)
    assert c.phase == "HOLD"
    assert kinds(out) == [("set_mode", "GUIDED"), ("goto", ""), ("speed", "")]
    assert out.commands[2].speed_m_s == 20.0
    assert out.commands[1].alt_m == 105.0  # cruise 100 m + 5 m for UAV 1
    st = dataclasses.replace(st, mode="GUIDED")
    out = c.step(tel(100.0, alt=105), st)
    assert c.phase == "SEARCH" and c.agents is not None
    assert any(cmd.kind == "goto" and cmd.reason == "cap decision" for cmd in out.commands)
    out = c.step(tel(150.0, alt=105), st)
    assert c.phase == "RTL" and kinds(out) == [("set_mode", "RTL")]
    c.step(tel(160.0, alt=0), dataclasses.replace(st, mode="RTL", armed=False))
    assert c.phase == "DONE"


def test_px4_arms_before_taking_off():
    c = make(dataclasses.replace(MISSION, arm_before_takeoff=True))
    out = c.step(tel(1), VehicleStatus(connected=True, mode="MANUAL", prearm_ok=True))
    assert c.phase == "TAKEOFF" and kinds(out) == [("arm", "")]
    out = c.step(tel(3), VehicleStatus(connected=True, mode="MANUAL", prearm_ok=True,
                                       armed=True))
    assert kinds(out) == [("set_mode", "TAKEOFF")]


def test_a_companion_starting_next_to_a_flying_vehicle_rejoins():
    c = make()
    st = VehicleStatus(connected=True, mode="GUIDED", armed=True, prearm_ok=True)
    c.step(tel(120.0, alt=100), st)
    assert c.phase == "SEARCH"


def test_not_a_fixed_wing_autopilot_is_refused_and_never_armed():
    c = make()
    st = VehicleStatus(connected=True, prearm_ok=True, fixed_wing_autopilot=False)
    for t in range(1, 40):
        out = c.step(tel(float(t)), st)
        assert all(cmd.kind == "none" for cmd in out.commands)
    assert c.phase == "WAIT_VEHICLE"


def _hello(uav, pos, seq=0, t=101.0):
    return wire.Hello(uav_id=uav, seq=seq, t_s=t, pos_enu_m=pos, alt_m=0.0, heading_deg=0.0,
                      speed_m_s=20.0, next_wp_enu_m=pos, patch_center=(30, 4),
                      patch=np.full((5, 5), 0.5, np.float32))


def test_hellos_go_through_the_radio_model_with_its_delay():
    radio = RadioModel(tx_m=1000.0, loss_probability=0.5, delay_s=3.0)
    c = make(radio=radio)
    c.step(tel(120.0, alt=100), VehicleStatus(connected=True, mode="GUIDED", armed=True))
    assert c.phase == "SEARCH"
    own = (3000.0, 400.0)
    assert c.hear(_hello(0, (3000.0, 1500.0)), own, 0.9, 121.0) == "range"
    assert c.hear(_hello(0, (3000.0, 900.0)), own, 0.1, 121.0) == "loss"
    assert c.hear(_hello(2, (3100.0, 900.0)), own, 0.9, 121.0) == "queued"
    c.step(tel(122.0, alt=100), VehicleStatus(connected=True, mode="GUIDED", armed=True))
    assert c.agents.nbr_stamp[0, 2] == -np.inf  # still in the air
    c.step(tel(124.5, alt=100), VehicleStatus(connected=True, mode="GUIDED", armed=True))
    assert c.agents.nbr_stamp[0, 2] == 101.0
    assert c.counts["hello_dropped_range"] == 1 and c.counts["hello_dropped_loss"] == 1
    # screen() settles the same fates from the sender's position alone (Tx inclusive).
    assert c.screen((3000.0, 1400.5), own) == "range"
    assert c.screen((3000.0, 1400.0), own) is None
    assert c.screen((3000.0, 900.0), None) == "idle"
    assert c.counts["hello_dropped_range"] == 2
    # A hello before the search starts is not heard at all.
    idle = make(radio=radio)
    assert idle.hear(_hello(2, (3100.0, 900.0)), own, 0.9, 50.0) == "idle"


PX4 = dict(connected=True, prearm_ok=True, flavour="px4", arm_before_takeoff=True,
           takeoff_ends_itself=True)


def test_px4_takeoff_is_never_cut_short_by_a_mode_change():
    c = make()
    st = VehicleStatus(mode="GUIDED", **PX4)  # PX4 on the ground reports Hold
    assert kinds(c.step(tel(1), st)) == [("arm", "")] and c.phase == "TAKEOFF"
    st = dataclasses.replace(st, armed=True)
    assert kinds(c.step(tel(2), st)) == [("set_mode", "TAKEOFF")]
    st = dataclasses.replace(st, mode="TAKEOFF")
    # Climbing out past the airborne altitude in PX4's takeoff: nothing is asked (the real
    # PX4 switched to Hold at 20 m lost its runway takeoff), not even after the retry time.
    for t, alt in ((5, 10), (20, 25), (40, 40)):
        out = c.step(tel(t, alt=alt), st)
        assert kinds(out) == [] and c.phase == "TAKEOFF"
    # PX4 ends the takeoff itself, in Hold: only now the companion takes over.
    px4_done = make()
    px4_done.phase = "TAKEOFF"
    out = px4_done.step(tel(45, alt=42), dataclasses.replace(st, mode="GUIDED"))
    assert px4_done.phase == "HOLD" and ("goto", "") in kinds(out)
    # Not even at the takeoff altitude (PX4 ends its takeoff there itself)...
    for t in range(45, 105, 5):
        assert kinds(c.step(tel(t, alt=50), st)) == [] and c.phase == "TAKEOFF"
    # ... unless it stays in its takeoff there for a minute (here: and the search is on).
    out = c.step(tel(106, alt=50), st)
    whys = [r["why"] for topic, r in out.records if topic == "events" and "why" in r]
    assert c.phase == "SEARCH" and whys[0].startswith("takeoff complete (TAKEOFF")


def test_a_vehicle_back_on_the_ground_takes_off_again():
    c = make()
    st = VehicleStatus(connected=True, mode="GUIDED", armed=True, prearm_ok=True)
    c.step(tel(50.0, alt=60), st)
    assert c.phase == "HOLD"
    out = c.step(tel(51.0, alt=2), st)
    assert c.phase == "TAKEOFF" and kinds(out) == []
    assert kinds(c.step(tel(52.0, alt=2), st)) == [("set_mode", "TAKEOFF")]


def _searching() -> tuple[Companion, VehicleStatus]:
    """A companion searching (past the mission start, in GUIDED at 100 m) with positions
    at 120 and 121 s, and the status it flew with."""
    c = make()
    st = VehicleStatus(connected=True, mode="GUIDED", armed=True, prearm_ok=True)
    c.step(tel(120.0, alt=100), st)
    c.step(tel(121.0, alt=100), st)
    return c, st


def test_a_mode_changed_by_someone_else_is_respected_until_handed_back():
    c, st = _searching()
    assert c.phase == "SEARCH"
    rtl = dataclasses.replace(st, mode="RTL")
    assert kinds(c.step(tel(122.0, alt=100), rtl)) == [] and c.phase == "OVERRIDE"
    for t in range(123, 160):
        assert kinds(c.step(tel(float(t), alt=100), rtl)) == []
    c.step(tel(160.0, alt=100), st)
    assert c.phase == "SEARCH"


def test_a_failsafe_the_autopilot_reports_is_respected_in_any_mode_while_it_lasts():
    c, st = _searching()
    assert c.phase == "SEARCH"
    # PX4's failsafe Hold is the companion's GUIDED: only the HEARTBEAT tells.
    held = dataclasses.replace(st, failsafe=True)
    assert kinds(c.step(tel(122.0, alt=100), held)) == [] and c.phase == "OVERRIDE"
    for t in range(123, 160):  # handed back in GUIDED, but the failsafe still holds
        assert kinds(c.step(tel(float(t), alt=100), held)) == []
    assert c.phase == "OVERRIDE"
    c.step(tel(160.0, alt=100), st)  # a takeover cleared it (PX4), or it was rebooted
    assert c.phase == "SEARCH"


def test_a_restarted_companion_leaves_a_vehicle_in_rtl_alone():
    c = make()
    st = VehicleStatus(connected=True, mode="RTL", armed=True, prearm_ok=True)
    for t in range(120, 140):
        assert kinds(c.step(tel(float(t), alt=100), st)) == []
    assert c.phase == "OVERRIDE"
    loiter_ok = make(dataclasses.replace(MISSION, resume_from=("GUIDED", "RTL")))
    loiter_ok.step(tel(120.0, alt=100), st)
    assert loiter_ok.phase in ("HOLD", "SEARCH")


def test_without_auto_takeoff_the_companion_never_arms_and_waits_for_the_operator():
    c = make(dataclasses.replace(MISSION, auto_takeoff=False))
    st = VehicleStatus(connected=True, mode="MANUAL", prearm_ok=True)
    for t in range(1, 30):
        assert kinds(c.step(tel(float(t)), st)) == []
    assert c.phase == "PREFLIGHT"
    flying = dataclasses.replace(st, mode="FBWA", armed=True)
    c.step(tel(31.0, alt=80), flying)
    assert c.phase == "OVERRIDE"
    c.step(tel(32.0, alt=80), dataclasses.replace(flying, mode="GUIDED"))
    assert c.phase == "HOLD"


def test_a_speed_the_airframe_cannot_fly_is_asked_for_three_times_then_reported():
    c = make(dataclasses.replace(MISSION, start_s=1000.0))
    st = VehicleStatus(connected=True, mode="GUIDED", armed=True, prearm_ok=True)
    asks, events = 0, []
    for t in range(120, 200):
        out = c.step(tel(float(t), alt=100, vel=(0.0, 15.0)), st)
        asks += sum(cmd.kind == "speed" for cmd in out.commands)
        events += [r["event"] for topic, r in out.records if topic == "events"]
    assert asks == 3 and events.count("speed not reached") == 1


def test_coasting_sends_hellos_with_the_last_known_time_and_decides_nothing():
    lone = Companion(SwarmParams(), CapModel(2.0), 20.0, 1, 0, draws.run_key(3), MISSION)
    st = VehicleStatus(connected=True, mode="GUIDED", armed=True, prearm_ok=True)
    lone.step(tel(120.0, alt=100), st)
    lone.step(tel(121.0, alt=100), st)
    swarm, _ = _searching()
    for c, expected in ((lone, range(9, 12)), (swarm, [1])):
        sent = []
        for t in np.arange(121.5, 141.0, 0.5):  # 20 s of estimated time without a position
            out = c.coast(float(t))
            assert out.commands == [] and out.records == []
            sent += out.hellos
        assert len(sent) in expected
        assert {h.t_s for h in sent} == {121.0}
        assert len({h.seq for h in sent}) == len(sent)
    # The swarm's companion had heard nobody: a simulator's hold at the search start, before
    # the first hellos, stops everyone's clock. Once others are heard, it coasts on as their
    # time moves (the next test).


def test_coasting_goes_no_further_than_the_swarms_hellos_show_its_time_move():
    """A simulator that holds its clock (pacing) stops every vehicle: the estimate runs on,
    the swarm's hellos do not. One coasting hello, then none until the swarm's time moves;
    a link cut alone leaves the others' hellos coming, and the coasting goes on."""
    c, _ = _searching()
    own = (3000.0, 400.0)
    assert c.hear(_hello(2, (3100.0, 500.0), t=120.8), own, 1.0, 121.0) == "queued"
    held = [h for t in np.arange(121.5, 141.0, 0.5) for h in c.coast(float(t)).hellos]
    assert len(held) == 1 and held[0].t_s == 121.0
    # The others' clock moves on (only this link was cut): hellos again, one per period.
    resumed = []
    for k, t in enumerate(np.arange(141.0, 161.0, 0.5)):
        c.hear(_hello(2, (3100.0, 500.0), seq=k + 1, t=float(t) - 0.2), own, 1.0, float(t))
        resumed += c.coast(float(t)).hellos
    assert 9 <= len(resumed) <= 11 and {h.t_s for h in resumed} == {121.0}


def test_the_runtime_flies_any_vehicle_behind_the_vehicle_interface(tmp_path):
    """CompanionRuntime against a fake vehicle (tests/fake_vehicle.py) instead of MAVLink:
    the whole flight flow, decisions, a heartbeat per vehicle second, every command logged
    with its outcome, and a finished MCAP file."""
    import json

    from mcap.reader import make_reader

    from cap_companion.live_config import load_live_config
    from cap_companion.runtime import CompanionRuntime
    from tests.fake_vehicle import FakeVehicle, fly_runtime_to_end

    cfg = load_live_config({
        "n_uavs": 1, "mission": {"start_s": 40, "duration_s": 200},
        "hello_transport": {"mode": "multicast", "port": free_udp_port()}})
    fakes: list[FakeVehicle] = []

    def fake(on_frame, on_outcome, on_event):
        fakes.append(FakeVehicle(on_frame, on_outcome, on_event, speedup=100.0))
        return fakes[-1]

    assert fly_runtime_to_end(
        lambda: CompanionRuntime(cfg, 0, "fake", tmp_path, "run", vehicle=fake)) == 0
    vehicle = fakes[0]
    span = vehicle.t_s - 1.0
    assert 0.9 * span <= len(vehicle.heartbeats) <= span + 2
    kinds_sent = [c.kind for c in vehicle.commands]
    assert kinds_sent[:2] == ["set_mode", "arm"] and kinds_sent.count("goto") >= 10
    with open(tmp_path / "run" / "uav0.mcap", "rb") as f:
        reader = make_reader(f)
        topics = [ch.topic for _, ch, _ in reader.iter_messages()]
        outcomes = [json.loads(m.data) for _, ch, m in reader.iter_messages(
            topics=["/uav0/command_outcome"])]
    assert topics.count("/uav0/decision") >= 10
    assert len(outcomes) == len(vehicle.commands) and all(o["result"] == 0 for o in outcomes)


def test_an_operator_who_disarms_on_the_runway_is_never_re_armed():
    c = make()
    st = VehicleStatus(connected=True, mode="MANUAL", prearm_ok=True)
    c.step(tel(1), st)
    st = dataclasses.replace(st, mode="TAKEOFF")
    assert kinds(c.step(tel(2), st)) == [("arm", "")]
    c.step(tel(3), dataclasses.replace(st, armed=True))
    out = c.step(tel(4), st)  # disarmed again by its operator
    assert c.phase == "OVERRIDE" and kinds(out) == []
    for t in range(5, 60):
        assert kinds(c.step(tel(float(t)), st)) == []
    assert c.phase == "DONE"


def test_a_mode_changed_after_the_mission_ends_is_not_undone():
    c = make()
    st = VehicleStatus(connected=True, mode="GUIDED", armed=True, prearm_ok=True)
    c.step(tel(120.0, alt=100), st)
    assert kinds(c.step(tel(150.0, alt=100), st)) == [("set_mode", "RTL")]
    c.step(tel(151.0, alt=100), dataclasses.replace(st, mode="RTL"))
    loiter = dataclasses.replace(st, mode="LOITER")
    assert kinds(c.step(tel(152.0, alt=100), loiter)) == [] and c.phase == "OVERRIDE"
    for t in range(153, 200):
        assert kinds(c.step(tel(float(t), alt=100), loiter)) == []


def _never_asks(c: Companion, st: VehicleStatus, t0: float, alt: float = 100.0) -> None:
    """Over the next 60 s (six retry intervals) the companion sends nothing at all."""
    for t in range(int(t0), int(t0) + 60):
        assert kinds(c.step(tel(float(t), alt=alt), st)) == [], (t, c.phase)


def test_a_mode_switched_before_the_takeoff_took_is_never_overruled():
    # The companion asked for TAKEOFF; before the vehicle shows it, its operator switches
    # the mode (MANUAL -> FBWA): neither TAKEOFF nor arming is asked again.
    c = make()
    ground = VehicleStatus(connected=True, mode="MANUAL", prearm_ok=True)
    assert kinds(c.step(tel(1), ground)) == [("set_mode", "TAKEOFF")]
    fbwa = dataclasses.replace(ground, mode="FBWA")
    assert kinds(c.step(tel(2), fbwa)) == [] and c.phase == "OVERRIDE"
    _never_asks(c, fbwa, 3, alt=0.0)
    assert c.phase == "DONE"  # disarmed in OVERRIDE


def test_a_mode_switched_in_the_climb_out_is_never_overruled():
    # ArduPlane climbing in TAKEOFF passes the airborne altitude in FBWA, its pilot's
    # switch: the companion neither enters HOLD nor asks for GUIDED.
    c = make()
    st = VehicleStatus(connected=True, mode="TAKEOFF", prearm_ok=True, armed=True)
    c.step(tel(1, alt=0), dataclasses.replace(st, armed=False))
    c.step(tel(2, alt=5), st)
    fbwa = dataclasses.replace(st, mode="FBWA")
    assert kinds(c.step(tel(3, alt=30), fbwa)) == [] and c.phase == "OVERRIDE"
    _never_asks(c, fbwa, 4)
    c.step(tel(70, alt=100), dataclasses.replace(st, mode="GUIDED"))
    assert c.phase == "HOLD"  # handed back in GUIDED


def test_px4_switched_to_return_in_its_climb_out_is_never_taken_back():
    # Above the airborne altitude PX4 still climbs in its takeoff (the companion waits for
    # it to end in Hold); its pilot switches to Return: the companion asks for no Hold.
    c = make()
    st = VehicleStatus(mode="TAKEOFF", armed=True, **PX4)
    c.phase = "TAKEOFF"
    c.step(tel(10, alt=10), st)
    rtl = dataclasses.replace(st, mode="RTL")
    assert kinds(c.step(tel(11, alt=30), rtl)) == [] and c.phase == "OVERRIDE"
    _never_asks(c, rtl, 12)


def test_a_mode_switched_before_guided_took_after_the_climb_is_never_overruled():
    # Airborne in TAKEOFF: the companion asks for GUIDED; before GUIDED shows, the operator
    # switches to LOITER. Before this, GUIDED was asked again every retry interval.
    c = make()
    st = VehicleStatus(connected=True, mode="TAKEOFF", prearm_ok=True, armed=True)
    c.step(tel(1, alt=5), st)
    out = c.step(tel(2, alt=40), st)
    assert c.phase == "HOLD" and ("set_mode", "GUIDED") in kinds(out)
    assert ("set_mode", "GUIDED") not in kinds(c.step(tel(3, alt=45), st))  # still TAKEOFF
    loiter = dataclasses.replace(st, mode="LOITER")
    assert kinds(c.step(tel(4, alt=50), loiter)) == [] and c.phase == "OVERRIDE"
    _never_asks(c, loiter, 5)


def test_a_mode_switched_before_rtl_took_at_the_mission_end_is_never_overruled():
    c, st = _searching()
    assert kinds(c.step(tel(150.0, alt=100), st)) == [("set_mode", "RTL")]
    loiter = dataclasses.replace(st, mode="LOITER")  # before the RTL showed
    assert kinds(c.step(tel(151.0, alt=100), loiter)) == [] and c.phase == "OVERRIDE"
    _never_asks(c, loiter, 152)


def _accepted(st: VehicleStatus, kind: str, beats: int, mode: str = "") -> VehicleStatus:
    """`st` after the autopilot accepted one more of the companion's `kind` commands and
    sent `beats` HEARTBEATs since (what the link's view counts)."""
    if kind == "arm":
        return dataclasses.replace(st, arms_accepted=st.arms_accepted + 1,
                                   beats_since_arm=beats)
    return dataclasses.replace(st, modes_accepted=st.modes_accepted + 1, mode_accepted=mode,
                               beats_since_mode=beats)


def test_a_disarm_before_any_heartbeat_showed_the_arming_is_never_re_armed():
    # The autopilot accepted the arm command and its operator disarmed at once: no
    # HEARTBEAT ever showed the vehicle armed (PX4 beats at 1 Hz). Two beats after the ACK
    # it is disarmed: someone disarmed it. Before, the companion armed it again 10 s later.
    c = make()
    ground = VehicleStatus(mode="GUIDED", **PX4)  # PX4 on the ground reports Hold
    assert kinds(c.step(tel(1), ground)) == [("arm", "")]
    one_beat = _accepted(ground, "arm", 1)
    assert kinds(c.step(tel(2), one_beat)) == [] and c.phase == "TAKEOFF"  # may be stale
    two_beats = dataclasses.replace(one_beat, beats_since_arm=2)
    assert kinds(c.step(tel(3), two_beats)) == [] and c.phase == "OVERRIDE"
    _never_asks(c, two_beats, 4, alt=0.0)
    # An arm command that was never accepted is asked again, as before.
    c = make()
    c.step(tel(1), ground)
    silent = dataclasses.replace(ground, beats_since_arm=5)
    assert kinds(c.step(tel(11), silent)) == [("arm", "")] and c.phase == "TAKEOFF"


def test_a_mode_switched_back_before_any_heartbeat_showed_it_is_never_overruled():
    # The autopilot accepted TAKEOFF, and its operator switched back to MANUAL before a
    # HEARTBEAT showed TAKEOFF: two beats after the ACK it is MANUAL, someone else's mode.
    c = make()
    ground = VehicleStatus(connected=True, mode="MANUAL", prearm_ok=True)
    assert kinds(c.step(tel(1), ground)) == [("set_mode", "TAKEOFF")]
    back = _accepted(ground, "set_mode", 2, "TAKEOFF")
    assert kinds(c.step(tel(2), back)) == [] and c.phase == "OVERRIDE"
    _never_asks(c, back, 3, alt=0.0)
    # The same after the climb: GUIDED accepted, back in TAKEOFF two beats later. (At the
    # mission end the mode RTL began in is GUIDED, which hands the vehicle back anyway.)
    c = make()
    st = VehicleStatus(connected=True, mode="TAKEOFF", prearm_ok=True, armed=True)
    c.step(tel(1, alt=5), st)
    assert ("set_mode", "GUIDED") in kinds(c.step(tel(2, alt=40), st)) and c.phase == "HOLD"
    assert kinds(c.step(tel(3, alt=45), _accepted(st, "set_mode", 1, "GUIDED"))) == []
    back = _accepted(st, "set_mode", 2, "GUIDED")
    assert kinds(c.step(tel(4, alt=50), back)) == [] and c.phase == "OVERRIDE"
    _never_asks(c, back, 5)


def test_a_command_accepted_in_an_earlier_phase_does_not_count_in_this_one():
    # GUIDED accepted in HOLD; later the companion asks for RTL, which has not taken yet:
    # the vehicle still in GUIDED is waited for and asked again, not taken for a takeover.
    c, st = _searching()
    st = _accepted(st, "set_mode", 40, "GUIDED")
    c.step(tel(149.0, alt=100), st)
    assert kinds(c.step(tel(150.0, alt=100), st)) == [("set_mode", "RTL")]
    assert kinds(c.step(tel(160.0, alt=100), st)) == [("set_mode", "RTL")]
    assert c.phase == "RTL"


def test_an_autopilot_rebooted_on_the_ground_starts_the_flight_over():
    # Asked for TAKEOFF late in a long boot; the autopilot reboots (its clock from 300 s to
    # 2 s) and boots again. The companion starts over and asks at once once it is ready:
    # before, it took the new boot's INITIALISING for someone else's mode and gave up.
    c = make()
    ground = VehicleStatus(connected=True, mode="MANUAL", prearm_ok=True)
    c.step(tel(299), dataclasses.replace(ground, prearm_ok=False))
    assert kinds(c.step(tel(300), ground)) == [("set_mode", "TAKEOFF")]
    booting = VehicleStatus(connected=True, mode="INITIALISING")
    out = c.step(tel(2), booting)
    assert c.phase == "PREFLIGHT" and kinds(out) == []
    assert ("events", {"t_s": 2.0, "event": "autopilot rebooted", "from_t_s": 300.0}) in \
        out.records
    assert kinds(c.step(tel(25), ground)) == [("set_mode", "TAKEOFF")] and c.phase == "TAKEOFF"
    # A finished flight stays finished.
    c = make()
    c.phase = "DONE"
    c.step(tel(500), ground)
    c.step(tel(3), ground)
    assert c.phase == "DONE"


def test_an_autopilot_rebooted_in_flight_is_left_to_its_operator():
    # Armed and flying, its clock back at 4 s: the mission clock restarted with it. In a
    # mode that does not hand the vehicle back, the companion stands aside; in GUIDED (an
    # autopilot that came back in it) it holds again on the new clock, with a new map.
    c, st = _searching()
    loiter = dataclasses.replace(st, mode="LOITER")
    out = c.step(tel(4.0, alt=100), loiter)
    assert c.phase == "OVERRIDE" and kinds(out) == [] and c.agents is None
    _never_asks(c, loiter, 5)
    c, st = _searching()
    c.step(tel(4.0, alt=100), st)
    assert c.phase == "HOLD" and c.agents is None
    # Back disarmed after it had flown: never armed again, whatever auto_takeoff says.
    c, st = _searching()
    ground = VehicleStatus(connected=True, mode="MANUAL", prearm_ok=True)
    assert kinds(c.step(tel(4.0), ground)) == [] and c.phase == "DONE"
    _never_asks(c, ground, 5, alt=0.0)
    # The same in the climb-out, still in TAKEOFF.
    c = make()
    st = VehicleStatus(connected=True, mode="TAKEOFF", prearm_ok=True, armed=True)
    c.step(tel(299, alt=0), dataclasses.replace(st, armed=False))
    c.step(tel(300, alt=10), st)
    assert kinds(c.step(tel(2), ground)) == [] and c.phase == "DONE"


def test_hellos_after_a_reboot_go_on_with_their_seq():
    # Receivers refuse a hello of the same session whose seq does not grow (a replay): a
    # companion back in its search after a reboot continues its seq.
    c, st = _searching()
    for t in range(122, 130):
        c.step(tel(float(t), alt=100), st)
    sent = int(c.agents.hello_seq[0])
    assert sent > 0
    c.step(tel(4.0, alt=100), st)  # rebooted; back in GUIDED: HOLD on the new clock
    for t in range(5, 110):
        c.step(tel(float(t), alt=100), st)
    assert c.phase == "SEARCH" and int(c.agents.hello_seq[0]) > sent
