"""The motor controller's encoder calibration, read back and checked against the host's.

Convention (docs/interfaces.md, "Encoder calibration"): set-points are joint rad/s and joint state is
encoder counts; the controller turns set-points into motor references with its own calibration, the
host turns counts into joint angles with its [encoders.<slot>] config. They must agree, or a set-point
the host means as "+S2" moves S2 the other way. The controller reports its calibration read-only over the
standard PARAM protocol, per slot: ENC_CPR_<slot> (counts per motor revolution), ENC_GEAR_<slot> (gear
ratio), ENC_SIGN_<slot> (+1/-1), ENC_ZERO_<slot> (count at the joint's zero). `CalibrationCheck` asks
for them, compares what comes back, and says why arming must wait ("" once all agree).

Pure: no link, no clock. The daemon sends `requests()`, hands over PARAM_VALUE frames from the
controller and its device times, and reads `verdict()`.
"""

from __future__ import annotations

import logging
import math
from typing import Sequence

from armbridge.drivers import armlink
from armbridge.drivers.dialect import JOINT_SLOTS
from armbridge.drivers.motor_controller import EncoderCalibration, calibrations

log = logging.getLogger(__name__)

#: The parameters are float32 on the wire: a value a float32 cannot hold exactly (a zero offset beyond
#: 2^24 counts) comes back rounded by up to 6e-8 of itself. Agreement within this relative tolerance
#: (floor 1e-6 absolute, so small values compare as exactly as floats allow) is agreement; the sign must
#: match exactly.
REL_TOL = 1e-6
WAITING = "controller calibration not confirmed: waiting for ENC_* parameters"

# (parameter prefix, EncoderCalibration field, how the reason names it), in the order a refusal names
# disagreements: the direction of motion first, then its scale, then the zero
FIELDS = (("ENC_SIGN", "sign", "sign"), ("ENC_GEAR", "gear_ratio", "gear ratio"),
          ("ENC_CPR", "counts_per_rev", "counts/rev"), ("ENC_ZERO", "zero_offset", "zero offset"))


def _fmt(v: float, signed: bool = False) -> str:
    if not math.isfinite(v):
        return repr(v)
    if float(v).is_integer():
        return f"{int(v):+d}" if signed else str(int(v))
    return repr(float(v))


class CalibrationCheck:
    """Which of the controller's ENC_* parameters have arrived, and whether they agree with `host_cal`
    (one EncoderCalibration per slot, in armbridge.drivers.dialect.JOINT_SLOTS order)."""

    def __init__(self, host_cal: Sequence[EncoderCalibration], rel_tol: float = REL_TOL):
        self.host = calibrations(host_cal)
        self.rel_tol = float(rel_tol)
        # name -> (slot, field, label, host value)
        self._expect: dict[str, tuple[str, str, str, float]] = {}
        for prefix, field, label in FIELDS:
            for slot, cal in zip(JOINT_SLOTS, self.host):
                self._expect[f"{prefix}_{slot}"] = (slot, field, label, float(getattr(cal, field)))
        self._got: dict[str, float] = {}
        self._bad: dict[str, str] = {}  # name -> why it disagrees
        self._last_time_usec: int | None = None
        self.rejected = 0               # PARAM_VALUE frames for our names that were not REAL32
        self.resets = 0
        self._verdict = ""
        self._update()

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._expect)

    @property
    def confirmed(self) -> bool:
        return not self._verdict

    def verdict(self) -> str:
        """"" when every ENC_* parameter arrived and agrees; else why arming is refused."""
        return self._verdict

    def requests(self, target: tuple[int, int]) -> list[armlink.MAVLink_param_request_read_message]:
        """PARAM_REQUEST_READ (by name) for every parameter not yet confirmed: missing or disagreeing
        (a disagreeing one is asked again: a re-read after a re-flash must be able to clear it)."""
        return [armlink.MAVLink_param_request_read_message(target[0], target[1], name.encode(), -1)
                for name in self._expect if name not in self._got or name in self._bad]

    def on_param_value(self, msg) -> bool:
        """A PARAM_VALUE from the controller; True if it is one of the ENC_* parameters checked."""
        name = msg.param_id
        exp = self._expect.get(name)
        if exp is None:
            return False
        slot, field, label, host = exp
        if msg.param_type != armlink.MAV_PARAM_TYPE_REAL32:
            self.rejected += 1
            self._got[name] = math.nan
            self._bad[name] = f"{name} from the controller has param_type {msg.param_type}, not REAL32"
            if self.rejected == 1 or self.rejected % 100 == 0:
                log.warning("%s (%d such frames)", self._bad[name], self.rejected)
            self._update()
            return True
        v = float(msg.param_value)
        self._got[name] = v
        if self._agrees(field, v, host):
            self._bad.pop(name, None)
        else:
            sign = field == "sign"
            self._bad[name] = (f"{slot} encoder {label}: controller {_fmt(v, sign)}, "
                               f"host config {_fmt(host, sign)}")
        self._update()
        return True

    def on_device_time(self, time_usec: int) -> bool:
        """The controller's device time (e.g. ARM_CONTROLLER_STATUS.time_usec). Going backwards means it
        rebooted (its parameters may have changed): reset. True if it reset."""
        t = int(time_usec)
        prev, self._last_time_usec = self._last_time_usec, t
        if prev is not None and t < prev:
            self.reset()
            return True
        return False

    def reset(self) -> None:
        """The controller rebooted or the link to it was re-established: everything must be read again."""
        self._got.clear()
        self._bad.clear()
        self.resets += 1
        self._update()

    # -- helpers ---------------------------------------------------------------------------------
    def _agrees(self, field: str, controller: float, host: float) -> bool:
        if not math.isfinite(controller):
            return False
        if field == "sign":
            return controller == host
        return abs(controller - host) <= self.rel_tol * max(abs(controller), abs(host), 1.0)

    def _update(self) -> None:
        if self._bad:  # the first in FIELDS then slot order, whatever order the replies came in
            bad = [self._bad[n] for n in self._expect if n in self._bad]
            more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
            self._verdict = f"controller calibration mismatch: {bad[0]}{more}"
            return
        missing = len(self._expect) - len(self._got)
        self._verdict = f"{WAITING} ({missing} of {len(self._expect)} missing)" if missing else ""
