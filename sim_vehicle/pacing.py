"""Pacing the simulated clock to its slowest companion (a simulator feature, not an
autopilot's).

A simulator running at speedup S multiplies every wall-clock delay of its clients by S. On a
loaded host a companion that gets the CPU late answers late, and in simulated time its
decisions land seconds after the positions they were made on: the swarm it flies is not the
one it would fly on an aircraft. With pacing on, the simulator asks each client for a
TIMESYNC round trip every `period_s` of simulated time (default `max_lag_s`; autopilots
measure their links the same way) and holds its clock while a client that answers TIMESYNC
has a request outstanding for longer than `max_lag_s` of simulated time. Effective speedup
then drops to what the host can serve, and no client falls far behind.

A client that never answered is not waited for (a ground station that ignores TIMESYNC), nor
is one that has left a request unanswered for `give_up_wall_s` of wall time (a dead or
stopped process must not freeze the simulation); it is waited for again once it answers.
Wall and simulated times come in as arguments: the policy is testable without sleeping.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Hashable
from dataclasses import dataclass, field


@dataclass
class _Client:
    paced: bool = False  # has answered at least once, and not given up on since
    outstanding: deque[tuple[float, float]] = field(default_factory=deque)  # (sim, wall)
    last_sent_s: float = float("-inf")  # simulated time of the last request


class Pacer:
    def __init__(self, max_lag_s: float, period_s: float | None = None,
                 give_up_wall_s: float = 3.0) -> None:
        if not max_lag_s > 0:
            raise ValueError("pacing: max_lag_s must be > 0")
        self.max_lag_s = float(max_lag_s)
        self.period_s = float(period_s) if period_s is not None else self.max_lag_s
        if not self.period_s > 0:
            raise ValueError("pacing: period_s must be > 0")
        self.give_up_wall_s = float(give_up_wall_s)
        self._clients: dict[Hashable, _Client] = {}
        self.given_up: list[Hashable] = []  # clients dropped since the caller last looked

    def due(self, key: Hashable, sim_s: float) -> bool:
        """Whether client `key` should get a TIMESYNC request now."""
        c = self._clients.get(key)
        return c is None or sim_s - c.last_sent_s >= self.period_s - 1e-6

    def sent(self, key: Hashable, sim_s: float, wall_s: float) -> None:
        c = self._clients.setdefault(key, _Client())
        c.outstanding.append((sim_s, wall_s))
        c.last_sent_s = sim_s

    def answered(self, key: Hashable, echoed_sim_s: float) -> bool:
        """A TIMESYNC reply echoing the request sent at `echoed_sim_s`; False when it
        answers nothing we asked (another client's, or a stale echo)."""
        c = self._clients.get(key)
        if c is None or not c.outstanding or echoed_sim_s < c.outstanding[0][0] - 1e-6:
            return False
        while c.outstanding and c.outstanding[0][0] <= echoed_sim_s + 1e-6:
            c.outstanding.popleft()
        c.paced = True
        return True

    def forget(self, key: Hashable) -> None:
        self._clients.pop(key, None)

    def lag_s(self, key: Hashable, sim_s: float) -> float:
        """Simulated seconds the client's oldest unanswered request has waited."""
        c = self._clients.get(key)
        if c is None or not c.outstanding:
            return 0.0
        return sim_s - c.outstanding[0][0]

    def holder(self, sim_s: float, wall_s: float) -> Hashable | None:
        """The client the clock waits for now, or None to run."""
        worst, worst_lag = None, self.max_lag_s
        for key, c in self._clients.items():
            if not (c.paced and c.outstanding):
                continue
            if wall_s - c.outstanding[0][1] >= self.give_up_wall_s:
                c.paced = False  # dead or stopped: until it answers again
                self.given_up.append(key)
                continue
            lag = sim_s - c.outstanding[0][0]
            if lag > worst_lag:
                worst, worst_lag = key, lag
        return worst
