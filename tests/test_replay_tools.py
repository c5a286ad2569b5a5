"""cap-replay's tools on one live run of real parts (a real `cap-swarm run`: sim-vehicle, three
cap-companion processes, MAVLink over TCP, hellos over UDP multicast), read back with the
mcap package and pymavlink's own tools."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cap_companion import replay
from sim_vehicle.testing import free_tcp_port
from swarm_shared import timebase
from tests.test_live_swarm import _config, _exe

BIN = Path(sys.executable).parent
N_UAVS = 3
# One live run (a few minutes on a busy 2-core machine), shared by every test here: under
# pytest-xdist (--dist loadgroup) they all go to one worker, which flies it once.
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("replay_live_run")]


# /uav1/pheromone: a client picks UAV 1's own map by subscribing to its topic (every UAV's is
# advertised; only subscribed ones are sent).
LIVE_TOPICS = {"/uav0/gps", "/uav2/gps", "/swarm/metrics", "/swarm/links", "/swarm/coverage",
               "/uav1/pheromone"}
LIVE_VIEW: dict = {}  # what a WebSocket client saw of the live run's --foxglove view


@pytest.fixture(scope="module")
def live_run(tmp_path_factory) -> Path:
    import asyncio
    import threading
    import time

    tmp = tmp_path_factory.mktemp("replay")
    cfg_path = _config(tmp, n_uavs=N_UAVS, mission={"start_s": 30, "duration_s": 150})
    out = tmp / "run"
    port = free_tcp_port()
    proc = subprocess.Popen([*_exe("cap-swarm"), "run", str(cfg_path), "--out", str(out),
                             "--quiet", "--foxglove", f"127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def watch() -> None:  # a real client on the live view while the swarm flies
        for _ in range(600):
            try:
                LIVE_VIEW["advertised"], LIVE_VIEW["errors"] = set(), []
                LIVE_VIEW["schemas"], LIVE_VIEW["got"] = asyncio.run(_foxglove_messages(
                    f"ws://127.0.0.1:{port}", LIVE_TOPICS, 3, 300, LIVE_VIEW["advertised"],
                    LIVE_VIEW["errors"]))
                return
            except OSError as exc:
                LIVE_VIEW["error"] = repr(exc)
                time.sleep(0.5)  # not listening yet
            except Exception as exc:  # shown by the test that reads LIVE_VIEW
                LIVE_VIEW["error"] = repr(exc)
                return

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    stdout, stderr = proc.communicate(timeout=600)
    watcher.join(10)
    assert proc.returncode == 0, stdout + stderr
    return out


def _read(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        msgs = [(ch.topic, m.log_time, m.data) for _, ch, m in
                reader.iter_messages(log_time_order=False)]
    return meta, msgs


def _frames(msgs, topic):
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    for t, log_time, data in msgs:
        if t == topic:
            for msg in parser.parse_buffer(data) or []:
                yield log_time, msg


def test_every_file_of_a_run_shares_one_utc_time_base_and_logs_every_position(live_run):
    anchors = set()
    for path in sorted(live_run.glob("*.mcap")):
        meta, msgs = _read(path)
        anchor = int(meta["run"][timebase.ANCHOR_KEY])
        anchors.add(anchor)
        # Nothing at 0, nothing before its process knew the vehicle clock: the simulator's
        # starts at 0, a companion's at its first position report.
        first = min(t for _, t, _ in msgs)
        assert first >= anchor > 1e18, path
        if path.name.startswith("uav"):
            assert first == min(t for topic, t, _ in msgs if topic.endswith("/gps")), path
    assert len(anchors) == 1  # the simulator and every companion: one anchor
    for k in range(N_UAVS):
        _meta, msgs = _read(live_run / f"uav{k}.mcap")
        # Before its GPS fix an ArduPlane reports 0 N 0 E, which is no position.
        received = [(t, m) for t, m in _frames(msgs, f"/uav{k}/mavlink")
                    if m.get_type() == "GLOBAL_POSITION_INT" and (m.lat, m.lon) != (0, 0)]
        gps = [(t, json.loads(d)) for topic, t, d in msgs if topic == f"/uav{k}/gps"]
        states = [d for topic, _, d in msgs if topic == f"/uav{k}/state"]
        # Every GLOBAL_POSITION_INT with a fix is on /uavK/gps (the companion steps on fewer), each
        # stamped with its own time_boot_ms on the run's time base.
        assert len(gps) == len(received) > 300 and len(gps) >= len(states)
        assert [t for t, _ in gps] == [
            timebase.log_time_ns(anchor, m.time_boot_ms / 1000) for _, m in received]
        # A frame is stamped with the vehicle time of the latest position report before it.
        frames = [t for t, _ in _frames(msgs, f"/uav{k}/mavlink")]
        assert min(frames) >= gps[0][0]


def test_tlog_is_read_by_pymavlink_tools_with_real_dates_and_a_flight_time(live_run):
    out = live_run / "uav1.tlog"
    assert replay.main(["tlog", str(live_run), "--uav", "1", "-o", str(out)]) == 0
    py = sys.executable
    dump = subprocess.run([py, str(BIN / "mavlogdump.py"), "--types", "GLOBAL_POSITION_INT",
                           str(out)], capture_output=True, text=True, timeout=120)
    assert dump.returncode == 0, dump.stderr
    # Every position report of the log is in the tlog (those before the GPS fix, at 0 N 0 E,
    # are in the tlog as on the wire, and not on /uav1/gps).
    lines = [ln for ln in dump.stdout.splitlines()
             if "GLOBAL_POSITION_INT" in ln and "lat : 0, lon : 0," not in ln]
    _meta, msgs = _read(live_run / "uav1.mcap")
    gps = [t for topic, t, _ in msgs if topic == "/uav1/gps"]
    assert len(lines) == len(gps)
    anchor = int(_read(live_run / "sim.mcap")[0]["run"][timebase.ANCHOR_KEY])
    import datetime as dt

    year = dt.datetime.fromtimestamp(anchor / 1e9).year
    assert lines[0].startswith(f"{year}-") and not lines[0].startswith("1970")
    flight = subprocess.run([py, str(BIN / "mavflighttime.py"), str(out)],
                            capture_output=True, text=True, timeout=120)
    assert flight.returncode == 0, flight.stderr
    line = next(ln for ln in flight.stdout.splitlines() if ln.startswith("Total time in air"))
    minutes, seconds = line.rsplit(" ", 1)[1].split(":")
    in_air_s = 60 * int(minutes) + int(seconds)
    # The mission is 150 s of vehicle time after a takeoff, all of it in the air.
    assert in_air_s >= 150, flight.stdout


def test_merge_writes_one_foxglove_file_with_every_uav_the_truth_and_swarm_topics(live_run):
    out = live_run / "run.mcap"
    assert replay.main(["merge", str(live_run), "-o", str(out)]) == 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schema_of = {ch.topic: summary.schemas[ch.schema_id].name if ch.schema_id else None
                     for ch in summary.channels.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        by_topic: dict[str, list] = {}
        for _, ch, m in reader.iter_messages():
            by_topic.setdefault(ch.topic, []).append((m.log_time, m.data))
    anchor = int(meta["run"][timebase.ANCHOR_KEY])
    for k in range(N_UAVS):
        assert schema_of[f"/uav{k}/gps"] == "foxglove.LocationFix"
        assert schema_of[f"/uav{k}/pheromone"] == "foxglove.Grid"
        # The same messages as in the UAV's own file, on the same (UTC) times.
        _meta, own = _read(live_run / f"uav{k}.mcap")
        assert sorted(t for topic, t, _ in own if topic == f"/uav{k}/gps") == [
            t for t, _ in by_topic[f"/uav{k}/gps"]]
    truth = [t for t in schema_of if t.startswith("/sim/vehicle") and t.endswith("/truth")]
    assert len(truth) == N_UAVS and all(by_topic[t] for t in truth)
    assert schema_of["/swarm/links"] == schema_of["/swarm/uavs"] == "foxglove.GeoJSON"
    assert schema_of["/swarm/coverage"] == "foxglove.Grid"
    assert min(t for rows in by_topic.values() for t, _ in rows) >= anchor
    rows = [json.loads(d) for _, d in by_topic["/swarm/metrics"]]
    cov = [r["coverage"] for r in rows]
    assert cov == sorted(cov) and cov[-1] > 0
    res = json.loads((live_run / "metrics.json").read_text())
    assert abs(cov[-1] - res["coverage"]) < 0.01  # the union grid is replay's coverage
    # Links: a LineString per pair within Tx, as many as the metrics count; every UAV shown.
    for (_, links), (_, uavs), r in zip(by_topic["/swarm/links"], by_topic["/swarm/uavs"],
                                        rows, strict=True):
        lines = json.loads(json.loads(links)["geojson"])["features"]
        assert len(lines) == r["links"]
        assert all(f["geometry"]["type"] == "LineString" for f in lines)
        points = json.loads(json.loads(uavs)["geojson"])["features"]
        assert len(points) == r["flying"]
    assert max(r["links"] for r in rows) >= 1 and max(r["flying"] for r in rows) == N_UAVS
    import base64

    import numpy as np

    grid = json.loads(by_topic["/swarm/coverage"][-1][1])
    counts = np.frombuffer(base64.b64decode(grid["data"]), "<f4")
    assert grid["column_count"] == 60 and counts.size == 3600
    assert abs((counts > 0).mean() - cov[-1]) < 1e-9
    # The shipped layout only names topics the merged file has (every panel's).
    named = set().union(*_layout_topics(N_UAVS).values())
    assert named and named <= set(schema_of), named - set(schema_of)


def test_whatif_asks_another_model_at_every_logged_decision(live_run):
    import csv

    res_metrics = json.loads((live_run / "metrics.json").read_text())
    same = live_run / "same"
    assert replay.main(["whatif", str(live_run), "--model", "cap", "--beta", "2",
                        "-o", str(same)]) == 0
    rows = list(csv.DictReader(Path(f"{same}.csv").read_text().splitlines()))
    # The logged model itself agrees everywhere, with no difference at all.
    assert len(rows) == res_metrics["decisions"] > 5
    assert all(r["agree"] == "True" and float(r["max_abs_d_weight"]) == 0 for r in rows)
    other = live_run / "repel"
    assert replay.main(["whatif", str(live_run), "--model", "pheromone",
                        "-o", str(other)]) == 0
    assert (live_run / "repel.png").read_bytes()[:4] == b"\x89PNG"
    rows = list(csv.DictReader(Path(f"{other}.csv").read_text().splitlines()))
    _cfg, logs = replay.read_run(live_run)
    recs = [rec for lg in logs for rec in lg.decisions]
    assert len(rows) == len(recs)
    for r, rec in zip(rows, recs, strict=True):
        # The repel-pheromone model picks the least pheromone (P') among the candidates the
        # logged decision had: what-if gave it the same inputs.
        ok = [p for p, v in zip(rec["look_ahead"], rec["valid"], strict=True) if v]
        assert rec["look_ahead"][int(r["other_choice"])] == min(ok)
        assert float(r["max_abs_d_look_ahead"]) == 0  # P' does not depend on the model
    assert replay.main(["whatif", str(live_run), "--model", "cap", "--param",
                        "betta=3"]) == 2  # a bad parameter is named, not run


def _rewrite(src: Path, dst: Path, edit) -> int:
    """Copy an MCAP file record by record; edit(topic, n-th on topic, log_time, data) returns
    None to delete a message or (log_time, data). Returns how many messages it changed."""
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    changed = 0
    seen: dict[str, int] = {}
    topics: dict[int, str] = {}
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        w = Writer(fout)
        w.start()
        for r in StreamReader(fin, skip_magic=False).records:
            if isinstance(r, Schema):
                w.register_schema(r.name, r.encoding, r.data)  # ids are given in order
            elif isinstance(r, Channel):
                topics[r.id] = r.topic
                w.register_channel(r.topic, r.message_encoding, r.schema_id, dict(r.metadata))
            elif isinstance(r, Attachment):
                w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
            elif isinstance(r, Metadata):
                w.add_metadata(r.name, dict(r.metadata))
            elif isinstance(r, Message):
                topic = topics[r.channel_id]
                n = seen[topic] = seen.get(topic, -1) + 1
                new = edit(topic, n, r.log_time, bytes(r.data))
                if new != (r.log_time, bytes(r.data)):
                    changed += 1
                if new is not None:
                    w.add_message(r.channel_id, log_time=new[0], data=new[1],
                                  publish_time=r.publish_time)
        w.finish()
    return changed


def _rerun(path: Path) -> dict:
    from cap_companion.rerun import rerun_file

    return rerun_file(path)


def test_rerun_refies_every_companion_bit_for_bit_and_catches_every_tamper(live_run, tmp_path):
    import base64

    # The live run re-runs exactly, every companion, every output.
    assert replay.main(["rerun", str(live_run)]) == 0
    results = [_rerun(live_run / f"uav{k}.mcap") for k in range(N_UAVS)]
    for res in results:
        assert res["identical"], res
        assert res["compared"]["hello_tx"] > 20 and res["compared"]["hello_rx"] > 20
        assert res["compared"]["pheromone"] > 3 and res["compared"]["command"] > 3
    assert sum(res["compared"]["decision"] for res in results) > 5
    src = live_run / "uav0.mcap"
    _meta, msgs = _read(src)
    inputs = [json.loads(d) for topic, _, d in msgs if topic == "/uav0/input"]
    grams = [n for n, rec in enumerate(inputs) if rec["kind"] == "datagram"]
    rx = [json.loads(d) for topic, _, d in msgs if topic == "/uav0/hello_rx"]
    assert len(grams) == len(rx)  # each datagram handed over has its hello_rx record
    queued = next(n for n, r in zip(grams, rx, strict=True) if r["fate"] == "queued")
    # Datagrams whose bytes are not in their hello_rx record (dropped by range without being
    # decoded, or the UAV's own looped back): a CRC-32 accounts for them.
    unread = [n for n, r in zip(grams, rx, strict=True) if r["fate"] in ("range", "own")]
    n_decisions = sum(topic == "/uav0/decision" for topic, _, _ in msgs)
    assert n_decisions >= 1
    gone = min(2, n_decisions - 1)  # the decision record to delete

    def flip_byte(which: int, at: int):
        def edit(topic, n, log_time, data):
            if topic != "/uav0/input" or n != which:
                return log_time, data
            rec = json.loads(data)
            raw = bytearray(base64.b64decode(rec["data"]))
            raw[at % len(raw)] ^= 0x01
            rec["data"] = base64.b64encode(bytes(raw)).decode()
            return log_time, json.dumps(rec).encode()
        return edit

    def shift_arrival(which: int, by_s: float):
        def edit(topic, n, log_time, data):
            if topic != "/uav0/input" or n != which:
                return log_time, data
            rec = json.loads(data)
            rec["t_s"] += by_s
            return log_time + round(by_s * 1e9), json.dumps(rec).encode()
        return edit

    def drop_decision(which: int):
        return lambda topic, n, log_time, data: (
            None if topic == "/uav0/decision" and n == which else (log_time, data))

    def alter_look_ahead(which: int):
        def edit(topic, n, log_time, data):
            if topic != "/uav0/decision" or n != which:
                return log_time, data
            rec = json.loads(data)
            k = rec["valid"].index(True)
            rec["look_ahead"][k] += 1e-6  # P' falsified, the choice kept
            return log_time, json.dumps(rec).encode()
        return edit

    def alter_sent_hello(which: int):
        def edit(topic, n, log_time, data):
            if topic != "/uav0/hello_tx" or n != which:
                return log_time, data
            rec = json.loads(data)
            raw = bytearray(base64.b64decode(rec["raw"]))
            raw[-5] ^= 0x80
            rec["raw"] = base64.b64encode(bytes(raw)).decode()
            return log_time, json.dumps(rec).encode()
        return edit

    cases = {
        "hello byte (decoded)": (flip_byte(queued, 37), "hello_rx"),
        "hello byte (not kept: out of range, or its own)": (flip_byte(unread[0], 61),
                                                            "hello_rx"),
        "hello sent": (alter_sent_hello(5), "hello_tx"),
        "deleted decision": (drop_decision(gone), "decision"),
        "altered P'": (alter_look_ahead(n_decisions - 1), "decision"),
        "shifted arrival": (shift_arrival(queued, 0.25), "hello_rx"),
    }
    for name, (edit, topic) in cases.items():
        copy = tmp_path / f"{name.split()[0]}-{len(name)}" / "uav0.mcap"
        copy.parent.mkdir()
        assert _rewrite(src, copy, edit) == 1, name
        res = _rerun(copy)
        assert not res["identical"], name
        assert topic in res["diverging_topics"], (name, res)
    # The report names where: the deleted record's place, and the input that made it.
    res = _rerun(tmp_path / f"deleted-{len('deleted decision')}" / "uav0.mcap")
    first = res["first_divergence"]
    assert first["topic"] == "decision" and first["index"] == gone
    assert first["input"]["kind"] == "telemetry" and first["rerun"] is not None
    # An untouched copy through the same rewriting re-runs exactly (the rewrite is sound).
    same = tmp_path / "same" / "uav0.mcap"
    same.parent.mkdir()
    assert _rewrite(src, same, lambda topic, n, t, d: (t, d)) == 0
    assert _rerun(same)["identical"]


def test_rerun_of_a_moved_run_finds_its_own_keys_or_names_where_it_looked(live_run, tmp_path,
                                                                         capsys):
    # A run directory copied elsewhere, its launcher's key path (as logged) gone: the
    # companions' hellos are re-made, signatures and all, with the keys in its own keys/.
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(live_run, moved)
    keys, hidden = live_run / "keys", live_run / "keys-elsewhere"
    keys.rename(hidden)
    try:
        res = _rerun(moved / "uav0.mcap")
        assert res["identical"] and res["compared"]["hello_tx"] > 20, res
        # Without them: a clear error naming both places, exit status 2, no traceback.
        shutil.rmtree(moved / "keys")
        capsys.readouterr()
        assert replay.main(["rerun", str(moved), "--uav", "0"]) == 2
        err = capsys.readouterr().err
        assert "hello_private_key_file" in err and str(keys / "uav0.key") in err, err
        assert str(moved / "keys" / "uav0.key") in err and "Traceback" not in err, err
    finally:
        hidden.rename(keys)


# Panel types as the Foxglove app names them in a layout's configById ("<type>!<id>"); the
# Log panel is "RosOut" there.
FOXGLOVE_PANEL_TYPES = {"map", "3D", "Plot", "RawMessages", "RosOut"}


def _layout_topics(n_uavs: int) -> dict[str, set[str]]:
    """Every topic docs/foxglove-layout.json names, by panel id (a UAV's topics only for the
    UAVs a run of `n_uavs` has), after checking the panel types and the panel tree."""
    layout = json.loads((Path(__file__).parents[1] / "docs/foxglove-layout.json").read_text())
    panels = layout["configById"]

    def leaves(node) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(
            node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel placed, once
    assert {pid.split("!")[0] for pid in panels} <= FOXGLOVE_PANEL_TYPES
    out: dict[str, set[str]] = {}
    for pid, cfg in panels.items():
        names = {p["value"].split(".")[0] for p in cfg.get("paths", [])}
        names |= set(cfg.get("topics", {})) | set(cfg.get("topicColors", {}))
        names |= {cfg[k] for k in ("topicPath", "topicToRender") if k in cfg}
        out[pid] = {t for t in names
                    if not t.startswith("/uav") or int(t[4:].split("/")[0]) < n_uavs}
    return out


async def _foxglove_messages(url: str, topics: set[str], want: int, timeout_s: float,
                             advertised: set[str] | None = None,
                             errors: list[str] | None = None):
    """A real WebSocket client speaking the Foxglove protocol: it subscribes to `topics` as
    they are advertised and decodes each message (opcode 1: subscription id, log time,
    payload) until it has `want` of each. Every advertised topic goes into `advertised`,
    and the text of every error status the server sends (level 2: a subscription it refused,
    say) into `errors`."""
    import asyncio
    import struct

    import websockets

    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
        subs: dict[int, str] = {}
        schemas: dict[str, str] = {}
        got: dict[str, list] = {}
        deadline = asyncio.get_running_loop().time() + timeout_s
        while not all(len(got.get(t, [])) >= want for t in topics):
            left = deadline - asyncio.get_running_loop().time()
            if left <= 0:
                break  # what arrived is returned; the caller's checks say what is missing
            try:
                frame = await asyncio.wait_for(ws.recv(), left)
            except (TimeoutError, websockets.ConnectionClosed):
                break  # out of time, or the server went away (the run ended)
            if isinstance(frame, str):
                d = json.loads(frame)
                if advertised is not None and d["op"] == "advertise":
                    advertised.update(ch["topic"] for ch in d["channels"])
                if errors is not None and d["op"] == "status" and d.get("level") == 2:
                    errors.append(d.get("message", ""))
                new = [ch for ch in (d.get("channels", []) if d["op"] == "advertise" else [])
                       if ch["topic"] in topics and ch["topic"] not in schemas]
                for ch in new:
                    schemas[ch["topic"]] = ch["schemaName"]
                    subs[len(subs) + 1] = ch["topic"]
                if new:  # one subscribe op per advertisement, as Foxglove's app sends
                    first = len(subs) - len(new) + 1
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": first + n, "channelId": ch["id"]} for n, ch in enumerate(new)]}))
            elif frame[0] == 1:
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                got.setdefault(subs[sub_id], []).append((log_time, json.loads(frame[13:])))
        return schemas, got


def test_serve_plays_a_run_to_a_real_foxglove_websocket_client(live_run, tmp_path):
    import asyncio
    import signal

    # stderr to a file: a pipe nobody reads would stall the server once it filled.
    err_file = open(tmp_path / "serve.err", "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([sys.executable, "-m", "cap_companion.replay", "serve",
                             str(live_run), "--speed", "100", "--foxglove", "127.0.0.1:0"],
                            stdout=subprocess.PIPE, stderr=err_file, text=True)
    try:
        line = proc.stdout.readline()
        url = line.split(" on ", 1)[1].split()[0]
        assert url.startswith("ws://127.0.0.1:"), line
        topics = {"/uav0/gps", "/uav1/pheromone", "/swarm/metrics", "/swarm/links"}
        advertised: set[str] = set()
        schemas, got = asyncio.run(_foxglove_messages(url, topics, 3, 60, advertised))
        assert all(len(got.get(t, [])) >= 3 for t in topics), (
            {t: len(v) for t, v in got.items()}, schemas)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=10)
        err_file.close()
    assert proc.returncode == 0, (tmp_path / "serve.err").read_text()
    assert schemas["/uav0/gps"] == "foxglove.LocationFix"
    assert schemas["/uav1/pheromone"] == "foxglove.Grid"
    assert schemas["/swarm/links"] == "foxglove.GeoJSON"
    fix = got["/uav0/gps"][0][1]
    assert -90 <= fix["latitude"] <= 90 and fix["frame_id"] == "uav0"
    # Messages carry the run's UTC log times, in order.
    anchor = int(_read(live_run / "sim.mcap")[0]["run"][timebase.ANCHOR_KEY])
    times = [t for t, _ in got["/swarm/metrics"]]
    assert all(t >= anchor for t in times) and times == sorted(times)
    assert {"coverage", "ncc", "anc"} <= set(got["/swarm/metrics"][0][1])
    # Every topic of the shipped layout is served.
    named = set().union(*_layout_topics(N_UAVS).values())
    assert named <= advertised, named - advertised


def test_the_live_swarm_is_on_a_foxglove_websocket_while_it_flies(live_run):
    assert "got" in LIVE_VIEW, LIVE_VIEW
    schemas, got = LIVE_VIEW["schemas"], LIVE_VIEW["got"]
    # No subscription refused: a topic made while the client was connected could lose it
    # ("Unknown channel ID"), and that topic never arrived (adapters/foxglove_live.py).
    assert LIVE_VIEW["errors"] == [], LIVE_VIEW["errors"]
    assert schemas["/uav0/gps"] == "foxglove.LocationFix"
    assert schemas["/swarm/links"] == "foxglove.GeoJSON"
    assert schemas["/swarm/coverage"] == "foxglove.Grid"
    anchor = int(_read(live_run / "sim.mcap")[0]["run"][timebase.ANCHOR_KEY])
    for topic in LIVE_TOPICS:
        times = [t for t, _ in got.get(topic, [])]
        assert len(times) >= 3 and times == sorted(times) and times[0] >= anchor, (
            topic, {t: len(v) for t, v in got.items()}, LIVE_VIEW.get("error"))
    fix = got["/uav2/gps"][-1][1]
    assert fix["frame_id"] == "uav2" and -90 <= fix["latitude"] <= 90
    metrics = got["/swarm/metrics"][-1][1]
    assert 0 <= metrics["coverage"] <= 1 and metrics["t_s"] > 0
    # The shipped layout's map, 3D and plot panels find their topics live (every UAV's
    # pheromone grid among them); decisions and events are only in the logs (merge, serve).
    panels = _layout_topics(N_UAVS)
    live = set().union(*(t for pid, t in panels.items()
                         if pid.split("!")[0] in ("map", "3D", "Plot")))
    assert live <= LIVE_VIEW["advertised"], live - LIVE_VIEW["advertised"]
    assert {f"/uav{k}/pheromone" for k in range(N_UAVS)} <= LIVE_VIEW["advertised"]


def test_the_live_view_shows_a_chosen_uavs_own_pheromone_map(live_run):
    """UAV 1's map as its companion's core held it: the grid's shape, values in [0, 1], and
    (nearly) 1 at the cell UAV 1 was in at that step, as its own log says (a deposit sets 1;
    a few seconds of evaporation and diffusion take a little off)."""
    import base64

    import numpy as np

    assert "got" in LIVE_VIEW, LIVE_VIEW
    schemas, got = LIVE_VIEW["schemas"], LIVE_VIEW["got"]
    assert schemas["/uav1/pheromone"] == "foxglove.Grid"
    grids = got.get("/uav1/pheromone", [])
    assert len(grids) >= 3, {t: len(v) for t, v in got.items()}
    cfg, _logs = replay.read_run(live_run)
    g = cfg.swarm.grid
    meta, msgs = _read(live_run / "uav1.mcap")
    anchor = int(meta["run"][timebase.ANCHOR_KEY])
    states = sorted((json.loads(d)["t_s"], json.loads(d)) for topic, _, d in msgs
                    if topic == "/uav1/state")
    state_t = [t for t, _ in states]
    checked = 0
    for log_time, grid in grids:
        assert grid["frame_id"] == "enu" and grid["fields"][0]["name"] == "pheromone"
        assert grid["column_count"] == g.n_cells_x and grid["cell_size"]["x"] == g.cell_size_m
        values = np.frombuffer(base64.b64decode(grid["data"]), "<f4")
        values = values.reshape(-1, grid["column_count"])
        assert values.shape == (g.n_cells_y, g.n_cells_x)
        assert values.min() >= 0 and values.max() <= 1
        # The map is the one of UAV 1's last step at or before the line's time (t_s is
        # rounded to 10 ms in the status line).
        t_s = (log_time - anchor) / 1e9
        n = int(np.searchsorted(state_t, t_s + 0.006)) - 1
        assert n >= 0, t_s
        st = states[n][1]
        ix, iy = (int(v // g.cell_size_m) for v in st["pos_enu_m"])
        if st["phase"] != "SEARCH" or not (0 <= ix < g.n_cells_x and 0 <= iy < g.n_cells_y):
            continue
        assert values[iy, ix] >= 0.85, (t_s, st["pos_enu_m"], values[iy, ix], values.max())
        checked += 1
    assert checked >= 2, (checked, len(grids))
