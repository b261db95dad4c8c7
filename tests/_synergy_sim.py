"""Helpers for the synergy tests: raw counts from u, and an ideal-plant closed loop around `step`."""

from __future__ import annotations

import numpy as np

from armbridge.synergy import SynergyInputs, SynergyState, step


def raw_from_u(u1, u2, u3, u4=0.0):
    """docs/interfaces.md: raw = 32768 + u·16384."""
    return tuple(float(32768.0 + u * 16384.0) for u in (u1, u2, u3, u4))


def simulate(cfg, q0, u_of_t, selector_of_t, t_end=5.0, dt=0.01, state=None, s4_offset=0.0):
    """Integrate q += qdot_cmd·dt (ideal plant) for t_end seconds.

    u_of_t(t) -> (u1, u2, u3); selector_of_t(t) -> int. Returns dict of arrays: t, q (N+1, 5) (q[i] is the
    state the i-th tick measured), s4 (N+1), outputs (list of SynergyOutput), state.
    """
    n = int(round(t_end / dt))
    q = np.array(q0, dtype=float)
    s4 = -q[3] / 2 + s4_offset
    st = state or SynergyState.initial()
    qs, s4s, outs = [q.copy()], [s4], []
    qdot = np.zeros(5)
    for i in range(n):
        t = i * dt
        inp = SynergyInputs(dt_s=dt, q_measured=tuple(q), qdot_measured=tuple(qdot), s4_measured=s4,
                            raw_channels=raw_from_u(*u_of_t(t)), sample_age_s=0.002,
                            selector=selector_of_t(t), active=True)
        out, st = step(cfg, st, inp)
        cmd = np.array(out.qdot_cmd)
        qdot = cmd[:5]
        q = q + qdot * dt
        s4 = s4 + cmd[5] * dt if cfg.geometry.s4_actuated else -q[3] / 2
        qs.append(q.copy())
        s4s.append(s4)
        outs.append(out)
    return {"t": np.arange(n + 1) * dt, "q": np.array(qs), "s4": np.array(s4s), "outputs": outs,
            "state": st}
