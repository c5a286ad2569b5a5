"""The simulated flight battery: the electrical power a fixed-wing draws, and the voltage and
current that power takes from a LiPo pack. Pure and batched (one value per vehicle); the
autopilot integrates it (`autopilot/battery.py`) and reports it as its battery monitor does.

Power is calibrated to the recorded ArduPlane 4.7 SITL plane (traces/), level flight and
climbs, as a cube of the airspeed plus a climb term:

    P = P_LEVEL_W * (v / V_LEVEL_M_S)**3 + CLIMB_W_PER_M_S * climb

The recording drew 8.3 A at 12.3 V level at 20 m/s, 11.4 A at 22 m/s (1.1**3 = 1.33 times
the power) and 15 A climbing 2.5 m/s at 21.4 m/s. Descending the throttle closes, never
below IDLE_FRACTION of the level power. Acceleration is not in it: the recorded takeoff,
at full throttle, drew 34 A, this model about 14 A.

The pack's voltage is its resting voltage less the sag across its internal resistance,
V = V_rest - R I, with I = P / V. By default the pack is SITL's: unlimited (SIM_BATT_CAP_AH
0), so it rests at SIM_BATT_VOLTAGE however much is drawn, as the recorded SITL pack held
12.3 V under load while its monitor counted down to 46 % of BATT_CAPACITY. A pack with a
capacity follows a LiPo discharge curve (per cell, scaled so that a full pack reads
SIM_BATT_VOLTAGE) and falls off its knee near empty, which is what ArduPilot's
BATT_LOW_VOLT / BATT_CRT_VOLT failsafes are set against.
"""

from __future__ import annotations

import numpy as np

P_LEVEL_W = 102.0  # electrical power in level flight at V_LEVEL_M_S (8.3 A at 12.3 V)
V_LEVEL_M_S = 20.0
CLIMB_W_PER_M_S = 23.0  # more for each m/s of climb (15 A at 2.5 m/s, 21.4 m/s)
IDLE_FRACTION = 0.1  # the least power in flight, as a fraction of the level power
CELL_FULL_V = 4.2

# Resting voltage of one LiPo cell against its state of charge (0 empty .. 1 full).
_SOC = np.array([0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.0])
_CELL_V = np.array([3.00, 3.40, 3.55, 3.66, 3.72, 3.76, 3.80, 3.85, 3.90, 3.97, 4.05, 4.20])


def flight_power_w(airspeed_m_s: np.ndarray, climb_m_s: np.ndarray) -> np.ndarray:
    """Electrical power (W) a vehicle flying at this airspeed and climb rate draws."""
    level = P_LEVEL_W * (np.asarray(airspeed_m_s, np.float64) / V_LEVEL_M_S) ** 3
    return np.maximum(level + CLIMB_W_PER_M_S * np.asarray(climb_m_s, np.float64),
                      IDLE_FRACTION * level)


def resting_voltage_v(state_of_charge: np.ndarray, full_v: np.ndarray | float) -> np.ndarray:
    """Open-circuit voltage of the pack at this state of charge (clipped to 0..1)."""
    soc = np.clip(np.asarray(state_of_charge, np.float64), 0.0, 1.0)
    return np.interp(soc, _SOC, _CELL_V) * (np.asarray(full_v, np.float64) / CELL_FULL_V)


def pack_resting_voltage_v(consumed_mah: np.ndarray, capacity_ah: np.ndarray,
                           full_v: np.ndarray) -> np.ndarray:
    """Resting voltage of packs of `capacity_ah` with `consumed_mah` drawn; a capacity of 0
    is SITL's unlimited pack (SIM_BATT_CAP_AH 0, its default), which stays full."""
    capacity_mah = np.asarray(capacity_ah, np.float64) * 1000.0
    with np.errstate(divide="ignore", invalid="ignore"):
        soc = np.where(capacity_mah > 0, 1.0 - np.asarray(consumed_mah) / capacity_mah, 1.0)
    return resting_voltage_v(soc, full_v)


def draw(power_w: np.ndarray, rest_v: np.ndarray, resistance_ohm: np.ndarray | float
         ) -> tuple[np.ndarray, np.ndarray]:
    """(current A, terminal voltage V) of a pack at `rest_v` with internal resistance R
    delivering `power_w`: the lower root of R I^2 - V_rest I + P = 0. A power beyond what
    the pack can give (V_rest^2 / 4R) is capped there: the pack delivers what it can."""
    p = np.maximum(np.asarray(power_w, np.float64), 0.0)
    v = np.asarray(rest_v, np.float64)
    r = np.broadcast_to(np.asarray(resistance_ohm, np.float64), np.broadcast(p, v).shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.minimum(p, np.where(r > 0, v * v / (4.0 * r), np.inf))
        disc = np.sqrt(np.maximum(v * v - 4.0 * r * p, 0.0))
        # (V - sqrt(V^2 - 4RP)) / 2R, written as 2P / (V + sqrt(...)) so that R = 0 works.
        current = np.where(v > 0, 2.0 * p / (v + disc), 0.0)
    return current, v - r * current
