"""The companion's `--mavlink` URL, checked at start-up (mavlink_transport.py opens it).

pymavlink's own connection guesses from the string's shape and fails late or misleadingly:
`tcp:HOST:notaport` raises a bare int() error, `/dev/ttyUSB0:57600` (a colon for the comma)
is opened as a UDP socket bound to host "/dev/ttyUSB0" and fails as a name lookup, which
looks like an unreachable autopilot and is retried, and `HOST:PORT` without a scheme
silently becomes a UDP listener. Parsing here names the problem at start-up instead.

Accepted forms:
  tcp:HOST:PORT       TCP client (ArduPilot SITL, sim-vehicle)
  tcpin:HOST:PORT     TCP server, waits for the autopilot (or a router) to connect
  udpin:HOST:PORT     UDP, bind and answer whoever sends (MAVProxy `--out udp:...` target)
  udpout:HOST:PORT    UDP, send to HOST:PORT (a router listening with `--out udpin:...`)
  udp:HOST:PORT       as pymavlink reads it for a reader: the same as udpin
  /dev/DEVICE[,BAUD]  serial port (Linux, macOS), baud 115200 when not given
  COMn[,BAUD]         serial port (Windows)
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

Kind = Literal["tcp", "tcpin", "udpin", "udpout", "serial"]

DEFAULT_BAUD = 115200  # pymavlink's default, also ArduPilot's SERIAL0 default
_NETWORK_SCHEMES: dict[str, Kind] = {
    "tcp": "tcp", "tcpin": "tcpin", "udpin": "udpin", "udpout": "udpout",
    # pymavlink opens a bare udp: with input=True, i.e. a bound listener.
    "udp": "udpin",
}
_WINDOWS_PORT = re.compile(r"COM[0-9]+", re.IGNORECASE)
_DIGITS = re.compile(r"[0-9]+")  # ASCII only: str.isdigit() also takes other scripts' digits
_FORMS = "tcp:HOST:PORT, tcpin:HOST:PORT, udpin:HOST:PORT, udpout:HOST:PORT, /dev/...[,BAUD]" \
    " or COMn[,BAUD]"


@dataclass(frozen=True)
class MavlinkUrl:
    """A parsed link address. Network kinds have host and port; serial has device and baud."""

    kind: Kind
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def parse_mavlink_url(url: str) -> MavlinkUrl:
    """Parse a `--mavlink` URL; a ValueError names what is wrong with it."""
    text = url.strip()
    if not text:
        raise ValueError("empty MAVLink URL; expected " + _FORMS)
    if text.startswith("/dev/") or _WINDOWS_PORT.fullmatch(text.split(",")[0]):
        return _parse_serial(text)
    scheme, sep, rest = text.partition(":")
    if not sep:
        raise ValueError(f"{url!r} is neither a network URL nor a serial device; expected "
                         + _FORMS)
    kind = _NETWORK_SCHEMES.get(scheme.lower())
    if kind is None:
        if scheme and _DIGITS.fullmatch(rest):
            raise ValueError(f"{url!r} has no scheme: write udpin:{text} or tcp:{text}")
        raise ValueError(f"unknown scheme {scheme!r} in {url!r}; expected " + _FORMS)
    return _parse_network(url, kind, scheme, rest)


def _parse_network(url: str, kind: Kind, scheme: str, rest: str) -> MavlinkUrl:
    parts = rest.split(":")
    if len(parts) != 2:
        # pymavlink splits on every colon, so IPv6 literals cannot be given either.
        raise ValueError(f"{url!r}: expected {scheme}:HOST:PORT")
    host, port_text = (p.strip() for p in parts)
    if not host:
        raise ValueError(f"{url!r}: no host before the port")
    if any(c.isspace() for c in host):
        raise ValueError(f"{url!r}: host {host!r} contains white space")
    if not _DIGITS.fullmatch(port_text):
        raise ValueError(f"{url!r}: port {port_text!r} is not a number")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise ValueError(f"{url!r}: port {port} is outside 1..65535")
    return MavlinkUrl(kind, host=host, port=port)


def _parse_serial(url: str) -> MavlinkUrl:
    parts = url.split(",")
    if len(parts) > 2:
        raise ValueError(f"{url!r}: expected DEVICE[,BAUD], got {len(parts)} comma-separated "
                         "parts")
    device = parts[0].strip()
    if ":" in device:
        raise ValueError(f"{url!r}: serial device {device!r} contains ':'; the baud rate "
                         "follows a comma (DEVICE,BAUD)")
    if device in ("/dev/", "/dev"):
        raise ValueError(f"{url!r}: no device name after /dev/")
    baud = DEFAULT_BAUD
    if len(parts) == 2:
        baud_text = parts[1].strip()
        if not _DIGITS.fullmatch(baud_text):
            raise ValueError(f"{url!r}: baud {baud_text!r} is not a number")
        baud = int(baud_text)
        if baud <= 0:
            raise ValueError(f"{url!r}: baud must be positive, got {baud}")
    return MavlinkUrl("serial", device=device, baud=baud)
