"""The artificial synergy level (Gavrilović & Marić): pure computation, no I/O, no clock.

    from armbridge.synergy import (step, step_batch, warmup, SynergyConfig, SynergyState, SynergyInputs,
                                SynergyOutput, MovementType, c0, c1, c1_branch, ArmGeometry)

docs/synergy.md: equations, conventions, branch choice, limits, configuration keys.
"""

from armbridge.synergy.config import SCHEMES, SequentialConfig, SynergyConfig
from armbridge.synergy.converters import c0, c1, c1_branch
from armbridge.synergy.geometry import (
    FRAME_NAMES, SLOTS, ArmGeometry, JointLimit, JointLimits, direction_angles, direction_vector,
    forward_kinematics, frames, hand_direction, relative_frames, rotation_to_quaternion, wrist_point,
    wrist_position, wrist_velocity,
)
from armbridge.synergy.limits import LIMIT_NAMES, LimitMargins
from armbridge.synergy.signals import ChannelCalibration, SignalMapping, calibrate_channel, normalise
from armbridge.synergy.step import (
    BATCH_FIELDS, SynergyInputs, SynergyOutput, SynergyState, pack_batch, pack_inputs, step, step_batch,
    step_batch_raw, unpack_batch, warmup,
)
from armbridge.synergy.schemes import SchemeState, step_scheme
from armbridge.synergy.switching import Gains
from armbridge.drivers.names import MovementType

__all__ = [
    "ArmGeometry", "BATCH_FIELDS", "ChannelCalibration", "FRAME_NAMES", "Gains", "JointLimit", "JointLimits",
    "LIMIT_NAMES", "LimitMargins", "MovementType", "SCHEMES", "SLOTS", "SchemeState", "SequentialConfig",
    "SignalMapping", "SynergyConfig",
    "SynergyInputs", "SynergyOutput", "SynergyState", "c0", "c1", "c1_branch", "calibrate_channel",
    "direction_angles", "direction_vector", "forward_kinematics", "frames", "hand_direction", "normalise",
    "pack_batch", "pack_inputs", "relative_frames", "rotation_to_quaternion", "step", "step_batch",
    "step_batch_raw", "step_scheme", "unpack_batch", "warmup", "wrist_point", "wrist_position", "wrist_velocity",
]
