"""The motor-controller driver: joint state in (encoder counts -> rad), velocity set-points and commands out.

Thin on purpose: the conversions are plain functions (`decode_joint_state`, `encode_setpoint`) testable
without a link; `MotorController` only adds the link, the target ids and the COMMAND_ACK wait.

Encoder calibration per joint slot (docs/interfaces.md):
    angle_rad = sign * (counts - zero_offset) * 2*pi / (counts_per_rev * gear_ratio)
    velocity_rad_s = sign * counts_per_s * 2*pi / (counts_per_rev * gear_ratio)
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

from armbridge.drivers import armlink
from armbridge.drivers.dialect import N_SLOTS
from armbridge.drivers.link import Link, LinkTimeoutError, Received, Sent
from armbridge.drivers.names import MOTOR_CONTROLLER

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EncoderCalibration:
    """One joint slot's encoder: counts per motor revolution, gear ratio (motor revs per joint rev),
    direction sign (+1/-1) and the count at the joint's zero angle."""

    counts_per_rev: float = 4096
    gear_ratio: float = 100
    sign: int = 1
    zero_offset: float = 0

    def __post_init__(self) -> None:
        for name in ("counts_per_rev", "gear_ratio", "zero_offset"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"EncoderCalibration.{name} must be a finite number, got {v!r}")
        if self.counts_per_rev <= 0 or self.gear_ratio == 0:
            raise ValueError(f"EncoderCalibration: counts_per_rev must be > 0 and gear_ratio != 0, "
                             f"got {self.counts_per_rev}, {self.gear_ratio}")
        if self.sign not in (1, -1):
            raise ValueError(f"EncoderCalibration.sign must be +1 or -1, got {self.sign!r}")

    @property
    def rad_per_count(self) -> float:
        return 2.0 * math.pi / (self.counts_per_rev * self.gear_ratio)

    def angle_rad(self, counts: float) -> float:
        return self.sign * (counts - self.zero_offset) * self.rad_per_count

    def velocity_rad_s(self, counts_per_s: float) -> float:
        return self.sign * counts_per_s * self.rad_per_count


@dataclass(frozen=True)
class JointState:
    """One ARM_JOINT_STATE in SI units. Slots: S1, S2, S3, E, W, S4 (position[:5] is q)."""

    position_rad: tuple[float, ...]
    velocity_rad_s: tuple[float, ...]
    flags: tuple[int, ...]
    seq: int
    setpoint_seq: int
    time_ns: int             # device time of the encoder sample
    setpoint_time_ns: int    # host time of the set-point last applied (0 if none)


def calibrations(cal: EncoderCalibration | Sequence[EncoderCalibration] | None) -> tuple[EncoderCalibration, ...]:
    """One calibration per slot: None -> defaults, one -> the same for all, or exactly six."""
    if cal is None:
        return (EncoderCalibration(),) * N_SLOTS
    if isinstance(cal, EncoderCalibration):
        return (cal,) * N_SLOTS
    cal = tuple(cal)
    if len(cal) != N_SLOTS or not all(isinstance(c, EncoderCalibration) for c in cal):
        raise ValueError(f"expected {N_SLOTS} EncoderCalibration (one per joint slot), got {cal!r}")
    return cal


def decode_joint_state(msg: armlink.MAVLink_message, cal: Sequence[EncoderCalibration]) -> JointState:
    """ARM_JOINT_STATE (encoder counts) -> JointState (rad, rad/s). Raises ValueError on another type."""
    if msg.get_msgId() != armlink.MAVLINK_MSG_ID_ARM_JOINT_STATE:
        raise ValueError(f"expected ARM_JOINT_STATE, got {msg.get_type()}")
    return JointState(
        position_rad=tuple(c.angle_rad(p) for c, p in zip(cal, msg.position)),
        velocity_rad_s=tuple(c.velocity_rad_s(v) for c, v in zip(cal, msg.velocity)),
        flags=tuple(msg.flags),
        seq=msg.seq,
        setpoint_seq=msg.setpoint_seq,
        time_ns=msg.time_usec * 1000,
        setpoint_time_ns=msg.setpoint_time_usec * 1000,
    )


def encode_setpoint(velocity_rad_s: Sequence[float], seq: int, state_seq: int, state_time_usec: int,
                    target: tuple[int, int] = MOTOR_CONTROLLER, time_usec: int | None = None
                    ) -> armlink.MAVLink_arm_setpoint_message:
    """Build ARM_SETPOINT; ValueError for a wrong length or a non-finite velocity (never sent)."""
    v = [float(x) for x in velocity_rad_s]
    if len(v) != N_SLOTS:
        raise ValueError(f"expected {N_SLOTS} joint velocities (rad/s), got {len(v)}")
    bad = [i for i, x in enumerate(v) if not math.isfinite(x)]
    if bad:
        raise ValueError(f"non-finite velocity set-point in slot(s) {bad}: {v}")
    if time_usec is None:
        time_usec = time.time_ns() // 1000
    return armlink.MAVLink_arm_setpoint_message(
        time_usec=time_usec, state_time_usec=int(state_time_usec), velocity=v, seq=int(seq) & 0xFFFFFFFF,
        state_seq=int(state_seq) & 0xFFFFFFFF, target_system=target[0], target_component=target[1])


def command_long(command: int, param1: float = 0.0, target: tuple[int, int] = MOTOR_CONTROLLER
                 ) -> armlink.MAVLink_command_long_message:
    return armlink.MAVLink_command_long_message(target[0], target[1], command, 0, param1, 0, 0, 0, 0, 0, 0)


class MotorController:
    """The motor controller at `target` (sysid, compid), reached over `link`."""

    def __init__(self, link: Link, calibration: EncoderCalibration | Sequence[EncoderCalibration] | None = None,
                 target: tuple[int, int] = MOTOR_CONTROLLER) -> None:
        self.link = link
        self.calibration = calibrations(calibration)
        self.target = (int(target[0]), int(target[1]))

    def is_mine(self, msg: armlink.MAVLink_message) -> bool:
        h = msg.get_header()
        return (h.srcSystem, h.srcComponent) == self.target

    def decode_state(self, msg: armlink.MAVLink_message) -> JointState:
        return decode_joint_state(msg, self.calibration)

    def send_setpoints(self, velocity_rad_s: Sequence[float], seq: int, state_seq: int, state_time_usec: int) -> Sent:
        """Send one ARM_SETPOINT (rad/s per joint slot); ValueError if any value is not finite."""
        return self.link.send(encode_setpoint(velocity_rad_s, seq, state_seq, state_time_usec, self.target))

    def enable(self, wait_ack: bool = False, timeout: float = 1.0, on_message=None) -> int | None:
        return self.command(armlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, wait_ack, timeout, on_message)

    def disable(self, wait_ack: bool = False, timeout: float = 1.0, on_message=None) -> int | None:
        return self.command(armlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, wait_ack, timeout, on_message)

    def estop(self, wait_ack: bool = False, timeout: float = 1.0, on_message=None) -> int | None:
        return self.command(armlink.MAV_CMD_ARM_ESTOP, 0.0, wait_ack, timeout, on_message)

    def command(self, command: int, param1: float = 0.0, wait_ack: bool = False, timeout: float = 1.0,
                on_message: Callable[[Received], None] | None = None) -> int | None:
        """Send COMMAND_LONG. With wait_ack, return the COMMAND_ACK result (MAV_RESULT) or raise
        LinkTimeoutError; frames received meanwhile are handed to `on_message` (else dropped)."""
        self.link.send(command_long(command, param1, self.target))
        if not wait_ack:
            return None
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            rx = self.link.recv(timeout=left)
            if rx is None:
                continue
            m = rx.msg
            if (m.get_msgId() == armlink.MAVLINK_MSG_ID_COMMAND_ACK and m.command == command
                    and self.is_mine(m)):
                return m.result
            if on_message is not None:
                on_message(rx)
        raise LinkTimeoutError(f"no COMMAND_ACK for command {command} from {self.target} within {timeout} s")
