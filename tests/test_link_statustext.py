"""What the autopilot says: STATUSTEXTs at WARNING or worse become the companion's
'autopilot says' events, whole, through the link's own receive() (the path live frames and
recordings take). MAVLink 2 splits a text of more than 50 bytes into chunks of one id
(chunk_seq 0, 1, ...); PX4 gives every text an id, so a text of exactly 50 bytes ends on a
full chunk with nothing after it."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cap_companion.adapters.mavlink_link import VehicleLink
from swarm_shared.geo import GeoOrigin

ORIGIN = GeoOrigin(-35.36, 149.15, 584.0)


class Autopilot:
    """Frames from system 1, component 1, into a link; what the link told as events."""

    def __init__(self) -> None:
        self.events: list[tuple[str, dict]] = []
        self.link = VehicleLink("udpout:127.0.0.1:9", 1, ORIGIN,
                                on_event=lambda level, message, **f: self.events.append(
                                    (message, f)))
        self.mav = mavlink.MAVLink(None, 1, 1)

    def says(self, severity: int, text: str, text_id: int = 0, seq: int = 0) -> None:
        self.link.receive(self.mav.statustext_encode(severity, text.encode(), text_id,
                                                     seq).pack(self.mav))

    def at(self, t_s: float) -> None:
        """A position report: the vehicle clock at t_s."""
        self.link.receive(self.mav.global_position_int_encode(
            int(t_s * 1000), -353600000, 1491500000, 600000, 16000, 0, 0, 0, 0).pack(self.mav))

    def said(self) -> list[tuple[str, int]]:
        return [(f["text"], f["severity"]) for m, f in self.events if m == "autopilot says"]


def test_a_text_in_chunks_is_told_once_whole_and_info_is_not_told() -> None:
    ap = Autopilot()
    text = "PreArm: " + "x" * 60  # 68 bytes: a chunk of 50, then one of 18
    ap.says(2, text[:50], 7, 0)
    ap.says(2, text[50:], 7, 1)
    ap.says(6, "EKF3 IMU0 initialised")
    ap.says(4, "Throttle failsafe off")
    assert ap.said() == [(text, 2), ("Throttle failsafe off", 4)]


def test_a_numbered_text_of_exactly_50_bytes_is_told_when_the_next_arrives() -> None:
    ap = Autopilot()
    fifty = "Critical battery level! " + "y" * 26
    assert len(fifty) == 50
    ap.says(3, fifty, 11, 0)  # PX4: an id for every text; a full chunk and nothing more
    assert ap.said() == []
    ap.says(4, "Low battery level!", 12, 0)
    assert ap.said() == [(fifty, 3), ("Low battery level!", 4)]


def test_a_numbered_text_of_exactly_50_bytes_is_told_a_second_later_alone() -> None:
    ap = Autopilot()
    ap.at(100.0)
    ap.says(3, "z" * 50, 21, 0)
    ap.at(100.5)
    assert ap.said() == []
    ap.at(101.5)  # more than a second of vehicle time: nothing more is coming
    assert ap.said() == [("z" * 50, 3)]


def test_a_lost_chunk_tells_what_arrived_and_starts_over() -> None:
    ap = Autopilot()
    ap.says(2, "a" * 50, 5, 0)
    ap.says(2, "c" * 10, 5, 2)  # chunk 1 was lost
    assert ap.said() == [("a" * 50, 2), ("c" * 10, 2)]
    ap.says(2, "d" * 50, 6, 0)
    ap.says(2, "d" * 50, 6, 0)  # a duplicate chunk 0 (a repeating link)
    ap.says(2, "e", 6, 1)
    assert ap.said()[2:] == [("d" * 50, 2), ("d" * 50 + "e", 2)]
