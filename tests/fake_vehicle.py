"""A `Vehicle` with no autopilot behind it: a point that flies at the swarm's speed to its
last GUIDED target and circles it at its loiter radius, on its own clock running `speedup`
times real time. It answers every command at once and reports what a fixed-wing ArduPilot
would. For running the companion's runtime without MAVLink (the real link is tested against
real sim-vehicle processes)."""

from __future__ import annotations

import asyncio
import dataclasses
import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cap_companion.adapters.mavlink_commands import CommandOutcome
from cap_companion.companion import Command, Telemetry, VehicleStatus


class FakeVehicle:
    def __init__(self, on_frame, on_outcome, on_event, *, speedup: float = 50.0,
                 speed_m_s: float = 20.0, start_enu_m: tuple[float, float] = (3000.0, 300.0),
                 loiter_radius_m: float = 80.0, rate_hz: float = 2.0) -> None:
        self.on_outcome = on_outcome
        self.speedup, self.speed_m_s, self.rate_hz = speedup, speed_m_s, rate_hz
        self.pos = list(start_enu_m)
        self.alt_m, self.t_s = 0.0, 0.0
        self.heading_rad = 0.0
        self.target: tuple[float, float] | None = None
        self.loiter_radius_m = loiter_radius_m
        self._status = VehicleStatus(connected=True, mode="MANUAL", prearm_ok=True,
                                     loiter_radius_m=loiter_radius_m)
        self._event = asyncio.Event()
        self._task: asyncio.Task | None = None
        self.heartbeats: list[float] = []  # vehicle time of each companion HEARTBEAT
        self.commands: list[Command] = []

    @property
    def status(self) -> VehicleStatus:
        return self._status

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._fly())

    async def _fly(self) -> None:
        dt = 1.0 / self.rate_hz
        while True:
            await asyncio.sleep(dt / self.speedup)
            self.t_s += dt
            self._step(dt)
            self._event.set()

    def _step(self, dt: float) -> None:
        st = self._status
        if not st.armed:
            return
        if st.mode == "TAKEOFF":
            self.alt_m = min(50.0, self.alt_m + 5.0 * dt)
        elif st.mode == "GUIDED" and self.target is not None:
            dx, dy = self.target[0] - self.pos[0], self.target[1] - self.pos[1]
            d = math.hypot(dx, dy)
            bearing = math.atan2(dx, dy)
            # Straight at the target, then round it on the loiter circle.
            self.heading_rad = bearing if d > self.loiter_radius_m else bearing + math.pi / 2
            self.alt_m = 100.0
        self.pos[0] += self.speed_m_s * math.sin(self.heading_rad) * dt
        self.pos[1] += self.speed_m_s * math.cos(self.heading_rad) * dt

    async def next_telemetry(self) -> Telemetry:
        self._event.clear()
        await self._event.wait()
        v = self.speed_m_s if self._status.armed else 0.0
        return Telemetry(self.t_s, (self.pos[0], self.pos[1]), self.alt_m,
                         (v * math.sin(self.heading_rad), v * math.cos(self.heading_rad)))

    def take_telemetry(self) -> list[Telemetry]:
        return []  # each position is made when asked for

    @property
    def vehicle_time_s(self) -> float | None:
        return self.t_s

    def current_status(self) -> VehicleStatus:
        return self._status

    def heartbeat(self) -> None:
        self.heartbeats.append(self.t_s)

    async def execute(self, command: Command) -> CommandOutcome:
        self.commands.append(command)
        st = self._status
        if command.kind == "set_mode":
            self._status = dataclasses.replace(st, mode=command.mode)
        elif command.kind == "arm":
            self._status = dataclasses.replace(st, armed=True)
        elif command.kind == "goto":
            self.target = command.target_enu_m
        outcome = CommandOutcome(command, 0, mavlink.MAV_RESULT_ACCEPTED, 1)
        self.on_outcome(outcome)
        return outcome

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()

    def loss_protection(self) -> tuple[bool, str]:
        return False, "a fake vehicle has no failsafe"

    def configure_loss_failsafe(self) -> list[str]:
        return []


def fly_runtime_to_end(make_runtime: Callable[[], Any]) -> int:
    """Run the CompanionRuntime `make_runtime()` builds (inside the event loop) until its
    companion is in RTL or DONE, then stop it as SIGTERM would; its exit code."""
    async def main() -> int:
        stop = asyncio.Event()
        runtime = make_runtime()
        task = asyncio.create_task(runtime.run(stop))
        while runtime.companion.phase not in ("RTL", "DONE"):
            await asyncio.sleep(0.05)
        stop.set()
        return await asyncio.wait_for(task, 5)

    return asyncio.run(main())
