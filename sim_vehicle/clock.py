"""The one simulated clock of a simulator process.

Physics advances in fixed steps of simulated time and never skips one. The clock is paced so
that simulated time runs `speedup` times faster than the wall clock; a short stall (a busy
moment, a garbage collection) is caught up by running steps back to back, but when the host
falls further behind than `catchup_wall_s` the pacing is re-anchored: the clock slows down
instead of bursting, and the simulated time that could not be delivered is added to `lag_s`.
Wall times come in as arguments, so the pacing is testable without sleeping.

A clock made `waiting` stands at zero until start(): ArduPilot SITL's SERIAL0 is "tcp:0:wait"
by default, so a real SITL does not boot until a client has connected, and that client sees
every boot state from the first.
"""

from __future__ import annotations


class SimClock:
    def __init__(self, step_s: float, speedup: float, wall_now_s: float,
                 catchup_wall_s: float = 0.1, waiting: bool = False) -> None:
        if not step_s > 0:
            raise ValueError("clock step must be positive")
        if not speedup > 0:
            raise ValueError("speedup must be positive")
        self.step_s = float(step_s)
        self.speedup = float(speedup)
        self.catchup_wall_s = float(catchup_wall_s)
        self.steps = 0
        self.lost_s = 0.0  # simulated seconds given up by re-anchoring
        self.wall_start_s = wall_now_s
        self._anchor_wall_s = wall_now_s
        self._anchor_t_s = 0.0
        self.held_wall_s = 0.0  # wall seconds the clock stood still for a client (pacing)
        self._held_since: float | None = None
        self.waiting = waiting

    def start(self, wall_now_s: float) -> None:
        """Begin simulated time now (a clock made `waiting`); the wait is no lag."""
        if not self.waiting:
            return
        self.waiting = False
        self.wall_start_s = self._anchor_wall_s = wall_now_s
        self._anchor_t_s = self.t_s

    @property
    def held(self) -> bool:
        return self._held_since is not None

    def hold(self, wall_now_s: float) -> None:
        """Stop simulated time (pacing: a client is too far behind) until release()."""
        if self._held_since is None:
            self._held_since = wall_now_s

    def release(self, wall_now_s: float) -> None:
        """Run again at the speedup from now: the held time is neither lag nor caught up."""
        if self._held_since is None:
            return
        self.held_wall_s += max(0.0, wall_now_s - self._held_since)
        self._held_since = None
        self._anchor_t_s = self.t_s
        self._anchor_wall_s = wall_now_s

    @property
    def t_s(self) -> float:
        """Simulated seconds since the start (exact multiple of the step)."""
        return self.steps * self.step_s

    def next_due_wall_s(self) -> float:
        return self._anchor_wall_s + (self.t_s + self.step_s - self._anchor_t_s) / self.speedup

    def due(self, wall_now_s: float) -> bool:
        return (not self.waiting and self._held_since is None
                and wall_now_s >= self.next_due_wall_s())

    def wait_s(self, wall_now_s: float) -> float:
        if self.waiting:
            return 0.05  # a connection ends the wait; the selector wakes for it anyway
        if self._held_since is not None:
            return 0.005  # look at the sockets again soon: the answer releases the clock
        return max(0.0, self.next_due_wall_s() - wall_now_s)

    def advance(self, wall_now_s: float) -> None:
        """Count one step as done at wall time `wall_now_s`."""
        self.steps += 1
        behind_wall_s = wall_now_s - self.next_due_wall_s()
        if behind_wall_s > self.catchup_wall_s:
            # Give up on what cannot be caught up: pace from here on.
            self.lost_s += behind_wall_s * self.speedup
            self._anchor_wall_s = wall_now_s - self.step_s / self.speedup
            self._anchor_t_s = self.t_s

    def lag_s(self, wall_now_s: float) -> float:
        """Simulated seconds behind an ideal clock running `speedup` x wall time (held
        time is not lag: the clock waited on purpose)."""
        if self.waiting:
            return 0.0
        if self._held_since is not None:
            wall_now_s = self._held_since
        ideal = self._anchor_t_s + (wall_now_s - self._anchor_wall_s) * self.speedup
        return self.lost_s + max(0.0, ideal - self.t_s - self.step_s)

    def set_speedup(self, speedup: float, wall_now_s: float) -> None:
        if not speedup > 0:
            raise ValueError("speedup must be positive")
        # Re-anchor at the present so the new rate applies from now on, without a jump.
        self._anchor_t_s = self.t_s
        self._anchor_wall_s = min(wall_now_s, self.next_due_wall_s() - self.step_s / self.speedup)
        self.speedup = float(speedup)
