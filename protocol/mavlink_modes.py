"""Flight modes of the two autopilots skyherd flies with, as MAVLink carries them.

ArduCopter numbers its modes in ``custom_mode`` directly. PX4 packs a main mode and a sub mode:
``custom_mode = main << 16 | sub << 24``; MAV_CMD_DO_SET_MODE takes them as param2 / param3.
Both the MAVLink adapter and the simulated vehicle use these tables, so a mode means the same on
both ends.
"""

from __future__ import annotations

from dataclasses import dataclass

# MAVLink enums used on both ends (values from the MAVLink common message set).
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128

ARDUCOPTER: dict[str, int] = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "OFFBOARD": 6}
PX4_AUTO_SUB = {"TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}
# skyherd's names -> PX4 (main, sub)
PX4: dict[str, tuple[int, int]] = {"POSCTL": (3, 0), "OFFBOARD": (6, 0), "LOITER": (4, 3), "LAND": (4, 6),
                                   "TAKEOFF": (4, 2)}


@dataclass(frozen=True)
class Flavour:
    """One autopilot's conventions: which mode flies offboard, which holds, which lands."""

    name: str  # "ardupilot" | "px4"
    autopilot: int
    offboard: str  # the mode that follows companion setpoints
    hold: str
    land: str
    # PX4 refuses OFFBOARD unless setpoints already stream; ArduPilot takes off with a command.
    needs_stream_before_offboard: bool
    takeoff_by_command: bool

    def custom_mode(self, mode: str) -> int:
        if self.name == "ardupilot":
            return ARDUCOPTER[mode]
        main, sub = PX4[mode]
        return main << 16 | sub << 24

    def mode_name(self, custom_mode: int) -> str:
        if self.name == "ardupilot":
            return next((k for k, v in ARDUCOPTER.items() if v == custom_mode), f"MODE{custom_mode}")
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        for k, (m, s) in PX4.items():
            if m == main and (s == sub or m != 4):
                return k
        return f"PX4({main},{sub})"

    def set_mode_params(self, mode: str) -> tuple[float, float, float]:
        """param1..3 of MAV_CMD_DO_SET_MODE for ``mode``."""
        if self.name == "ardupilot":
            return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(ARDUCOPTER[mode]), 0.0
        main, sub = PX4[mode]
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)

    def mode_from_params(self, p2: float, p3: float) -> str | None:
        """Inverse of :meth:`set_mode_params` (None for a mode this table does not know)."""
        if self.name == "ardupilot":
            return next((k for k, v in ARDUCOPTER.items() if v == int(p2)), None)
        return next((k for k, (m, s) in PX4.items() if m == int(p2) and (s == int(p3) or m != 4)), None)


# The hold must hold with nobody on the sticks: ArduCopter's LOITER takes its climb rate from the
# throttle stick, and with no RC (a lab, SITL) that sits at minimum -- it sinks at 2.5 m/s and
# lands. BRAKE holds position and height by itself. PX4's Hold (AUTO.LOITER) needs no pilot.
ARDUPILOT_FLAVOUR = Flavour("ardupilot", MAV_AUTOPILOT_ARDUPILOTMEGA, "GUIDED", "BRAKE", "LAND", False, True)
PX4_FLAVOUR = Flavour("px4", MAV_AUTOPILOT_PX4, "OFFBOARD", "LOITER", "LAND", True, False)
FLAVOURS = {"ardupilot": ARDUPILOT_FLAVOUR, "px4": PX4_FLAVOUR}


def flavour_of(autopilot: int) -> Flavour:
    """The flavour of a heartbeat's ``autopilot`` field; PX4 for PX4, ArduPilot otherwise."""
    return PX4_FLAVOUR if autopilot == MAV_AUTOPILOT_PX4 else ARDUPILOT_FLAVOUR
