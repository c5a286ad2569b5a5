"""sim.mcap written by a real simulator process, and the lag report of an overloaded one."""

from __future__ import annotations

import json
import time
from pathlib import Path

import yaml
from mcap.reader import make_reader
from pymavlink import mavutil

from sim_vehicle.testing import Sim, command, connect, recv, set_mode, wait_armable
from swarm_shared import timebase

mav = mavutil.mavlink


def test_sim_mcap_has_truth_fixes_events_commands_and_reports_lag(tmp_path: Path) -> None:
    # 1000x cannot be kept up on any host: the clock slows down and says so.
    args = ("--home", "-35.3632621,149.1652374,584", "--log", str(tmp_path))
    with Sim(count=2, speedup=1000, args=args) as sim:
        conn = connect(sim.port(1))
        wait_armable(conn)
        assert set_mode(conn, 13) == 0
        assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        text = recv(conn, "STATUSTEXT", 15, lambda m: m.text.startswith("SIM: lagging")).text
        assert "of 1000x" in text
        sim.wait_log("sim clock lagging")
    assert sim.proc.returncode == 0
    sysids = [sim.sysid(0), sim.sysid(1)]
    with open(tmp_path / "sim.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()  # the file was finished on SIGTERM
        assert summary is not None
        topics = {c.topic: c for c in summary.channels.values()}
        gps = topics[f"/sim/vehicle{sysids[1]}/gps"]
        assert summary.schemas[gps.schema_id].name == "foxglove.LocationFix"
        assert summary.schemas[gps.schema_id].encoding == "jsonschema"
        for sid in sysids:
            for leaf in ("truth", "gps", "events", "commands"):
                assert f"/sim/vehicle{sid}/{leaf}" in topics
        assert "/sim/clock" in topics and "/sim/log" in topics
        (config,) = list(reader.iter_attachments())
        assert config.name == "config.yaml"
        assert yaml.safe_load(config.data)["sim_vehicle"]["count"] == 2
        (run,) = list(reader.iter_metadata())
        assert run.name == "run" and run.metadata["sysids"] == ",".join(map(str, sysids))
        by_topic: dict[str, list] = {}
        for _schema, channel, message in reader.iter_messages():
            by_topic.setdefault(channel.topic, []).append(
                (message.log_time, json.loads(message.data)))
    truth = by_topic[f"/sim/vehicle{sysids[1]}/truth"]
    last_ns, last = truth[-1]
    # log_time is UTC: the anchor in the metadata (the simulator's start here) + simulated
    # time, to the ms of t_s.
    anchor = int(run.metadata[timebase.ANCHOR_KEY])
    assert abs(anchor - time.time_ns()) < 120e9
    assert abs(last_ns - anchor - last["t_s"] * 1e9) < 1e6
    assert min(t for rows in by_topic.values() for t, _ in rows) >= anchor
    assert last["t_s"] > 60 and last["alt_m"] > 20 and last["mode"] == "TAKEOFF"
    assert by_topic[f"/sim/vehicle{sysids[0]}/truth"][-1][1]["alt_m"] == 0
    events = [e for _t, e in by_topic[f"/sim/vehicle{sysids[1]}/events"]]
    assert {"mode", "armed", "takeoff"} <= {e["kind"] for e in events}
    cmds = [c["data"] for _t, c in by_topic[f"/sim/vehicle{sysids[1]}/commands"]]
    arm = [c for c in cmds if c.get("name") == "COMPONENT_ARM_DISARM"]
    assert arm and arm[0]["result_name"] == "ACCEPTED"
    clock = [c for _t, c in by_topic["/sim/clock"]]
    assert clock[-1]["lag_s"] > 1 and clock[-1]["achieved_speedup"] < 1000
    assert any("lagging" in entry["message"] for _t, entry in by_topic["/sim/log"])
