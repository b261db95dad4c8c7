"""The angle converters C0 and C1 of the artificial synergy level (paper Eq. 5 and 6, corrected).

C0: wrist velocity (v_w m/s, phi rad, theta rad) -> rates of gamma_s, beta_s, gamma_e (rad/s).
C1: hand direction (phi, theta) -> alpha_s, gamma_w (rad), plus the branch choice the paper leaves out.

The scalar kernels (`*_scalar`) are numba-compiled and used by the per-tick step; the public functions
broadcast their arguments with numpy and run the same scalar kernels over the flattened arrays, so the
formula exists once. Equations, conventions and the branch rule: docs/synergy.md.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from armbridge.synergy.geometry import ArmGeometry

TWO_PI = 2.0 * math.pi


@njit(cache=True)
def c0_from_trig(cd, sd, ct, st, cb, sb, c_half, s_half, v_w, a, l):  # noqa: E741
    """C0 (Eq. 5) from precomputed cos/sin of (phi - gamma_s), theta, beta_s and gamma_e/2."""
    big_r = 2.0 * a + 2.0 * l * c_half
    rho = a + cb * big_r
    gs_dot = v_w * sd * ct / rho
    bs_dot = v_w * (st * cb - cd * ct * sb) / big_r
    ge_dot = -v_w * (st * sb + cd * ct * cb) / (l * s_half)
    return gs_dot, bs_dot, ge_dot


@njit(cache=True)
def c0_scalar(gs, bs, ge, v_w, phi, theta, a, l):  # noqa: E741
    """C0 for one sample: (gamma_s_dot, beta_s_dot, gamma_e_dot) rad/s.

    Singular at sin(gamma_e/2) = 0 (straight arm) and rho = 0 (wrist on the s1 axis); the limits stage
    keeps the arm away from both, here the result is just inf/NaN there.
    """
    d = phi - gs
    return c0_from_trig(math.cos(d), math.sin(d), math.cos(theta), math.sin(theta), math.cos(bs),
                        math.sin(bs), math.cos(0.5 * ge), math.sin(0.5 * ge), v_w, a, l)


@njit(cache=True)
def shoulder_direction_from_trig(cd, sd, ct, st, cb, sb):
    """(x1, y1, z1) of Eq. B.2 from precomputed cos/sin of (phi - gamma_s), theta, beta_s."""
    return cb * cd * ct + sb * st, sd * ct, sb * cd * ct - cb * st


@njit(cache=True)
def shoulder_direction_scalar(gs, bs, phi, theta):
    """(x1, y1, z1): the direction (phi, theta) expressed in the shoulder frame (Oxyz)_1 (Eq. B.2)."""
    d = phi - gs
    return shoulder_direction_from_trig(math.cos(d), math.sin(d), math.cos(theta), math.sin(theta),
                                        math.cos(bs), math.sin(bs))


@njit(cache=True)
def c1_scalar(gs, bs, ge, phi, theta):
    """C1 (Eq. 6 with atan2): (alpha_s, gamma_w) rad on the principal branch."""
    x1, y1, z1 = shoulder_direction_scalar(gs, bs, phi, theta)
    x1 = min(1.0, max(-1.0, x1))
    return math.atan2(z1, y1), math.acos(x1) - 0.5 * ge


@njit(cache=True)
def nearest_equivalent(angle, ref):
    """angle + 2πk closest to ref (ties go down)."""
    return angle - TWO_PI * math.floor((angle - ref) / TWO_PI + 0.5)


@njit(cache=True)
def _limit_violation(x, lo, hi):
    if x < lo:
        return lo - x
    if x > hi:
        return x - hi
    return 0.0


@njit(cache=True)
def _in_window(angle, lo, hi, ref):
    """The 2π-equivalent of angle inside [lo, hi] closest to ref, or the nearest-to-ref one if none fits."""
    best = nearest_equivalent(angle, ref)
    if lo <= best <= hi:
        return best
    cand = nearest_equivalent(angle, 0.5 * (lo + hi))
    if lo <= cand <= hi:
        # several may fit a window wider than 2π: take the one closest to ref among cand ± 2π
        out = cand
        for k in (-1.0, 1.0):
            c = cand + k * TWO_PI
            if lo <= c <= hi and abs(c - ref) < abs(out - ref):
                out = c
        return out
    return best


@njit(cache=True)
def c1_branch_scalar(gs, bs, ge, phi, theta, alpha_now, gamma_w_now, alpha_held,
                     a_lo, a_hi, w_lo, w_hi, x1_eps):
    """C1 with the branch choice: (alpha_s, gamma_w, branch, alpha_undefined, clamped).

    Candidates: (alpha, acos(x1) - ge/2) [branch 0] and (alpha + π, -acos(x1) - ge/2) [branch 1]. alpha is
    wrapped to the 2π-equivalent nearest the present alpha_now (inside [a_lo, a_hi] when one is). The
    branch inside the limits wins; between two admissible ones the one nearer the present state
    (|Δalpha| + |Δgamma_w|). When |x1| > 1 - x1_eps the hand lies along the shoulder-to-wrist axis and
    alpha is undefined: alpha_held is returned (the caller holds it) and gamma_w follows acos(x1).
    A result outside its window is clamped into it (clamped = True; the hand then misses the direction).
    """
    x1, y1, z1 = shoulder_direction_scalar(gs, bs, phi, theta)
    return c1_branch_from_x(x1, y1, z1, ge, alpha_now, gamma_w_now, alpha_held, a_lo, a_hi, w_lo, w_hi,
                            x1_eps)


@njit(cache=True)
def c1_select_from_x(x1, y1, z1, ge, alpha_now, gamma_w_now, alpha_held, a_lo, a_hi, w_lo, w_hi, x1_eps):
    """The entry choice of `c1_branch_from_x`, unclamped: (alpha_s, gamma_w, branch, undefined, violation).

    violation = how far (rad, summed over S3 and W) the chosen pair lies outside the window."""
    x1 = min(1.0, max(-1.0, x1))
    undefined = abs(x1) > 1.0 - x1_eps
    ac = math.acos(x1)
    if undefined:
        a0 = alpha_held
        a1 = alpha_held  # either sign of acos is the same direction when the hand is on the axis
    else:
        base = math.atan2(z1, y1)
        a0 = _in_window(base, a_lo, a_hi, alpha_now)
        a1 = _in_window(base + math.pi, a_lo, a_hi, alpha_now)
    g0 = ac - 0.5 * ge
    g1 = -ac - 0.5 * ge
    v0 = _limit_violation(a0, a_lo, a_hi) + _limit_violation(g0, w_lo, w_hi)
    v1 = _limit_violation(a1, a_lo, a_hi) + _limit_violation(g1, w_lo, w_hi)
    d0 = abs(a0 - alpha_now) + abs(g0 - gamma_w_now)
    d1 = abs(a1 - alpha_now) + abs(g1 - gamma_w_now)
    if v0 < v1 or (v0 == v1 and d0 <= d1):
        return a0, g0, 0, undefined, v0
    return a1, g1, 1, undefined, v1


@njit(cache=True)
def c1_branch_from_x(x1, y1, z1, ge, alpha_now, gamma_w_now, alpha_held, a_lo, a_hi, w_lo, w_hi, x1_eps):
    """`c1_branch_scalar` from the shoulder-frame direction (x1, y1, z1) of Eq. B.2."""
    al, gw, br, undefined, viol = c1_select_from_x(x1, y1, z1, ge, alpha_now, gamma_w_now, alpha_held,
                                                   a_lo, a_hi, w_lo, w_hi, x1_eps)
    clamped = viol > 0.0
    if clamped:
        al = min(a_hi, max(a_lo, al))
        gw = min(w_hi, max(w_lo, gw))
    return al, gw, br, undefined, clamped


@njit(cache=True)
def c1_continuous_from_x(x1, y1, z1, ge, alpha_prev, gamma_w_prev, x1_eps):
    """C1 continued from the previous solution: (alpha_s, gamma_w, branch, undefined), never clamped.

    The candidate nearest (|Δalpha| + |Δgamma_w|) the previous solution, alpha unwrapped to the
    2π-equivalent nearest alpha_prev: the joint limits take no part, so the solution never changes
    branch or wraps by itself (the caller handles the window). On the shoulder-to-wrist axis alpha_prev
    is held; passing through the axis, the nearest candidate is the other branch, as continuity wants.
    """
    x1 = min(1.0, max(-1.0, x1))
    undefined = abs(x1) > 1.0 - x1_eps
    ac = math.acos(x1)
    if undefined:
        a0 = alpha_prev
        a1 = alpha_prev
    else:
        a0 = nearest_equivalent(math.atan2(z1, y1), alpha_prev)
        a1 = nearest_equivalent(math.atan2(z1, y1) + math.pi, alpha_prev)
    g0 = ac - 0.5 * ge
    g1 = -ac - 0.5 * ge
    if abs(a0 - alpha_prev) + abs(g0 - gamma_w_prev) <= abs(a1 - alpha_prev) + abs(g1 - gamma_w_prev):
        return a0, g0, 0, undefined
    return a1, g1, 1, undefined


@njit(cache=True)
def c1_rates_from_x(x1, y1, z1, cd, sd, ct, cb, sb, branch, gs_dot, bs_dot, ge_dot):
    """(alpha_s_dot, gamma_w_dot) rad/s that the wrist joint rates cause with the direction held fixed.

    d/dt of C1 along gamma_s, beta_s, gamma_e at constant (phi, theta): (x1, y1, z1) of Eq. B.2 with
    cd, sd = cos, sin(phi - gamma_s), ct = cos(theta), cb, sb = cos, sin(beta_s); branch 0 or 1.
    dx1 = cb sd ct dgs - z1 dbs, dy1 = -cd ct dgs, dz1 = sb sd ct dgs + x1 dbs;
    dalpha = (y1 dz1 - z1 dy1) / (y1² + z1²), dgamma_w = ∓dx1 / sqrt(y1² + z1²) - dge/2.
    On the axis (y1² + z1² ~ 0) alpha is held: its rate is 0, gamma_w keeps only -dge/2.
    """
    dx1 = cb * sd * ct * gs_dot - z1 * bs_dot
    dy1 = -cd * ct * gs_dot
    dz1 = sb * sd * ct * gs_dot + x1 * bs_dot
    n2 = y1 * y1 + z1 * z1
    if n2 < 1e-12:
        return 0.0, -0.5 * ge_dot
    da = (y1 * dz1 - z1 * dy1) / n2
    dac = -dx1 / math.sqrt(n2)
    if branch == 0:
        return da, dac - 0.5 * ge_dot
    return da, -dac - 0.5 * ge_dot


# ---- vectorised public API ---------------------------------------------------------------------------
@njit(cache=True)
def _c0_loop(gs, bs, ge, vw, ph, th, a, l, out):  # noqa: E741
    for i in range(gs.shape[0]):
        r = c0_scalar(gs[i], bs[i], ge[i], vw[i], ph[i], th[i], a, l)
        out[i, 0], out[i, 1], out[i, 2] = r[0], r[1], r[2]


@njit(cache=True)
def _c1_loop(gs, bs, ge, ph, th, out):
    for i in range(gs.shape[0]):
        r = c1_scalar(gs[i], bs[i], ge[i], ph[i], th[i])
        out[i, 0], out[i, 1] = r[0], r[1]


@njit(cache=True)
def _c1b_loop(gs, bs, ge, ph, th, an, wn, lim, x1_eps, out, flags):
    for i in range(gs.shape[0]):
        al, gw, br, und, cl = c1_branch_scalar(gs[i], bs[i], ge[i], ph[i], th[i], an[i], wn[i], an[i],
                                               lim[0], lim[1], lim[2], lim[3], x1_eps)
        out[i, 0], out[i, 1] = al, gw
        flags[i, 0], flags[i, 1], flags[i, 2] = br, und, cl


def _flat(*arrays):
    b = np.broadcast_arrays(*[np.asarray(x, dtype=np.float64) for x in arrays])
    shape = b[0].shape
    return shape, [np.array(x, dtype=np.float64).reshape(-1) for x in b]


def _q_parts(q):
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 0 or q.shape[-1] != 5:
        raise ValueError(f"q must have last axis 5 (gamma_s, beta_s, alpha_s, gamma_e, gamma_w), got {q.shape}")
    return q


def c0(q, v_w, phi, theta, geometry: ArmGeometry = ArmGeometry()) -> np.ndarray:
    """C0: joint rates (gamma_s_dot, beta_s_dot, gamma_e_dot) rad/s, last axis 3.

    q: (..., 5) rad; v_w m/s, phi and theta rad, broadcast against q[..., 0]. The wrist then moves with
    v_w·(cos φ cos ϑ, sin φ cos ϑ, -sin ϑ) in (Oxyz)_0.
    """
    q = _q_parts(q)
    shape, (gs, bs, ge, vw, ph, th) = _flat(q[..., 0], q[..., 1], q[..., 3], v_w, phi, theta)
    out = np.empty((gs.shape[0], 3))
    _c0_loop(gs, bs, ge, vw, ph, th, float(geometry.a), float(geometry.l), out)
    return out.reshape(shape + (3,))


def c1(q, phi, theta) -> np.ndarray:
    """C1 on the principal branch: (alpha_s, gamma_w) rad, last axis 2 (Eq. 6, atan2 for the quadrant)."""
    q = _q_parts(q)
    shape, (gs, bs, ge, ph, th) = _flat(q[..., 0], q[..., 1], q[..., 3], phi, theta)
    out = np.empty((gs.shape[0], 2))
    _c1_loop(gs, bs, ge, ph, th, out)
    return out.reshape(shape + (2,))


def c1_branch(q, phi, theta, geometry: ArmGeometry = ArmGeometry(), x1_eps: float = 1e-6):
    """Branch-aware C1: (alpha_gamma (...,2) rad, branch (...) int 0|1, alpha_undefined, clamped).

    Picks the candidate continuous with the present state q[..., 2], q[..., 4] and inside the joint
    limits of S3 and W (see `c1_branch_scalar`). Where alpha is undefined the present alpha_s is held.
    """
    q = _q_parts(q)
    lim = geometry.limits
    shape, (gs, bs, ge, ph, th, an, wn) = _flat(q[..., 0], q[..., 1], q[..., 3], phi, theta,
                                                q[..., 2], q[..., 4])
    out = np.empty((gs.shape[0], 2))
    flags = np.empty((gs.shape[0], 3), dtype=np.int64)
    window = np.array([lim.s3.pos_min, lim.s3.pos_max, lim.w.pos_min, lim.w.pos_max])
    _c1b_loop(gs, bs, ge, ph, th, an, wn, window, float(x1_eps), out, flags)
    return (out.reshape(shape + (2,)), flags[:, 0].reshape(shape),
            flags[:, 1].astype(bool).reshape(shape), flags[:, 2].astype(bool).reshape(shape))
