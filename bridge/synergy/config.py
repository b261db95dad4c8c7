"""SynergyConfig: every option of the synergy level, with unit/min/max metadata for the TOML loader.

TOML section `[synergy]` with sub-tables `geometry` (a, l, s4_actuated, `limits.s1..s4`), `mapping`
(channels, ranges, `ch0..ch3` calibrations), `gains`, `margins`. docs/synergy.md lists every key.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from armbridge.synergy import _layout as L
from armbridge.synergy.geometry import ArmGeometry
from armbridge.synergy.limits import LimitMargins
from armbridge.synergy.signals import SignalMapping
from armbridge.synergy.switching import Gains


#: Control schemes over the same three signals (armbridge.synergy.schemes): the synergy level, the
#: joint-by-joint baseline, C0 alone with the hand fixed to the arm.
SCHEMES = ("synergy", "sequential", "c0")


@dataclass(frozen=True)
class SequentialConfig:
    """The joint-by-joint baseline (`scheme = "sequential"`, armbridge.synergy.schemes)."""

    joint_speed_fraction: float = field(default=0.3, metadata={
        "unit": "", "min": 0.01, "max": 1.0,
        "doc": "a joint's rate at |u| = 1 as a fraction of its vel_max (0.3: the shoulder moves the wrist at "
               "about v_max at arm's length)"})
    switch_dwell_s: float = field(default=0.5, metadata={
        "unit": "s", "min": 0.0, "max": 5.0,
        "doc": "after the selector changes joint group nothing moves for this long (a sequential arm's mode "
               "switch)"})


@dataclass(frozen=True)
class SynergyConfig:
    """The synergy level's configuration (all SI: m, rad, s)."""

    geometry: ArmGeometry = field(default_factory=ArmGeometry)
    mapping: SignalMapping = field(default_factory=SignalMapping)
    gains: Gains = field(default_factory=Gains)
    margins: LimitMargins = field(default_factory=LimitMargins)
    scheme: str = field(default="synergy", metadata={
        "choices": SCHEMES,
        "doc": "control scheme: synergy (the artificial synergy level), sequential (one joint group at a "
               "time, the selector steps the group), c0 (wrist velocity only, the hand fixed to the arm); "
               "a running daemon changes it only while DISARMED"})
    sequential: SequentialConfig = field(default_factory=SequentialConfig)

    def __post_init__(self):
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {', '.join(SCHEMES)}, got {self.scheme!r}")
        m, g = self.margins, self.geometry
        if m.edge_gamma_e_min < 0.0 or m.edge_gamma_e_min >= g.limits.e.pos_max:
            raise ValueError(f"margins.edge_gamma_e_min ({m.edge_gamma_e_min}) must lie in "
                             f"[0, geometry.limits.e.pos_max)")
        # Packed once: the kernel reads this vector; frozen, so it can never go stale.
        object.__setattr__(self, "_packed", _pack(self))

    @classmethod
    def default(cls) -> "SynergyConfig":
        """The defaults (docs/interfaces.md's signal convention, a = 0.05 m, l = 0.30 m)."""
        return cls()

    def packed(self) -> np.ndarray:
        """The float64 vector the compiled kernel reads (read-only)."""
        return self._packed


def _pack(cfg: SynergyConfig) -> np.ndarray:
    v = np.zeros(L.N_CFG)
    g = cfg.geometry
    v[L.C_A], v[L.C_L], v[L.C_S4_ACT] = g.a, g.l, float(g.s4_actuated)
    for i, lim in enumerate(g.limits.by_slot()):
        v[L.C_LIM + 4 * i: L.C_LIM + 4 * i + 4] = (lim.pos_min, lim.pos_max, lim.vel_max, lim.acc_max)
    m = cfg.mapping
    for c, ch in enumerate(m.channels()):
        b = L.C_CH + 8 * c
        v[b + L.CH_NEUTRAL], v[b + L.CH_DEADBAND], v[b + L.CH_FULL] = ch.neutral, ch.deadband, ch.full_scale
        v[b + L.CH_GAIN], v[b + L.CH_CUTOFF], v[b + L.CH_SAT] = ch.gain, ch.cutoff_hz, ch.saturation
        v[b + L.CH_VMIN], v[b + L.CH_VMAX] = ch.valid_min, ch.valid_max
    for k, ch in enumerate((m.channel_u1, m.channel_u2, m.channel_u3)):
        if not 0 <= int(ch) <= 3:
            raise ValueError(f"mapping.channel_u{k + 1} must be 0..3, got {ch}")
        v[L.C_MAP_U + k] = int(ch)
    v[L.C_V_MAX], v[L.C_SIGNED] = m.v_max, float(m.signed_speed)
    v[L.C_PHI_C], v[L.C_PHI_R], v[L.C_TH_C], v[L.C_TH_R] = m.phi_center, m.phi_range, m.theta_center, m.theta_range
    v[L.C_MAX_AGE], v[L.C_V_REST] = m.max_age_s, m.v_w_rest
    gn = cfg.gains
    v[L.C_KP_OR], v[L.C_KP_S4], v[L.C_BLEND_M] = gn.kp_orientation, gn.kp_s4, gn.blend_per_m
    mg = cfg.margins
    v[L.C_POS_MARGIN], v[L.C_EDGE_MIN], v[L.C_EDGE_MARGIN] = mg.position_margin, mg.edge_gamma_e_min, mg.edge_margin
    v[L.C_X1_EPS], v[L.C_RHO_MIN], v[L.C_DT_MAX] = mg.x1_eps, mg.rho_min, mg.dt_max_s
    if not np.all(np.isfinite(v)):
        raise ValueError("synergy config has a non-finite value")
    v.setflags(write=False)
    return v
