"""Flight modes and how each autopilot flavour numbers them on the wire.

Internally sim-vehicle uses ArduPlane's custom mode numbers. The PX4 flavour reports the
same behaviours as PX4 custom modes, custom_mode = (main << 16) | (sub << 24); PX4 has no
GUIDED mode (a reposition happens in AUTO.LOITER, "Hold") and no CIRCLE, so both show as
AUTO.LOITER.
"""

from __future__ import annotations

from enum import IntEnum

FLAVOUR_ARDUPILOT = "ardupilot"
FLAVOUR_PX4 = "px4"
FLAVOURS = (FLAVOUR_ARDUPILOT, FLAVOUR_PX4)


class Mode(IntEnum):
    """ArduPlane custom modes the simulator flies."""

    MANUAL = 0
    CIRCLE = 1
    AUTO = 10
    RTL = 11
    LOITER = 12
    TAKEOFF = 13
    GUIDED = 15


# ArduPlane modes that exist but are not simulated: refused with a clear reason.
ARDUPLANE_OTHER_MODES = {2: "STABILIZE", 3: "TRAINING", 4: "ACRO", 5: "FBWA", 6: "FBWB",
                         7: "CRUISE", 8: "AUTOTUNE", 16: "INITIALISING", 17: "QSTABILIZE",
                         18: "QHOVER", 19: "QLOITER", 20: "QLAND", 21: "QRTL", 22: "QAUTOTUNE",
                         23: "QACRO", 24: "THERMAL", 25: "LOITER_ALT_QLAND", 26: "AUTOLAND"}

# ArduPlane while it boots: custom mode INITIALISING, base_mode custom + stabilise only (17
# as recorded), system_status CALIBRATING.
ARDUPLANE_INITIALISING = 16
INITIALISING_BASE_MODE = 1 | 16

PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6

_TO_PX4 = {
    Mode.MANUAL: (PX4_MAIN_MANUAL, 0),
    Mode.CIRCLE: (PX4_MAIN_AUTO, PX4_AUTO_LOITER),
    Mode.AUTO: (PX4_MAIN_AUTO, PX4_AUTO_MISSION),
    Mode.RTL: (PX4_MAIN_AUTO, PX4_AUTO_RTL),
    Mode.LOITER: (PX4_MAIN_AUTO, PX4_AUTO_LOITER),
    Mode.TAKEOFF: (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF),
    Mode.GUIDED: (PX4_MAIN_AUTO, PX4_AUTO_LOITER),
}
_FROM_PX4_AUTO = {
    PX4_AUTO_TAKEOFF: Mode.TAKEOFF,
    PX4_AUTO_LOITER: Mode.LOITER,
    PX4_AUTO_MISSION: Mode.AUTO,
    PX4_AUTO_RTL: Mode.RTL,
}

# MAV_MODE_FLAG bits
FLAG_CUSTOM_MODE_ENABLED = 1
FLAG_AUTO_ENABLED = 4
FLAG_GUIDED_ENABLED = 8
FLAG_STABILIZE_ENABLED = 16
FLAG_MANUAL_INPUT_ENABLED = 64
FLAG_SAFETY_ARMED = 128


def px4_custom_mode(main: int, sub: int) -> int:
    return (main << 16) | (sub << 24)


def custom_mode(mode: int, flavour: str) -> int:
    """HEARTBEAT.custom_mode of a simulator mode."""
    if flavour == FLAVOUR_PX4:
        return px4_custom_mode(*_TO_PX4[Mode(mode)])
    return int(mode)


def base_mode(mode: int, armed: bool, flavour: str) -> int:
    """HEARTBEAT.base_mode, filled the way ArduPlane / PX4 fill it."""
    flags = FLAG_CUSTOM_MODE_ENABLED
    if mode == Mode.MANUAL:
        flags |= FLAG_MANUAL_INPUT_ENABLED
    else:
        flags |= FLAG_GUIDED_ENABLED | FLAG_STABILIZE_ENABLED
        if flavour == FLAVOUR_PX4:
            flags |= FLAG_AUTO_ENABLED
    if flavour != FLAVOUR_PX4:
        # ArduPlane (as recorded: MANUAL 81, TAKEOFF / GUIDED / RTL 89): every mode but MANUAL
        # stabilises, and with its default STICK_MIXING every mode takes manual input.
        flags |= FLAG_STABILIZE_ENABLED | FLAG_MANUAL_INPUT_ENABLED
    if armed:
        flags |= FLAG_SAFETY_ARMED
    return flags


def mode_name(mode: int) -> str:
    try:
        return Mode(mode).name
    except ValueError:
        return ARDUPLANE_OTHER_MODES.get(int(mode), f"MODE{int(mode)}")


def decode_ardupilot(custom: int) -> tuple[Mode | None, str]:
    """A requested ArduPlane custom mode: (mode, "") or (None, why it is refused)."""
    try:
        return Mode(custom), ""
    except ValueError:
        if custom in ARDUPLANE_OTHER_MODES:
            return None, f"mode {ARDUPLANE_OTHER_MODES[custom]} ({custom}) is not simulated"
        return None, f"no such mode {custom}"


def decode_px4(main: int, sub: int) -> tuple[Mode | None, str]:
    """A requested PX4 main/sub mode: (mode, "") or (None, why it is refused)."""
    if main == PX4_MAIN_MANUAL:
        return Mode.MANUAL, ""
    if main == PX4_MAIN_AUTO:
        mode = _FROM_PX4_AUTO.get(sub)
        if mode is not None:
            return mode, ""
        return None, f"PX4 AUTO sub-mode {sub} is not simulated"
    return None, f"PX4 main mode {main} is not simulated (no RC / offboard here)"


def decode_px4_custom(custom: int) -> tuple[Mode | None, str]:
    """PX4 packed custom_mode (as in SET_MODE) to a simulator mode."""
    return decode_px4((custom >> 16) & 0xFF, (custom >> 24) & 0xFF)
