"""What the autopilot answers and reports: MAV_RESULT / MAV_SEVERITY / MAV_LANDED_STATE
numbering, a command's `Outcome` and the `Event`s the adapter turns into STATUSTEXT and logs."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum


class Landed(IntEnum):
    """MAV_LANDED_STATE numbering."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3


class Result(IntEnum):
    """MAV_RESULT numbering."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    # MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME (newer than some pymavlink dialects, which
    # still call 9 ENUM_END): PX4's answer to a location command in a frame it refuses.
    UNSUPPORTED_MAV_FRAME = 9


class Severity(IntEnum):
    """MAV_SEVERITY numbering."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(frozen=True)
class Outcome:
    result: Result
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.result == Result.ACCEPTED


ACCEPTED = Outcome(Result.ACCEPTED)


@dataclass(frozen=True)
class Event:
    """Something that happened to one vehicle; `statustext` ones are worth a STATUSTEXT."""

    t_s: float
    vehicle: int
    kind: str
    text: str
    severity: Severity = Severity.INFO
    statustext: bool = True
    data: dict = field(default_factory=dict)
