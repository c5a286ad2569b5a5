"""`sim-vehicle`: N simulated fixed-wing autopilots in one process, flown over MAVLink.

    sim-vehicle --count 3 --speedup 10 --home -35.3632,149.1652,584 --log logs/run1

Vehicle i serves TCP 127.0.0.1:5760+10*(I+i) (SERIAL0; SERIAL1 and SERIAL2 on 5762 and
5763+10*(I+i)) as system id I+i+1 (I = --instance).
"""

from __future__ import annotations

import argparse
import datetime as dt
import logging
import math
import signal
import sys
from pathlib import Path

import yaml

from mavlink_vocab.modes import FLAVOURS
from mavlink_vocab.signing import load_key
from swarm_shared import timebase

from .autopilot.guided import MAX_ALT_AMSL_M, MIN_ALT_AMSL_M
from .mavlink_server import UDP_IN, UDP_OUT, Fence, SimConfig, SimServer, UdpEndpoint
from .params import ParamError, ParamTable
from .recorder import SimRecorder

# ArduPilot SITL's default location (CMAC, Canberra), so maps land where real SITL would.
DEFAULT_HOME = (-35.3632621, 149.1652374, 584.0)
MAX_SYSID = 254
MAX_SPACING_M = 10_000.0  # vehicles sharing one --home stand on a line this far apart at most


def _floats(text: str, count: int, what: str) -> tuple[float, ...]:
    parts = text.split(",")
    if len(parts) != count:
        raise argparse.ArgumentTypeError(f"{what} needs {count} comma-separated numbers, "
                                         f"got {text!r}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: {text!r} is not numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{what}: {text!r} must be finite")
    return values


def _home(text: str) -> tuple[float, float, float]:
    lat, lon, alt = _floats(text, 3, "--home LAT,LON,ALT")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"--home {text!r}: latitude/longitude out of range")
    if not MIN_ALT_AMSL_M <= alt <= MAX_ALT_AMSL_M:
        raise argparse.ArgumentTypeError(f"--home {text!r}: altitude {alt:g} m outside "
                                         f"[{MIN_ALT_AMSL_M:g}, {MAX_ALT_AMSL_M:g}] m AMSL")
    return lat, lon, alt


def _latlon(text: str) -> tuple[float, float]:
    lat, lon = _floats(text, 2, "--fence-origin LAT,LON")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"--fence-origin {text!r}: out of range")
    return lat, lon


def _size(text: str) -> tuple[float, float]:
    w, h = _floats(text, 2, "--fence-size-m W,H")
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError("--fence-size-m: width and height must be > 0")
    return w, h


def _out(text: str) -> UdpEndpoint:
    """`udp:HOST:PORT` / `udpout:HOST:PORT` (send there) or `udpin:HOST:PORT` (listen), the
    URL forms of MAVProxy's --out and pymavlink."""
    kind, _, rest = text.partition(":")
    host, _, port = rest.rpartition(":")
    mode = {"udp": UDP_OUT, "udpout": UDP_OUT, "udpin": UDP_IN}.get(kind.lower())
    if mode is None or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(
            f"--out {text!r}: expected udp:HOST:PORT, udpout:HOST:PORT or udpin:HOST:PORT")
    return UdpEndpoint(mode, host, int(port))


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"--param {text!r}: expected NAME=VALUE")
    try:
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--param {text!r}: {value!r} is not a number") \
            from None


class DefaultsError(ValueError):
    """A bad line of a --defaults file; the message names the file and line."""


def read_parm_file(path: str | Path) -> dict[str, float]:
    """An ArduPilot .parm file: one `NAME VALUE` per line (comma or whitespace between),
    `#` starts a comment. Every name must be a simulator parameter and every value valid for
    it; the first problem raises DefaultsError naming the file and line. MAV_SYSID (or
    SYSID_THISMAV) is refused: the system ids come from --instance."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DefaultsError(f"{path}: {exc.strerror or exc}") from None
    table = ParamTable(1)
    values: dict[str, float] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"{path}:{number}"
        parts = [p for p in line.replace(",", " ").split() if p]
        if len(parts) != 2:
            raise DefaultsError(f"{where}: expected NAME VALUE, got {raw.strip()!r}")
        name, value_text = parts[0].upper(), parts[1]
        try:
            value = float(value_text)
        except ValueError:
            raise DefaultsError(f"{where}: {name} value {value_text!r} is not a number") \
                from None
        try:
            spec = table.spec(name)
            if spec.name == "MAV_SYSID":
                raise ParamError(f"{name} cannot be set here: the system ids come from "
                                 "--instance (vehicle i is --instance + i + 1)")
            table.set(0, name, value)
        except ParamError as exc:
            raise DefaultsError(f"{where}: {exc}") from None
        values[name] = value
    return values


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number")
    return v


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number")
    return v


def _start_time(text: str) -> float:
    """Unix seconds, or ISO 8601 with a UTC offset."""
    try:
        value: float | str = float(text)
    except ValueError:
        value = text
    try:
        return timebase.epoch_unix_s(value, "UTC at time 0")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sim-vehicle",
        description="Lightweight fixed-wing SITL: N vehicles, one simulated clock, MAVLink 2 "
                    "over TCP 127.0.0.1:5760+10*(I+i), system id I+i+1.")
    p.add_argument("--count", type=int, default=1, help="number of vehicles (default 1)")
    p.add_argument("--instance", type=int, default=0,
                   help="first instance number I: ports and system ids start there")
    p.add_argument("--speedup", type=_positive, default=1.0,
                   help="simulated seconds per wall second (default 1)")
    p.add_argument("--home", type=_home, action="append", metavar="LAT,LON,ALT",
                   help="home (altitude AMSL, m); once = all vehicles on a line there, or "
                        "exactly --count times = one per vehicle (default: CMAC)")
    p.add_argument("--spacing-m", type=_finite, default=30.0,
                   help="distance between vehicles sharing one --home (default 30)")
    p.add_argument("--heading-deg", type=_finite, default=0.0,
                   help="initial heading, the takeoff direction (default 0 = north)")
    p.add_argument("--flavour", choices=FLAVOURS, default="ardupilot",
                   help="speak like ArduPlane (default) or PX4")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key file: 64 hex digits (cap-swarm keygen)")
    p.add_argument("--signing-state", metavar="FILE",
                   help="keep the signing timestamps here across restarts")
    p.add_argument("--log", metavar="DIR", help="write DIR/sim.mcap")
    p.add_argument("--out", type=_out, action="append", default=[], metavar="URL",
                   help="a UDP link for every vehicle (repeatable): udp:HOST:PORT or "
                        "udpout:HOST:PORT sends there, udpin:HOST:PORT listens on PORT + i "
                        "and answers whoever sent last")
    p.add_argument("--serials", type=int, default=3, choices=(1, 2, 3),
                   help="TCP ports per vehicle: SERIAL0 (5760+10n), SERIAL1 (5762+10n), "
                        "SERIAL2 (5763+10n); default 3")
    p.add_argument("--px4-udp", action="store_true",
                   help="PX4 SITL's UDP links too (--flavour px4 only): onboard link from "
                        "14580+n to 14540+n, GCS link on 18570+n to 14550 (n = I + i)")
    p.add_argument("--fence-origin", type=_latlon, metavar="LAT,LON",
                   help="south-west corner of the search rectangle (also the ENU origin)")
    p.add_argument("--fence-size-m", type=_size, metavar="W,H",
                   help="search rectangle width (east) and height (north) in metres")
    p.add_argument("--fence-margin-m", type=_finite, default=100.0,
                   help="fence = search rectangle grown by this (default 100)")
    p.add_argument("--rate-hz", type=_positive, default=20.0,
                   help="physics/autopilot rate in simulated Hz (default 20)")
    p.add_argument("--truth-hz", type=_finite, default=2.0,
                   help="ground-truth samples per simulated second in sim.mcap (default 2)")
    p.add_argument("--pace-max-lag-s", type=_positive, default=None, metavar="S",
                   help="hold the simulated clock while a client that answers TIMESYNC is "
                        "more than S simulated seconds behind (a loaded host then runs "
                        "slower instead of its clients lagging); default: never hold")
    p.add_argument("--wait-for-client", action="store_true",
                   help="keep the clock at zero until every vehicle's SERIAL0 has a client, "
                        "as ArduPilot SITL's default tcp:0:wait (that client sees the whole "
                        "boot); default: run from the start")
    p.add_argument("--duration-s", type=_positive, default=math.inf,
                   help="stop after this many simulated seconds")
    p.add_argument("--defaults", metavar="FILE.parm", action="append", default=[],
                   help="ArduPilot parameter file (NAME VALUE lines, # comments) applied to "
                        "every vehicle at start, before --param (repeatable)")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="initial parameter value for every vehicle (repeatable)")
    p.add_argument("--boot-s", type=_finite, default=3.0,
                   help="simulated seconds before pre-arm checks pass (default 3)")
    p.add_argument("--bind", default="127.0.0.1", help="TCP listen address")
    p.add_argument("--start-time", type=_start_time, metavar="UTC",
                   help="UTC at simulated time 0, which SYSTEM_TIME counts on from: Unix "
                   "seconds or ISO 8601 with its offset (as SITL's --start-time; default: the "
                   "run's --time-anchor-unix-ns, else the wall clock at start)")
    p.add_argument("--time-anchor-unix-ns", type=timebase.anchor_arg, metavar="NS",
                   help="the run's time anchor for sim.mcap, UTC ns (log_time = anchor + "
                   "simulated time; default: when the simulator starts)")
    p.add_argument("--quiet", action="store_true", help="only warnings and errors")
    p.add_argument("--verbose", action="store_true", help="also log every command")
    return p


def config_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> SimConfig:
    if args.count < 1:
        parser.error("--count must be at least 1")
    if args.instance < 0:
        parser.error("--instance must be >= 0")
    if args.instance + args.count > MAX_SYSID:
        parser.error(f"--instance {args.instance} + --count {args.count} gives system ids up "
                     f"to {args.instance + args.count}; MAVLink system ids stop at {MAX_SYSID} "
                     "(255 is the ground station's)")
    speed = ParamTable(1).spec("SIM_SPEEDUP")
    lo, hi = speed.min_value, speed.max_value
    if not lo <= args.speedup <= hi:
        parser.error(f"--speedup {args.speedup:g} out of range [{lo:g}, {hi:g}]")
    homes = tuple(args.home or [DEFAULT_HOME])
    if len(homes) not in (1, args.count):
        parser.error(f"--home given {len(homes)} times: give it once or --count "
                     f"({args.count}) times")
    if (args.fence_origin is None) != (args.fence_size_m is None):
        parser.error("--fence-origin and --fence-size-m go together")
    margin = ParamTable(1).spec("FENCE_MARGIN")
    if not margin.min_value <= args.fence_margin_m <= margin.max_value:
        parser.error(f"--fence-margin-m {args.fence_margin_m:g} out of range "
                     f"[{margin.min_value:g}, {margin.max_value:g}] (FENCE_MARGIN)")
    if not 0 <= args.spacing_m <= MAX_SPACING_M:
        parser.error(f"--spacing-m {args.spacing_m:g} out of range [0, {MAX_SPACING_M:g}]")
    if not args.truth_hz >= 0:
        parser.error("--truth-hz must be >= 0")
    if not args.boot_s >= 0:
        parser.error("--boot-s must be >= 0")
    if args.px4_udp and args.flavour != "px4":
        parser.error("--px4-udp is PX4 SITL's layout: it needs --flavour px4")
    fence = None
    if args.fence_origin is not None:
        fence = Fence(args.fence_origin[0], args.fence_origin[1], args.fence_size_m[0],
                      args.fence_size_m[1], args.fence_margin_m)
    params: dict[str, float] = {}
    for path in args.defaults:
        try:
            params.update(read_parm_file(path))
        except DefaultsError as exc:
            parser.error(f"--defaults {exc}")
    params.update(dict(args.param))
    try:  # check --param values now, with the same messages PARAM_SET would give
        table = ParamTable(1)
        for name, value in params.items():
            if name == "FENCE_ENABLE" and value and fence is None:
                raise ParamError("FENCE_ENABLE=1 needs --fence-origin and --fence-size-m")
            if table.spec(name).name == "MAV_SYSID":
                raise ParamError(f"{name} cannot be set: the system ids come from --instance")
            table.set(0, name, value)
    except ParamError as exc:
        parser.error(f"--param {exc}")
    key = None
    if args.signing_key:
        try:
            key = load_key(args.signing_key)
        except ValueError as exc:
            parser.error(f"--signing-key: {exc}")
    return SimConfig(
        count=args.count, instance=args.instance, speedup=args.speedup, homes=homes,
        spacing_m=args.spacing_m, heading_deg=args.heading_deg, flavour=args.flavour,
        signing_key=key, signing_state=args.signing_state, rate_hz=args.rate_hz,
        bind_host=args.bind, outs=tuple(args.out),
        serials=args.serials, px4_udp=args.px4_udp,
        fence=fence, log_dir=args.log, truth_hz=args.truth_hz, duration_s=args.duration_s,
        boot_s=args.boot_s, params=params, pace_max_lag_s=args.pace_max_lag_s,
        wait_for_client=args.wait_for_client,
        start_time_unix_s=(args.start_time if args.start_time is not None
                           else None if args.time_anchor_unix_ns is None
                           else args.time_anchor_unix_ns / 1e9))



def _recorder(cfg: SimConfig, args: argparse.Namespace) -> SimRecorder:
    out_dir = Path(cfg.log_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sysids = [cfg.sysid(i) for i in range(cfg.count)]
    resolved = {
        "sim_vehicle": {
            "count": cfg.count, "instance": cfg.instance, "speedup": cfg.speedup,
            "homes": [list(h) for h in cfg.homes], "spacing_m": cfg.spacing_m,
            "heading_deg": cfg.heading_deg, "flavour": cfg.flavour,
            "signing": cfg.signing_key is not None, "rate_hz": cfg.rate_hz,
            "outs": [ep.url() for ep in cfg.udp_endpoints()],
            "serials": cfg.serials, "px4_udp": cfg.px4_udp,
            "fence": None if cfg.fence is None else vars(cfg.fence).copy(),
            "truth_hz": cfg.truth_hz, "boot_s": cfg.boot_s, "params": cfg.params,
            "pace_max_lag_s": cfg.pace_max_lag_s, "wait_for_client": cfg.wait_for_client,
            "defaults_files": list(args.defaults),
            "argv": sys.argv[1:],
        }
    }
    facts = {"program": "sim-vehicle", "started_utc": dt.datetime.now(dt.UTC).isoformat(),
             "count": cfg.count, "sysids": ",".join(map(str, sysids)),
             "ports": ",".join(str(cfg.port(i)) for i in range(cfg.count)),
             "speedup": cfg.speedup, "flavour": cfg.flavour, "rate_hz": cfg.rate_hz}
    return SimRecorder(out_dir / "sim.mcap", sysids, yaml.safe_dump(resolved, sort_keys=False),
                       facts, cfg.truth_hz, time_anchor_ns=args.time_anchor_unix_ns)


def _attach_values(argv: list[str]) -> list[str]:
    """`--home -35.3,149.1,584` would read as an unknown option to argparse (a negative
    latitude); bind the next word to options whose values may start with a minus."""
    out: list[str] = []
    words = iter(argv)
    for word in words:
        if word in _LATLON_OPTIONS:
            value = next(words, None)
            out.append(word if value is None else f"{word}={value}")
        else:
            out.append(word)
    return out


_LATLON_OPTIONS = ("--home", "--fence-origin")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_attach_values(sys.argv[1:] if argv is None else argv))
    cfg = config_from_args(args, parser)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)
    try:
        recorder = _recorder(cfg, args) if cfg.log_dir else None
    except OSError as exc:
        parser.exit(2, f"{parser.prog}: error: --log {cfg.log_dir}: cannot write there "
                       f"({exc.strerror or exc})\n")
    server = SimServer(cfg, recorder)
    try:
        server.open()
    except OSError as exc:
        logging.getLogger("sim-vehicle").error("%s", exc)
        return 2
    signal.signal(signal.SIGINT, server.request_stop)
    signal.signal(signal.SIGTERM, server.request_stop)
    return server.run()


if __name__ == "__main__":
    sys.exit(main())
