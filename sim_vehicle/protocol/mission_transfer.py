"""The mission protocol: upload (MISSION_COUNT, MISSION_ITEM[_INT]), download
(MISSION_REQUEST_LIST, MISSION_REQUEST[_INT]), clear, set current, and ArduPilot's guided
goto as a MISSION_ITEM with current 2 or 3."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .. import missions
from ..autopilot import Outcome, Result, Severity
from .base import Command
from .fence_transfer import MISSION_TYPE_FENCE, FenceTransferMixin


class MissionTransferMixin(FenceTransferMixin):
    """Mission messages, and the uploads in progress; fence-type ones go to
    `FenceTransferMixin`."""

    def _mission_ack(self, i: int, link: object, peer: tuple[int, int], result: int,
                     mission_type: int = 0) -> None:
        self._reply(i, link, mavlink.MAVLink_mission_ack_message(
            peer[0], peer[1], result, mission_type))

    def _mission_count(self, i: int, link: object, msg: mavlink.MAVLink_message,
                       wall_s: float) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = getattr(msg, "mission_type", 0)
        if mission_type == MISSION_TYPE_FENCE:
            self._fence_count(i, link, peer, msg.count, wall_s)
            return
        if mission_type != 0:
            self.sink.note(i, "warning", f"mission type {mission_type} (rally) upload "
                           "not supported")
            self._mission_ack(i, link, peer, missions.MISSION_UNSUPPORTED, mission_type)
            return
        upload = self.uploads.get(i)
        if upload is not None and upload.link is not link:
            self._mission_ack(i, link, peer, missions.MISSION_DENIED)
            self.sink.note(i, "warning", "mission upload refused: another upload is running")
            return
        if msg.count > missions.MAX_ITEMS:
            self._mission_ack(i, link, peer, missions.MISSION_NO_SPACE)
            self.sink.note(i, "warning", f"mission of {msg.count} items refused: at most "
                           f"{missions.MAX_ITEMS}")
            return
        if msg.count == 0:
            self.uploads.pop(i, None)
            self.ap.set_mission(i, [])
            self._mission_ack(i, link, peer, missions.MISSION_ACCEPTED)
            return
        self.uploads[i] = missions.Upload(link, peer, msg.count, wall_s)
        self._request_item(i, self.uploads[i])

    def _expected_item(self, uploads: dict, i: int, link: object, seq: int, kind: str,
                       key: str) -> missions.Upload | None:
        """The upload an item `seq` from `link` continues, when it is the one asked for; a
        stray item is noted, a duplicate or out-of-order one asked for again."""
        upload = uploads.get(i)
        if upload is None or upload.link is not link:
            self.sink.note(i, "warning", f"{kind} item {seq} without an upload in "
                           "progress ignored", key=f"{key}-{i}")
            return None
        if seq != upload.next_seq:
            self._request_item(i, upload)  # duplicate or out of order: ask again
            return None
        return upload

    def _take_item(self, uploads: dict, i: int, upload: missions.Upload, item: missions.MissionItem,
                   wall_s: float) -> bool:
        """Store the item asked for; ask for the next one, or, after the last, end the upload
        and return True (the caller installs the items)."""
        upload.items.append(item)
        upload.last_wall_s = wall_s
        upload.retries = 0
        if upload.next_seq < upload.count:
            self._request_item(i, upload)
            return False
        del uploads[i]
        return True

    def _request_item(self, i: int, upload: missions.Upload) -> None:
        self._reply(i, upload.link, mavlink.MAVLink_mission_request_int_message(
            upload.peer[0], upload.peer[1], upload.next_seq, upload.mission_type))

    def _mission_item(self, i: int, link: object, msg: mavlink.MAVLink_message,
                      wall_s: float) -> None:
        if getattr(msg, "mission_type", 0) == MISSION_TYPE_FENCE:
            self._fence_item(i, link, msg, wall_s)
            return
        is_int = msg.get_type() == "MISSION_ITEM_INT"
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.current in (2, 3):
            self._guided_item(i, link, msg, is_int, peer)
            return
        upload = self._expected_item(self.uploads, i, link, msg.seq, "mission", "stray-item")
        if upload is None:
            return
        check = missions.parse_item(
            msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
            (msg.param1, msg.param2, msg.param3, msg.param4), msg.x, msg.y, msg.z, is_int,
            self.geo, float(self.ap.home_alt_amsl_m[i]), upload.count)
        if check.item is None:
            del self.uploads[i]
            self._mission_ack(i, link, peer, check.result)
            self.sink.note(i, "warning", f"mission upload rejected: {check.reason}")
            self.statustext(i, Severity.WARNING, f"Mission: {check.reason}", link)
            return
        if not self._take_item(self.uploads, i, upload, check.item, wall_s):
            return
        self.ap.set_mission(i, upload.items)
        self._mission_ack(i, link, peer, missions.MISSION_ACCEPTED)
        self.sink.record(i, "mission", {"count": upload.count})

    def _guided_item(self, i: int, link: object, msg: mavlink.MAVLink_message, is_int: bool,
                     peer: tuple[int, int]) -> None:
        lat, lon = (msg.x * 1e-7, msg.y * 1e-7) if is_int else (msg.x, msg.y)
        cmd = Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4), lat, lon,
                      msg.z, msg.frame, peer, msg.get_type())
        target = self._target(i, cmd)
        if isinstance(target, Outcome):
            outcome = target
        elif msg.current == 3:  # ArduPilot: altitude change only
            outcome = self.ap.change_altitude(i, target[1])
        else:
            outcome = self.ap.guided_goto(i, *target)
        result = {Result.ACCEPTED: missions.MISSION_ACCEPTED,
                  Result.DENIED: missions.MISSION_DENIED}.get(outcome.result,
                                                             missions.MISSION_ERROR)
        self._mission_ack(i, link, peer, result)
        if not outcome.ok:
            self.sink.note(i, "warning", f"guided goto refused: {outcome.reason}")
            self.statustext(i, Severity.WARNING, outcome.reason, link)
        self.sink.record(i, "command", {"msg": msg.get_type(), "command": msg.command,
                                        "name": "GUIDED_GOTO", "params": [lat, lon, msg.z],
                                        "frame": msg.frame, "from": list(peer),
                                        "result": int(outcome.result),
                                        "result_name": outcome.result.name,
                                        "reason": outcome.reason})

    def _mission_request_list(self, i: int, link: object, msg: mavlink.MAVLink_message,
                              wall_s: float) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = getattr(msg, "mission_type", 0)
        if mission_type == MISSION_TYPE_FENCE:
            self._fence_download_count(i, link, peer)
            return
        count = len(self.ap.mission_for_download(i)) if mission_type == 0 else 0
        self._reply(i, link, mavlink.MAVLink_mission_count_message(
            peer[0], peer[1], count, mission_type))

    def _mission_request(self, i: int, link: object, msg: mavlink.MAVLink_message,
                         wall_s: float) -> None:
        if getattr(msg, "mission_type", 0) == MISSION_TYPE_FENCE:
            self._fence_request(i, link, msg)
            return
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        items = self.ap.mission_for_download(i) if getattr(msg, "mission_type", 0) == 0 else []
        if not 0 <= msg.seq < len(items):
            self._mission_ack(i, link, peer, missions.MISSION_INVALID_SEQUENCE,
                              getattr(msg, "mission_type", 0))
            self.sink.note(i, "warning", f"request for mission item {msg.seq} of "
                           f"{len(items)}")
            return
        it = items[msg.seq]
        current = 1 if (msg.seq == self.ap.mission_seq[i]) else 0
        if msg.get_type() == "MISSION_REQUEST_INT":
            reply = mavlink.MAVLink_mission_item_int_message(
                peer[0], peer[1], it.seq, it.frame, it.command, current, it.autocontinue,
                it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, 0)
        else:
            reply = mavlink.MAVLink_mission_item_message(
                peer[0], peer[1], it.seq, it.frame, it.command, current, it.autocontinue,
                it.param1, it.param2, it.param3, it.param4, it.x * 1e-7, it.y * 1e-7, it.z, 0)
        self._reply(i, link, reply)

    def _mission_clear_all(self, i: int, link: object, msg: mavlink.MAVLink_message,
                           wall_s: float) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = getattr(msg, "mission_type", 0)
        if mission_type == MISSION_TYPE_FENCE:
            self._fence_clear(i, link, peer)
            return
        if mission_type == 0:
            self.uploads.pop(i, None)
            self.ap.set_mission(i, [])
        self._mission_ack(i, link, peer, missions.MISSION_ACCEPTED, mission_type)

    def _mission_set_current(self, i: int, link: object, msg: mavlink.MAVLink_message,
                             wall_s: float) -> None:
        outcome = self.ap.set_mission_current(i, msg.seq)
        if not outcome.ok:
            self.sink.note(i, "warning", f"MISSION_SET_CURRENT: {outcome.reason}")
            self.statustext(i, Severity.WARNING, outcome.reason, link)
        self.sink.send(link, self.telemetry.pack("MISSION_CURRENT", i))

    def poll_uploads(self, wall_s: float) -> None:
        """Re-request items a client has not sent yet; give up after a few tries."""
        for uploads in (self.uploads, self.fence_uploads):
            for i, upload in list(uploads.items()):
                if wall_s - upload.last_wall_s < missions.UPLOAD_RETRY_WALL_S:
                    continue
                if upload.retries >= missions.UPLOAD_MAX_RETRIES:
                    del uploads[i]
                    what = "fence" if upload.mission_type == MISSION_TYPE_FENCE else "mission"
                    self.sink.note(i, "warning", f"{what} upload timed out waiting for item "
                                   f"{upload.next_seq} of {upload.count}")
                    continue
                upload.retries += 1
                upload.last_wall_s = wall_s
                self._request_item(i, upload)

    def drop_link(self, link: object) -> None:
        for uploads in (self.uploads, self.fence_uploads):
            for i, upload in list(uploads.items()):
                if upload.link is link:
                    del uploads[i]
