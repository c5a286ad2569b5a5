"""sim-vehicle's port layout, the one ArduPilot SITL uses: vehicle i of instance I serves
127.0.0.1:5760 + 10 (I + i) (SERIAL0; SERIAL1 and SERIAL2 on 5762 / 5763 + 10 (I + i)) as
system id I + i + 1; the PX4 flavour can add PX4 SITL's UDP links. Simulator, launcher, tests
and benchmarks all take ports from here."""

BASE_PORT = 5760
PORT_STRIDE = 10


def tcp_port(instance: int, vehicle: int = 0, base_port: int = BASE_PORT) -> int:
    """TCP port of vehicle `vehicle` of a sim-vehicle started with `--instance instance`."""
    return base_port + PORT_STRIDE * (instance + vehicle)


# ArduPilot SITL's MAVLink serial ports of instance n: SERIAL0 on TCP 5760 + 10 n (the console
# port, MAVLink by default), SERIAL1 on 5762 + 10 n, SERIAL2 on 5763 + 10 n (5761 was the
# simulated GPS). Every port is its own MAVLink channel with its own stream rates.
SERIAL_PORT_OFFSETS = (0, 2, 3)


def serial_tcp_port(instance: int, vehicle: int = 0, serial: int = 0,
                    base_port: int = BASE_PORT) -> int:
    """TCP port of SERIAL`serial` (0, 1 or 2) of vehicle `vehicle` of a sim-vehicle started
    with `--instance instance`, as ArduPilot SITL lays them out."""
    if not 0 <= serial < len(SERIAL_PORT_OFFSETS):
        raise ValueError(f"SERIAL{serial}: sim-vehicle serves SERIAL0..SERIAL"
                         f"{len(SERIAL_PORT_OFFSETS) - 1}")
    return tcp_port(instance, vehicle, base_port) + SERIAL_PORT_OFFSETS[serial]


def serial_tcp_ports(instance: int, vehicle: int = 0, serials: int = len(SERIAL_PORT_OFFSETS),
                     base_port: int = BASE_PORT) -> tuple[int, ...]:
    """The TCP ports of SERIAL0 .. SERIAL`serials - 1` of one vehicle."""
    return tuple(serial_tcp_port(instance, vehicle, s, base_port) for s in range(serials))


# PX4 SITL's UDP layout for instance n (MAV_SYS_ID n + 1), from its px4-rc.mavlink: the GCS
# link listens on 18570 + n and sends to 14550; the onboard (offboard API) link sends from
# 14580 + n to 14540 + n, where MAVSDK or MAVROS listen (`udpin://:14540`).
PX4_GCS_LOCAL_BASE = 18570
PX4_GCS_REMOTE_PORT = 14550
PX4_ONBOARD_LOCAL_BASE = 14580
PX4_ONBOARD_REMOTE_BASE = 14540


def px4_gcs_ports(instance: int, vehicle: int = 0) -> tuple[int, int]:
    """(local, remote) UDP ports of PX4 SITL's GCS link of that vehicle."""
    return PX4_GCS_LOCAL_BASE + instance + vehicle, PX4_GCS_REMOTE_PORT


def px4_onboard_ports(instance: int, vehicle: int = 0) -> tuple[int, int]:
    """(local, remote) UDP ports of PX4 SITL's onboard (offboard API) link of that vehicle."""
    n = instance + vehicle
    return PX4_ONBOARD_LOCAL_BASE + n, PX4_ONBOARD_REMOTE_BASE + n
