"""sim.mcap: ground truth, events, commands and clock health of one simulator process."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from swarm_shared import timebase
from swarm_shared.mcap_log import McapLog, log_entry

from .autopilot import Autopilot, Event

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
TRUTH_SCHEMA = {"title": "cap.sim.VehicleTruth", "type": "object", "properties": {
    "t_s": _NUM, "sysid": _INT, "east_m": _NUM, "north_m": _NUM, "alt_m": _NUM,
    "lat_deg": _NUM, "lon_deg": _NUM, "alt_amsl_m": _NUM, "heading_deg": _NUM,
    "course_deg": _NUM, "airspeed_m_s": _NUM, "groundspeed_m_s": _NUM, "bank_deg": _NUM,
    "climb_m_s": _NUM, "mode": _STR, "armed": {"type": "boolean"}, "landed": _INT}}
EVENT_SCHEMA = {"title": "cap.sim.Event", "type": "object", "properties": {
    "t_s": _NUM, "sysid": _INT, "kind": _STR, "text": _STR, "severity": _INT,
    "data": {"type": "object"}}}
COMMAND_SCHEMA = {"title": "cap.sim.Command", "type": "object", "properties": {
    "t_s": _NUM, "sysid": _INT, "kind": _STR, "data": {"type": "object"}}}
CLOCK_SCHEMA = {"title": "cap.sim.Clock", "type": "object", "properties": {
    "t_s": _NUM, "wall_s": _NUM, "monotonic_s": _NUM, "speedup": _NUM,
    "achieved_speedup": _NUM, "lag_s": _NUM}}


_ZERO_COVARIANCE = "[0,0,0,0,0,0,0,0,0]"




class SimRecorder:
    """Writes DIR/sim.mcap; topics /sim/vehicle<sysid>/{truth,gps,events,commands},
    /sim/clock and /sim/log. Ground truth is sampled at `truth_hz` of simulated time."""

    def __init__(self, path: str | Path, sysids: list[int], config_yaml: str,
                 run_facts: dict[str, object], truth_hz: float = 2.0,
                 time_anchor_ns: int | None = None) -> None:
        self.log = McapLog(path)
        # log_time = the run's anchor + simulated time (swarm_shared.timebase); on its own
        # the simulator's start is the run's start.
        self.anchor_ns = time.time_ns() if time_anchor_ns is None else int(time_anchor_ns)
        run_facts = {**run_facts, timebase.ANCHOR_KEY: self.anchor_ns,
                     "time_base": timebase.TIME_BASE_TEXT}
        self.sysids = sysids
        self.period_s = 1.0 / truth_hz if truth_hz > 0 else math.inf
        self._next_truth_s = 0.0
        self.log.attach("config.yaml", config_yaml)
        self.log.metadata("run", run_facts)
        for sid in sysids:
            base = f"/sim/vehicle{sid}"
            self.log.json_channel(f"{base}/truth", "cap.sim.VehicleTruth", TRUTH_SCHEMA)
            self.log.json_channel(f"{base}/gps", "foxglove.LocationFix")
            self.log.json_channel(f"{base}/events", "cap.sim.Event", EVENT_SCHEMA)
            self.log.json_channel(f"{base}/commands", "cap.sim.Command", COMMAND_SCHEMA)
        self.log.json_channel("/sim/clock", "cap.sim.Clock", CLOCK_SCHEMA)
        self.log.json_channel("/sim/log", "foxglove.Log")

    def truth(self, ap: Autopilot) -> None:
        """Ground truth of every vehicle, if a sample is due. This runs for every vehicle
        at --truth-hz x speedup per wall second, so the JSON is formatted directly."""
        if ap.t_s + 1e-9 < self._next_truth_s:
            return
        self._next_truth_s = ap.t_s + self.period_s
        st = ap.state
        lat, lon = ap.geo.to_lat_lon_deg(st.pos_enu_m)
        vel = st.ground_velocity_m_s(ap.airframe)
        columns = zip(
            st.pos_enu_m[:, 0].tolist(), st.pos_enu_m[:, 1].tolist(), st.alt_m.tolist(),
            lat.tolist(), lon.tolist(), (ap.home_alt_amsl_m + st.alt_m).tolist(),
            (np.degrees(st.heading_rad) % 360.0).tolist(),
            (np.degrees(np.arctan2(vel[:, 0], vel[:, 1])) % 360.0).tolist(),
            st.airspeed_m_s.tolist(), np.hypot(vel[:, 0], vel[:, 1]).tolist(),
            np.degrees(st.bank_rad).tolist(), st.climb_m_s.tolist(), ap.mode_names(),
            ap.armed.tolist(), ap.landed.tolist(), strict=True)
        t_ns = self._ns(ap.t_s)
        stamp = f'{{"sec":{t_ns // 1_000_000_000},"nsec":{t_ns % 1_000_000_000}}}'
        for sid, row in zip(self.sysids, columns, strict=True):
            (east, north, alt, la, lo, amsl, hdg, crs, air, gnd, bank, climb, mode, armed,
             landed) = row
            self.log.write_json_bytes(f"/sim/vehicle{sid}/truth", t_ns, (
                f'{{"t_s":{ap.t_s:.3f},"sysid":{sid},"east_m":{east:.3f},"north_m":{north:.3f},'
                f'"alt_m":{alt:.3f},"lat_deg":{la:.8f},"lon_deg":{lo:.8f},'
                f'"alt_amsl_m":{amsl:.3f},"heading_deg":{hdg:.2f},"course_deg":{crs:.2f},'
                f'"airspeed_m_s":{air:.3f},"groundspeed_m_s":{gnd:.3f},"bank_deg":{bank:.2f},'
                f'"climb_m_s":{climb:.3f},"mode":"{mode}","armed":{"true" if armed else "false"},'
                f'"landed":{landed}}}').encode())
            self.log.write_json_bytes(f"/sim/vehicle{sid}/gps", t_ns, (
                f'{{"timestamp":{stamp},"frame_id":"vehicle{sid}","latitude":{la:.8f},'
                f'"longitude":{lo:.8f},"altitude":{amsl:.3f},"position_covariance":'
                f'{_ZERO_COVARIANCE},"position_covariance_type":0}}').encode())

    def _ns(self, t_s: float) -> int:
        return timebase.log_time_ns(self.anchor_ns, t_s)

    def event(self, event: Event) -> None:
        sid = self.sysids[event.vehicle]
        self.log.write(f"/sim/vehicle{sid}/events", self._ns(event.t_s), {
            "t_s": event.t_s, "sysid": sid, "kind": event.kind, "text": event.text,
            "severity": int(event.severity), "data": dict(event.data)})

    def command(self, t_s: float, vehicle: int, kind: str, data: dict) -> None:
        sid = self.sysids[vehicle]
        self.log.write(f"/sim/vehicle{sid}/commands", self._ns(t_s),
                       {"t_s": t_s, "sysid": sid, "kind": kind, "data": data})

    def clock(self, t_s: float, wall_s: float, speedup: float, achieved: float,
              lag_s: float, monotonic_s: float | None = None) -> None:
        """`wall_s` counts from the sim's start; `monotonic_s` is the host's monotonic clock,
        which other processes on the host can compare their own stamps with."""
        self.log.write("/sim/clock", self._ns(t_s), {
            "t_s": t_s, "wall_s": wall_s, "monotonic_s": monotonic_s, "speedup": speedup,
            "achieved_speedup": achieved, "lag_s": lag_s})

    def log_line(self, t_s: float, level: str, text: str) -> None:
        t_ns = self._ns(t_s)
        self.log.write("/sim/log", t_ns, log_entry(t_ns, level, text, "sim-vehicle"))

    def maybe_flush(self) -> None:
        self.log.maybe_flush()

    def close(self) -> None:
        self.log.close()
