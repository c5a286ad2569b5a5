"""Configuration of a live swarm (cap-companion, cap-swarm), mapped 1:1 from YAML.

One file describes the whole swarm; every companion reads the same file and picks its own
UAV by `--uav-id`. The swarm's science parameters are the batch simulator's (`swarm`,
`model`, `speed_m_s`), so a live run and a batch run of one file fly the same model.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mavlink_vocab.ports import tcp_port
from mavlink_vocab.signing import SigningKeyError, load_key
from swarm_shared.geo import GeoOrigin

from . import hello as wire
from .adapters.udp_hello import HelloTransportConfig
from .companion import MissionParams
from .config import ConfigError, dump_yaml, load_dataclass, read_yaml
from .core.mobility import CapModel, Model
from .core.params import SwarmParams
from .hello_gate import HelloGuardParams
from .model_config import load_model
from .radio import RadioModel


@dataclass(frozen=True)
class GeoParams:
    """Where the search area lies: its south-west corner (the ENU origin)."""

    origin_lat_deg: float = -35.3632621
    origin_lon_deg: float = 149.1652374
    origin_alt_amsl_m: float = 584.0

    def origin(self) -> GeoOrigin:
        return GeoOrigin(self.origin_lat_deg, self.origin_lon_deg, self.origin_alt_amsl_m)


@dataclass(frozen=True)
class RadioParams:
    """Simulated radio between companions (simulation only; `enabled: false` on real radios).
    Tx is the swarm's tx_m."""

    enabled: bool = True
    loss_probability: float = 0.0
    delay_s: float = 0.0


@dataclass(frozen=True)
class LinkParams:
    """The companion's MAVLink link to its autopilot (see docs/deploy.md)."""

    # "auto": from the HEARTBEAT's autopilot field; a set flavour that disagrees is warned of.
    flavour: str = "auto"
    # Also stop every stream the companion does not read: for crowded simulation hosts.
    # On a channel shared with a ground station it takes the station's telemetry away.
    quiet_streams: bool = False
    ack_timeout_s: float = 1.0
    ack_attempts: int = 3
    # Companion loss: "warn" logs when the autopilot's link-loss failsafe does not watch the
    # companion's heartbeat, "require" also refuses to take off, "configure" sets the
    # autopilot's parameters so that it does.
    loss_failsafe: str = "warn"

    def __post_init__(self) -> None:
        if self.flavour not in ("auto", "ardupilot", "px4"):
            raise ValueError("link.flavour must be auto, ardupilot or px4")
        if not (self.ack_timeout_s > 0 and isinstance(self.ack_attempts, int)
                and self.ack_attempts >= 1):
            raise ValueError("link.ack_timeout_s must be > 0 and link.ack_attempts >= 1")
        if self.loss_failsafe not in ("warn", "require", "configure"):
            raise ValueError("link.loss_failsafe must be warn, require or configure")


@dataclass(frozen=True)
class SimParams:
    """How cap-swarm starts the simulator."""

    speedup: float = 20.0
    flavour: str = "ardupilot"
    rate_hz: float = 20.0
    extra_args: tuple[str, ...] = ()
    # Companions run at this niceness on the simulator's machine, so they never starve it.
    companion_nice: int = 19
    # cap-swarm's companions stop the streams they do not read (link.quiet_streams): N of
    # them share the simulator's host and no ground station shares their links.
    quiet_streams: bool = True
    # MAVLink signing between the companions and the simulator: cap-swarm writes a key for
    # the run (unless mavlink_signing_key_file names one) and gives it to both.
    signing: bool = True
    # cap-swarm makes a new Ed25519 key per UAV for every run (in <run>/keys/) and signs
    # hellos with them, unless the config already authenticates hellos.
    hello_keys: bool = True
    # The simulator holds its clock while a companion is more than this many simulated
    # seconds behind (sim-vehicle --pace-max-lag-s; null: never): a loaded host then runs
    # the swarm slower instead of every decision landing late (docs/results.md).
    pace_max_lag_s: float | None = 0.5

    def __post_init__(self) -> None:
        # Checked here, before any process starts: sim-vehicle would refuse these only
        # after the companions had loaded (a minute on a loaded host).
        if not self.speedup > 0:
            raise ValueError("sim.speedup must be > 0")
        if not self.rate_hz > 0:
            raise ValueError("sim.rate_hz must be > 0")
        if self.flavour not in ("ardupilot", "px4"):
            raise ValueError("sim.flavour must be ardupilot or px4")
        if not -20 <= self.companion_nice <= 19:
            raise ValueError("sim.companion_nice must be a niceness, -20..19")
        lag = self.pace_max_lag_s
        if lag is not None and not (isinstance(lag, int | float) and math.isfinite(lag)
                                    and lag > 0):
            raise ValueError("sim.pace_max_lag_s must be a number > 0, or null")


@dataclass(frozen=True)
class LiveConfig:
    n_uavs: int = 20
    speed_m_s: float = 20.0
    model: Model = CapModel(2.0)
    seed: int = 1
    swarm: SwarmParams = SwarmParams()
    mission: MissionParams = MissionParams()
    geo: GeoParams = GeoParams()
    radio: RadioParams = RadioParams()
    hello_transport: HelloTransportConfig = HelloTransportConfig()
    swarm_id: int = 1
    # Hello authentication, one of: nothing (anyone on the network can speak for any UAV),
    # a shared HMAC key (hello_key_file: any key holder can sign as any UAV), or per-UAV
    # Ed25519 keys: the swarm's public keys (hex, index = uav id) and each companion's own
    # private key file ("{uav_id}" in the path is replaced by the companion's id).
    hello_key_file: str | None = None
    hello_public_keys: tuple[str, ...] = ()
    hello_private_key_file: str | None = None
    hello_guard: HelloGuardParams = HelloGuardParams()
    # UAV k talks to system instance + k + 1 on TCP 5760 + 10 (instance + k): the SITL
    # layout of `sim-vehicle --instance`.
    mavlink_instance: int = 0
    mavlink_signing_key_file: str | None = None
    # Position stream asked of the vehicle; the batch simulator's physics step is 0.5 s.
    position_rate_hz: float = 2.0
    link: LinkParams = LinkParams()
    sim: SimParams = field(default_factory=SimParams)

    def __post_init__(self) -> None:
        if not (isinstance(self.n_uavs, int) and self.n_uavs >= 1):
            raise ValueError("n_uavs must be an integer >= 1")
        if not self.speed_m_s > 0:
            raise ValueError("speed_m_s must be > 0")
        if not self.position_rate_hz > 0:
            raise ValueError("position_rate_hz must be > 0")
        if self.hello_public_keys and self.hello_key_file is not None:
            raise ValueError("hello_key_file (shared HMAC) and hello_public_keys (per-UAV "
                             "Ed25519) exclude each other")
        if self.hello_public_keys and len(self.hello_public_keys) != self.n_uavs:
            raise ValueError(f"hello_public_keys: {len(self.hello_public_keys)} keys for "
                             f"{self.n_uavs} UAVs (one per UAV, in id order)")
        for i, text in enumerate(self.hello_public_keys):
            _hex_key(text, f"hello_public_keys[{i}]")

    def radio_model(self) -> RadioModel:
        return RadioModel(tx_m=self.swarm.tx_m, loss_probability=self.radio.loss_probability,
                          delay_s=self.radio.delay_s, enabled=self.radio.enabled)

    def mavlink_url(self, uav_id: int) -> str:
        """Vehicle k of a sim-vehicle process: TCP 127.0.0.1:5760 + 10 (instance + k)."""
        return f"tcp:127.0.0.1:{tcp_port(self.mavlink_instance, uav_id)}"

    def system_id(self, uav_id: int) -> int:
        return self.mavlink_instance + uav_id + 1

    def hello_key(self) -> bytes | None:
        return _read_key(self.hello_key_file, "hello_key_file")

    def hello_keys(self, uav_id: int | None = None) -> wire.SwarmKeys | None:
        """The swarm's Ed25519 hello keys (None unless hello_public_keys is set), with UAV
        `uav_id`'s own private key when an id is given; ConfigError naming the problem."""
        if not self.hello_public_keys:
            return None
        public = [_hex_key(t, f"hello_public_keys[{i}]")
                  for i, t in enumerate(self.hello_public_keys)]
        if uav_id is None:
            return wire.SwarmKeys(public)
        if self.hello_private_key_file is None:
            raise ConfigError("hello_public_keys is set, so a companion needs its own "
                              "hello_private_key_file")
        path = self.hello_private_key_file.replace("{uav_id}", str(uav_id))
        try:
            text = Path(path).read_text().strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"hello_private_key_file: cannot read {path} ({exc})") from exc
        private = _hex_key(text, f"hello_private_key_file {path}")
        try:
            return wire.SwarmKeys(public, private, own_id=uav_id)
        except ValueError as exc:
            raise ConfigError(f"hello_private_key_file {path}: {exc}") from exc

    def signing_key(self) -> bytes | None:
        """The MAVLink signing key: the one key-file format the simulator reads too."""
        if self.mavlink_signing_key_file is None:
            return None
        try:
            return load_key(self.mavlink_signing_key_file)
        except SigningKeyError as exc:
            raise ConfigError(f"mavlink_signing_key_file: {exc}") from None


def _read_key(path: str | None, name: str) -> bytes | None:
    if path is None:
        return None
    try:
        data = Path(path).read_bytes().strip()
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read {path} ({exc.strerror})") from exc
    if len(data) < 16:
        raise ConfigError(f"{name}: {path} holds {len(data)} bytes; a key needs at least 16")
    return data


def _hex_key(text: str, name: str) -> bytes:
    """A raw 32-byte Ed25519 key written as 64 hex digits (docs/hello.md)."""
    try:
        raw = bytes.fromhex(text)
    except (ValueError, TypeError):
        raise ConfigError(f"{name}: not hex digits") from None
    if len(raw) != wire.ED25519_KEY_BYTES:
        raise ConfigError(f"{name}: {len(raw)} bytes; an Ed25519 key is "
                          f"{wire.ED25519_KEY_BYTES} (64 hex digits)")
    return raw


def write_hello_keys(cfg: LiveConfig, key_dir: Path) -> LiveConfig:
    """New Ed25519 hello keys for every UAV of `cfg`: key_dir/uav<K>.key (the private key
    in hex, readable by its owner only) and `cfg` with the public keys and that path."""
    key_dir.mkdir(parents=True, exist_ok=True)
    key_dir.chmod(0o700)
    public = []
    for k in range(cfg.n_uavs):
        private = wire.generate_private_key()
        path = key_dir / f"uav{k}.key"
        path.touch(mode=0o600)
        path.chmod(0o600)
        path.write_text(private.hex() + "\n")
        public.append(wire.public_key_of(private).hex())
    return dataclasses.replace(cfg, hello_public_keys=tuple(public),
                               hello_private_key_file=str(key_dir / "uav{uav_id}.key"))


def load_live_config(source: str | Path | dict[str, Any],
                     overrides: dict[str, Any] | None = None) -> LiveConfig:
    """LiveConfig from YAML (or a mapping); `overrides` replace top-level keys."""
    data = dict(read_yaml(source) if isinstance(source, str | Path) else source)
    data.update(overrides or {})
    model = data.pop("model", None)
    cfg = load_dataclass(LiveConfig, data)
    if model is not None:
        cfg = dataclasses.replace(cfg, model=load_model(model, "model"))
    return cfg


def default_run_id() -> str:
    """logs/<run-id>/ when none is given: the local start time, run-YYYYmmdd-HHMMSS."""
    return time.strftime("run-%Y%m%d-%H%M%S")


def resolved_yaml(cfg: LiveConfig) -> str:
    return dump_yaml(cfg)
