"""Arm geometry, joint limits and forward kinematics of the 5-DOF arm (Gavrilović & Marić, Fig. 2-3).

The chain (paper-notes.md), from the body frame (Oxyz)_0 at joint S1:
R_z(gamma_s), a·x, R_y(beta_s), a·x, R_x(alpha_s), a·x, R_z(-gamma_e/2), l·x (elbow), R_z(gamma_e),
l·x (wrist), R_z(gamma_w); the hand points along the final x axis. S4 = -gamma_e/2 is the coupling.

Everything here is pure numpy and vectorised over leading axes: q has last axis 5 in the paper's order
(gamma_s, beta_s, alpha_s, gamma_e, gamma_w), angles in rad, lengths in m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Joint slots of the 6-element set-point arrays (docs/interfaces.md); slots 0..4 are q.
SLOTS = ("S1", "S2", "S3", "E", "W", "S4")
#: Frames returned by `frames`, in chain order (world is the identity at the origin).
FRAME_NAMES = ("s1", "s2", "s3", "s4", "elbow", "wrist", "hand")


def _m(default, unit, lo, hi, doc):
    return field(default=default, metadata={"unit": unit, "min": lo, "max": hi, "doc": doc})


@dataclass(frozen=True)
class JointLimit:
    """Limits of one joint slot: position window (rad), velocity and acceleration magnitude."""

    pos_min: float = _m(-math.pi, "rad", -2 * math.pi, 2 * math.pi, "lowest allowed position")
    pos_max: float = _m(math.pi, "rad", -2 * math.pi, 2 * math.pi, "highest allowed position")
    vel_max: float = _m(1.0, "rad/s", 1e-3, 20.0, "largest commanded |velocity|")
    acc_max: float = _m(4.0, "rad/s^2", 1e-3, 1000.0, "largest change of the commanded velocity per s")

    def __post_init__(self):
        if not self.pos_min < self.pos_max:
            raise ValueError(f"pos_min ({self.pos_min}) must be < pos_max ({self.pos_max})")


@dataclass(frozen=True)
class JointLimits:
    """Per-slot limits, slots S1 S2 S3 E W S4 (gamma_s, beta_s, alpha_s, gamma_e, gamma_w, S4)."""

    # Software limits: the simulator's hard stops (firmware_sim/params.py) lie 0.05 rad outside them,
    # as a rig's mechanical stops must.
    s1: JointLimit = field(default_factory=lambda: JointLimit(-1.6, 1.6, 1.0, 4.0))
    s2: JointLimit = field(default_factory=lambda: JointLimit(-1.2, 1.2, 1.0, 4.0))
    s3: JointLimit = field(default_factory=lambda: JointLimit(-3.0, 3.0, 1.5, 6.0))
    e: JointLimit = field(default_factory=lambda: JointLimit(0.10, 3.0, 1.5, 6.0))
    w: JointLimit = field(default_factory=lambda: JointLimit(-1.6, 1.6, 2.0, 8.0))
    s4: JointLimit = field(default_factory=lambda: JointLimit(-1.55, 0.0, 1.0, 4.0))

    def by_slot(self) -> tuple[JointLimit, ...]:
        """The six limits in slot order S1, S2, S3, E, W, S4."""
        return (self.s1, self.s2, self.s3, self.e, self.w, self.s4)


@dataclass(frozen=True)
class ArmGeometry:
    """Link lengths: a = each of the three shoulder phalanxes, l = upper arm = forearm (m)."""

    a: float = _m(0.05, "m", 0.0, 1.0, "length of each shoulder phalanx")
    l: float = _m(0.30, "m", 0.01, 2.0, "length of the upper arm and of the forearm")  # noqa: E741
    s4_actuated: bool = field(default=False, metadata={
        "doc": "S4 has its own regulator (set-point -gamma_e_dot/2 plus a correction); "
               "false: S4 = -gamma_e/2 is mechanical and slot 5's set-point is 0"})
    limits: JointLimits = field(default_factory=JointLimits)

    def __post_init__(self):
        if not (self.a >= 0 and self.l > 0):
            raise ValueError(f"need a >= 0 and l > 0, got a={self.a}, l={self.l}")


# ---- elementary rotations, vectorised ----------------------------------------------------------------
def rot_x(t):
    """R_x(t), shape t.shape + (3, 3)."""
    t = np.asarray(t, dtype=float)
    c, s = np.cos(t), np.sin(t)
    o, z = np.ones_like(t), np.zeros_like(t)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(t):
    """R_y(t), shape t.shape + (3, 3)."""
    t = np.asarray(t, dtype=float)
    c, s = np.cos(t), np.sin(t)
    o, z = np.ones_like(t), np.zeros_like(t)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(t):
    """R_z(t), shape t.shape + (3, 3)."""
    t = np.asarray(t, dtype=float)
    c, s = np.cos(t), np.sin(t)
    o, z = np.ones_like(t), np.zeros_like(t)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def frames(q, geometry: ArmGeometry = ArmGeometry()):
    """Origins and rotations of the chain's frames, composed rotation by rotation.

    Returns (positions, rotations): positions shape q.shape[:-1] + (7, 3) m, rotations
    q.shape[:-1] + (7, 3, 3), frames in FRAME_NAMES order: s1 (after R_z(gamma_s), at S1), s2 (after
    R_y(beta_s), at S2), s3 (after R_x(alpha_s), at S3), s4 (after R_z(-gamma_e/2), at S4), elbow
    (after R_z(gamma_e)), wrist (after R_z(gamma_w), at the wrist), hand (= wrist frame; the hand points
    along its x axis). Rotations map frame coordinates to body-frame (Oxyz)_0 coordinates.
    """
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (5,):
        raise ValueError(f"q must have last axis 5 (gamma_s, beta_s, alpha_s, gamma_e, gamma_w), got {q.shape}")
    gs, bs, al, ge, gw = (q[..., i] for i in range(5))
    a, l = geometry.a, geometry.l
    x = np.array([1.0, 0.0, 0.0])

    r1 = rot_z(gs)
    p1 = np.zeros(q.shape[:-1] + (3,))
    p2 = p1 + a * (r1 @ x)
    r2 = r1 @ rot_y(bs)
    p3 = p2 + a * (r2 @ x)
    r3 = r2 @ rot_x(al)
    p4 = p3 + a * (r3 @ x)
    r4 = r3 @ rot_z(-ge / 2)
    pe = p4 + l * (r4 @ x)
    r5 = r4 @ rot_z(ge)
    pw = pe + l * (r5 @ x)
    r6 = r5 @ rot_z(gw)
    positions = np.stack([p1, p2, p3, p4, pe, pw, pw], -2)
    rotations = np.stack([r1, r2, r3, r4, r5, r6, r6], -3)
    return positions, rotations


def forward_kinematics(q, geometry: ArmGeometry = ArmGeometry()) -> dict:
    """Named points (m) and the hand direction (unit) in (Oxyz)_0, vectorised over leading axes.

    Keys: "s2", "s3", "s4", "elbow", "wrist" (shape ...,3), "hand" (unit vector along the hand, ...,3),
    "rotations" (...,7,3,3 in FRAME_NAMES order), "positions" (...,7,3).
    """
    pos, rot = frames(q, geometry)
    return {"s2": pos[..., 1, :], "s3": pos[..., 2, :], "s4": pos[..., 3, :], "elbow": pos[..., 4, :],
            "wrist": pos[..., 5, :], "hand": rot[..., 6, :, 0], "rotations": rot, "positions": pos}


def _wrist(gs, bs, ge, a, l, cos, sin):  # noqa: E741
    # A.1 once, for numpy's cos/sin (arrays) and math's (one pose)
    big_r = 2 * a + 2 * l * cos(ge / 2)
    rho = a + cos(bs) * big_r
    return cos(gs) * rho, sin(gs) * rho, -sin(bs) * big_r


def wrist_position(q, geometry: ArmGeometry = ArmGeometry()):
    """Closed-form wrist position (A.1, corrected): rho = a + cos(beta_s)·R, R = 2a + 2l·cos(gamma_e/2)."""
    q = np.asarray(q, dtype=float)
    return np.stack(_wrist(q[..., 0], q[..., 1], q[..., 3], geometry.a, geometry.l, np.cos, np.sin), -1)


def wrist_point(q, geometry: ArmGeometry = ArmGeometry()) -> tuple[float, float, float]:
    """`wrist_position` of one pose (q: 5 angles, rad) as three floats (m), in scalar math: a tenth of the
    vectorised form's cost for a single sample (the daemon's per-tick wrist path)."""
    return _wrist(float(q[0]), float(q[1]), float(q[3]), geometry.a, geometry.l, math.cos, math.sin)


def wrist_velocity(q, qdot, geometry: ArmGeometry = ArmGeometry()):
    """Wrist velocity (A.2) from the rates of gamma_s, beta_s, gamma_e (qdot last axis 5 or 6), m/s."""
    q = np.asarray(q, dtype=float)
    qdot = np.asarray(qdot, dtype=float)
    gs, bs, ge = q[..., 0], q[..., 1], q[..., 3]
    dgs, dbs, dge = qdot[..., 0], qdot[..., 1], qdot[..., 3]
    a, l = geometry.a, geometry.l
    big_r = 2 * a + 2 * l * np.cos(ge / 2)
    rho = a + np.cos(bs) * big_r
    dr = -l * np.sin(ge / 2) * dge            # dR/dt
    drho = -np.sin(bs) * big_r * dbs + np.cos(bs) * dr
    return np.stack([np.cos(gs) * drho - np.sin(gs) * rho * dgs,
                     np.sin(gs) * drho + np.cos(gs) * rho * dgs,
                     -np.cos(bs) * big_r * dbs - np.sin(bs) * dr], -1)


def hand_direction(q):
    """Unit hand direction in (Oxyz)_0 in closed form: R_z(gamma_s) R_y(beta_s) (B.4's x1, y1, z1)."""
    q = np.asarray(q, dtype=float)
    gs, bs, al, ge, gw = (q[..., i] for i in range(5))
    g = ge / 2 + gw
    x1, y1, z1 = np.cos(g), np.cos(al) * np.sin(g), np.sin(al) * np.sin(g)
    xb = np.cos(bs) * x1 + np.sin(bs) * z1
    zb = -np.sin(bs) * x1 + np.cos(bs) * z1
    return np.stack([np.cos(gs) * xb - np.sin(gs) * y1, np.sin(gs) * xb + np.cos(gs) * y1, zb], -1)


def direction_angles(v):
    """(phi, theta) of a vector in (Oxyz)_0 with the paper's convention v ∝ (cos φ cos ϑ, sin φ cos ϑ, -sin ϑ)."""
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=-1)
    phi = np.arctan2(v[..., 1], v[..., 0])
    theta = np.arcsin(np.clip(-v[..., 2] / n, -1.0, 1.0))
    return phi, theta


def direction_vector(phi, theta):
    """Unit vector (cos φ cos ϑ, sin φ cos ϑ, -sin ϑ) (A.3 / B.1); ϑ > 0 points down."""
    phi, theta = np.broadcast_arrays(np.asarray(phi, float), np.asarray(theta, float))
    return np.stack([np.cos(phi) * np.cos(theta), np.sin(phi) * np.cos(theta), -np.sin(theta)], -1)


def relative_frames(q, geometry: ArmGeometry = ArmGeometry()):
    """The pose of each frame of `frames` relative to its parent (s1's parent: the body frame) for one
    pose q (5 angles, rad): translations (7, 3) m and rotations as unit quaternions (7, 4) (x, y, z, w),
    in FRAME_NAMES order; the /tf chain (armbridge.publish). One vectorised pass: all 7 relative poses, one
    quaternion conversion."""
    pos, rot = frames(q, geometry)
    parent_r = np.concatenate([np.eye(3)[None], rot[:-1]])
    parent_p = np.concatenate([np.zeros((1, 3)), pos[:-1]])
    rel_r = np.einsum("nji,njk->nik", parent_r, rot)          # parent^T @ child
    rel_p = np.einsum("nji,nj->ni", parent_r, pos - parent_p)  # parent^T @ (child - parent)
    return rel_p, rotation_to_quaternion(rel_r)


def rotation_to_quaternion(r):
    """Rotation matrices (...,3,3) to unit quaternions (..., 4) as (x, y, z, w), for /tf."""
    r = np.asarray(r, dtype=float)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    w = np.sqrt(np.maximum(0.0, 1 + m00 + m11 + m22)) / 2
    x = np.sqrt(np.maximum(0.0, 1 + m00 - m11 - m22)) / 2
    y = np.sqrt(np.maximum(0.0, 1 - m00 + m11 - m22)) / 2
    z = np.sqrt(np.maximum(0.0, 1 - m00 - m11 + m22)) / 2
    x = np.copysign(x, r[..., 2, 1] - r[..., 1, 2])
    y = np.copysign(y, r[..., 0, 2] - r[..., 2, 0])
    z = np.copysign(z, r[..., 1, 0] - r[..., 0, 1])
    return np.stack([x, y, z, w], -1)
