"""The port between the companion's runtime and its autopilot.

`Vehicle` is what the runtime needs of an autopilot link; `adapters.mavlink_link.VehicleLink`
is the MAVLink one, and tests may run the runtime against any other object of this shape.
`VehicleClock` estimates the vehicle's clock between positions, so that what must keep its
period in vehicle time (heartbeats, hellos) keeps it while the link is down.
"""

from __future__ import annotations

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
        """The next position report."""

    def current_status(self) -> VehicleStatus:
        """The status now, `connected` false once the autopilot has gone quiet."""

    def heartbeat(self) -> None:
        """Announce the companion to the autopilot (dropped while the link is down)."""

    async def execute(self, command: Command) -> CommandResult:
        """Send a command and wait for its outcome (never raises for a refusal)."""

    async def close(self) -> None:
        """Stop at once."""


class VehicleClock:
    """Vehicle time from the host's monotonic clock: the last (vehicle, host) pair and the
    rate vehicle time has been running at (a simulator's speedup; 1 on an aircraft)."""

    def __init__(self, smoothing: float = 0.1, max_rate: float = 1000.0) -> None:
        self.smoothing, self.max_rate = smoothing, max_rate
        self.rate: float | None = None
        self._last: tuple[float, float] | None = None

    def observe(self, vehicle_s: float, host_s: float) -> None:
        if self._last is not None:
            dv, dh = vehicle_s - self._last[0], host_s - self._last[1]
            if dv > 0 and dh > 0:
                sample = min(dv / dh, self.max_rate)
                self.rate = sample if self.rate is None else (
                    self.rate + self.smoothing * (sample - self.rate))
        self._last = (vehicle_s, host_s)

    def estimate_s(self, host_s: float) -> float | None:
        """Vehicle time now, or None before two positions were seen."""
        if self._last is None or self.rate is None:
            return None
        return self._last[0] + (host_s - self._last[1]) * self.rate

    def tick_wall_s(self) -> float:
        """Host seconds per vehicle second (bounded to [0.02, 1] s): how long to wait for a
        position before acting on the estimate."""
        if self.rate is None:
            return 1.0
        return min(1.0, max(0.02, 1.0 / self.rate))
