"""Limits and singularities: one scale factor in [0, 1] for the whole commanded wrist velocity.

Scaling all three wrist-joint rates (gamma_s, beta_s, gamma_e; and S4 = -gamma_e/2 with them) by the
same factor keeps the direction of the wrist velocity: the wrist slows down along its path instead of
leaving it. Each constraint below gives an upper bound on the factor; the smallest wins and its name is
reported. The names (LIMIT_NAMES) are the "limit" field of /synergy/status (logs/README.md).
"""

# numba caches this module's kernels (cache=True) keyed by this file's mtime and size, and its cache
# names the module (armbridge.*): a change of import name must change the file, or old caches load.

from __future__ import annotations

import math
from dataclasses import dataclass, field

from numba import njit

#: The constraint that set a tick's scale (index = the code carried in the kernel's output).
LIMIT_NAMES = (
    "none",                # nothing limited the command
    "joint_velocity",      # a joint's |rate| would exceed vel_max
    "joint_acceleration",  # the change from the previous command would exceed acc_max·dt
    "joint_position",      # a joint is inside its position margin, moving toward the limit
    "workspace_edge",      # gamma_e -> its edge minimum: the straight arm (C0's singularity)
    "alpha_undefined",     # hand along the shoulder-to-wrist axis: alpha_s held (scale stays 1)
    "wrist_range",         # the hand direction needs alpha_s/gamma_w outside their limits: clamped
    "signal_invalid",      # stale, non-finite or out-of-range transducer sample: zero output
    "state_invalid",       # non-finite measured state or bad dt: zero output
    "inactive",            # not active (not armed): zero output
    "stop",                # movement type STOP: decelerating to rest
    "orientation_limit",   # C1's continuous alpha_s/gamma_w at the S3/W window edge: the wrist slows
)
NONE, JOINT_VELOCITY, JOINT_ACCELERATION, JOINT_POSITION, WORKSPACE_EDGE, ALPHA_UNDEFINED, \
    WRIST_RANGE, SIGNAL_INVALID, STATE_INVALID, INACTIVE, STOP, ORIENTATION_LIMIT = range(len(LIMIT_NAMES))


def _m(default, unit, lo, hi, doc):
    return field(default=default, metadata={"unit": unit, "min": lo, "max": hi, "doc": doc})


@dataclass(frozen=True)
class LimitMargins:
    """Margins of the limits stage."""

    position_margin: float = _m(0.15, "rad", 1e-3, 1.0,
                                "inside this distance of a position limit, motion toward it slows "
                                "linearly to zero at the limit")
    edge_gamma_e_min: float = _m(0.15, "rad", 1e-3, 1.0,
                                 "workspace edge: gamma_e below which the arm never straightens further")
    edge_margin: float = _m(0.35, "rad", 1e-3, 2.0,
                            "outward wrist motion slows linearly over this range of gamma_e above the edge")
    x1_eps: float = _m(1e-4, "", 1e-12, 0.1,
                       "|x1| > 1 - x1_eps: the hand lies along the shoulder-to-wrist axis, alpha_s held")
    rho_min: float = _m(0.02, "m", 1e-4, 1.0,
                        "wrist closer than this to the s1 axis: gamma_s singular, wrist motion stops")
    dt_max_s: float = _m(0.2, "s", 1e-4, 5.0, "a tick with dt above this is rejected (zero output)")


@njit(cache=True)
def position_factor(pos, rate, lo, hi, margin, dt, acc_max, vel_max):
    """Upper bound on the factor for a joint at pos moving at rate (rad/s) between lo and hi.

    Motion away from a limit is never limited. Toward it, the speed is bounded: vel_max·d/margin inside
    `margin` (linear to zero at the limit; a bound on the speed, not on the factor, so a joint that
    barely moves toward the limit does not stop the others), never faster
    than the braking speed sqrt(acc_max·d) (half the joint's deceleration stops it within the distance
    d left, so the acceleration stage can follow), never past the limit in one tick; beyond it: 0.
    """
    if rate > 0.0:
        d = hi - pos
    elif rate < 0.0:
        d = pos - lo
    else:
        return 1.0
    if d <= 0.0:
        return 0.0
    ar = abs(rate)
    return min(1.0, vel_max * d / (margin * ar), d / (ar * dt), math.sqrt(acc_max * d) / ar)


@njit(cache=True)
def velocity_factor(rate, vel_max):
    """Upper bound on the factor so that |factor·rate| <= vel_max."""
    ar = abs(rate)
    if ar <= vel_max:
        return 1.0
    return vel_max / ar


@njit(cache=True)
def edge_factor(gamma_e, gamma_e_rate, edge_min, edge_margin, dt, acc_max, vel_max):
    """Workspace edge: outward (gamma_e decreasing) motion slows to 0 at gamma_e = edge_min.

    |gamma_e_dot| <= vel_max·d/edge_margin (linear to zero over edge_margin), and never faster than the braking speed sqrt(acc_max·d) toward the edge.
    gamma_e_dot ∝ 1/sin(gamma_e/2), but gamma_e never gets below edge_min > 0, so the commanded rate stays
    finite (no spike); inward motion (gamma_e increasing) is always allowed.
    """
    if gamma_e_rate >= 0.0:
        return 1.0
    d = gamma_e - edge_min
    if d <= 0.0:
        return 0.0
    ar = abs(gamma_e_rate)
    return min(1.0, vel_max * d / (edge_margin * ar), d / (ar * dt), math.sqrt(acc_max * d) / ar)


@njit(cache=True)
def slew(prev, target, step_max):
    """prev moved toward target by at most step_max (per-joint acceleration limit)."""
    d = target - prev
    if d > step_max:
        return prev + step_max
    if d < -step_max:
        return prev - step_max
    return target


@njit(cache=True)
def clamp_position_step(pos, rate, lo, hi, dt):
    """Hard guard: the rate that keeps pos + rate·dt inside [lo, hi] (never further into a limit)."""
    if rate > 0.0 and pos + rate * dt > hi:
        return max(0.0, (hi - pos) / dt)
    if rate < 0.0 and pos + rate * dt < lo:
        return min(0.0, (lo - pos) / dt)
    return rate

