"""The port between the companion's runtime and its autopilot.

`Vehicle` is what the runtime needs of an autopilot link; `adapters.mavlink_link.VehicleLink`
is the MAVLink one, and tests may run the runtime against any other object of this shape.
`VehicleClock` estimates the vehicle's clock between positions, so that what must keep its
period in vehicle time (heartbeats, hellos) keeps it while the link is down.
"""

from __future__ import annotations

from collections import deque
from typing import Protocol

from .companion import Command, Telemetry, VehicleStatus


class CommandResult(Protocol):
    @property
    def ok(self) -> bool: ...

    @property
    def text(self) -> str: ...


class Vehicle(Protocol):
    @property
    def status(self) -> VehicleStatus: ...

    def start(self) -> None:
        """Begin connecting in the background; never blocks."""

    async def next_telemetry(self) -> Telemetry:
        """The next position report: every one, in order (none is skipped)."""

    def take_telemetry(self) -> list[Telemetry]:
        """The position reports received and not yet taken by `next_telemetry`."""

    @property
    def vehicle_time_s(self) -> float | None:
        """The vehicle clock of the latest position report received (None before one)."""

    def current_status(self) -> VehicleStatus:
        """The status now, `connected` false once the autopilot has gone quiet."""

    def heartbeat(self) -> None:
        """Announce the companion to the autopilot (dropped while the link is down)."""

    async def execute(self, command: Command) -> CommandResult:
        """Send a command and wait for its outcome (never raises for a refusal)."""

    async def close(self) -> None:
        """Stop at once."""

    def loss_protection(self) -> tuple[bool, str]:
        """Whether the autopilot's link-loss failsafe watches the companion, and why."""

    def configure_loss_failsafe(self) -> list[str]:
        """Set the autopilot up so that it does, where it can; returns what was set."""


class VehicleClock:
    """Vehicle time from the host's monotonic clock: the last (vehicle, host) pair and the
    rate vehicle time ran at over the last `window_s` host seconds (a simulator's speedup;
    1 on an aircraft). Positions arrive in bursts, so the rate comes from the window's ends,
    never from two neighbouring samples."""

    def __init__(self, window_s: float = 10.0, min_span_s: float = 0.5) -> None:
        self.window_s, self.min_span_s = window_s, min_span_s
        self.rate: float | None = None
        self._samples: deque[tuple[float, float]] = deque()

    def observe(self, vehicle_s: float, host_s: float) -> None:
        samples = self._samples
        if samples and vehicle_s < samples[-1][0]:
            samples.clear()  # the vehicle clock went back (a reboot): start over
        samples.append((vehicle_s, host_s))
        while len(samples) > 2 and host_s - samples[1][1] >= self.window_s:
            samples.popleft()
        (v0, h0), (v1, h1) = samples[0], samples[-1]
        if h1 - h0 >= self.min_span_s and v1 > v0:
            self.rate = (v1 - v0) / (h1 - h0)

    def estimate_s(self, host_s: float) -> float | None:
        """Vehicle time now, or None before the rate is known."""
        if not self._samples or self.rate is None:
            return None
        v, h = self._samples[-1]
        return v + (host_s - h) * self.rate

    def tick_wall_s(self) -> float:
        """Host seconds per vehicle second (bounded to [0.02, 1] s): how long to wait for a
        position before acting on the estimate."""
        if self.rate is None:
            return 1.0
        return min(1.0, max(0.02, 1.0 / self.rate))
