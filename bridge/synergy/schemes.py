"""Control schemes over the same three signals, chosen by `[synergy] scheme`: pure, no I/O, no clock.

    out, syn_state, sch_state = step_scheme(config, syn_state, sch_state, inputs)

- `synergy`: armbridge.synergy.step unchanged (the paper's movement types, the patient's selector).
- `c0`: the synergy level with every moving selector (TANGENTIAL, TRANSLATORY, FIXED_HAND) read as
  FIXED_HAND: C0 drives the wrist, alpha_s and gamma_w hold (the hand fixed to the arm). STOP and an
  invalid selector stay what they are. The ablation: the wrist as in synergy, no C1.
- `sequential`: the joint-by-joint baseline of the arms the paper criticises. The selector picks a joint
  group (SEQUENTIAL_GROUPS: 1 the shoulder pair gamma_s, beta_s; 2 the elbow gamma_e; 3 the hand pair
  alpha_s, gamma_w); u2 drives the group's first joint and u3 its second (rate = u x
  joint_speed_fraction x vel_max, signed), u1 drives nothing. After every change of group nothing moves
  for `switch_dwell_s`; STOP decelerates. The signals are the synergy level's own (calibration,
  deadband, low-pass: out.u of the same step), so the two schemes see identical inputs.

Every scheme keeps the synergy level's safety rules: zero output when not active or the sample or state
is invalid (the step says so: `signal_valid`, the limit), vel_max, acc_max, slowing to a stop at the
joint limits (the same compiled `position_factor` and `slew`), gamma_e kept above the workspace edge.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from armbridge.drivers.names import MovementType
from armbridge.synergy.config import SCHEMES, SynergyConfig
from armbridge.synergy.geometry import wrist_velocity
from armbridge.synergy.limits import position_factor, slew
from armbridge.synergy.step import SynergyInputs, SynergyOutput, SynergyState, step

#: Joint slots per sequential group, selector 1, 2, 3; the first is driven by u2, the second by u3.
SEQUENTIAL_GROUPS = ((0, 1), (3,), (2, 4))
GROUP_NAMES = ("shoulder", "elbow", "hand")
_ZERO6 = (0.0,) * 6
_NO_MEMORY = {"phi": None, "theta": None, "alpha_s": None, "gamma_w": None}
_NO_REFS = {"alpha_s": None, "gamma_w": None}
_MOVING = (int(MovementType.TANGENTIAL), int(MovementType.TRANSLATORY), int(MovementType.FIXED_HAND))
_INVALID = ("signal_invalid", "state_invalid", "inactive")


@dataclass(frozen=True)
class SchemeState:
    """What a scheme carries between ticks beyond the synergy level's state (sequential only)."""

    group: int = 0                  # selector value of the group in force (0: none / STOP)
    since_switch_s: float = math.inf  # time since the group last changed, s
    previous: tuple = _ZERO6        # the previous command, rad/s (acceleration limit)

    @classmethod
    def initial(cls) -> "SchemeState":
        return cls()


def joint_rates(config: SynergyConfig) -> tuple:
    """The rate (rad/s) each slot reaches at |u| = 1 in the sequential scheme."""
    f = config.sequential.joint_speed_fraction
    return tuple(f * lim.vel_max for lim in config.geometry.limits.by_slot())


def step_scheme(config: SynergyConfig, syn_state: SynergyState, sch_state: SchemeState,
                inputs: SynergyInputs) -> tuple[SynergyOutput, SynergyState, SchemeState]:
    """One tick of `config.scheme`: (output, synergy state, scheme state). Never raises on data."""
    scheme = config.scheme
    if scheme == "c0":
        sel = inputs.selector
        if type(sel) in (int, MovementType) and int(sel) in _MOVING:
            inputs = dataclasses.replace(inputs, selector=int(MovementType.FIXED_HAND))
        out, syn_state = step(config, syn_state, inputs)
        return out, syn_state, sch_state
    out, syn_state = step(config, syn_state, inputs)
    if scheme == "synergy":
        return out, syn_state, sch_state
    out, sch_state = sequential(config, sch_state, out, inputs)
    return out, syn_state, sch_state


def sequential(config: SynergyConfig, state: SchemeState, out: SynergyOutput,
               inputs: SynergyInputs) -> tuple[SynergyOutput, SchemeState]:
    """The joint-by-joint command for one tick from the synergy step's `out` (its filtered u, validity,
    limit) and `inputs` (selector, measured q, dt): (out with qdot_cmd and status replaced, new state)."""
    dt = float(inputs.dt_s) if isinstance(inputs.dt_s, (int, float)) else math.nan
    if not out.signal_valid or out.limit in _INVALID or not math.isfinite(dt) or dt < 0.0:
        return (dataclasses.replace(out, qdot_cmd=_ZERO6, wrist_velocity=(0.0, 0.0, 0.0), scale=0.0,
                                    memory=_NO_MEMORY, references=_NO_REFS),
                SchemeState())
    q = tuple(float(x) for x in inputs.q_measured)
    sel = inputs.selector
    sel = int(sel) if type(sel) in (int, MovementType) and 0 <= int(sel) <= 3 else 0
    since = state.since_switch_s + dt
    if sel != state.group:
        since = 0.0
    lims = config.geometry.limits.by_slot()
    margins = config.margins
    want = [0.0] * 5
    reason = "sequential: STOP"
    if sel:
        name = GROUP_NAMES[sel - 1]
        if since < config.sequential.switch_dwell_s:
            reason = f"sequential: switching to the {name} (dwell)"
        else:
            reason = f"sequential: {name}"
            rates = joint_rates(config)
            for slot, u in zip(SEQUENTIAL_GROUPS[sel - 1], out.u[1:3]):
                want[slot] = rates[slot] * float(u) if math.isfinite(u) else 0.0
    limit = "stop" if not sel else "none"
    cmd = [0.0] * 6
    for j in range(5):
        lim = lims[j]
        lo = max(lim.pos_min, margins.edge_gamma_e_min) if j == 3 else lim.pos_min
        w = want[j]
        if w != 0.0 and dt > 0.0:
            f = position_factor(q[j], w, lo, lim.pos_max, margins.position_margin, dt, lim.acc_max, lim.vel_max)
            if f < 1.0:
                limit = "joint_position"
            w *= f
        w = max(-lim.vel_max, min(lim.vel_max, w))
        c = slew(state.previous[j], w, lim.acc_max * dt)
        if c != w and limit == "none":
            limit = "joint_acceleration"
        # the hard guard: no tick carries a joint past its limit
        if dt > 0.0:
            if c > 0.0:
                c = min(c, max(0.0, (lim.pos_max - q[j]) / dt))
            elif c < 0.0:
                c = max(c, min(0.0, (lo - q[j]) / dt))
        cmd[j] = c
    cmd[5] = -cmd[3] / 2 if config.geometry.s4_actuated else 0.0
    wv = tuple(float(x) for x in wrist_velocity(q, cmd[:5], config.geometry))
    new = SchemeState(group=sel, since_switch_s=since, previous=tuple(cmd))
    return (dataclasses.replace(out, qdot_cmd=tuple(cmd), wrist_velocity=wv, scale=1.0 if sel else 0.0,
                                limit=limit, reason=reason, memory=_NO_MEMORY, references=_NO_REFS),
            new)


__all__ = ["GROUP_NAMES", "SCHEMES", "SEQUENTIAL_GROUPS", "SchemeState", "joint_rates", "sequential",
           "step_scheme"]
