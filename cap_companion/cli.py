"""`cap-companion`: the CAP companion of one UAV, flying its autopilot over MAVLink."""

from __future__ import annotations

import argparse
import faulthandler
import logging
import signal
import sys
from pathlib import Path

from swarm_shared import timebase

from .adapters.mavlink_url import parse_mavlink_url
from .config import ConfigError
from .live_config import default_run_id, load_live_config


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="cap-companion", description=__doc__)
    ap.add_argument("--config", required=True, help="the swarm's YAML config")
    ap.add_argument("--uav-id", type=int, required=True, help="this UAV's id, 0-based")
    ap.add_argument("--mavlink", help="pymavlink URL of the autopilot, e.g. tcp:127.0.0.1:5770, "
                    "udpin:0.0.0.0:14550, /dev/ttyAMA0,921600 (default: the SITL port of "
                    "this UAV, tcp 5760 + 10 id)")
    ap.add_argument("--log-dir", default="logs", help="where <run-id>/uav<K>.mcap goes")
    ap.add_argument("--run-id", help="run directory name (default: a timestamp)")
    ap.add_argument("--time-anchor-unix-ns", type=timebase.anchor_arg, metavar="NS",
                    help="the run's time anchor, UTC ns (log_time = anchor + vehicle time; "
                    "default: the wall clock minus the vehicle clock at the first position)")
    ap.add_argument("--live-map", action="store_true",
                    help="put this UAV's pheromone map in each status line on stdout (for "
                    "cap-swarm's live Foxglove view; at most about 2.5 kB a line on a 60 x 60 "
                    "grid)")
    ap.add_argument("--quiet", action="store_true", help="only warnings on stderr")
    args = ap.parse_args(argv)
    # `kill -USR1` a companion that seems stuck: every thread's stack goes to stderr.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)
    try:
        cfg = load_live_config(args.config)
        if not 0 <= args.uav_id < cfg.n_uavs:
            raise ConfigError(f"--uav-id {args.uav_id} is outside the swarm of {cfg.n_uavs}")
        cfg.hello_key()
        cfg.hello_keys(args.uav_id)
        cfg.signing_key()
        try:
            cfg.mission.utc_epoch_s(args.time_anchor_unix_ns)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    except ConfigError as exc:
        print(f"cap-companion: config error: {exc}", file=sys.stderr)
        return 2
    url = args.mavlink or cfg.mavlink_url(args.uav_id)
    try:
        parse_mavlink_url(url)  # the link parses it again; a bad one must fail here, at once
    except ValueError as exc:
        print(f"cap-companion: --mavlink: {exc}", file=sys.stderr)
        return 2
    from .runtime import run_companion

    run_id = args.run_id or default_run_id()
    return run_companion(cfg, args.uav_id, url, Path(args.log_dir), run_id,
                         time_anchor_ns=args.time_anchor_unix_ns, live_map=args.live_map)


if __name__ == "__main__":
    sys.exit(main())
