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

import math

import numba
import numpy as np

P_LEVEL_W = 102.0  # electrical power in level flight at V_LEVEL_M_S (8.3 A at 12.3 V)
V_LEVEL_M_S = 20.0
CLIMB_W_PER_M_S = 23.0  # more for each m/s of climb (15 A at 2.5 m/s, 21.4 m/s)
IDLE_FRACTION = 0.1  # the least power in flight, as a fraction of the level power
CELL_FULL_V = 4.2

# Resting voltage of one LiPo cell against its state of charge (0 empty .. 1 full).
_SOC = np.array([0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.0])
_CELL_V = np.array([3.00, 3.40, 3.55, 3.66, 3.72, 3.76, 3.80, 3.85, 3.90, 3.97, 4.05, 4.20])

# Every vehicle's pack is stepped each physics step: one compiled pass over scalar row
# functions (a dozen numpy calls with their error-state guards cost more than the
# autopilot's whole step at 200 vehicles); the array functions below run the same rows.


@numba.njit(cache=True, nogil=True, inline="always")
def power_one(airspeed_m_s: float, climb_m_s: float) -> float:
    level = P_LEVEL_W * (airspeed_m_s / V_LEVEL_M_S) ** 3
    return max(level + CLIMB_W_PER_M_S * climb_m_s, IDLE_FRACTION * level)


@numba.njit(cache=True, nogil=True, inline="always")
def resting_voltage_one(state_of_charge: float, full_v: float) -> float:
    soc = min(max(state_of_charge, 0.0), 1.0)
    k = 1
    while k < _SOC.shape[0] - 1 and _SOC[k] < soc:
        k += 1
    frac = (soc - _SOC[k - 1]) / (_SOC[k] - _SOC[k - 1])
    return (_CELL_V[k - 1] + frac * (_CELL_V[k] - _CELL_V[k - 1])) * (full_v / CELL_FULL_V)


@numba.njit(cache=True, nogil=True, inline="always")
def state_of_charge_one(consumed_mah: float, capacity_ah: float) -> float:
    """Fraction of the pack left (below 0 when overdrawn); a capacity of 0 is SITL's
    unlimited pack (SIM_BATT_CAP_AH 0, its default), which stays full."""
    if capacity_ah <= 0.0:
        return 1.0
    return 1.0 - consumed_mah / (capacity_ah * 1000.0)


@numba.njit(cache=True, nogil=True, inline="always")
def pack_resting_voltage_one(consumed_mah: float, capacity_ah: float, full_v: float) -> float:
    return resting_voltage_one(state_of_charge_one(consumed_mah, capacity_ah), full_v)


@numba.njit(cache=True, nogil=True, inline="always")
def draw_one(power_w: float, rest_v: float, resistance_ohm: float) -> tuple[float, float]:
    """(current A, terminal voltage V): the lower root of R I^2 - V_rest I + P = 0, written
    2P / (V + sqrt(V^2 - 4RP)) so that R = 0 works; a power beyond V_rest^2 / 4R is capped
    there (the pack delivers what it can)."""
    p = max(power_w, 0.0)
    if rest_v <= 0.0:
        return 0.0, rest_v
    if resistance_ohm > 0.0:
        p = min(p, rest_v * rest_v / (4.0 * resistance_ohm))
    disc = math.sqrt(max(rest_v * rest_v - 4.0 * resistance_ohm * p, 0.0))
    current = 2.0 * p / (rest_v + disc)
    return current, rest_v - resistance_ohm * current


@numba.njit(cache=True, boundscheck=False, nogil=True)
def step_packs(drawing, airspeed_m_s, climb_m_s, capacity_ah, full_v, resistance_ohm,
               dt_s, consumed_mah, energy_wh, current_a, voltage_v) -> None:
    """One step of every vehicle's pack, in place: the power its flight draws (none where
    not `drawing`), the current and voltage that takes, the mAh and Wh used."""
    for i in range(consumed_mah.shape[0]):
        power = power_one(airspeed_m_s[i], climb_m_s[i]) if drawing[i] else 0.0
        rest = pack_resting_voltage_one(consumed_mah[i], capacity_ah[i], full_v[i])
        current, voltage = draw_one(power, rest, resistance_ohm[i])
        current_a[i], voltage_v[i] = current, voltage
        consumed_mah[i] += current * dt_s / 3.6
        energy_wh[i] += voltage * current * dt_s / 3600.0


def flight_power_w(airspeed_m_s: np.ndarray, climb_m_s: np.ndarray) -> np.ndarray:
    """Electrical power (W) a vehicle flying at this airspeed and climb rate draws."""
    a, c = np.broadcast_arrays(np.asarray(airspeed_m_s, np.float64),
                               np.asarray(climb_m_s, np.float64))
    return np.array([power_one(x, y) for x, y in zip(a.ravel(), c.ravel(), strict=True)]
                    ).reshape(a.shape)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def state_of_charge(consumed_mah: np.ndarray, capacity_ah: np.ndarray) -> np.ndarray:
    """(N,) fraction of each pack left, as `state_of_charge_one` (PX4's telemetry reads it
    every snapshot)."""
    out = np.empty(consumed_mah.shape[0])
    for i in range(out.shape[0]):
        out[i] = state_of_charge_one(consumed_mah[i], capacity_ah[i])
    return out


def resting_voltage_v(state_of_charge: np.ndarray, full_v: float) -> np.ndarray:
    """Open-circuit voltage of the pack at this state of charge (clipped to 0..1)."""
    soc = np.asarray(state_of_charge, np.float64)
    return np.array([resting_voltage_one(x, float(full_v)) for x in soc.ravel()]
                    ).reshape(soc.shape)


def draw(power_w: np.ndarray, rest_v: np.ndarray, resistance_ohm: float
         ) -> tuple[np.ndarray, np.ndarray]:
    """(current A, terminal voltage V) of packs at `rest_v` delivering `power_w`."""
    p, v = np.broadcast_arrays(np.asarray(power_w, np.float64), np.asarray(rest_v, np.float64))
    rows = [draw_one(x, y, float(resistance_ohm)) for x, y in zip(p.ravel(), v.ravel(),
                                                                  strict=True)]
    current = np.array([r[0] for r in rows]).reshape(p.shape)
    return current, np.array([r[1] for r in rows]).reshape(p.shape)
