"""The batch world's physics steps as one compiled loop, between metric samples.

`World.step` takes one step in Python, calling a compiled kernel for each part of it; at 300
UAVs per worker the calls and the Python around them cost about a fifth of a run. Where the
configuration allows (`World.compiled_refusal`), `World.run` instead hands whole stretches
of steps to `run_steps`, which calls the same kernels in the same order: `Agents.tick_at`,
`decide_at` and `move_at`, `Flight`'s kernel and the coverage count. Python keeps the
metric samples (NCC, ANC and base-station connectivity), every metric period. A test holds
the two paths to the same results, bit for bit.
"""

from __future__ import annotations

import math

import numba

from cap_companion.core.agent import decide_at, move_at, tick_at
from cap_companion.core.metrics import enter_rows_at

from .flight import fly_step


@numba.njit(cache=True, boundscheck=False, nogil=True)
def run_steps(k_from, k_to, fly_first, n_steps, dt_s, per_tick, tick_index, tx_m, pos, vel,
              course, speed, agent_args, fly_args, coverage_args, run_of, hellos_sent,
              hellos_delivered) -> int:
    """`World.step`'s two halves, shifted by one, for k = k_from..k_to-1: each k flies step
    k-1 (vehicles, cell entries and coverage; not the first k unless `fly_first`), then
    takes step k up to its metric sample (the tick when due, then the decisions; only
    while k < n_steps). So a stretch ends where `World.step` samples, and k = n_steps only
    flies the last step. Returns (the tick count reached, the k it stopped at): k_to, or
    the k whose flight left a position that is not finite, before anything used it (the
    caller refuses it, as Agents.move does on the other path)."""
    collision, exchange, kind, cap, cacoc2, move = agent_args
    for k in range(k_from, k_to):
        if k > k_from or fly_first:
            t_s = (k - 1) * dt_s
            fly_step(fly_args)
            for b in range(pos.shape[0]):
                if not (math.isfinite(pos[b, 0]) and math.isfinite(pos[b, 1])):
                    return tick_index, k
            entered = move_at(pos, move)
            if entered.shape[0]:
                enter_rows_at(entered, t_s + dt_s, coverage_args)
        if k < n_steps:
            t_s = k * dt_s
            if k % per_tick == 0:
                senders, delivered = tick_at(t_s, tick_index, pos, vel, course, speed, tx_m,
                                             collision, exchange)
                tick_index += 1
                for i in range(senders.shape[0]):
                    run = run_of[senders[i]]
                    hellos_sent[run] += 1
                    hellos_delivered[run] += delivered[i]
            decide_at(t_s, pos, course, kind, cap, cacoc2)
    return tick_index, k_to
