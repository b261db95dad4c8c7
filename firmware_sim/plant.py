"""The arm's mechanics per joint: inertia, viscous and Coulomb friction, gravity, hard stops; encoders.

Pure computation, no I/O; the laws are compiled (numba) so the simulator's period kernel
(armbridge.firmware_sim.dynamics) runs the very same code. Slots follow armbridge.drivers.dialect.JOINT_SLOTS (0 S1 gamma_s, 1 S2 beta_s,
2 S3 alpha_s, 3 E gamma_e, 4 W gamma_w, 5 S4). SI units: rad, rad/s, N*m, kg*m^2.

Gravity: the body frame (Oxyz)_0 has z up (z_ow = -sin(beta_s)*R, so beta_s > 0 lowers the wrist, and
theta > 0 points down), so gravity acts along -z. The load is that of three point masses on the chain of
shared/paper-notes.md (a = 0.05 m, l = 0.30 m): the elbow, the wrist and the hand (HAND_OFFSET beyond the
wrist along the hand axis). The joint inertias are constant (a simplification: the configuration
dependence of the inertia matrix and the coupling between joints are ignored; gravity is not).
"""

# numba caches this module's kernels (cache=True) keyed by this file's mtime and size, and its cache
# names the module (armbridge.*): a change of import name must change the file, or old caches load.

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numba import njit

from armbridge.firmware_sim.rig import PLAIN, JointEncoder

A_PHALANX = 0.05   # m, shoulder phalanx length a
L_SEGMENT = 0.30   # m, upper arm and forearm length l
HAND_OFFSET = 0.08  # m, wrist to the hand's centre of mass
G = 9.81           # m/s^2

N_JOINTS = 6
S1, S2, S3, E, W, S4 = range(N_JOINTS)


@dataclass
class PlantParams:
    """Per-slot mechanical constants (lists of 6)."""

    inertia: list[float] = field(default_factory=lambda: [1.2, 1.2, 0.3, 0.4, 0.02, 0.2])        # kg*m^2
    viscous: list[float] = field(default_factory=lambda: [0.8, 0.8, 0.2, 0.3, 0.02, 0.2])         # N*m*s/rad
    coulomb: list[float] = field(default_factory=lambda: [0.5, 0.5, 0.15, 0.3, 0.02, 0.2])        # N*m
    mass_elbow: float = 1.5   # kg
    mass_wrist: float = 1.0   # kg
    mass_hand: float = 0.5    # kg
    s4_actuated: bool = False


@njit(cache=True)
def gravity_into(q, me, mw, mh, out):
    """Gravity load torque per slot (N*m) at configuration q (slots 0..4) into `out`: g * sum(m * dz/dq),
    for point masses me, mw, mh (kg) at the elbow, wrist and hand.

    Positive load opposes a positive motor torque. Analytic partials of the point masses' heights:
      z_e = -(2a + l c) sin(b) - l s sin(al) cos(b)            (c, s = cos, sin of gamma_e/2)
      z_w = -(2a + 2 l c) sin(b)
      z_h = z_w + h (-cos(psi) sin(b) + sin(psi) sin(al) cos(b)),  psi = gamma_e/2 + gamma_w
    """
    a, l, h = A_PHALANX, L_SEGMENT, HAND_OFFSET
    b, al, ge, gw = q[1], q[2], q[3], q[4]
    sb, cb = math.sin(b), math.cos(b)
    sa, ca = math.sin(al), math.cos(al)
    c, s = math.cos(0.5 * ge), math.sin(0.5 * ge)
    psi = 0.5 * ge + gw
    sp, cp = math.sin(psi), math.cos(psi)
    dzw_b = -(2 * a + 2 * l * c) * cb
    dze_b = -(2 * a + l * c) * cb + l * s * sa * sb
    dzh_b = dzw_b + h * (-cp * cb - sp * sa * sb)
    dze_a = -l * s * ca * cb
    dzh_a = h * sp * ca * cb
    dzw_e = l * s * sb
    dze_e = 0.5 * l * s * sb - 0.5 * l * c * sa * cb
    dzh_w = h * (sp * sb + cp * sa * cb)
    dzh_e = dzw_e + 0.5 * dzh_w
    out[0] = 0.0
    out[1] = G * (me * dze_b + mw * dzw_b + mh * dzh_b)
    out[2] = G * (me * dze_a + mh * dzh_a)
    out[3] = G * (me * dze_e + mw * dzw_e + mh * dzh_e)
    out[4] = G * (mh * dzh_w)
    out[5] = 0.0


def gravity_torques(q, p: PlantParams) -> list[float]:
    """Gravity load torque per slot (N*m) at configuration q (rad, slots 0..4; see gravity_into)."""
    qa = np.zeros(N_JOINTS)
    qa[:5] = list(q)[:5]
    out = np.zeros(N_JOINTS)
    gravity_into(qa, float(p.mass_elbow), float(p.mass_wrist), float(p.mass_hand), out)
    return out.tolist()


@njit(cache=True)
def plant_step(q, qd, low, high, tau, grav, inertia, viscous, coulomb, pmin, pmax, dt, brake, stalled, n,
               s4_actuated):
    """Advance dt seconds (semi-implicit Euler) under motor torques `tau` and gravity load `grav` (N*m),
    in place on the first n joints; low/high are the hard-stop flags (1.0/0.0). `brake` holds every
    joint; `stalled` is a joint blocked mid-range (fault injection) or -1."""
    for i in range(n):
        if brake or i == stalled:
            qd[i] = 0.0
            continue
        v = qd[i]
        net = tau[i] - grav[i] - viscous[i] * v
        fc = coulomb[i]
        if v == 0.0:
            if -fc <= net <= fc:   # stiction holds
                continue
            net -= fc if net > 0 else -fc
        else:
            net -= fc if v > 0 else -fc
        v_new = v + net / inertia[i] * dt
        if v != 0.0 and v * v_new < 0.0:  # friction brought it to rest within the step
            v_new = 0.0
        x = q[i] + v_new * dt
        lo, hi = pmin[i], pmax[i]
        low[i] = 1.0 if x <= lo else 0.0
        high[i] = 1.0 if x >= hi else 0.0
        if x <= lo:
            x = lo
            if v_new < 0.0:
                v_new = 0.0
        elif x >= hi:
            x = hi
            if v_new > 0.0:
                v_new = 0.0
        q[i] = x
        qd[i] = v_new
    if not s4_actuated:
        q[S4] = -0.5 * q[E]
        qd[S4] = -0.5 * qd[E]


# rows of a plant state array (shape (4, N_JOINTS)); armbridge.firmware_sim.dynamics keeps the same rows first
Q, QD, AT_LOW, AT_HIGH = range(4)


class Plant:
    """Joint positions and velocities, integrated with semi-implicit Euler at the regulator rate.

    The state lives in a float64 array `state` (rows Q, QD, AT_LOW, AT_HIGH; pass one to share it, as
    the motor controller does with its kernel state); q, qd, at_low, at_high read it as lists.
    """

    def __init__(self, params: PlantParams, q0: list[float], pmin: list[float], pmax: list[float],
                 state: np.ndarray | None = None):
        self.p = params
        self.state = np.zeros((4, N_JOINTS)) if state is None else state
        self.pmin = list(pmin)
        self.pmax = list(pmax)
        q = [float(x) for x in q0] + [0.0] * (N_JOINTS - len(q0))
        q[S4] = -0.5 * q[E]  # also the start of an actuated S4: the coupled posture
        st = self.state
        st[:] = 0.0
        for i in range(N_JOINTS):
            if q[i] <= self.pmin[i]:
                q[i], st[AT_LOW, i] = self.pmin[i], 1.0
            elif q[i] >= self.pmax[i]:
                q[i], st[AT_HIGH, i] = self.pmax[i], 1.0
        st[Q] = q
        self._grav = np.zeros(N_JOINTS)

    @property
    def q(self) -> list[float]:
        return self.state[Q].tolist()

    @property
    def qd(self) -> list[float]:
        return self.state[QD].tolist()

    @property
    def at_low(self) -> list[bool]:
        return (self.state[AT_LOW] != 0.0).tolist()

    @property
    def at_high(self) -> list[bool]:
        return (self.state[AT_HIGH] != 0.0).tolist()

    def step(self, dt: float, tau: list[float], brake: bool, stalled: int = -1) -> None:
        """Advance dt seconds under motor torques `tau` (N*m). `brake` holds every joint (velocity 0).

        `stalled` is a joint index whose output is blocked mid-range (fault injection), or -1.
        """
        p, st, grav = self.p, self.state, self._grav
        n = N_JOINTS if p.s4_actuated else N_JOINTS - 1
        if not brake:
            gravity_into(st[Q], float(p.mass_elbow), float(p.mass_wrist), float(p.mass_hand), grav)
        plant_step(st[Q], st[QD], st[AT_LOW], st[AT_HIGH], np.asarray(tau, dtype=np.float64), grav,
                   np.asarray(p.inertia, dtype=np.float64), np.asarray(p.viscous, dtype=np.float64),
                   np.asarray(p.coulomb, dtype=np.float64), np.asarray(self.pmin, dtype=np.float64),
                   np.asarray(self.pmax, dtype=np.float64), float(dt), bool(brake), int(stalled), n,
                   bool(p.s4_actuated))


class Encoders:
    """Quantized joint encoders as mounted on the rig (armbridge.firmware_sim.rig.JointEncoder, one per slot):
    counts = zero_offset + round(sign * angle * counts_per_rev * gear_ratio / 2 pi).

    The velocity is the count difference over the sample period (counts/s), as firmware computes it.
    """

    def __init__(self, joints: Sequence[JointEncoder] = PLAIN.joints):
        if len(joints) != N_JOINTS:
            raise ValueError(f"expected {N_JOINTS} joint encoders, got {len(joints)}")
        self.counts_per_rad = [j.counts_per_rad for j in joints]  # signed
        self.zero_offset = [int(j.zero_offset) for j in joints]
        self.prev: list[int] | None = None

    def sample(self, q: list[float], period_s: float) -> tuple[list[int], list[float]]:
        counts = [z + round(x * k) for x, k, z in zip(q, self.counts_per_rad, self.zero_offset)]
        prev = self.prev if self.prev is not None else counts
        vel = [(c - p) / period_s for c, p in zip(counts, prev)]
        self.prev = counts
        return counts, vel
