"""The arm's mechanics per joint: inertia, viscous and Coulomb friction, gravity, hard stops; encoders.

Pure computation, no I/O. Slots follow drivers.dialect.JOINT_SLOTS (0 S1 gamma_s, 1 S2 beta_s,
2 S3 alpha_s, 3 E gamma_e, 4 W gamma_w, 5 S4). SI units: rad, rad/s, N*m, kg*m^2.

Gravity: the body frame (Oxyz)_0 has z up (z_ow = -sin(beta_s)*R, so beta_s > 0 lowers the wrist, and
theta > 0 points down), so gravity acts along -z. The load is that of three point masses on the chain of
shared/paper-notes.md (a = 0.05 m, l = 0.30 m): the elbow, the wrist and the hand (HAND_OFFSET beyond the
wrist along the hand axis). The joint inertias are constant (a simplification: the configuration
dependence of the inertia matrix and the coupling between joints are ignored; gravity is not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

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


def gravity_torques(q: list[float], p: PlantParams) -> list[float]:
    """Gravity load torque per slot (N*m) at configuration q (slots 0..4): g * sum(m * dz/dq).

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
    me, mw, mh = p.mass_elbow, p.mass_wrist, p.mass_hand
    dzw_b = -(2 * a + 2 * l * c) * cb
    dze_b = -(2 * a + l * c) * cb + l * s * sa * sb
    dzh_b = dzw_b + h * (-cp * cb - sp * sa * sb)
    dze_a = -l * s * ca * cb
    dzh_a = h * sp * ca * cb
    dzw_e = l * s * sb
    dze_e = 0.5 * l * s * sb - 0.5 * l * c * sa * cb
    dzh_w = h * (sp * sb + cp * sa * cb)
    dzh_e = dzw_e + 0.5 * dzh_w
    return [
        0.0,
        G * (me * dze_b + mw * dzw_b + mh * dzh_b),
        G * (me * dze_a + mh * dzh_a),
        G * (me * dze_e + mw * dzw_e + mh * dzh_e),
        G * (mh * dzh_w),
        0.0,
    ]


class Plant:
    """Joint positions and velocities, integrated with semi-implicit Euler at the regulator rate."""

    def __init__(self, params: PlantParams, q0: list[float], pmin: list[float], pmax: list[float]):
        self.p = params
        self.q = [float(x) for x in q0] + [0.0] * (N_JOINTS - len(q0))
        self.qd = [0.0] * N_JOINTS
        self.pmin = list(pmin)
        self.pmax = list(pmax)
        self.at_low = [False] * N_JOINTS
        self.at_high = [False] * N_JOINTS
        self.q[S4] = -0.5 * self.q[E]  # also the start of an actuated S4: the coupled posture
        self._clamp_all()

    def _clamp_all(self) -> None:
        for i in range(N_JOINTS):
            if self.q[i] <= self.pmin[i]:
                self.q[i] = self.pmin[i]
                self.at_low[i] = True
            elif self.q[i] >= self.pmax[i]:
                self.q[i] = self.pmax[i]
                self.at_high[i] = True

    def step(self, dt: float, tau: list[float], brake: bool, stalled: int = -1) -> None:
        """Advance dt seconds under motor torques `tau` (N*m). `brake` holds every joint (velocity 0).

        `stalled` is a joint index whose output is blocked mid-range (fault injection), or -1.
        """
        p = self.p
        q, qd = self.q, self.qd
        n = N_JOINTS if p.s4_actuated else N_JOINTS - 1
        grav = gravity_torques(q, p) if not brake else None
        for i in range(n):
            if brake or i == stalled:
                qd[i] = 0.0
                continue
            v = qd[i]
            net = tau[i] - grav[i] - p.viscous[i] * v
            fc = p.coulomb[i]
            if v == 0.0:
                if -fc <= net <= fc:   # stiction holds
                    continue
                net -= fc if net > 0 else -fc
            else:
                net -= fc if v > 0 else -fc
            v_new = v + net / p.inertia[i] * dt
            if v != 0.0 and v * v_new < 0.0:  # friction brought it to rest within the step
                v_new = 0.0
            x = q[i] + v_new * dt
            lo, hi = self.pmin[i], self.pmax[i]
            self.at_low[i] = x <= lo
            self.at_high[i] = x >= hi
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
        if not p.s4_actuated:
            q[S4] = -0.5 * q[E]
            qd[S4] = -0.5 * qd[E]


class Encoders:
    """Quantized joint encoders: counts = round(angle * counts_per_rev * gear_ratio / 2 pi).

    The velocity is the count difference over the sample period (counts/s), as firmware computes it.
    """

    def __init__(self, counts_per_rev: int = 4096, gear_ratio: float = 100.0):
        self.counts_per_rad = counts_per_rev * gear_ratio / (2.0 * math.pi)
        self.prev: list[int] | None = None

    def sample(self, q: list[float], period_s: float) -> tuple[list[int], list[float]]:
        k = self.counts_per_rad
        counts = [int(round(x * k)) for x in q]
        prev = self.prev if self.prev is not None else counts
        vel = [(c - p) / period_s for c, p in zip(counts, prev)]
        self.prev = counts
        return counts, vel
