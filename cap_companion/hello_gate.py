"""What a receiver accepts from a sender, beyond what the codec checks: freshness, identity
and bounds on map patches. Pure (time comes in as arguments), used by the live companion's
receive path; the batch simulator's hellos never pass through it.

Two steps per datagram (docs/hello.md, "The hello gate"):
  screen(header, now_s)  on the *unauthenticated* header, constant work: run epoch, sender id,
                         patch shape, clock-skew window, replay, and a per-sender budget of
                         datagrams that get authenticated. It can only drop a datagram; it
                         changes no state but the budget.
  admit(hello, now_s)    on the authenticated, decoded hello: replay again, the patch centred
                         on the sender's own cell, at most a few saturated cells, a plausible
                         speed since the sender's last hello, and a per-sender rate. Only an
                         admitted hello updates the sender's state, so a forgery cannot move
                         the state that later genuine hellos are judged by.

Replay rules per sender: within one sender session (random per companion start) the seq must
grow; a new session is accepted only with a time later than the newest hello accepted from
that sender (a restarted companion rejoins at once, an old session's hello never comes back).
A hello of another run has another epoch.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from .hello import Hello, HelloHeader

# Refusals of the gate, in the order checked (the codec's own reasons are hello.REASONS).
SCREEN_REASONS = ("no_epoch", "wrong_epoch", "unknown_sender", "wrong_patch", "future",
                  "stale", "replayed", "verify_budget")
# Not suspicious: a hello older than the window is what a receiver that fell behind its
# vehicle (a loaded host) reads from its socket; it is counted apart.
LATE = "stale"
ADMIT_REASONS = ("replayed", "patch_off_center", "too_fast", "rate_limited")
GATE_REASONS = tuple(dict.fromkeys(SCREEN_REASONS + ADMIT_REASONS))


def epoch_of(run_id: str) -> int:
    """The run epoch (u64) every hello of run `run_id` carries: the first 8 bytes of
    BLAKE2b(run id), so every companion of a run derives the same one without talking."""
    if not isinstance(run_id, str) or not run_id:
        raise ValueError("run_id must be a non-empty string")
    return int.from_bytes(hashlib.blake2b(run_id.encode("utf-8"), digest_size=8).digest(),
                          "little")


@dataclass(frozen=True)
class HelloGuardParams:
    """The gate's bounds (YAML `hello_guard:`). Times are the receiver's vehicle clock."""

    # Clock-skew window: a hello stamped more than this ahead of the receiver's clock is
    # refused (a forged far-future stamp would otherwise freeze the sender's table entry).
    max_future_s: float = 5.0
    # ... and one older than this: no use to anybody (the neighbour timeout is 6 s).
    max_age_s: float = 20.0
    # Admitted hellos per sender per hello period (the genuine rate is 1), with this burst.
    rate_per_period: float = 1.5
    burst: float = 3.0
    # Datagrams claiming one sender that are authenticated per hello period at most (of the
    # claimed time, and again of the receiver's): a flood costs bounded work before
    # authentication.
    verify_per_period: int = 8
    # A patch with more than this many cells at or above `saturated_level` (a fresh deposit
    # is 1 and evaporation takes ~8 s to 0.95) is not merged; the hello's table entry still
    # is. 144 all-ones patches saturated a map. Genuine 5 x 5 patches reach 24 of 25 such
    # cells while a 20-UAV swarm leaves its start (0.4 % of them in the first 2 minutes;
    # 25 with 40 UAVs), so the bound cannot refuse a whole hello: that dropped the table
    # entries of neighbours close by, where collision avoidance needs them.
    max_saturated_cells: int = 12
    saturated_level: float = 0.95
    # The fastest a sender may move between two of its hellos, with a slack: a sender that
    # caught up after a stall stamps its hellos with the pheromone steps' times but the
    # newest position (measured: 196 m in 0.35 s of stamps at speedup 10).
    max_speed_m_s: float = 100.0
    position_slack_s: float = 10.0
    # At most one logged security event per refusal reason per this many seconds (all are
    # counted).
    event_period_s: float = 10.0

    def __post_init__(self) -> None:
        for name in ("max_future_s", "max_age_s", "rate_per_period", "burst",
                     "saturated_level", "max_speed_m_s", "position_slack_s", "event_period_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"hello_guard.{name} must be a finite number > 0, got "
                                 f"{value!r}")
        if self.burst < 1:
            raise ValueError("hello_guard.burst must be >= 1")
        for name in ("verify_per_period", "max_saturated_cells"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"hello_guard.{name} must be an integer >= 1, got {value!r}")


@dataclass
class _Sender:
    session: int
    seq: int
    t_s: float
    pos_enu_m: tuple[float, float]
    tokens: float
    refill_now_s: float  # receiver clock of the last refill
    refill_t_s: float  # sender clock of the last refill
    budget_window: int = -1
    budget_used: int = 0


class HelloGate:
    """The gate of one receiver; `own_id` and unknown ids never pass."""

    def __init__(self, params: HelloGuardParams, *, epoch: int, n_uavs: int, own_id: int,
                 patch_shape: tuple[int, int], period_s: float, cell_size_m: float) -> None:
        self.params, self.epoch, self.n_uavs, self.own_id = params, epoch, n_uavs, own_id
        self.patch_shape, self.period_s, self.cell_size_m = patch_shape, period_s, cell_size_m
        self._senders: dict[int, _Sender] = {}
        # sender -> {("t" | "now", hello period of that clock): datagrams authenticated}
        self._budget: dict[int, dict[tuple[str, int], int]] = {}

    def _replayed(self, st: _Sender | None, session: int, seq: int, t_s: float) -> bool:
        if st is None:
            return False
        if session == st.session:
            return seq <= st.seq
        return t_s <= st.t_s

    def screen(self, head: HelloHeader, now_s: float) -> str | None:
        """None to go on (authenticate, decode), else the reason to drop it unread."""
        p = self.params
        if head.epoch is None:
            return "no_epoch"
        if head.epoch != self.epoch:
            return "wrong_epoch"
        if not 0 <= head.uav_id < self.n_uavs or head.uav_id == self.own_id:
            return "unknown_sender"
        if head.patch_shape != self.patch_shape:
            return "wrong_patch"
        if head.t_s > now_s + p.max_future_s:
            return "future"
        if head.t_s < now_s - p.max_age_s:
            return "stale"
        if self._replayed(self._senders.get(head.uav_id), head.session, head.seq, head.t_s):
            return "replayed"
        # The budget is per hello period, counted on either clock: the claimed time's (a
        # receiver that stalled and reads a backlog still authenticates every genuine
        # hello) or the receiver's (a coasting sender repeats its time, one hello per
        # period). A forger gets at most twice the budget per period of each, bounded work.
        budget = self._budget.setdefault(head.uav_id, {})
        claimed = ("t", math.floor(head.t_s / self.period_s))
        mine = ("now", math.floor(now_s / self.period_s))
        for key in (claimed, mine):
            if budget.get(key, 0) < p.verify_per_period:
                budget[key] = budget.get(key, 0) + 1
                break
        else:
            return "verify_budget"
        if len(budget) > 2 * (p.max_age_s + p.max_future_s) / self.period_s + 8:
            oldest = math.floor((now_s - p.max_age_s) / self.period_s)
            for key in [k for k in budget if k[1] < oldest]:
                del budget[key]
        return None

    def patch_saturated(self, hello: Hello) -> bool:
        """Whether `hello`'s patch holds more fresh cells than the bound: admitted, its
        table entry is stored but its patch is not merged."""
        p = self.params
        # A whole map holds every UAV's trail: the bound scales with the swarm.
        limit = p.max_saturated_cells * (self.n_uavs if hello.whole_map else 1)
        return int(np.count_nonzero(hello.patch >= p.saturated_level)) > limit

    def admit(self, hello: Hello, now_s: float) -> str | None:
        """None when `hello` (authenticated, decoded) is admitted: the sender's state moves
        on. Otherwise the reason, and nothing changes."""
        p = self.params
        st = self._senders.get(hello.uav_id)
        if self._replayed(st, hello.session, hello.seq, hello.t_s):
            return "replayed"
        if not hello.whole_map:
            cell = tuple(int(v) for v in np.floor(np.asarray(hello.pos_enu_m)
                                                  / self.cell_size_m))
            if cell != hello.patch_center:
                return "patch_off_center"
        if st is not None:
            dt = max(hello.t_s - st.t_s, 0.0)
            moved = math.dist(hello.pos_enu_m, st.pos_enu_m)
            if moved > p.max_speed_m_s * (dt + p.position_slack_s) + self.cell_size_m:
                return "too_fast"
            # Refill by whichever clock moved more: a coasting sender repeats its time, a
            # stalled receiver its clock; both genuine cases refill.
            elapsed = max(now_s - st.refill_now_s, hello.t_s - st.refill_t_s, 0.0)
            tokens = min(p.burst, st.tokens + elapsed * p.rate_per_period / self.period_s)
            if tokens < 1.0:
                return "rate_limited"
            st.session, st.seq, st.t_s, st.pos_enu_m = (hello.session, hello.seq, hello.t_s,
                                                        hello.pos_enu_m)
            st.tokens, st.refill_now_s, st.refill_t_s = tokens - 1.0, now_s, hello.t_s
            return None
        self._senders[hello.uav_id] = _Sender(hello.session, hello.seq, hello.t_s,
                                              hello.pos_enu_m, p.burst - 1.0, now_s,
                                              hello.t_s)
        return None


@dataclass
class SecurityLog:
    """Counts of suspicious traffic by reason, and which of them to log: the first of each
    reason, then at most one per `period_s` (with how many were not logged since)."""

    period_s: float = 10.0
    counts: dict[str, int] = field(default_factory=dict)
    _last_logged: dict[str, float] = field(default_factory=dict)
    _unlogged: dict[str, int] = field(default_factory=dict)

    def note(self, reason: str, now_s: float) -> int | None:
        """Count one; the number of earlier ones not logged when this one is to be logged,
        else None."""
        self.counts[reason] = self.counts.get(reason, 0) + 1
        last = self._last_logged.get(reason)
        if last is not None and now_s - last < self.period_s:
            self._unlogged[reason] = self._unlogged.get(reason, 0) + 1
            return None
        self._last_logged[reason] = now_s
        return self._unlogged.pop(reason, 0)

    @property
    def total(self) -> int:
        return sum(self.counts.values())
