"""MAVLink routing between the links of one vehicle, as ArduPilot and PX4 forward.

A flight controller with a companion on one port and a ground station on another passes
messages between them: the ground station sees the companion's HEARTBEAT (the recorded
ArduPlane's SERIAL1 observer got every one the companion sent on SERIAL0), and a message
addressed to a component behind another port is sent there. Each link of a vehicle is one
MAVLink channel here (ArduPilot: a serial port; PX4: a mavlink instance). Pure: the caller
hands in the message and its links and sends what it is told to.

ArduPilot (GCS_MAVLink `MAVLink_routing::check_and_forward`, `learn_route`,
`handle_heartbeat`):
- every sender (system, component) is learned with the channel it was heard on, 20 routes
  at most per vehicle, never the vehicle itself or system 0;
- a HEARTBEAT goes to every other active channel except those the sender was heard on (a
  channel is active once it has received anything but RADIO or RADIO_STATUS since boot,
  `GCS_MAVLINK::packetReceived`: a listener that never sent gets no forwarded HEARTBEAT);
- RADIO, RADIO_STATUS and ADSB_VEHICLE are never forwarded;
- a message with no target or target system 0 goes to every other channel with a route; one
  for a system (and component) goes to the channels where that system (component) was heard;
  one for this system and component 1 only is not forwarded;
- it is handled here when it is for this system (or everyone) and either for component 1,
  for every component, or was forwarded nowhere (a component never heard is taken to be the
  autopilot's own).

PX4 (`Mavlink::forward_message`, `MavlinkReceiver::component_was_seen`; SITL starts its GCS
and onboard instances with forwarding on, `-f`, and MAV_HB_FORW_EN defaults to 1):
- each instance remembers the senders it heard, 16 at most;
- a message for this system and component 1 is not forwarded; any other goes to every other
  instance that has heard its target: target system 0 (or none) needs anyone heard there,
  a system needs that system, a component that component (0: any of the system);
- what PX4 handles itself is decided by its handlers alone (system 0 or this one, component
  0 or 1), not by where it was forwarded.

Neither routes a message it has no definition of: without its CRC_EXTRA the checksum fails
and the parser drops the frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_PX4

AUTOPILOT_COMPONENT = 1
ARDUPILOT_MAX_ROUTES = 20  # MAVLINK_MAX_ROUTES: one table per vehicle
PX4_MAX_COMPONENTS = 16  # MAX_REMOTE_COMPONENTS: one table per instance
# A radio's own reports: they neither make an ArduPilot channel active nor are forwarded.
RADIO_MESSAGES = frozenset({"RADIO", "RADIO_STATUS"})
# ArduPilot keeps these to the channel they came in on.
ARDUPILOT_NOT_FORWARDED = RADIO_MESSAGES | {"ADSB_VEHICLE"}


def targets(msg: mavlink.MAVLink_message) -> tuple[int, int]:
    """(target system, target component) of a message; 0 (everyone) for a field it lacks."""
    return getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)


def channel_of(link: object) -> object:
    """The MAVLink channel a link is on: its serial port for a TCP client (ArduPilot keeps a
    channel's state across its clients), else the link itself."""
    return getattr(link, "channel", link)


@dataclass(frozen=True)
class Routed:
    """Where one received message goes: the links to pass it to, and whether the vehicle
    itself acts on it."""

    forward_to: tuple[Any, ...]
    handle_here: bool


@dataclass
class Router:
    """The routing table of one vehicle (system `sysid`, autopilot component 1)."""

    sysid: int
    flavour: str
    # (system, component, link) in the order heard.
    routes: list[tuple[int, int, Any]] = field(default_factory=list)
    # ArduPilot's active channels (`channel_of` each link): those that have received.
    active: set[Any] = field(default_factory=set)

    def forget_link(self, link: object) -> None:
        """A closed link: nothing more can go out on it."""
        self.routes = [r for r in self.routes if r[2] is not link]

    def reset(self) -> None:
        """A reboot: the table is in RAM."""
        self.routes.clear()
        self.active.clear()

    def route(self, link: object, msg: mavlink.MAVLink_message,
              links: Sequence[object]) -> Routed:
        """Learn the sender of `msg` (heard on `link`, one of `links`) and say where it goes.
        The vehicle's own traffic echoed back is the caller's to drop first."""
        if isinstance(msg, mavlink.MAVLink_unknown):
            # No definition, no CRC_EXTRA: both autopilots' parsers fail its checksum and
            # drop it before routing, so its bytes go nowhere unchecked.
            return Routed((), True)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.flavour == FLAVOUR_PX4:
            return self._px4(link, msg, src, links)
        return self._ardupilot(link, msg, src, links)

    def _learn(self, link: object, src: tuple[int, int], per_link_limit: int | None) -> None:
        """Remember that `src` was heard on `link`: up to ARDUPILOT_MAX_ROUTES in all, or
        `per_link_limit` on each link (PX4)."""
        heard_here = 0
        for sysid, compid, heard_on in self.routes:
            if heard_on is link:
                if (sysid, compid) == src:
                    return
                heard_here += 1
        full = (heard_here >= per_link_limit if per_link_limit is not None
                else len(self.routes) >= ARDUPILOT_MAX_ROUTES)
        if src[0] != 0 and not full:
            self.routes.append((src[0], src[1], link))

    # --- ArduPilot -------------------------------------------------------------------------

    def _ardupilot(self, link: object, msg: mavlink.MAVLink_message, src: tuple[int, int],
                   links: Sequence[object]) -> Routed:
        self._learn(link, src, None)
        kind = msg.get_type()
        if kind not in RADIO_MESSAGES:
            self.active.add(channel_of(link))
        if kind in ARDUPILOT_NOT_FORWARDED:
            return Routed((), True)
        if kind == "HEARTBEAT":
            senders = {id(r[2]) for r in self.routes if (r[0], r[1]) == src}
            return Routed(tuple(out for out in links
                                if out is not link and id(out) not in senders
                                and channel_of(out) in self.active), True)
        target_sys, target_comp = targets(msg)
        all_systems, all_components = target_sys == 0, target_comp == 0
        ours = all_systems or target_sys == self.sysid
        if ours and not all_systems and target_comp == AUTOPILOT_COMPONENT:
            return Routed((), True)  # for the autopilot alone
        out: list[object] = []
        for sysid, compid, heard_on in self.routes:
            if heard_on is link or heard_on in out:
                continue
            if all_systems or (target_sys == sysid and (
                    all_components or target_comp == compid or not ours)):
                out.append(heard_on)
        here = ours and (all_components or target_comp == AUTOPILOT_COMPONENT or not out)
        return Routed(tuple(out), here)

    # --- PX4 -------------------------------------------------------------------------------

    def _px4(self, link: object, msg: mavlink.MAVLink_message, src: tuple[int, int],
             links: Sequence[object]) -> Routed:
        self._learn(link, src, PX4_MAX_COMPONENTS)
        target_sys, target_comp = targets(msg)
        here = target_sys in (0, self.sysid) and target_comp in (0, AUTOPILOT_COMPONENT)
        if target_sys == self.sysid and target_comp == AUTOPILOT_COMPONENT:
            return Routed((), here)
        out = tuple(other for other in links
                    if other is not link and self._heard(other, target_sys, target_comp))
        return Routed(out, here)

    def _heard(self, link: object, target_sys: int, target_comp: int) -> bool:
        for sysid, compid, heard_on in self.routes:
            if heard_on is link and (target_sys == 0 or (
                    sysid == target_sys and target_comp in (0, compid))):
                return True
        return False
