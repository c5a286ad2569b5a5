"""The time base of every MCAP file of a run: one rule, used by the writers (companion,
simulator) and the readers (replay, merge, tlog).

log_time (ns) = the run's time anchor (UTC ns, the wall clock when the run started) +
simulated (vehicle) time. Every process of a run gets the same anchor, so its files line up
and viewers show real dates; the anchor is in each file's `run` metadata under
`time_anchor_unix_ns`. Files written before this rule stamped log_time with simulated ns
since the simulator started (anchor 0); their companions recorded only `started_unix_s`.
"""

from __future__ import annotations

import argparse
import datetime as dt
from collections.abc import Mapping

ANCHOR_KEY = "time_anchor_unix_ns"
TIME_BASE_TEXT = ("log_time = time_anchor_unix_ns (UTC ns when the run started) + "
                  "simulated time in ns")


def log_time_ns(anchor_ns: int, t_s: float) -> int:
    """The log_time of simulated time `t_s` (never before the anchor)."""
    return int(anchor_ns) + max(0, round(t_s * 1e9))


def sim_time_s(anchor_ns: int, log_time: int) -> float:
    """Simulated time of a log_time (inverse of `log_time_ns`)."""
    return (int(log_time) - int(anchor_ns)) / 1e9


def parse_anchor_ns(value: str | int | None, what: str = ANCHOR_KEY) -> int | None:
    """An anchor from a CLI flag or metadata: a non-negative integer of ns, or None."""
    if value is None or value == "":
        return None
    try:
        ns = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: an integer of ns since 1970-01-01 UTC, got {value!r}") \
            from None
    if ns < 0:
        raise ValueError(f"{what}: must be >= 0, got {ns}")
    return ns


def anchor_arg(text: str) -> int:
    """argparse type of --time-anchor-unix-ns (the launcher gives every process of a run
    the same anchor)."""
    try:
        anchor = parse_anchor_ns(text, "--time-anchor-unix-ns")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if anchor is None:
        raise argparse.ArgumentTypeError("--time-anchor-unix-ns: an integer of ns since "
                                         "1970-01-01 UTC, got ''")
    return anchor


def log_anchor_ns(run_meta: Mapping[str, str]) -> int:
    """What a file's log_times count from: its anchor, or 0 for files from before the rule."""
    return parse_anchor_ns(run_meta.get(ANCHOR_KEY)) or 0


def utc_anchor_ns(run_meta: Mapping[str, str]) -> int:
    """UTC ns of simulated time 0: the anchor, or for an old file its recorded wall-clock
    start (a companion's `started_unix_s`, a simulator's `started_utc`: close stand-ins),
    else 0."""
    anchor = parse_anchor_ns(run_meta.get(ANCHOR_KEY))
    if anchor is not None:
        return anchor
    started = run_meta.get("started_unix_s")
    if started:
        return round(float(started) * 1e9)
    started_utc = run_meta.get("started_utc")  # an old sim.mcap: its start, ISO 8601
    if started_utc:
        return round(dt.datetime.fromisoformat(started_utc).timestamp() * 1e9)
    return 0


def epoch_unix_s(value: object, what: str = "mission.epoch_utc") -> float:
    """Unix seconds of an epoch: ISO 8601 text with its UTC offset ("2026-12-24T09:30:00Z"),
    a YAML timestamp (which YAML reads as a date and time of its own), or a number of Unix
    seconds. A time without an offset is refused: on which clock would every aircraft read
    it?"""
    if isinstance(value, bool):
        raise ValueError(f"{what}: a UTC date and time or Unix seconds, got {value!r}")
    if isinstance(value, int | float):
        seconds = float(value)
    elif isinstance(value, dt.datetime | str):
        when = value
        if isinstance(value, str):
            try:
                when = dt.datetime.fromisoformat(value.strip().replace("Z", "+00:00"))
            except ValueError:
                raise ValueError(f"{what}: ISO 8601 with a UTC offset, e.g. "
                                 f"2026-12-24T09:30:00Z, got {value!r}") from None
        if when.tzinfo is None:
            raise ValueError(f"{what}: give the UTC offset (Z or +hh:mm), got {value!r}")
        seconds = when.timestamp()
    else:
        raise ValueError(f"{what}: a UTC date and time or Unix seconds, got {value!r}")
    if not plausible_unix_s(seconds):
        raise ValueError(f"{what}: not a date this side of 1970..2106, got {value!r}")
    return seconds


def plausible_unix_s(seconds: float) -> bool:
    """A UTC this code takes for one: after 1970 and before 2106 (u32 seconds), so that the
    mission time counted from any epoch fits every stamp it goes into."""
    return 0.0 < seconds < 2.0**32


def iso_utc(unix_s: float) -> str:
    """An epoch as the ISO 8601 text `epoch_unix_s` reads back (UTC, to the microsecond)."""
    when = dt.datetime.fromtimestamp(unix_s, dt.UTC)
    return when.isoformat(timespec="microseconds").replace("+00:00", "Z")
