"""Simulated radio between UAVs: range, loss and delay. Pure; used only in simulation.

On loopback every hello reaches every companion, so a receiver applies this model to decide
whether the hello would have reached it over a real radio. It mirrors the batch simulator
(cap_companion/batch/world.py) exactly: a hello is delivered when the sender is within Tx of
the receiver (true positions, inclusive, squared distances as the batch compares them) and
the keyed loss draw of (sender, receiver, seq) is at least the loss probability. Live and batch
therefore lose the same hellos. On real radios `enabled=False` delivers everything.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from .core import radio as core_radio
from .hello import Hello

T = TypeVar("T")


def loss_draw(run_key: np.uint64 | int, sender_id: int, receiver_id: int, n_uavs: int,
              seq: int) -> float:
    """The batch's uniform [0, 1) loss draw for hello `seq` of `sender_id` at `receiver_id`."""
    if not (0 <= sender_id < n_uavs and 0 <= receiver_id < n_uavs):
        raise ValueError(
            f"sender_id {sender_id} and receiver_id {receiver_id} must be in [0, {n_uavs})")
    return float(core_radio.loss_draws(np.uint64(run_key), sender_id, receiver_id, n_uavs, seq))


@dataclass(frozen=True)
class RadioModel:
    """Range `tx_m`, independent loss with `loss_probability`, fixed delay `delay_s`."""

    tx_m: float = 1000.0
    loss_probability: float = 0.0
    delay_s: float = 0.0
    enabled: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tx_m) and self.tx_m > 0):
            raise ValueError(f"radio.tx_m must be a finite number > 0, got {self.tx_m}")
        if not 0.0 <= self.loss_probability <= 1.0:
            raise ValueError(
                f"radio.loss_probability must be in [0, 1], got {self.loss_probability}")
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            raise ValueError(f"radio.delay_s must be a finite number >= 0, got {self.delay_s}")

    def in_range(self, receiver_pos_enu_m: tuple[float, float] | np.ndarray,
                 sender_pos_enu_m: tuple[float, float] | np.ndarray) -> bool:
        """Within Tx, inclusive: the batch simulator's rule (core.radio.in_range)."""
        return core_radio.in_range(receiver_pos_enu_m, sender_pos_enu_m, self.tx_m)

    def deliver(self, receiver_pos_enu_m: tuple[float, float] | np.ndarray, hello: Hello,
                draw_u: float) -> bool:
        """Whether `hello` reaches a receiver at `receiver_pos_enu_m`.

        In simulation the advertised position is the sender's true position. `draw_u` is the
        keyed uniform draw of this (sender, receiver, seq), see `loss_draw`; the hello is lost
        when draw_u < loss_probability (so probability 0 never loses one).
        """
        if not self.enabled:
            return True
        if not self.in_range(receiver_pos_enu_m, hello.pos_enu_m):
            return False
        return bool(core_radio.survives(draw_u, self.loss_probability))

    def arrival_s(self, t_rx_s: float) -> float:
        """When a hello heard at `t_rx_s` is handed on (immediately when disabled)."""
        return t_rx_s + self.delay_s if self.enabled else t_rx_s


class DelayLine(Generic[T]):
    """Items held until their arrival time; released in arrival order, ties in push order."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, T]] = []
        self._order = itertools.count()

    def push(self, hello: T, t_arrival_s: float) -> None:
        if not math.isfinite(t_arrival_s):
            raise ValueError(f"t_arrival_s must be finite, got {t_arrival_s}")
        heapq.heappush(self._heap, (float(t_arrival_s), next(self._order), hello))

    def pop_due(self, now_s: float) -> list[T]:
        """Every item with arrival time <= now_s, removed from the line."""
        out = []
        while self._heap and self._heap[0][0] <= now_s:
            out.append(heapq.heappop(self._heap)[2])
        return out

    def next_due_s(self) -> float | None:
        """Arrival time of the next item, or None when empty."""
        return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        return len(self._heap)
