"""The rig profile: how each joint's encoder is mounted on this (simulated) rig, the device side's own.

Per joint slot (armbridge.firmware_sim.params.SLOTS): counts per motor revolution, gear ratio (motor revolutions
per joint revolution), direction sign (+1/-1) and the count at the joint's zero angle. The encoders report

    counts = zero_offset + round(sign * angle_rad * counts_per_rev * gear_ratio / 2 pi)

and the motor controller's own calibration (its ENC_* parameters, read-only over the PARAM protocol)
says the same unless it was flashed differently (SimConfig.flash, `armbridge sim --flash`): that is how a
mis-flashed controller is simulated. Nothing here is shared with the host (bridge/, armbridge.drivers.motor_controller):
the host must read these values back and agree, or refuse to arm.

Profile file (TOML, docs/simulator.md):

    name = "bench-rig"            # optional; default the file's stem
    [joints.S2]                   # any of S1 S2 S3 E W S4; a missing slot or key takes the plain default
    counts_per_rev = 4096         # integer >= 1
    gear_ratio = 100.0            # > 0
    sign = -1                     # +1 or -1
    zero_offset = 1024            # integer counts

Built-in profiles are the files in firmware_sim/rigs/ (`plain`: 4096/100/+1/0 on every joint).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from armbridge.firmware_sim.params import SLOTS

RIGS_DIR = Path(__file__).with_name("rigs")
INT32_MAX = 2**31 - 1
#: joint angles the counts must represent without overflowing ARM_JOINT_STATE.position (int32): the
#: PMIN/PMAX parameters are limited to +-pi
ANGLE_RANGE_RAD = math.pi
FIELDS = ("counts_per_rev", "gear_ratio", "sign", "zero_offset")


class RigProfileError(ValueError):
    """A rig profile file, name or value that cannot be used; the message names the file and key."""


@dataclass(frozen=True)
class JointEncoder:
    """One joint's encoder as mounted: counts/rev, gear ratio, sign, zero offset (counts)."""

    counts_per_rev: int = 4096
    gear_ratio: float = 100.0
    sign: int = 1
    zero_offset: int = 0

    @property
    def counts_per_rad(self) -> float:
        """Signed: counts per radian of joint angle (sign included)."""
        return self.sign * self.counts_per_rev * self.gear_ratio / (2.0 * math.pi)

    def check(self, where: str) -> "JointEncoder":
        """Self if every field is valid, else RigProfileError naming `where` and the field."""
        c, g, s, z = self.counts_per_rev, self.gear_ratio, self.sign, self.zero_offset
        if isinstance(c, bool) or not isinstance(c, int) or not 1 <= c <= INT32_MAX:
            raise RigProfileError(f"{where}.counts_per_rev: must be an integer in 1..{INT32_MAX}, got {c!r}")
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not math.isfinite(g) or not 1e-3 <= g <= 1e5:
            raise RigProfileError(f"{where}.gear_ratio: must be a number in 0.001..100000, got {g!r}")
        if isinstance(s, bool) or s not in (1, -1):
            raise RigProfileError(f"{where}.sign: must be +1 or -1, got {s!r}")
        if isinstance(z, bool) or not isinstance(z, int):
            raise RigProfileError(f"{where}.zero_offset: must be an integer (counts), got {z!r}")
        span = abs(self.counts_per_rad) * ANGLE_RANGE_RAD
        if abs(z) + span > INT32_MAX:
            raise RigProfileError(f"{where}: counts overflow int32 within +-pi rad (zero_offset {z} + "
                                  f"{span:.0f} counts > {INT32_MAX})")
        return self


@dataclass(frozen=True)
class RigProfile:
    name: str
    joints: tuple[JointEncoder, ...]  # one per slot, in SLOTS order

    def check(self) -> "RigProfile":
        """Self if it has one valid JointEncoder per slot, else RigProfileError (for profiles built in code)."""
        if len(self.joints) != len(SLOTS) or not all(isinstance(j, JointEncoder) for j in self.joints):
            raise RigProfileError(f"rig profile {self.name!r}: expected {len(SLOTS)} JointEncoder (slots "
                                  f"{' '.join(SLOTS)}), got {self.joints!r}")
        for slot, j in zip(SLOTS, self.joints):
            j.check(f"rig profile {self.name!r}: [joints.{slot}]")
        return self

    def with_overrides(self, overrides: dict[str, float], where: str = "flash") -> "RigProfile":
        """A copy with ENC_<FIELD>_<slot> = value overrides (the controller's calibration as flashed)."""
        joints = list(self.joints)
        for name, value in overrides.items():
            slot, field = _enc_name(name, where)
            i = SLOTS.index(slot)
            v = float(value)
            if field != "gear_ratio":
                if not v.is_integer():
                    raise RigProfileError(f"{where}: {name} = {value!r}: must be an integer")
                v = int(v)
            joints[i] = replace(joints[i], **{field: v}).check(f"{where}: {name}")
        return RigProfile(self.name, tuple(joints))


PLAIN = RigProfile("plain", (JointEncoder(),) * len(SLOTS))

#: parameter name prefix -> JointEncoder field (ENC_CPR_S1 ...)
ENC_PARAMS = {"ENC_CPR": "counts_per_rev", "ENC_GEAR": "gear_ratio", "ENC_SIGN": "sign", "ENC_ZERO": "zero_offset"}


def _enc_name(name: str, where: str) -> tuple[str, str]:
    prefix, _, slot = name.rpartition("_")
    if prefix not in ENC_PARAMS or slot not in SLOTS:
        raise RigProfileError(f"{where}: {name!r} is not an encoder parameter (ENC_CPR|ENC_GEAR|ENC_SIGN|"
                              f"ENC_ZERO _ {'|'.join(SLOTS)})")
    return slot, ENC_PARAMS[prefix]


def profile_names() -> list[str]:
    return sorted(p.stem for p in RIGS_DIR.glob("*.toml"))


def get_rig_profile(name_or_path: str | Path) -> RigProfile:
    """A built-in profile by name (firmware_sim/rigs/NAME.toml) or a profile file."""
    s = str(name_or_path)
    builtin = RIGS_DIR / f"{s}.toml"
    if "/" not in s and builtin.is_file():
        return load_rig_profile(builtin)
    p = Path(s)
    if p.suffix.lower() == ".toml" or p.exists():
        return load_rig_profile(p)
    raise RigProfileError(f"unknown rig profile {s!r} (built-in: {', '.join(profile_names())}; or a .toml file)")


def load_rig_profile(path: str | Path) -> RigProfile:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise RigProfileError(f"{p}: rig profile not found") from err
    except (OSError, UnicodeDecodeError) as err:
        raise RigProfileError(f"{p}: cannot read rig profile: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise RigProfileError(f"{p}: invalid TOML: {err}") from err
    return profile_from_mapping(data, p.stem, str(p))


def profile_from_mapping(data: dict[str, Any], default_name: str, source: str) -> RigProfile:
    unknown = set(data) - {"name", "joints"}
    if unknown:
        raise RigProfileError(f"{source}: unknown key(s) {sorted(unknown)} (expected name, [joints.<slot>])")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise RigProfileError(f"{source}: name must be a non-empty string, got {name!r}")
    joints_data = data.get("joints", {})
    if not isinstance(joints_data, dict):
        raise RigProfileError(f"{source}: [joints] must be a table of joint tables")
    bad = set(joints_data) - set(SLOTS)
    if bad:
        raise RigProfileError(f"{source}: unknown joint(s) {sorted(bad)} (slots: {' '.join(SLOTS)})")
    joints = []
    for slot in SLOTS:
        jd = joints_data.get(slot, {})
        where = f"{source}: [joints.{slot}]"
        if not isinstance(jd, dict):
            raise RigProfileError(f"{where} must be a table")
        extra = set(jd) - set(FIELDS)
        if extra:
            raise RigProfileError(f"{where}: unknown key(s) {sorted(extra)} (expected {', '.join(FIELDS)})")
        joints.append(JointEncoder(**jd).check(where))
    return RigProfile(name, tuple(joints))
