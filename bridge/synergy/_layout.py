"""Index layout of the float64 vectors the compiled kernel works on (config, state, inputs, outputs).

Private: the dataclasses in config.py / step.py pack and unpack these. Module-level ints are
compile-time constants for numba.
"""

# ---- config vector ----------------------------------------------------------------------------------
C_A, C_L, C_S4_ACT = 0, 1, 2
C_LIM = 3            # + 4*slot + (0 pos_min, 1 pos_max, 2 vel_max, 3 acc_max), slots S1 S2 S3 E W S4
C_CH = 27            # + 8*channel + CH_* below, raw channels 0..3
CH_NEUTRAL, CH_DEADBAND, CH_FULL, CH_GAIN, CH_CUTOFF, CH_SAT, CH_VMIN, CH_VMAX = range(8)
C_MAP_U = 59         # + k: raw channel of u(k+1)
C_V_MAX, C_SIGNED, C_PHI_C, C_PHI_R, C_TH_C, C_TH_R, C_MAX_AGE = range(62, 69)
C_KP_OR, C_KP_S4, C_BLEND_M = 69, 70, 71   # C_BLEND_M: gains.blend_per_m (rad/m)
C_POS_MARGIN, C_EDGE_MIN, C_EDGE_MARGIN, C_X1_EPS, C_RHO_MIN, C_DT_MAX = range(72, 78)
C_V_REST = 78        # mapping.v_w_rest (m/s)
N_CFG = 79

# ---- inputs -----------------------------------------------------------------------------------------
I_DT = 0
I_Q = 1              # 5: gamma_s, beta_s, alpha_s, gamma_e, gamma_w
I_QD = 6             # 5
I_S4 = 11
I_RAW = 12           # 4
I_AGE, I_SEL, I_ACTIVE = 16, 17, 18
N_INP = 19

# ---- state ------------------------------------------------------------------------------------------
S_MODE, S_WAS_ACTIVE, S_PRIMED = 0, 1, 2
S_FILT = 3           # 3 low-pass states (u1, u2, u3)
S_LATCHED, S_MEM_PHI, S_MEM_THETA, S_MEM_ALPHA, S_MEM_GAMMA = 6, 7, 8, 9, 10
S_REF_VALID, S_REF_A, S_REF_G, S_TGT_A, S_OFF_A, S_OFF_G = 11, 12, 13, 14, 15, 16
S_PREV = 17          # 6 previous commanded slot velocities
S_TGT_G = 23
S_LP_DT = 24         # low-pass coefficient cache: dt it was computed for,
S_LP_FC = 25         # 3 cutoffs (Hz) it was computed for,
S_LP_A = 28          # 3 coefficients
S_WSPEED = 31        # |commanded wrist velocity| of the previous tick (m/s): the wrist travel that
                     # corrections (entry offset, kp feedback) may advance with
S_HOLD = 32          # 1 while alpha_s, gamma_w are held because the wrist is at rest (v_w = 0)
N_STATE = 33
# S_TGT_A/S_TGT_G hold C1's continuous solution, NOT clamped to the S3/W window (the reference is):
# the next tick continues from it, so C1 never changes branch or wraps by itself.

# ---- outputs ----------------------------------------------------------------------------------------
O_CMD = 0            # 6
O_MODE = 6
O_MEM_PHI, O_MEM_THETA, O_MEM_ALPHA, O_MEM_GAMMA = 7, 8, 9, 10   # NaN = not latched
O_REF_A, O_REF_G = 11, 12                                         # NaN = no reference
O_WV = 13            # 3
O_SCALE, O_LIMIT, O_REASON, O_REASON_ARG = 16, 17, 18, 19
O_U = 20             # 3
O_VW, O_PHI, O_THETA, O_VALID = 23, 24, 25, 26
N_OUT = 27

# ---- reason codes -----------------------------------------------------------------------------------
R_OK, R_INACTIVE, R_DT, R_STATE, R_STALE, R_AGE, R_RAW_NAN, R_RAW_RANGE, R_SELECTOR, R_STOP, \
    R_ALPHA_UNDEF, R_WRIST_RANGE, R_NONFINITE, R_RHO, R_S3_WINDOW, R_W_WINDOW, R_HOLD = range(17)
REASONS = (
    "",
    "inactive: output zero, memory re-latches on activation",
    "dt invalid (non-finite, <= 0 or > dt_max_s): output zero",
    "measured state non-finite: output zero",
    "transducer sample stale (age > max_age_s): zero speed",
    "transducer sample age invalid (non-finite or negative): zero speed",
    "raw channel {arg} non-finite: zero speed",
    "raw channel {arg} out of range (valid_min..valid_max): zero speed",
    "selector invalid: treated as STOP",
    "STOP selected: decelerating to rest",
    "alpha_s undefined (hand along the shoulder-to-wrist axis): alpha_s held",
    "hand direction outside the wrist range: alpha_s/gamma_w reference clamped",
    "converter result non-finite: output zero",
    "wrist near the s1 axis (rho < rho_min): wrist motion stopped",
    "S3 (alpha_s) at the edge of its window on C1's present branch: the wrist slows to a stop "
    "(C1 never changes branch by itself)",
    "W (gamma_w) at the edge of its window on C1's present branch: the wrist slows to a stop "
    "(C1 never changes branch by itself)",
    "wrist at rest (v_w = 0): hand direction undefined, alpha_s and gamma_w held",
)
