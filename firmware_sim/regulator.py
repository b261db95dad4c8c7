"""Per-joint PI velocity regulator with anti-windup by clamping and torque saturation. Pure computation.

Clamping (conditional integration): the integrator stops integrating while the output is saturated and
the error would push it further into saturation, and while the joint sits on a hard stop and the error
pushes into the stop. So a step that needs more than the torque limit does not wind the integrator up,
and the response does not overshoot once the output leaves saturation.

`pi_update` is the law, compiled (numba) so the simulator's period kernel (armbridge.firmware_sim.dynamics) runs
the very same code; `PIRegulator` holds one joint's state for callers that step a joint by hand.
"""

# numba caches this module's kernels (cache=True) keyed by this file's mtime and size, and its cache
# names the module (armbridge.*): a change of import name must change the file, or old caches load.

from __future__ import annotations

from numba import njit


@njit(cache=True)
def pi_update(kp, ki, tmax, integ, v_ref, v, dt, blocked_dir):
    """One step: (tau N*m, new integral, saturated). e = v_ref - v (rad/s); `blocked_dir` is -1/+1 when a
    hard stop blocks motion that way, else 0."""
    e = v_ref - v
    trial = integ + e * dt
    u = kp * e + ki * trial
    pushes_stop = (blocked_dir > 0 and e > 0) or (blocked_dir < 0 and e < 0)
    if not ((u > tmax and e > 0) or (u < -tmax and e < 0) or pushes_stop):
        integ = trial
    u = kp * e + ki * integ
    if u > tmax:
        return tmax, integ, True
    if u < -tmax:
        return -tmax, integ, True
    return u, integ, False


class PIRegulator:
    """One joint: tau = clamp(kp * e + ki * integral(e), -tmax, tmax), e = v_ref - v (rad/s -> N*m)."""

    __slots__ = ("kp", "ki", "tmax", "integ", "saturated")

    def __init__(self, kp: float, ki: float, tmax: float):
        self.kp, self.ki, self.tmax = kp, ki, tmax
        self.integ = 0.0
        self.saturated = False

    def reset(self, preload_torque: float = 0.0) -> None:
        """Zero the state; `preload_torque` starts the integral term there (gravity hold at brake release)."""
        self.integ = preload_torque / self.ki if self.ki > 0 else 0.0
        self.saturated = False

    def update(self, v_ref: float, v: float, dt: float, blocked_dir: int = 0) -> float:
        """One step; `blocked_dir` is -1/+1 when a hard stop blocks motion that way, else 0."""
        u, self.integ, self.saturated = pi_update(float(self.kp), float(self.ki), float(self.tmax),
                                                  float(self.integ), float(v_ref), float(v), float(dt),
                                                  int(blocked_dir))
        return u
