"""Geofence transfer over the mission protocol (mission_type MAV_MISSION_TYPE_FENCE), as
ArduPilot (MissionItemProtocol_Fence) and PX4 do it: MISSION_COUNT -> MISSION_REQUEST_INT* ->
MISSION_ITEM_INT* -> MISSION_ACK upload, MISSION_REQUEST_LIST download, MISSION_CLEAR_ALL.

The items are checked and grouped into zones only once all have arrived (a polygon's
vertices come one by one), then replace the vehicle's fence at once; a bad list leaves the
old fence in place and is answered with the MAV_MISSION_RESULT that names the bad field.
`mission_transfer` hands every message whose mission_type is FENCE to the methods here.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_PX4

from .. import missions
from ..autopilot import MissionItem, Severity
from ..autopilot.geofence import MAX_POLYGON_VERTICES, FenceError, Geofence, parse_fence
from .base import ProtocolBase

MISSION_TYPE_FENCE = 1
# ArduPilot stores up to FENCE_TOTAL-ish items in its fence storage; a bound keeps a bad
# client from making the simulator hold an endless upload.
MAX_FENCE_ITEMS = 4 * MAX_POLYGON_VERTICES
_FIELD_RESULTS = {"param1": missions.MISSION_INVALID_PARAM1,
                  "x": missions.MISSION_INVALID_PARAM5_X,
                  "y": missions.MISSION_INVALID_PARAM6_Y,
                  "command": missions.MISSION_UNSUPPORTED,
                  "frame": missions.MISSION_UNSUPPORTED_FRAME}
_FRAMES = frozenset({0, 3, 5, 6})  # global frames; the altitude of fence points is unused


class FenceTransferMixin(ProtocolBase):
    """Fence uploads in progress (one per vehicle) and fence downloads."""

    def _fence_count(self, i: int, link: object, peer: tuple[int, int], count: int,
                     wall_s: float) -> None:
        upload = self.fence_uploads.get(i)
        if upload is not None and upload.link is not link:
            self._mission_ack(i, link, peer, missions.MISSION_DENIED, MISSION_TYPE_FENCE)
            self.sink.note(i, "warning", "fence upload refused: another upload is running")
            return
        if count > MAX_FENCE_ITEMS:
            self._mission_ack(i, link, peer, missions.MISSION_NO_SPACE, MISSION_TYPE_FENCE)
            self.sink.note(i, "warning", f"fence of {count} items refused: at most "
                           f"{MAX_FENCE_ITEMS}")
            return
        if count == 0:
            self.fence_uploads.pop(i, None)
            self._install_fence(i, link, peer, [])
            return
        upload = missions.Upload(link, peer, count, wall_s, mission_type=MISSION_TYPE_FENCE)
        self.fence_uploads[i] = upload
        self._request_item(i, upload)

    def _fence_item(self, i: int, link: object, msg: mavlink.MAVLink_message,
                    wall_s: float) -> None:
        upload = self._expected_item(self.fence_uploads, i, link, msg.seq, "fence",
                                     "stray-fence")
        if upload is None:
            return
        peer = upload.peer
        if msg.frame not in _FRAMES:
            self._reject_fence(i, link, peer, FenceError(msg.seq, f"frame {msg.frame} not "
                                                         "supported (use 0, 3, 5 or 6)",
                                                         "frame"))
            return
        is_int = msg.get_type() == "MISSION_ITEM_INT"
        x, y = (int(msg.x), int(msg.y)) if is_int else (round(msg.x * 1e7), round(msg.y * 1e7))
        item = MissionItem(seq=msg.seq, frame=msg.frame, command=msg.command,
                           param1=msg.param1, x=x, y=y, mission_type=MISSION_TYPE_FENCE)
        if self._take_item(self.fence_uploads, i, upload, item, wall_s):
            self._install_fence(i, link, peer, upload.items)

    def _install_fence(self, i: int, link: object, peer: tuple[int, int],
                       items: list[MissionItem]) -> None:
        try:
            fence = parse_fence([(it.seq, it.command, it.frame, it.param1, it.x, it.y)
                                 for it in items], self.geo,
                                union=self.flavour == FLAVOUR_PX4)
        except FenceError as exc:
            self._reject_fence(i, link, peer, exc)
            return
        self.ap.set_geofence(i, fence)
        self._mission_ack(i, link, peer, missions.MISSION_ACCEPTED, MISSION_TYPE_FENCE)
        self.sink.record(i, "fence", {"count": len(items), "zones": len(fence.zones)})

    def _reject_fence(self, i: int, link: object, peer: tuple[int, int],
                      exc: FenceError) -> None:
        self.fence_uploads.pop(i, None)
        result = _FIELD_RESULTS.get(exc.field_name, missions.MISSION_ERROR)
        self._mission_ack(i, link, peer, result, MISSION_TYPE_FENCE)
        self.sink.note(i, "warning", f"fence upload rejected: {exc}")
        self.statustext(i, Severity.WARNING, f"Fence: {exc}", link)

    def _fence_download_count(self, i: int, link: object, peer: tuple[int, int]) -> None:
        self._reply(i, link, mavlink.MAVLink_mission_count_message(
            peer[0], peer[1], len(self.ap.geofences[i].items), MISSION_TYPE_FENCE))

    def _fence_request(self, i: int, link: object, msg: mavlink.MAVLink_message) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        items = self.ap.geofences[i].items
        if not 0 <= msg.seq < len(items):
            self._mission_ack(i, link, peer, missions.MISSION_INVALID_SEQUENCE,
                              MISSION_TYPE_FENCE)
            self.sink.note(i, "warning", f"request for fence item {msg.seq} of {len(items)}")
            return
        it = items[msg.seq]
        if msg.get_type() == "MISSION_REQUEST_INT":
            reply = mavlink.MAVLink_mission_item_int_message(
                peer[0], peer[1], msg.seq, it.frame, it.command, 0, 1, it.param1, 0, 0, 0,
                it.x, it.y, 0, MISSION_TYPE_FENCE)
        else:
            reply = mavlink.MAVLink_mission_item_message(
                peer[0], peer[1], msg.seq, it.frame, it.command, 0, 1, it.param1, 0, 0, 0,
                it.x * 1e-7, it.y * 1e-7, 0, MISSION_TYPE_FENCE)
        self._reply(i, link, reply)

    def _fence_clear(self, i: int, link: object, peer: tuple[int, int]) -> None:
        self.fence_uploads.pop(i, None)
        self.ap.set_geofence(i, Geofence(()))
        self._mission_ack(i, link, peer, missions.MISSION_ACCEPTED, MISSION_TYPE_FENCE)
