"""sim-vehicle's TCP port layout, the one ArduPilot SITL uses: vehicle i of instance I serves
127.0.0.1:5760 + 10 (I + i) as system id I + i + 1. Simulator, launcher, tests and
benchmarks all take ports from here."""

BASE_PORT = 5760
PORT_STRIDE = 10


def tcp_port(instance: int, vehicle: int = 0, base_port: int = BASE_PORT) -> int:
    """TCP port of vehicle `vehicle` of a sim-vehicle started with `--instance instance`."""
    return base_port + PORT_STRIDE * (instance + vehicle)
