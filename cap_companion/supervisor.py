"""cap-swarm's children: companions watched (and restarted on request), the stop in the order
that lets every process finish its files, and the MCAP files of killed processes salvaged.

A launcher must not trust its children: a companion killed with SIGKILL leaves a status line
that would hold the run's end forever, a killed simulator leaves sim.mcap without its
summary, and a companion still waiting on a vehicle that is gone cannot stop cleanly.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from swarm_shared.mcap_log import salvage

STOP_GRACE_S = 10.0  # wall seconds a process gets after SIGTERM before SIGKILL
READER_DRAIN_S = 2.0  # a dead companion's last status lines are read before it is forgotten


def describe_exit(code: int | None) -> str:
    """'code 3', 'killed by SIGKILL', or 'still running'."""
    if code is None:
        return "still running"
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
        return f"killed by signal {-code}"
    return f"code {code}"


@dataclass
class CompanionExit:
    """A companion that ended before the launcher stopped it."""

    uav: int
    code: int
    t_s: float  # the swarm's vehicle time when it was noticed
    restarted: bool

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class Companions:
    """N companion processes. `check()` notices the ones that died, forgets their status
    and restarts them while `restarts` allows (per UAV)."""

    def __init__(self, n: int, command: Callable[[int], list[str]], out_dir: Path, *,
                 on_line: Callable[[str], None], forget: Callable[[int], None],
                 restarts: int = 0, preexec_fn: Callable[[], None] | None = None) -> None:
        self.n, self.command, self.out_dir = n, command, out_dir
        self.on_line, self.forget = on_line, forget
        self.restarts_left = [restarts] * n
        self.preexec_fn = preexec_fn
        self.procs: list[subprocess.Popen | None] = [None] * n
        self._readers: list[threading.Thread | None] = [None] * n
        self.exits: list[CompanionExit] = []
        self.stopping = False

    def start(self, k: int, *, restart: bool = False) -> subprocess.Popen:
        # A restart appends to the companion's stderr log, after a line saying so.
        with open(self.out_dir / f"uav{k}.log", "a" if restart else "w") as err:
            if restart:
                err.write(f"--- cap-swarm: restarting the companion of UAV {k} ---\n")
                err.flush()
            p = subprocess.Popen(self.command(k), stdout=subprocess.PIPE, stderr=err,
                                 text=True, start_new_session=True,
                                 preexec_fn=self.preexec_fn)
        self.procs[k] = p
        reader = threading.Thread(target=self._read, args=(p,), daemon=True)
        reader.start()
        self._readers[k] = reader
        return p

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            self.on_line(line)

    def start_all(self) -> None:
        for k in range(self.n):
            self.start(k)

    def alive(self) -> list[int]:
        return [k for k, p in enumerate(self.procs) if p is not None and p.poll() is None]

    def drain(self) -> None:
        """Wait (a bounded time) until the last status lines of companions that have ended
        are read: the run's security figures come from them."""
        for reader in self._readers:
            if reader is not None:
                reader.join(READER_DRAIN_S)

    def check(self, t_s: float) -> list[CompanionExit]:
        """The companions found dead since the last call (each restarted if allowed)."""
        found = []
        for k, p in enumerate(self.procs):
            if p is None or p.poll() is None or self.stopping:
                continue
            reader = self._readers[k]
            if reader is not None:
                reader.join(READER_DRAIN_S)  # its pipe is closed: this returns at once
            self.forget(k)
            restart = self.restarts_left[k] > 0
            ended = CompanionExit(k, p.returncode, t_s, restart)
            self.exits.append(ended)
            found.append(ended)
            if restart:
                self.restarts_left[k] -= 1
                self.start(k, restart=True)
            else:
                self.procs[k] = None
        return found

    def all_procs(self) -> list[subprocess.Popen]:
        return [p for p in self.procs if p is not None]


def _signal(p: subprocess.Popen, sig: int) -> bool:
    """Signal a child's process group (each child leads its own session)."""
    if p.poll() is not None:
        return False
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        return False
    return True


def _own_autogroup_nice() -> int:
    with contextlib.suppress(OSError, ValueError, IndexError):
        return int(Path("/proc/self/autogroup").read_text().split("nice")[1])
    return 0


def restore_priority(p: subprocess.Popen) -> None:
    """Give a niced companion the launcher's priority back for its last second of work.

    At niceness 19 on a loaded host a companion gets a few per mille of a core: finishing
    its MCAP file would take minutes and the grace time would SIGKILL it. Lowering a
    niceness needs the privilege to (root, CAP_SYS_NICE or RLIMIT_NICE); without it this
    does nothing and the simulator's pause (stop_swarm) is what frees the CPU."""
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, p.pid, os.getpriority(os.PRIO_PROCESS, 0))
    with contextlib.suppress(OSError), open(f"/proc/{p.pid}/autogroup", "w") as group:
        group.write(str(_own_autogroup_nice()))


def stop_group(group: Sequence[subprocess.Popen], grace_s: float = STOP_GRACE_S) -> list[int]:
    """SIGTERM every process of the group and wait for all; SIGKILL only what outlives the
    grace time. Returns the pids that needed it."""
    killed = []
    for p in group:
        _signal(p, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in group:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            killed.append(p.pid)
            _signal(p, signal.SIGKILL)
            p.wait()
    return killed


def stop_swarm(companions: Sequence[subprocess.Popen], sim: subprocess.Popen | None,
               grace_s: float = STOP_GRACE_S) -> list[int]:
    """Stop the companions first, so that they finish their logs while their vehicles are
    still there, then the simulator. Meanwhile the simulator is paused (SIGSTOP): its clock
    stands still, so no companion sees its vehicle move or vanish, and the CPU it used goes
    to the companions' shutdown. Returns the pids that needed SIGKILL."""
    paused = sim is not None and _signal(sim, signal.SIGSTOP)
    try:
        for p in companions:
            restore_priority(p)
        killed = stop_group(companions, grace_s)
    finally:
        if paused:
            # SIGTERM while stopped, then SIGCONT: the simulator's handler runs before its
            # clock could try to catch up the paused wall time.
            _signal(sim, signal.SIGTERM)
            _signal(sim, signal.SIGCONT)
    if sim is not None:
        killed += stop_group([sim], grace_s)
    return killed


def mcap_is_finished(path: Path) -> bool:
    """True when the file has its summary (a writer that finished); False for one cut short."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:  # mcap raises its own errors for every kind of damage
        return False


def salvage_unfinished(paths: Sequence[Path]) -> list[dict[str, Any]]:
    """Make every unfinished MCAP file among `paths` whole again, in place: the original is
    kept beside it as NAME.truncated.mcap (replay ignores it) and NAME.mcap gets every
    complete record (mcap-salvage). Returns what was done per file."""
    done = []
    for path in paths:
        if not path.exists() or mcap_is_finished(path):
            continue
        kept = path.with_name(f"{path.stem}.truncated.mcap")
        path.replace(kept)
        counts = salvage(kept, path)
        done.append({"file": path.name, "kept_as": kept.name, **counts})
    return done
