"""The station's error hierarchy: each names what went wrong and what to do about it."""

from __future__ import annotations

__all__ = ["StationError", "TurntableError", "TurntableAlarm", "TurntableReset", "TurntableTimeout",
           "PortNotFound", "PortBusy", "PortLost", "CameraError", "CameraLost", "CameraTimeout",
           "SessionError", "StorageError", "ConfigError", "GRBL_ERRORS", "GRBL_ALARMS"]

# GRBL 1.1 error and alarm meanings (from the GRBL 1.1 interface documentation).
GRBL_ERRORS = {
    1: "G-code words consist of a letter and a value; letter was not found",
    2: "numeric value format is not valid or missing an expected value",
    3: "'$' system command was not recognized or supported",
    4: "negative value received for an expected positive value",
    5: "homing cycle is not enabled via settings ($22)",
    8: "'$' command cannot be used unless the controller is Idle",
    9: "G-code locked out during alarm or jog state",
    11: "max characters per line exceeded; the line was not executed",
    15: "jog target exceeds machine travel; command ignored",
    16: "jog command with no '=' or containing prohibited g-code",
    20: "unsupported or invalid g-code command found in block",
    22: "feed rate has not yet been set or is undefined",
    24: "two G-code commands that both require the use of axis words",
    25: "a G-code word was repeated in the block",
    26: "no axis words found in block for a command that requires them",
    28: "a G-code command is missing a required value word",
}
GRBL_ALARMS = {
    1: "hard limit triggered; machine position is likely lost, re-homing is recommended",
    2: "soft limit: the motion target exceeds machine travel; position retained",
    3: "reset while in motion; machine position is likely lost, re-homing is recommended",
    4: "probe fail: probe not in the expected initial state",
    5: "probe fail: probe did not contact the workpiece",
    6: "homing fail: the active homing cycle was reset",
    7: "homing fail: safety door opened during homing",
    8: "homing fail: pull-off failed to clear the limit switch",
    9: "homing fail: could not find the limit switch",
}


class StationError(RuntimeError):
    """Base class of everything the station raises about devices, sessions and config."""


class ConfigError(StationError, ValueError):
    """A station config is missing, malformed or has unknown keys."""


class TurntableError(StationError):
    """The controller answered ``error:N`` to a line."""

    def __init__(self, code: int, line: str):
        self.code, self.line = code, line
        meaning = GRBL_ERRORS.get(code, "unknown error code")
        super().__init__(f"turntable refused {line!r}: error:{code} ({meaning})")


class TurntableAlarm(StationError):
    """The controller is in (or raised) ``ALARM:N``; it refuses motion until unlocked."""

    def __init__(self, code: int | None, context: str = ""):
        self.code = code
        meaning = GRBL_ALARMS.get(code, "alarm state") if code else "alarm state (locked at start-up)"
        super().__init__(f"turntable alarm{':' + str(code) if code else ''}: {meaning}"
                         f"{'; ' + context if context else ''}; clear it with "
                         "'scan2model table unlock' (or home it) once the cause is fixed")


class TurntableReset(StationError):
    """The controller rebooted under the station (a power dip, a reset) and its angle could
    not be re-established."""


class TurntableTimeout(StationError, TimeoutError):
    """The controller did not answer in time; the message says what was waited for."""


class PortNotFound(StationError):
    """The configured serial port does not exist."""


class PortBusy(StationError):
    """The serial port exists but another program has it open."""


class PortLost(StationError):
    """The serial port went away (cable pulled, board reset) and could not be reopened."""


class CameraError(StationError):
    """The camera delivered nothing usable."""


class CameraLost(CameraError):
    """The camera's link dropped (cable, power) and it could not be opened again."""


class CameraTimeout(CameraError, TimeoutError):
    """No frame arrived in time."""


class StorageError(StationError):
    """A file could not be written (a full disk, an I/O error, no permission); the message
    names the file and the fix."""


class SessionError(StationError):
    """A scan session on disk is damaged or does not match what is asked of it."""
