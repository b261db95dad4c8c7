"""The switching network S and the memory elements M (paper Fig. 4).

The patient's selector chooses the movement type:
- TANGENTIAL: C0 + C1 fed with the live (phi, theta): the hand stays colinear with the wrist velocity.
- TRANSLATORY: C0 live, C1 fed with (phi0, theta0) held in memory: the hand keeps its world direction.
- FIXED_HAND: C0 only; alpha_s and gamma_w held at alpha_s(t0), gamma_w(t0).
- STOP: every set-point decelerates to zero.

Memory latches from the MEASURED state on entering a type (translatory: the hand's present world
direction from the encoders; fixed: the measured alpha_s, gamma_w), so a switch never jumps. Tangential
has no memory, but its reference starts at the measured alpha_s, gamma_w too: the offset to C1's value
is blended out in proportion to the wrist's travel (`blend_per_m`), never by elapsed time alone.
While the wrist is at rest (v_w = 0; `mapping.v_w_rest`) the hand direction is undefined: a memory
element holds alpha_s, gamma_w in every type, so nothing moves at neutral.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from numba import njit

from armbridge.drivers.names import MovementType  # noqa: F401  (defined with the protocol; armbridge.synergy exports it)


def _m(default, unit, lo, hi, doc):
    return field(default=default, metadata={"unit": unit, "min": lo, "max": hi, "doc": doc})


@dataclass(frozen=True)
class Gains:
    """Gains turning position references (alpha_s, gamma_w, S4) into velocity set-points."""

    kp_orientation: float = _m(8.0, "1/s", 0.0, 200.0,
                               "alpha_s/gamma_w set-point = reference rate + kp·(reference - measured)")
    kp_s4: float = _m(8.0, "1/s", 0.0, 200.0,
                      "actuated S4: set-point = -gamma_e_dot/2 + kp_s4·(-gamma_e/2 - S4 measured)")
    blend_per_m: float = _m(20.0, "rad/m", 0.0, 1000.0,
                            "a reference's offset to C1 (entry, hold) shrinks by this per metre of wrist "
                            "travel; kp corrections are capped at blend_per_m x wrist speed")


@njit(cache=True)
def hand_angles_scalar(gs, bs, al, ge, gw):
    """(phi, theta) of the hand's world direction for joint positions q (closed form of the chain).

    phi = atan2(y, x), theta = -asin(z); with the hand vertical phi is atan2 of ~0 (arbitrary, harmless:
    C1 then does not depend on it).
    """
    g = 0.5 * ge + gw
    sg = math.sin(g)
    x1, y1, z1 = math.cos(g), math.cos(al) * sg, math.sin(al) * sg
    cb, sb = math.cos(bs), math.sin(bs)
    xb = cb * x1 + sb * z1
    zb = -sb * x1 + cb * z1
    cs, ss = math.cos(gs), math.sin(gs)
    x = cs * xb - ss * y1
    y = ss * xb + cs * y1
    return math.atan2(y, x), math.asin(min(1.0, max(-1.0, -zb)))


@njit(cache=True)
def selector_to_mode(selector):
    """Selector value -> (mode code, valid). Anything but an exact 0..3 is STOP, invalid."""
    if not math.isfinite(selector):
        return 0, False
    k = int(selector)
    if float(k) != selector or k < 0 or k > 3:
        return 0, False
    return k, True


@njit(cache=True)
def blend_toward_zero(offset, step):
    """The memory offset decayed toward 0 by at most step (linear blend, no overshoot)."""
    if offset > step:
        return offset - step
    if offset < -step:
        return offset + step
    return 0.0
