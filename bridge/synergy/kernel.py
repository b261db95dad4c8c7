"""The compiled per-tick kernel of the synergy level: one function over float64 vectors.

`step` runs it on one row and `step_batch` on many, so the two paths are bit-identical by construction.
Deterministic: no fastmath, no parallelism, no clock. Layout of the vectors: _layout.py.

Order of one tick (docs/synergy.md has the why):
 1. signals: validity (age, finite, range), deadband/gain/saturation, low-pass -> u, v_w (rest = 0), phi,
    theta
 2. gates: inactive / bad dt / non-finite measured state -> zero output
 3. switching network: mode from the selector; on entering a mode latch memory from the measured state
 4. bad signal -> zero output (memory kept, reference re-initialised from the measured state later)
 5. C0 at the measured q; ONE scale factor s from velocity, position and workspace-edge limits
 6. C1 chosen on entry, continued afterwards (never a branch change by itself); the alpha_s/gamma_w rates
    the wrist command causes bound s (vel_max, S3/W window: the wrist stops at the edge); references:
    measured on entry, held while v_w = 0, else C1 + offset (the offset shrinking with wrist travel),
    moving at most vel_max; set-point = reference rate + kp·error (capped by wrist travel)
 7. acceleration: the wrist group moves from the previous command toward s·C0 by one factor k;
    alpha_s, gamma_w, S4 slew per joint; hard position guard; velocity clip
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from armbridge.synergy._layout import (
    C_A, C_BLEND_M, C_CH, C_DT_MAX, C_EDGE_MARGIN, C_EDGE_MIN, C_KP_OR, C_KP_S4, C_L, C_LIM, C_MAP_U,
    C_MAX_AGE, C_PHI_C, C_PHI_R, C_POS_MARGIN, C_RHO_MIN, C_S4_ACT, C_SIGNED, C_TH_C, C_TH_R, C_V_MAX,
    C_V_REST, C_X1_EPS, CH_CUTOFF, CH_DEADBAND, CH_FULL, CH_GAIN, CH_NEUTRAL, CH_SAT, CH_VMAX, CH_VMIN,
    I_ACTIVE, I_AGE, I_DT, I_Q, I_QD, I_RAW, I_S4, I_SEL, N_OUT, O_CMD, O_LIMIT, O_MEM_ALPHA, O_MEM_GAMMA,
    O_MEM_PHI, O_MEM_THETA, O_MODE, O_PHI, O_REASON, O_REASON_ARG, O_REF_A, O_REF_G, O_SCALE, O_THETA,
    O_U, O_VALID, O_VW, O_WV, R_AGE, R_ALPHA_UNDEF, R_DT, R_HOLD, R_INACTIVE, R_NONFINITE, R_OK,
    R_RAW_NAN, R_RAW_RANGE, R_RHO, R_S3_WINDOW, R_SELECTOR, R_STALE, R_STATE, R_STOP, R_W_WINDOW,
    R_WRIST_RANGE, S_FILT, S_HOLD, S_LATCHED, S_LP_A, S_LP_DT, S_LP_FC, S_MEM_ALPHA, S_MEM_GAMMA,
    S_MEM_PHI, S_MEM_THETA, S_MODE, S_OFF_A, S_OFF_G, S_PREV, S_PRIMED, S_REF_A, S_REF_G, S_REF_VALID,
    S_TGT_A, S_TGT_G, S_WAS_ACTIVE, S_WSPEED,
)
from armbridge.synergy.converters import (
    c0_from_trig, c1_continuous_from_x, c1_rates_from_x, c1_select_from_x, shoulder_direction_from_trig,
)
from armbridge.synergy.limits import (
    ALPHA_UNDEFINED, INACTIVE, JOINT_ACCELERATION, JOINT_POSITION, JOINT_VELOCITY, NONE, ORIENTATION_LIMIT,
    SIGNAL_INVALID, STATE_INVALID, STOP, WORKSPACE_EDGE, WRIST_RANGE, clamp_position_step, edge_factor, position_factor,
    slew, velocity_factor,
)
from armbridge.synergy.signals import lowpass_alpha, normalise_scalar, rest_deadband
from armbridge.synergy.switching import blend_toward_zero, hand_angles_scalar, selector_to_mode
from armbridge.drivers.names import MovementType

# plain ints: numba compiles module-level ints into the kernel as constants
M_STOP, M_TANGENTIAL, M_TRANSLATORY, M_FIXED = (int(MovementType.STOP), int(MovementType.TANGENTIAL),
                                                int(MovementType.TRANSLATORY), int(MovementType.FIXED_HAND))
HALF_PI = 0.5 * math.pi


@njit(cache=True)
def _lim(cfg, slot, k):
    return cfg[C_LIM + 4 * slot + k]


@njit(cache=True)
def _zero_out(st, out, limit, reason, arg):
    """Zero set-points; the previous command becomes zero (a restart ramps up from rest)."""
    for j in range(6):
        out[O_CMD + j] = 0.0
        st[S_PREV + j] = 0.0
    st[S_WSPEED] = 0.0
    st[S_HOLD] = 0.0
    for j in range(3):
        out[O_WV + j] = 0.0
    out[O_SCALE] = 0.0
    out[O_LIMIT] = limit
    out[O_REASON] = reason
    out[O_REASON_ARG] = arg
    st[S_REF_VALID] = 0.0  # the next good tick re-initialises the references from the measured state


@njit(cache=True)
def _report_memory(st, out, mode):
    if st[S_LATCHED] != 0.0 and mode == M_TRANSLATORY:
        out[O_MEM_PHI] = st[S_MEM_PHI]
        out[O_MEM_THETA] = st[S_MEM_THETA]
    if st[S_LATCHED] != 0.0 and mode == M_FIXED:
        out[O_MEM_ALPHA] = st[S_MEM_ALPHA]
        out[O_MEM_GAMMA] = st[S_MEM_GAMMA]


@njit(cache=True)
def tick(cfg, st, inp, out):
    """One tick: reads cfg and inp, updates st in place, writes out. See the module docstring."""
    nan = np.nan
    for i in range(N_OUT):
        out[i] = 0.0
    out[O_MEM_PHI] = nan
    out[O_MEM_THETA] = nan
    out[O_MEM_ALPHA] = nan
    out[O_MEM_GAMMA] = nan
    out[O_REF_A] = nan
    out[O_REF_G] = nan
    out[O_REASON_ARG] = -1.0

    dt = inp[I_DT]
    dt_ok = math.isfinite(dt) and dt > 0.0 and dt <= cfg[C_DT_MAX]
    active = inp[I_ACTIVE] == 1.0
    mode, sel_ok = selector_to_mode(inp[I_SEL])
    out[O_MODE] = mode
    s4_act = cfg[C_S4_ACT] != 0.0

    # ---- 1. signals ---------------------------------------------------------------------------------
    sig_reason = R_OK
    sig_arg = -1
    age = inp[I_AGE]
    if not (math.isfinite(age) and age >= 0.0):
        sig_reason = R_AGE
    elif age > cfg[C_MAX_AGE]:
        sig_reason = R_STALE
    for k in range(3):
        ch = int(cfg[C_MAP_U + k])
        raw = inp[I_RAW + ch]
        b = C_CH + 8 * ch
        if sig_reason == R_OK:
            if not math.isfinite(raw):
                sig_reason = R_RAW_NAN
                sig_arg = ch
            elif raw < cfg[b + CH_VMIN] or raw > cfg[b + CH_VMAX]:
                sig_reason = R_RAW_RANGE
                sig_arg = ch
            else:
                out[O_U + k] = normalise_scalar(raw, cfg[b + CH_NEUTRAL], cfg[b + CH_DEADBAND],
                                                cfg[b + CH_FULL], cfg[b + CH_GAIN], cfg[b + CH_SAT])
    sig_ok = sig_reason == R_OK and dt_ok  # the low-pass needs a good dt
    v_w = 0.0
    phi = nan
    theta = nan
    if sig_ok:
        if st[S_PRIMED] == 0.0:
            # (re)start the filters at the sample: no lag transient after a gap
            for k in range(3):
                st[S_FILT + k] = out[O_U + k]
            st[S_PRIMED] = 1.0
        else:
            for k in range(3):
                fc = cfg[C_CH + 8 * int(cfg[C_MAP_U + k]) + CH_CUTOFF]
                # exp() only when dt or the cutoff changed (cached in the state, keyed by both)
                if dt != st[S_LP_DT] or fc != st[S_LP_FC + k]:
                    st[S_LP_A + k] = lowpass_alpha(fc, dt)
                    st[S_LP_FC + k] = fc
                st[S_FILT + k] = st[S_FILT + k] + st[S_LP_A + k] * (out[O_U + k] - st[S_FILT + k])
            st[S_LP_DT] = dt
        u1 = st[S_FILT]
        u2 = st[S_FILT + 1]
        u3 = st[S_FILT + 2]
        for k in range(3):
            out[O_U + k] = st[S_FILT + k]
        if cfg[C_SIGNED] != 0.0:
            v_w = cfg[C_V_MAX] * u1
        else:
            v_w = cfg[C_V_MAX] * max(u1, 0.0)
        # rest is exactly 0: the low-pass's tail after a release and what arming calls neutral move nothing
        v_w = rest_deadband(v_w, cfg[C_V_REST], cfg[C_V_MAX])
        phi = cfg[C_PHI_C] + u2 * cfg[C_PHI_R]
        theta = min(HALF_PI, max(-HALF_PI, cfg[C_TH_C] + u3 * cfg[C_TH_R]))
        out[O_VALID] = 1.0
    else:
        st[S_PRIMED] = 0.0
        for k in range(3):
            out[O_U + k] = nan
    out[O_VW] = v_w
    out[O_PHI] = phi
    out[O_THETA] = theta

    # ---- 2. gates -----------------------------------------------------------------------------------
    if not active:
        _zero_out(st, out, INACTIVE, R_INACTIVE, -1)
        st[S_WAS_ACTIVE] = 0.0
        st[S_LATCHED] = 0.0
        st[S_MODE] = mode
        return
    if not dt_ok:
        _zero_out(st, out, STATE_INVALID, R_DT, -1)
        _report_memory(st, out, int(st[S_MODE]))
        return
    q_ok = True
    for j in range(5):
        if not (math.isfinite(inp[I_Q + j]) and math.isfinite(inp[I_QD + j])):
            q_ok = False
    if s4_act and not math.isfinite(inp[I_S4]):
        q_ok = False
    if not q_ok:
        _zero_out(st, out, STATE_INVALID, R_STATE, -1)
        _report_memory(st, out, int(st[S_MODE]))
        return

    gs = inp[I_Q]
    bs = inp[I_Q + 1]
    al = inp[I_Q + 2]
    ge = inp[I_Q + 3]
    gw = inp[I_Q + 4]
    s4_pos = inp[I_S4] if s4_act else -0.5 * ge
    # trigonometry of the measured arm, once per tick (C0, C1 and the commanded wrist velocity share it)
    cgs = math.cos(gs)
    sgs = math.sin(gs)
    cbs = math.cos(bs)
    sbs = math.sin(bs)
    c_half = math.cos(0.5 * ge)
    s_half = math.sin(0.5 * ge)
    cph = math.cos(phi)
    sph = math.sin(phi)
    cth = math.cos(theta)
    sth = math.sin(theta)

    # ---- 3. switching network and memory elements ---------------------------------------------------
    if mode != int(st[S_MODE]) or st[S_WAS_ACTIVE] == 0.0:
        st[S_LATCHED] = 0.0
        st[S_REF_VALID] = 0.0
    st[S_MODE] = mode
    st[S_WAS_ACTIVE] = 1.0
    if st[S_LATCHED] == 0.0:
        if mode == M_TRANSLATORY:
            p0, t0 = hand_angles_scalar(gs, bs, al, ge, gw)
            st[S_MEM_PHI] = p0
            st[S_MEM_THETA] = t0
        elif mode == M_FIXED:
            st[S_MEM_ALPHA] = al
            st[S_MEM_GAMMA] = gw
        st[S_LATCHED] = 1.0
    _report_memory(st, out, mode)

    # ---- 4. bad signal or selector: zero speed -------------------------------------------------------
    if not sig_ok:
        _zero_out(st, out, SIGNAL_INVALID, sig_reason, sig_arg)
        return
    if not sel_ok:
        _zero_out(st, out, SIGNAL_INVALID, R_SELECTOR, -1)
        return

    a = cfg[C_A]
    l = cfg[C_L]  # noqa: E741
    pos_margin = cfg[C_POS_MARGIN]
    limit = NONE
    reason = R_OK
    s = 1.0
    t0 = 0.0
    t1 = 0.0
    t2 = 0.0
    t3 = 0.0
    t4 = 0.0
    ref_a = nan
    ref_g = nan
    ta = nan
    tg = nan
    und = False
    br = 0
    clamped = False
    hold = False
    or_reason = R_OK
    corr_max = 0.0   # STOP: no correction (the set-points only decelerate)
    st[S_HOLD] = 0.0

    if mode == M_STOP:
        limit = STOP
        s = 0.0
        reason = R_STOP
        st[S_REF_VALID] = 0.0
    else:
        # ---- 5. C0 and the wrist scale factor ----------------------------------------------------------
        big_r = 2.0 * a + 2.0 * l * c_half
        rho = a + cbs * big_r
        cd = cph * cgs + sph * sgs  # cos(phi - gamma_s)
        sd = sph * cgs - cph * sgs  # sin(phi - gamma_s)
        if v_w != 0.0:
            g0, g1, g3 = c0_from_trig(cd, sd, cth, sth, cbs, sbs, c_half, s_half, v_w, a, l)
        else:
            g0, g1, g3 = 0.0, 0.0, 0.0
        if rho < cfg[C_RHO_MIN]:
            s = 0.0
            limit = WORKSPACE_EDGE
            reason = R_RHO
            g0, g1, g3 = 0.0, 0.0, 0.0
        elif not (math.isfinite(g0) and math.isfinite(g1) and math.isfinite(g3)):
            s = 0.0
            limit = WORKSPACE_EDGE
            reason = R_NONFINITE
            g0, g1, g3 = 0.0, 0.0, 0.0
        else:
            for j in range(4):
                if j == 0:
                    slot, r, p = 0, g0, gs
                elif j == 1:
                    slot, r, p = 1, g1, bs
                elif j == 2:
                    slot, r, p = 3, g3, ge
                else:
                    slot, r, p = 5, -0.5 * g3, s4_pos  # S4 moves with gamma_e, actuated or not
                f = velocity_factor(r, _lim(cfg, slot, 2))
                if f < s:
                    s = f
                    limit = JOINT_VELOCITY
                f = position_factor(p, r, _lim(cfg, slot, 0), _lim(cfg, slot, 1), pos_margin, dt,
                                    _lim(cfg, slot, 3), _lim(cfg, slot, 2))
                if f < s:
                    s = f
                    limit = JOINT_POSITION
            f = edge_factor(ge, g3, cfg[C_EDGE_MIN], cfg[C_EDGE_MARGIN], dt, _lim(cfg, 3, 3),
                            _lim(cfg, 3, 2))
            if f < s:
                s = f
                limit = WORKSPACE_EDGE
        t0 = s * g0
        t1 = s * g1
        t3 = s * g3

        # ---- 6. orientation references ------------------------------------------------------------------
        ref_valid = st[S_REF_VALID] != 0.0
        # The wrist at rest: the hand direction is undefined (tangential) or constant (translatory),
        # so the memory element holds alpha_s, gamma_w: at neutral nothing moves, in any type.
        hold = v_w == 0.0
        # Corrections (entry offset, kp feedback) advance only with the wrist's travel: stopping the
        # signal stops all motion. The previous command's wrist speed is this tick's travel rate.
        corr_max = cfg[C_BLEND_M] * st[S_WSPEED]
        a_lo = _lim(cfg, 2, 0)
        a_hi = _lim(cfg, 2, 1)
        w_lo = _lim(cfg, 4, 0)
        w_hi = _lim(cfg, 4, 1)
        ra = 0.0
        rg = 0.0
        if mode == M_FIXED:
            tu_a = st[S_MEM_ALPHA]
            tu_g = st[S_MEM_GAMMA]
        else:
            if mode == M_TANGENTIAL:
                xd, xs, xct, xst = cd, sd, cth, sth
            else:
                dm = st[S_MEM_PHI] - gs
                xd, xs = math.cos(dm), math.sin(dm)
                xct, xst = math.cos(st[S_MEM_THETA]), math.sin(st[S_MEM_THETA])
            x1, y1, z1 = shoulder_direction_from_trig(xd, xs, xct, xst, cbs, sbs)
            if ref_valid:
                # continuity with C1's previous solution only: never a branch change or a wrap
                tu_a, tu_g, br, und = c1_continuous_from_x(x1, y1, z1, ge, st[S_TGT_A], st[S_TGT_G],
                                                           cfg[C_X1_EPS])
            else:
                # entry: the branch inside the window, nearer the measured state (the offset absorbs it)
                tu_a, tu_g, br, und, _v = c1_select_from_x(x1, y1, z1, ge, al, gw, al, a_lo, a_hi, w_lo,
                                                           w_hi, cfg[C_X1_EPS])
            # the orientation rates the wrist command causes: they must stay within the joints'
            # speed, and C1's solution must not be carried out of the S3/W window
            ra, rg = c1_rates_from_x(x1, y1, z1, xd, xs, xct, cbs, sbs, br, t0, t1, t3)
            if und:
                ra = 0.0
        ta = min(a_hi, max(a_lo, tu_a))
        tg = min(w_hi, max(w_lo, tu_g))
        clamped = (ta != tu_a or tg != tu_g) and not hold   # held: C1's target is not followed
        und = und and not hold
        or_reason = R_OK
        if ra != 0.0 or rg != 0.0:
            # factors relative to the command s·C0 these rates come from (both scale with it)
            fv = min(velocity_factor(ra, _lim(cfg, 2, 2)), velocity_factor(rg, _lim(cfg, 4, 2)))
            fa = position_factor(ta, ra, a_lo, a_hi, pos_margin, dt, _lim(cfg, 2, 3), _lim(cfg, 2, 2))
            fw = position_factor(tg, rg, w_lo, w_hi, pos_margin, dt, _lim(cfg, 4, 3), _lim(cfg, 4, 2))
            f = min(fv, fa, fw)
            if f < 1.0:
                t0 *= f
                t1 *= f
                t3 *= f
                s *= f
                if fv <= min(fa, fw):
                    limit = JOINT_VELOCITY
                else:
                    limit = ORIENTATION_LIMIT
                    or_reason = R_S3_WINDOW if fa <= fw else R_W_WINDOW
        if not ref_valid:
            # entry: the reference starts at the measured state, bit for bit
            ref_a = al
            ref_g = gw
            prev_a = al
            prev_g = gw
            off_a = al - ta
            off_g = gw - tg
            st[S_REF_VALID] = 1.0
        else:
            prev_a = st[S_REF_A]
            prev_g = st[S_REF_G]
            if hold:
                ref_a = prev_a
                ref_g = prev_g
                off_a = prev_a - ta   # leaving the hold continues from the held value
                off_g = prev_g - tg
            else:
                step_b = cfg[C_BLEND_M] * st[S_WSPEED] * dt
                off_a = blend_toward_zero(st[S_OFF_A], step_b)
                off_g = blend_toward_zero(st[S_OFF_G], step_b)
                # a reference moves at most at its joint's vel_max: it never jumps
                sa = _lim(cfg, 2, 2) * dt
                sg = _lim(cfg, 4, 2) * dt
                ref_a = slew(prev_a, min(a_hi, max(a_lo, ta + off_a)), sa)
                ref_g = slew(prev_g, min(w_hi, max(w_lo, tg + off_g)), sg)
        kp = cfg[C_KP_OR]
        t2 = (ref_a - prev_a) / dt + min(corr_max, max(-corr_max, kp * (ref_a - al)))
        t4 = (ref_g - prev_g) / dt + min(corr_max, max(-corr_max, kp * (ref_g - gw)))
        t2 *= velocity_factor(t2, _lim(cfg, 2, 2))
        t2 *= position_factor(al, t2, _lim(cfg, 2, 0), _lim(cfg, 2, 1), pos_margin, dt, _lim(cfg, 2, 3),
                                 _lim(cfg, 2, 2))
        t4 *= velocity_factor(t4, _lim(cfg, 4, 2))
        t4 *= position_factor(gw, t4, _lim(cfg, 4, 0), _lim(cfg, 4, 1), pos_margin, dt, _lim(cfg, 4, 3),
                                 _lim(cfg, 4, 2))
        st[S_OFF_A] = off_a
        st[S_OFF_G] = off_g
        st[S_REF_A] = ref_a
        st[S_REF_G] = ref_g
        st[S_TGT_A] = tu_a
        st[S_TGT_G] = tu_g
        out[O_REF_A] = ref_a
        out[O_REF_G] = ref_g
        if hold:
            st[S_HOLD] = 1.0
            if mode != M_FIXED:   # the memory element M holds alpha_s, gamma_w
                out[O_MEM_ALPHA] = ref_a
                out[O_MEM_GAMMA] = ref_g

    # ---- 7. acceleration, hard position guard, velocity clip --------------------------------------------
    p0 = st[S_PREV]
    p1 = st[S_PREV + 1]
    p3 = st[S_PREV + 3]
    k = 1.0
    for j in range(4):
        if j == 0:
            d, amax = t0 - p0, _lim(cfg, 0, 3)
        elif j == 1:
            d, amax = t1 - p1, _lim(cfg, 1, 3)
        elif j == 2:
            d, amax = t3 - p3, _lim(cfg, 3, 3)
        else:
            d, amax = -0.5 * (t3 - p3), _lim(cfg, 5, 3)
        ad = abs(d)
        if ad > amax * dt:
            k = min(k, amax * dt / ad)
    c0v = p0 + k * (t0 - p0)
    c1v = p1 + k * (t1 - p1)
    c3v = p3 + k * (t3 - p3)
    # hard guard, one factor for the group so the direction of what is commanded is kept
    fg = 1.0
    for j in range(3):
        if j == 0:
            slot, r, p = 0, c0v, gs
        elif j == 1:
            slot, r, p = 1, c1v, bs
        else:
            slot, r, p = 3, c3v, ge
        if r != 0.0:
            lo = _lim(cfg, slot, 0)
            if slot == 3:
                lo = max(lo, cfg[C_EDGE_MIN])  # the workspace edge is a hard floor for gamma_e too
            rr = clamp_position_step(p, r, lo, _lim(cfg, slot, 1), dt)
            fg = min(fg, rr / r)
    rr = clamp_position_step(s4_pos, -0.5 * c3v, _lim(cfg, 5, 0), _lim(cfg, 5, 1), dt)
    if c3v != 0.0:
        fg = min(fg, rr / (-0.5 * c3v))
    if fg < 1.0:
        c0v *= fg
        c1v *= fg
        c3v *= fg
        if mode != M_STOP:
            limit = JOINT_POSITION
    c2v = slew(st[S_PREV + 2], t2, _lim(cfg, 2, 3) * dt)
    c2v = clamp_position_step(al, c2v, _lim(cfg, 2, 0), _lim(cfg, 2, 1), dt)
    c4v = slew(st[S_PREV + 4], t4, _lim(cfg, 4, 3) * dt)
    c4v = clamp_position_step(gw, c4v, _lim(cfg, 4, 0), _lim(cfg, 4, 1), dt)
    if s4_act:
        t5 = -0.5 * c3v + min(corr_max, max(-corr_max, cfg[C_KP_S4] * (-0.5 * ge - s4_pos)))
        c5v = slew(st[S_PREV + 5], t5, _lim(cfg, 5, 3) * dt)
        c5v = clamp_position_step(s4_pos, c5v, _lim(cfg, 5, 0), _lim(cfg, 5, 1), dt)
    else:
        c5v = 0.0
    out[O_CMD] = c0v
    out[O_CMD + 1] = c1v
    out[O_CMD + 2] = c2v
    out[O_CMD + 3] = c3v
    out[O_CMD + 4] = c4v
    out[O_CMD + 5] = c5v
    finite = True
    for j in range(6):
        vmax = _lim(cfg, j, 2)
        out[O_CMD + j] = min(vmax, max(-vmax, out[O_CMD + j]))  # safety net; a no-op by design
        if not math.isfinite(out[O_CMD + j]):
            finite = False
    if not finite:
        _zero_out(st, out, STATE_INVALID, R_NONFINITE, -1)
        return

    # commanded wrist velocity (A.2) from what is actually sent
    big_r = 2.0 * a + 2.0 * l * c_half
    rho = a + cbs * big_r
    c0o = out[O_CMD]
    c1o = out[O_CMD + 1]
    c3o = out[O_CMD + 3]
    dr = -l * s_half * c3o
    drho = -sbs * big_r * c1o + cbs * dr
    wx = cgs * drho - sgs * rho * c0o
    wy = sgs * drho + cgs * rho * c0o
    wz = -cbs * big_r * c1o - sbs * dr
    out[O_WV] = wx
    out[O_WV + 1] = wy
    out[O_WV + 2] = wz
    if mode != M_STOP and v_w != 0.0:
        vx = v_w * cph * cth
        vy = v_w * sph * cth
        vz = -v_w * sth
        sc = (wx * vx + wy * vy + wz * vz) / (v_w * v_w)
        sc = min(1.0, max(0.0, sc))
        if sc < s * (1.0 - 1e-9) and limit != JOINT_POSITION:
            limit = JOINT_ACCELERATION
    else:
        sc = s
    out[O_SCALE] = sc
    if limit == NONE and und:
        limit = ALPHA_UNDEFINED
    elif limit == NONE and clamped:
        limit = WRIST_RANGE
    if reason == R_OK:
        if or_reason != R_OK and limit == ORIENTATION_LIMIT:
            reason = or_reason
        elif hold:
            reason = R_HOLD
        elif und:
            reason = R_ALPHA_UNDEF
        elif clamped:
            reason = R_WRIST_RANGE
    out[O_LIMIT] = limit
    out[O_REASON] = reason
    for j in range(6):
        st[S_PREV + j] = out[O_CMD + j]
    st[S_WSPEED] = math.sqrt(wx * wx + wy * wy + wz * wz)


@njit(cache=True)
def run_batch(cfg, st, inp, out):
    """tick() over the rows of inp (N, N_INP) into out (N, N_OUT), carrying st."""
    for i in range(inp.shape[0]):
        tick(cfg, st, inp[i], out[i])
