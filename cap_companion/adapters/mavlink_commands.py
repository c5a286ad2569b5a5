"""Commands to an autopilot and their COMMAND_ACKs, for asyncio.

A COMMAND_ACK names only the MAV_CMD it answers, so two commands of one MAV_CMD in flight at
once cannot be told apart. Hence one command in flight per MAV_CMD ("slot"):
  - policy "latest" (repositions, mode changes, speed): a newer command supersedes an older
    one. A queued one that was never sent is dropped; the one in flight is not retried any
    more, but its ACK (or its timeout) is still awaited before the newer one is sent, so
    that ACK cannot be taken for the newer one's. A superseded target is never sent again.
  - policy "all" (message intervals, requests): each is sent in turn.
Each attempt waits `ack_timeout_s` of wall time (the round trip does not scale with a
simulator's speedup); a MAV_RESULT_IN_PROGRESS ACK extends the wait up to
`in_progress_timeout_s`. After `attempts` sends without an ACK the command has failed.
Every command ends in exactly one `CommandOutcome`.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from ..companion import Command

# pymavlink's dialect predates the newer results (a real PX4 answers 9 to a reposition in
# an unsupported frame).
RESULT_NAMES = {value: entry.name for value, entry in mavlink.enums["MAV_RESULT"].items()
                if not entry.name.endswith("ENUM_END")} | {
    9: "MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME", 10: "MAV_RESULT_COMMAND_INT_ONLY",
    11: "MAV_RESULT_COMMAND_LONG_ONLY"}


@dataclass
class CommandOutcome:
    command: Command
    mav_command: int
    result: int | None  # MAV_RESULT; None when no final ACK came
    attempts: int
    latency_s: float = 0.0  # wall time from the first send to the final ACK
    superseded: bool = False  # a newer command of the same MAV_CMD took its place
    sent: bool = True

    @property
    def ok(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED

    @property
    def text(self) -> str:
        if not self.sent:
            return "superseded before it was sent"
        if self.result is None:
            tail = " (superseded)" if self.superseded else ""
            return f"no COMMAND_ACK after {self.attempts} attempts{tail}"
        return RESULT_NAMES.get(self.result, str(self.result))


@dataclass
class _Pending:
    command: Command
    mav_command: int
    send: Callable[[int], bool]  # attempt number (0-based) -> written to the link
    done: asyncio.Future
    superseded: bool = False
    attempts: int = 0
    first_sent_s: float = 0.0


@dataclass
class _Slot:
    in_flight: _Pending | None = None
    queue: deque[_Pending] = field(default_factory=deque)
    ack: asyncio.Future | None = None
    in_progress: bool = False


class CommandChannel:
    def __init__(self, *, ack_timeout_s: float = 1.0, attempts: int = 3,
                 in_progress_timeout_s: float = 10.0,
                 on_outcome: Callable[[CommandOutcome], None] | None = None) -> None:
        if not (ack_timeout_s > 0 and attempts >= 1):
            raise ValueError("ack_timeout_s must be > 0 and attempts >= 1")
        self.ack_timeout_s, self.attempts = ack_timeout_s, attempts
        self.in_progress_timeout_s = in_progress_timeout_s
        self.on_outcome = on_outcome
        self._slots: dict[int, _Slot] = {}
        self._tasks: set[asyncio.Task] = set()
        self.counts = {"sent": 0, "acked": 0, "unanswered": 0, "superseded": 0,
                       "stray_acks": 0}

    async def submit(self, command: Command, mav_command: int,
                     send: Callable[[int], bool], policy: str = "latest") -> CommandOutcome:
        """Queue a command and wait for its outcome."""
        loop = asyncio.get_running_loop()
        item = _Pending(command, mav_command, send, loop.create_future())
        slot = self._slots.setdefault(mav_command, _Slot())
        if policy == "latest":
            while slot.queue:
                self._finish(slot.queue.popleft(), None, superseded=True, sent=False)
            if slot.in_flight is not None:
                slot.in_flight.superseded = True
        slot.queue.append(item)
        if slot.in_flight is None:
            self._start(mav_command, slot)
        return await asyncio.shield(item.done)

    def _start(self, mav_command: int, slot: _Slot) -> None:
        task = asyncio.get_running_loop().create_task(self._drain(mav_command, slot))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _drain(self, mav_command: int, slot: _Slot) -> None:
        loop = asyncio.get_running_loop()
        while slot.queue:
            item = slot.in_flight = slot.queue.popleft()
            result = None
            while item.attempts < self.attempts and not (item.superseded and item.attempts):
                slot.ack = loop.create_future()
                slot.in_progress = False
                if item.send(item.attempts):
                    self.counts["sent"] += 1
                if item.attempts == 0:
                    item.first_sent_s = time.monotonic()
                item.attempts += 1
                result = await self._wait_ack(slot)
                if result is not None:
                    break
            slot.ack = None
            slot.in_flight = None
            self._finish(item, result, superseded=item.superseded)

    async def _wait_ack(self, slot: _Slot) -> int | None:
        deadline = time.monotonic() + self.ack_timeout_s
        while True:
            try:
                result = await asyncio.wait_for(asyncio.shield(slot.ack),
                                                max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                return None
            if result != mavlink.MAV_RESULT_IN_PROGRESS:
                return result
            # Still working on it: wait for the final ACK, without resending.
            slot.ack = asyncio.get_running_loop().create_future()
            if not slot.in_progress:
                slot.in_progress = True
                deadline = time.monotonic() + self.in_progress_timeout_s

    def awaiting(self, mav_command: int) -> Command | None:
        """The command whose ACK the slot of `mav_command` waits for (None: none)."""
        slot = self._slots.get(mav_command)
        if slot is None or slot.ack is None or slot.ack.done() or slot.in_flight is None:
            return None
        return slot.in_flight.command

    def on_ack(self, mav_command: int, result: int) -> bool:
        """A COMMAND_ACK from the autopilot; False when nothing of that MAV_CMD waits."""
        slot = self._slots.get(mav_command)
        if slot is None or slot.ack is None or slot.ack.done():
            self.counts["stray_acks"] += 1
            return False
        slot.ack.set_result(int(result))
        return True

    def _finish(self, item: _Pending, result: int | None, *, superseded: bool,
                sent: bool = True) -> None:
        latency = time.monotonic() - item.first_sent_s if result is not None else 0.0
        outcome = CommandOutcome(item.command, item.mav_command, result, item.attempts,
                                 latency_s=latency, superseded=superseded, sent=sent)
        if superseded:
            self.counts["superseded"] += 1
        elif result is None:
            self.counts["unanswered"] += 1
        else:
            self.counts["acked"] += 1
        if self.on_outcome is not None:
            self.on_outcome(outcome)
        if not item.done.done():
            item.done.set_result(outcome)

    def cancel_all(self) -> None:
        for task in list(self._tasks):
            task.cancel()
