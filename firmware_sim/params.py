"""The motor controller's parameter table, served over the standard MAVLink PARAM protocol.

All parameters are MAV_PARAM_TYPE_REAL32, names <= 16 characters. A PARAM_SET outside [min, max], of a
non-finite value, of an unknown name or of a read-only parameter is rejected (counted and logged); for a
known name the controller answers with the unchanged value so a ground station sees the set did not take.

The controller's encoder calibration (ENC_CPR_, ENC_GEAR_, ENC_SIGN_, ENC_ZERO_<slot>) is read-only: it is
the firmware's own (as flashed for the rig, armbridge.firmware_sim.rig), reported so the host can check that its
idea of each joint's sign, gear and zero agrees before it arms.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

log = logging.getLogger(__name__)

SLOTS = ("S1", "S2", "S3", "E", "W", "S4")

# Per-slot defaults: inertia-scaled gains (velocity loop bandwidth ~100 rad/s: KP = 100 * J, PI zero at
# 20 rad/s: KI = 20 * KP), torque, speed and watchdog ramp-down limits.
_KP = (120.0, 120.0, 30.0, 40.0, 2.0, 20.0)            # N*m*s/rad
_KI = (2400.0, 2400.0, 600.0, 800.0, 40.0, 400.0)      # N*m/rad
_TMAX = (30.0, 40.0, 10.0, 20.0, 3.0, 10.0)     # N*m
_VMAX = (1.5, 1.5, 2.0, 2.0, 3.0, 2.0)          # rad/s
_AMAX = (50.0, 50.0, 50.0, 50.0, 100.0, 50.0)   # rad/s^2, watchdog ramp-down
_PMIN = (-1.65, -1.25, -3.05, 0.05, -1.65, -1.6)  # rad: 0.05 outside the host's default limits
_PMAX = (1.65, 1.25, 3.05, 3.05, 1.65, 0.05)     # rad


@dataclass
class Param:
    name: str
    value: float
    min: float
    max: float
    doc: str
    read_only: bool = False


def calibration_params(joints) -> list[Param]:
    """ENC_* (read-only) for one encoder calibration per slot (objects with counts_per_rev, gear_ratio,
    sign, zero_offset, e.g. armbridge.firmware_sim.rig.JointEncoder)."""
    ps: list[Param] = []
    for s, j in zip(SLOTS, joints, strict=True):
        ps += [
            Param(f"ENC_CPR_{s}", float(j.counts_per_rev), 1.0, 2.0**31 - 1, f"{s} encoder counts per motor "
                  "revolution", read_only=True),
            Param(f"ENC_GEAR_{s}", float(j.gear_ratio), 1e-3, 1e5, f"{s} gear ratio, motor revolutions per "
                  "joint revolution", read_only=True),
            Param(f"ENC_SIGN_{s}", float(j.sign), -1.0, 1.0, f"{s} encoder direction, +1 or -1",
                  read_only=True),
            Param(f"ENC_ZERO_{s}", float(j.zero_offset), -(2.0**31), 2.0**31 - 1, f"{s} encoder count at "
                  "the joint's zero angle", read_only=True),
        ]
    return ps


def default_params(calibration=None) -> list[Param]:
    """Every parameter; with `calibration` (one encoder per slot) also the read-only ENC_* ones (a
    controller without them is one whose firmware predates the calibration check)."""
    ps: list[Param] = []
    for i, s in enumerate(SLOTS):
        ps += [
            Param(f"KP_{s}", _KP[i], 0.0, 1e4, f"{s} PI proportional gain, N*m*s/rad"),
            Param(f"KI_{s}", _KI[i], 0.0, 1e5, f"{s} PI integral gain, N*m/rad"),
            Param(f"TMAX_{s}", _TMAX[i], 0.0, 500.0, f"{s} torque limit, N*m"),
            Param(f"VMAX_{s}", _VMAX[i], 0.0, 20.0, f"{s} velocity set-point limit, rad/s"),
            Param(f"AMAX_{s}", _AMAX[i], 0.1, 1000.0, f"{s} watchdog ramp-down rate, rad/s^2"),
            Param(f"PMIN_{s}", _PMIN[i], -math.pi, math.pi, f"{s} lower hard stop, rad"),
            Param(f"PMAX_{s}", _PMAX[i], -math.pi, math.pi, f"{s} upper hard stop, rad"),
        ]
    ps += [
        Param("WD_TIMEOUT_MS", 50.0, 1.0, 10000.0, "set-point watchdog timeout, ms"),
        Param("STREAM_HZ", 500.0, 1.0, 2000.0, "ARM_JOINT_STATE rate, Hz"),
        Param("TRANS_HZ", 0.0, 0.0, 2000.0, "ARM_TRANSDUCER rate, Hz (0 = the state rate)"),
        Param("REG_HZ", 1000.0, 1000.0, 2000.0, "regulator internal rate, Hz"),
        Param("STATUS_HZ", 10.0, 0.1, 100.0, "ARM_CONTROLLER_STATUS rate, Hz"),
        Param("FLT_DROP", 0.0, 0.0, 1.0, "fraction of outgoing frames dropped"),
        Param("FLT_CORRUPT", 0.0, 0.0, 1.0, "fraction of outgoing frames with one byte corrupted"),
        Param("FLT_LATENCY_MS", 0.0, 0.0, 5000.0, "added outgoing latency, ms"),
        Param("FLT_DISC_T", -1.0, -1.0, 1e6, "disconnect the link at this sim time, s (-1 off)"),
        Param("FLT_DISC_D", 1.0, 0.0, 3600.0, "disconnect duration, s"),
        Param("FLT_ENC_STUCK", -1.0, -1.0, 5.0, "joint slot whose encoder is stuck (-1 off)"),
        Param("FLT_ENC_JUMP", -1.0, -1.0, 5.0, "joint slot whose encoder jumps (-1 off)"),
        Param("FLT_STALL", -1.0, -1.0, 5.0, "joint slot mechanically stalled (-1 off)"),
        Param("FLT_FW", 0.0, 0.0, 1.0, "1 = raise a firmware fault (state FAULT, torque off)"),
        Param("FLT_GARBAGE", 0.0, 0.0, 65535.0, "send this many garbage bytes now (resets to 0)"),
    ]
    if calibration is not None:
        ps += calibration_params(calibration)
    for p in ps:
        assert len(p.name) <= 16, p.name
    return ps


class ParamError(ValueError):
    """A parameter set that was refused (unknown name, non-finite or out of range)."""


class ParamTable:
    """Ordered name -> value table with limits; index order is the PARAM_VALUE param_index."""

    def __init__(self, overrides: dict[str, float] | None = None, calibration=None):
        self._params = {p.name: p for p in default_params(calibration)}
        self._names = list(self._params)
        self.rejected = 0
        self.version = 0  # bumped on every change: lets hot paths cache derived values
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __len__(self) -> int:
        return len(self._names)

    def __getitem__(self, name: str) -> float:
        return self._params[name].value

    def names(self) -> list[str]:
        return list(self._names)

    def index(self, name: str) -> int:
        return self._names.index(name)

    def name_at(self, index: int) -> str:
        return self._names[index]

    def spec(self, name: str) -> Param:
        return self._params[name]

    def set(self, name: str, value: float) -> float:
        """Set and return the new value; raises ParamError (and counts it) if refused."""
        p = self._params.get(name)
        try:
            if p is None:
                raise ParamError(f"unknown parameter {name!r}")
            if p.read_only:
                raise ParamError(f"{name} is read-only (the controller's own encoder calibration)")
            v = float(value)
            if not math.isfinite(v):
                raise ParamError(f"{name}: non-finite value {value!r}")
            if not p.min <= v <= p.max:
                raise ParamError(f"{name}: {v} outside [{p.min}, {p.max}]")
        except (ParamError, TypeError, ValueError) as err:
            self.rejected += 1
            if isinstance(err, ParamError):
                raise
            raise ParamError(f"{name}: bad value {value!r}") from err
        p.value = v
        self.version += 1
        log.debug("param %s = %g", name, v)
        return v

    def force(self, name: str, value: float) -> None:
        """Internal update that bypasses validation (e.g. a one-shot trigger resetting itself)."""
        self._params[name].value = float(value)
        self.version += 1
